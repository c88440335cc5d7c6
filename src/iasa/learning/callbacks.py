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

from iasa.learning.checkpoint import BestTrainingMean, keep_near_target
from iasa.seeding import TRAINING_EVAL_SEED

ProgressFn = Callable[[dict[str, Any]], None]
EpisodeFn = Callable[[int, dict[str, Any]], None]


class TrainingLoop(Protocol):
    """What a callback sees of :class:`iasa.learning.population.TrainingLoop`."""

    step: int  # environment steps done
    steps: int  # environment steps in all
    members: int
    epsilon: float
    batch: Any  # the population's CopilotBatch (its ``rule`` holds lambda)
    learner: Any  # the PopulationLearner (its ``online`` network)

    def evaluate(self, episodes: int, seed: int) -> pd.DataFrame: ...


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
    current value. Without ``targets`` the best mean (penalised) return is kept;
    with them (adaptive) the best return within the band around each member's
    target, else the closest (:func:`~iasa.learning.checkpoint.keep_near_target`);
    a member whose target is NaN (not adaptive, in a mixed population) keeps its best.
    ``rows[member]`` lists every evaluation.
    """

    name = "evaluation"

    def __init__(
        self, every: int, episodes: int, members: int, targets: np.ndarray | None = None
    ) -> None:
        self.every, self.episodes, self.targets = every, episodes, targets
        self.rows: list[list[dict[str, Any]]] = [[] for _ in range(members)]
        self.best = np.full(members, -np.inf)
        self.closest = np.full(members, np.inf)  # adaptive: distance of the kept one to the target
        self.kept_weights: list[Kept | None] = [None] * members

    def on_step(self, loop: TrainingLoop) -> None:
        if loop.step % self.every:
            return
        table = loop.evaluate(self.episodes, TRAINING_EVAL_SEED)
        metrics = ["return", "penalised_return", "intervention_rate"]
        means = table.groupby("member")[metrics].mean()
        success = table.assign(s=table["outcome"] == "success").groupby("member")["s"].mean()
        for member in range(len(self.rows)):
            score = float(means.loc[member, "penalised_return"])  # what the copilot maximises
            rate = float(means.loc[member, "intervention_rate"])
            self.rows[member].append(
                {
                    "step": loop.step,
                    "return": float(means.loc[member, "return"]),
                    "penalised_return": score,
                    "intervention_rate": rate,
                    "success": float(success.loc[member]),
                }
            )
            if self.targets is not None and not np.isnan(self.targets[member]):
                keep, best, self.closest[member] = keep_near_target(
                    score, abs(rate - self.targets[member]), self.best[member], self.closest[member]
                )
            else:
                keep, best = score > self.best[member], score
            if keep:
                self.best[member] = best
                penalty = float(loop.batch.rule.penalty[member])
                self.kept_weights[member] = Kept(
                    loop.learner.online.member_state(member), penalty, loop.step
                )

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
    """Every ``every`` steps (and at the end), a summary of the latest training episodes."""

    def __init__(self, function: ProgressFn, every: int, members: int) -> None:
        self.function, self.every = function, every
        self.recent: deque[dict[str, Any]] = deque(maxlen=max(20, members))

    def on_episode(self, loop: TrainingLoop, member: int, row: dict[str, Any]) -> None:
        self.recent.append(row)

    def on_step(self, loop: TrainingLoop) -> None:
        if loop.step % self.every and loop.step != loop.steps:
            return
        latest = list(self.recent)

        def mean(key: str) -> float:
            return float(np.mean([r[key] for r in latest])) if latest else float("nan")

        self.function(
            {
                "step": loop.step,
                "steps": loop.steps,
                "members": loop.members,
                "return": mean("return"),
                "intervention_rate": mean("intervention_rate"),
                "penalty": float(loop.batch.rule.penalty.mean()),
                "epsilon": loop.epsilon,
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


class MemoryTrim(Callback):
    """Returns freed heap memory to the OS every ``every`` steps."""

    def __init__(self, every: int = 1_000) -> None:
        self.every = every

    def on_step(self, loop: TrainingLoop) -> None:
        if loop.step % self.every == 0:
            release_freed_memory()
