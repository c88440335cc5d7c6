"""The four ways to control interventions, each rule defined once over arrays.

Every function here works on arrays with one entry per environment, so the
same code serves one environment, many environments stepped together, the
learner and the play mode.

- ``tolerance`` (Reddy et al. 2018): the copilot picks its action with
  :func:`tolerance_action`; whatever it picks is executed, at no cost.
- ``budget``: at most ``budget`` interventions per episode; once spent, the
  pilot's action is executed and each attempt to intervene costs
  ``exhausted_penalty``.
- ``penalty``: each intervention costs ``penalty``.
- ``adaptive``: like ``penalty``, with lambda moved by dual ascent toward the
  target intervention rate (``dual``: which rule moves it, see :mod:`iasa.dual`).
- ``penalty`` with ``penalty_range = (low, high)``: one *conditioned* copilot for
  every penalty: lambda is drawn log-uniformly from the range per training
  episode and observed by the copilot (``log10 lambda``), and set by the user
  when it is deployed.

A step's reward is ``raw_reward - penalty * charged`` (:func:`penalised_reward`);
``charged`` is the intervention flag for penalty/adaptive and the
exhausted-budget attempt for budget (:func:`settle_attempts`, shared with the
continuous gate of :mod:`iasa.continuous_interventions`).

Every method needs its main parameter (:data:`MAIN_PARAMETER`); there is no
default, so a missing one is a :class:`~iasa.errors.ConfigError`. "The pilot
flies alone" (no copilot) is one config, :meth:`InterventionConfig.pilot_alone`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from itertools import pairwise
from typing import Any, NamedTuple

import numpy as np

from iasa.actions import compose, lateral_engine, main_engine
from iasa.dual import DUAL_RULES, DualState
from iasa.errors import (
    ConfigError,
    check_choice,
    check_flag,
    check_number,
    check_table,
    check_whole,
    refuse,
)
from iasa.seeding import member_rng

METHODS = ("tolerance", "budget", "penalty", "adaptive")
CHARGING_METHODS = ("penalty", "adaptive")  # the methods that pay lambda per intervention
MIXED = "mixed"  # InterventionRule.method of a batch whose environments differ in method
DEFAULT_DUAL = "pid"  # the adaptive method's dual rule when none is given (measured: README)

#: The parameter that sets how much each method intervenes.
MAIN_PARAMETER = {
    "tolerance": "alpha",
    "budget": "budget",
    "penalty": "penalty",
    "adaptive": "target_rate",
}
#: Secondary parameters and their defaults.
EXTRA_PARAMETERS: dict[str, dict[str, float]] = {
    "tolerance": {},
    "budget": {"exhausted_penalty": 1.0},
    "penalty": {},
    "adaptive": {"dual_lr": 0.01, "initial_penalty": 1.0},
}
#: Every method's numeric parameters (each belongs to the methods that name it above).
PARAMETERS = (
    "alpha",
    "budget",
    "penalty",
    "target_rate",
    "dual_lr",
    "initial_penalty",
    "exhausted_penalty",
)


@dataclass(frozen=True)
class InterventionConfig:
    """A method and its parameters, validated at construction.

    Parameters that do not belong to ``method`` must be left ``None``;
    secondary parameters left ``None`` take the defaults in :data:`EXTRA_PARAMETERS`.
    """

    method: str
    alpha: float | None = None
    budget: int | None = None
    penalty: float | None = None
    target_rate: float | None = None
    dual_lr: float | None = None
    initial_penalty: float | None = None
    exhausted_penalty: float | None = None
    dual: str | None = None  # adaptive: the dual rule (see iasa.dual), default DEFAULT_DUAL
    penalty_range: tuple[float, float] | None = None  # penalty: a conditioned copilot
    # conditioned: learn each sampled transition at a lambda drawn afresh from the range
    # (its reward recomputed), not only at the one it was flown at; False is stored as None
    relabel: bool | None = None
    # conditioned: learn the reward divided by 1 + lambda (iasa.learning.learning_terms);
    # False is stored as None
    normalise: bool | None = None
    # conditioned: two value heads, the task's and the interventions', combined as
    # Q = Q_task - lambda * Q_charged (iasa.learning.ddqn); False is stored as None
    decompose: bool | None = None
    # Double DQN: learn each sampled transition as if the pilot had proposed a uniformly
    # random action, its charge recomputed (hindsight pilot actions,
    # iasa.learning.learning_terms.PilotRelabel); not budget; False is stored as None
    relabel_pilot: bool | None = None

    def __post_init__(self) -> None:
        check_choice("method", self.method, METHODS)
        main = MAIN_PARAMETER[self.method]
        allowed = (main, *EXTRA_PARAMETERS[self.method])
        for name in PARAMETERS:
            value = getattr(self, name)
            if value is not None and name not in allowed:
                raise ConfigError(
                    f"{name}: {value!r} does not belong to method {self.method!r}; "
                    f"its parameters are {', '.join(allowed)}"
                )
        self._check_dual()
        self._check_relabel_pilot()
        if self._check_penalty_range():
            allowed = ()
        elif getattr(self, main) is None:
            raise ConfigError(f"{main}: missing; method {self.method!r} needs it")
        for name, default in EXTRA_PARAMETERS[self.method].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, default)
        for name in allowed:
            object.__setattr__(self, name, _check_parameter(name, getattr(self, name)))

    def _check_dual(self) -> None:
        if self.method != "adaptive":
            if self.dual is not None:
                raise ConfigError(
                    f"dual: {self.dual!r} does not belong to method {self.method!r}; "
                    "only adaptive has a dual rule"
                )
            return
        if self.dual is None:
            object.__setattr__(self, "dual", DEFAULT_DUAL)
        check_choice("dual", self.dual, DUAL_RULES)

    def _check_relabel_pilot(self) -> None:
        if self.relabel_pilot is None:
            return
        check_flag("relabel_pilot", self.relabel_pilot)
        if not self.relabel_pilot:
            object.__setattr__(self, "relabel_pilot", None)  # one spelling of "off"
        elif self.method == "budget":
            raise ConfigError(
                "relabel_pilot: true does not belong to method 'budget'; a budget copilot's "
                "remaining budget depends on which past actions were interventions, so its "
                "transitions cannot be learned with another pilot action (tolerance, "
                "penalty and adaptive can)"
            )

    def _check_penalty_range(self) -> bool:
        """Validate ``penalty_range`` (and its flags, :data:`CONDITIONED_FLAGS`); whether
        this is a conditioned copilot."""
        for flag in CONDITIONED_FLAGS:
            value = getattr(self, flag)
            if value is None:
                continue
            check_flag(flag, value)
            if self.penalty_range is None:
                raise ConfigError(
                    f"{flag}: {value!r} belongs to a conditioned copilot; give penalty_range too"
                )
            if not value:
                object.__setattr__(self, flag, None)  # one spelling of "off"
        if self.normalise and self.decompose:
            raise ConfigError(
                "normalise and decompose: choose one; decomposed values are each of one "
                "size already (the task's return and the interventions' count)"
            )
        if self.penalty_range is None:
            return False
        if self.method != "penalty":
            raise ConfigError(
                f"penalty_range: {self.penalty_range!r} does not belong to method "
                f"{self.method!r}; only penalty copilots can be conditioned"
            )
        if self.penalty is not None:
            raise ConfigError(
                f"penalty: {self.penalty!r} cannot be given with penalty_range; "
                "a conditioned copilot is flown at a penalty chosen when it is deployed"
            )
        object.__setattr__(self, "penalty_range", check_penalty_range(self.penalty_range))
        return True

    @classmethod
    def pilot_alone(cls) -> InterventionConfig:
        """The rule under which the pilot flies alone: penalty 0, so nothing is ever charged.

        The one way "no copilot" is encoded (rollouts, evaluation, play, training the
        optimal pilot). Pair it with a copilot that always agrees
        (:func:`iasa.rollout.pilot_alone`) or with ``pilot=None``.
        """
        return cls(method="penalty", penalty=0.0)

    @property
    def conditioned(self) -> bool:
        """Whether lambda is an input of the copilot (a ``penalty_range`` was given)."""
        return self.penalty_range is not None

    @property
    def value_heads(self) -> int:
        """How many sets of action values its Q-network outputs: 2 when decomposed (the
        task's and the interventions', :mod:`iasa.learning.ddqn`), else 1."""
        return 2 if self.decompose else 1

    @property
    def parameter_name(self) -> str:
        """Name of the method's main parameter (alpha, budget, penalty, target_rate)."""
        return MAIN_PARAMETER[self.method]

    @property
    def parameter(self) -> float:
        """Value of the method's main parameter (conditioned: the range's geometric middle)."""
        if self.conditioned:
            low, high = self.penalty_range
            return math.sqrt(low * high)
        return float(getattr(self, self.parameter_name))

    @property
    def label(self) -> str:
        """The setting in a run's name: ``{method}-{value}`` (adaptive: ``-{dual rule}`` too;
        ``-relabel-pilot`` last when it learns with hindsight pilot actions)."""
        if self.conditioned:
            low, high = self.penalty_range
            flags = "".join(f"-{flag}" for flag in CONDITIONED_FLAGS if getattr(self, flag))
            label = f"penalty-{low:g}to{high:g}{flags}"
        else:
            label = f"{self.method}-{self.parameter:g}"
            label = label if self.dual is None else f"{label}-{self.dual}"
        return f"{label}-relabel-pilot" if self.relabel_pilot else label

    def to_dict(self) -> dict[str, Any]:
        """The set fields only (round-trips through :meth:`from_dict`)."""
        data = {k: v for k, v in asdict(self).items() if v is not None}
        if self.penalty_range is not None:
            data["penalty_range"] = list(self.penalty_range)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> InterventionConfig:
        data = check_table("intervention", data, cls)
        if data.get("method") == "adaptive" and "dual" not in data:
            data["dual"] = "paper"  # recorded before there was a choice of rule
        return cls(**data)


