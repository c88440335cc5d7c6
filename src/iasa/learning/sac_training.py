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
is the environment's; attempts after it is spent cost ``exhausted_penalty``),
``adaptive``: lambda moves by the run's dual rule after each step's update
and at the end of each episode, exactly as for Double DQN copilots, on the
*greedy* interventions (whether the deterministic action's gate would have been
open: what the deployed copilot does); exploration has *settled* once the
uniformly random warm-up steps are over; and ``tolerance``, designed as the
discrete tolerance copilot is (the copilot's value judges the pilot's action,
nothing is charged):

- the actor proposes the command (uniformly random during the warm-up, then
  sampled from the policy: SAC's exploration); the gate is never the actor's
  but the continuous tolerance rule's
  (:func:`~iasa.continuous_interventions.tolerance_gate_among`): the copilot's
  critic, ``min(Q1, Q2)`` with the gate open (the value of *executing* a
  command, :class:`~iasa.learning.continuous_policy.OpenGateCritic`), values
  the pilot's command, the proposed one and
  :data:`~iasa.continuous_interventions.DEFAULT_TOLERANCE_SAMPLES` commands drawn
  uniformly from the member's own ``"sac-tolerance"`` stream; the pilot's is
  executed if ``Q'(pilot) >= (1 - alpha) max Q'``. So exploration only changes
  which command is proposed, never overrides the rule: ``alpha = 1`` never
  intervenes, in training either (where the discrete copilot's epsilon-greedy
  exploration would, Reddy et al. train without it for ``alpha > 0``);
- the replay stores the executed gate (+-1) with the proposed command, and the
  actor and critics learn as SAC's of the other methods (the soft targets use
  the actor's own next action, gate included): the critic values the copilot's
  own policy, as the discrete copilot's Double DQN targets value its own greedy
  action, not the cascade's. The actor's gate output is learned but never acted on;
- the greedy gate (``greedy_rate``; deployed) is the rule on the deterministic
  command, against the same sampled commands; deployed, the candidates are a
  fixed grid (:data:`~iasa.learning.continuous_policy.EVALUATION_CANDIDATES`).

A *conditioned* penalty copilot (``penalty_range``) is trained as the Double
DQN one is: each episode draws its lambda log-uniformly from the range (its
seed's ``"penalty"`` stream:
:meth:`~iasa.interventions.InterventionRule.sample_penalties_by_seed`), the
copilot observes ``log10 lambda`` last, and each sampled transition is learned
with the lambda it was flown at, read back from its observation, or relabelled,
or with its reward normalised (:mod:`iasa.learning.learning_terms`).

Members of several methods whose inputs have one size share a population
(tolerance, penalty and adaptive copilots observe as much; budget and
conditioned ones one number more, as random-pad ones do).

With ``eval_every`` each member is evaluated greedily on held-out episodes
and keeps its best evaluation's weights (the Double DQN trainer's
``evaluation`` rule); evaluation draws from no training stream, so it does not
change what is trained.

:func:`train_continuous_population` is the same for ``RunConfig(actions="continuous")``
runs, returning the Double DQN trainer's :class:`TrainResult` (how ``iasa train``
and sweeps train them, see :mod:`iasa.learning.runner`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
import pandas as pd
import torch

