"""The copilot's environment on the continuous lander: a gate over the pilot's command.

The same assisted lander as :mod:`iasa.copilot_env` (the same pad handling,
outcomes, rules, ``info`` keys and seeding; the batch is a
:class:`~iasa.copilot_env.CopilotBatch` whose "action kind" methods are
overridden here), on Gymnasium's continuous dynamics
(:class:`~iasa.lander.PadLunarLander`) with continuous pilots
(:mod:`iasa.continuous_pilots`):

- copilot action ``Box(-1, 1, (3,))`` = main, lateral, gate: ``gate <= 0``
  executes the pilot's command, ``gate > 0`` the copilot's two engine commands,
  an intervention (see :mod:`iasa.continuous_interventions` for its cost and
  the budget);
- observation: the state (pad x zeroed when the pad is random), the pilot's
  ``[main, lateral]`` command, and for the budget method the budget left as a
  fraction (for a conditioned copilot, ``log10 lambda`` last).

With ``pilot=None`` there is no pilot (as for the discrete batch): the agent flies
alone on the full state with a ``Box(-1, 1, (2,))`` action ``[main, lateral]``,
always executed and never an intervention (how the continuous optimal pilot is trained).

:class:`CopilotLunarLanderContinuous` is registered as
``iasa/CopilotLunarLanderContinuous-v0``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from iasa.continuous_interventions import COMMAND_SIZE, decide_gate
from iasa.copilot_env import CopilotBatch, CopilotLunarLander, CopilotVectorEnv
from iasa.errors import ConfigError
from iasa.interventions import Decision
from iasa.lander import PadLunarLander
from iasa.pilot_factory import make_continuous_pilot, make_continuous_pilots
from iasa.pilots import Pilot

#: The pilot's command as the copilot observes it.
COMMAND_SPACE = spaces.Box(-1.0, 1.0, shape=(COMMAND_SIZE,), dtype=np.float32)
#: The copilot's action: main, lateral, gate.
GATED_ACTION_SPACE = spaces.Box(-1.0, 1.0, shape=(COMMAND_SIZE + 1,), dtype=np.float32)


class ContinuousCopilotBatch(CopilotBatch):
    """``num_envs`` assisted continuous landers stepped together (see :class:`CopilotBatch`).

    Copilot actions are ``[N, 3]`` (clipped to ``[-1, 1]``); ``pilot_actions``
    holds the pilots' ``[N, 2]`` commands. With ``pilot=None`` the agent flies alone:
    its actions are ``[N, 2]`` commands, each executed as given (clipped), none an
    intervention (``info["pilot_action"]`` echoes them, as in the discrete batch).
    """

    pilot_space = COMMAND_SPACE

    def _named_pilot(
        self, pilot: str | list[str], num_envs: int, pad: str | list[str], params: dict[str, Any]
    ) -> Pilot:
        # the scripted pilots read the pad from the observation; the optimal one is per pad
        if isinstance(pilot, list):
            return make_continuous_pilots(pilot, pad, **params)
        return make_continuous_pilot(pilot, num_envs, pad, **params)

    def _make_lander(self, pad: str, max_episode_steps: int, render_mode: str | None) -> gym.Env:
        return PadLunarLander(pad, max_episode_steps, render_mode)

    def _copilot_action_space(self) -> spaces.Space:
        return COMMAND_SPACE if self.pilot is None else GATED_ACTION_SPACE

    def _initial_pilot_actions(self, num_envs: int) -> np.ndarray:
        return np.zeros((num_envs, COMMAND_SIZE), dtype=np.float32)

    def _pilot_features(self) -> np.ndarray:
        return np.asarray(self.pilot_actions, dtype=np.float32)

    def pilot_action_of(self, index: int) -> Any:
        return np.array(self.pilot_actions[index], dtype=np.float32)

    def _decide(
        self, copilot_actions: Any, active: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, Decision]:
        actions = np.asarray(copilot_actions, dtype=np.float32).reshape(self.num_envs, -1)
        size = self.action_space.shape[0]
        if actions.shape[1] != size:
            raise ConfigError(f"action: {actions.shape[1]} values per environment; give {size}")
        actions = np.clip(actions, -1.0, 1.0)
        if self.pilot is None:  # flying alone: its command is executed, nothing intervenes
            alone = np.zeros(self.num_envs, dtype=bool)
            return actions, actions, Decision(actions, alone, alone.copy())
        rule = self.rule
        decision = decide_gate(actions, self.pilot_actions, rule.budget_left, rule.methods)
        return actions, self.pilot_actions, rule.spend(decision, active)


class CopilotLunarLanderContinuous(CopilotLunarLander):
    """The copilot's view of one assisted continuous lander
    (``iasa/CopilotLunarLanderContinuous-v0``); arguments as :class:`CopilotLunarLander`.

    >>> env = CopilotLunarLanderContinuous(pilot="sensor", method="budget", budget=20)
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step([1.0, 0.0, 1.0])  # gate open
    >>> bool(info["intervened"]), int(info["budget_left"])
    (True, 19)
    """

    batch_class = ContinuousCopilotBatch


class CopilotVectorEnvContinuous(CopilotVectorEnv):
    """Many assisted continuous landers with same-step autoreset (see :class:`CopilotVectorEnv`)."""

    batch_class = ContinuousCopilotBatch
