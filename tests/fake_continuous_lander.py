"""The fake lander (:mod:`fake_lander`) with ``[main, lateral]`` commands, and a copilot env on it.

It records every command it received in ``executed`` (float32 copies); its
observation is ``[t / 100, 0, ..., 0]``, so the pilot of :func:`stepping_pilot`
gives a different, known command at every step.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from fake_lander import FakeLander
from gymnasium import spaces

from iasa.continuous_env import ContinuousCopilotBatch, CopilotLunarLanderContinuous
from iasa.continuous_pilots import ContinuousPolicyPilot
from iasa.interventions import InterventionConfig
from iasa.pilots import Pilot


class FakeContinuousLander(FakeLander):
    """Box(-1, 1, (2,)) commands, Box(8) observations, a fixed raw reward per step."""

    def __init__(self, episode_length: int = 10, **kwargs: Any) -> None:
        super().__init__(episode_length, **kwargs)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def _receive(self, action: Any) -> np.ndarray:
        command = np.asarray(action, dtype=np.float32)
        assert command.shape == (2,) and self.action_space.contains(command), action
        return command.copy()


def step_command(observations: np.ndarray) -> np.ndarray:
    """The command at step ``t`` (``obs[0] = t / 100``): ``[(t % 8) / 8 - 0.5, -0.875]``
    (exact in float32)."""
    steps = np.rint(np.asarray(observations)[:, 0] * 100)
    return np.column_stack([(steps % 8) / 8 - 0.5, np.full(len(steps), -0.875)])


def stepping_pilot(num_envs: int = 1) -> Pilot:
    """A deterministic continuous pilot whose command changes every step on the fake lander."""
    return ContinuousPolicyPilot(step_command, num_envs, name="stepping")


def fake_continuous_env(
    method: str, episode_length: int = 10, adapt_penalty: bool = True, **params: Any
) -> tuple[CopilotLunarLanderContinuous, FakeContinuousLander]:
    """A continuous copilot env whose batch runs on one fake lander with the stepping pilot."""
    env = CopilotLunarLanderContinuous(pilot="noop", method=method, **params)
    lander = FakeContinuousLander(episode_length)
    env.batch = ContinuousCopilotBatch(
        1,
        stepping_pilot(),
        InterventionConfig(method=method, **params),
        adapt_penalty=adapt_penalty,
        landers=[lander],
    )
    env.observation_space = env.batch.observation_space
    return env, lander
