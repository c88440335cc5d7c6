"""Which weights a run keeps, on hand-made episode streams."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.learning.callbacks import EvaluationCheckpoint
from iasa.learning.checkpoint import CANDIDATES, BestTrainingMean, pick_near_target
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.sac_config import SACConfig
from iasa.seeding import RECHECK_SEED, ROTATING_EVAL_SEED, TRAINING_EVAL_SEED


class Clock:
    """Stands in for the network: its 'weights' say when they were taken."""

    def __init__(self) -> None:
        self.now = 0

    def member_state(self, member: int) -> dict[str, np.ndarray]:
        return {"taken_at": np.array([self.now, member])}


def feed(kept: BestTrainingMean, member: int, episodes: list[tuple[float, float, float]]) -> Clock:
    """Episodes of (penalised return, task return, intervention rate); episode k ends at
    step 10 * (k + 1)."""
    clock = Clock()
    for k, (ret, raw, rate) in enumerate(episodes):
        clock.now = 10 * (k + 1)
        row = {"step": clock.now, "penalised_return": ret, "return": raw, "intervention_rate": rate}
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


def feed_greedy(kept: BestTrainingMean, episodes: list[tuple[float, float]]) -> None:
    """Episodes of (task return, greedy rate); the executed rate is always 0.9."""
    clock = Clock()
    for k, (raw, greedy) in enumerate(episodes):
        clock.now = 10 * (k + 1)
        row = {
            "step": clock.now,
            "penalised_return": -1.0,
            "return": raw,
            "intervention_rate": 0.9,
            "greedy_rate": greedy,
        }
        kept.on_episode(0, row, clock, penalty=0.1 * k)


def test_band_keeps_the_best_task_return_whose_greedy_rate_is_near_the_target() -> None:
    kept = BestTrainingMean(window=2, members=1, target_rates=np.array([0.3]), rule="band")
    episodes = [
        (300, 0.0),  # the best task return, but the greedy copilot hardly intervenes
        (280, 0.1),
        (150, 0.3),  # window (280, 150): greedy rate 0.2, outside the band
        (120, 0.31),  # window (150, 120): rate 0.305, inside; kept
        (100, 0.3),  # inside but worse
    ]
    feed_greedy(kept, episodes)
    assert kept.steps == [40] and kept.best[0] == 135.0


def test_band_keeps_the_closest_window_while_none_is_inside() -> None:
    kept = BestTrainingMean(window=2, members=1, target_rates=np.array([0.3]), rule="band")
    feed_greedy(kept, [(0, 0.0), (0, 0.1), (900, 0.0), (0, 0.2)])  # rates .05, .05, .1
    assert kept.steps == [40]  # the closest (0.1 from 0.3), though its return is not the best
    feed_greedy(kept, [(0, 0.3), (0, 0.3), (0, 0.0)])
    assert kept.steps == [20]  # (restarted clock) the first window inside the band wins


def test_final_rule_keeps_nothing_so_the_final_weights_are_used() -> None:
    kept = BestTrainingMean(window=2, members=1, target_rates=np.array([0.3]), rule="final")
    feed_greedy(kept, [(100, 0.3)] * 4)
    assert kept.states == [None]


class FakeOnline:
    """A population whose member ``m``'s 'weights' are one number (the step they are from)."""

    def __init__(self, members: int) -> None:
        self.w = np.zeros(members)

    def member_state(self, member: int) -> dict[str, np.ndarray]:
        return {"w": np.array([self.w[member]])}

    def load_member_state(self, member: int, state: dict[str, np.ndarray]) -> None:
        self.w[member] = state["w"][0]


class FakeLoop:
    """A training loop whose greedy evaluations are scripted per member, weights and set:
    ``looks[seed][member][weights] = (intervention rate, task return)``, where ``seed`` is
    ``RECHECK_SEED`` for the second look and ``TRAINING_EVAL_SEED`` for any periodic one
    (fixed or rotating). ``seeds`` records each member's first seed of every evaluation."""

    def __init__(self, looks: dict[int, list[dict[int, tuple[float, float]]]]) -> None:
        self.looks = looks
        members = len(next(iter(looks.values())))
        self.step = 0
        self.batch = SimpleNamespace(rule=SimpleNamespace(penalty=np.ones(members)))
        self.learner = SimpleNamespace(online=FakeOnline(members))
        self.seeds: list[list[int]] = []

    def advance(self, step: int) -> None:
        self.step = step
        self.learner.online.w[:] = step

    def evaluate(self, episodes: int, seed: int | np.ndarray) -> pd.DataFrame:
        members = len(self.learner.online.w)
        seeds = np.broadcast_to(np.asarray(seed), (members,)).tolist()
        self.seeds.append(seeds)
        rows = []
        for member, first in enumerate(seeds):
            looks = self.looks[RECHECK_SEED if first == RECHECK_SEED else TRAINING_EVAL_SEED]
            rate, ret = looks[member][int(self.learner.online.w[member])]
            for _ in range(episodes):
                rows.append(
                    {
                        "member": member,
                        "return": ret,
                        "penalised_return": ret - 100 * rate,
                        "intervention_rate": rate,
                        "outcome": "success",
                    }
                )
        return pd.DataFrame(rows)


