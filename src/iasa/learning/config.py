"""Typed, validated configs: the Double DQN settings and one training run."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from iasa.errors import ConfigError, check_choice, check_range
from iasa.interventions import InterventionConfig
from iasa.lander import PAD_MODES
from iasa.learning.checkpoint import ADAPTIVE_CHECKPOINTS
from iasa.pilots import PILOT_NAMES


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
    # keep the weights at the best mean return over this many training episodes
    # (the anchors' rule; 0 keeps the final weights; a run with eval_every > 0
    # keeps its best periodic evaluation instead)
    checkpoint_window: int = 100
    # how an adaptive copilot's weights are picked (see iasa.learning.checkpoint)
    adaptive_checkpoint: str = "evaluation"

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if not self.hidden or min(self.hidden) < 1:
            raise ConfigError(f"hidden: {self.hidden!r} is not allowed; give widths >= 1")
        check_range("learning_rate", self.learning_rate, 0.0)
        check_range("gamma", self.gamma, 0.0, 1.0)
        for name in ("buffer_size", "batch_size", "train_freq", "target_update"):
            check_range(name, getattr(self, name), 1)
        check_range("learning_starts", self.learning_starts, 0)
        check_range("checkpoint_window", self.checkpoint_window, 0)
        check_choice("adaptive_checkpoint", self.adaptive_checkpoint, ADAPTIVE_CHECKPOINTS)
        check_range("exploration_fraction", self.exploration_fraction, 0.0, 1.0)
        check_range("epsilon_start", self.epsilon_start, 0.0, 1.0)
        check_range("epsilon_end", self.epsilon_end, 0.0, 1.0)
        check_range("max_grad_norm", self.max_grad_norm, 0.0)

    def epsilon(self, step: int, total_steps: int) -> float:
        """Linearly decayed exploration rate at ``step`` of ``total_steps``."""
        horizon = max(1.0, self.exploration_fraction * total_steps)
        progress = min(1.0, step / horizon)
        return self.epsilon_start + progress * (self.epsilon_end - self.epsilon_start)

    def settled(self, step: int, total_steps: int) -> bool:
        """Whether epsilon has reached its floor at ``step`` of ``total_steps``."""
        return step >= max(1.0, self.exploration_fraction * total_steps)


@dataclass(frozen=True)
class RunConfig:
    """One copilot (or pilot) to train: what it assists, how, for how long, from which seed.

    ``intervention=None`` trains an agent that flies alone on the full state
    (the optimal pilot); then ``pilot`` must be ``None`` too.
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

    def __post_init__(self) -> None:
        if self.pilot is not None:
            check_choice("pilot", self.pilot, PILOT_NAMES)
        if (self.pilot is None) != (self.intervention is None):
            raise ConfigError("pilot and intervention: give both (a copilot) or neither (a pilot)")
        check_choice("pad", self.pad, PAD_MODES)
        check_range("steps", self.steps, 1)
        check_range("eval_every", self.eval_every, 0)
        check_range("eval_episodes", self.eval_episodes, 1)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed: {self.seed!r} is not allowed; it must be a whole number >= 0")

    @property
    def method(self) -> str:
        return "pilot" if self.intervention is None else self.intervention.method

    @property
    def conditioned(self) -> bool:
        """Whether lambda is an input of the copilot (a penalty-conditioned copilot)."""
        return self.intervention is not None and self.intervention.conditioned

    @property
    def label(self) -> str:
        """The readable part of the name: ``{pilot}__{method}-{value}__{pad}__s{seed}``."""
        if self.intervention is None:
            return f"pilot__{self.pad}__s{self.seed}"
        return f"{self.pilot}__{self.intervention.label}__{self.pad}__s{self.seed}"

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
        """
        return (
            self.pilot if self.pilot_params else self.pilot is None,
            tuple(sorted(self.pilot_params.items())),
            self.pad,
            self.method,
            None if self.intervention is None else self.intervention.dual,
            None if self.intervention is None else self.intervention.penalty_range,
            self.steps,
            self.ddqn,
            self.eval_every,
            self.eval_episodes,
        )

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["intervention"] = None if self.intervention is None else self.intervention.to_dict()
        data["ddqn"] = {**asdict(self.ddqn), "hidden": list(self.ddqn.hidden)}
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        data = dict(data)
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"unknown run setting(s): {', '.join(sorted(unknown))}")
        if data.get("intervention") is not None:
            data["intervention"] = InterventionConfig.from_dict(data["intervention"])
        if "ddqn" in data:
            ddqn = dict(data["ddqn"])
            unknown = set(ddqn) - {f.name for f in fields(DDQNConfig)}
            if unknown:
                raise ConfigError(f"unknown ddqn setting(s): {', '.join(sorted(unknown))}")
            data["ddqn"] = DDQNConfig(**ddqn)
        return cls(**data)

    def with_seed(self, seed: int) -> RunConfig:
        return replace(self, seed=seed)
