"""What a sweep runs: pilots x methods x settings x seeds (+ cross-evaluation), from TOML."""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from iasa.dual import DUAL_RULES
from iasa.errors import ConfigError, check_choice, check_range
from iasa.interventions import MAIN_PARAMETER, METHODS, InterventionConfig, parse_penalty_range
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.pilots import PILOT_NAMES


@dataclass(frozen=True)
class CrossEvalConfig:
    """Copilots trained with each pilot on the random pad, then tested with every pilot."""

    pilots: tuple[str, ...] = ("sensor", "laggy", "noisy")
    method: str = "penalty"
    value: float = 0.5
    seeds: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pilots", tuple(self.pilots))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        for pilot in self.pilots:
            check_choice("cross_eval.pilots", pilot, PILOT_NAMES)
        check_choice("cross_eval.method", self.method, METHODS)


@dataclass(frozen=True)
class ConditionedConfig:
    """One penalty-conditioned copilot per pilot and seed, flown at each of ``penalties``
    and calibrated to each of ``target_rates`` (on held-out episodes) when evaluated."""

    penalty_range: tuple[float, float] = (0.01, 10.0)
    penalties: tuple[float, ...] = ()
    target_rates: tuple[float, ...] = ()
    calibration_episodes: int = 30

    def __post_init__(self) -> None:
        low, high = parse_penalty_range(self.penalty_range)
        object.__setattr__(self, "penalty_range", (low, high))
        object.__setattr__(self, "penalties", _numbers("conditioned.penalties", self.penalties))
        rates = _numbers("conditioned.target_rates", self.target_rates)
        object.__setattr__(self, "target_rates", rates)
        if not self.penalties and not self.target_rates:
            raise ConfigError("conditioned: give penalties, target_rates or both to evaluate at")
        for value in self.penalties:
            check_range("conditioned.penalties", value, low, high)
        for value in self.target_rates:
            check_range("conditioned.target_rates", value, 0.0, 1.0)
        if isinstance(self.calibration_episodes, bool) or not isinstance(
            self.calibration_episodes, int
        ):
            raise ConfigError(
                f"conditioned.calibration_episodes: {self.calibration_episodes!r} must be a "
                "whole number >= 1"
            )
        check_range("conditioned.calibration_episodes", self.calibration_episodes, 1)

    def intervention(self) -> InterventionConfig:
        return InterventionConfig("penalty", penalty_range=self.penalty_range)


def _numbers(name: str, values: Any) -> tuple[float, ...]:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise ConfigError(f"{name}: {values!r} is not allowed; give a list of numbers")
    out = []
    for value in values:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
            raise ConfigError(f"{name}: {value!r} is not allowed; give numbers")
        out.append(float(value))
    return tuple(out)


