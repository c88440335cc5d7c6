"""Calibrate a sweep's conditioned copilots again, without retraining them.

A conditioned copilot's deployed rate depends on how its lambda was calibrated
(:func:`iasa.calibration.calibrated`: grids of lambdas flown on held-out
episodes). This script loads every conditioned model of a finished sweep
(``--sweep`` folder, its ``runs/``), calibrates it to ``--targets`` with
``--episodes`` held-out episodes per lambda tried, flies each calibrated copilot
on the sweep's evaluation episodes (``EVAL_SEED + k``, ``--eval-episodes``) and
writes one row per copilot and target (``--out``, parquet: the chosen lambda, the
calibration's rate, and the evaluation's rate, return and outcomes). It prints,
per pilot and target, the achieved rate [95% bootstrap CI over seeds] beside the
sweep's own calibrated rows, and how many cells are within ``--tolerance``.

    python benchmarks/recalibrate.py --sweep results/assistance-500k --episodes 50 \\
        --out results/recalibrated/assistance-500k-e50.parquet
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd
import torch
from assistance_figure import settings

from iasa.calibration import calibrated
from iasa.evaluation import evaluate_models, per_seed
from iasa.experiments.sweep import RUNS_FOLDER
from iasa.io import write_atomic
from iasa.models import load_model
from iasa.seeding import EVAL_SEED


def conditioned_models(sweep: Path) -> list:
    """The sweep's conditioned copilots, in folder order."""
    models = [load_model(folder) for folder in sorted((sweep / RUNS_FOLDER).iterdir())]
    return [model for model in models if model.conditioned]


def recalibrate(
    models: list, targets: list[float], episodes: int, eval_episodes: int, by_piece: bool = True
) -> pd.DataFrame:
    """One row per copilot and target: chosen lambda, calibration rate, evaluation means
    (and for a pieced copilot the piece that flew it, else ``None``; ``by_piece``: how a
    pieced copilot is calibrated, :func:`iasa.calibration.calibrate`)."""
    rows = []
    for model in models:
        found, deployed = zip(*calibrated(model, targets, episodes, by_piece=by_piece), strict=True)
        table = per_seed(evaluate_models(list(deployed), eval_episodes, EVAL_SEED).episodes)
        table = table.sort_values("value").reset_index(drop=True)
        for (_, row), calibration, flown in zip(table.iterrows(), found, deployed, strict=True):
            rows.append(
                {
                    **row.to_dict(),
                    "piece": flown.meta.get("piece"),
                    "target": calibration.target_rate,
                    "chosen_penalty": calibration.penalty,
                    "calibration_rate": calibration.rate,
                    "calibration_episodes": episodes,
                    "lambdas_tried": len(calibration.tried),
                }
            )
        print(f"  {model.path.name}: done", flush=True)
    return pd.DataFrame(rows)


def calibration_options(parser: argparse.ArgumentParser, episodes: int) -> None:
    """The options of a recalibration: targets, calibration and evaluation episodes, table."""
    parser.add_argument("--targets", default="0.05,0.1,0.2,0.3,0.5")
    parser.add_argument("--episodes", type=int, default=episodes, help="calibration episodes")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--out", required=True, help="per-copilot table (.parquet)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sweep", required=True, help="a finished sweep's folder")
    calibration_options(parser, episodes=50)
    parser.add_argument("--tolerance", type=float, default=0.03)
    args = parser.parse_args()
    torch.set_num_threads(1)  # small products: more threads only contend with other jobs
    sweep = Path(args.sweep)
    targets = sorted(float(t) for t in args.targets.split(","))
    models = conditioned_models(sweep)
    print(f"{len(models)} conditioned copilots in {sweep}; {args.episodes} calibration episodes")
    started = time.perf_counter()
    table = recalibrate(models, targets, args.episodes, args.eval_episodes)
    seconds = time.perf_counter() - started
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, lambda tmp: table.to_parquet(tmp, index=False))

    own = pd.read_parquet(sweep / "copilots.parquet")
    own = own[(own["method"] == "conditioned") & (own["pilot"] == own["trained_pilot"])]
    own = own[own["parameter"] == "target_rate"].rename(columns={"value": "target"})
    new = settings(table, ["pilot", "target"])
    old = settings(own, ["pilot", "target"]).set_index(["pilot", "target"])
    print(f"\n{seconds / 60:.1f} min; achieved rate [95% CI over seeds], return")
    print("| pilot | target | sweep's calibration | this one | return (sweep's / this) |")
    print("|---|---|---|---|---|")
    within = {"sweep": 0, "this": 0}
    for _, row in new.iterrows():
        before = old.loc[(row["pilot"], row["target"])]
        for name, cell in (("sweep", before), ("this", row)):
            within[name] += abs(cell["intervention_rate"] - row["target"]) <= args.tolerance
        print(
            f"| {row['pilot']} | {row['target']:g} | {before['intervention_rate']:.3f} "
            f"[{before['intervention_rate_low']:.3f}, {before['intervention_rate_high']:.3f}] | "
            f"{row['intervention_rate']:.3f} [{row['intervention_rate_low']:.3f}, "
            f"{row['intervention_rate_high']:.3f}] | {before['return']:.1f} / {row['return']:.1f} |"
        )
    cells = len(new)
    print(
        f"\nwithin {args.tolerance}: sweep's calibration {within['sweep']} of {cells}, "
        f"this one {within['this']} of {cells}"
    )


if __name__ == "__main__":
    main()
