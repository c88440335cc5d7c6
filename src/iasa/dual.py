"""How the adaptive method's lambda moves toward its target intervention rate.

Every rule works on arrays with one entry per environment (one copilot each)
and sees two kinds of events: a step (:meth:`DualState.on_step`) and a
finished episode (:meth:`DualState.on_episode`). Each event says whether the
copilot's *greedy* decision intervened (what it will do when deployed) and
whether training has *settled* (epsilon at its floor); the paper's rule also
sees the executed intervention, exploration included.

- ``paper`` (Tan et al.): after every step ``lambda <- max(0, lambda - eta (c - I))``
  with ``I`` the executed intervention, random exploration included.
- ``greedy``: the same per-step step, on the greedy decision, and only once
  epsilon has reached its floor (exploration does not move lambda).
- ``window``: after each settled episode, one step on the mean excess of the
  last :data:`WINDOW` episodes, ``lambda <- max(0, lambda + eta * mean(I_e - c T_e))``
  (``I_e`` greedy interventions, ``T_e`` steps of episode ``e``), as OmniSafe and
  Safe-Policy-Optimization drive lambda from episode costs.
- ``pid``: Stooke et al.'s PID Lagrangian, as in OmniSafe, on the episode cost
  ``I_e`` with limit ``c T_e``: ``I <- max(0, I + Ki e)``, ``lambda = clip(Kp
  EMA(e) + I + Kd max(0, EMA(cost) - EMA(cost)[-delay]), 0, cap)``; OmniSafe's
  defaults Kp 0.1, Kd 0.01, EMA 0.95, delay 10, cap 100, and Ki = eta (0.01
  by default, OmniSafe's Ki), so its integral moves as fast as the paper's rule.

In the episode-count units used here the integral of ``window`` and ``pid``
moves by ``eta`` per unit of excess interventions, as the per-step rules do.
"""

from __future__ import annotations

from collections import deque

import numpy as np

DUAL_RULES = ("paper", "greedy", "window", "pid")
WINDOW = 20  # episodes in the rolling window of the ``window`` rule
PID_KP, PID_KD = 0.1, 0.01  # Ki is the dual step size
PID_EMA = 0.95
PID_DELAY = 10  # episodes back that the derivative term compares with
PENALTY_CAP = 100.0  # the PID rule's cap on lambda


def dual_step(
    penalty: np.ndarray,
    target_rate: float | np.ndarray,
    dual_lr: float | np.ndarray,
    intervened: np.ndarray,
) -> np.ndarray:
    """One dual-ascent step: ``max(0, lambda - dual_lr * (target_rate - I))``."""
    step = np.asarray(dual_lr) * (
        np.asarray(target_rate) - np.asarray(intervened, dtype=np.float64)
    )
    return np.maximum(0.0, np.asarray(penalty, dtype=np.float64) - step)


class DualState:
    """What the dual rule of ``N`` copilots remembers besides lambda (see the module docstring).

    Lambda itself (``[N]``) is owned by :class:`~iasa.interventions.InterventionRule`:
    :meth:`on_step` and :meth:`on_episode` take it and return it moved, so it is
    stored in one place. ``penalty`` at construction and in :meth:`restart` only
    starts the PID rule's integral.
    """

    def __init__(
        self, rule: str, target_rate: np.ndarray, dual_lr: np.ndarray, penalty: np.ndarray
    ) -> None:
        if rule not in DUAL_RULES:
            raise ValueError(f"dual rule {rule!r}; choose one of {DUAL_RULES}")
        self.rule = rule
        self.target_rate = np.asarray(target_rate, dtype=np.float64)
        self.dual_lr = np.asarray(dual_lr, dtype=np.float64)
        start = np.asarray(penalty, dtype=np.float64)
        n = len(start)
        self.excess: list[deque[float]] = [deque(maxlen=WINDOW) for _ in range(n)]
        self.integral = start.copy()
        self.delta_p = np.zeros(n)
        self.cost_d = np.zeros(n)
        self.cost_history: list[deque[float]] = [deque(maxlen=PID_DELAY) for _ in range(n)]

    def restart(self, index: int, penalty: float) -> None:
        """Copilot ``index`` starts again from ``penalty`` with an empty history."""
        self.excess[index].clear()
        self.integral[index] = penalty
        self.delta_p[index] = self.cost_d[index] = 0.0
        self.cost_history[index].clear()

    def on_step(
        self, penalty: np.ndarray, executed: np.ndarray, greedy: np.ndarray, settled: bool
    ) -> np.ndarray:
        """Lambda after a training step (``executed``/``greedy`` intervention flags)."""
        if self.rule == "paper":
            return dual_step(penalty, self.target_rate, self.dual_lr, executed)
        if self.rule == "greedy" and settled:
            return dual_step(penalty, self.target_rate, self.dual_lr, greedy)
        return penalty

    def on_episode(
        self,
        penalty: np.ndarray,
        index: int,
        greedy_interventions: int,
        steps: int,
        settled: bool,
    ) -> float:
        """Copilot ``index``'s lambda after it finished an episode of ``steps`` steps."""
        if self.rule not in ("window", "pid") or not settled:
            return float(penalty[index])
        excess = greedy_interventions - self.target_rate[index] * steps
        if self.rule == "window":
            self.excess[index].append(excess)
            mean = float(np.mean(self.excess[index]))
            return max(0.0, float(penalty[index]) + self.dual_lr[index] * mean)
        self.integral[index] = max(0.0, self.integral[index] + self.dual_lr[index] * excess)
        self.delta_p[index] = PID_EMA * self.delta_p[index] + (1 - PID_EMA) * excess
        self.cost_d[index] = PID_EMA * self.cost_d[index] + (1 - PID_EMA) * greedy_interventions
        history = self.cost_history[index]
        derivative = max(0.0, self.cost_d[index] - history[0]) if history else 0.0
        history.append(self.cost_d[index])
        output = PID_KP * self.delta_p[index] + self.integral[index] + PID_KD * derivative
        return min(max(0.0, output), PENALTY_CAP)
