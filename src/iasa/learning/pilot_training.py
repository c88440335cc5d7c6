"""Train the optimal pilot: an agent flying alone on the full state.

:func:`train_pilots`: Double DQN (six discrete actions), best checkpoint kept.
:func:`train_continuous_pilots`: SAC (``[main, lateral]`` commands) on the continuous
lander, the seeds trained at once as one population
(:func:`~iasa.learning.sac_training.train_sac_population` with ``pilot=None``), each
seed's best periodic greedy evaluation kept (as the Double DQN pilots'), the best seed
picked on held-out episodes; its model is what the
continuous ``optimal`` pilot flies (:func:`iasa.pilot_factory.load_continuous_pilot`).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from iasa import __version__
from iasa.continuous_env import ContinuousCopilotBatch
from iasa.errors import ConfigError, check_choice, check_whole
from iasa.interventions import InterventionConfig
from iasa.io import check_writable, write_files, write_text_atomic
from iasa.lander import PAD_MODES
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.continuous_policy import DeterministicActorPolicy
from iasa.learning.network import StackedMLP, layer_sizes
from iasa.learning.population import TrainResult, evaluate_members
from iasa.learning.runner import ProgressFn, train_runs
from iasa.learning.sac_config import SACConfig
from iasa.learning.sac_training import ProgressFn as SACProgressFn
from iasa.learning.sac_training import train_sac_population
from iasa.models import (
    COMMAND_NAMES,
    FORMAT,
    FORMAT_VERSION,
    model_files,
    observation_layout,
    save_model,
)
from iasa.pilots import group_pilots
from iasa.rollout import gate_closed, run_episodes, summarize
from iasa.seeding import EVAL_SEED, TRAINING_EVAL_SEED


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
    return _score(table, episodes, seed)


def _score(table: pd.DataFrame, episodes: int, seed: int) -> dict[str, Any]:
    """A pilot's score: the means of its evaluation episodes (seeds ``seed + k``)."""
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


def continuous_pilot_meta(
    pad: str,
    seed: int,
    steps: int,
    sac: SACConfig,
    state: dict[str, np.ndarray],
    score: dict[str, Any],
    command: str = "",
) -> dict[str, Any]:
    """The sidecar of a continuous (SAC) pilot: the model format's keys, ``kind`` pilot,
    ``actions`` continuous, its ``[main, lateral]`` outputs, and how it was trained
    (``training``: seed, steps, SAC settings) in place of a copilot's ``run``."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "kind": "pilot",
        "actions": "continuous",
        "action_names": list(COMMAND_NAMES),
        "pad": pad,
        "method": "pilot",
        "pilot": None,
        "observation": observation_layout(pad, None),
        "network": {
            "sizes": layer_sizes(state, "actor."),
            "activation": "relu",
            "output": "mean and log-std per action; deterministic action tanh(mean)",
        },
        "critic": {"sizes": layer_sizes(state, "q1."), "twins": 2},
        "training": {
            "seed": seed,
            "steps": steps,
            "sac": {**asdict(sac), "hidden": list(sac.hidden)},
        },
        "training_steps": steps,
        "score": score,
        "command": command,
    }


def save_continuous_pilot(
    folder: str | Path, meta: dict[str, Any], state: dict[str, np.ndarray]
) -> Path:
    """Write a continuous pilot's weights then its sidecar, atomically (as :func:`save_model`)."""
    return write_files(folder, model_files(meta, state))


