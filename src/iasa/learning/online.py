"""Learning during play: a saved copilot keeps learning from the episodes it flies.

:class:`OnlineLearner` is training's own machinery on one lander, for either
kind of copilot (``OnlineLearner(model, ...)`` is the learner of the model's
kind): the transitions the copilot is flown in go into the replay training
uses, and training's update learns from samples of it, with the lambda of the
flight's :class:`~iasa.interventions.InterventionRule` as
:class:`~iasa.learning.learning_terms.LearningTerms` gives it (a conditioned
copilot: the lambda each transition observed, relabelled or normalised as it
was trained).

- A Double DQN copilot (:class:`DDQNOnlineLearner`): a :class:`PopulationReplay`
  and :class:`PopulationLearner`'s update, the target network copied every
  ``target_update`` steps' worth of updates; it acts greedily.
- A SAC copilot on the continuous lander (:class:`SACOnlineLearner`): a
  :class:`ContinuousReplay` of the ``[main, lateral, gate]`` it proposed and
  :class:`PopulationSAC`'s update (temperature, twin critics, actor, then the
  target critics' polyak step); it acts as SAC is deployed, ``tanh`` of its
  actor's mean (a tolerance copilot's gate by the rule, as in evaluation).

The settings (learning rate, gamma, batch, replay capacity, ...) are the
model's own, from its sidecar (its run's ``ddqn`` or ``sac``), unless
:class:`OnlineConfig` overrides them. Unlike training the copilot does not
explore (``epsilon`` 0 by default: a person is flying) and lambda stays
frozen, as in play. Updates start once the replay holds one batch.

What the two share is here once (:class:`OnlineLearner`): episodes and their
transitions, the owed updates and their deadline, saving and resuming; a
learner of one kind says only what its replay holds, what one update is and
what it saves besides the replay and Adam's moments.

Rehearsal (Double DQN). A model does not ship its training replay, so by
default the person's first transitions are all the learner has: a few hundred
correlated steps (a noop-trained copilot fine-tuned so was hovering to
timeouts within its first learning episode). ``OnlineConfig.rehearsal``
transitions of the copilot flown as at the end of its training (its own pilot,
this lambda, ``epsilon_end``) are put in the replay first (rows of no session
episode, saved and resumed with the rest), so updates sample both what it knew
and what the person shows it. Off by default: in
``benchmarks/finetune_scripted.py`` it did not make 30 learning episodes
measurably help; ``defer`` raised the return there but not the landings
(``docs/play.md``).

Not dropping frames. A person sees one frame per environment step, so updates
must not delay a frame. :meth:`OnlineLearner.work` takes a *deadline*: it
runs the updates owed (``updates_per_step`` per stored transition) only while
one more fits before the deadline, judged by the slowest recent update, and
keeps the rest owed for the next frame. The game loop passes ``frame start +
frame_share / fps``: updates use the time the frame would otherwise sleep, so
no frame spends more than ``frame_share`` of its time (plus at most one
update's overshoot) on learning. We chose this over a background thread: an
update of one small network is a few hundred microseconds (Double DQN) to a
millisecond or two (SAC) of mostly Python, so a thread would hold the GIL
against the game loop anyway, and it would need a lock (or copies) around the
weights the policy reads every frame; inline updates cost no synchronisation
and, without a deadline (``fps 0``, tests, the headless benchmark), run exactly
the owed ratio, deterministically. At the end of a learning episode whatever
is still owed is paid before the model is saved, so the saved model is the one
that flies next.

Saving. After each learning episode :meth:`OnlineLearner.save` writes the
model with :func:`iasa.models.save_model` (weights, then the usual sidecar,
with an ``online`` entry listing the episodes it learned from) and the
learner's state (replay, Adam moments, counters; a Double DQN copilot's target
network: a SAC model's weights hold its target critics and temperature) into a
temporary folder, then renames it ``models/model-NNNN`` (``NNNN`` = the
session episode it was saved after): a folder appears complete or not at all,
so a kill at any moment leaves the last saved model intact.
:meth:`OnlineLearner.resume` continues from the newest one; its random
streams (replay sampling, SAC's update noise) start afresh from the seed and
the counts so far, so a resumed session is deterministic too (it samples other
batches than an unbroken one would).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from iasa.actions import NUM_ACTIONS
from iasa.continuous_interventions import GATE
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError, check_number, check_whole
from iasa.interventions import CHARGING_METHODS, InterventionRule
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.continuous_policy import DeterministicActorPolicy, intervention_alphas
from iasa.learning.continuous_replay import ContinuousReplay
from iasa.learning.ddqn import FlatAdam, PopulationLearner
from iasa.learning.learning_terms import LearningTerms
from iasa.learning.policy import PopulationPolicy
from iasa.learning.population import make_batch
from iasa.learning.replay import MemberRows, PopulationReplay
from iasa.learning.sac import MemberDraws, PopulationSAC
from iasa.learning.sac_config import SACConfig
from iasa.models import GATED_ACTION_NAMES, SIDECAR_FILE, Model, load_model, save_model
from iasa.seeding import member_rng, member_seed

MODELS_FOLDER = "models"  # in a session folder: one model-NNNN per learning episode
LEARNER_FILE = "learner.npz"  # beside the newest model: what resuming needs besides weights
_MODEL_FOLDER = re.compile(r"^model-(\d+)$")


@dataclass(frozen=True)
class OnlineConfig:
    """How a copilot learns while it flies; ``None`` takes the model's own setting."""

    updates_per_step: float | None = None  # None: 1 / train_freq, as in training
    learning_starts: int | None = None  # transitions stored before the first update; None: batch
    frame_share: float = 0.75  # updates may run until this share of a frame's time has passed
    learning_rate: float | None = None  # Adam's step size; None: the model's
    target_update: int | None = None  # Double DQN: updates between target copies; None: as trained
    # share of learning episodes' steps that explore (0: none): Double DQN a uniformly random
    # action, SAC an action sampled from its policy (1: every step, as SAC trains)
    epsilon: float = 0.0
    # share of learning episodes' steps on which the copilot proposes the person's own
    # action instead (defers: the person's is executed, nothing is charged), so that it
    # learns what deferring to this person is worth, which its greedy flight, intervening
    # where its pretraining pilot needed it, may never try (0: never)
    defer: float = 0.0
    # Double DQN: transitions of the copilot flown with its own training pilot, put in the
    # replay before the person's (0: none); they keep what it learned in view while it adapts
    rehearsal: int = 0
    # the lambda the copilot learns with, ``raw - penalty * charged`` (penalty and adaptive
    # copilots; None: the one it flies with). Lower asks it to help more than it was trained to
    penalty: float | None = None

    def __post_init__(self) -> None:
        if self.updates_per_step is not None:
            value = check_number("updates_per_step", self.updates_per_step, 0, 64, low_open=True)
            object.__setattr__(self, "updates_per_step", value)
        for name, low in (("learning_starts", 0), ("target_update", 1), ("rehearsal", 0)):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, check_whole(name, getattr(self, name), low))
        if self.learning_rate is not None:
            value = check_number("learning_rate", self.learning_rate, 0, 1, low_open=True)
            object.__setattr__(self, "learning_rate", value)
        value = check_number("frame_share", self.frame_share, 0, 1, low_open=True)
        object.__setattr__(self, "frame_share", value)
        object.__setattr__(self, "epsilon", check_number("epsilon", self.epsilon, 0, 1))
        object.__setattr__(self, "defer", check_number("defer", self.defer, 0, 1))
        if self.penalty is not None:
            value = check_number("penalty", self.penalty, 0)
            object.__setattr__(self, "penalty", value)


