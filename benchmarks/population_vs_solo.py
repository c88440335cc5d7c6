"""Does population training change what is learned? The same runs, together and one at a time.

Trains ``--seeds`` copilots of one setting as one population, then each alone
through the same code, evaluates both sets greedily on the same episodes, and
prints per-seed return and intervention rate, the means with 95% bootstrap
CIs over seeds, the largest weight difference between the two, and the wall
time of each.

    python benchmarks/population_vs_solo.py                       # 300k steps x 5 seeds
    python benchmarks/population_vs_solo.py --steps 20000 --seeds 3
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from iasa.interventions import InterventionConfig
from iasa.learning.config import RunConfig
from iasa.learning.network import StackedMLP
from iasa.learning.population import TrainResult, evaluate_members, train, train_population
from iasa.seeding import EVAL_SEED
from iasa.stats import bootstrap_ci


def evaluate(results: list[TrainResult], episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed mean return (before penalties) and intervention rate."""
    network = StackedMLP.from_states([r.state for r in results])
    penalty = np.array([r.penalty for r in results])
    table = evaluate_members(network, [r.run for r in results], penalty, episodes, EVAL_SEED)
    means = table.groupby("member")[["return", "intervention_rate"]].mean()
    return means["return"].to_numpy(), means["intervention_rate"].to_numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--pilot", default="laggy")
    parser.add_argument("--penalty", type=float, default=0.05)
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)
    runs = [
        RunConfig(
            pilot=args.pilot,
            intervention=InterventionConfig("penalty", penalty=args.penalty),
            seed=seed,
            steps=args.steps,
        )
        for seed in range(args.seeds)
    ]
    start = time.perf_counter()
    together = train_population(runs)
    together_seconds = time.perf_counter() - start
    start = time.perf_counter()
    alone = [train(run) for run in runs]
    alone_seconds = time.perf_counter() - start

    weight_gap = max(
        float(np.abs(a.state[name] - b.state[name]).max())
        for a, b in zip(together, alone, strict=True)
        for name in a.state
    )
    scores = {
        "together": evaluate(together, args.episodes),
        "alone": evaluate(alone, args.episodes),
    }
    print(
        f"# {args.seeds} seeds x {args.steps:,} steps, {args.pilot} pilot, penalty {args.penalty}, "
        f"{args.episodes} evaluation episodes per copilot"
    )
    print(f"{'':16}" + "".join(f"  seed {r.seed:<12}" for r in runs) + "  mean [95% CI]")
    for label, (returns, rates) in scores.items():
        for name, values, fmt in (("return", returns, "{:.1f}"), ("rate", rates, "{:.3f}")):
            low, high = bootstrap_ci(values)
            cells = "".join(f"  {fmt.format(v):<17}" for v in values)
            mean = f"{fmt.format(values.mean())} [{fmt.format(low)}, {fmt.format(high)}]"
            print(f"{label + ' ' + name:16}{cells}  {mean}")
    print(f"largest weight difference between the two: {weight_gap:g}")
    print(
        f"wall time: population {together_seconds:,.0f} s, one at a time {alone_seconds:,.0f} s "
        f"(x{alone_seconds / together_seconds:.1f})"
    )


if __name__ == "__main__":
    main()
