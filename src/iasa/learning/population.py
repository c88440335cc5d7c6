"""Train a population of Double DQN copilots (or pilots) in one batched computation.

``train_population(runs)`` steps one environment per member side by side,
calls the pilot once per step for all members, acts with one forward pass for
all members and updates all members with one forward/backward. Each member's
random streams (weights, exploration, replay sampling, environment, pilot)
derive from its own seed alone, so a member trains the same whatever else
trains beside it. ``train(run)`` is the population of one.

The loop (:class:`TrainingLoop`) collects, learns and steps the dual variable;
which weights are kept, periodic evaluation, progress and logging are
callbacks (:mod:`iasa.learning.callbacks`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import torch

from iasa.actions import NUM_ACTIONS
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError, TrainingDivergedError
from iasa.interventions import InterventionConfig
from iasa.learning.callbacks import (
    Callback,
    CheckpointRule,
    EpisodeFn,
    EpisodeHook,
    EvaluationCheckpoint,
    Kept,
    MemoryTrim,
    ProgressFn,
    ProgressReport,
    TrainingMeanCheckpoint,
)
from iasa.learning.checkpoint import (
    ADAPTIVE_CHECKPOINTS,
    BestTrainingMean,
    evaluation_schedule,
)
from iasa.learning.config import RunConfig
from iasa.learning.ddqn import PopulationLearner
from iasa.learning.learning_terms import LearningTerms
from iasa.learning.policy import PopulationPolicy, greedy_actions, tolerance_alphas
from iasa.learning.replay import PopulationReplay
from iasa.learning.snapshot import SnapshotStore, resume_or_start, snapshot_on_interrupt
from iasa.rollout import episode_metrics, run_episodes
from iasa.schema import EPISODE_METRICS
from iasa.seeding import member_rng, member_seed

# greedy_rate: share of the episode's steps where the greedy choice would have
# intervened (what the deployed copilot does), exploration aside
CURVE_COLUMNS = ("step", "episode", *EPISODE_METRICS, "greedy_rate", "epsilon", "penalty")
_EXPLORE_CHUNK = 1024
# steps between checks that every weight is finite (a loss or gradient is checked each update)
WEIGHTS_CHECK_EVERY = 100


@dataclass
class TrainResult:
    """What one member's training produced."""

    run: RunConfig
    state: dict[str, np.ndarray]  # the kept weights (see :mod:`iasa.learning.checkpoint`)
    penalty: float  # lambda in force when the kept weights were taken (adaptive: learned)
    curve: pd.DataFrame  # one row per training episode
    evaluations: pd.DataFrame  # one row per periodic evaluation (may be empty)
    seconds: float
    checkpoint: str  # the rule that kept the weights: evaluation, training-mean or final
    checkpoint_step: int  # the step at which they were taken
    #: with ``alternative_checkpoints``: what every adaptive rule would have kept
    alternatives: dict[str, Kept] = field(default_factory=dict)
    reloaded: bool = False  # read back from a finished run's folder, not trained now
    resumed_at: tuple[int, ...] = ()  # steps at which training resumed from a snapshot

    def __post_init__(self) -> None:
        """A conditioned copilot learns no lambda: its ``penalty`` is its range's geometric
        middle (where the play dial starts; it is flown at the lambda it is given), not
        the one its training episode happened to draw when the weights were kept."""
        if self.run.conditioned:
            self.penalty = self.run.intervention.parameter

    @property
    def best_eval_penalised_return(self) -> float | None:
        """The mean return after penalties of the kept weights' evaluation: their second
        look's (an adaptive copilot's), else the best periodic evaluation's."""
        table = self.evaluations
        if table.empty:
            return None
        if "recheck" in table:
            second = table[table["recheck"].astype(bool) & (table["step"] == self.checkpoint_step)]
            if len(second):
                return float(second["penalised_return"].iloc[0])
            table = table[~table["recheck"].astype(bool)]
        return float(table["penalised_return"].max())


def env_seed(seed: int) -> int:
    """The seed of a member's first training episode (later ones continue its stream)."""
    return member_seed(seed, "env") % (2**31)


