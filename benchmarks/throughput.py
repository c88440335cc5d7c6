"""Throughput benchmark: the bare environment, our copilot env, our trainer and SB3's DQN,
then our SAC (1 copilot, and a population of 16) against SB3's SAC.

Everything is measured in this one run on this machine, and the figures that
matter are printed as ratios against references measured in the same run.

    python benchmarks/throughput.py            # about 8 minutes on 2 cores
    python benchmarks/throughput.py --quick    # a smaller, noisier version
    python benchmarks/throughput.py --only sac # the SAC rows alone (sac_throughput.py)

The SAC rows (:func:`sac_throughput.compare`) train both on the continuous copilot
env (laggy pilot, penalty 0.1) with the same networks, batch, replay size, learning
starts and one update per step, on one PyTorch thread.

Goals (issue 11): our trainer in one process at least 0.35 of the bare
environment's steps/s, at least 30x SB3's DQN on two processes, and one
copilot alone at least 3x SB3's DQN per CPU-second (``time.process_time``).
SB3's steps/s, the reference of the population ratios, is the median of all its
runs in the script (one, then one per ``--solo-pairs`` pair), and the one-copilot
ratio the median of the pairs: one run of either moved by a third between runs.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np

SEED = 0


def bare_env_steps_per_second(steps: int, _: int = 0) -> float:
    """Gymnasium's continuous LunarLander-v3, one env, pre-drawn six-action commands."""
    import gymnasium as gym

    from iasa.actions import CONTINUOUS_COMMANDS

    env = gym.make("LunarLander-v3", continuous=True).unwrapped
    env.reset(seed=SEED)
    commands = CONTINUOUS_COMMANDS[np.random.default_rng(SEED).integers(0, 6, steps)]
    start = time.perf_counter()
    for command in commands:
        _, _, terminated, truncated, _ = env.step(command)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def copilot_batch_steps_per_second(steps: int, num_envs: int) -> float:
    """Our copilot env stepped as a batch (laggy pilot, penalty method), random copilot actions."""
    from iasa.copilot_env import CopilotBatch
    from iasa.interventions import InterventionConfig

    batch = CopilotBatch(num_envs, "laggy", InterventionConfig("penalty", penalty=0.1))
    batch.reset(list(range(num_envs)))
    rng = np.random.default_rng(SEED)
    rounds = max(1, steps // num_envs)
    start = time.perf_counter()
    for _ in range(rounds):
        _, terminated, truncated, _ = batch.step(rng.integers(0, 6, num_envs))
        done = np.flatnonzero(terminated | truncated)
        for index in done:
            batch.reset_one(int(index))
        if len(done):
            batch.observe_pilot(done)
        batch.observations()
    return rounds * num_envs / (time.perf_counter() - start)


def trainer_steps_per_second(steps: int, members: int, first_seed: int = 0) -> float:
    """Our population trainer: ``members`` laggy-pilot penalty copilots, one update per step."""
    return _train(steps, members, first_seed)[0]


def trainer_cpu_per_step(steps: int) -> float:
    """CPU seconds (``time.process_time``) per step of one copilot trained alone."""
    return _train(steps, 1)[1]


def _train(steps: int, members: int, first_seed: int = 0) -> tuple[float, float]:
    """Steps/s (wall) and CPU seconds per copilot step of our trainer."""
    from iasa.interventions import InterventionConfig
    from iasa.learning.config import DDQNConfig, RunConfig
    from iasa.learning.population import train_population

    runs = [
        RunConfig(
            pilot="laggy",
            intervention=InterventionConfig("penalty", penalty=0.1),
            seed=first_seed + i,
            steps=steps,
            ddqn=DDQNConfig(learning_starts=100),
        )
        for i in range(members)
    ]
    start, cpu = time.perf_counter(), time.process_time()
    train_population(runs)
    cpu = time.process_time() - cpu
    return members * steps / (time.perf_counter() - start), cpu / (members * steps)


def sb3_steps_per_second(steps: int, _: int = 0) -> float:
    """Stable-Baselines3 DQN, same network, batch and update schedule, on the copilot env."""
    return _sb3(steps)[0]


def sb3_cpu_per_step(steps: int) -> float:
    """CPU seconds (``time.process_time``) per step of SB3's DQN."""
    return _sb3(steps)[1]


def _sb3(steps: int) -> tuple[float, float]:
    import torch
    from stable_baselines3 import DQN

    from iasa.copilot_env import CopilotLunarLander

    torch.set_num_threads(1)
    env = CopilotLunarLander(pilot="laggy", method="penalty", penalty=0.1)
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        buffer_size=50_000,
        learning_starts=100,
        batch_size=32,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=1500,
        exploration_fraction=0.1,
        exploration_final_eps=0.02,
        max_grad_norm=10,
        policy_kwargs={"net_arch": [64, 64]},
        seed=SEED,
        device="cpu",
    )
    start, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    cpu = time.process_time() - cpu
    return steps / (time.perf_counter() - start), cpu / steps


