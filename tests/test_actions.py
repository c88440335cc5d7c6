"""The six discrete actions and their continuous commands."""

from __future__ import annotations

import numpy as np
import pytest

from iasa.actions import (
    ACTION_NAMES,
    CONTINUOUS_COMMANDS,
    NOOP,
    NUM_ACTIONS,
    THROTTLE,
    compose,
    lateral_engine,
    main_engine,
    one_hot,
)


@pytest.mark.parametrize("action", range(NUM_ACTIONS))
def test_continuous_command_uses_a_075_throttle(action: int) -> None:
    main, lateral = CONTINUOUS_COMMANDS[action]
    assert main == pytest.approx(0.75 if action >= 3 else -0.75)
    assert lateral == pytest.approx({0: -0.75, 1: 0.0, 2: 0.75}[action % 3])
    assert THROTTLE == 0.75


def test_noop_fires_no_engine() -> None:
    main, lateral = CONTINUOUS_COMMANDS[NOOP]
    assert main < 0  # Gymnasium's main engine is off for a command <= 0
    assert abs(lateral) <= 0.5  # and the lateral engines are off for |command| <= 0.5
    assert ACTION_NAMES[NOOP] == "noop"


def test_main_and_lateral_parts_round_trip() -> None:
    actions = np.arange(NUM_ACTIONS)
    np.testing.assert_array_equal(main_engine(actions), [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(lateral_engine(actions), [0, 1, 2, 0, 1, 2])
    np.testing.assert_array_equal(compose(main_engine(actions), lateral_engine(actions)), actions)


def test_one_hot_marks_exactly_the_action() -> None:
    rows = one_hot(np.array([0, 5, 1]))
    assert rows.dtype == np.float32
    np.testing.assert_array_equal(rows, np.eye(NUM_ACTIONS, dtype=np.float32)[[0, 5, 1]])
