"""Typed, validated configs: the Double DQN settings and one training run."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from typing import Any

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
)
from iasa.interventions import DEFAULT_DUAL, InterventionConfig
from iasa.lander import PAD_MODES, observation_size
from iasa.learning.checkpoint import (
    ADAPTIVE_CHECKPOINTS,
    CHECKPOINTS,
    check_evaluation_period,
)
from iasa.learning.sac_config import SACConfig
from iasa.pilots import canonical_pilot, pilot_label


@dataclass(frozen=True)
class DDQNConfig:
    """Double DQN settings; the defaults are the reference setup's."""

    hidden: tuple[int, ...] = (64, 64)  # MLP hidden layer widths (ReLU)
    learning_rate: float = 1e-3  # Adam step size
    gamma: float = 0.99  # discount
    buffer_size: int = 50_000  # replay capacity per copilot
    batch_size: int = 32  # transitions per update
    learning_starts: int = 1_000  # steps of collection before the first update
    train_freq: int = 1  # environment steps per update
    target_update: int = 1_500  # steps between target-network copies
    exploration_fraction: float = 0.1  # share of training over which epsilon decays
    epsilon_start: float = 1.0
    epsilon_end: float = 0.02
    max_grad_norm: float = 10.0  # per-copilot gradient-norm clip
    tolerance_exploration: bool = False  # epsilon-greedy for tolerance copilots with alpha > 0
    # which weights a (non-adaptive) run keeps: "evaluation" (the best of periodic greedy
    # evaluations on held-out episodes; measured best, README), "training-mean" (the
    # anchors' best mean over checkpoint_window training episodes) or "final"
    checkpoint: str = "evaluation"
    # the training-mean rule's window of training episodes (0: the final weights)
    checkpoint_window: int = 100
    # how an adaptive copilot's weights are picked (see iasa.learning.checkpoint)
    adaptive_checkpoint: str = "evaluation"

    def __post_init__(self) -> None:
        widths = check_list("hidden", self.hidden, partial(check_whole, low=1), distinct=False)
        object.__setattr__(self, "hidden", widths)
        for name, low in _WHOLE_AT_LEAST.items():
            object.__setattr__(self, name, check_whole(name, getattr(self, name), low))
        for name, (low, high, low_open) in _NUMBER_BOUNDS.items():
            value = check_number(name, getattr(self, name), low, high, low_open)
            object.__setattr__(self, name, value)
        check_flag("tolerance_exploration", self.tolerance_exploration)
        check_choice("adaptive_checkpoint", self.adaptive_checkpoint, ADAPTIVE_CHECKPOINTS)
        check_choice("checkpoint", self.checkpoint, CHECKPOINTS)

    def epsilon(self, step: int, total_steps: int) -> float:
        """Linearly decayed exploration rate at ``step`` of ``total_steps``."""
        horizon = max(1.0, self.exploration_fraction * total_steps)
        progress = min(1.0, step / horizon)
        return self.epsilon_start + progress * (self.epsilon_end - self.epsilon_start)

    def settled(self, step: int, total_steps: int) -> bool:
        """Whether epsilon has reached its floor at ``step`` of ``total_steps``."""
        return step >= max(1.0, self.exploration_fraction * total_steps)


#: DDQNConfig's whole-number settings and their least value.
_WHOLE_AT_LEAST = {
    "buffer_size": 1,
    "batch_size": 1,
    "learning_starts": 0,
    "train_freq": 1,
    "target_update": 1,
    "checkpoint_window": 0,
}
#: DDQNConfig's real-valued settings: (low, high, low excluded); each must be finite.
_NUMBER_BOUNDS = {
    "learning_rate": (0, None, True),  # at 0 nothing is learned
    "gamma": (0.0, 1.0, False),
    "exploration_fraction": (0.0, 1.0, False),
    "epsilon_start": (0.0, 1.0, False),
    "epsilon_end": (0.0, 1.0, False),
    "max_grad_norm": (0, None, True),  # at 0 every gradient is scaled to nothing
}


#: How a copilot acts: six discrete actions (Double DQN) or [main, lateral, gate] (SAC).
ACTION_KINDS = ("discrete", "continuous")


