"""Both Gymnasium env checkers (and Stable-Baselines3's), with only the benign warnings allowed."""

from __future__ import annotations

import warnings

import gymnasium as gym
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

BENIGN_WARNINGS = (
    "is different from the unwrapped version",  # gym.make adds its own wrappers
    "Not able to test alternative render modes",  # direct construction has no spec
)


def run_checkers(env: gym.Env) -> None:
    """Gymnasium's and SB3's checkers; on an env from ``gym.make`` the passive checker too."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(env)
        sb3_check_env(env)
    unexpected = [
        str(w.message) for w in caught if not any(b in str(w.message) for b in BENIGN_WARNINGS)
    ]
    assert not unexpected
