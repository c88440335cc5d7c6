"""How decided a SAC copilot's gates are, and what it returns with its gate opened less.

For each continuous copilot (a model folder), fly the held-out evaluation episodes
(seeds 1,000,000 + k, as ``iasa evaluate``) with its own pilot, recording the
deterministic actor's gate ``tanh(mean)`` at every step, then fly them again with
the gate opened only where it exceeds each ``--margins`` value (margin -2: always
open, the copilot flying alone; the rule as trained is ``gate > 0``). A tolerance
copilot's gate is its rule's, +-1, so margins change nothing for it.

    python benchmarks/gate_margins.py results/continuous-noisy-seeds/runs/noisy__adaptive* \\
        --episodes 50 --margins 0.25 0.5 0.75 -2

Prints one line per copilot and margin: return, intervention rate and success, and,
as trained, the shares of steps whose gate is within 0.25 and 0.5 of 0 (undecided).
``--out`` also writes the lines as a CSV table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from iasa.continuous_interventions import GATE
from iasa.errors import ConfigError
from iasa.evaluation import evaluation_batch
from iasa.io import write_text_atomic
from iasa.learning.continuous_policy import copilot_policy
from iasa.models import Model, load_model
from iasa.rollout import run_episodes, summarize
from iasa.seeding import EVAL_SEED

ENVS = 4  # landers per copilot, side by side


def load_continuous(folder: Path) -> Model:
    """The copilot saved in ``folder``; a discrete one is refused."""
    model = load_model(folder)
    if model.run.actions != "continuous":
        raise ConfigError(f"model {folder}: a {model.run.actions} copilot; give continuous ones")
    return model


def fly(model: Model, episodes: int, margin: float | None) -> dict[str, float]:
    """One copilot's ``episodes`` evaluation episodes, its gate opened where it exceeds
    ``margin`` (``None``: as trained); the summary and the recorded gates' shares."""
    run = model.run
    batch = evaluation_batch([model], run.pilot, dict(run.pilot_params), run.pad, run.actions, ENVS)
    policy = copilot_policy([model], batch, ENVS)
    gates: list[np.ndarray] = []

    def copilot(observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        actions = np.array(policy(observations, pilot_actions), dtype=np.float32)
        gates.append(actions[:, GATE].copy())
        if margin is not None:
            actions[:, GATE] = np.where(actions[:, GATE] > margin, 1.0, -1.0)
        return actions

    summary = summarize(run_episodes(batch, copilot, episodes, EVAL_SEED).episodes)
    recorded = np.concatenate(gates)
    return {
        "return": summary["return"],
        "intervention_rate": summary["intervention_rate"],
        "success": summary["success"],
        "undecided_0.25": float(np.mean(np.abs(recorded) < 0.25)),
        "undecided_0.5": float(np.mean(np.abs(recorded) < 0.5)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("models", type=Path, nargs="+", help="continuous copilot folders")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--margins", type=float, nargs="*", default=[0.25, 0.5, 0.75, -2.0])
    parser.add_argument("--out", type=Path, default=None, help="also write a CSV table here")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes: {args.episodes} is not allowed; it must be at least 1")
    if any(not np.isfinite(m) for m in args.margins):
        parser.error(f"--margins: {args.margins} is not allowed; give finite numbers")
    rows = []
    try:
        for folder in args.models:
            model = load_continuous(folder)
            for margin in [None, *args.margins]:
                row = {"model": folder.name, "margin": margin, **fly(model, args.episodes, margin)}
                rows.append(row)
                shown = "as trained" if margin is None else margin
                line = (
                    f"{folder.name[:48]:48s} margin {shown:>10}"
                    f"  return {row['return']:7.1f}  rate {row['intervention_rate']:.3f}"
                    f"  success {row['success']:.2f}"
                )
                if margin is None:
                    line += (
                        f"  gate within 0.25 of 0: {row['undecided_0.25']:.2f},"
                        f" within 0.5: {row['undecided_0.5']:.2f}"
                    )
                print(line, flush=True)
    except ConfigError as error:
        raise SystemExit(f"error: {error}") from None
    if args.out is not None:
        write_text_atomic(args.out, pd.DataFrame(rows).to_csv(index=False))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
