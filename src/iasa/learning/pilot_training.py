"""Train the optimal pilot: Double DQN flying alone on the full state, best checkpoint kept."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.learning.population import TrainResult, evaluate_members
from iasa.learning.runner import ProgressFn, train_runs
from iasa.models import save_model
from iasa.rollout import summarize
from iasa.seeding import EVAL_SEED


def pilot_runs(
    pad: str,
    seeds: list[int],
    steps: int,
    eval_every: int,
    eval_episodes: int,
    ddqn: DDQNConfig | None = None,
) -> list[RunConfig]:
    """One pilot-training run per seed."""
    return [
        RunConfig(
            pilot=None,
            intervention=None,
            seed=seed,
            steps=steps,
            pad=pad,
            ddqn=ddqn or DDQNConfig(),
            eval_every=eval_every,
            eval_episodes=eval_episodes,
        )
        for seed in seeds
    ]


def score_pilot(result: TrainResult, episodes: int = 100, seed: int = EVAL_SEED) -> dict[str, Any]:
    """Greedy evaluation of a trained pilot's kept weights on fresh episodes."""
    network = StackedMLP.from_states([result.state])
    table = evaluate_members(network, [result.run], np.zeros(1), episodes, seed, envs_per_member=8)
    summary = summarize(table)
    return {
        "episodes": episodes,
        "first_episode_seed": seed,
        "mean_return": summary["return"],
        "success_rate": summary["success"],
        "off_pad_rate": summary["off_pad"],
        "crash_rate": summary["crash"],
        "timeout_rate": summary["timeout"],
    }


def train_pilots(
    pad: str,
    seeds: list[int],
    steps: int,
    out: str | Path,
    eval_every: int = 25_000,
    eval_episodes: int = 20,
    workers: int = 2,
    progress: ProgressFn | None = None,
    command: str = "",
) -> tuple[TrainResult, dict[str, Any]]:
    """Train one pilot per seed, keep each one's best checkpoint, and save the best overall.

    The best pilot (by its checkpoint-selection evaluation) is scored on fresh
    episodes and written to ``out/best`` with the score and the command.
    """
    runs = pilot_runs(pad, seeds, steps, eval_every, eval_episodes)
    results = train_runs(runs, out, workers, progress)
    best = max(
        results,
        key=lambda r: (
            r.best_eval_penalised_return
            if r.best_eval_penalised_return is not None
            else r.curve["return"].tail(100).mean()
        ),
    )
    score = score_pilot(best)
    score["selected_from_seeds"] = seeds
    score["selected_seed"] = best.run.seed
    score["checkpoint_step"] = best.checkpoint_step
    save_model(Path(out) / "best", best.run, best.state, 0.0, score, {"command": command})
    return best, score
