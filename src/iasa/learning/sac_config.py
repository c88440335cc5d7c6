"""SAC's settings, apart from the learner (no PyTorch needed), so that
:class:`~iasa.learning.config.RunConfig` can hold them. SAC trains every method
(penalty also conditioned on lambda, ``penalty_range``)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

from iasa.errors import check_choice, check_list, check_number, check_whole

#: Which weights a SAC copilot keeps (``SACConfig.checkpoint``): the Double DQN
#: trainer's ``evaluation`` rule (:mod:`iasa.learning.checkpoint`) or the final weights.
SAC_CHECKPOINTS = ("evaluation", "final")


@dataclass(frozen=True)
class SACConfig:
    """SAC settings: SB3's defaults, except where 350k steps on 2 CPU cores ask otherwise.

    An update costs about ``18 * batch * h^2`` multiply-adds per member (actor and
    twin critics forward and backward, target critics forward). Measured here
    (one thread, 16 members): 3.2 ms per member per update at (128, 128) and batch
    256, 1.4 ms at (128, 128) and batch 128 or at (64, 64) and 256; SB3's
    (256, 256) and 256 is about 9 ms. At one update per step, 350k steps of
    16 copilots then take about 2 hours of one core (two such populations on 2
    cores), against about 14 hours with SB3's sizes.

    - ``hidden = (128, 128)``: twice the width that already flies the lander
      (the Double DQN copilots use (64, 64)); the copilot has 10 inputs and 3 outputs.
    - ``batch_size = 128``: the cost of a wider network is paid for with a smaller
      batch rather than a narrower net (TD3's original batch was 100); SB3's 256
      doubles the update's cost.
    - ``buffer_size = 200_000``: SB3's 1e6 would never wrap in 350k steps and
      costs 104 bytes a transition per member; 200k keeps most of a run
      (21 MB a member, 330 MB for 16) and drops only the earliest, mostly
      random-action, data.
    - ``learning_starts = 10_000`` steps of uniformly random actions first (RL
      Zoo's setting for LunarLanderContinuous; SB3's default 100 is for short runs).
    - ``initial_alpha = 1.0`` and ``target_entropy = None`` (``-action_dim``):
      SB3's ``ent_coef="auto"``; ``lr``, ``gamma``, ``tau``, ``train_freq``: SB3's.
    - ``checkpoint = "evaluation"``: as a Double DQN copilot, the weights of the best
      periodic greedy evaluation on held-out episodes (every ``CHECKPOINT_EVAL_EVERY``
      steps unless the run sets ``eval_every``; an adaptive copilot's candidates get
      the second look); ``"final"`` keeps the final weights (unless ``eval_every``).
    """

    hidden: tuple[int, ...] = (128, 128)  # ReLU widths of the actor and of each critic
    learning_rate: float = 3e-4  # Adam step size of actor, critics and temperature
    gamma: float = 0.99  # discount
    tau: float = 0.005  # polyak step of the target critics
    buffer_size: int = 200_000  # replay capacity per copilot
    batch_size: int = 128  # transitions per update
    learning_starts: int = 10_000  # steps of uniformly random actions before updates
    train_freq: int = 1  # environment steps per update
    initial_alpha: float = 1.0  # the entropy temperature a member starts with
    target_entropy: float | None = None  # None: -action_dim (SB3's "auto")
    checkpoint: str = "evaluation"  # which weights are kept: SAC_CHECKPOINTS

    def __post_init__(self) -> None:
        widths = check_list(
            "hidden", self.hidden, partial(check_whole, low=1), empty=True, distinct=False
        )
        object.__setattr__(self, "hidden", widths)
        for name, low in (("buffer_size", 1), ("batch_size", 1), ("learning_starts", 0)):
            object.__setattr__(self, name, check_whole(name, getattr(self, name), low))
        object.__setattr__(self, "train_freq", check_whole("train_freq", self.train_freq, 1))
        for name, (low, high, low_open) in _NUMBER_BOUNDS.items():
            value = check_number(name, getattr(self, name), low, high, low_open)
            object.__setattr__(self, name, value)
        check_choice("checkpoint", self.checkpoint, SAC_CHECKPOINTS)
        if self.target_entropy is not None:
            value = check_number("target_entropy", self.target_entropy)
            object.__setattr__(self, "target_entropy", value)

    def entropy_target(self, action_size: int) -> float:
        """The entropy the temperature steers towards (``-action_size`` unless set)."""
        return -float(action_size) if self.target_entropy is None else self.target_entropy


#: SACConfig's real-valued settings: (low, high, low excluded); each must be finite.
_NUMBER_BOUNDS = {
    "learning_rate": (0.0, None, True),
    "gamma": (0.0, 1.0, False),
    "tau": (0.0, 1.0, True),  # at 0 the targets never move
    "initial_alpha": (0.0, None, True),  # alpha is exp(log_alpha) > 0
}
