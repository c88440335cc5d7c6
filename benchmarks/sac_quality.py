"""Do SAC copilots learn to land? (issue 12: 350k steps, centre pad, at least 2 seeds)

Trains SAC copilots of one method (penalty by default; ``--method tolerance
--values 0.3`` for tolerance copilots) on the continuous lander, one per pilot x
value x seed, as populations (``iasa.learning.runner.train_runs``: resumable, the
same code as ``iasa train --actions continuous``), optionally keeping each one's
best periodic evaluation (``--eval-every``), then evaluates each greedily on
held-out episodes with its own pilot beside that pilot alone, and prints the
mean over seeds with 95% bootstrap intervals.

    python benchmarks/sac_quality.py --out results/sac-350k     # ~1 h on 2 cores
    python benchmarks/sac_quality.py --out results/sac-tolerance --method tolerance \
        --values 0.3 --pilots laggy sensor --eval-every 25000
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd

from iasa.evaluation import evaluate_models, evaluate_pilot_alone
from iasa.interventions import MAIN_PARAMETER, METHODS, InterventionConfig
from iasa.io import write_atomic
from iasa.learning.config import RunConfig
from iasa.learning.runner import train_runs
from iasa.models import load_model
from iasa.seeding import EVAL_SEED
from iasa.stats import bootstrap_ci

PILOTS = ("laggy", "noisy", "sensor", "noop")


def interval(values: pd.Series, share: bool = False) -> str:
    low, high = bootstrap_ci(values.to_numpy(dtype=float))
    if share:
        return f"{values.mean():4.0%} [{low:4.0%}, {high:4.0%}]"
    return f"{values.mean():7.1f} [{low:7.1f}, {high:7.1f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--pilots", nargs="+", default=list(PILOTS))
    parser.add_argument("--method", choices=METHODS, default="penalty")
    parser.add_argument("--values", type=float, nargs="+", default=[0.1], help="its parameter")
    parser.add_argument("--eval-every", type=int, default=0, help="0: keep the final weights")
    parser.add_argument("--checkpoint-episodes", type=int, default=20)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--steps", type=int, default=350_000)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    started = time.perf_counter()
    parameter = MAIN_PARAMETER[args.method]
    runs = [
        RunConfig(
            pilot=pilot,
            intervention=InterventionConfig(
                args.method, **{parameter: int(value) if parameter == "budget" else value}
            ),
            seed=seed,
            steps=args.steps,
            actions="continuous",
            eval_every=args.eval_every,
            eval_episodes=args.checkpoint_episodes,
        )
        for pilot in args.pilots
        for value in args.values
        for seed in args.seeds
    ]
    results = train_runs(runs, args.out, workers=args.workers, log=print)
    for result in results:
        print(f"{result.run.name}: kept {result.checkpoint} @ {result.checkpoint_step:,}")
    trained = time.perf_counter() - started
    models = [load_model(args.out / run.name) for run in runs]
    table = evaluate_models(models, args.episodes, EVAL_SEED).episodes
    per_copilot = (
        table.assign(success=table["outcome"] == "success")
        .groupby(["pilot", "value", "seed"])[["return", "success", "intervention_rate"]]
        .mean()
        .reset_index()
    )
    write_atomic(args.out / "copilots.csv", lambda tmp: per_copilot.to_csv(tmp, index=False))
    print(f"\n{args.episodes} held-out episodes per copilot; mean over seeds [95% CI]")
    for pilot in args.pilots:
        alone = evaluate_pilot_alone(pilot, episodes=args.episodes, actions="continuous").episodes
        success = (alone["outcome"] == "success").mean()
        print(f"{pilot} alone: return {alone['return'].mean():.1f}, success {success:.0%}")
        mine = per_copilot[per_copilot["pilot"] == pilot]
        for value, group in mine.groupby("value"):
            print(
                f"  {parameter} {value:g}: return {interval(group['return'])}  success "
                f"{interval(group['success'], True)}  interventions "
                f"{interval(group['intervention_rate'], True)}"
            )
    print(f"(training {trained:.0f} s, in all {time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
