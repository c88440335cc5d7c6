"""Simulated pilots, each acting on a batch of full observations at once.

A pilot keeps one random generator and one piece of state per environment of
the batch (``num_envs``), so a batch of pilots behaves exactly like the same
pilots called one by one with the same seeds. Generators are handed over by
the environment at ``reset(seed=...)`` (see :func:`pilot_rng`); a pilot never
draws from global randomness.

Pilots built on the optimal pilot (``laggy``, ``noisy``) take any *policy*: a
callable from a ``[N, obs]`` array of full observations to ``N`` actions. Pilots
by name, with the shipped optimal policy, are built by :mod:`iasa.pilot_factory`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Hashable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from gymnasium.envs.box2d.lunar_lander import heuristic as gym_heuristic

from iasa.actions import NOOP, NUM_ACTIONS, compose, lateral_engine, main_engine
from iasa.errors import ConfigError, check_choice, check_range
from iasa.lander import pad_x_of

Policy = Callable[[np.ndarray], np.ndarray]

PILOT_NAMES = ("optimal", "heuristic", "noop", "laggy", "noisy", "sensor")
#: the parameters each pilot takes (``base``: the policy under laggy/noisy)
PILOT_PARAMS: dict[str, tuple[str, ...]] = {
    "optimal": (),
    "heuristic": (),
    "noop": (),
    "sensor": ("deadband",),
    "laggy": ("p", "base"),
    "noisy": ("p", "mode", "burst_on", "burst_off", "base"),
}
BASE_POLICIES = ("optimal", "heuristic")
NOISE_MODES = ("independent", "burst")
_PILOT_STREAM = 0x9170  # separates the pilot's stream from the environment's


def pilot_rng(seed: int) -> np.random.Generator:
    """The pilot's generator for an environment reset with ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _PILOT_STREAM]))


def heuristic_commands(observations: np.ndarray) -> np.ndarray:
    """Gymnasium's continuous Lunar Lander heuristic, relative to the pad: ``[N, 2]``
    float64 ``[main, lateral]`` commands in ``[-1, 1]``."""
    observations = np.atleast_2d(np.asarray(observations, dtype=np.float64))
    shifted = observations[:, :8].copy()
    shifted[:, 0] -= pad_x_of(observations)
    continuous_env = SimpleNamespace(unwrapped=SimpleNamespace(continuous=True))
    commands = np.empty((len(shifted), 2), dtype=np.float64)
    for i, state in enumerate(shifted):
        commands[i] = gym_heuristic(continuous_env, state)
    return commands


def heuristic_policy(observations: np.ndarray) -> np.ndarray:
    """Gymnasium's Lunar Lander heuristic, relative to the pad, discretised to six actions.

    Main engine on when its continuous main command is positive; lateral
    engine toward -x / +x when its command is below -0.5 / above +0.5.
    """
    commands = heuristic_commands(observations)
    main_cmd, lateral_cmd = commands[:, 0], commands[:, 1]
    lateral = np.where(lateral_cmd < -0.5, 0, np.where(lateral_cmd > 0.5, 2, 1))
    return np.asarray(compose((main_cmd > 0).astype(np.int64), lateral), dtype=np.int64)


class Pilot:
    """Base class: a batched pilot with per-environment generators and state."""

    name = "pilot"
    action_dtype: type = np.int64  # what :meth:`act` returns: discrete actions ...
    action_shape: tuple[int, ...] = ()  # ... one per environment (continuous: commands)

    def __init__(self, num_envs: int = 1) -> None:
        if num_envs < 1:
            raise ConfigError(f"num_envs: {num_envs!r} is not allowed; it must be >= 1")
        self.num_envs = num_envs
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(num_envs)]

    def reset(self, index: int, rng: np.random.Generator | None = None) -> None:
        """Start a new episode in environment ``index`` (a new generator if given)."""
        if rng is not None:
            self.rngs[index] = rng
        self._reset_state(index)

    def _reset_state(self, index: int) -> None:
        """Clear per-episode state; stateless pilots have none."""

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        """Actions (int64) for a batch of observations.

        ``observations`` has one row per environment, or one row per entry of
        ``indices`` when only those environments act (the others' generators
        and state are left untouched).
        """
        raise NotImplementedError

    def _indices(self, indices: np.ndarray | None) -> np.ndarray:
        return np.arange(self.num_envs) if indices is None else np.asarray(indices)

    def params(self) -> dict[str, Any]:
        """The pilot's settings, for configs and model files."""
        return {}


