"""Hooks of the training loop, after Stable-Baselines3's callbacks.

The loop (:class:`iasa.learning.population.TrainingLoop`) only collects
experience, updates the networks and steps the dual variable; everything
else it does is a :class:`Callback`: which weights to keep (a checkpoint
rule), periodic evaluation, progress reports, logging, memory trimming.
A callback sees the loop (its ``step``, ``learner``, ``batch``, ...) and is
called after each finished training episode and after each step.
"""

from __future__ import annotations

import ctypes
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pandas as pd

from iasa.learning.checkpoint import (
    CANDIDATE_BAND,
    CANDIDATES,
    RECHECK_EPISODES,
    BestTrainingMean,
    pick_near_target,
)
from iasa.seeding import RECHECK_SEED, ROTATING_EVAL_SEED, TRAINING_EVAL_SEED

ProgressFn = Callable[[dict[str, Any]], None]
EpisodeFn = Callable[[int, dict[str, Any]], None]


class TrainingLoop(Protocol):
    """What a callback sees of :class:`iasa.learning.population.TrainingLoop`."""

    step: int  # environment steps done
    steps: int  # environment steps in all
    members: int
    epsilon: float  # Double DQN loops only (ProgressReport's default)
    batch: Any  # the population's CopilotBatch (its ``rule`` holds lambda)
    learner: Any  # the PopulationLearner (its ``online`` network)

    def evaluate(self, episodes: int, seed: int | np.ndarray) -> pd.DataFrame: ...


@dataclass(frozen=True)
class Kept:
    """Weights a checkpoint rule kept: a member's state, the lambda then, and the step."""

    state: dict[str, np.ndarray]
    penalty: float
    step: int


class Callback:
    """Does nothing; subclasses override the hooks they need."""

    def on_episode(self, loop: TrainingLoop, member: int, row: dict[str, Any]) -> None:
        """Member ``member``'s training episode just ended; ``row`` is its curve row."""

    def on_step(self, loop: TrainingLoop) -> None:
        """``loop.step`` environment steps (and their updates) are done."""

    def on_end(self, loop: TrainingLoop) -> None:
        """Training is over (the loop holds its final weights)."""


class CheckpointRule(Callback):
    """A callback that keeps weights; ``kept(member)`` is ``None`` until it has some."""

    name = "checkpoint"

    def kept(self, member: int) -> Kept | None:
        raise NotImplementedError


class TrainingMeanCheckpoint(CheckpointRule):
    """The weights at the best mean over a window of training episodes (see ``checkpoint``)."""

    name = "training-mean"

    def __init__(self, rule: BestTrainingMean) -> None:
        self.rule = rule

    def on_episode(self, loop: TrainingLoop, member: int, row: dict[str, Any]) -> None:
        self.rule.on_episode(member, row, loop.learner.online, row["penalty"])

    def kept(self, member: int) -> Kept | None:
        rule = self.rule
        if rule.states[member] is None:
            return None
        return Kept(rule.states[member], float(rule.penalties[member]), int(rule.steps[member]))


