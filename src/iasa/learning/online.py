"""Learning during play: a saved copilot keeps learning from the episodes it flies.

:class:`OnlineLearner` is training's own machinery on one lander: the
transitions the copilot is flown in go into a :class:`PopulationReplay`, and
:class:`PopulationLearner` makes the Double DQN update on samples of it, with
the lambda of the flight's :class:`~iasa.interventions.InterventionRule` as
:func:`~iasa.learning.population.learning_penalty` gives it (a conditioned
copilot: the lambda each transition observed). The DDQN settings (learning
rate, gamma, batch, replay capacity, target copies, gradient clip) are the
model's own, from its sidecar, unless :class:`OnlineConfig` overrides them.
Unlike training the copilot acts greedily (``epsilon`` 0 by default: a person
is flying) and lambda stays frozen, as in play.

Rehearsal. A model does not ship its training replay, so by default the
person's first transitions are all the learner has: a few hundred correlated
steps (a noop-trained copilot fine-tuned so was hovering to timeouts within
its first learning episode). ``OnlineConfig.rehearsal`` transitions of the
copilot flown as at the end of its training (its own pilot, this lambda,
``epsilon_end``) are put in the replay first (rows of no session episode,
saved and resumed with the rest), so updates sample both what it knew and what
the person shows it. Off by default: in ``benchmarks/finetune_scripted.py``
neither it nor the other settings made 30 learning episodes measurably help.

Not dropping frames. A person sees one frame per environment step, so updates
must not delay a frame. :meth:`OnlineLearner.work` takes a *deadline*: it
runs the updates owed (``updates_per_step`` per stored transition) only while
one more fits before the deadline, judged by the slowest recent update, and
keeps the rest owed for the next frame. The game loop passes ``frame start +
frame_share / fps``: updates use the time the frame would otherwise sleep, so
no frame spends more than ``frame_share`` of its time (plus at most one
update's overshoot) on learning. We chose this over a background thread: an
update of one small network is a few hundred microseconds of mostly Python,
so a thread would hold the GIL against the game loop anyway, and it would
need a lock (or copies) around the weights the policy reads every frame;
inline updates cost no synchronisation and, without a deadline (``fps 0``,
tests, the headless benchmark), run exactly the owed ratio, deterministically.
At the end of a learning episode whatever is still owed is paid before the
model is saved, so the saved model is the one that flies next.

Saving. After each learning episode :meth:`OnlineLearner.save` writes the
model with :func:`iasa.models.save_model` (weights, then the usual sidecar,
with an ``online`` entry listing the episodes it learned from) and the
learner's state (replay, Adam moments, target network, counters) into a
temporary folder, then renames it ``models/model-NNNN`` (``NNNN`` = the
session episode it was saved after): a folder appears complete or not at all,
so a kill at any moment leaves the last saved model intact.
:meth:`OnlineLearner.resume` continues from the newest one.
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
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError, check_number, check_whole
from iasa.interventions import InterventionRule
from iasa.learning.ddqn import PopulationLearner
from iasa.learning.policy import PopulationPolicy
from iasa.learning.population import learning_penalty, make_batch
from iasa.learning.replay import Batch, PopulationReplay
from iasa.models import SIDECAR_FILE, Model, load_model, save_model
from iasa.seeding import member_rng, member_seed

MODELS_FOLDER = "models"  # in a session folder: one model-NNNN per learning episode
LEARNER_FILE = "learner.npz"  # beside the newest model: what resuming needs besides weights
_MODEL_FOLDER = re.compile(r"^model-(\d+)$")


@dataclass(frozen=True)
class OnlineConfig:
    """How a copilot learns while it flies; ``None`` takes the model's own DDQN setting."""

    updates_per_step: float | None = None  # None: 1 / ddqn.train_freq, as in training
    learning_starts: int | None = None  # transitions stored before the first update; None: batch
    frame_share: float = 0.75  # updates may run until this share of a frame's time has passed
    learning_rate: float | None = None  # Adam's step size; None: the model's
    target_update: int | None = None  # updates between target copies; None: as in training
    epsilon: float = 0.0  # share of random actions in learning episodes (0: greedy)
    # transitions of the copilot flown with its own training pilot, put in the replay before
    # the person's (0: none); they keep what it learned in view while it adapts
    rehearsal: int = 0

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