class NoopPilot(Pilot):
    """Never does anything (action 1)."""

    name = "noop"

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        return np.full(len(observations), NOOP, dtype=np.int64)


class SensorPilot(Pilot):
    """Steers laterally toward the pad and never fires the main engine."""

    name = "sensor"

    def __init__(self, num_envs: int = 1, deadband: float = 0.1) -> None:
        super().__init__(num_envs)
        check_range("deadband", deadband, 0.0)
        self.deadband = deadband

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        offset = pad_x_of(observations) - observations[:, 0]
        actions = np.full(len(observations), NOOP, dtype=np.int64)
        actions[offset < -self.deadband] = 0
        actions[offset > self.deadband] = 2
        return actions

    def params(self) -> dict[str, Any]:
        return {"deadband": self.deadband}


class PolicyPilot(Pilot):
    """Acts with a policy: the optimal pilot (a network) or the scripted heuristic."""

    def __init__(self, policy: Policy, num_envs: int = 1, name: str = "optimal") -> None:
        super().__init__(num_envs)
        self.policy = policy
        self.name = name

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        return np.asarray(self.policy(observations), dtype=self.action_dtype)


class LaggyPilot(Pilot):
    """With probability ``p`` repeats its own previous action, else acts with the policy."""

    name = "laggy"

    def __init__(self, policy: Policy, num_envs: int = 1, p: float = 0.8) -> None:
        super().__init__(num_envs)
        check_range("p", p, 0.0, 1.0)
        self.policy = policy
        self.p = p
        self.previous = np.zeros((num_envs, *self.action_shape), dtype=self.action_dtype)
        self.has_previous = np.zeros(num_envs, dtype=bool)  # cleared at reset

    def _reset_state(self, index: int) -> None:
        self.has_previous[index] = False

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        rows = self._indices(indices)
        draws = np.array([self.rngs[i].random() for i in rows])
        actions = self.previous[rows].copy()
        fresh = ~(self.has_previous[rows] & (draws < self.p))
        if fresh.any():  # the policy only where the previous action is not repeated
            # (a policy draws nothing and acts on each row as in any batch, so this is
            # the same as asking it for every row and keeping the repeats)
            actions[fresh] = np.asarray(self.policy(observations[fresh]), dtype=self.action_dtype)
        self.previous[rows] = actions
        self.has_previous[rows] = True
        return actions

    def params(self) -> dict[str, Any]:
        return {"p": self.p}


