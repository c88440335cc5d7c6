"""Which weights a training run keeps (:data:`CHECKPOINTS`; ``evaluation`` by default).

DQN on Lunar Lander often collapses late in training (in one 500k-step run
here, a copilot landed 92% of its training episodes between 250k and 300k
steps and 16% in its last 50k), so the final weights are a poor choice. The
anchors keep the checkpoint with the best mean return over the last 100
training episodes (``training-mean``). By default a run keeps the best of its
periodic greedy evaluations on held-out episodes (``evaluation``: every
``CHECKPOINT_EVAL_EVERY`` steps, seeds 2,000,000 + k): over 32 copilots of
three methods (100k steps) it kept weights returning 96/98/22 on the
evaluation episodes against 65/58/1 for the training mean and 47/39/-12 for
the final weights, for about 18% more training time (README). A run too short
for an evaluation keeps its final weights.

The score of a window is the return the copilot is trained on (after
penalties, with the lambda in force). The adaptive method's lambda moves, so
its penalised returns are not comparable over time; it solves a constrained
problem, and :data:`ADAPTIVE_CHECKPOINTS` are the ways to pick its weights:

- ``within``: the best task return among windows whose mean (executed,
  exploration included) intervention rate is at most the target;
- ``band``: the best task return among windows whose mean *greedy*
  intervention rate (what the copilot does when deployed) is within
  :data:`BAND` of the target; if no window ever is, the window closest to it;
- ``final``: the final weights;
- ``evaluation``: every ``CHECKPOINT_EVAL_EVERY`` steps the greedy copilot flies
  held-out episodes (seeds 2,000,000 + k, not the evaluation's); the weights of
  the :data:`CANDIDATES` best task returns among evaluations whose rate is
  within :data:`CANDIDATE_BAND` of the target are candidates (the closest
  evaluation while none is). At the end the candidates fly
  :data:`RECHECK_EPISODES` fresh episodes (seeds 4,000,000 + k), and the best
  task return there within :data:`BAND` of the target is kept (else the
  closest). One fixed set of 20 episodes can be harder or easier than most:
  it put the rate of two sensor copilots 0.02-0.07 above their rates on 200
  other episodes, so keeping by it alone undershot the target (the sensor
  pilot's kept weights by 0.027 on average); the second look on other episodes removes that bias
  (``benchmarks/adaptive_selection.py``: mean miss 0.010 and 20 of 20 cells
  within 0.03, against 0.016 and 18 of 20). See
  :class:`iasa.learning.callbacks.EvaluationCheckpoint`.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from iasa.errors import ConfigError, check_choice
from iasa.learning.network import StackedMLP

ADAPTIVE_CHECKPOINTS = ("within", "band", "final", "evaluation")
#: the rules for every other run (``DDQNConfig.checkpoint``; ``evaluation`` by default)
CHECKPOINTS = ("evaluation", "training-mean", "final")
# the ``evaluation`` rule, unless a run sets ``eval_every``: greedy held-out episodes
# this often, this many
CHECKPOINT_EVAL_EVERY = 10_000
CHECKPOINT_EVAL_EPISODES = 20
BAND = 0.02  # the ``band`` rule's tolerance around the target rate
CANDIDATE_BAND = 0.05  # ``evaluation``: how near the target a candidate's first look must be
CANDIDATES = 4  # ``evaluation``: candidates kept for the second look
RECHECK_EPISODES = 50  # ``evaluation``: episodes of the second look


def evaluation_schedule(rule: str, eval_every: int, eval_episodes: int) -> tuple[int, int]:
    """How often and on how many episodes a run's weights are evaluated: the run's own
    ``eval_every`` if set, else, under the ``evaluation`` rule, every
    :data:`CHECKPOINT_EVAL_EVERY` steps on :data:`CHECKPOINT_EVAL_EPISODES` episodes
    (``eval_every`` 0: no evaluation). Both trainers ask here."""
    if rule == "evaluation" and not eval_every:
        return CHECKPOINT_EVAL_EVERY, CHECKPOINT_EVAL_EPISODES
    return eval_every, eval_episodes


def check_evaluation_period(period: str, eval_every: int, rules: dict[str, str]) -> None:
    """Refuse a set ``eval_every`` (named ``period``) beside a rule that is not the
    evaluation rule: ``rules`` maps each rule in force, named as its caller shows it
    (``--checkpoint``, ``ddqn.checkpoint``), to its value. The period times only the
    evaluation rule, and :func:`evaluation_schedule` would let it override the others."""
    for name, rule in rules.items():
        if eval_every and rule != "evaluation":
            raise ConfigError(
                f"{period}: {eval_every} sets when the evaluation rule evaluates, but {name} "
                f"is {rule!r}; make it 'evaluation' or leave {period} out"
            )


def pick_near_target(returns: np.ndarray, rates: np.ndarray, target: float) -> int:
    """The index of the best return within :data:`BAND` of ``target`` (the first among
    equals), or of the rate closest to it if none is: :func:`keep_near_target` over
    the candidates in order."""
    chosen, best, closest = 0, -np.inf, np.inf
    for index, (score, rate) in enumerate(zip(returns, rates, strict=True)):
        keep, best, closest = keep_near_target(float(score), abs(rate - target), best, closest)
        chosen = index if keep else chosen
    return chosen


def keep_near_target(
    score: float, distance: float, best: float, closest: float
) -> tuple[bool, float, float]:
    """The ``band`` and ``evaluation`` rules' choice for one candidate.

    ``distance``: |rate - target| of the candidate; ``best``: the best score kept
    within :data:`BAND` so far (-inf if none); ``closest``: the smallest distance
    kept while none was within. Returns (keep it, new best, new closest).
    """
    if distance > BAND:  # outside the band: kept only while nothing was inside
        if best > -np.inf or distance >= closest:
            return False, best, closest
        return True, -np.inf, distance
    return score > best, max(score, best), 0.0


class BestTrainingMean:
    """Per member: the weights, lambda and step at its best ``window``-episode training mean.

    With ``target_rates`` (the adaptive method) windows are chosen by ``rule``
    (see the module docstring); ``final`` keeps nothing here. A NaN target (a
    member of another method in a mixed population) keeps the best penalised window.
    """

    def __init__(
        self,
        window: int,
        members: int,
        target_rates: np.ndarray | None = None,
        rule: str = "within",
    ) -> None:
        check_choice("adaptive_checkpoint", rule, ADAPTIVE_CHECKPOINTS)
        by_windows = target_rates is None or rule in ("within", "band")
        self.window = window if by_windows else 0
        self.target_rates = target_rates
        self.rule = rule
        self.scores: list[deque[float]] = [deque(maxlen=window) for _ in range(members)]
        self.rates: list[deque[float]] = [deque(maxlen=window) for _ in range(members)]
        self.best = np.full(members, -np.inf)
        self.best_distance = np.full(members, np.inf)  # band: closest miss so far
        self.states: list[dict[str, np.ndarray] | None] = [None] * members
        self.penalties: list[float | None] = [None] * members
        self.steps: list[int | None] = [None] * members

    def on_episode(
        self, member: int, row: dict[str, Any], network: StackedMLP, penalty: float
    ) -> None:
        """Record a finished training episode; keep the weights if the window is the best yet."""
        if self.window == 0:
            return
        constrained = self.target_rates is not None and not np.isnan(self.target_rates[member])
        band = constrained and self.rule == "band"
        scores, rates = self.scores[member], self.rates[member]
        scores.append(row["return"] if constrained else row["penalised_return"])
        rates.append(row["greedy_rate"] if band else row["intervention_rate"])
        if len(scores) < self.window:
            return
        score = float(np.mean(scores))
        if band:
            distance = abs(float(np.mean(rates)) - self.target_rates[member])
            keep, best, self.best_distance[member] = keep_near_target(
                score, distance, self.best[member], self.best_distance[member]
            )
            if keep:
                self._keep(member, row, network, penalty, best)
            return
        if constrained and np.mean(rates) > self.target_rates[member]:
            return
        if score <= self.best[member]:
            return
        self._keep(member, row, network, penalty, score)

    def _keep(
        self, member: int, row: dict[str, Any], network: StackedMLP, penalty: float, score: float
    ) -> None:
        self.best[member] = score
        self.states[member] = network.member_state(member)
        self.penalties[member] = penalty
        self.steps[member] = int(row["step"])
