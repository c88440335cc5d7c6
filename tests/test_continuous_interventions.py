"""The continuous rules as pure functions: the gate decision and the tolerance rule."""

from __future__ import annotations

import numpy as np
import pytest

from iasa.continuous_interventions import decide_gate, tolerance_accepts_pilot, tolerance_gate
from iasa.errors import ConfigError

PILOT = np.array([[0.2, -0.4], [0.5, 0.5], [-1.0, 1.0], [0.0, 0.0]], dtype=np.float32)
COPILOT = np.array([[0.9, 0.1], [-0.3, 0.7], [0.4, -0.6], [1.0, 1.0]], dtype=np.float32)


def gated(gates: list[float]) -> np.ndarray:
    return np.column_stack([COPILOT, gates]).astype(np.float32)


# -- the gate ---------------------------------------------------------------------
@pytest.mark.parametrize("method", ["tolerance", "penalty", "adaptive"])
def test_an_open_gate_executes_the_copilot_and_a_closed_one_the_pilot(method: str) -> None:
    decision = decide_gate(gated([1.0, 0.01, 0.0, -0.5]), PILOT, method=method)
    np.testing.assert_array_equal(decision.executed, [COPILOT[0], COPILOT[1], PILOT[2], PILOT[3]])
    np.testing.assert_array_equal(decision.intervened, [True, True, False, False])
    charged = [method != "tolerance"] * 2 + [False, False]
    np.testing.assert_array_equal(decision.charged, charged)
    assert decision.executed.dtype == np.float32


def test_gate_under_a_spent_budget_executes_the_pilot_and_charges_the_attempt() -> None:
    budget_left = np.array([2, 1, 0, 0])
    decision = decide_gate(gated([1.0, 1.0, 1.0, -1.0]), PILOT, budget_left, "budget")
    np.testing.assert_array_equal(decision.executed, [COPILOT[0], COPILOT[1], PILOT[2], PILOT[3]])
    np.testing.assert_array_equal(decision.intervened, [True, True, False, False])
    # spending the last unit is free; an attempt at 0 is charged; a closed gate at 0 is not
    np.testing.assert_array_equal(decision.charged, [False, False, True, False])


# -- tolerance on hand-made critic values -----------------------------------------------
# column 0 is the pilot's command, column 1 the copilot's, the rest sampled commands
ROWS = np.array(
    [
        [10.0, 4.0, 0.0, 2.0],  # the pilot's is the best
        [9.0, 10.0, 0.0, 2.0],  # Q' = 9 of 10
        [5.0, 10.0, 0.0, 2.0],  # Q' = 5 of 10
        [0.0, 10.0, 3.0, 2.0],  # the pilot's is the worst
    ]
)


def test_tolerance_alpha_zero_takes_over_unless_the_pilot_is_best() -> None:
    np.testing.assert_array_equal(tolerance_accepts_pilot(ROWS, 0.0), [True, False, False, False])
    tied = np.array([[7.0, 7.0, 1.0]])
    assert tolerance_accepts_pilot(tied, 0.0)[0]


def test_tolerance_alpha_one_never_takes_over() -> None:
    np.testing.assert_array_equal(tolerance_accepts_pilot(ROWS, 1.0), [True] * 4)
    rng = np.random.default_rng(0)
    assert tolerance_accepts_pilot(rng.normal(size=(300, 18)), 1.0).all()


def test_tolerance_accepts_the_pilot_within_alpha_of_the_best_inclusive() -> None:
    # alpha 0.5: acceptable means Q' >= 5 of max Q' = 10
    np.testing.assert_array_equal(tolerance_accepts_pilot(ROWS, 0.5), [True, True, True, False])
    np.testing.assert_array_equal(tolerance_accepts_pilot(ROWS, 0.49), [True, True, False, False])
    np.testing.assert_array_equal(
        tolerance_accepts_pilot(ROWS, np.array([0.0, 0.0, 0.5, 1.0])), [True, False, True, True]
    )


def test_tolerance_shifts_the_values_by_their_minimum() -> None:
    # Unshifted, 105 >= 0.9 * 110 would accept; shifted, 5 < 9 of 10 does not.
    np.testing.assert_array_equal(tolerance_accepts_pilot(ROWS + 100.0, 0.1)[2], False)
    np.testing.assert_array_equal(
        tolerance_accepts_pilot(ROWS - 50.0, 0.5), tolerance_accepts_pilot(ROWS, 0.5)
    )


class DistanceCritic:
    """``Q(s, a) = -|a - goal|^2`` with the goal ``obs[:2]``; records its calls."""

    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def __call__(self, observations: np.ndarray, commands: np.ndarray) -> np.ndarray:
        self.calls.append((observations.copy(), commands.copy()))
        return -((commands - observations[:, :2]) ** 2).sum(axis=1)


def test_tolerance_gate_judges_the_pilot_by_the_critic_against_sampled_commands() -> None:
    goals = np.array([[0.5, 0.5], [0.5, 0.5], [-0.5, 0.0]], dtype=np.float32)
    observations = np.column_stack([goals, np.arange(3)]).astype(np.float32)
    pilot = np.array([[0.5, 0.5], [-0.9, -0.9], [-0.45, 0.05]], dtype=np.float32)
    copilot = np.array([[0.4, 0.5], [0.5, 0.4], [-0.5, 0.0]], dtype=np.float32)
    critic = DistanceCritic()
    action = tolerance_gate(critic, observations, pilot, copilot, 0.0, np.random.default_rng(0), 8)
    # on the goal: accepted; far from it: the copilot takes over; near the goal, but
    # the copilot's command is better: alpha 0 takes over
    np.testing.assert_array_equal(action[:, 2], [-1.0, 1.0, 1.0])
    np.testing.assert_array_equal(action[:, :2], copilot)  # the gate decides, not the commands
    (seen_obs, seen_commands), *_ = critic.calls
    assert seen_commands.shape == (3 * 10, 2)  # pilot, copilot and 8 samples per state
    np.testing.assert_array_equal(seen_obs, np.repeat(observations, 10, axis=0))
    per_state = seen_commands.reshape(3, 10, 2)
    np.testing.assert_array_equal(per_state[:, 0], pilot)
    np.testing.assert_array_equal(per_state[:, 1], copilot)
    assert (np.abs(per_state[:, 2:]) <= 1).all() and len(np.unique(per_state[:, 2:])) > 20
    lenient = tolerance_gate(critic, observations, pilot, copilot, 1.0, np.random.default_rng(0))
    np.testing.assert_array_equal(lenient[:, 2], [-1.0, -1.0, -1.0])
    halfway = tolerance_gate(critic, observations, pilot, copilot, 0.5, np.random.default_rng(0))
    np.testing.assert_array_equal(halfway[:, 2], [-1.0, 1.0, -1.0])


def test_tolerance_gate_samples_follow_the_generator() -> None:
    rng_values = np.random.default_rng(3).normal(size=(50, 4)).astype(np.float32)
    observations, pilot, copilot = rng_values, rng_values[:, :2] * 0.9, rng_values[:, 2:] * 0.1
    critic = DistanceCritic()
    first = tolerance_gate(critic, observations, pilot, copilot, 0.2, np.random.default_rng(7))
    again = tolerance_gate(critic, observations, pilot, copilot, 0.2, np.random.default_rng(7))
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(critic.calls[0][1], critic.calls[1][1])
    with pytest.raises(ConfigError, match="num_samples"):
        tolerance_gate(critic, observations, pilot, copilot, 0.2, np.random.default_rng(7), -1)