#: How a conditioned copilot may learn, besides at the lambda each transition was flown at
#: (switches of :class:`InterventionConfig`; see :mod:`iasa.learning.learning_terms`).
CONDITIONED_FLAGS = ("relabel", "normalise", "decompose")

#: What each parameter allows: ``(low, high)``, ``None`` for no bound.
PARAMETER_BOUNDS: dict[str, tuple[float, float | None]] = {
    "alpha": (0.0, 1.0),
    "budget": (0, None),
    "penalty": (0.0, None),
    "target_rate": (0.0, 1.0),
    "dual_lr": (0.0, None),  # > 0: at 0 lambda never moves
    "initial_penalty": (0.0, None),
    "exhausted_penalty": (0.0, None),
}


def _check_parameter(name: str, value: Any) -> float | int:
    """A method parameter checked against :data:`PARAMETER_BOUNDS` (a budget made an int)."""
    low, high = PARAMETER_BOUNDS[name]
    if name != "budget":
        return check_number(name, value, low, high, low_open=name == "dual_lr")
    if isinstance(value, float) and value.is_integer():
        value = int(value)  # a sweep keeps its grid of settings as floats
    return check_whole(name, value, 0)


_RANGE_RULE = "with finite 0 < LOW < HIGH (lambda is observed on a log scale)"