def actor_weights(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A SAC member's actor weights as ``layers.{k}.*`` (a :class:`StackedMLP` member)."""
    prefix = "actor."
    return {k.removeprefix(prefix): v for k, v in state.items() if k.startswith(prefix)}


def score_continuous_pilots(
    states: list[dict[str, np.ndarray]],
    pad: str,
    episodes: int = 100,
    seed: int = EVAL_SEED,
    envs_per_member: int = 8,
) -> list[dict[str, Any]]:
    """Each SAC pilot's score flying alone, deterministically, on episodes ``seed + k``:
    as ``iasa evaluate`` scores a pilot (behind a copilot whose gate stays closed), all
    at once; a row's action does not depend on the batch, so each score is the one it
    gets alone, and the one its ``optimal`` pilot gets from ``iasa evaluate``."""
    from iasa.continuous_pilots import ContinuousPolicyPilot

    k = max(1, min(envs_per_member, episodes))
    members = [m for m in range(len(states)) for _ in range(k)]

    def build(member: int, count: int) -> ContinuousPolicyPilot:
        actor = StackedMLP.from_states([actor_weights(states[member])])
        return ContinuousPolicyPilot(DeterministicActorPolicy(actor).actions, count)

    batch = ContinuousCopilotBatch(
        len(members),
        group_pilots(members, build),
        InterventionConfig.pilot_alone(),
        pad=pad,
        adapt_penalty=False,
    )
    table = run_episodes(batch, gate_closed, episodes, seed, groups=len(states)).episodes
    return [_score(table[table["member"] == m], episodes, seed) for m in range(len(states))]


def train_continuous_pilots(
    pad: str,
    seeds: list[int],
    steps: int,
    out: str | Path,
    select_episodes: int = 20,
    sac: SACConfig | None = None,
    progress: SACProgressFn | None = None,
    command: str = "",
    eval_every: int = 25_000,
) -> tuple[int, dict[str, Any]]:
    """Train one SAC pilot per seed flying alone (all at once), keep each one's weights
    in ``out/s{seed}`` (with its training curve and evaluations), and save the best to
    ``out/best``.

    Every ``eval_every`` steps each pilot flies ``select_episodes`` greedy episodes on
    the held-out checkpoint-evaluation seeds and keeps the weights of its best
    evaluation, as the Double DQN pilots do (``eval_every=0``, or a run shorter than
    that: the final weights). The best seed is picked by mean return on those same
    episodes, then scored on 100 fresh ones (``iasa evaluate``'s); returns its seed and
    that score."""
    check_choice("pad", pad, PAD_MODES)
    check_whole("steps", steps, 1)
    check_whole("select_episodes", select_episodes, 1)
    check_whole("eval_every", eval_every, 0)
    if not seeds:
        raise ConfigError("seeds: give at least one seed")
    check_writable(out)
    sac = sac or SACConfig()
    trained = train_sac_population(
        sac,
        [InterventionConfig.pilot_alone()] * len(seeds),  # never charged: nothing intervenes
        seeds,
        steps,
        pilot=None,
        pad=pad,
        progress=progress,
        eval_every=eval_every,
        eval_episodes=select_episodes,
    )
    states = [result.state for result in trained]
    selection = score_continuous_pilots(states, pad, select_episodes, TRAINING_EVAL_SEED)
    for result, score in zip(trained, selection, strict=True):
        folder = Path(out) / f"s{result.seed}"
        score.update(checkpoint=result.checkpoint, checkpoint_step=result.checkpoint_step)
        meta = continuous_pilot_meta(pad, result.seed, steps, sac, result.state, score, command)
        save_continuous_pilot(folder, meta, result.state)
        # a pilot has no gate: the trainer's greedy_rate (its last output > 0) means nothing
        curve = result.curve.drop(columns="greedy_rate")
        write_text_atomic(folder / "curve.csv", curve.to_csv(index=False))
        if not result.evaluations.empty:
            write_text_atomic(folder / "evaluations.csv", result.evaluations.to_csv(index=False))
    best = max(range(len(seeds)), key=lambda m: selection[m]["mean_return"])
    score = score_continuous_pilots([states[best]], pad)[0]
    score["selected_from_seeds"] = list(seeds)
    score["selected_seed"] = seeds[best]
    score["selection_mean_returns"] = [round(s["mean_return"], 1) for s in selection]
    score["checkpoint"] = trained[best].checkpoint
    score["checkpoint_step"] = trained[best].checkpoint_step
    score["training_seconds"] = round(trained[best].seconds, 1)
    meta = continuous_pilot_meta(pad, seeds[best], steps, sac, states[best], score, command)
    save_continuous_pilot(Path(out) / "best", meta, states[best])
    return seeds[best], score
