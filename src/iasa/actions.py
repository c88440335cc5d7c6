"""The six discrete actions: main engine {off, on} x lateral engine {left, off, right}.

Action ``a`` decomposes as ``main = a // 3`` (0 off, 1 on) and ``lateral = a % 3``
(0 pushes toward -x, 1 off, 2 pushes toward +x). Action 1 is "do nothing".
Both published codebases drive Gymnasium's continuous Lunar Lander with a
throttle of 0.75, which :data:`CONTINUOUS_COMMANDS` reproduces.
"""

from __future__ import annotations

import numpy as np

NUM_ACTIONS = 6
NOOP = 1
THROTTLE = 0.75

#: Continuous ``[main, lateral]`` command for each discrete action.
CONTINUOUS_COMMANDS = np.array(
    [[-THROTTLE if a < 3 else THROTTLE, (a % 3 - 1) * THROTTLE] for a in range(NUM_ACTIONS)],
    dtype=np.float32,
)

ACTION_NAMES = (
    "left",
    "noop",
    "right",
    "main+left",
    "main",
    "main+right",
)


def main_engine(actions: np.ndarray) -> np.ndarray:
    """Main-engine part (0 off, 1 on) of each action."""
    return np.asarray(actions) // 3


def lateral_engine(actions: np.ndarray) -> np.ndarray:
    """Lateral part (0 toward -x, 1 off, 2 toward +x) of each action."""
    return np.asarray(actions) % 3


def compose(main: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """Action index from its main-engine and lateral parts."""
    return np.asarray(main) * 3 + np.asarray(lateral)


def one_hot(actions: np.ndarray) -> np.ndarray:
    """One-hot rows (float32) for a batch of actions."""
    return _IDENTITY[np.asarray(actions, dtype=np.int64)]  # rows of the identity: a copy


_IDENTITY = np.eye(NUM_ACTIONS, dtype=np.float32)
