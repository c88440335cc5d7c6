"""Per target, the piece whose held-out calibrated rate is nearest: a choice rule for a
pieced copilot measured from the piece sweeps alone, without new training.

Each ``--sweeps`` folder (low to high) holds one conditioned copilot per pilot and seed on
its piece of the range, calibrated in the sweep to the targets (``calibration.parquet``)
and evaluated there (``evaluation.parquet``). For each pilot, seed and target this takes
the piece whose rate at its chosen lambda, on the held-out calibration episodes
(interpolated in ``log lambda`` on its last round), is nearest the target, and prints that
piece's evaluation: rate, return and piece per pilot and target, the cells within
``--tolerance`` and the mean return over the cells (docs/adaptive.md, section 18).

    python benchmarks/nearest_piece.py --sweeps results/conditioned-piece-low-500k,\\
results/conditioned-piece-mid-500k,results/conditioned-piece-high-500k
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from iasa.experiments.sweep import RUNS_FOLDER
from iasa.models import SIDECAR_FILE
from iasa.schema import CALIBRATION_FILE, EVALUATION_FILE


def piece_rows(sweep: Path, piece: int) -> list[dict]:
    """One row per copilot and target of one piece's sweep: held-out and evaluated rate."""
    rows = []
    for run in sorted((sweep / RUNS_FOLDER).iterdir()):
        meta = json.loads((run / SIDECAR_FILE).read_text())
        calibration = pd.read_parquet(run / CALIBRATION_FILE)
        flown = pd.read_parquet(run / EVALUATION_FILE)
        flown = flown[flown["parameter"] == "target_rate"]
        for target, tried in calibration.groupby("target_rate"):
            last = tried[tried["round"] == tried["round"].max()].sort_values("penalty")
            chosen = float(tried["chosen"].iloc[0])
            held_out = np.interp(np.log(chosen), np.log(last["penalty"]), last["intervention_rate"])
            episodes = flown[flown["value"] == target]
            rows.append(
                {
                    "pilot": meta["pilot"],
                    "seed": meta["run"]["seed"],
                    "target": float(target),
                    "piece": piece,
                    "held_out_rate": float(held_out),
                    "intervention_rate": episodes["intervention_rate"].mean(),
                    "return": episodes["return"].mean(),
                }
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sweeps", required=True, help="the piece sweeps, low to high")
    parser.add_argument("--tolerance", type=float, default=0.03)
    args = parser.parse_args()
    table = pd.DataFrame(
        [row for k, s in enumerate(args.sweeps.split(",")) for row in piece_rows(Path(s), k)]
    )
    miss = (table["held_out_rate"] - table["target"]).abs()
    nearest = table.loc[miss.groupby([table["pilot"], table["seed"], table["target"]]).idxmin()]
    cells = nearest.groupby(["pilot", "target"])[["intervention_rate", "return", "piece"]].mean()
    print(cells.round(3).to_string())
    within = ((cells["intervention_rate"] - cells.index.get_level_values("target")).abs()
              <= args.tolerance).sum()  # fmt: skip
    print(f"\nwithin {args.tolerance}: {within} of {len(cells)} cells; "
          f"mean return over the cells {cells['return'].mean():.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