def check_penalty_range(value: Any, text: Any = None) -> tuple[float, float]:
    """``(low, high)`` from a pair of numbers with finite ``0 < low < high``."""
    text = value if text is None else text
    form = "two numbers LOW,HIGH" if isinstance(text, str) else "a list of two numbers [LOW, HIGH]"
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)) or len(value) != 2:
        refuse("penalty_range", text, f"{form} {_RANGE_RULE}")
    try:
        low, high = (check_number("penalty_range", v, 0.0, low_open=True) for v in value)
    except ConfigError:
        refuse("penalty_range", text, f"{form} {_RANGE_RULE}")
    if not low < high:
        refuse("penalty_range", text, f"{form} {_RANGE_RULE}")
    return (low, high)


def piece_ranges(penalty_range: tuple[float, float], pieces: int) -> list[tuple[float, float]]:
    """``penalty_range`` cut into ``pieces`` adjoining ranges of equal width in ``log
    lambda`` (the inner ends to 2 significant digits), low to high: the ranges of a
    pieced copilot's pieces (:func:`iasa.models.save_pieced`)."""
    low, high = check_penalty_range(penalty_range)
    if isinstance(pieces, bool) or not isinstance(pieces, int) or not 2 <= pieces <= 10:
        refuse("pieces", pieces, "a whole number from 2 to 10")
    inner = np.geomspace(low, high, pieces + 1)[1:-1]
    ends = [low, *(float(f"{end:.2g}") for end in inner), high]
    if any(a >= b for a, b in pairwise(ends)):
        raise ConfigError(
            f"pieces: {pieces} is not allowed; lambda {low:g}-{high:g} is too narrow to cut "
            f"into {pieces} (give fewer pieces or a wider range)"
        )
    return list(pairwise(ends))


