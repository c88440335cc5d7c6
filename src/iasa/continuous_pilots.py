"""Simulated pilots for the continuous lander: ``[N, 2]`` float32 ``[main, lateral]`` commands.

Each is the discrete pilot of :mod:`iasa.pilots` with commands for actions, so
they share its batching and seeding (one generator per environment, handed
over at ``reset`` by :func:`~iasa.pilots.pilot_rng`) and its parameters:

- ``noop``: zeros (both engines off).
- ``sensor``: the discrete sensor pilot's command: lateral thrust toward the pad
  (``±0.75``, the discrete throttle) beyond ``deadband``, main engine off (``-0.75``).
- ``heuristic``: Gymnasium's heuristic for the continuous lander, relative to
  the pad. It stands in for ``optimal``: no continuous optimal (SAC) pilot has
  been trained yet, so ``optimal`` is refused and laggy/noisy fly on the heuristic.
- ``laggy``: repeats its previous command with probability ``p`` (0.8), else
  takes the heuristic's; nothing is repeated on an episode's first step.
- ``noisy``: ``mode="independent"``: each engine's command is replaced by a
  uniformly random one in ``[-1, 1]`` with probability ``p`` (0.15);
  ``mode="burst"``: bursts switch on with ``burst_on`` and off with
  ``burst_off`` per step, and during a burst the whole command is uniformly random.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from iasa.actions import CONTINUOUS_COMMANDS
from iasa.errors import ConfigError
from iasa.pilots import (
    CLONE_PILOT,
    LaggyPilot,
    NoisyPilot,
    Pilot,
    PolicyPilot,
    SensorPilot,
    check_pilot_params,
    group_pilots,
    heuristic_commands,
    parse_pilot,
)

CONTINUOUS_PILOT_NAMES = ("heuristic", "noop", "sensor", "laggy", "noisy")
_NO_OPTIMAL = (
    "no continuous optimal pilot exists yet (a SAC pilot is still to be trained); "
    "'heuristic' (Gymnasium's heuristic) stands in for it, and laggy/noisy fly on it"
)


class _Commands:
    """Mixin: the pilot acts with ``[main, lateral]`` float32 commands."""

    action_dtype = np.float32
    action_shape = (2,)


class ContinuousNoopPilot(_Commands, Pilot):
    """Never fires an engine (command zeros)."""

    name = "noop"

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        return np.zeros((len(observations), 2), dtype=np.float32)


class ContinuousSensorPilot(_Commands, SensorPilot):
    """The discrete sensor pilot's choice as a command: lateral toward the pad, main off."""

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        return CONTINUOUS_COMMANDS[super().act(observations, indices)]


class ContinuousPolicyPilot(_Commands, PolicyPilot):
    """Acts with a policy returning ``[N, 2]`` commands (the heuristic)."""


class ContinuousLaggyPilot(_Commands, LaggyPilot):
    """With probability ``p`` repeats its previous command, else the policy's."""


class ContinuousNoisyPilot(_Commands, NoisyPilot):
    """The policy's command with uniformly random engine commands mixed in (see module)."""

    def _corrupt_engines(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        corrupt = rng.random(2) < self.p
        return np.where(corrupt, self._random_action(rng), action)

    def _random_action(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=2)


def make_continuous_pilot(spec: str, num_envs: int = 1, **params: Any) -> Pilot:
    """A continuous pilot from its name or spec (``"noisy:mode=burst"``) and ``params``,
    which are the discrete pilot's (``base`` may only be ``heuristic``)."""
    name, parsed = parse_pilot(spec)
    if name == CLONE_PILOT:
        raise ConfigError(f"pilot: {spec!r}: cloned pilots give discrete actions only")
    params = {**parsed, **check_pilot_params(name, params)}
    base = params.pop("base", "heuristic")
    if name == "optimal" or base == "optimal":
        raise ConfigError(f"pilot: {spec!r}: {_NO_OPTIMAL}")
    if name == "noop":
        return ContinuousNoopPilot(num_envs)
    if name == "sensor":
        return ContinuousSensorPilot(num_envs, **params)
    if name == "heuristic":
        return ContinuousPolicyPilot(heuristic_commands, num_envs, name="heuristic")
    if name == "laggy":
        return ContinuousLaggyPilot(heuristic_commands, num_envs, **params)
    return ContinuousNoisyPilot(heuristic_commands, num_envs, **params)


def make_continuous_pilots(names: list[str], **params: Any) -> Pilot:
    """One continuous pilot per environment, by name (see :func:`~iasa.pilots.group_pilots`)."""
    return group_pilots(names, lambda name, count: make_continuous_pilot(name, count, **params))
