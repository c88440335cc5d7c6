"""Which weights a training run keeps: the anchors' best training mean, by default.

The anchors keep the checkpoint with the best mean return over the last 100
training episodes. DQN on Lunar Lander often collapses late in training (in
one 500k-step run here, a copilot landed 92% of its training episodes between
250k and 300k steps and 16% in its last 50k), so the final weights are a poor
choice.

The score of a window is the return the copilot is trained on (after
penalties, with the lambda in force). The adaptive method's lambda moves, so
its penalised returns are not comparable over time: it keeps the best task
return among windows whose mean intervention rate is within its target, the
constrained problem it solves.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from iasa.learning.network import StackedMLP


class BestTrainingMean:
    """Per member: the weights, lambda and step at its best ``window``-episode training mean."""

    def __init__(self, window: int, members: int, target_rates: np.ndarray | None = None) -> None:
        self.window = window
        self.target_rates = target_rates
        self.scores: list[deque[float]] = [deque(maxlen=window) for _ in range(members)]
        self.rates: list[deque[float]] = [deque(maxlen=window) for _ in range(members)]
        self.best = np.full(members, -np.inf)
        self.states: list[dict[str, np.ndarray] | None] = [None] * members
        self.penalties: list[float | None] = [None] * members
        self.steps: list[int | None] = [None] * members

    def on_episode(
        self, member: int, row: dict[str, Any], network: StackedMLP, penalty: float
    ) -> None:
        """Record a finished training episode; keep the weights if the window is the best yet."""
        if self.window == 0:
            return
        constrained = self.target_rates is not None
        scores, rates = self.scores[member], self.rates[member]
        scores.append(row["raw_return"] if constrained else row["return"])
        rates.append(row["intervention_rate"])
        if len(scores) < self.window:
            return
        if constrained and np.mean(rates) > self.target_rates[member]:
            return
        score = float(np.mean(scores))
        if score <= self.best[member]:
            return
        self.best[member] = score
        self.states[member] = network.member_state(member)
        self.penalties[member] = penalty
        self.steps[member] = int(row["step"])