def check_population(runs: list[RunConfig]) -> None:
    """Raise unless all runs can share one batched population."""
    if not runs:
        raise ConfigError("runs: an empty population cannot be trained")
    keys = {run.population_key() for run in runs}
    if len(keys) > 1:
        raise ConfigError(
            "runs: a population needs the same steps, DDQN settings, checkpoint rule, "
            "input size (budget and conditioned copilots observe one number more, and so do "
            "random-pad copilots) and value heads (decompose)"
        )


def make_batch(
    runs: list[RunConfig], envs_per_member: int = 1, adapt: bool = False
) -> CopilotBatch:
    """The environments of a population: ``envs_per_member`` consecutive envs per member."""
    first = runs[0]
    if first.intervention is not None:
        configs = [run.intervention for run in runs for _ in range(envs_per_member)]
    else:  # a pilot flies alone: its action is always executed, never charged
        configs = InterventionConfig.pilot_alone()
    pilots = [run.pilot for run in runs for _ in range(envs_per_member)]
    return CopilotBatch(
        len(runs) * envs_per_member,
        pilots if first.pilot is not None else None,
        configs,
        pad=[run.pad for run in runs for _ in range(envs_per_member)],
        pilot_params=dict(first.pilot_params) or None,
        adapt_penalty=adapt,
    )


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


def evaluation_penalties(
    interventions: list[InterventionConfig | None], penalty: np.ndarray, envs_per_member: int
) -> np.ndarray:
    """Each evaluation lander's lambda, member by member ``[P * envs_per_member]``: a
    member's ``penalty`` now, but a conditioned member's the geometric middles of
    ``envs_per_member`` equal parts of its range on a log scale (0.01-100, 4 landers:
    0.03, 0.32, 3.2, 32), whatever lambda its training episode drew. So its evaluations
    are comparable with each other and stand for what it is trained on, every lambda
    of the range (at the lambda of the moment they would be a lottery: penalised
    returns at lambda 0.01 and 100 differ by hundreds)."""
    parts = (np.arange(envs_per_member) + 0.5) / envs_per_member
    rows = []
    for intervention, now in zip(interventions, penalty, strict=True):
        if intervention is not None and intervention.conditioned:  # None: a pilot alone
            low, high = intervention.penalty_range
            rows.append(low * (high / low) ** parts)
        else:
            rows.append(np.full(envs_per_member, now, dtype=float))
    return np.concatenate(rows)


def evaluate_members(
    network: torch.nn.Module,
    runs: list[RunConfig],
    penalty: np.ndarray,
    episodes: int,
    seed: int | np.ndarray,
    envs_per_member: int = 4,
) -> pd.DataFrame:
    """Greedy episodes of every member (lambda frozen at ``penalty``; a conditioned member
    at :func:`evaluation_penalties`); rows carry ``member``."""
    envs_per_member = max(1, min(envs_per_member, episodes))
    batch = make_batch(runs, envs_per_member, adapt=False)
    interventions = [run.intervention for run in runs]
    batch.rule.set_penalty(evaluation_penalties(interventions, penalty, envs_per_member))
    policy = PopulationPolicy.of_runs(network, runs, envs_per_member)
    return run_episodes(batch, policy, episodes, seed, groups=len(runs)).episodes


def non_finite_lambda(penalty: np.ndarray) -> tuple[str, int] | None:
    """``("lambda", member)`` of the first member whose lambda is NaN or infinite, or ``None``."""
    finite = np.isfinite(penalty)
    return None if finite.all() else ("lambda", int(np.flatnonzero(~finite)[0]))


def finish_step(
    loop: Any,
    obs: np.ndarray,
    actions: np.ndarray,
    step_result: tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]],
    step: int,
    settled: bool,
    callbacks: list[Callback],
) -> None:
    """The end of a training loop's step (Double DQN or SAC), after ``batch.step``: each
    member's transition stored in its replay (``actions``: what its copilot chose), the
    rewards added to the episodes' sums, every finished episode ended
    (:func:`end_member_episode`, with the loop's ``episode_columns(member)`` in its curve
    row; the lander is reset) and ``loop.obs`` set to what to act on next (a new
    episode's first observation, with its pilot's first action, where one ended)."""
    batch = loop.batch
    reward, terminated, truncated, info = step_result
    next_obs = batch.observations()
    loop.replay.add(obs, actions, info["raw_reward"], info["charged"], next_obs, terminated)
    loop.penalised_returns += reward
    loop.returns += info["raw_reward"]
    done = np.flatnonzero(terminated | truncated)
    for index in done:
        extra = loop.episode_columns(int(index))
        end_member_episode(loop, int(index), step, info, settled, callbacks, **extra)
    if len(done):
        batch.observe_pilot(done)
        next_obs = batch.observations()
    loop.obs = next_obs