from iasa.continuous_env import ContinuousCopilotBatch
from iasa.continuous_interventions import COMMAND_SIZE, DEFAULT_TOLERANCE_SAMPLES, GATE
from iasa.errors import ConfigError, TrainingDivergedError, check_whole
from iasa.interventions import InterventionConfig
from iasa.learning.callbacks import (
    Callback,
    EpisodeHook,
    EvaluationCheckpoint,
    Kept,
    MemoryTrim,
    ProgressReport,
    reuse_freed_memory,
)
from iasa.learning.checkpoint import evaluation_schedule
from iasa.learning.config import RunConfig
from iasa.learning.continuous_policy import (
    DeterministicActorPolicy,
    OpenGateCritic,
    intervention_alphas,
    with_tolerance_gates,
)
from iasa.learning.continuous_replay import ContinuousReplay
from iasa.learning.learning_terms import LearningTerms
from iasa.learning.population import (
    TrainResult,
    check_population,
    env_seed,
    evaluation_penalties,
    finish_step,
    non_finite_lambda,
)
from iasa.learning.sac import MemberDraws, PopulationSAC
from iasa.learning.sac_config import SACConfig
from iasa.learning.snapshot import SnapshotStore, resume_or_start, snapshot_on_interrupt
from iasa.rollout import run_episodes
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
    state: dict[str, np.ndarray]  # the kept weights (:meth:`PopulationSAC.member_state`)
    penalty: float  # lambda when kept (budget: the exhausted penalty; conditioned: the episode's)
    curve: pd.DataFrame  # one row per training episode (:data:`SAC_CURVE_COLUMNS`)
    seconds: float  # the whole population's training time
    evaluations: pd.DataFrame = field(default_factory=pd.DataFrame)  # periodic evaluations
    checkpoint: str = "final"  # the rule that kept the weights: evaluation or final
    checkpoint_step: int = 0  # the step at which they were taken
    resumed_at: tuple[int, ...] = ()  # steps at which training resumed from a snapshot


def check_sac_population(interventions: list[InterventionConfig], seeds: list[int]) -> None:
    """Raise unless these members can train together with :func:`train_sac_population`."""
    if not seeds:
        raise ConfigError("seeds: an empty population cannot be trained")
    if len(interventions) != len(seeds):
        raise ConfigError(f"interventions: {len(interventions)} for {len(seeds)} seeds")
    for seed in seeds:
        check_whole("seed", seed, 0)


def per_env(value: Any, members: int, envs_per_member: int) -> Any:
    """A per-member setting (a list) repeated for ``envs_per_member`` consecutive envs each;
    a setting shared by all members (not a list) as it is."""
    if not isinstance(value, list):
        return value
    if len(value) != members:
        raise ConfigError(f"{value!r}: {len(value)} values for {members} members")
    return [v for v in value for _ in range(envs_per_member)]


def evaluate_sac_members(
    learner: PopulationSAC,
    interventions: list[InterventionConfig],
    penalty: np.ndarray,
    episodes: int,
    seed: int | np.ndarray,
    pilot: str | list[str] = "laggy",
    pad: str | list[str] = "center",
    pilot_params: dict | None = None,
    envs_per_member: int = 4,
) -> pd.DataFrame:
    """Greedy episodes of every member (deterministic actor; tolerance members' gates by the
    rule, as deployed: :class:`~iasa.learning.continuous_policy.DeterministicActorPolicy`),
    lambda frozen at ``penalty`` ``[P]`` (a conditioned member at
    :func:`~iasa.learning.population.evaluation_penalties`); rows carry ``member`` (as
    :func:`~iasa.learning.population.evaluate_members`)."""
    members = learner.members
    k = max(1, min(envs_per_member, episodes))
    batch = ContinuousCopilotBatch(
        members * k,
        per_env(pilot, members, k),
        per_env(list(interventions), members, k),
        pad=per_env(pad, members, k),
        pilot_params=pilot_params,
        adapt_penalty=False,
    )
    batch.rule.set_penalty(evaluation_penalties(interventions, penalty, k))
    alpha = intervention_alphas(interventions)
    critic = None if alpha is None else learner.critic
    policy = DeterministicActorPolicy(learner.actor, critic, alpha)
    return run_episodes(batch, policy, episodes, seed, groups=members).episodes


def evaluation_checkpoint(
    interventions: list[InterventionConfig], eval_every: int, eval_episodes: int
) -> EvaluationCheckpoint | None:
    """The rule that keeps each member's best periodic evaluation (``None`` without
    ``eval_every``): as the Double DQN trainer's, adaptive members by their target."""
    if not check_whole("eval_every", eval_every, 0):
        return None
    eval_episodes = check_whole("eval_episodes", eval_episodes, 1)
    targets = None
    if any(i.method == "adaptive" for i in interventions):
        targets = np.array(
            [i.target_rate if i.method == "adaptive" else np.nan for i in interventions]
        )
    return EvaluationCheckpoint(eval_every, eval_episodes, len(interventions), targets)


