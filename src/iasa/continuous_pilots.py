"""Simulated pilots for the continuous lander: ``[N, 2]`` float32 ``[main, lateral]`` commands.

Each is the discrete pilot of :mod:`iasa.pilots` with commands for actions, so
they share its batching and seeding (one generator per environment, handed
over at ``reset`` by :func:`~iasa.pilots.pilot_rng`) and its parameters:

- ``noop``: zeros (both engines off).
- ``sensor``: the discrete sensor pilot's command: lateral thrust toward the pad
  (``±0.75``, the discrete throttle) beyond ``deadband``, main engine off (``-0.75``).
- ``heuristic``: Gymnasium's heuristic for the continuous lander, relative to the pad.
- ``optimal``: a SAC agent trained alone on the full state (``iasa train-pilot
  --actions continuous``), flown deterministically from
  ``iasa/pilot_models/{pad}-continuous/`` (:func:`iasa.pilot_factory.continuous_optimal_policy`);
  shipped for the centre pad only (279.3, 100% success; ``PROVENANCE.md``), so on the
  random pad it is refused in one line (:func:`check_continuous_pilot`).
- ``laggy``: repeats its previous command with probability ``p`` (0.8), else
  takes its base policy's; nothing is repeated on an episode's first step.

laggy and noisy fly on ``base``: ``heuristic`` by default (as before the SAC pilot
existed, so results measured with them stay valid; unlike the discrete pilots,
whose default base is ``optimal``), or ``base=optimal``, the SAC pilot.
- ``noisy``: ``mode="independent"``: each engine's command is replaced by a
  uniformly random one in ``[-1, 1]`` with probability ``p`` (0.15);
  ``mode="burst"``: bursts switch on with ``burst_on`` and off with
  ``burst_off`` per step, and during a burst the whole command is uniformly random.

Pilots by name are built by :func:`iasa.pilot_factory.make_continuous_pilot`, which
sits above the learning code (the optimal pilot is a model); this module holds
the pilots and the checks of their names.
"""

from __future__ import annotations

from importlib.resources import files
from importlib.resources.abc import Traversable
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
    parse_pilot,
)

CONTINUOUS_PILOT_NAMES = ("optimal", "heuristic", "noop", "sensor", "laggy", "noisy")
#: laggy and noisy fly on this policy unless ``base`` says otherwise
DEFAULT_CONTINUOUS_BASE = "heuristic"
#: Where the shipped pilots live (``{pad}/`` Double DQN, ``{pad}-continuous/`` SAC).
PILOT_MODELS = files("iasa") / "pilot_models"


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

    def _corrupt_engines(self, actions: np.ndarray, rngs: list[np.random.Generator]) -> np.ndarray:
        corrupted = actions.copy()
        for row, rng in enumerate(rngs):
            corrupt = rng.random(2) < self.p
            corrupted[row] = np.where(corrupt, self._random_action(rng), actions[row])
        return corrupted

    def _random_action(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=2)


def continuous_pilot_spec(spec: str, params: dict[str, Any]) -> tuple[str, dict[str, Any], str]:
    """``(name, parameters, base)`` of a continuous pilot's name or spec and ``params``,
    checked (the discrete pilot's parameters; ``base`` of laggy and noisy is
    :data:`DEFAULT_CONTINUOUS_BASE` unless given); a cloned pilot is refused."""
    name, parsed = parse_pilot(spec)
    if name == CLONE_PILOT:
        raise ConfigError(f"pilot: {spec!r}: cloned pilots give discrete actions only")
    params = {**parsed, **check_pilot_params(name, params)}
    return name, params, params.pop("base", DEFAULT_CONTINUOUS_BASE)


def shipped_continuous_pilot(pad: str) -> Traversable:
    """The folder of the SAC pilot shipped for ``pad`` (``optimal``), or a one-line error."""
    folder = PILOT_MODELS / f"{pad}-continuous"
    if not folder.is_dir():
        raise ConfigError(
            f"pilot 'optimal': no continuous optimal pilot is shipped for the {pad} pad "
            f"({folder} is missing); train one with iasa train-pilot --actions continuous"
        )
    return folder


def check_continuous_pilot(spec: str, pad: str, params: dict[str, Any]) -> None:
    """Refuse a pilot with no continuous version (bc:PATH; optimal or base=optimal where
    no SAC pilot is shipped), without building it."""
    name, _, base = continuous_pilot_spec(spec, params)
    if "optimal" in (name, base if name in ("laggy", "noisy") else None):
        shipped_continuous_pilot(pad)
