"""A tiny stand-in for the six-action lander, for testing the intervention rules exactly.

It echoes the action it executed into ``info["executed"]``, pays a fixed raw
reward each step and ends after ``episode_length`` steps with an ``outcome``.
Its observation is ``[t / 100, 0, ..., 0]`` (``t`` = steps taken this episode),
so a policy can read the step index from ``obs[0]``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from iasa.actions import NUM_ACTIONS
from iasa.pilots import Pilot, PolicyPilot

RAW_REWARD = 0.5


class FakeLander(gym.Env):
    """Discrete(6) actions, Box(8) observations, ``RAW_REWARD`` per step."""

    def __init__(
        self,
        episode_length: int = 10,
        raw_reward: float = RAW_REWARD,
        outcome: str = "timeout",
    ) -> None:
        self.action_space = spaces.Discrete(6)
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(8,), dtype=np.float32)
        self.episode_length = episode_length
        self.raw_reward = raw_reward
        self.outcome = outcome
        self.t = 0
        self.executed: list[Any] = []  # every action received, across episodes

    def _obs(self) -> np.ndarray:
        obs = np.zeros(8, dtype=np.float32)
        obs[0] = self.t / 100
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def _receive(self, action: Any) -> Any:
        """The action checked against the action space, as it is recorded."""
        assert self.action_space.contains(int(action)), action
        return int(action)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        received = self._receive(action)
        self.executed.append(received)
        self.t += 1
        info: dict[str, Any] = {"executed": received}
        done = self.t >= self.episode_length
        if done:
            info["outcome"] = self.outcome
        terminated = done and self.outcome != "timeout"
        truncated = done and self.outcome == "timeout"
        return self._obs(), self.raw_reward, terminated, truncated, info


def step_index_policy(observations: np.ndarray) -> np.ndarray:
    """Action ``t % 6`` on the fake lander (its obs[0] is ``t / 100``)."""
    steps = np.rint(np.asarray(observations)[:, 0] * 100).astype(np.int64)
    return steps % NUM_ACTIONS


def cycling_pilot(num_envs: int = 1) -> Pilot:
    """A deterministic pilot whose action changes every step on the fake lander."""
    return PolicyPilot(step_index_policy, num_envs, name="cycling")


def pilot_action_in(obs: np.ndarray, state_size: int = 8) -> int:
    """The pilot action the copilot sees: the one-hot block after the state."""
    block = obs[state_size : state_size + NUM_ACTIONS]
    assert block.sum() == 1.0
    return int(np.argmax(block))


class PaysForOneAction(FakeLander):
    """Raw reward 1 a step when ``rewarded`` is executed, 0 otherwise."""

    def __init__(self, rewarded: int, episode_length: int = 20) -> None:
        super().__init__(episode_length=episode_length)
        self.rewarded = rewarded

    def step(self, action: int) -> Any:
        obs, _, terminated, truncated, info = super().step(action)
        return obs, float(action == self.rewarded), terminated, truncated, info
