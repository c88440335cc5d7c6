"""Train a population of Double DQN copilots (or pilots) in one batched computation.

``train_population(runs)`` steps one environment per member side by side,
calls the pilot once per step for all members, acts with one forward pass for
all members and updates all members with one forward/backward. Each member's
random streams (weights, exploration, replay sampling, environment, pilot)
derive from its own seed alone, so a member trains the same whatever else
trains beside it. ``train(run)`` is the population of one.
"""

from __future__ import annotations

import ctypes
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import torch

from iasa.actions import NUM_ACTIONS
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig, decide
from iasa.learning.checkpoint import ADAPTIVE_CHECKPOINTS, BestTrainingMean, keep_near_target
from iasa.learning.config import RunConfig
from iasa.learning.ddqn import PopulationLearner
from iasa.learning.policy import PopulationPolicy, greedy_actions
from iasa.learning.replay import PopulationReplay
from iasa.rollout import EPISODE_METRICS, episode_metrics, run_episodes
from iasa.seeding import member_rng, member_seed

# greedy_rate: share of the episode's steps where the greedy choice would have
# intervened (what the deployed copilot does), exploration aside
CURVE_COLUMNS = ("step", "episode", *EPISODE_METRICS, "greedy_rate", "epsilon", "penalty")
TRAINING_EVAL_SEED = 2_000_000  # episodes used to pick the best checkpoint
# an adaptive copilot kept by evaluation: its greedy episodes this often, this many
ADAPTIVE_EVAL_EVERY = 10_000
ADAPTIVE_EVAL_EPISODES = 20
_EXPLORE_CHUNK = 1024
_TRIM_EVERY = 1_000  # steps between returns of freed heap memory to the OS


def _glibc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL("libc.so.6")
        return libc if hasattr(libc, "malloc_trim") else None
    except OSError:  # not glibc (macOS, musl): nothing to do
        return None


_LIBC = _glibc()


def release_freed_memory() -> None:
    """Give freed heap memory back to the OS.

    glibc keeps what the training loop's temporaries free: a quick-preset
    worker of 36 copilots grew to 7.9 GB, and in a 36-copilot test the process
    held 942 MB after 1,000 steps, 628 MB after ``malloc_trim``; trimming every
    1,000 steps keeps it there (a fraction of a millisecond per call).
    """
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


@dataclass
class TrainResult:
    """What one member's training produced."""

    run: RunConfig
    state: dict[str, np.ndarray]  # the kept weights (see :mod:`iasa.learning.checkpoint`)
    penalty: float  # lambda in force when the kept weights were taken (adaptive: learned)
    curve: pd.DataFrame  # one row per training episode
    evaluations: pd.DataFrame  # one row per periodic evaluation (may be empty)
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)  # checkpoint, checkpoint_step

    @property
    def best_eval_return(self) -> float | None:
        if self.evaluations.empty:
            return None
        return float(self.evaluations["return"].max())


def env_seed(seed: int) -> int:
    """The seed of a member's first training episode (later ones continue its stream)."""
    return member_seed(seed, "env") % (2**31)


def check_population(runs: list[RunConfig]) -> None:
    """Raise unless all runs can share one batched population."""
    if not runs:
        raise ConfigError("runs: an empty population cannot be trained")
    keys = {run.population_key() for run in runs}
    if len(keys) > 1:
        raise ConfigError("runs: a population needs the same pad, method, steps and DDQN settings")


def make_batch(
    runs: list[RunConfig], envs_per_member: int = 1, adapt: bool = False
) -> CopilotBatch:
    """The environments of a population: ``envs_per_member`` consecutive envs per member."""
    first = runs[0]
    if first.intervention is not None:
        configs = [run.intervention for run in runs for _ in range(envs_per_member)]
    else:  # a pilot flies alone: its action is always executed, never charged
        configs = InterventionConfig(method="tolerance", alpha=0.0)
    pilots = [run.pilot for run in runs for _ in range(envs_per_member)]
    return CopilotBatch(
        len(runs) * envs_per_member,
        pilots if first.pilot is not None else None,
        configs,
        pad=first.pad,
        pilot_params=dict(first.pilot_params) or None,
        adapt_penalty=adapt,
    )


def tolerance_alphas(runs: list[RunConfig]) -> np.ndarray | None:
    """Each member's alpha when the method is tolerance, else ``None``."""
    if runs[0].method != "tolerance":
        return None
    return np.array([run.intervention.alpha for run in runs])


class _Exploration:
    """Per-member epsilon-greedy draws, made in chunks from each member's own stream."""

    def __init__(self, seeds: list[int]) -> None:
        self.rngs = [member_rng(seed, "explore") for seed in seeds]
        self.buffer = np.empty((len(seeds), 0, 2))

    def draws(self) -> tuple[np.ndarray, np.ndarray]:
        if self.buffer.shape[1] == 0:
            self.buffer = np.stack([rng.random((_EXPLORE_CHUNK, 2)) for rng in self.rngs])
        step, self.buffer = self.buffer[:, 0], self.buffer[:, 1:]
        return step[:, 0], (step[:, 1] * NUM_ACTIONS).astype(np.int64)