@dataclass(frozen=True)
class SweepConfig:
    """A sweep; ``settings`` maps each method to the values of its main parameter."""

    name: str
    pilots: tuple[str, ...]
    settings: dict[str, tuple[float, ...]]
    seeds: tuple[int, ...]
    steps: int
    eval_episodes: int = 100
    pad: str = "center"
    ddqn: DDQNConfig = field(default_factory=DDQNConfig)
    positions_for: tuple[str, ...] = ("sensor",)  # pilots whose evaluation records positions
    cross_eval: CrossEvalConfig | None = None
    dual: str | None = None  # the adaptive method's dual rule (default: iasa's default)
    conditioned: ConditionedConfig | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "pilots", tuple(self.pilots))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "positions_for", tuple(self.positions_for))
        object.__setattr__(
            self, "settings", {m: tuple(float(v) for v in vs) for m, vs in self.settings.items()}
        )
        if not self.pilots or not (self.settings or self.conditioned) or not self.seeds:
            raise ConfigError(
                "sweep: pilots, settings (or a [conditioned] table) and seeds must each name "
                "at least one"
            )
        for pilot in self.pilots:
            check_choice("pilots", pilot, PILOT_NAMES)
        if self.dual is not None:
            check_choice("dual", self.dual, DUAL_RULES)
        for method, values in self.settings.items():
            check_choice("settings", method, METHODS)
            if not values:
                raise ConfigError(f"settings.{method}: give at least one value")
            for value in values:
                _intervention(method, value, self.dual)  # validates the value
        check_range("steps", self.steps, 1)
        check_range("eval_episodes", self.eval_episodes, 1)
        if len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            raise ConfigError(f"seeds: {list(self.seeds)} must be distinct whole numbers >= 0")

    # -- expansion ---------------------------------------------------------------
    def runs(self) -> list[RunConfig]:
        """Every copilot to train (main grid first, then cross-evaluation copilots)."""
        runs = [
            RunConfig(
                pilot=pilot,
                intervention=_intervention(method, value, self.dual),
                seed=seed,
                steps=self.steps,
                pad=self.pad,
                ddqn=self.ddqn,
            )
            for pilot in self.pilots
            for method, values in self.settings.items()
            for value in values
            for seed in self.seeds
        ]
        if self.conditioned is not None:
            runs += [
                RunConfig(
                    pilot=pilot,
                    intervention=self.conditioned.intervention(),
                    seed=seed,
                    steps=self.steps,
                    pad=self.pad,
                    ddqn=self.ddqn,
                )
                for pilot in self.pilots
                for seed in self.seeds
            ]
        if self.cross_eval is not None:
            ce = self.cross_eval
            runs += [
                RunConfig(
                    pilot=pilot,
                    intervention=_intervention(ce.method, ce.value),
                    seed=seed,
                    steps=self.steps,
                    pad="random",
                    ddqn=self.ddqn,
                )
                for pilot in ce.pilots
                for seed in ce.seeds
            ]
        return runs

    # -- (de)serialisation -------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["ddqn"] = {**asdict(self.ddqn), "hidden": list(self.ddqn.hidden)}
        data["settings"] = {m: list(v) for m, v in self.settings.items()}
        for key in ("pilots", "seeds", "positions_for"):
            data[key] = list(data[key])
        for key in ("cross_eval", "conditioned"):
            if getattr(self, key) is not None:
                data[key] = {
                    k: list(v) if isinstance(v, tuple) else v
                    for k, v in asdict(getattr(self, key)).items()
                }
        for key in ("dual", "conditioned"):  # absent when unset: older sweeps still resume
            if data[key] is None:
                del data[key]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SweepConfig:
        data = dict(data)
        _reject_unknown("sweep", data, {f.name for f in fields(cls)})
        if "ddqn" in data:
            _reject_unknown("ddqn", data["ddqn"], {f.name for f in fields(DDQNConfig)})
            data["ddqn"] = DDQNConfig(**data["ddqn"])
        if data.get("cross_eval") is not None:
            _reject_unknown(
                "cross_eval", data["cross_eval"], {f.name for f in fields(CrossEvalConfig)}
            )
            data["cross_eval"] = CrossEvalConfig(**data["cross_eval"])
        if data.get("conditioned") is not None:
            _reject_unknown(
                "conditioned", data["conditioned"], {f.name for f in fields(ConditionedConfig)}
            )
            data["conditioned"] = ConditionedConfig(**data["conditioned"])
        if data.get("conditioned") is not None:
            data.setdefault("settings", {})
        missing = {"pilots", "settings", "seeds", "steps"} - set(data)
        if missing:
            raise ConfigError(f"sweep: missing setting(s) {', '.join(sorted(missing))}")
        data.setdefault("name", "custom")
        try:
            return cls(**data)
        except TypeError as error:
            raise ConfigError(f"sweep: {error}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> SweepConfig:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"sweep file {path}: no such file") from None
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"sweep file {path}: not valid TOML ({error})") from None
        data.setdefault("name", path.stem)
        return cls.from_dict(data)


def _intervention(method: str, value: float, dual: str | None = None) -> InterventionConfig:
    main = MAIN_PARAMETER[method]
    if main == "budget":
        if float(value) != int(value):
            raise ConfigError(f"settings.budget: {value!r} is not allowed; budgets are whole")
        value = int(value)
    extra = {"dual": dual} if method == "adaptive" and dual is not None else {}
    return InterventionConfig(method=method, **{main: value}, **extra)


def _reject_unknown(where: str, data: dict[str, Any], known: set[str]) -> None:
    unknown = set(data) - known
    if unknown:
        raise ConfigError(
            f"{where}: unknown setting(s) {', '.join(sorted(unknown))}; "
            f"allowed: {', '.join(sorted(known))}"
        )
