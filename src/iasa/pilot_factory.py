"""Pilots by name: the pilots of :mod:`iasa.pilots` on the shipped optimal policy.

The optimal pilot is a trained Double DQN model, so building pilots by name
loads a model: this module sits above the learning code (``iasa.pilots`` holds
only the pilots themselves and imports nothing of it). The continuous lander's
optimal pilot is a trained SAC agent (:func:`continuous_optimal_policy`, used by
:func:`iasa.continuous_pilots.make_continuous_pilot`).
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Iterable
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file

from iasa.clone_pilot import make_clone_pilot
from iasa.continuous_pilots import (
    ContinuousLaggyPilot,
    ContinuousNoisyPilot,
    ContinuousNoopPilot,
    ContinuousPolicyPilot,
    ContinuousSensorPilot,
    continuous_pilot_spec,
    shipped_continuous_pilot,
)
from iasa.errors import ConfigError, check_choice
from iasa.lander import PAD_MODES, observation_size
from iasa.learning.continuous_policy import DeterministicActorPolicy
from iasa.learning.network import StackedMLP, layer_sizes
from iasa.learning.policy import NetworkPolicy
from iasa.models import (
    COMMAND_NAMES,
    FORMAT,
    FORMAT_VERSION,
    SIDECAR_FILE,
    WEIGHTS_FILE,
    Model,
    load_model,
    model_dir,
    observation_layout,
)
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
    heuristic_commands,
    heuristic_policy,
    parse_pilot,
)

_OPTIMAL_CACHE: dict[str, Policy] = {}
_CONTINUOUS_CACHE: dict[str, Policy] = {}
_CONTINUOUS_MARKS = (FORMAT, FORMAT_VERSION, "pilot", "continuous")  # a SAC pilot's sidecar


def pilot_weights_digest(specs: Iterable[str | None]) -> str:
    """A digest of the pilot weights that pilots ``specs`` fly with: the shipped pilots'
    (``iasa/pilot_models``) and each cloned pilot's (``bc:PATH``, canonical). A clone
    trained again at the same path, or a shipped pilot replaced, is another pilot,
    which the same run configs would not show (snapshots and kept runs check it)."""
    folders = [Path(str(files("iasa") / "pilot_models"))]
    folders += sorted({Path(spec[3:]) for spec in specs if spec and spec.startswith("bc:")})
    digest = hashlib.sha256()
    for folder in folders:
        for path in sorted(folder.rglob("*")) if folder.is_dir() else []:
            if path.is_file():
                name = path.relative_to(folder).as_posix()  # not where iasa is installed
                stat = path.stat()
                digest.update(
                    f"{name}\0{_file_digest(str(path), stat.st_mtime_ns, stat.st_size)}".encode()
                )
    return digest.hexdigest()[:16]


@functools.lru_cache(maxsize=256)
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    """A file's bytes' digest, read again only when its time or size changes (a sweep
    asks for every run's pilots)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def optimal_policy(pad: str = "center") -> Policy:
    """The policy behind ``pilot="optimal"``: the Double DQN pilot shipped for ``pad``.

    Its weights live in ``iasa/pilot_models/{pad}/`` (see the ``PROVENANCE.md``
    there for the command that trained them and their measured score).
    """
    check_choice("pad", pad, ("center", "random"))
    if pad not in _OPTIMAL_CACHE:
        folder = files("iasa") / "pilot_models" / pad
        model = load_model(str(folder))
        if model.meta.get("kind") != "pilot" or model.meta.get("pad") != pad:
            raise ConfigError(f"optimal pilot {folder}: not a {pad}-pad pilot model")
        _OPTIMAL_CACHE[pad] = NetworkPolicy(model.state)
    return _OPTIMAL_CACHE[pad]


def load_continuous_pilot(path: str | Path, pad: str | None = None) -> Model:
    """Load a continuous (SAC) pilot saved by ``iasa train-pilot --actions continuous``
    (:func:`iasa.learning.pilot_training.continuous_pilot_meta`), checking that it is one
    (for ``pad``, if given) and that its actor fits its sidecar; any problem is a one-line
    :class:`ConfigError` naming the folder."""
    folder = model_dir(path)
    where = f"continuous pilot {folder}"
    try:
        meta = json.loads((folder / SIDECAR_FILE).read_text())
        state = load_file(str(folder / WEIGHTS_FILE))
    except FileNotFoundError:
        raise ConfigError(f"{where}: no {SIDECAR_FILE} and {WEIGHTS_FILE} there") from None
    except (OSError, ValueError) as error:  # JSON and safetensors errors are ValueErrors
        raise ConfigError(f"{where}: cannot be read ({error})") from None
    marks = ("format", "format_version", "kind", "actions")
    if not isinstance(meta, dict) or [meta.get(k) for k in marks] != [*_CONTINUOUS_MARKS]:
        raise ConfigError(
            f"{where}: not a continuous pilot (iasa train-pilot --actions continuous)"
        )
    if pad is not None and meta.get("pad") != pad:
        raise ConfigError(f"{where}: a {meta.get('pad')}-pad pilot, not a {pad}-pad one")
    model = Model(folder, meta, state)
    actor = model.actor_state
    inputs = len(observation_layout(meta.get("pad"), None)) if meta.get("pad") in PAD_MODES else 0
    sizes = layer_sizes(actor) if "layers.0.weight" in actor else []
    network = meta.get("network")
    recorded = network.get("sizes") if isinstance(network, dict) else None
    if not sizes or sizes != recorded or sizes[0] != inputs:
        raise ConfigError(f"{where}: its actor {sizes} does not fit its sidecar")
    if sizes[-1] != 2 * len(COMMAND_NAMES):
        raise ConfigError(f"{where}: its actor gives {sizes[-1]} outputs, not [main, lateral]")
    if not all(np.isfinite(v).all() for v in actor.values()):
        raise ConfigError(f"{where}: its actor holds NaN or infinite weights; train it again")
    return model


def continuous_optimal_policy(pad: str = "center") -> Policy:
    """The policy behind the continuous ``optimal`` pilot: the deterministic actor of the
    SAC pilot shipped for ``pad`` in ``iasa/pilot_models/{pad}-continuous/`` (its
    ``PROVENANCE.md`` gives the command and measured score): ``[N, 2]`` commands, each
    row's independent of how many share the batch."""
    check_choice("pad", pad, PAD_MODES)
    folder = shipped_continuous_pilot(pad)
    key = str(folder)
    if key not in _CONTINUOUS_CACHE:
        model = load_continuous_pilot(str(folder), pad)
        actor = StackedMLP.from_states([model.actor_state])
        _CONTINUOUS_CACHE[key] = DeterministicActorPolicy(actor).actions
    return _CONTINUOUS_CACHE[key]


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


def make_continuous_pilot(
    spec: str, num_envs: int = 1, pad: str = "center", **params: Any
) -> Pilot:
    """A continuous pilot from its name or spec (``"noisy:mode=burst"``) and ``params``,
    which are the discrete pilot's; ``base`` (laggy, noisy) is ``heuristic`` unless
    given (``base=optimal``: the shipped SAC pilot for ``pad``)."""
    name, params, base = continuous_pilot_spec(spec, params)
    if name == "noop":
        return ContinuousNoopPilot(num_envs)
    if name == "sensor":
        return ContinuousSensorPilot(num_envs, **params)
    if name in ("heuristic", "optimal"):
        return ContinuousPolicyPilot(_continuous_policy(name, pad), num_envs, name=name)
    if name == "laggy":
        return ContinuousLaggyPilot(_continuous_policy(base, pad), num_envs, **params)
    return ContinuousNoisyPilot(_continuous_policy(base, pad), num_envs, **params)


def _continuous_policy(name: str, pad: str) -> Policy:
    """The policy ``heuristic`` or ``optimal`` (the shipped SAC pilot for ``pad``)."""
    return heuristic_commands if name == "heuristic" else continuous_optimal_policy(pad)


def make_continuous_pilots(
    names: list[str], pad: str | list[str] = "center", **params: Any
) -> Pilot:
    """One continuous pilot per environment, by name (and pad, one or one per environment;
    see :func:`~iasa.pilots.group_pilots`), each seeing its own pad's state."""
    if isinstance(pad, str):
        return group_pilots(
            names, lambda name, count: make_continuous_pilot(name, count, pad, **params)
        )
    if len(pad) != len(names):
        raise ConfigError(f"pad: {len(pad)} pads for {len(names)} pilots")
    return group_pilots(
        list(zip(names, pad, strict=True)),
        lambda key, count: make_continuous_pilot(key[0], count, key[1], **params),
        width=lambda key: observation_size(key[1]),
    )