def end_member_episode(
    loop: Any,
    index: int,
    step: int,
    info: dict[str, np.ndarray],
    settled: bool,
    callbacks: list[Callback],
    **extra: float,
) -> None:
    """End member ``index``'s episode in a training loop (Double DQN or SAC): its curve row
    (with the loop's ``extra`` columns), the callbacks, the episode-level dual step on its
    greedy interventions, the counters reset, and a fresh episode."""
    batch = loop.batch
    steps = int(batch.episode_steps[index])
    row = {
        "step": step + 1,
        "episode": int(loop.episode_counts[index]),
        **episode_metrics(batch, info, index, loop.penalised_returns, loop.returns),
        "greedy_rate": float(loop.greedy_counts[index] / steps),
        "penalty": float(batch.rule.penalty[index]),
        **extra,
    }
    loop.curves[index].append(row)
    for callback in callbacks:
        callback.on_episode(loop, index, row)
    loop.episode_counts[index] += 1
    loop.penalised_returns[index] = loop.returns[index] = 0.0
    # the episode-level dual rules step on the episode just finished
    batch.rule.end_episode(index, int(loop.greedy_counts[index]), steps, settled)
    loop.greedy_counts[index] = 0
    batch.reset_one(index)


class TrainingLoop:
    """Collect, learn and step lambda for a population, one environment step at a time.

    Callbacks read its state: ``step`` (steps done), ``steps``, ``members``,
    ``epsilon``, ``batch`` (the environments and the rule), ``learner``.
    """

    def __init__(self, runs: list[RunConfig]) -> None:
        check_population(runs)
        first = runs[0]
        self.runs, self.config, self.steps = runs, first.ddqn, first.steps
        self.members = len(runs)
        seeds = [run.seed for run in runs]
        self.batch = make_batch(runs)
        if self.batch.rule.is_conditioned.any():
            self.batch.rule.sample_penalties_by_seed(seeds)
        interventions, pads = [run.intervention for run in runs], [run.pad for run in runs]
        self.terms = LearningTerms(interventions, seeds, pads=pads)
        obs_size = self.batch.observation_space.shape[0]
        heads = first.value_heads
        self.learner = PopulationLearner(
            [obs_size, *self.config.hidden, heads * NUM_ACTIONS], seeds, self.config, heads == 2
        )
        self.replay = PopulationReplay(
            self.config.buffer_size, obs_size, seeds, self.config.batch_size
        )
        self.exploration = _Exploration(seeds)
        self.alpha = tolerance_alphas(runs)
        self.explores = np.ones(self.members, dtype=bool)
        if self.alpha is not None and not self.config.tolerance_exploration:
            self.explores = np.isnan(self.alpha) | (self.alpha == 0.0)  # NaN: not tolerance
        self.obs = self.batch.reset([env_seed(seed) for seed in seeds])
        self.penalised_returns = np.zeros(self.members)
        self.returns = np.zeros(self.members)  # the task's
        self.episode_counts = np.zeros(self.members, dtype=np.int64)
        self.greedy_counts = np.zeros(self.members, dtype=np.int64)
        self.curves: list[list[dict[str, Any]]] = [[] for _ in runs]
        self.step, self.epsilon = 0, self.config.epsilon(0, self.steps)

    def run(self, callbacks: list[Callback]) -> None:
        """Train from the steps done (none, or a snapshot's) to the last, calling the callbacks."""
        for step in range(self.step, self.steps):
            self.epsilon = self.config.epsilon(step, self.steps)
            settled = self.config.settled(step, self.steps)
            info, greedy_intervened = self._collect(step, settled, callbacks)
            self._learn(step, info, greedy_intervened, settled)
            self.step = step + 1
            for callback in callbacks:
                callback.on_step(self)
        for callback in callbacks:
            callback.on_end(self)

    def _collect(
        self, step: int, settled: bool, callbacks: list[Callback]
    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Act (epsilon-greedy), step the environments, store, end finished episodes."""
        batch, obs = self.batch, self.obs
        q = self.learner.q_values(torch.from_numpy(obs).unsqueeze(1)).squeeze(1).numpy()
        greedy = greedy_actions(q, batch.pilot_actions, self.alpha)
        greedy_intervened = batch.rule.decide(greedy, batch.pilot_actions).intervened
        self.greedy_counts += greedy_intervened
        explore_u, random_actions = self.exploration.draws()
        explore = self.explores & (explore_u < self.epsilon)
        actions = np.where(explore, random_actions, greedy)
        result = batch.step(actions)  # reward, terminated, truncated, info
        finish_step(self, obs, actions, result, step, settled, callbacks)
        return result[3], greedy_intervened

    def episode_columns(self, index: int) -> dict[str, float]:
        """What a training curve's row records beyond the episode (see :func:`finish_step`)."""
        return {"epsilon": self.epsilon}

    def _learn(
        self, step: int, info: dict[str, np.ndarray], greedy_intervened: np.ndarray, settled: bool
    ) -> None:
        """One Double DQN update, then the dual step, then the target copy when due.

        A NaN or infinity in a member's loss, gradient or lambda (or, every
        :data:`WEIGHTS_CHECK_EVERY` steps and at the last, its weights) raises
        :class:`TrainingDivergedError`, so nothing non-finite is returned or saved.
        """
        config, rule = self.config, self.batch.rule
        if step >= config.learning_starts and step % config.train_freq == 0:
            sample, penalty = self.terms(self.replay.sample(), rule.penalty)
            losses = self.learner.update(sample, penalty)
            self._stop_if(self.learner.non_finite(losses), step)
        if rule.dual is not None:  # only the adaptive method moves lambda
            rule.adapt(info["intervened"], greedy_intervened, settled)  # after the policy update
            self._stop_if(non_finite_lambda(rule.penalty), step)
        if (step + 1) % WEIGHTS_CHECK_EVERY == 0 or step + 1 == self.steps:
            self._stop_if(self.learner.non_finite_weights(), step)
        if (step + 1) % config.target_update == 0:
            self.learner.sync_target()

    def _stop_if(self, found: tuple[str, int] | None, step: int) -> None:
        """Raise :class:`TrainingDivergedError` for ``found`` (what, member), if anything was."""
        if found is None:
            return
        what, member = found
        run = self.runs[member]
        if what == "lambda":
            dual_lr = run.intervention.dual_lr if run.intervention is not None else None
            now = f", now {dual_lr:g}" if dual_lr else ""
            hint = f"lower the dual step size (--dual-lr or dual_lr{now})"
        else:
            now = f"now {self.config.learning_rate:g}"
            hint = f"lower the learning rate (--learning-rate or ddqn.learning_rate, {now})"
        verb = "are" if what == "weights" else "is"
        raise TrainingDivergedError(
            f"run {run.name}: its {what} {verb} not finite (NaN or infinity) at step "
            f"{step + 1} of {self.steps}; training stopped before saving it; {hint}"
        )

    def evaluate(self, episodes: int, seed: int | np.ndarray) -> pd.DataFrame:
        """Greedy episodes of every member with lambda frozen now; rows carry ``member``."""
        penalty = self.batch.rule.penalty
        return evaluate_members(self.learner.online, self.runs, penalty, episodes, seed)

    def final(self, member: int) -> Kept:
        """The member's weights and lambda now."""
        penalty = float(self.batch.rule.penalty[member])
        return Kept(self.learner.online.member_state(member), penalty, self.steps)


def checkpoint_rules(
    runs: list[RunConfig], alternative_checkpoints: bool = False
) -> tuple[list[CheckpointRule], dict[str, CheckpointRule]]:
    """The rules that keep weights, in order of precedence, and (when asked) the adaptive
    rules to compare, by name (see :mod:`iasa.learning.checkpoint`)."""
    first, members = runs[0], len(runs)
    config = first.ddqn
    targets = None  # the adaptive members' target rates (NaN for the others), if any
    if any(run.method == "adaptive" for run in runs):
        targets = np.array(
            [run.intervention.target_rate if run.method == "adaptive" else np.nan for run in runs]
        )
        if alternative_checkpoints and np.isnan(targets).any():
            raise ConfigError("alternative_checkpoints: only for a population of adaptive runs")
    # one rule for every member: the population's key makes it the same for all
    rule = first.checkpoint
    eval_every, eval_episodes = evaluation_schedule(rule, first.eval_every, first.eval_episodes)
    rules: list[CheckpointRule] = []
    if eval_every:  # periodic evaluations decide; training windows are not used
        rules.append(EvaluationCheckpoint(eval_every, eval_episodes, members, targets))
    elif targets is not None or rule == "training-mean":
        window = config.checkpoint_window
        mean = BestTrainingMean(window, members, targets, config.adaptive_checkpoint)
        rules.append(TrainingMeanCheckpoint(mean))
    # else "final": no rule keeps anything, the final weights are kept
    compared: dict[str, CheckpointRule] = {}
    if alternative_checkpoints and targets is not None:
        for name in ADAPTIVE_CHECKPOINTS:
            if name == "evaluation":
                if eval_every:
                    compared[name] = rules[0]
                continue
            mean = BestTrainingMean(config.checkpoint_window, members, targets, name)
            compared[name] = TrainingMeanCheckpoint(mean)
    return rules, compared


def train_population(
    runs: list[RunConfig],
    progress: ProgressFn | None = None,
    on_episode: EpisodeFn | None = None,
    progress_every: int = 1000,
    alternative_checkpoints: bool = False,
    callbacks: Sequence[Callback] = (),
    snapshot: SnapshotStore | None = None,
) -> list[TrainResult]:
    """Train every run of a compatible population at once; one result per run, in order.

    ``progress`` receives a summary every ``progress_every`` steps;
    ``on_episode(member, row)`` each finished training episode. With
    ``alternative_checkpoints`` an adaptive run also returns, in
    ``alternatives``, what every rule of :data:`ADAPTIVE_CHECKPOINTS` would keep.
    ``callbacks`` are called after the checkpoint rules (to record or measure more).
    With a ``snapshot`` store, training resumes from its snapshot if it holds one
    and saves one every few minutes (:mod:`iasa.learning.snapshot`).
    """
    torch.set_num_threads(1)

    def start() -> dict[str, Any]:
        loop = TrainingLoop(runs)  # checks the runs first
        rules, compared = checkpoint_rules(runs, alternative_checkpoints)
        return {"loop": loop, "rules": rules, "compared": compared}

    started = time.perf_counter()
    parts, snapshots = resume_or_start(snapshot, start, on_episode)
    loop, rules, compared = parts["loop"], parts["rules"], parts["compared"]
    hooks: list[Callback] = [*rules]
    hooks += [rule for rule in compared.values() if rule not in rules]
    hooks += callbacks
    if on_episode is not None:
        hooks.append(EpisodeHook(on_episode))
    hooks.append(MemoryTrim())
    if progress is not None:
        hooks.append(ProgressReport(progress, progress_every, loop.members))
    if snapshots is not None:  # last: each step's work done
        hooks.append(snapshots)
    with snapshot_on_interrupt(snapshots):
        loop.run(hooks)

    seconds = time.perf_counter() - started if snapshots is None else snapshots.seconds()
    evaluation = next((r for r in rules if isinstance(r, EvaluationCheckpoint)), None)
    results = []
    for index, run in enumerate(runs):
        final = loop.final(index)
        name, kept = "final", final  # no full window of episodes (or none within the target)
        for rule in rules:
            if (found := rule.kept(index)) is not None:
                name, kept = rule.name, found
                break
        results.append(
            TrainResult(
                run=run,
                state=kept.state,
                penalty=kept.penalty,
                curve=pd.DataFrame(loop.curves[index], columns=list(CURVE_COLUMNS)),
                evaluations=pd.DataFrame() if evaluation is None else evaluation.table(index),
                seconds=seconds,
                checkpoint=name,
                checkpoint_step=kept.step,
                alternatives={
                    rule_name: rule.kept(index) or final for rule_name, rule in compared.items()
                },
                resumed_at=() if snapshots is None else snapshots.resumed_at,
            )
        )
    return results


def train(run: RunConfig, **kwargs: Any) -> TrainResult:
    """Train one copilot (the population of one)."""
    return train_population([run], **kwargs)[0]