class EvaluationCheckpoint(CheckpointRule):
    """Every ``every`` steps, greedy episodes on held-out seeds; keeps the best evaluation.

    Held-out seeds are ``TRAINING_EVAL_SEED + k``, with lambda frozen at its
    current value. Without ``targets`` the best mean (penalised) return is kept: every
    evaluation flies the same episodes, so that their returns compare. With them
    (adaptive) each evaluation flies a new set (evaluation ``i``:
    ``ROTATING_EVAL_SEED + i * episodes + k``), as one fixed set reads the rate of
    every weight high or low alike; the weights of the
    :data:`~iasa.learning.checkpoint.CANDIDATES` best task returns within
    :data:`~iasa.learning.checkpoint.CANDIDATE_BAND` of each member's target are
    candidates (the closest evaluation while none is); at the end
    (:meth:`on_end`) they fly :data:`~iasa.learning.checkpoint.RECHECK_EPISODES`
    fresh episodes (``RECHECK_SEED + k``) and the best task return within
    :data:`~iasa.learning.checkpoint.BAND` there is kept, else the closest rate
    (:func:`~iasa.learning.checkpoint.pick_near_target`). A member whose target is
    NaN (not adaptive, in a mixed population) keeps its best. ``rows[member]`` lists
    every evaluation; the second look's rows say ``recheck``.
    """

    name = "evaluation"

    def __init__(
        self, every: int, episodes: int, members: int, targets: np.ndarray | None = None
    ) -> None:
        self.every, self.episodes, self.targets = every, episodes, targets
        self.rows: list[list[dict[str, Any]]] = [[] for _ in range(members)]
        self.best = np.full(members, -np.inf)
        self.kept_weights: list[Kept | None] = [None] * members
        # adaptive members: (task return, weights) of the candidates, best first
        self.candidates: list[list[tuple[float, Kept]]] = [[] for _ in range(members)]
        self.near = np.zeros(members, dtype=bool)  # some evaluation came within CANDIDATE_BAND
        self.closest = np.full(members, np.inf)  # distance of the fallback while none did

    def _constrained(self, member: int) -> bool:
        return self.targets is not None and not np.isnan(self.targets[member])

    def on_step(self, loop: TrainingLoop) -> None:
        if loop.step % self.every:
            return
        seeds = self._seeds(loop.step // self.every - 1)
        for member, row in self._evaluate(loop, self.episodes, seeds).items():
            self.rows[member].append({"step": loop.step, **row, "recheck": False})
            if self._constrained(member):
                self._add_candidate(member, row, loop)
            elif row["penalised_return"] > self.best[member]:  # what the copilot maximises
                self.best[member] = row["penalised_return"]
                self.kept_weights[member] = self._weights(loop, member)

    def _seeds(self, index: int) -> int | np.ndarray:
        """Each member's first episode seed for evaluation ``index`` (0, 1, ...)."""
        if self.targets is None:
            return TRAINING_EVAL_SEED
        rotating = ROTATING_EVAL_SEED + index * self.episodes
        return np.where(np.isnan(self.targets), TRAINING_EVAL_SEED, rotating)

    @staticmethod
    def _weights(loop: TrainingLoop, member: int) -> Kept:
        penalty = float(loop.batch.rule.penalty[member])
        return Kept(loop.learner.online.member_state(member), penalty, loop.step)

    @staticmethod
    def _evaluate(
        loop: TrainingLoop, episodes: int, seed: int | np.ndarray
    ) -> dict[int, dict[str, float]]:
        table = loop.evaluate(episodes, seed)
        metrics = ["return", "penalised_return", "intervention_rate"]
        means = table.groupby("member")[metrics].mean()
        success = table.assign(s=table["outcome"] == "success").groupby("member")["s"].mean()
        return {
            member: {
                "return": float(means.loc[member, "return"]),
                "penalised_return": float(means.loc[member, "penalised_return"]),
                "intervention_rate": float(means.loc[member, "intervention_rate"]),
                "success": float(success.loc[member]),
            }
            for member in means.index
        }

    def _add_candidate(self, member: int, row: dict[str, float], loop: TrainingLoop) -> None:
        distance = abs(row["intervention_rate"] - self.targets[member])
        candidates = self.candidates[member]
        if distance <= CANDIDATE_BAND:
            if not self.near[member]:  # the first in band: drop the fallback
                candidates.clear()
                self.near[member] = True
            candidates.append((row["return"], self._weights(loop, member)))
            candidates.sort(key=lambda c: -c[0])  # stable: the earlier among equals first
            del candidates[CANDIDATES:]
        elif not self.near[member] and distance < self.closest[member]:  # the fallback
            candidates[:] = [(row["return"], self._weights(loop, member))]
            self.closest[member] = distance
        self.kept_weights[member] = candidates[0][1] if candidates else None

    def on_end(self, loop: TrainingLoop) -> None:
        """The second look: each adaptive member's candidates fly fresh episodes, and the best
        return near the target is kept. The final weights are restored afterwards."""
        members = [m for m, c in enumerate(self.candidates) if len(c) > 1]
        if not members:
            return
        online = loop.learner.online
        final = {m: online.member_state(m) for m in members}
        looks: dict[int, list[dict[str, float]]] = {m: [] for m in members}
        for index in range(max(len(self.candidates[m]) for m in members)):
            loaded = [m for m in members if index < len(self.candidates[m])]
            for m in loaded:
                online.load_member_state(m, self.candidates[m][index][1].state)
            rows = self._evaluate(loop, RECHECK_EPISODES, RECHECK_SEED)
            for m in loaded:
                looks[m].append(rows[m])
                step = self.candidates[m][index][1].step
                self.rows[m].append({"step": step, **rows[m], "recheck": True})
        for m in members:
            online.load_member_state(m, final[m])
            returns = np.array([row["return"] for row in looks[m]])
            rates = np.array([row["intervention_rate"] for row in looks[m]])
            chosen = pick_near_target(returns, rates, float(self.targets[m]))
            self.kept_weights[m] = self.candidates[m][chosen][1]

    def kept(self, member: int) -> Kept | None:
        return self.kept_weights[member]

    def table(self, member: int) -> pd.DataFrame:
        return pd.DataFrame(self.rows[member])


class EpisodeHook(Callback):
    """Calls ``function(member, row)`` after each training episode (logging, TensorBoard)."""

    def __init__(self, function: EpisodeFn) -> None:
        self.function = function

    def on_episode(self, loop: TrainingLoop, member: int, row: dict[str, Any]) -> None:
        self.function(member, row)


class ProgressReport(Callback):
    """Every ``every`` steps (and at the end), a summary of the latest training episodes:
    their mean return and intervention rate, the mean lambda, and what the loop explores
    with (``explores``: a Double DQN loop's epsilon now, a SAC one's mean temperature
    ``alpha`` over those episodes)."""

    def __init__(
        self, function: ProgressFn, every: int, members: int, explores: str = "epsilon"
    ) -> None:
        self.function, self.every, self.explores = function, every, explores
        self.recent: deque[dict[str, Any]] = deque(maxlen=max(20, members))
        self.resumed_from: int | None = None  # the step this training started at

    def on_episode(self, loop: TrainingLoop, member: int, row: dict[str, Any]) -> None:
        self.recent.append(row)

    def on_step(self, loop: TrainingLoop) -> None:
        if self.resumed_from is None:  # 0, or a snapshot's step (rates count what is new)
            self.resumed_from = loop.step - 1
        if loop.step % self.every and loop.step != loop.steps:
            return
        latest = list(self.recent)

        def mean(key: str) -> float:
            return float(np.mean([r[key] for r in latest])) if latest else float("nan")

        explores = loop.epsilon if self.explores == "epsilon" else mean(self.explores)
        self.function(
            {
                "step": loop.step,
                "steps": loop.steps,
                "resumed_from": self.resumed_from,
                "members": loop.members,
                "return": mean("return"),
                "intervention_rate": mean("intervention_rate"),
                "penalty": float(loop.batch.rule.penalty.mean()),
                self.explores: explores,
            }
        )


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


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt's parameters (malloc.h)
#: allocations up to this size come from the heap and are reused, not mapped afresh
KEEP_ALLOCATIONS_UP_TO = 256 * 2**20
#: free memory at the top of the heap is returned to the OS only past this
TRIM_PAST = 512 * 2**20


def reuse_freed_memory() -> None:
    """Let glibc reuse freed memory for large temporaries instead of mapping them afresh.

    glibc serves an allocation above its mmap threshold (128 KB, raised up to 32 MB as
    it goes) with fresh pages and unmaps it when freed, so every update of a large
    population faults its temporaries in again: a SAC update of 44 members (critics
    ``[88, 128, 128]``, 5.8 MB each) took 7,185 page faults and 117 ms, with this
    26 faults and 96 ms (one loaded core; the weights bit for bit the same). The
    memory is kept for the next update; :class:`MemoryTrim` still returns what is
    free every 1,000 steps. Process-wide: set once, at the start of training.
    """
    if _LIBC is not None and hasattr(_LIBC, "mallopt"):
        _LIBC.mallopt(_M_MMAP_THRESHOLD, KEEP_ALLOCATIONS_UP_TO)
        _LIBC.mallopt(_M_TRIM_THRESHOLD, TRIM_PAST)


class MemoryTrim(Callback):
    """Returns freed heap memory to the OS every ``every`` steps."""

    def __init__(self, every: int = 1_000) -> None:
        self.every = every

    def on_step(self, loop: TrainingLoop) -> None:
        if loop.step % self.every == 0:
            release_freed_memory()