def in_processes(function, processes: int, steps: int, size: int) -> float:
    """Aggregate rate of ``function`` run in ``processes`` processes side by side."""
    if processes == 1:
        return function(steps, size)
    context = mp.get_context("spawn")
    with context.Pool(processes) as pool:
        start = time.perf_counter()
        pool.starmap(_timed, [(function, steps, size, i) for i in range(processes)])
        elapsed = time.perf_counter() - start
    return processes * _work(function, steps, size) / elapsed


def _work(function, steps: int, size: int) -> int:
    return steps * size if function is trainer_steps_per_second else steps


def _timed(function, steps: int, size: int, index: int) -> float:
    import torch

    torch.set_num_threads(1)
    if function is trainer_steps_per_second:
        return function(steps, size, first_seed=index * size)
    return function(steps, size)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="smaller budgets")
    parser.add_argument("--members", type=int, default=64, help="copilots per process")
    parser.add_argument(
        "--only", choices=("dqn", "sac"), default=None, help="measure only these rows"
    )
    parser.add_argument(
        "--solo-pairs",
        type=int,
        default=3,
        help="one-copilot CPU comparisons, each SB3 then ours, side by side (median reported)",
    )
    args = parser.parse_args()
    if args.solo_pairs < 1:
        parser.error(f"--solo-pairs: {args.solo_pairs} is not allowed; it must be at least 1")
    if args.only != "sac":
        dqn_rows(args.quick, args.members, args.solo_pairs)
    if args.only != "dqn":
        from sac_throughput import compare  # benchmarks/ is on the path of its scripts

        print()
        compare(args.quick)


def solo_measurements(steps: int, pairs: int) -> list[tuple[float, float, float]]:
    """``pairs`` measurements of SB3's steps/s and its and our CPU seconds per step of one
    copilot, each pair run back to back so that both meet the machine in the same state."""
    return [(*_sb3(steps), trainer_cpu_per_step(steps)) for _ in range(pairs)]


def dqn_rows(quick: bool, members: int, solo_pairs: int = 3) -> None:
    """The environment, our Double DQN trainer and SB3's DQN, with their ratios."""
    env_steps = 20_000 if quick else 60_000
    train_steps = 3_000 if quick else 6_000
    sb3_steps = 3_000 if quick else 6_000

    import torch

    torch.set_num_threads(1)
    print(f"# throughput on this machine ({mp.cpu_count()} cores), steps per second")
    bare = bare_env_steps_per_second(env_steps)
    bare2 = in_processes(bare_env_steps_per_second, 2, env_steps, 0)
    single = copilot_batch_steps_per_second(env_steps // 4, 1)
    batch = copilot_batch_steps_per_second(env_steps, 64)
    print(f"bare LunarLander-v3, one env, one process     {bare:10,.0f}")
    print(f"bare LunarLander-v3, two processes            {bare2:10,.0f}")
    print(
        f"copilot env (laggy pilot), one env            {single:10,.0f}"
        f"   cost x{bare / single:.2f} of bare per step"
    )
    print(
        f"copilot env (laggy pilot), batch of 64        {batch:10,.0f}"
        f"   cost x{bare / batch:.2f} of bare per step"
    )
    first_sb3 = _sb3(sb3_steps)[0]
    print(f"SB3 DQN on the copilot env, one process       {first_sb3:10,.0f}")
    ours1 = trainer_steps_per_second(train_steps, members)
    print(f"ours, population of {members}, one process       {ours1:10,.0f}")
    ours2 = in_processes(trainer_steps_per_second, 2, train_steps, members)
    print(f"ours, 2 processes x {members} copilots             {ours2:10,.0f}")
    pairs = solo_measurements(sb3_steps, solo_pairs)
    for k, (_, theirs, ours) in enumerate(pairs):
        print(
            f"CPU per step, one copilot alone (pair {k + 1}): ours {ours * 1e3:.3f} ms, "
            f"SB3 {theirs * 1e3:.3f} ms, x{theirs / ours:.2f}"
        )
    ratios = sorted(theirs / ours for _, theirs, ours in pairs)
    # SB3's rate, the reference of the population ratios, as the median of every run of it
    # (one 6,000-step run read 602-897 steps/s in runs of this script on one day)
    sb3_rates = [first_sb3, *(rate for rate, _, _ in pairs)]
    sb3 = float(np.median(sb3_rates))
    shown = ", ".join(f"{rate:,.0f}" for rate in sb3_rates)
    print(f"SB3 DQN, median of {len(sb3_rates)} runs (steps/s)        {sb3:10,.0f}   ({shown})")
    print()
    print(f"ours (1 core)  / bare env (1 core):     {ours1 / bare:.2f}   (goal >= 0.35)")
    print(f"ours (2 cores) / SB3 DQN (1 core):      x{ours2 / sb3:.1f}   (goal >= 30)")
    print(f"ours (2 cores) / bare env (2 cores):    {ours2 / bare2:.2f}")
    print(f"ours (1 core)  / SB3 DQN (1 core):      x{ours1 / sb3:.1f}")
    print(
        f"one copilot, SB3 CPU / ours CPU:        x{float(np.median(ratios)):.1f}   (goal >= 3;"
        f" median of {len(ratios)} pairs, lowest x{ratios[0]:.2f})"
    )
    print("(ours and SB3 both start updating after 100 steps, then update once per step)")


if __name__ == "__main__":
    main()