class NoisyPilot(Pilot):
    """Corrupts the policy's action.

    ``mode="independent"`` (default): each engine is corrupted independently
    with probability ``p`` (the main engine flipped; the lateral engine switched
    to one of its two other values), about 28% of steps at ``p=0.15``.
    ``mode="burst"`` (IDA, McMahan et al. 2024): a corruption burst switches on
    with probability ``burst_on`` per step and off with ``burst_off``; during a
    burst the action is uniformly random.
    """

    name = "noisy"

    def __init__(
        self,
        policy: Policy,
        num_envs: int = 1,
        p: float = 0.15,
        mode: str = "independent",
        burst_on: float = 0.1,
        burst_off: float = 0.1,
    ) -> None:
        super().__init__(num_envs)
        check_range("p", p, 0.0, 1.0)
        check_choice("mode", mode, NOISE_MODES)
        check_range("burst_on", burst_on, 0.0, 1.0)
        check_range("burst_off", burst_off, 0.0, 1.0)
        self.policy = policy
        self.p, self.mode = p, mode
        self.burst_on, self.burst_off = burst_on, burst_off
        self.in_burst = np.zeros(num_envs, dtype=bool)

    def _reset_state(self, index: int) -> None:
        self.in_burst[index] = False

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        actions = np.asarray(self.policy(observations), dtype=self.action_dtype).copy()
        rows = self._indices(indices)
        if self.mode == "independent":
            return self._corrupt_engines(actions, [self.rngs[i] for i in rows])
        for row, i in enumerate(rows):
            rng = self.rngs[i]
            switch = rng.random() < (self.burst_off if self.in_burst[i] else self.burst_on)
            self.in_burst[i] ^= switch
            random_action = self._random_action(rng)  # drawn every step, used in bursts
            if self.in_burst[i]:
                actions[row] = random_action
        return actions

    def _corrupt_engines(self, actions: np.ndarray, rngs: list[np.random.Generator]) -> np.ndarray:
        """Each row's engines corrupted with probability ``p`` (row ``k`` draws from
        ``rngs[k]``: two uniforms, then the lateral shift): main flipped, lateral switched
        to one of its two other values."""
        uniforms = np.empty((len(rngs), 2))
        shift = np.empty(len(rngs), dtype=np.int64)
        for row, rng in enumerate(rngs):
            uniforms[row] = rng.random(2)
            shift[row] = rng.integers(1, 3)
        flip_main, switch_lateral = (uniforms < self.p).T
        main = main_engine(actions) ^ flip_main
        lateral = (lateral_engine(actions) + shift * switch_lateral) % 3
        return compose(main, lateral).astype(self.action_dtype)

    def _random_action(self, rng: np.random.Generator) -> np.ndarray:
        """A uniformly random action."""
        return rng.integers(NUM_ACTIONS)

    def params(self) -> dict[str, Any]:
        if self.mode == "burst":
            return {"mode": "burst", "burst_on": self.burst_on, "burst_off": self.burst_off}
        return {"mode": "independent", "p": self.p}


class PilotGroup(Pilot):
    """Several batched pilots side by side: their environments are concatenated in order.

    Each member pilot keeps its own generators and state, so a group acts
    exactly like its members acting on their own. ``widths`` (one per member,
    or ``None``) cuts each member's observations to its own length: in a batch
    of both pads, a centre-pad pilot sees the 8 numbers of its state, not the
    random pad's 9.
    """

    def __init__(self, pilots: list[Pilot], widths: list[int | None] | None = None) -> None:
        super().__init__(sum(p.num_envs for p in pilots))
        self.members = pilots
        self.widths = widths or [None] * len(pilots)
        self.action_dtype, self.action_shape = pilots[0].action_dtype, pilots[0].action_shape
        self.name = "+".join(dict.fromkeys(p.name for p in pilots))
        self.owner = np.repeat(np.arange(len(pilots)), [p.num_envs for p in pilots])
        self.local = np.concatenate([np.arange(p.num_envs) for p in pilots])

    def reset(self, index: int, rng: np.random.Generator | None = None) -> None:
        self.members[self.owner[index]].reset(int(self.local[index]), rng)

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        rows = self._indices(indices)
        actions = np.empty((len(rows), *self.action_shape), dtype=self.action_dtype)
        for k, pilot in enumerate(self.members):
            selected = self.owner[rows] == k
            if not selected.any():
                continue
            whole = indices is None  # the member's environments, all of them, in order
            local = None if whole else self.local[rows[selected]]
            seen = observations[selected, : self.widths[k]]
            actions[selected] = pilot.act(seen, local)
        return actions