def evaluate_members(
    network: torch.nn.Module,
    runs: list[RunConfig],
    penalty: np.ndarray,
    episodes: int,
    seed: int,
    envs_per_member: int = 4,
) -> pd.DataFrame:
    """Greedy episodes of every member (lambda frozen at ``penalty``); rows carry ``member``."""
    envs_per_member = max(1, min(envs_per_member, episodes))
    batch = make_batch(runs, envs_per_member, adapt=False)
    batch.rule.set_penalty(np.repeat(penalty, envs_per_member))
    policy = PopulationPolicy(network, envs_per_member, tolerance_alphas(runs))
    return run_episodes(batch, policy, episodes, seed, groups=len(runs)).episodes


ProgressFn = Callable[[dict[str, Any]], None]
EpisodeFn = Callable[[int, dict[str, Any]], None]


def learning_penalty(
    batch_obs: torch.Tensor, penalty: np.ndarray, conditioned: bool
) -> torch.Tensor:
    """The lambda each sampled transition is learned with, broadcastable to ``[P, B]``.

    A conditioned copilot learns each transition with the lambda it observed
    then (its last input); otherwise every member's lambda in force now.
    """
    if conditioned:  # the inverse of iasa.copilot_env.penalty_feature
        return torch.pow(10.0, batch_obs[:, :, -1])
    return torch.from_numpy(penalty.astype(np.float32))[:, None]


