"""Throughput: our population SAC (1 and 16 copilots, one process) against SB3's SAC.

Both train on ``iasa/CopilotLunarLanderContinuous-v0`` (laggy pilot, penalty
0.1) with the same networks, batch, replay size and schedule (uniformly random
actions for ``learning_starts`` steps, then one update per step), on one
PyTorch thread each, measured in this one run on this machine.

    nice -n 10 python benchmarks/sac_throughput.py             # about 3 minutes on 2 cores
    nice -n 10 python benchmarks/sac_throughput.py --quick     # a smaller, noisier version
    nice -n 10 python benchmarks/sac_throughput.py --hidden 256 256 --batch 256  # SB3's sizes

Steps/s counts copilot steps: a population of 16 makes 16 per environment step.
``benchmarks/throughput.py`` runs the same comparison (:func:`compare`) after its
Double DQN rows.
"""

from __future__ import annotations

import argparse
import time

import torch

SEED = 0
PENALTY = 0.1


def ours_steps_per_second(
    steps: int, members: int, hidden: list[int], batch: int, starts: int
) -> float:
    """Our trainer: ``members`` penalty copilots stepped and updated together."""
    from iasa.interventions import InterventionConfig
    from iasa.learning.sac import SACConfig
    from iasa.learning.sac_training import train_sac_population

    config = SACConfig(
        hidden=tuple(hidden), batch_size=batch, learning_starts=starts, buffer_size=steps
    )
    interventions = [InterventionConfig("penalty", penalty=PENALTY)] * members
    start = time.perf_counter()
    train_sac_population(config, interventions, list(range(members)), steps, pilot="laggy")
    return steps * members / (time.perf_counter() - start)


def sb3_steps_per_second(steps: int, hidden: list[int], batch: int, starts: int) -> float:
    """Stable-Baselines3's SAC with the same settings (``train_freq=1``, one gradient step)."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    import iasa  # noqa: F401  (registers the env)

    env = gym.make(
        "iasa/CopilotLunarLanderContinuous-v0", pilot="laggy", method="penalty", penalty=PENALTY
    )
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=steps,
        learning_starts=starts,
        batch_size=batch,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs={"net_arch": list(hidden)},
        seed=SEED,
        device="cpu",
    )
    start = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - start)


def compare(
    quick: bool = False, hidden: list[int] | None = None, batch: int | None = None
) -> dict[str, float]:
    """Measure SB3's SAC and ours (1 and 16 copilots) with the same settings, printing a row
    as each finishes, then the ratios; returns the three rates (copilot steps/s)."""
    from iasa.learning.sac import SACConfig

    defaults = SACConfig()
    hidden = hidden or list(defaults.hidden)
    batch = batch or defaults.batch_size
    steps, population_steps, starts = (1500, 400, 200) if quick else (4000, 1200, 500)
    torch.set_num_threads(1)
    print(f"# SAC: networks {hidden}, batch {batch}, learning_starts {starts}, one thread")
    sb3 = sb3_steps_per_second(steps, hidden, batch, starts)
    print(f"SB3 SAC, 1 copilot       : {sb3:8.1f} steps/s  ({steps} steps)", flush=True)
    solo = ours_steps_per_second(steps, 1, hidden, batch, starts)
    print(f"ours, 1 copilot          : {solo:8.1f} steps/s  ({steps} steps)", flush=True)
    crowd = ours_steps_per_second(population_steps, 16, hidden, batch, starts)
    print(f"ours, 16 copilots        : {crowd:8.1f} copilot-steps/s  ({population_steps} steps)")
    print(f"ratio ours(1)  / SB3     : {solo / sb3:8.2f}")
    print(f"ratio ours(16) / SB3     : {crowd / sb3:8.2f}")
    print(f"ratio ours(16) / ours(1) : {crowd / solo:8.2f}")
    return {"sb3": sb3, "ours_1": solo, "ours_16": crowd}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps, noisier")
    parser.add_argument("--hidden", type=int, nargs="+", default=None, help="hidden widths")
    parser.add_argument("--batch", type=int, default=None, help="batch size")
    args = parser.parse_args()
    compare(args.quick, args.hidden, args.batch)


if __name__ == "__main__":
    main()