def group_pilots(
    keys: list[Hashable],
    build: Callable[[Any, int], Pilot],
    width: Callable[[Any], int | None] | None = None,
) -> Pilot:
    """One pilot per environment, by key (a name, or a name and a pad): ``build(key,
    count)`` for each run of equal keys; a single batched pilot, or a
    :class:`PilotGroup` of them (``width(key)``: how much of the state that pilot sees)."""
    blocks: list[tuple[Any, int]] = []
    for key in keys:
        if blocks and blocks[-1][0] == key:
            blocks[-1] = (key, blocks[-1][1] + 1)
        else:
            blocks.append((key, 1))
    pilots = [build(key, count) for key, count in blocks]
    if len(pilots) == 1:
        return pilots[0]
    return PilotGroup(pilots, None if width is None else [width(key) for key, _ in blocks])


# -- pilots with parameters, named by a spec: "noisy:p=0.25,mode=burst" ---------------------

_PARAM_DEFAULTS: dict[str, dict[str, Any]] = {}  # filled below, from the constructors
_PARAM_CHOICES = {"mode": NOISE_MODES, "base": BASE_POLICIES}  # parameters that take a name
CLONE_KIND = "clone"  # the ``kind`` in a cloned pilot's model sidecar
CLONE_PILOT = "bc"  # "bc:PATH": the pilot cloned from a person's sessions (iasa.cloning)


def parse_pilot(spec: str, field: str = "pilot") -> tuple[str, dict[str, Any]]:
    """``"noisy:p=0.25,mode=burst"`` -> ``("noisy", {"p": 0.25, "mode": "burst"})``.

    Every key must be a parameter of the pilot (see :data:`PILOT_PARAMS`), every
    value of its kind and range; numbers are floats. Errors name ``field``.
    """
    if not isinstance(spec, str):
        raise ConfigError(
            f"{field}: {spec!r} is not allowed; give a pilot name like 'noisy' or a spec "
            "like 'noisy:p=0.25'"
        )
    name, _, rest = (part.strip() for part in spec.partition(":"))
    if name == CLONE_PILOT:
        return name, {"path": clone_path(rest, f"{field} {spec!r}")}
    check_choice(field, name, (*PILOT_NAMES, f"{CLONE_PILOT}:PATH"))
    params: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, equals, text = (s.strip() for s in item.partition("="))
        if not equals or not key:
            raise ConfigError(
                f"{field}: {spec!r} is not allowed; give parameters as NAME:KEY=VALUE,... "
                "like noisy:p=0.25"
            )
        if key in params:
            raise ConfigError(f"{field}: {spec!r} is not allowed; {key!r} is given twice")
        params[key] = text
    return name, check_pilot_params(name, params, f"{field} {spec!r}")


def check_pilot_params(
    name: str, params: dict[str, Any], field: str = "pilot_params"
) -> dict[str, Any]:
    """Keys that belong to the pilot, values of their kind and range; returns them typed
    (numbers as floats, names as given). Errors name ``field``."""
    if name == CLONE_PILOT:  # its one parameter, the path, is part of its spec
        if params:
            raise ConfigError(f"{field}: pilot 'bc:PATH' takes no parameters, got {sorted(params)}")
        return {}
    allowed = PILOT_PARAMS[name]
    typed: dict[str, Any] = {}
    for key, value in params.items():
        if key not in allowed:
            raise ConfigError(
                f"{field}: {key!r} does not belong to pilot {name!r}; "
                f"allowed: {', '.join(allowed) or 'none'}"
            )
        if key in _PARAM_CHOICES:
            check_choice(f"{field}.{key}", value, _PARAM_CHOICES[key])
            typed[key] = value
            continue
        try:
            number = None if isinstance(value, bool) else float(value)
        except (TypeError, ValueError):
            number = None
        if number is None or not np.isfinite(number):
            raise ConfigError(f"{field}.{key}: {value!r} is not allowed; it must be a number")
        typed[key] = number
    numbers = {k: v for k, v in typed.items() if k not in _PARAM_CHOICES}
    try:  # the ranges are the pilot's own: build one on a stand-in policy
        if name == "sensor":
            SensorPilot(1, **numbers)
        elif name in ("laggy", "noisy"):
            kinds = {"laggy": LaggyPilot, "noisy": NoisyPilot}
            extra = {"mode": typed["mode"]} if "mode" in typed else {}
            kinds[name](heuristic_policy, 1, **numbers, **extra)
    except ConfigError as error:
        raise ConfigError(f"{field}.{error}") from None
    return typed


