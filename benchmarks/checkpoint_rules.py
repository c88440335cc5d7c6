"""Which weights should a fixed-penalty (or budget, tolerance) copilot keep?

Trains populations once and, on the same training run, lets three rules pick
weights side by side (callbacks of :class:`iasa.learning.population.TrainingLoop`):

- ``final``: the weights at the last step;
- ``training-mean``: the best mean (penalised) return over a window of 100
  training episodes (the anchors' rule, today's default without evaluations);
- ``evaluation``: every ``--eval-every`` steps the greedy copilot flies
  ``--eval-episodes`` held-out episodes (seeds 2,000,000 + k); the best mean is kept;
- ``evaluation-EVERYxEPISODES`` (each ``--schedule``): the same rule on another
  schedule, with its own evaluations (so each schedule's cost is timed alone).

Each rule's weights are then evaluated on the usual evaluation episodes
(seeds 1,000,000 + k, disjoint from the held-out ones), and the cost of the
periodic evaluations is measured as the share of training wall time they took.
One process per population, two at a time.

    python benchmarks/checkpoint_rules.py --out results/checkpoint-rules
    python benchmarks/checkpoint_rules.py --steps 20000 --seeds 0 --out /tmp/c   # smoke run
    python benchmarks/checkpoint_rules.py --steps 300000 --settings penalty=0.5 tolerance=0.7 \
        --schedule 20000x20 --schedule 10000x10 --out results/checkpoint-schedules

Writes ``evaluations.parquet`` (one row per copilot and rule) and prints the
return, success and intervention rate per rule (mean over copilots with a 95%
bootstrap CI, and how often each rule gave the best return).
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from iasa.interventions import InterventionConfig
from iasa.io import write_atomic
from iasa.learning.callbacks import EvaluationCheckpoint, Kept, TrainingMeanCheckpoint
from iasa.learning.checkpoint import BestTrainingMean
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.learning.population import TrainingLoop, evaluate_members
from iasa.seeding import EVAL_SEED
from iasa.stats import bootstrap_ci

RULES = ("final", "training-mean", "evaluation")
METHODS = {"penalty": "penalty", "budget": "budget", "tolerance": "alpha"}


class _TimedEvaluation(EvaluationCheckpoint):
    """The evaluation rule, timing its own evaluations."""

    seconds = 0.0

    def on_step(self, loop: TrainingLoop) -> None:
        started = time.perf_counter()
        super().on_step(loop)
        self.seconds += time.perf_counter() - started


def _populations(args: argparse.Namespace) -> list[list[RunConfig]]:
    units = []
    for method, value in args.settings:
        runs = [
            RunConfig(
                pilot=pilot,
                intervention=InterventionConfig(method, **{METHODS[method]: value}),
                seed=seed,
                steps=args.steps,
                ddqn=DDQNConfig(),
            )
            for pilot in args.pilots
            for seed in args.seeds
        ]
        units.append(runs)
    return units


def _train_and_score(runs: list[RunConfig], args: argparse.Namespace) -> pd.DataFrame:
    torch.set_num_threads(1)
    started = time.perf_counter()
    loop = TrainingLoop(runs)
    members = len(runs)
    mean = TrainingMeanCheckpoint(BestTrainingMean(100, members))
    evaluations = {"evaluation": _TimedEvaluation(args.eval_every, args.eval_episodes, members)}
    for every, episodes in args.schedule:
        evaluations[_schedule_name(every, episodes)] = _TimedEvaluation(every, episodes, members)
    loop.run([mean, *evaluations.values()])
    seconds = time.perf_counter() - started
    kept: dict[str, list[Kept]] = {
        "final": [loop.final(i) for i in range(members)],
        "training-mean": [mean.kept(i) or loop.final(i) for i in range(members)],
    }
    for name, evaluation in evaluations.items():
        kept[name] = [evaluation.kept(i) or loop.final(i) for i in range(members)]
    # training time without any periodic evaluation (each schedule's cost is its own share)
    bare_seconds = seconds - sum(e.seconds for e in evaluations.values())
    rows = []
    for rule, weights in kept.items():
        network = StackedMLP.from_states([k.state for k in weights])
        penalty = np.array([k.penalty for k in weights])
        table = evaluate_members(network, runs, penalty, args.episodes, EVAL_SEED)
        for member, group in table.groupby("member"):
            run = runs[member]
            rows.append(
                {
                    "rule": rule,
                    "pilot": run.pilot,
                    "method": run.method,
                    "value": run.intervention.parameter,
                    "seed": run.seed,
                    "kept_step": weights[member].step,
                    "return": group["return"].mean(),
                    "success": (group["outcome"] == "success").mean(),
                    "intervention_rate": group["intervention_rate"].mean(),
                    "train_seconds": bare_seconds,
                    "evaluation_seconds": evaluations[rule].seconds if rule in evaluations else 0.0,
                }
            )
    return pd.DataFrame(rows)


def _schedule_name(every: int, episodes: int) -> str:
    return f"evaluation-{every}x{episodes}"


def _schedule(text: str) -> tuple[int, int]:
    """``EVERYxEPISODES`` (``20000x20``) -> ``(20000, 20)``."""
    try:
        every, episodes = (int(part) for part in text.split("x"))
    except ValueError:
        message = f"{text!r}: expected EVERYxEPISODES, e.g. 20000x20"
        raise argparse.ArgumentTypeError(message) from None
    if every < 1 or episodes < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: both numbers must be >= 1")
    return every, episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=150_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--pilots", nargs="+", default=["noop", "laggy", "noisy", "sensor"])
    parser.add_argument(
        "--settings",
        nargs="+",
        default=["penalty=0.5", "budget=50", "tolerance=0.7"],
        help="method=value, one population each",
    )
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument(
        "--schedule",
        type=_schedule,
        action="append",
        default=[],
        help="another evaluation schedule to compare, EVERYxEPISODES (repeatable)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="final evaluation episodes")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    args.settings = [(s.split("=")[0], float(s.split("=")[1])) for s in args.settings]
    started = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        tables = list(pool.map(_train_and_score, _populations(args), [args] * len(args.settings)))
    table = pd.concat(tables, ignore_index=True)
    args.out.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out / "evaluations.parquet", lambda tmp: table.to_parquet(tmp, index=False))
    rules = list(dict.fromkeys(table["rule"]))
    print(
        f"# {len(table) // len(rules)} copilots, {args.steps} steps, "
        f"{time.perf_counter() - started:.0f} s wall"
    )
    best = table.loc[table.groupby(["pilot", "method", "seed"])["return"].idxmax(), "rule"]
    for rule in rules:
        rows = table[table["rule"] == rule]
        low, high = bootstrap_ci(rows["return"].to_numpy())
        print(
            f"{rule:14s} return {rows['return'].mean():7.1f} [{low:6.1f}, {high:6.1f}]  "
            f"success {rows['success'].mean():5.0%}  interventions "
            f"{rows['intervention_rate'].mean():5.1%}  best for {(best == rule).sum()} copilots"
        )
    for rule in (r for r in rules if r.startswith("evaluation")):
        cost = table[table["rule"] == rule].drop_duplicates(["method"])
        share = (cost["evaluation_seconds"] / cost["train_seconds"]).mean()
        print(f"{rule}'s periodic evaluations cost {share:.1%} of training wall time")
    for method, rows in table.groupby("method"):
        means = rows.groupby("rule")["return"].mean().reindex(rules)
        print(f"  {method:10s} " + "  ".join(f"{r} {means[r]:7.1f}" for r in rules))


if __name__ == "__main__":
    main()
