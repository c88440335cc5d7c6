"""What a training step of a population costs against its size: the constant that
:func:`iasa.learning.runner.balance_units` cuts populations by.

Trains pieces of the quick preset's populations (their first ``P`` runs, as
:func:`~iasa.learning.runner.plan_units` orders them) for a few thousand steps each,
one process, one thread, and fits ``seconds per step = b * (overhead + P)`` by least
squares; ``overhead`` and ``b`` are :data:`~iasa.learning.runner.STEP_COST` ``["discrete"]``.

    python benchmarks/population_cost.py               # about 3 minutes, machine idle
    python benchmarks/population_cost.py --sizes 1 9 40 --steps 2000
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def population_pieces(sizes: list[int]) -> dict[int, list]:
    """The first ``P`` runs of the quick preset's largest population, for each size."""
    from iasa.experiments.presets import quick
    from iasa.learning.runner import plan_units

    whole = max(plan_units(quick().runs(), workers=1), key=len)
    return {size: whole[:size] for size in sizes if size <= len(whole)}


def seconds_per_step(runs: list, steps: int, learning_starts: int) -> float:
    """Wall seconds per step of ``runs`` trained as one population (updates from the start
    of the timing on: the first ``learning_starts`` steps are left out)."""
    from iasa.learning.population import TrainingLoop

    ddqn = dataclasses.replace(
        runs[0].ddqn,
        learning_starts=learning_starts,
        checkpoint="final",
        adaptive_checkpoint="final",
    )
    runs = [dataclasses.replace(r, ddqn=ddqn, steps=steps, eval_every=0) for r in runs]
    loop = TrainingLoop(runs)
    loop.steps = learning_starts
    loop.run([])
    loop.steps = steps
    start = time.perf_counter()
    loop.run([])
    return (time.perf_counter() - start) / (steps - learning_starts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 5, 9, 22, 31, 35, 40])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--learning-starts", type=int, default=1000)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    pieces = population_pieces(args.sizes)
    times = {}
    for size, runs in pieces.items():
        times[size] = seconds_per_step(runs, args.steps, args.learning_starts)
        per = times[size] / size * 1e6
        print(f"P = {size:3d}: {times[size] * 1e3:7.3f} ms per step, {per:6.1f} us per member")
    sizes = np.array(list(times), dtype=float)
    seconds = np.array(list(times.values()))
    b, a = np.polyfit(sizes, seconds, 1)  # seconds = a + b * P
    print(f"fit: {a * 1e3:.3f} ms + {b * 1e3:.3f} ms per member; overhead = a / b = {a / b:.1f}")


if __name__ == "__main__":
    main()