@dataclass(frozen=True)
class RunConfig:
    """One copilot (or pilot) to train: what it assists, how, for how long, from which seed.

    ``intervention=None`` trains an agent that flies alone on the full state
    (the optimal pilot); then ``pilot`` must be ``None`` too.

    ``actions="continuous"`` trains a SAC copilot (settings ``sac``) on the continuous
    lander (:mod:`iasa.continuous_env`) instead of a Double DQN one (``ddqn``): it
    needs a continuous pilot (SAC trains every method). A discrete run's
    dict (so its name and folder) holds neither ``actions`` nor ``sac``.
    """

    pilot: str | None
    intervention: InterventionConfig | None
    seed: int = 0
    steps: int = 500_000
    pad: str = "center"
    pilot_params: dict[str, Any] = field(default_factory=dict)
    ddqn: DDQNConfig = field(default_factory=DDQNConfig)
    eval_every: int = 0  # evaluate greedily every this many steps and keep the best (0: final)
    eval_episodes: int = 20
    actions: str = "discrete"  # discrete (Double DQN) or continuous (SAC)
    sac: SACConfig = field(default_factory=SACConfig)

    def __post_init__(self) -> None:
        if self.actions == "continuous":
            self._check_continuous_pilot()
        self._check_pilot()
        if (self.pilot is None) != (self.intervention is None):
            raise ConfigError("pilot and intervention: give both (a copilot) or neither (a pilot)")
        check_instance("intervention", self.intervention, InterventionConfig, optional=True)
        check_choice("pad", self.pad, PAD_MODES)
        for name, low in (("seed", 0), ("steps", 1), ("eval_every", 0), ("eval_episodes", 1)):
            object.__setattr__(self, name, check_whole(name, getattr(self, name), low))
        check_instance("ddqn", self.ddqn, DDQNConfig)
        check_choice("actions", self.actions, ACTION_KINDS)
        check_instance("sac", self.sac, SACConfig)
        if self.actions == "continuous":
            self._check_continuous()
        elif self.sac != SACConfig():
            raise ConfigError("sac: only used with actions 'continuous'; leave it out")
        check_evaluation_period("eval_every", self.eval_every, {self.kept_by: self.checkpoint})

    @property
    def kept_by(self) -> str:
        """The setting that says how this run's weights are kept, by its field's name."""
        if self.actions == "continuous":
            return "sac.checkpoint"
        return "ddqn.adaptive_checkpoint" if self.method == "adaptive" else "ddqn.checkpoint"

    @property
    def checkpoint(self) -> str:
        """How this run's weights are kept (:mod:`iasa.learning.checkpoint`): the rule
        :attr:`kept_by` names."""
        if self.actions == "continuous":
            return self.sac.checkpoint
        return self.ddqn.adaptive_checkpoint if self.method == "adaptive" else self.ddqn.checkpoint

    def _check_continuous_pilot(self) -> None:
        """Refuse a pilot with no continuous version (optimal, bc:PATH, base=optimal)."""
        from iasa.continuous_pilots import check_continuous_pilot

        if isinstance(self.pilot, str) and isinstance(self.pilot_params, Mapping):
            check_continuous_pilot(self.pilot, self.pad, dict(self.pilot_params))

    def _check_continuous(self) -> None:
        """A SAC copilot: no Double DQN settings. It keeps the weights
        ``sac.checkpoint`` says (by default of its best periodic evaluation, as a Double
        DQN copilot; the ``ddqn`` checkpoint settings are not used)."""
        if self.intervention is None:
            raise ConfigError(
                "actions: 'continuous' trains copilots only; give a pilot and an intervention"
            )
        if self.ddqn != DDQNConfig():
            raise ConfigError(
                "ddqn: not used with actions 'continuous' (a SAC copilot); set sac instead"
            )
        if self.intervention.decompose:
            raise ConfigError(
                "decompose: True is for Double DQN copilots (six discrete actions); a SAC "
                "copilot's critic has one value head"
            )
        if self.intervention.relabel_pilot:
            raise ConfigError(
                "relabel_pilot: true is for Double DQN copilots (six discrete actions); a "
                "SAC copilot's gate executes the pilot's own command when closed, so the next "
                "state depends on it"
            )

    def _check_pilot(self) -> None:
        """The pilot as its canonical spec (``noisy:p=0.25``): parameters given in
        ``pilot_params`` are folded into it, so one pilot has one name everywhere."""
        if not isinstance(self.pilot_params, Mapping):
            refuse("pilot_params", self.pilot_params, "a table of the pilot's parameters")
        if self.pilot is None:
            if self.pilot_params:
                refuse("pilot_params", dict(self.pilot_params), "left out when there is no pilot")
            return
        defaults = None
        if self.actions == "continuous":  # laggy and noisy fly the heuristic unless told
            from iasa.continuous_pilots import DEFAULT_CONTINUOUS_BASE

            defaults = {"base": DEFAULT_CONTINUOUS_BASE}
        pilot = canonical_pilot(self.pilot, dict(self.pilot_params), defaults=defaults)
        object.__setattr__(self, "pilot", pilot)
        object.__setattr__(self, "pilot_params", {})

    @property
    def method(self) -> str:
        return "pilot" if self.intervention is None else self.intervention.method

    @property
    def conditioned(self) -> bool:
        """Whether lambda is an input of the copilot (a penalty-conditioned copilot)."""
        return self.intervention is not None and self.intervention.conditioned

    @property
    def value_heads(self) -> int:
        """Sets of action values its Q-network outputs (2: a decomposed conditioned copilot)."""
        return 1 if self.intervention is None else self.intervention.value_heads

    @property
    def label(self) -> str:
        """The readable part of the name: ``{pilot}__{method}-{value}__{pad}__s{seed}``
        (continuous runs: ``__continuous`` before the seed)."""
        if self.intervention is None:
            return f"pilot__{self.pad}__s{self.seed}"
        pilot = pilot_label(self.pilot)  # noisy:p=0.25 -> noisy-p=0.25, bc:/x/p01 -> bc-p01
        kind = "__continuous" if self.actions == "continuous" else ""
        return f"{pilot}__{self.intervention.label}__{self.pad}{kind}__s{self.seed}"

    @property
    def name(self) -> str:
        """The run's folder name, unique for its whole configuration: ``{label}__{hash}``.

        The hash (8 hex digits of SHA-256) covers every setting (steps, DDQN,
        pilot parameters, evaluation, the method's other parameters), so runs
        that differ in anything never share a folder.
        """
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return f"{self.label}__{hashlib.sha256(text.encode()).hexdigest()[:8]}"

    def population_key(self) -> tuple:
        """Runs with equal keys can train together in one batched population.

        Members may have different pilots (each environment has its own),
        unless pilot parameters are set, which belong to one kind of pilot.
        They may have different methods too, as long as their networks take
        inputs of one size (tolerance, penalty and adaptive copilots observe the
        state and the pilot's action; budget and conditioned copilots one number
        more; on the random pad the state is one number longer, the pad's x,
        zeroed), their outputs are as many (a decomposed copilot has two value
        heads), their weights are kept by the same rule, and the adaptive ones
        share a dual rule (the others go with the default's). So copilots of both
        pads share a population when their inputs are as long.
        """
        intervention = self.intervention
        extra_inputs, dual = 0, DEFAULT_DUAL
        if intervention is not None:
            extra_inputs = int(intervention.method == "budget") + int(intervention.conditioned)
            dual = intervention.dual or DEFAULT_DUAL
        return (
            self.pilot if self.pilot_params else self.pilot is None,
            tuple(sorted(self.pilot_params.items())),
            observation_size(self.pad) + extra_inputs,  # the input, but the pilot's action
            self.value_heads,
            dual,
            self.checkpoint,
            self.steps,
            self.ddqn,
            self.eval_every,
            self.eval_episodes,
            self.actions,
            self.sac,
        )

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["intervention"] = None if self.intervention is None else self.intervention.to_dict()
        data["ddqn"] = {**asdict(self.ddqn), "hidden": list(self.ddqn.hidden)}
        if self.actions == "discrete":  # as before continuous runs existed: names unchanged
            del data["actions"], data["sac"]
        else:  # a SAC copilot has no Double DQN settings (they are the defaults)
            del data["ddqn"]
            data["sac"] = {**asdict(self.sac), "hidden": list(self.sac.hidden)}
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        data = check_table("run", data, cls)
        if data.get("intervention") is not None:
            table, build = data["intervention"], InterventionConfig.from_dict
            data["intervention"] = from_table("intervention", InterventionConfig, table, build)
        if "ddqn" in data:
            data["ddqn"] = from_table("ddqn", DDQNConfig, data["ddqn"])
        if "sac" in data:
            data["sac"] = from_table("sac", SACConfig, data["sac"])
        return cls(**data)

    def with_seed(self, seed: int) -> RunConfig:
        return replace(self, seed=seed)