def pieces_problem(lower: tuple[float, float], upper: tuple[float, float]) -> str | None:
    """What keeps two pieces' lambda ranges (``upper`` starting above ``lower``) from being
    neighbours in a pieced copilot, or ``None``: they must adjoin or overlap, and neither
    lie inside the other."""
    (low, top), (bottom, high) = lower, upper
    if bottom > top and not math.isclose(top, bottom, rel_tol=1e-9):
        return "leave a gap; each piece's range must start where the last ends or inside it"
    if bottom <= low or high <= top:
        return "lie one inside the other; each piece must reach beyond the last at both ends"
    return None


def parse_piece_ranges(values: list[str]) -> list[tuple[float, float]]:
    """The ranges of ``--piece-range LOW,HIGH`` (given two or more times), low to high,
    checked to make a pieced copilot (:func:`pieces_problem`)."""
    if len(values) < 2:
        refuse("piece_range", ", ".join(values), "two or more ranges (give --piece-range again)")
    ranges = sorted(parse_penalty_range(value) for value in values)
    for lower, upper in pairwise(ranges):
        problem = pieces_problem(lower, upper)
        if problem:
            raise ConfigError(
                f"piece_range: {lower[0]:g},{lower[1]:g} and {upper[0]:g},{upper[1]:g} {problem}"
            )
    return ranges


def parse_penalty_range(value: Any) -> tuple[float, float]:
    """``(low, high)`` from a ``"LOW,HIGH"`` option or a pair; ``0 < low < high``, finite."""
    if not isinstance(value, str):
        return check_penalty_range(value)
    try:
        return check_penalty_range([float(part) for part in value.split(",")], value)
    except ValueError:
        refuse("penalty_range", value, f"two numbers LOW,HIGH {_RANGE_RULE}")


