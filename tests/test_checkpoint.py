"""Which weights a run keeps, on hand-made episode streams."""

from __future__ import annotations

import numpy as np

from iasa.learning.checkpoint import BestTrainingMean


class Clock:
    """Stands in for the network: its 'weights' say when they were taken."""

    def __init__(self) -> None:
        self.now = 0

    def member_state(self, member: int) -> dict[str, np.ndarray]:
        return {"taken_at": np.array([self.now, member])}


def feed(kept: BestTrainingMean, member: int, episodes: list[tuple[float, float, float]]) -> Clock:
    """Episodes of (return, raw return, intervention rate); episode k ends at step 10 * (k + 1)."""
    clock = Clock()
    for k, (ret, raw, rate) in enumerate(episodes):
        clock.now = 10 * (k + 1)
        row = {"step": clock.now, "return": ret, "raw_return": raw, "intervention_rate": rate}
        kept.on_episode(member, row, clock, penalty=0.1 * k)
    return clock


def test_keeps_the_end_of_the_best_window_of_penalised_returns() -> None:
    kept = BestTrainingMean(window=2, members=2)
    # windows of 2: means 5, 15, 12.5, 5; raw returns would pick the last window
    feed(kept, 1, [(0, 0, 0), (10, 10, 0), (20, 20, 0), (5, 99, 0), (5, 99, 0)])
    assert kept.steps == [None, 30]
    np.testing.assert_array_equal(kept.states[1]["taken_at"], [30, 1])
    assert kept.penalties[1] == 0.1 * 2
    assert kept.best[1] == 15.0


def test_no_full_window_keeps_nothing() -> None:
    kept = BestTrainingMean(window=10, members=1)
    feed(kept, 0, [(100, 100, 0)] * 9)
    assert kept.states == [None]


def test_window_zero_keeps_nothing() -> None:
    kept = BestTrainingMean(window=0, members=1)
    feed(kept, 0, [(100, 100, 0)] * 3)
    assert kept.states == [None]


def test_adaptive_keeps_the_best_task_return_within_its_target_rate() -> None:
    kept = BestTrainingMean(window=2, members=1, target_rates=np.array([0.3]))
    episodes = [
        (-50, 300, 0.9),  # the best task return, far over the target: not eligible
        (-40, 280, 0.7),
        (0, 150, 0.2),  # window (280, 150) has mean rate 0.45 > 0.3
        (0, 120, 0.3),  # window (150, 120): rate 0.25, raw mean 135 -> kept
        (50, 100, 0.1),  # window (120, 100): eligible but worse; penalised return is higher
    ]
    feed(kept, 0, episodes)
    assert kept.steps == [40]
    assert kept.best[0] == 135.0
