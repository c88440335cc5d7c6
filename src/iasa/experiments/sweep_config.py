"""What a sweep runs: pilots x methods x settings x seeds (+ cross-evaluation), from TOML."""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from iasa.errors import ConfigError, check_choice, check_range
from iasa.interventions import MAIN_PARAMETER, METHODS, InterventionConfig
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

    def __post_init__(self) -> None:
        object.__setattr__(self, "pilots", tuple(self.pilots))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "positions_for", tuple(self.positions_for))
        object.__setattr__(
            self, "settings", {m: tuple(float(v) for v in vs) for m, vs in self.settings.items()}
        )
        if not self.pilots or not self.settings or not self.seeds:
            raise ConfigError("sweep: pilots, settings and seeds must each name at least one")
        for pilot in self.pilots:
            check_choice("pilots", pilot, PILOT_NAMES)
        for method, values in self.settings.items():
            check_choice("settings", method, METHODS)
            if not values:
                raise ConfigError(f"settings.{method}: give at least one value")
            for value in values:
                _intervention(method, value)  # validates the value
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
                intervention=_intervention(method, value),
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
        if self.cross_eval is not None:
            data["cross_eval"] = {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in asdict(self.cross_eval).items()
            }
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


def _intervention(method: str, value: float) -> InterventionConfig:
    main = MAIN_PARAMETER[method]
    if main == "budget":
        if float(value) != int(value):
            raise ConfigError(f"settings.budget: {value!r} is not allowed; budgets are whole")
        value = int(value)
    return InterventionConfig(method=method, **{main: value})


def _reject_unknown(where: str, data: dict[str, Any], known: set[str]) -> None:
    unknown = set(data) - known
    if unknown:
        raise ConfigError(
            f"{where}: unknown setting(s) {', '.join(sorted(unknown))}; "
            f"allowed: {', '.join(sorted(known))}"
        )
