"""What a sweep runs: pilots x methods x settings x seeds (+ cross-evaluation), from TOML.

A sweep trains Double DQN copilots on the six discrete actions (``actions =
"discrete"``, settings ``ddqn``) or SAC copilots on the continuous lander
(``actions = "continuous"``, settings ``sac``), never both: every run of a sweep
has the sweep's kind of action, and so do its pilot-alone baselines.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

from iasa.dual import DUAL_RULES
from iasa.errors import (
    ConfigError,
    check_choice,
    check_flag,
    check_instance,
    check_list,
    check_number,
    check_table,
    check_whole,
    from_table,
    refuse,
    renamed,
    within,
)
from iasa.interventions import (
    CONDITIONED_FLAGS,
    MAIN_PARAMETER,
    METHODS,
    InterventionConfig,
    check_penalty_range,
)
from iasa.lander import PAD_MODES
from iasa.learning.checkpoint import check_evaluation_period
from iasa.learning.config import ACTION_KINDS, DDQNConfig, RunConfig
from iasa.learning.sac_config import SACConfig
from iasa.pilots import canonical_pilot
from iasa.schema import CONDITIONED, FIGURE3_SETTINGS
from iasa.seeding import CALIBRATION_EPISODES


@dataclass(frozen=True)
class CrossEvalConfig:
    """Copilots trained with each pilot on the random pad, then tested with every pilot."""

    pilots: tuple[str, ...] = ("sensor", "laggy", "noisy")
    method: str = "penalty"
    value: float = 0.5
    seeds: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pilots", check_list("pilots", self.pilots, _pilot))
        object.__setattr__(self, "seeds", check_list("seeds", self.seeds, _seed))
        check_choice("method", self.method, METHODS)
        object.__setattr__(self, "value", _setting(self.method, None, "value", self.value))


@dataclass(frozen=True)
class ConditionedConfig:
    """One penalty-conditioned copilot per pilot and seed, flown at each of ``penalties``
    and calibrated to each of ``target_rates`` (on held-out episodes) when evaluated."""

    penalty_range: tuple[float, float] = (0.01, 10.0)
    penalties: tuple[float, ...] = ()
    target_rates: tuple[float, ...] = ()
    calibration_episodes: int = CALIBRATION_EPISODES
    relabel: bool = False  # learn each transition at a lambda drawn afresh (see iasa.learning)
    normalise: bool = False  # learn the reward divided by 1 + lambda (learning_terms)
    decompose: bool = False  # two value heads, Q_task - lambda * Q_charged (iasa.learning.ddqn)

    def __post_init__(self) -> None:
        low, high = check_penalty_range(self.penalty_range)
        object.__setattr__(self, "penalty_range", (low, high))
        for name, (least, most) in {"penalties": (low, high), "target_rates": (0.0, 1.0)}.items():
            item = partial(check_number, low=least, high=most)
            object.__setattr__(self, name, check_list(name, getattr(self, name), item, empty=True))
        if not self.penalties and not self.target_rates:
            raise ConfigError(
                "penalties and target_rates: both empty; give penalties, target_rates or both "
                "to evaluate at"
            )
        for flag in CONDITIONED_FLAGS:
            check_flag(flag, getattr(self, flag))
        episodes = check_whole("calibration_episodes", self.calibration_episodes, 1)
        object.__setattr__(self, "calibration_episodes", episodes)

    def intervention(self) -> InterventionConfig:
        flags = {flag: getattr(self, flag) or None for flag in CONDITIONED_FLAGS}
        return InterventionConfig("penalty", penalty_range=self.penalty_range, **flags)


def _pilot(name: str, value: Any) -> str:
    """A pilot of list ``name``: a name or spec (``noisy:p=0.25``), in canonical form."""
    return canonical_pilot(value, field=name)


_seed = partial(check_whole, low=0)


def _setting(method: str, dual: str | None, name: str, value: Any) -> float:
    """A value of the method's parameter (in ``settings.{method}``), kept as a float."""
    number = check_number(name, value)
    with renamed(name):
        setting_intervention(method, value, dual)  # as given, for the message
    return number