class OnlineLearner:
    """One copilot learning from the transitions it is flown in (see the module docstring).

    ``OnlineLearner(model, rule, ...)`` is the learner of the model's kind
    (:class:`DDQNOnlineLearner`, :class:`SACOnlineLearner`); this class is what
    they share. Per step: :meth:`record` the transition (its next observation
    is the one recorded next, so a person's next keys are in it); :meth:`work`
    pays owed updates. Per episode: :meth:`start_episode` (learning or frozen)
    and :meth:`end_episode`. ``policy`` acts with the learning weights.
    """

    settings: DDQNConfig | SACConfig  # the model's own (its run's), learning rate as used

    def __new__(cls, model: Model, *args: Any, **kwargs: Any) -> OnlineLearner:
        if cls is OnlineLearner:
            cls = _LEARNERS[model.actions]
        return super().__new__(cls)

    def __init__(
        self,
        model: Model,
        rule: InterventionRule,
        config: OnlineConfig | None = None,
        seed: int = 0,
        rehearse: bool = True,
    ) -> None:
        """``rehearse``: fill the replay with ``config.rehearsal`` transitions (not when
        resuming: the saved replay holds them)."""
        run = model.run
        if run.intervention is None:
            raise ConfigError(f"copilot: {model.path} is a pilot model, not a copilot")
        if model.pieces or "piece" in model.meta:
            raise ConfigError(
                f"learn: {model.path} is a pieced copilot, and learning needs one network; "
                "learn with one of its pieces (its piece-K folders)"
            )
        self.model, self.rule = model, rule
        self.config = config or OnlineConfig()
        self._check(self.config)
        if self.config.penalty is not None and (
            run.intervention.method not in CHARGING_METHODS or model.conditioned
        ):
            raise ConfigError(
                f"penalty: {model.path} is a {run.intervention.label} copilot; a learning "
                "penalty is for penalty and adaptive copilots (a conditioned one is dialled)"
            )
        settings = self._settings(run)
        self.ratio = self.config.updates_per_step or 1.0 / settings.train_freq
        self.learning_starts = self.config.learning_starts
        if self.learning_starts is None:
            self.learning_starts = settings.batch_size
        learning_rate = self.config.learning_rate or settings.learning_rate
        self.settings = replace(settings, learning_rate=learning_rate)
        self.seed = seed
        self.obs_size = len(model.layout)
        self.transitions = self.updates = 0  # stored / made, over the whole session
        # a tiny network: extra threads cost more than they give (as in training); with two
        # threads on a busy two-core machine an update took 24 ms instead of 0.9
        torch.set_num_threads(1)  # play sets it too; benchmarks and tests may not
        self.learner = self._new_learner(model.state)
        self.replay = self._new_replay(transitions=0)
        self.terms = self._new_terms()
        self.row_episodes = np.full(self.settings.buffer_size, -1, dtype=np.int64)
        self.greedy = self._greedy_policy()
        self._explore_rng: np.random.Generator | None = None
        self._defer_rng: np.random.Generator | None = None
        self.owed = 0.0  # updates due but not yet made (no time left in their frame)
        self.learned_from: list[int] = []  # session episodes that gave transitions
        self.learning = False
        self.episode = -1
        self._pending: tuple[np.ndarray, np.ndarray, float, float, bool] | None = None
        self._episode_transitions = 0
        self._update_seconds = self._warm_up()  # the slowest recent update (decays slowly)
        self.worst_frame_seconds = 0.0  # the most time one frame (a deadline) spent updating
        self.worst_catch_up_seconds = 0.0  # the most one episode's end spent on owed updates
        if rehearse and self.config.rehearsal:
            self._rehearse(self.config.rehearsal)

    # -- what a kind of learner says (overridden) ------------------------------------
    def _check(self, config: OnlineConfig) -> None:
        """Raise for settings this kind of copilot has no use for."""

    def _settings(self, run: RunConfig) -> DDQNConfig | SACConfig:
        """The model's own learning settings."""
        raise NotImplementedError

    def _new_learner(self, state: dict[str, np.ndarray] | None) -> Any:
        """A learner of one member with ``self.settings``, holding ``state`` (``None``: a
        scratch learner's own weights)."""
        raise NotImplementedError

    def _replay(self, capacity: int, seed: int) -> MemberRows:
        """An empty replay of one member sampling batches from ``seed``'s stream."""
        raise NotImplementedError

    def _greedy_policy(self) -> Any:
        """The copilot as deployed, acting with the learning weights."""
        raise NotImplementedError

    def _explore(
        self,
        actions: np.ndarray,
        observations: np.ndarray,
        pilot_actions: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """``actions`` with, in a share ``epsilon`` of rows, an exploring action instead."""
        raise NotImplementedError

    def _after_update(self) -> None:
        """What follows an update (a Double DQN target copy when due)."""

    def _optimizers(self) -> dict[str, FlatAdam]:
        """The learner's Adams, by the prefix of their saved moments."""
        raise NotImplementedError

    def _own_arrays(self) -> dict[str, np.ndarray]:
        """What resuming needs besides the weights, replay, Adam moments and counters."""
        return {}

    def _restore_own(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue from :meth:`_own_arrays` (the counters are already restored)."""

    def _rehearse(self, transitions: int) -> None:
        """Put ``transitions`` of the copilot's own training flight in the replay."""
        raise NotImplementedError

    # -- set-up --------------------------------------------------------------------
    def _warm_up(self) -> float:
        """Time an update of a scratch learner (PyTorch's first calls are slow, so they are
        paid here, before the window opens); returns twice that, a first estimate."""
        scratch = self._new_learner(None)
        replay = self._replay(capacity=1, seed=0)
        replay.add(**{name: np.zeros((1, s.stop - s.start)) for name, s in replay.columns.items()})
        batch, penalty = replay.sample(), torch.zeros(1, 1)
        scratch.update(batch, penalty)
        started = time.perf_counter()
        scratch.update(batch, penalty)
        return 2.0 * (time.perf_counter() - started)

    def _new_terms(self) -> LearningTerms:
        """How sampled transitions are learned, as in training (a relabelling stream that
        derives from the seed and the updates so far, as the replay's does)."""
        stream = f"online-relabel-{self.updates}"
        run = self.model.run
        return LearningTerms([run.intervention], [self.seed], stream, pads=[run.pad])

    def _new_replay(self, transitions: int) -> MemberRows:
        """A replay whose sampling stream derives from the seed and the transitions so far."""
        seed = member_seed(self.seed, f"online-replay-{transitions}")
        return self._replay(self.settings.buffer_size, seed)

    # -- per episode and step ------------------------------------------------------------
    def start_episode(self, episode: int, learning: bool) -> None:
        """A new episode (session number ``episode``): learning, or frozen (nothing stored)."""
        self._pending = None
        self.episode, self.learning = episode, learning
        self._episode_transitions = 0
        # each episode's own stream: a resumed session explores as an unbroken one would
        self._explore_rng = member_rng(self.seed, f"online-explore-{episode}")
        self._defer_rng = member_rng(self.seed, f"online-defer-{episode}")

    def policy(self, observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        """The copilot's actions: as deployed, with the learning weights; in a learning
        episode, with probability ``epsilon``, an exploring action instead, and with
        probability ``defer`` the person's own (:meth:`_deferred`)."""
        actions = self.greedy(observations, pilot_actions)
        if not self.learning:
            return actions
        if self.config.epsilon > 0.0:
            actions = self._explore(actions, observations, pilot_actions, self._explore_rng)
        if self.config.defer > 0.0:
            defer = self._defer_rng.random(len(actions)) < self.config.defer
            actions = self._deferred(actions, pilot_actions, defer)
        return actions

    def _deferred(
        self, actions: np.ndarray, pilot_actions: np.ndarray, defer: np.ndarray
    ) -> np.ndarray:
        """``actions`` where the copilot proposes not to intervene in the rows ``defer``."""
        raise NotImplementedError

    def record(
        self,
        obs: np.ndarray,
        action: int | np.ndarray,
        raw_reward: float,
        charged: bool,
        terminated: bool,
    ) -> None:
        """The copilot proposed ``action`` (an index, or a SAC copilot's vector) on
        observation ``obs`` (``[obs]`` or ``[1, obs]``) and the step paid ``raw_reward``
        (``charged``: it pays lambda). ``obs`` is also the next observation of the step
        recorded before it."""
        if not self.learning:
            return
        obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        if self._pending is not None:
            self._store(obs)
        proposed = np.asarray(action, dtype=np.float32).reshape(-1)
        self._pending = (obs, proposed, float(raw_reward), float(charged), bool(terminated))

    def end_episode(self, last_obs: np.ndarray) -> bool:
        """The episode ended (by the lander, a restart or quitting): the last transition's
        next observation is ``last_obs``; owed updates are paid. Returns whether it learned."""
        if not self.learning:
            return False
        if self._pending is not None:
            self._store(np.asarray(last_obs, dtype=np.float32).reshape(-1))
        self.work(None)
        learned = self._episode_transitions > 0
        if learned:
            self.learned_from.append(self.episode)
        self.learning = False
        return learned

    def _store(self, next_obs: np.ndarray) -> None:
        obs, action, raw_reward, charged, terminated = self._pending
        self._pending = None
        self.row_episodes[self.replay.position] = self.episode
        self.replay.add(
            obs[None],
            action[None],
            np.array([raw_reward]),
            np.array([charged]),
            next_obs[None],
            np.array([float(terminated)]),
        )
        self.transitions += 1
        self._episode_transitions += 1
        if self.replay.size >= self.learning_starts:
            self.owed += self.ratio

    # -- updates ---------------------------------------------------------------------
    @property
    def learning_penalty(self) -> np.ndarray:
        """Each step's lambda in the learning reward: the rule's, or ``config.penalty``."""
        if self.config.penalty is None:
            return self.rule.penalty
        return np.full_like(self.rule.penalty, self.config.penalty)

    def work(self, deadline: float | None = None) -> int:
        """Make owed updates; with a ``deadline`` (``time.perf_counter()`` seconds) only
        while one more is expected to end before it. Returns the updates made."""
        started = now = time.perf_counter()
        made = 0
        while self.owed >= 1.0:
            if deadline is not None and now + self._update_seconds > deadline:
                break
            self._update()
            after = time.perf_counter()
            self._update_seconds = max(after - now, 0.99 * self._update_seconds)
            now = after
            self.owed -= 1.0
            made += 1
        if made and deadline is not None:
            self.worst_frame_seconds = max(self.worst_frame_seconds, now - started)
        elif made:
            self.worst_catch_up_seconds = max(self.worst_catch_up_seconds, now - started)
        return made

    def _update(self) -> None:
        """One update as in training (then :meth:`_after_update`)."""
        sample, penalty = self.terms(self.replay.sample(), self.learning_penalty)
        losses = self.learner.update(sample, penalty)
        found = self.learner.non_finite(losses) or self.learner.non_finite_weights()
        if found is not None:
            raise ConfigError(
                f"learning: the copilot's {found[0]} became NaN or infinite after "
                f"{self.updates} updates; the last saved model is kept"
            )
        self.updates += 1
        self._after_update()

    # -- saving and resuming -----------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """The learning weights (what the copilot flies with now), as its model saves them."""
        return self.learner.online.member_state(0)

    def online_meta(self, after_episode: int, session: str) -> dict[str, Any]:
        """The sidecar's ``online`` entry: where the model came from and what it learned."""
        return {
            "session": session,
            "base_model": str(self.model.meta.get("online", {}).get("base_model", self.model.path)),
            "after_episode": after_episode,
            "learned_from": list(self.learned_from),
            "transitions": self.transitions,
            "updates": self.updates,
            "updates_per_step": self.ratio,
            "learning_starts": self.learning_starts,
            "config": asdict(self.config),
        }

    def save(self, session: str | Path, after_episode: int) -> Path:
        """Write ``session/models/model-NNNN`` (the model, sidecar and learner state) at once."""
        models = Path(session) / MODELS_FOLDER
        models.mkdir(parents=True, exist_ok=True)
        final = models / f"model-{after_episode:04d}"
        temporary = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=models))
        try:
            np.savez(temporary / LEARNER_FILE, **self._learner_arrays())
            extra = {"online": self.online_meta(after_episode, Path(session).name)}
            save_model(
                temporary,
                self.model.run,
                self.state(),
                float(self.rule.penalty[0]),
                score=None,
                extra=extra,
            )
            if final.exists():  # saved after this episode by a run that died before using it
                shutil.rmtree(final)
            os.rename(temporary, final)
        except BaseException:
            shutil.rmtree(temporary, ignore_errors=True)
            raise
        for older in saved_models(session)[:-1]:  # resuming needs only the newest state
            (older / LEARNER_FILE).unlink(missing_ok=True)
        return final

    def _learner_arrays(self) -> dict[str, np.ndarray]:
        replay = self.replay
        order = np.arange(replay.size)
        if replay.size == replay.capacity:  # oldest first
            order = (replay.position + order) % replay.capacity
        arrays = {}
        for name, columns in replay.columns.items():  # one-number fields as [rows]
            values = replay.table[0, order, columns].numpy()
            arrays[name] = values[:, 0] if values.shape[1] == 1 else values
        arrays["episodes"] = self.row_episodes[order]
        for prefix, optimizer in self._optimizers().items():
            arrays[f"{prefix}exp_avg"] = optimizer.exp_avg.numpy()
            arrays[f"{prefix}exp_avg_sq"] = optimizer.exp_avg_sq.numpy()
            arrays[f"{prefix}adam_steps"] = optimizer.steps.numpy()
        arrays["counters"] = np.array([self.transitions, self.updates], dtype=np.int64)
        return {**arrays, **self._own_arrays()}

    def _restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue from a saved learner state: its replay, Adam moments, counters, ..."""
        self.transitions, self.updates = (int(v) for v in arrays["counters"])
        self.replay = replay = self._new_replay(self.transitions)
        self.terms = self._new_terms()
        rows = len(arrays["episodes"])
        for name, columns in replay.columns.items():
            width = columns.stop - columns.start
            values = torch.from_numpy(arrays[name].reshape(rows, width).astype(np.float32))
            replay.table[0, :rows, columns] = values
        replay.position, replay.size = rows % replay.capacity, rows
        self.row_episodes[:rows] = arrays["episodes"]
        for prefix, optimizer in self._optimizers().items():
            optimizer.exp_avg.copy_(torch.from_numpy(arrays[f"{prefix}exp_avg"]))
            optimizer.exp_avg_sq.copy_(torch.from_numpy(arrays[f"{prefix}exp_avg_sq"]))
            optimizer.steps.copy_(torch.from_numpy(arrays[f"{prefix}adam_steps"]))
        self._restore_own(arrays)

    @classmethod
    def resume(
        cls,
        session: str | Path,
        base: Model,
        rule: InterventionRule,
        config: OnlineConfig | None = None,
        seed: int = 0,
    ) -> OnlineLearner:
        """The learner of a session: from its newest saved model if there is one, else
        from ``base`` (the copilot the session started with)."""
        remove_unfinished_saves(session)
        saved = saved_models(session)
        if not saved:
            return cls(base, rule, config, seed)
        model = load_model(saved[-1])
        if model.run != base.run:
            raise ConfigError(
                f"out: {saved[-1]} was learned from another copilot ({model.run.name}, "
                f"not {base.run.name}); choose another folder"
            )
        learner = cls(model, rule, config, seed, rehearse=False)
        online = model.meta.get("online", {})
        learner.learned_from = [int(e) for e in online.get("learned_from", [])]
        state_file = saved[-1] / LEARNER_FILE
        if state_file.is_file():
            with np.load(state_file) as data:
                learner._restore(dict(data))
        return learner


class DDQNOnlineLearner(OnlineLearner):
    """A Double DQN copilot learning online: training's replay and update; the target
    network copied every :attr:`target_every` updates, and saved to resume."""

    settings: DDQNConfig

    @property
    def target_every(self) -> int:
        """Updates between target copies: by default every ``target_update`` steps' worth
        of updates, as in training."""
        return self.config.target_update or max(1, round(self.settings.target_update * self.ratio))

    def _settings(self, run: RunConfig) -> DDQNConfig:
        return run.ddqn

    def _new_learner(self, state: dict[str, np.ndarray] | None) -> PopulationLearner:
        sizes = [int(size) for size in self.model.meta["network"]["sizes"]]
        decomposed = self.model.run.value_heads == 2
        learner = PopulationLearner(sizes, [self.seed], self.settings, decomposed)
        if state is not None:
            learner.online.load_member_state(0, state)
            learner.sync_target()
        return learner

    def _replay(self, capacity: int, seed: int) -> PopulationReplay:
        return PopulationReplay(capacity, self.obs_size, [seed], self.settings.batch_size)

    def _greedy_policy(self) -> PopulationPolicy:
        return PopulationPolicy.of_runs(self.learner.online, [self.model.run])

    def _explore(
        self,
        actions: np.ndarray,
        observations: np.ndarray,
        pilot_actions: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """A uniformly random action instead, with probability ``epsilon``."""
        draws = rng.random((len(actions), 2))
        explore = draws[:, 0] < self.config.epsilon
        return np.where(explore, (draws[:, 1] * NUM_ACTIONS).astype(np.int64), actions)

    def _deferred(
        self, actions: np.ndarray, pilot_actions: np.ndarray, defer: np.ndarray
    ) -> np.ndarray:
        """The person's action proposed: the copilot's equals it, so it is no intervention."""
        return np.where(defer, np.asarray(pilot_actions, dtype=actions.dtype), actions)

    def _after_update(self) -> None:
        if self.updates % self.target_every == 0:
            self.learner.sync_target()

    def _optimizers(self) -> dict[str, FlatAdam]:
        return {"": self.learner.optimizer}

    def _own_arrays(self) -> dict[str, np.ndarray]:
        """The target network (the model holds the online one)."""
        target = self.learner.target.member_state(0)
        return {f"target.{name}": value for name, value in target.items()}

    def _restore_own(self, arrays: dict[str, np.ndarray]) -> None:
        target = {
            k.removeprefix("target."): v for k, v in arrays.items() if k.startswith("target.")
        }
        self.learner.target.load_member_state(0, target)

    def _rehearse(self, transitions: int, envs: int = 8) -> None:
        """Store ``transitions`` steps of the copilot flown as at the end of its training
        (its pilot, this rule's lambda, epsilon ``epsilon_end``), on ``envs`` landers at
        once; their rows belong to no session episode (-1)."""
        run, rng = self.model.run, member_rng(self.seed, "online-rehearsal")
        batch = make_batch([run], envs)
        batch.rule.set_penalty(np.full(envs, float(self.rule.penalty[0])))
        policy = PopulationPolicy.of_runs(self.learner.online, [run], envs)
        first = member_seed(self.seed, "online-rehearsal") % 2**31
        obs = batch.reset([first + k for k in range(envs)])
        episodes = envs
        while self.replay.size < transitions:
            draws = rng.random((envs, 2))
            random_actions = (draws[:, 1] * NUM_ACTIONS).astype(np.int64)
            greedy = policy(obs, batch.pilot_actions)
            actions = np.where(draws[:, 0] < self.settings.epsilon_end, random_actions, greedy)
            _, terminated, truncated, info = batch.step(actions)
            next_obs = batch.observations()
            for k in range(min(envs, transitions - self.replay.size)):
                self.replay.add(
                    obs[k : k + 1],
                    actions[k : k + 1],
                    info["raw_reward"][k : k + 1],
                    info["charged"][k : k + 1],
                    next_obs[k : k + 1],
                    terminated[k : k + 1].astype(np.float32),
                )
            done = np.flatnonzero(terminated | truncated)
            for index in done:
                batch.reset_one(int(index), first + episodes)
                episodes += 1
            if len(done):
                batch.observe_pilot(done)
                next_obs = batch.observations()
            obs = next_obs


class SACOnlineLearner(OnlineLearner):
    """A SAC copilot learning online: training's replay and update (the target critics
    follow by polyak averaging); it acts deterministically, as deployed. Its model's weights
    hold the target critics and temperature; the update noise is the ``updates``-th
    stream of the seed, so a resumed learner draws afresh."""

    settings: SACConfig

    def _check(self, config: OnlineConfig) -> None:
        if config.target_update is not None:
            raise ConfigError(
                "target_update: a SAC copilot's target critics follow by polyak averaging "
                "(its tau), not copies; leave it out"
            )
        if config.rehearsal:
            raise ConfigError("rehearsal: Double DQN copilots only; leave it out for SAC")

    def _settings(self, run: RunConfig) -> SACConfig:
        return run.sac

    def _new_learner(self, state: dict[str, np.ndarray] | None) -> PopulationSAC:
        actions = len(GATED_ACTION_NAMES)
        learner = PopulationSAC(self.obs_size, actions, [self.seed], self.settings)
        if state is not None:
            learner.load_member_state(0, state)
        learner.update_noise = self._update_noise()
        return learner

    def _update_noise(self) -> MemberDraws:
        """The updates' noise: the seed's stream for the updates made so far."""
        return MemberDraws([self.seed], f"online-sac-update-{self.updates}")

    def _replay(self, capacity: int, seed: int) -> ContinuousReplay:
        actions, batch_size = len(GATED_ACTION_NAMES), self.settings.batch_size
        return ContinuousReplay(capacity, self.obs_size, actions, [seed], batch_size)

    def _greedy_policy(self) -> DeterministicActorPolicy:
        alpha = intervention_alphas([self.model.run.intervention])
        critic = None if alpha is None else self.learner.critic
        return DeterministicActorPolicy(self.learner.actor, critic, alpha)

    def _explore(
        self,
        actions: np.ndarray,
        observations: np.ndarray,
        pilot_actions: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """An action sampled from the policy instead (SAC's exploration; a tolerance
        copilot's gate still the rule's), with probability ``epsilon``."""
        explore = rng.random(len(actions)) < self.config.epsilon
        noise = rng.standard_normal((1, *actions.shape), dtype=np.float32)
        obs = torch.from_numpy(np.asarray(observations, dtype=np.float32))[None]
        sampled = self.learner.act(obs, noise=torch.from_numpy(noise))[0].numpy()
        sampled = self.greedy.gated(sampled, observations, pilot_actions)
        return np.where(explore[:, None], sampled, actions)

    def _deferred(
        self, actions: np.ndarray, pilot_actions: np.ndarray, defer: np.ndarray
    ) -> np.ndarray:
        """The gate closed: the person's command is executed, nothing is charged."""
        actions = np.array(actions, dtype=np.float32)
        actions[defer, GATE] = -1.0
        return actions

    def _optimizers(self) -> dict[str, FlatAdam]:
        learner = self.learner
        optimizers = (learner.actor_optimizer, learner.critic_optimizer, learner.alpha_optimizer)
        return dict(zip(("actor.", "critic.", "alpha."), optimizers, strict=True))

    def _restore_own(self, arrays: dict[str, np.ndarray]) -> None:
        self.learner.update_noise = self._update_noise()


#: The learner of each kind of copilot (``Model.actions``).
_LEARNERS: dict[str, type[OnlineLearner]] = {
    "discrete": DDQNOnlineLearner,
    "continuous": SACOnlineLearner,
}


def saved_models(session: str | Path) -> list[Path]:
    """The session's complete saved models (``models/model-NNNN``), oldest first."""
    folder = Path(session) / MODELS_FOLDER
    if not folder.is_dir():
        return []
    found = [
        (int(m.group(1)), path)
        for path in folder.iterdir()
        if (m := _MODEL_FOLDER.match(path.name)) and (path / SIDECAR_FILE).is_file()
    ]
    return [path for _, path in sorted(found)]


def remove_unfinished_saves(session: str | Path) -> None:
    """Delete the temporary folders of saves that a kill interrupted."""
    folder = Path(session) / MODELS_FOLDER
    if folder.is_dir():
        for path in folder.glob(".model-*.tmp"):
            shutil.rmtree(path, ignore_errors=True)


def fly_episode(batch: CopilotBatch, learner: OnlineLearner, seed: int, episode: int) -> dict:
    """One learning episode of a simulated pilot on environment 0 of ``batch`` (headless:
    benchmarks and tests); returns the task's return, steps and outcome."""
    learner.start_episode(episode, learning=True)
    batch.reset_one(0, seed)
    batch.observe_pilot()
    total = 0.0
    while True:
        obs = batch.observations()
        action = learner.policy(obs, batch.pilot_actions)
        _, terminated, truncated, info = batch.step(action)
        learner.record(
            obs,
            info["copilot_action"][0],
            info["raw_reward"][0],
            info["charged"][0],
            bool(terminated[0]),
        )
        learner.work(None)
        total += float(info["raw_reward"][0])
        if terminated[0] or truncated[0]:
            learner.end_episode(batch.observations())
            return {
                "return": total,
                "steps": int(batch.episode_steps[0]),
                "outcome": str(info["outcome"][0]),
            }