def train_population(
    runs: list[RunConfig],
    progress: ProgressFn | None = None,
    on_episode: EpisodeFn | None = None,
    progress_every: int = 1000,
    alternative_checkpoints: bool = False,
) -> list[TrainResult]:
    """Train every run of a compatible population at once; one result per run, in order.

    ``progress`` receives a summary every ``progress_every`` steps;
    ``on_episode(member, row)`` each finished training episode. With
    ``alternative_checkpoints`` an adaptive run also returns, in
    ``extra["checkpoints"]``, the weights and lambda every rule of
    :data:`ADAPTIVE_CHECKPOINTS` would keep (to compare them).
    """
    check_population(runs)
    torch.set_num_threads(1)
    started = time.perf_counter()
    first = runs[0]
    config, steps = first.ddqn, first.steps
    seeds = [run.seed for run in runs]
    members = len(runs)

    batch = make_batch(runs)
    conditioned = batch.rule.conditioned
    if conditioned:
        batch.rule.sample_penalties([member_rng(seed, "penalty") for seed in seeds])
    obs_size = batch.observation_space.shape[0]
    learner = PopulationLearner([obs_size, *config.hidden, NUM_ACTIONS], seeds, config)
    replay = PopulationReplay(config.buffer_size, obs_size, seeds, config.batch_size)
    exploration = _Exploration(seeds)
    alpha = tolerance_alphas(runs)
    explores = np.ones(members, dtype=bool)
    if alpha is not None and not config.tolerance_exploration:
        explores = alpha == 0.0

    obs = batch.reset([env_seed(seed) for seed in seeds])
    returns = np.zeros(members)
    raw_returns = np.zeros(members)
    episode_counts = np.zeros(members, dtype=np.int64)
    curves: list[list[dict[str, Any]]] = [[] for _ in runs]
    evaluations: list[list[dict[str, Any]]] = [[] for _ in runs]
    best_states = [None] * members
    best_returns = np.full(members, -np.inf)
    best_steps: list[int | None] = [None] * members
    best_penalties = np.zeros(members)
    targets = None
    if first.method == "adaptive":
        targets = np.array([run.intervention.target_rate for run in runs])
    eval_every, eval_episodes = first.eval_every, first.eval_episodes
    if targets is not None and config.adaptive_checkpoint == "evaluation" and not eval_every:
        eval_every, eval_episodes = ADAPTIVE_EVAL_EVERY, ADAPTIVE_EVAL_EPISODES
    window = 0 if eval_every else config.checkpoint_window
    kept = BestTrainingMean(window, members, targets, config.adaptive_checkpoint)
    compared = ADAPTIVE_CHECKPOINTS if alternative_checkpoints and targets is not None else ()
    alternatives = {
        rule: BestTrainingMean(config.checkpoint_window, members, targets, rule)
        for rule in compared
        if rule != "evaluation"
    }
    closest = np.full(members, np.inf)  # adaptive: distance of the evaluation kept to the target
    greedy_counts = np.zeros(members, dtype=np.int64)
    recent: deque[dict[str, Any]] = deque(maxlen=max(20, members))  # for progress

    for step in range(steps):
        epsilon = config.epsilon(step, steps)
        settled = config.settled(step, steps)
        q = learner.q_values(torch.from_numpy(obs).unsqueeze(1)).squeeze(1).numpy()
        greedy = greedy_actions(q, batch.pilot_actions, alpha)
        greedy_intervened = decide(
            greedy, batch.pilot_actions, batch.rule.budget_left, batch.rule.method
        ).intervened
        greedy_counts += greedy_intervened
        explore_u, random_actions = exploration.draws()
        actions = np.where(explores & (explore_u < epsilon), random_actions, greedy)
        reward, terminated, truncated, info = batch.step(actions)
        next_obs = batch.observations()
        replay.add(obs, actions, info["raw_reward"], info["charged"], next_obs, terminated)
        returns += reward
        raw_returns += info["raw_reward"]
        done = np.flatnonzero(terminated | truncated)
        for index in done:
            row = {
                "step": step + 1,
                "episode": int(episode_counts[index]),
                **episode_metrics(batch, info, index, returns, raw_returns),
                "greedy_rate": float(greedy_counts[index] / batch.episode_steps[index]),
                "epsilon": epsilon,
                "penalty": float(batch.rule.penalty[index]),
            }
            curves[index].append(row)
            recent.append(row)
            kept.on_episode(int(index), row, learner.online, row["penalty"])
            for alternative in alternatives.values():
                alternative.on_episode(int(index), row, learner.online, row["penalty"])
            if on_episode is not None:
                on_episode(int(index), row)
            episode_counts[index] += 1
            returns[index] = raw_returns[index] = 0.0
            # the episode-level dual rules step on the episode just finished
            batch.rule.end_episode(
                int(index), int(greedy_counts[index]), int(batch.episode_steps[index]), settled
            )
            greedy_counts[index] = 0
            batch.reset_one(int(index))
        if len(done):
            batch.observe_pilot(done)
            next_obs = batch.observations()
        obs = next_obs

        if step >= config.learning_starts and step % config.train_freq == 0:
            sample = replay.sample()
            learner.update(sample, learning_penalty(sample.obs, batch.rule.penalty, conditioned))
        # the dual step follows the policy update
        batch.rule.adapt(info["intervened"], greedy_intervened, settled)
        if (step + 1) % config.target_update == 0:
            learner.sync_target()
        if (step + 1) % _TRIM_EVERY == 0:
            release_freed_memory()

        if eval_every and (step + 1) % eval_every == 0:
            table = evaluate_members(
                learner.online, runs, batch.rule.penalty, eval_episodes, TRAINING_EVAL_SEED
            )
            means = table.groupby("member")[["return", "intervention_rate"]].mean()
            success = table.assign(s=table["outcome"] == "success").groupby("member")["s"].mean()
            for index in range(members):
                mean_return = float(means.loc[index, "return"])
                evaluations[index].append(
                    {
                        "step": step + 1,
                        "return": mean_return,
                        "intervention_rate": float(means.loc[index, "intervention_rate"]),
                        "success": float(success.loc[index]),
                    }
                )
                if targets is not None:  # adaptive: the best return near the target rate
                    distance = abs(means.loc[index, "intervention_rate"] - targets[index])
                    keep, best, closest[index] = keep_near_target(
                        mean_return, distance, best_returns[index], closest[index]
                    )
                else:
                    keep, best = mean_return > best_returns[index], mean_return
                if keep:
                    best_returns[index] = best
                    best_states[index] = learner.online.member_state(index)
                    best_steps[index] = step + 1
                    best_penalties[index] = batch.rule.penalty[index]

        if progress is not None and ((step + 1) % progress_every == 0 or step + 1 == steps):
            latest = list(recent)
            progress(
                {
                    "step": step + 1,
                    "steps": steps,
                    "members": members,
                    "return": np.mean([r["return"] for r in latest]) if latest else float("nan"),
                    "intervention_rate": (
                        np.mean([r["intervention_rate"] for r in latest])
                        if latest
                        else float("nan")
                    ),
                    "penalty": float(batch.rule.penalty.mean()),
                    "epsilon": epsilon,
                }
            )

    seconds = time.perf_counter() - started
    results = []
    for index, run in enumerate(runs):
        if best_states[index] is not None:
            rule, state, step_kept = "evaluation", best_states[index], best_steps[index]
            penalty = float(best_penalties[index])
        elif kept.states[index] is not None:
            rule, state, step_kept = "training-mean", kept.states[index], kept.steps[index]
            penalty = kept.penalties[index]
        else:  # no full window of episodes (or none within the target): the final weights
            rule, state, step_kept = "final", learner.online.member_state(index), steps
            penalty = float(batch.rule.penalty[index])
        extra: dict[str, Any] = {"checkpoint": rule, "checkpoint_step": step_kept}
        if compared:
            final = (learner.online.member_state(index), float(batch.rule.penalty[index]), steps)
            extra["checkpoints"] = {
                name: (
                    (alt.states[index], alt.penalties[index], alt.steps[index])
                    if alt.states[index] is not None
                    else final
                )
                for name, alt in alternatives.items()
            }
            if eval_every:
                extra["checkpoints"]["evaluation"] = (state, penalty, step_kept)
        results.append(
            TrainResult(
                run=run,
                state=state,
                penalty=penalty,
                curve=pd.DataFrame(curves[index], columns=list(CURVE_COLUMNS)),
                evaluations=pd.DataFrame(evaluations[index]),
                seconds=seconds,
                extra=extra,
            )
        )
    return results


def train(run: RunConfig, **kwargs: Any) -> TrainResult:
    """Train one copilot (the population of one)."""
    return train_population([run], **kwargs)[0]