class OnlineLearner:
    """One copilot learning from the transitions it is flown in (see the module docstring).

    Per step: :meth:`record` the transition (its next observation is the one
    recorded next, so a person's next keys are in it); :meth:`work` pays
    owed updates. Per episode: :meth:`start_episode` (learning or frozen) and
    :meth:`end_episode`. ``policy`` is the greedy policy on the learning weights.
    """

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
        self.model, self.rule = model, rule
        self.config = config or OnlineConfig()
        self.ddqn = run.ddqn
        self.ratio = self.config.updates_per_step or 1.0 / self.ddqn.train_freq
        self.learning_starts = self.config.learning_starts
        if self.learning_starts is None:
            self.learning_starts = self.ddqn.batch_size
        # by default the target copies every target_update steps' worth of updates, as in training
        self.target_every = self.config.target_update or max(
            1, round(self.ddqn.target_update * self.ratio)
        )
        self.seed = seed
        # a tiny network: extra threads cost more than they give (as in training); with two
        # threads on a busy two-core machine an update took 24 ms instead of 0.9
        torch.set_num_threads(1)  # play sets it too; benchmarks and tests may not
        sizes = [int(size) for size in model.meta["network"]["sizes"]]
        learning_rate = self.config.learning_rate or self.ddqn.learning_rate
        self.learner = PopulationLearner(
            sizes, [seed], replace(self.ddqn, learning_rate=learning_rate)
        )
        self.learner.online.load_member_state(0, model.state)
        self.learner.sync_target()
        self.replay = self._new_replay(sizes[0], transitions=0)
        self.row_episodes = np.full(self.ddqn.buffer_size, -1, dtype=np.int64)
        self.greedy = PopulationPolicy.of_runs(self.learner.online, [run])
        self._explore_rng: np.random.Generator | None = None
        self.transitions = self.updates = 0  # stored / made, over the whole session
        self.owed = 0.0  # updates due but not yet made (no time left in their frame)
        self.learned_from: list[int] = []  # session episodes that gave transitions
        self.learning = False
        self.episode = -1
        self._pending: tuple[np.ndarray, int, float, float, bool] | None = None
        self._episode_transitions = 0
        self._update_seconds = self._warm_up(sizes)  # the slowest recent update (decays slowly)
        self.worst_frame_seconds = 0.0  # the most time one work() call spent updating
        if rehearse and self.config.rehearsal:
            self._rehearse(self.config.rehearsal)

    def _warm_up(self, sizes: list[int]) -> float:
        """Time an update of a scratch learner (PyTorch's first calls are slow, so they are
        paid here, before the window opens); returns twice that, a first estimate."""
        scratch = PopulationLearner(sizes, [0], self.ddqn)
        size = self.ddqn.batch_size
        zeros = torch.zeros(1, size)
        obs = torch.zeros(1, size, sizes[0])
        batch = Batch(obs, zeros.long(), zeros, zeros, obs, zeros)
        scratch.update(batch, torch.zeros(1))
        started = time.perf_counter()
        scratch.update(batch, torch.zeros(1))
        return 2.0 * (time.perf_counter() - started)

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
            actions = np.where(draws[:, 0] < self.ddqn.epsilon_end, random_actions, greedy)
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

    def _new_replay(self, obs_size: int, transitions: int) -> PopulationReplay:
        """A replay whose sampling stream derives from the seed and the transitions so far."""
        seed = member_seed(self.seed, f"online-replay-{transitions}")
        return PopulationReplay(self.ddqn.buffer_size, obs_size, [seed], self.ddqn.batch_size)

    # -- per episode and step ------------------------------------------------------------
    def start_episode(self, episode: int, learning: bool) -> None:
        """A new episode (session number ``episode``): learning, or frozen (nothing stored)."""
        self._pending = None
        self.episode, self.learning = episode, learning
        self._episode_transitions = 0
        # each episode's own stream: a resumed session explores as an unbroken one would
        self._explore_rng = member_rng(self.seed, f"online-explore-{episode}")

    def policy(self, observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        """The copilot's actions: greedy on the learning weights; in a learning episode,
        with probability ``epsilon``, a uniformly random action instead."""
        actions = self.greedy(observations, pilot_actions)
        if self.learning and self.config.epsilon > 0.0:
            draws = self._explore_rng.random((len(actions), 2))
            explore = draws[:, 0] < self.config.epsilon
            actions = np.where(explore, (draws[:, 1] * NUM_ACTIONS).astype(np.int64), actions)
        return actions

    def record(
        self,
        obs: np.ndarray,
        action: int,
        raw_reward: float,
        charged: bool,
        terminated: bool,
    ) -> None:
        """The copilot proposed ``action`` on observation ``obs`` (``[obs]`` or ``[1, obs]``)
        and the step paid ``raw_reward`` (``charged``: it pays lambda). ``obs`` is also the
        next observation of the step recorded before it."""
        if not self.learning:
            return
        obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        if self._pending is not None:
            self._store(obs)
        self._pending = (obs, int(action), float(raw_reward), float(charged), bool(terminated))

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
            np.array([action]),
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
        if made:
            self.worst_frame_seconds = max(self.worst_frame_seconds, now - started)
        return made

    def _update(self) -> None:
        """One Double DQN update as in training; the target copy when due."""
        sample = self.replay.sample()
        penalty = learning_penalty(sample.obs, self.rule.penalty, self.rule.is_conditioned)
        losses = self.learner.update(sample, penalty)
        found = self.learner.non_finite(losses) or self.learner.non_finite_weights()
        if found is not None:
            raise ConfigError(
                f"learning: the copilot's {found[0]} became NaN or infinite after "
                f"{self.updates} updates; the last saved model is kept"
            )
        self.updates += 1
        if self.updates % self.target_every == 0:
            self.learner.sync_target()

    # -- saving and resuming -----------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """The learning weights (what the copilot flies with now)."""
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
        optimizer = self.learner.optimizer
        arrays = {
            "obs": replay.obs[0, order].numpy(),
            "actions": replay.actions[0, order].numpy(),
            "raw_rewards": replay.raw_rewards[0, order].numpy(),
            "charged": replay.charged[0, order].numpy(),
            "next_obs": replay.next_obs[0, order].numpy(),
            "terminated": replay.terminated[0, order].numpy(),
            "episodes": self.row_episodes[order],
            "exp_avg": optimizer.exp_avg.numpy(),
            "exp_avg_sq": optimizer.exp_avg_sq.numpy(),
            "adam_steps": optimizer.steps.numpy(),
            "counters": np.array([self.transitions, self.updates], dtype=np.int64),
        }
        for name, value in self.learner.target.member_state(0).items():
            arrays[f"target.{name}"] = value
        return arrays

    def _restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue from a saved learner state: its replay, Adam moments, target network."""
        self.transitions, self.updates = (int(v) for v in arrays["counters"])
        self.replay = self._new_replay(self.replay.obs_size, self.transitions)
        for i in range(len(arrays["episodes"])):
            self.row_episodes[self.replay.position] = arrays["episodes"][i]
            self.replay.add(
                arrays["obs"][i][None],
                arrays["actions"][i][None],
                arrays["raw_rewards"][i][None],
                arrays["charged"][i][None],
                arrays["next_obs"][i][None],
                arrays["terminated"][i][None],
            )
        optimizer = self.learner.optimizer
        optimizer.exp_avg.copy_(torch.from_numpy(arrays["exp_avg"]))
        optimizer.exp_avg_sq.copy_(torch.from_numpy(arrays["exp_avg_sq"]))
        optimizer.steps.copy_(torch.from_numpy(arrays["adam_steps"]))
        target = {
            k.removeprefix("target."): v for k, v in arrays.items() if k.startswith("target.")
        }
        self.learner.target.load_member_state(0, target)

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
            obs, int(action[0]), info["raw_reward"][0], info["charged"][0], bool(terminated[0])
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