def pilot_spec(
    name: str, params: dict[str, Any] | None = None, defaults: dict[str, Any] | None = None
) -> str:
    """The canonical spec of a pilot: its name, then the parameters that differ from the
    defaults (``defaults`` overrides some: the continuous lander's base), sorted
    (``"noisy:mode=burst,p=0.25"``; ``"noisy"`` at the defaults)."""
    if name == CLONE_PILOT:
        return f"{name}:{(params or {})['path']}"
    own = _PARAM_DEFAULTS.get(name, {})
    defaults = {**own, **{k: v for k, v in (defaults or {}).items() if k in own}}
    changed = {k: v for k, v in sorted((params or {}).items()) if defaults.get(k) != v}
    if not changed:
        return name
    return f"{name}:" + ",".join(f"{k}={_text(v)}" for k, v in changed.items())


def canonical_pilot(
    spec: str,
    params: dict[str, Any] | None = None,
    field: str = "pilot",
    defaults: dict[str, Any] | None = None,
) -> str:
    """A spec (plus extra ``params``) in canonical form (see :func:`pilot_spec`); bad
    ones are refused."""
    name, parsed = parse_pilot(spec, field)
    if params:
        overlap = set(parsed) & set(params)
        if overlap:
            raise ConfigError(f"pilot: {spec!r} and pilot_params both set {sorted(overlap)}")
        parsed.update(check_pilot_params(name, dict(params)))
    return pilot_spec(name, parsed, defaults)


def clone_path(text: str, field: str = "pilot") -> str:
    """The folder of ``bc:PATH`` as an absolute path; refused unless its sidecar says it is
    a cloned pilot (its weights are checked when it is flown, by :mod:`iasa.clone_pilot`)."""
    if not text:
        raise ConfigError(f"{field}: give the clone's model folder, as bc:PATH")
    folder = Path(text).expanduser().resolve()
    if folder.name in ("model.json", "model.safetensors"):
        folder = folder.parent
    try:
        kind = json.loads((folder / "model.json").read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        kind = None
    if not folder.exists():
        raise ConfigError(f"{field}: {folder}: no such file or folder")
    if kind != CLONE_KIND:
        what = "no model" if not (folder / "model.json").is_file() else f"a {kind} model"
        raise ConfigError(
            f"{field}: {folder} holds {what}, not a pilot cloned from sessions "
            "(make one with iasa train-pilot --from-sessions)"
        )
    return str(folder)


def pilot_label(spec: str) -> str:
    """A canonical spec as a piece of a folder name: ``noisy:p=0.25`` -> ``noisy-p=0.25``;
    a clone by its folder's name alone (``bc:/data/p01`` -> ``bc-p01``), never a path."""
    name, _, rest = spec.partition(":")
    if name == CLONE_PILOT:
        return f"{name}-{rest.rstrip('/').rsplit('/', 1)[-1]}"
    return spec.replace(":", "-").replace(",", "-")


def _text(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _defaults() -> None:
    import inspect

    classes = {"sensor": SensorPilot, "laggy": LaggyPilot, "noisy": NoisyPilot}
    for name, cls in classes.items():
        signature = inspect.signature(cls.__init__)
        _PARAM_DEFAULTS[name] = {
            key: signature.parameters[key].default
            for key in PILOT_PARAMS[name]
            if key in signature.parameters
        }
        if "base" in PILOT_PARAMS[name]:
            _PARAM_DEFAULTS[name]["base"] = "optimal"


_defaults()