@dataclass(frozen=True)
class SweepConfig:
    """A sweep; ``settings`` maps each method to the values of its main parameter, and
    ``actions`` says which copilots every run is: Double DQN ones (settings ``ddqn``) or
    SAC ones on the continuous lander (settings ``sac``; methods SAC trains only)."""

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
    actions: str = "discrete"  # discrete (Double DQN copilots) or continuous (SAC copilots)
    sac: SACConfig = field(default_factory=SACConfig)  # SAC settings (continuous only)
    #: steps between the periodic evaluations that keep each copilot's weights (0: the
    #: default schedule, :data:`~iasa.learning.checkpoint.CHECKPOINT_EVAL_EVERY`)
    eval_every: int = 0
    #: every copilot learns with hindsight pilot actions (``--relabel-pilot``; not budget)
    relabel_pilot: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            refuse("name", self.name, "a non-empty string")
        object.__setattr__(self, "pilots", check_list("pilots", self.pilots, _pilot))
        object.__setattr__(self, "seeds", check_list("seeds", self.seeds, _seed))
        positions = check_list("positions_for", self.positions_for, _pilot, empty=True)
        object.__setattr__(self, "positions_for", positions)
        for name in ("steps", "eval_episodes"):
            object.__setattr__(self, name, check_whole(name, getattr(self, name), 1))
        object.__setattr__(self, "eval_every", check_whole("eval_every", self.eval_every, 0))
        check_flag("relabel_pilot", self.relabel_pilot)
        check_choice("pad", self.pad, PAD_MODES)
        check_instance("ddqn", self.ddqn, DDQNConfig)
        check_instance("cross_eval", self.cross_eval, CrossEvalConfig, optional=True)
        check_instance("conditioned", self.conditioned, ConditionedConfig, optional=True)
        check_choice("actions", self.actions, ACTION_KINDS)
        check_instance("sac", self.sac, SACConfig)
        object.__setattr__(self, "settings", self._checked_settings())
        self._check_eval_every()
        if self.continuous:
            self._check_continuous()
        elif self.sac != SACConfig():
            raise ConfigError("sac: only used with actions 'continuous'; leave it out")
        self._check_runs_differ()

    def _check_eval_every(self) -> None:
        """``eval_every`` times the evaluation rule: every rule in force must be it."""
        methods = set(self.settings)
        if self.continuous:
            rules = {"sac.checkpoint": self.sac.checkpoint}
        else:  # each rule that some copilot of the sweep keeps its weights by
            rules = {}
            if methods - {"adaptive"} or self.conditioned or self.cross_eval:
                rules["ddqn.checkpoint"] = self.ddqn.checkpoint
            if "adaptive" in methods:
                rules["ddqn.adaptive_checkpoint"] = self.ddqn.adaptive_checkpoint
        check_evaluation_period("eval_every", self.eval_every, rules)

    @property
    def continuous(self) -> bool:
        """Whether the sweep trains SAC copilots on the continuous lander."""
        return self.actions == "continuous"

    def _check_continuous(self) -> None:
        """A continuous sweep has no Double DQN settings (SAC trains every method; each
        pilot is checked for a continuous version by its runs' ``RunConfig``)."""
        if self.ddqn != DDQNConfig():
            raise ConfigError(
                "ddqn: not used with actions 'continuous' (SAC copilots); set sac instead"
            )

    def _checked_settings(self) -> dict[str, tuple[float, ...]]:
        if not isinstance(self.settings, Mapping):
            refuse("settings", self.settings, "a table of methods and their values")
        if not self.settings and self.conditioned is None:
            refuse("settings", self.settings, "a table of one method or more (or give conditioned)")
        if self.dual is not None:
            check_choice("dual", self.dual, DUAL_RULES)
            if "adaptive" not in self.settings:
                raise ConfigError(
                    f"dual: {self.dual!r} is not allowed without settings.adaptive; "
                    "it only sets the adaptive copilots' rule"
                )
        settings = {}
        for method, values in self.settings.items():
            check_choice("settings", method, METHODS)
            check = partial(_setting, method, self.dual)
            settings[method] = check_list(f"settings.{method}", values, check)
        return settings

    def _check_runs_differ(self) -> None:
        """Refuse a run listed twice (the cross-evaluation repeating the grid on the random pad)."""
        names: set[str] = set()
        for name in (run.name for run in self.runs()):
            if name in names:
                raise ConfigError(
                    f"cross_eval: run {name} is also in the main grid; train it once "
                    "(change the cross_eval pilots, value or seeds, or the sweep's pad)"
                )
            names.add(name)

    def figure3_settings(self) -> dict[str, float]:
        """Figure 3's setting of each method this sweep trains: the paper's
        (:data:`~iasa.schema.FIGURE3_SETTINGS`), or the trained value nearest to it, which
        the figure draws and says so (quick trains lambda 0.5, not 5). Evaluations record
        positions at these settings."""
        trained = dict(self.settings)
        if self.conditioned is not None and self.conditioned.penalties:
            trained[CONDITIONED] = self.conditioned.penalties
        return {
            method: min(sorted(values), key=lambda value: abs(value - FIGURE3_SETTINGS[method]))
            for method, values in trained.items()
            if values
        }

    # -- expansion ---------------------------------------------------------------
    def runs(self) -> list[RunConfig]:
        """Every copilot to train (main grid first, then cross-evaluation copilots)."""
        runs = [
            self._run(pilot, setting_intervention(method, value, self.dual), seed)
            for pilot in self.pilots
            for method, values in self.settings.items()
            for value in values
            for seed in self.seeds
        ]
        if self.conditioned is not None:
            runs += [
                self._run(pilot, self.conditioned.intervention(), seed)
                for pilot in self.pilots
                for seed in self.seeds
            ]
        if self.cross_eval is not None:
            ce = self.cross_eval
            runs += [
                self._run(pilot, setting_intervention(ce.method, ce.value), seed, pad="random")
                for pilot in ce.pilots
                for seed in ce.seeds
            ]
        return runs

    def _run(
        self, pilot: str, intervention: InterventionConfig, seed: int, pad: str | None = None
    ) -> RunConfig:
        """One copilot of the sweep, with the sweep's steps, pad and learner."""
        learner = {"actions": "continuous", "sac": self.sac} if self.continuous else {}
        if self.relabel_pilot:
            intervention = replace(intervention, relabel_pilot=True)
        return RunConfig(
            pilot=pilot,
            intervention=intervention,
            seed=seed,
            steps=self.steps,
            pad=pad or self.pad,
            ddqn=self.ddqn,
            eval_every=self.eval_every,
            **learner,
        )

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
        if not self.eval_every:  # likewise
            del data["eval_every"]
        if not self.relabel_pilot:  # likewise
            del data["relabel_pilot"]
        for flag in CONDITIONED_FLAGS if "conditioned" in data else ():
            if not data["conditioned"][flag]:
                del data["conditioned"][flag]  # likewise
        if self.continuous:  # SAC copilots have no Double DQN settings (they are the defaults)
            del data["ddqn"]
            data["sac"] = {**asdict(self.sac), "hidden": list(self.sac.hidden)}
        else:  # as before continuous sweeps existed: discrete sweeps still resume
            del data["actions"], data["sac"]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SweepConfig:
        """A sweep from a table (a TOML file's, :meth:`to_dict`'s): no key unknown or missing."""
        if isinstance(data, Mapping):
            data = {"name": "custom", **data}
            if data.get("conditioned") is not None:
                data.setdefault("settings", {})
        data = check_table("sweep", data, cls)
        for key, kind in _TABLES.items():
            if data.get(key) is not None:
                data[key] = from_table(key, kind, data[key])
        return cls(**data)

    @classmethod
    def from_toml(cls, path: str | Path) -> SweepConfig:
        """The sweep in a TOML file; every error names the file, then the field."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such file") from None
        except (OSError, UnicodeDecodeError) as error:
            raise ConfigError(f"{path}: cannot be read as a sweep file ({error})") from None
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"{path}: not valid TOML ({error})") from None
        data.setdefault("name", path.stem)
        with within(f"{path}: "):
            return cls.from_dict(data)


_TABLES = {
    "ddqn": DDQNConfig,
    "cross_eval": CrossEvalConfig,
    "conditioned": ConditionedConfig,
    "sac": SACConfig,
}


def setting_intervention(method: str, value: float, dual: str | None = None) -> InterventionConfig:
    """The intervention of a sweep setting: ``method`` with its main parameter at ``value``."""
    extra = {"dual": dual} if method == "adaptive" and dual is not None else {}
    return InterventionConfig(method=method, **{MAIN_PARAMETER[method]: value}, **extra)