# -- pure rules over arrays ----------------------------------------------------
def tolerance_threshold(
    q_values: np.ndarray, alpha: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Reddy et al.'s acceptance test over candidate values ``[N, M]``: the shifted
    values ``Q' = Q - min Q`` (per row) and the threshold ``(1 - alpha) * max Q'`` (``[N]``)
    that an acceptable candidate's ``Q'`` reaches (inclusive)."""
    q = np.asarray(q_values, dtype=np.float64)
    alpha = np.broadcast_to(np.asarray(alpha, dtype=np.float64), q.shape[:1])
    shifted = q - q.min(axis=1, keepdims=True)
    return shifted, (1.0 - alpha) * shifted.max(axis=1)


def tolerance_action(
    q_values: np.ndarray, pilot_actions: np.ndarray, alpha: float | np.ndarray
) -> np.ndarray:
    """Reddy et al.'s cascade: the first acceptable of four candidate actions.

    ``q_values`` is ``[N, 6]``. With ``Q' = Q - min Q``, an action is acceptable
    if ``Q'(a) >= (1 - alpha) * max Q'``. Candidates in order: the pilot's
    action; the pilot's main engine with the lateral part of the copilot's best
    action; the best action's main engine with the pilot's lateral part; the
    best action (always acceptable).
    """
    pilot = np.asarray(pilot_actions, dtype=np.int64)
    shifted, threshold = tolerance_threshold(q_values, alpha)
    best = shifted.argmax(axis=1)
    candidates = (
        pilot,
        compose(main_engine(pilot), lateral_engine(best)),
        compose(main_engine(best), lateral_engine(pilot)),
    )
    chosen = best.copy()
    undecided = np.ones(len(pilot), dtype=bool)
    rows = np.arange(len(pilot))
    for candidate in candidates:
        ok = undecided & (shifted[rows, candidate] >= threshold)
        chosen[ok] = candidate[ok]
        undecided &= ~ok
    return chosen


class Decision(NamedTuple):
    """What the intervention rule made of one step, one entry per environment."""

    executed: np.ndarray  # action sent to the lander
    intervened: np.ndarray  # the copilot's action was executed instead of the pilot's
    charged: np.ndarray  # whether this step pays the penalty


def decide(
    copilot_actions: np.ndarray,
    pilot_actions: np.ndarray,
    budget_left: np.ndarray | None = None,
    method: str | np.ndarray = "penalty",
) -> Decision:
    """What is executed and what is charged (budget: while budget is left, see below).

    Under ``budget`` the copilot's action is executed while ``budget_left > 0``;
    afterwards the pilot's is, and a differing copilot action is charged. The
    intervention that spends the last unit is not charged. Other methods
    always execute the copilot's action; penalty/adaptive charge every intervention.
    ``method`` is one name or one per environment (see :func:`settle_attempts`).
    """
    copilot = np.asarray(copilot_actions, dtype=np.int64)
    pilot = np.asarray(pilot_actions, dtype=np.int64)
    intervened, charged = settle_attempts(copilot != pilot, budget_left, method)
    return Decision(np.where(intervened, copilot, pilot), intervened, charged)


def settle_attempts(
    attempted: np.ndarray, budget_left: np.ndarray | None, method: str | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Which attempted interventions happen (``intervened``) and which steps are ``charged``.

    The method-independent core of every decision (discrete: an attempt is a copilot
    action that differs from the pilot's; continuous: an open gate). Under ``budget`` an
    attempt happens while ``budget_left > 0`` and is charged once it is spent (the
    attempt that spends the last unit is free); penalty/adaptive charge every
    intervention; tolerance charges nothing. ``method`` is one name, or one per
    environment (a population of copilots of several methods).
    """
    attempted = np.asarray(attempted, dtype=bool)
    if isinstance(method, str):  # one method for all: no string arrays to compare (per step)
        if method == "budget":
            exhausted = np.asarray(budget_left) <= 0
            return attempted & ~exhausted, attempted & exhausted
        return attempted, attempted.copy() if method in CHARGING_METHODS else attempted & False
    method = np.asarray(method)
    is_budget = method == "budget"
    exhausted = is_budget & (np.asarray(budget_left) <= 0) if is_budget.any() else np.False_
    charges = np.logical_or.reduce([method == name for name in CHARGING_METHODS])
    return attempted & ~exhausted, attempted & (exhausted | charges)


def penalised_reward(
    raw_reward: np.ndarray, charged: np.ndarray, penalty: np.ndarray
) -> np.ndarray:
    """``raw_reward - penalty * charged``."""
    return np.asarray(raw_reward) - np.asarray(penalty) * np.asarray(charged, dtype=np.float64)


class InterventionRule:
    """The per-environment state of a method: budgets left and the lambda in force.

    One config for every environment, or one config per environment (a
    population of copilots stepped together; their methods may differ, see
    :attr:`methods`). ``penalty`` (lambda, one per environment) belongs to the
    copilot: it persists across episodes and can be read and set with
    :meth:`set_penalty` (to save it with a model and load it back). A *seeded*
    reset restarts it from the value last set (or the method's initial value),
    so that a seed fixes a whole trajectory. Only adaptive environments move
    lambda (one dual rule per batch); only conditioned ones draw it per episode.
    """

    def __init__(
        self, config: InterventionConfig | list[InterventionConfig], num_envs: int = 1
    ) -> None:
        configs = [config] * num_envs if isinstance(config, InterventionConfig) else list(config)
        if len(configs) != num_envs:
            raise ConfigError(f"intervention: {len(configs)} configs for {num_envs} environments")
        self.configs = configs
        self.config = configs[0]
        names = [c.method for c in configs]
        uniform = len(set(names)) == 1
        #: the method of each environment: one name when they share it (the fast path)
        self.methods: str | np.ndarray = names[0] if uniform else np.array(names)
        self.method = names[0] if uniform else MIXED
        self.num_envs = num_envs
        self.is_budget = np.array([n == "budget" for n in names])
        self.uses_budget = bool(self.is_budget.any())  # whether any environment has a budget
        self.is_conditioned = np.array([c.conditioned for c in configs])
        #: whose copilot observes one number more (the budget left, or log10 lambda)
        self.has_extra = self.is_budget | self.is_conditioned
        self.budget = np.array([c.budget or 0 for c in configs], dtype=np.int64)
        self.alpha = np.array([c.alpha or 0.0 for c in configs])
        self.target_rate = np.array([c.target_rate or 0.0 for c in configs])
        self.dual_lr = np.array([c.dual_lr or 0.0 for c in configs])
        self.budget_left = self.budget.copy()
        self.penalty = np.array([self.initial_penalty(c) for c in configs], dtype=np.float64)
        self._restart_penalty = self.penalty.copy()
        is_adaptive = np.array([n == "adaptive" for n in names])
        adaptive = np.flatnonzero(is_adaptive)
        if len({configs[i].dual for i in adaptive}) > 1:
            raise ConfigError("intervention: one dual rule per batch")
        #: the adaptive environments, whose lambda the dual rule moves (all of them: a slice)
        self._adaptive: slice | np.ndarray = slice(None) if is_adaptive.all() else adaptive
        self._dual_row = np.cumsum(is_adaptive) - 1  # environment -> its row in the dual state
        self.dual = (
            DualState(
                configs[adaptive[0]].dual,
                self.target_rate[self._adaptive],
                self.dual_lr[self._adaptive],
                self.penalty[self._adaptive],
            )
            if len(adaptive)
            else None
        )
        self.penalty_ranges = [c.penalty_range for c in configs]  # conditioned: lambda's range
        self._penalty_rngs: list[np.random.Generator | None] | None = None

    @staticmethod
    def initial_penalty(config: InterventionConfig) -> float:
        """The lambda a fresh copilot starts with."""
        return {
            "tolerance": 0.0,
            "budget": config.exhausted_penalty,
            "penalty": (config.parameter if config.conditioned else config.penalty),
            "adaptive": config.initial_penalty,
        }[config.method]

    @property
    def conditioned(self) -> bool:
        """Whether every environment's copilot observes lambda (penalty-conditioned copilots)."""
        return bool(self.is_conditioned.all())

    def sample_penalties(self, rngs: list[np.random.Generator | None] | None) -> None:
        """Draw lambda log-uniformly from the range at every reset (training a conditioned
        copilot), one stream per environment (``None`` for one that is not conditioned);
        ``None`` stops drawing (lambda as set)."""
        if rngs is not None and len(rngs) != self.num_envs:
            raise ConfigError(f"intervention: {len(rngs)} streams for {self.num_envs} envs")
        if rngs is not None and any(
            rng is not None and not conditioned
            for rng, conditioned in zip(rngs, self.is_conditioned, strict=True)
        ):
            raise ConfigError("intervention: only a conditioned copilot draws its penalty")
        self._penalty_rngs = rngs

    def sample_penalties_by_seed(self, seeds: list[int]) -> None:
        """:meth:`sample_penalties` from each conditioned environment's own ``"penalty"``
        stream of its seed (one seed per environment): how training draws lambda."""
        if len(seeds) != self.num_envs:
            raise ConfigError(f"intervention: {len(seeds)} seeds for {self.num_envs} envs")
        self.sample_penalties(
            [
                member_rng(seed, "penalty") if conditioned else None
                for seed, conditioned in zip(seeds, self.is_conditioned, strict=True)
            ]
        )

    def set_penalty(self, values: float | np.ndarray) -> None:
        """Set lambda (all environments, or one value each) and restart seeded resets from it."""
        self.penalty = np.broadcast_to(
            np.asarray(values, dtype=np.float64), (self.num_envs,)
        ).copy()
        self._restart_penalty = self.penalty.copy()
        if self.dual is not None:
            for index in np.arange(self.num_envs)[self._adaptive]:
                self.dual.restart(int(self._dual_row[index]), float(self.penalty[index]))

    def reset(self, index: int, restart_penalty: bool = False) -> None:
        """A new episode in environment ``index``: the budget is refilled; lambda persists
        unless ``restart_penalty`` (a seeded reset) puts it back to its last set value."""
        self.budget_left[index] = self.budget[index]
        rng = None if self._penalty_rngs is None else self._penalty_rngs[index]
        if rng is not None:
            low, high = np.log(self.penalty_ranges[index])
            self.penalty[index] = float(np.exp(rng.uniform(low, high)))
        elif restart_penalty:
            self.penalty[index] = self._restart_penalty[index]
            if self._moves(index):
                self.dual.restart(int(self._dual_row[index]), float(self.penalty[index]))

    def _moves(self, index: int) -> bool:
        """Whether environment ``index``'s lambda is moved by the dual rule."""
        return self.dual is not None and self.configs[index].method == "adaptive"

    def budget_fraction(self) -> np.ndarray:
        """Remaining budget as a fraction of the budget (0 when the budget is 0)."""
        return (self.budget_left / np.maximum(self.budget, 1)).astype(np.float32)

    def decide(self, copilot_actions: np.ndarray, pilot_actions: np.ndarray) -> Decision:
        """What this step would execute and charge, against :attr:`budget_left` (nothing is
        spent: see :meth:`apply`)."""
        return decide(copilot_actions, pilot_actions, self.budget_left, self.methods)

    def apply(
        self,
        copilot_actions: np.ndarray,
        pilot_actions: np.ndarray,
        active: np.ndarray | None = None,
    ) -> Decision:
        """Decide one step for every environment and spend budget.

        Environments outside an ``active`` mask are idle: they neither intervene
        nor are charged, so they spend no budget.
        """
        return self.spend(self.decide(copilot_actions, pilot_actions), active)

    def spend(self, decision: Decision, active: np.ndarray | None = None) -> Decision:
        """Mask idle environments (outside ``active``) out of a decision made against
        :attr:`budget_left`, and spend one unit of budget per intervention."""
        if active is not None:
            decision = decision._replace(
                intervened=decision.intervened & active, charged=decision.charged & active
            )
        if self.uses_budget:
            self.budget_left -= decision.intervened & self.is_budget
        return decision

    def adapt(
        self,
        intervened: np.ndarray,
        greedy: np.ndarray | None = None,
        settled: bool = True,
        active: np.ndarray | None = None,
    ) -> None:
        """A step's dual update (adaptive environments only): executed and greedy
        intervention flags; ``settled``: exploration has reached its floor. Without
        ``greedy`` every action is taken as the copilot's greedy choice (a standalone
        environment cannot tell). The lambda of environments outside an ``active``
        mask (idle) does not move."""
        if self.dual is None:
            return
        greedy = intervened if greedy is None else greedy
        rows = self._adaptive
        old = self.penalty[rows]
        moved = self.dual.on_step(old, intervened[rows], greedy[rows], settled)
        self.penalty[rows] = moved if active is None else np.where(active[rows], moved, old)

    def end_episode(
        self, index: int, greedy_interventions: int, steps: int, settled: bool = True
    ) -> None:
        """Environment ``index`` finished an episode (the episode-level dual rules step here)."""
        if not self._moves(index):
            return
        self.penalty[index] = self.dual.on_episode(
            self.penalty[self._adaptive],
            int(self._dual_row[index]),
            greedy_interventions,
            steps,
            settled,
        )
