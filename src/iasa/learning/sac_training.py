"""Train a population of SAC copilots on the continuous lander, one environment per member.

``train_sac_population(config, interventions, seeds, steps)`` is a function of
its settings and seeds: member ``i`` flies its own
:class:`~iasa.continuous_env.ContinuousCopilotBatch` environment (first episode
seeded from its seed's ``"env"`` stream, as the Double DQN trainer does),
takes uniformly random actions (its ``"sac-warmup"`` stream) for
``learning_starts`` steps, then samples from its policy, and after
``learning_starts`` makes one SAC update per ``train_freq`` steps. Every
member's streams derive from its own seed, so it trains as it would alone.

Methods: ``penalty`` (a fixed lambda per member), ``budget`` (the budget
is the environment's; attempts after it is spent cost ``exhausted_penalty``)
and ``adaptive``: lambda moves by the run's dual rule after each step's update
and at the end of each episode, exactly as for Double DQN copilots, on the
*greedy* interventions (whether the deterministic action's gate would have been
open: what the deployed copilot does); exploration has *settled* once the
uniformly random warm-up steps are over. Members of several methods whose
inputs have one size share a population. The tolerance gate is not wired in yet.

:func:`train_continuous_population` is the same for ``RunConfig(actions="continuous")``
runs, returning the Double DQN trainer's :class:`TrainResult` (how ``iasa train``
and sweeps train them, see :mod:`iasa.learning.runner`).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch

from iasa.continuous_env import ContinuousCopilotBatch
from iasa.errors import ConfigError, TrainingDivergedError, check_whole
from iasa.interventions import InterventionConfig
from iasa.learning.config import RunConfig
from iasa.learning.continuous_replay import ContinuousReplay
from iasa.learning.population import TrainResult, check_population, env_seed, non_finite_lambda
from iasa.learning.sac import MemberDraws, PopulationSAC
from iasa.learning.sac_config import SACConfig, check_sac_method
from iasa.rollout import episode_metrics
from iasa.schema import EPISODE_METRICS

#: One row per training episode.
SAC_CURVE_COLUMNS = ("step", "episode", *EPISODE_METRICS, "greedy_rate", "penalty", "alpha")
WEIGHTS_CHECK_EVERY = 1000  # steps between checks that every weight is finite
PROGRESS_EVERY = 1000  # steps between progress summaries

#: ``progress(info)``: a summary of the latest episodes (as :func:`train_population`'s)
ProgressFn = Callable[[dict[str, Any]], None]
#: ``on_episode(member, row)``: a finished training episode's curve row
EpisodeFn = Callable[[int, dict[str, Any]], None]


@dataclass
class SACResult:
    """What one member's training produced."""

    seed: int
    intervention: InterventionConfig
    state: dict[str, np.ndarray]  # final weights (:meth:`PopulationSAC.member_state`)
    penalty: float  # the lambda it learned with (budget: the exhausted penalty)
    curve: pd.DataFrame  # one row per training episode (:data:`SAC_CURVE_COLUMNS`)
    seconds: float  # the whole population's training time


def check_sac_population(interventions: list[InterventionConfig], seeds: list[int]) -> None:
    """Raise unless these members can train together with :func:`train_sac_population`."""
    if not seeds:
        raise ConfigError("seeds: an empty population cannot be trained")
    if len(interventions) != len(seeds):
        raise ConfigError(f"interventions: {len(interventions)} for {len(seeds)} seeds")
    for seed in seeds:
        check_whole("seed", seed, 0)
    for intervention in interventions:
        check_sac_method(intervention)