def test_adaptive_evaluation_keeps_the_best_second_look_near_the_target() -> None:
    # member 0 adaptive (target 0.3); member 1 not (keeps its best penalised return)
    first = {10: (0.5, 100), 20: (0.34, 50), 30: (0.31, 40), 40: (0.26, 60), 50: (0.29, 30),
             60: (0.33, 45), 70: (0.2, 999)}  # fmt: skip
    second = {40: (0.22, 70), 20: (0.30, 20), 60: (0.29, 55), 30: (0.27, 80)}
    other = {step: (0.0, -step if step != 30 else 500) for step in first}
    loop = FakeLoop({TRAINING_EVAL_SEED: [first, other], RECHECK_SEED: [second, other]})
    rule = EvaluationCheckpoint(10, 2, 2, np.array([0.3, np.nan]))
    for step in first:
        loop.advance(step)
        rule.on_step(loop)
    # candidates: the 4 best returns within 0.05 of 0.3 (step 50's 30 is the fifth)
    assert [kept.step for _, kept in rule.candidates[0]] == [40, 20, 60, 30]
    rule.on_end(loop)
    # the adaptive member flies a new set of 2 episodes each time, the other the same set
    periodic = [[ROTATING_EVAL_SEED + 2 * i, TRAINING_EVAL_SEED] for i in range(7)]
    assert loop.seeds == periodic + [[RECHECK_SEED] * 2] * CANDIDATES
    # second look: 40 and 30 fall outside 0.02 of the target; 60 returns more than 20
    assert rule.kept(0).step == 60
    assert rule.kept(1).step == 30
    np.testing.assert_array_equal(loop.learner.online.w, [70, 70])  # final weights restored
    table = rule.table(0)
    assert list(table.loc[table["recheck"], "step"]) == [40, 20, 60, 30]
    rates = table.loc[table["recheck"], "intervention_rate"]
    np.testing.assert_allclose(rates, [0.22, 0.30, 0.29, 0.27])


def test_adaptive_evaluation_keeps_the_closest_when_none_came_near() -> None:
    first = {10: (0.5, 100), 20: (0.4, 50), 30: (0.45, 70)}
    loop = FakeLoop({TRAINING_EVAL_SEED: [first]})
    rule = EvaluationCheckpoint(10, 2, 1, np.array([0.3]))
    for step in first:
        loop.advance(step)
        rule.on_step(loop)
    rule.on_end(loop)  # one candidate: no second look
    assert rule.kept(0).step == 20
    assert loop.seeds == [[ROTATING_EVAL_SEED + 2 * i] for i in range(3)]


def test_pick_near_target_prefers_the_band_then_the_closest() -> None:
    assert pick_near_target(np.array([5.0, 9.0, 7.0]), np.array([0.31, 0.25, 0.29]), 0.3) == 2
    assert pick_near_target(np.array([5.0, 9.0]), np.array([0.4, 0.25]), 0.3) == 1
    assert pick_near_target(np.array([3.0, 3.0]), np.array([0.3, 0.3]), 0.3) == 0


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"ddqn": DDQNConfig(checkpoint="final")}, "ddqn.checkpoint is 'final'"),
        ({"ddqn": DDQNConfig(checkpoint="training-mean")}, "ddqn.checkpoint is 'training-mean'"),
        (
            {
                "intervention": InterventionConfig("adaptive", target_rate=0.3),
                "ddqn": DDQNConfig(adaptive_checkpoint="within"),
            },
            "ddqn.adaptive_checkpoint is 'within'",
        ),
        (
            {"actions": "continuous", "sac": SACConfig(checkpoint="final")},
            "sac.checkpoint is 'final'",
        ),
    ],
)
def test_a_run_refuses_an_evaluation_period_beside_a_rule_that_does_not_evaluate(
    changes: dict, field: str
) -> None:
    """A period times only the evaluation rule: a run built directly (not by the CLI or a
    sweep file, which refuse it first) must not let it override another rule."""
    base = RunConfig("laggy", InterventionConfig("penalty", penalty=0.5), steps=1000)
    with pytest.raises(ConfigError, match=f"eval_every: 500 sets .*, but {field}"):
        RunConfig(**{**base.__dict__, **changes, "eval_every": 500})
    assert RunConfig(**{**base.__dict__, **changes}).eval_every == 0  # no period: allowed
