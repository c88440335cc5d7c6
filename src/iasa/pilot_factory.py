"""Pilots by name: the pilots of :mod:`iasa.pilots` on the shipped optimal policy.

The optimal pilot is a trained Double DQN model, so building pilots by name
loads a model: this module sits above the learning code (``iasa.pilots`` holds
only the pilots themselves and imports nothing of it).
"""

from __future__ import annotations

from typing import Any

from iasa.clone_pilot import make_clone_pilot
from iasa.errors import ConfigError, check_choice
from iasa.lander import observation_size
from iasa.learning.policy import NetworkPolicy
from iasa.models import load_model
from iasa.pilots import (
    BASE_POLICIES,
    CLONE_PILOT,
    LaggyPilot,
    NoisyPilot,
    NoopPilot,
    Pilot,
    Policy,
    PolicyPilot,
    SensorPilot,
    check_pilot_params,
    group_pilots,
    heuristic_policy,
    parse_pilot,
)

_OPTIMAL_CACHE: dict[str, Policy] = {}


def optimal_policy(pad: str = "center") -> Policy:
    """The policy behind ``pilot="optimal"``: the Double DQN pilot shipped for ``pad``.

    Its weights live in ``iasa/pilot_models/{pad}/`` (see the ``PROVENANCE.md``
    there for the command that trained them and their measured score).
    """
    check_choice("pad", pad, ("center", "random"))
    if pad not in _OPTIMAL_CACHE:
        from importlib.resources import files

        folder = files("iasa") / "pilot_models" / pad
        model = load_model(str(folder))
        if model.meta.get("kind") != "pilot" or model.meta.get("pad") != pad:
            raise ConfigError(f"optimal pilot {folder}: not a {pad}-pad pilot model")
        _OPTIMAL_CACHE[pad] = NetworkPolicy(model.state)
    return _OPTIMAL_CACHE[pad]


def make_pilot(spec: str, num_envs: int = 1, pad: str = "center", **params: Any) -> Pilot:
    """Build a pilot from its name or spec (``"noisy:p=0.25"``, ``"bc:PATH"``) and extra
    ``params``; ``base`` picks the policy under laggy/noisy (optimal or heuristic)."""
    name, parsed = parse_pilot(spec)
    params = {**parsed, **check_pilot_params(name, params)}
    base = params.pop("base", "optimal")
    check_choice("base", base, BASE_POLICIES)
    if name == CLONE_PILOT:
        return make_clone_pilot(params["path"], num_envs, pad)
    if name == "noop":
        return NoopPilot(num_envs)
    if name == "sensor":
        return SensorPilot(num_envs, **params)
    if name == "heuristic":
        return PolicyPilot(heuristic_policy, num_envs, name="heuristic")
    if name == "optimal":
        return PolicyPilot(optimal_policy(pad), num_envs, name="optimal")
    policy = heuristic_policy if base == "heuristic" else optimal_policy(pad)
    if name == "laggy":
        return LaggyPilot(policy, num_envs, **params)
    return NoisyPilot(policy, num_envs, **params)


def make_pilots(names: list[str], pad: str | list[str] = "center", **params: Any) -> Pilot:
    """One pilot per environment, by name (and pad, one or one per environment): a
    single batched pilot, or a group of them, each seeing its own pad's state."""
    if isinstance(pad, str):
        return group_pilots(names, lambda name, count: make_pilot(name, count, pad=pad, **params))
    if len(pad) != len(names):
        raise ConfigError(f"pad: {len(pad)} pads for {len(names)} pilots")
    return group_pilots(
        list(zip(names, pad, strict=True)),
        lambda key, count: make_pilot(key[0], count, pad=key[1], **params),
        width=lambda key: observation_size(key[1]),
    )