def train_sac_population(
    config: SACConfig,
    interventions: list[InterventionConfig],
    seeds: list[int],
    steps: int,
    pilot: str | list[str] = "laggy",
    pad: str | list[str] = "center",
    pilot_params: dict | None = None,
    progress: ProgressFn | None = None,
    on_episode: EpisodeFn | None = None,
) -> list[SACResult]:
    """Train one SAC copilot per ``(intervention, seed)`` for ``steps`` steps, all at once;
    one result per member, in order, with its final weights and its episode curve.

    ``progress`` receives a summary every :data:`PROGRESS_EVERY` steps and at the end;
    ``on_episode(member, row)`` each finished episode's curve row. Neither changes
    what is trained."""
    check_sac_population(interventions, seeds)
    steps = check_whole("steps", steps, 1)
    torch.set_num_threads(1)  # small matrices: intra-op threads only synchronise
    started = time.perf_counter()
    members = len(seeds)
    batch = ContinuousCopilotBatch(
        members, pilot, interventions, pad=pad, pilot_params=pilot_params, adapt_penalty=False
    )
    obs_size = batch.observation_space.shape[0]
    action_size = batch.action_space.shape[0]
    learner = PopulationSAC(obs_size, action_size, seeds, config)
    replay = ContinuousReplay(config.buffer_size, obs_size, action_size, seeds, config.batch_size)
    warmup = MemberDraws(seeds, "sac-warmup", kind="uniform")
    obs = batch.reset([env_seed(seed) for seed in seeds])
    returns, penalised_returns = np.zeros(members), np.zeros(members)
    episodes = np.zeros(members, dtype=np.int64)
    curves: list[list[dict]] = [[] for _ in seeds]
    recent: deque[dict[str, Any]] = deque(maxlen=max(20, members))
    greedy_counts = np.zeros(members, dtype=np.int64)  # deterministic gate open, per episode
    adaptive = batch.rule.dual is not None
    for step in range(steps):
        settled = step >= config.learning_starts
        if not settled:
            actions = warmup.draw(action_size).numpy()
        # the greedy gate every step; during the warm-up only that (no noise is drawn)
        acted, gate = learner.act_and_gate(
            torch.from_numpy(obs).unsqueeze(1), deterministic=not settled
        )
        greedy = gate[:, 0].numpy()
        if settled:
            actions = acted[:, 0].numpy()
        reward, terminated, truncated, info = batch.step(actions)
        next_obs = batch.observations()
        replay.add(
            obs, info["copilot_action"], info["raw_reward"], info["charged"], next_obs, terminated
        )
        returns += info["raw_reward"]
        penalised_returns += reward
        greedy_counts += greedy
        done = np.flatnonzero(terminated | truncated)
        for index in done:
            episode_steps = int(batch.episode_steps[index])
            row = {
                "step": step + 1,
                "episode": int(episodes[index]),
                **episode_metrics(batch, info, int(index), penalised_returns, returns),
                "greedy_rate": float(greedy_counts[index] / episode_steps),
                "penalty": float(batch.rule.penalty[index]),
                "alpha": float(learner.alpha[index]),
            }
            curves[index].append(row)
            recent.append(row)
            if on_episode is not None:
                on_episode(int(index), row)
            episodes[index] += 1
            returns[index] = penalised_returns[index] = 0.0
            # the episode-level dual rules step on the episode just finished
            batch.rule.end_episode(int(index), int(greedy_counts[index]), episode_steps, settled)
            greedy_counts[index] = 0
            batch.reset_one(int(index))
        if len(done):
            batch.observe_pilot(done)
            next_obs = batch.observations()
        obs = next_obs
        if step >= config.learning_starts and step % config.train_freq == 0:
            penalty = torch.from_numpy(batch.rule.penalty.astype(np.float32))
            losses = learner.update(replay.sample(), penalty)
            _stop_if(learner.non_finite(losses), step, steps, seeds)
        if adaptive:  # after the policy update, as for Double DQN copilots
            batch.rule.adapt(info["intervened"], greedy, settled)
            _stop_if(non_finite_lambda(batch.rule.penalty), step, steps, seeds)
        if (step + 1) % WEIGHTS_CHECK_EVERY == 0 or step + 1 == steps:
            _stop_if(learner.non_finite_weights(), step, steps, seeds)
        if progress is not None and ((step + 1) % PROGRESS_EVERY == 0 or step + 1 == steps):
            progress(_summary(step + 1, steps, members, recent, batch.rule.penalty))
    seconds = time.perf_counter() - started
    return [
        SACResult(
            seed=seed,
            intervention=interventions[index],
            state=learner.member_state(index),
            penalty=float(batch.rule.penalty[index]),
            curve=pd.DataFrame(curves[index], columns=list(SAC_CURVE_COLUMNS)),
            seconds=seconds,
        )
        for index, seed in enumerate(seeds)
    ]


def _stop_if(found: tuple[str, int] | None, step: int, steps: int, seeds: list[int]) -> None:
    """Raise :class:`TrainingDivergedError` for ``found`` (what, member), if anything was."""
    if found is None:
        return
    what, member = found
    raise TrainingDivergedError(
        f"SAC member {member} (seed {seeds[member]}): its {what} is not finite (NaN or "
        f"infinity) at step {step + 1} of {steps}; training stopped; lower the learning rate"
    )


def _summary(
    step: int, steps: int, members: int, recent: deque[dict[str, Any]], penalty: np.ndarray
) -> dict[str, Any]:
    """A progress summary, with the keys of the Double DQN trainer's."""

    def mean(key: str) -> float:
        return float(np.mean([row[key] for row in recent])) if recent else float("nan")

    return {
        "step": step,
        "steps": steps,
        "members": members,
        "return": mean("return"),
        "intervention_rate": mean("intervention_rate"),
        "penalty": float(np.mean(penalty)),
        "alpha": mean("alpha"),
    }


def train_continuous_population(
    runs: list[RunConfig],
    progress: ProgressFn | None = None,
    on_episode: EpisodeFn | None = None,
) -> list[TrainResult]:
    """Train compatible continuous runs (one population) with :func:`train_sac_population`;
    one :class:`TrainResult` per run, in order, as the Double DQN trainer's: the final
    weights (checkpoint ``"final"`` at the last step), no periodic evaluations."""
    check_population(runs)
    first = runs[0]
    if first.actions != "continuous":
        raise ConfigError(f"actions: {first.actions!r} runs are trained by train_population")
    trained = train_sac_population(
        first.sac,
        [run.intervention for run in runs],
        [run.seed for run in runs],
        first.steps,
        pilot=[run.pilot for run in runs],
        pad=[run.pad for run in runs],
        pilot_params=dict(first.pilot_params) or None,
        progress=progress,
        on_episode=on_episode,
    )
    return [
        TrainResult(
            run=run,
            state=result.state,
            penalty=result.penalty,
            curve=result.curve,
            evaluations=pd.DataFrame(),
            seconds=result.seconds,
            checkpoint="final",
            checkpoint_step=run.steps,
        )
        for run, result in zip(runs, trained, strict=True)
    ]