class SACTrainingLoop:
    """Collect, learn and step lambda for a population of SAC copilots, one step at a time.

    Callbacks (:mod:`iasa.learning.callbacks`) read ``step`` (steps done), ``steps``,
    ``members``, ``batch`` (the environments and the rule) and ``learner``, and may
    call :meth:`evaluate`; see :func:`train_sac_population` for the arguments.
    """

    def __init__(
        self,
        config: SACConfig,
        interventions: list[InterventionConfig],
        seeds: list[int],
        steps: int,
        pilot: str | list[str] = "laggy",
        pad: str | list[str] = "center",
        pilot_params: dict | None = None,
    ) -> None:
        check_sac_population(interventions, seeds)
        self.steps = check_whole("steps", steps, 1)
        self.config, self.interventions, self.seeds = config, list(interventions), seeds
        self.pilot, self.pad, self.pilot_params = pilot, pad, pilot_params
        self.members = members = len(seeds)
        self.batch = ContinuousCopilotBatch(
            members, pilot, interventions, pad=pad, pilot_params=pilot_params, adapt_penalty=False
        )
        self.batch.rule.sample_penalties_by_seed(seeds)  # conditioned: lambda per episode
        self.terms = LearningTerms(self.interventions, seeds)
        obs_size = self.batch.observation_space.shape[0]
        self.action_size = self.batch.action_space.shape[0]
        self.learner = PopulationSAC(obs_size, self.action_size, seeds, config)
        self.replay = ContinuousReplay(
            config.buffer_size, obs_size, self.action_size, seeds, config.batch_size
        )
        self.warmup = MemberDraws(seeds, "sac-warmup", kind="uniform")
        self.alpha = intervention_alphas(self.interventions)
        if self.alpha is not None:  # the tolerance rule's sampled commands
            self.candidates = MemberDraws(seeds, "sac-tolerance", kind="uniform")
            self.critic = OpenGateCritic(self.learner.critic)
        self.obs = self.batch.reset([env_seed(seed) for seed in seeds])
        self.returns, self.penalised_returns = np.zeros(members), np.zeros(members)
        self.episode_counts = np.zeros(members, dtype=np.int64)
        self.greedy_counts = np.zeros(members, dtype=np.int64)  # greedy gate open, per episode
        self.curves: list[list[dict[str, Any]]] = [[] for _ in seeds]
        self.step = 0

    def __getstate__(self) -> dict[str, Any]:
        """Everything but the tolerance rule's view of the learner's critic, made again
        when unpickled (a pickled view would be a copy that no longer learns)."""
        return {k: v for k, v in self.__dict__.items() if k != "critic"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self.alpha is not None:
            self.critic = OpenGateCritic(self.learner.critic)

    def run(self, callbacks: list[Callback]) -> None:
        """Train from the steps done (none, or a snapshot's) to the last, calling the callbacks."""
        config, rule = self.config, self.batch.rule
        for step in range(self.step, self.steps):
            settled = step >= config.learning_starts
            info, greedy = self._collect(step, settled, callbacks)
            if settled and step % config.train_freq == 0:
                sample, penalty = self.terms(self.replay.sample(), rule.penalty)
                losses = self.learner.update(sample, penalty)
                self._stop_if(self.learner.non_finite(losses), step)
            if rule.dual is not None:  # after the policy update, as for Double DQN copilots
                rule.adapt(info["intervened"], greedy, settled)
                self._stop_if(non_finite_lambda(rule.penalty), step)
            if (step + 1) % WEIGHTS_CHECK_EVERY == 0 or step + 1 == self.steps:
                self._stop_if(self.learner.non_finite_weights(), step)
            self.step = step + 1
            for callback in callbacks:
                callback.on_step(self)
        for callback in callbacks:
            callback.on_end(self)

    def _act(self, settled: bool) -> tuple[np.ndarray, np.ndarray]:
        """The actions to execute ``[P, 3]`` and whether each greedy gate is open ``[P]``.

        Uniformly random actions during the warm-up, then samples of the policy;
        the greedy gate is the deterministic action's (no noise is drawn for it).
        A tolerance member's gate, executed and greedy, is the tolerance rule's
        on the command proposed (warm-up or sampled) and on the deterministic one,
        against the same commands sampled from its ``"sac-tolerance"`` stream.
        """
        obs = torch.from_numpy(self.obs).unsqueeze(1)
        if not settled:
            actions = self.warmup.draw(self.action_size).numpy()
        acted, gate = self.learner.act_and_gate(obs, deterministic=not settled)
        greedy = gate[:, 0].numpy()
        if settled:
            actions = acted[:, 0].numpy()
        if self.alpha is None:
            return actions, greedy
        deterministic = self.learner.act(obs, deterministic=True) if settled else acted
        count = DEFAULT_TOLERANCE_SAMPLES * COMMAND_SIZE
        others = self.candidates.draw(count).numpy().reshape(self.members, -1, COMMAND_SIZE)
        # both judgments in one call of the critic: each member's two rows are consecutive
        proposed = np.stack([actions, deterministic[:, 0].numpy()], axis=1).reshape(-1, 3)
        twice = partial(np.repeat, repeats=2, axis=0)
        judged = with_tolerance_gates(
            proposed,
            twice(self.alpha),
            self.critic,
            twice(self.obs),
            twice(self.batch.pilot_actions),
            twice(others),
        ).reshape(self.members, 2, -1)
        greedy = np.where(np.isnan(self.alpha), greedy, judged[:, 1, GATE] > 0)
        return judged[:, 0], greedy

    def _collect(
        self, step: int, settled: bool, callbacks: list[Callback]
    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Act, step the environments, store, end finished episodes."""
        batch, obs = self.batch, self.obs
        actions, greedy = self._act(settled)
        result = batch.step(actions)  # reward, terminated, truncated, info
        self.greedy_counts += greedy  # before an episode's end reads it
        finish_step(self, obs, result[3]["copilot_action"], result, step, settled, callbacks)
        return result[3], greedy

    def episode_columns(self, index: int) -> dict[str, float]:
        """What a training curve's row records beyond the episode (see :func:`finish_step`)."""
        return {"alpha": float(self.learner.alpha[index])}

    def _stop_if(self, found: tuple[str, int] | None, step: int) -> None:
        _stop_if(found, step, self.steps, self.seeds)

    def evaluate(self, episodes: int, seed: int | np.ndarray) -> pd.DataFrame:
        """Greedy episodes of every member with lambda frozen now; rows carry ``member``."""
        return evaluate_sac_members(
            self.learner,
            self.interventions,
            self.batch.rule.penalty,
            episodes,
            seed,
            self.pilot,
            self.pad,
            self.pilot_params,
        )

    def final(self, member: int) -> Kept:
        """The member's weights and lambda now."""
        penalty = float(self.batch.rule.penalty[member])
        return Kept(self.learner.member_state(member), penalty, self.steps)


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
    eval_every: int = 0,
    eval_episodes: int = 20,
    snapshot: SnapshotStore | None = None,
) -> list[SACResult]:
    """Train one SAC copilot per ``(intervention, seed)`` for ``steps`` steps, all at once;
    one result per member, in order, with its kept weights and its episode curve.

    With ``eval_every`` every member flies ``eval_episodes`` greedy episodes on the
    held-out seeds (``TRAINING_EVAL_SEED + k``, lambda frozen) every ``eval_every``
    steps, and keeps the weights of its best evaluation (the Double DQN trainer's
    ``evaluation`` rule: :class:`~iasa.learning.callbacks.EvaluationCheckpoint`);
    without, or before the first evaluation, its final weights.

    ``progress`` receives a summary every :data:`PROGRESS_EVERY` steps and at the end;
    ``on_episode(member, row)`` each finished episode's curve row. None of these
    (nor evaluation) changes what is trained. With a ``snapshot`` store, training
    resumes from its snapshot if it holds one and saves one every few minutes
    (:mod:`iasa.learning.snapshot`)."""
    torch.set_num_threads(1)  # small matrices: intra-op threads only synchronise
    reuse_freed_memory()

    def start() -> dict[str, Any]:
        loop = SACTrainingLoop(config, interventions, seeds, steps, pilot, pad, pilot_params)
        evaluation = evaluation_checkpoint(loop.interventions, eval_every, eval_episodes)
        return {"loop": loop, "evaluation": evaluation}

    started = time.perf_counter()
    parts, snapshots = resume_or_start(snapshot, start, on_episode)
    loop, evaluation = parts["loop"], parts["evaluation"]
    callbacks: list[Callback] = [] if evaluation is None else [evaluation]
    if on_episode is not None:
        callbacks.append(EpisodeHook(on_episode))
    if progress is not None:
        callbacks.append(ProgressReport(progress, PROGRESS_EVERY, loop.members, explores="alpha"))
    callbacks.append(MemoryTrim())
    if snapshots is not None:  # last: each step's work done
        callbacks.append(snapshots)
    with snapshot_on_interrupt(snapshots):
        loop.run(callbacks)
    seconds = time.perf_counter() - started if snapshots is None else snapshots.seconds()
    results = []
    for index, seed in enumerate(seeds):
        name, kept = "final", loop.final(index)
        if evaluation is not None and (found := evaluation.kept(index)) is not None:
            name, kept = evaluation.name, found
        results.append(
            SACResult(
                seed=seed,
                intervention=loop.interventions[index],
                state=kept.state,
                penalty=kept.penalty,
                curve=pd.DataFrame(loop.curves[index], columns=list(SAC_CURVE_COLUMNS)),
                seconds=seconds,
                evaluations=pd.DataFrame() if evaluation is None else evaluation.table(index),
                checkpoint=name,
                checkpoint_step=kept.step,
                resumed_at=() if snapshots is None else snapshots.resumed_at,
            )
        )
    return results


def _stop_if(found: tuple[str, int] | None, step: int, steps: int, seeds: list[int]) -> None:
    """Raise :class:`TrainingDivergedError` for ``found`` (what, member), if anything was."""
    if found is None:
        return
    what, member = found
    raise TrainingDivergedError(
        f"SAC member {member} (seed {seeds[member]}): its {what} is not finite (NaN or "
        f"infinity) at step {step + 1} of {steps}; training stopped; lower the learning rate"
    )


def train_continuous_population(
    runs: list[RunConfig],
    progress: ProgressFn | None = None,
    on_episode: EpisodeFn | None = None,
    snapshot: SnapshotStore | None = None,
) -> list[TrainResult]:
    """Train compatible continuous runs (one population) with :func:`train_sac_population`;
    one :class:`TrainResult` per run, in order, as the Double DQN trainer's: by default
    (``sac.checkpoint`` ``"evaluation"``) or with the runs' ``eval_every`` the weights of
    the best periodic evaluation (checkpoint ``"evaluation"``, the evaluations in
    ``evaluations``; as often as :func:`~iasa.learning.checkpoint.evaluation_schedule`
    says), else, or in a run too short for one, the final weights (``"final"``)."""
    check_population(runs)
    first = runs[0]
    if first.actions != "continuous":
        raise ConfigError(f"actions: {first.actions!r} runs are trained by train_population")
    eval_every, eval_episodes = evaluation_schedule(
        first.checkpoint, first.eval_every, first.eval_episodes
    )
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
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        snapshot=snapshot,
    )
    return [
        TrainResult(
            run=run,
            state=result.state,
            penalty=result.penalty,
            curve=result.curve,
            evaluations=result.evaluations,
            seconds=result.seconds,
            checkpoint=result.checkpoint,
            checkpoint_step=result.checkpoint_step,
            resumed_at=result.resumed_at,
        )
        for run, result in zip(runs, trained, strict=True)
    ]
