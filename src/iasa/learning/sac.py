"""Soft Actor-Critic over a population of continuous copilots, with stacked weights.

The algorithm is Stable-Baselines3's SAC (Haarnoja et al. 2018, with automatic
entropy tuning), written for ``P`` members at once: every network is a
:class:`~iasa.learning.network.StackedMLP` (weights ``[P, in, out]``, one
``baddbmm`` per layer for all members) and one update steps every member.

- actor: a ReLU MLP whose last layer gives the mean and the log-std of a
  Gaussian (SB3's two heads, side by side in one ``[P, h, 2A]`` layer); the
  log-std is clamped to ``[-20, 2]`` and the sample squashed by ``tanh``, with
  SB3's correction ``log(1 - tanh(u)^2 + 1e-6)``;
- twin critics Q1, Q2 over ``(obs, action)``: one StackedMLP of ``2P``
  members (member ``i``'s critics are rows ``2i`` and ``2i + 1``), and its
  target copy, moved by polyak averaging after every update;
- per-member temperature ``alpha = exp(log_alpha)``, tuned towards the target
  entropy ``-A``.

Each network has one Adam over its stacked weights (:class:`FlatAdam`: Adam is
elementwise, so this is one Adam per member). A member's randomness (weights,
exploration noise, the reparameterisation noise of updates, replay sampling)
comes from its own seed only, so a member trains bit for bit as it would alone
(tested; on this machine's AMD EPYC, MKL's float32 products also depend on their
operands' alignment in memory unless ``MKL_CBWR`` is set, which :mod:`iasa` does:
see ``iasa/__init__.py``). Matrix products and reductions over the batch are per
member already; what could depend on the population's size is which elements of a
tensor fall in the tail of a vectorised loop, where PyTorch may use other
instructions (with other rounding) than in its body. In PyTorch 2.13 on this
CPU ``exp``, ``tanh`` and ``log`` round the same in both (measured), but that
is not promised, so they are applied to ``[P, k * 64]`` tensors (:func:`lanewise`:
each member's values padded to whole vector lanes; free at a batch size that is a
multiple of 64, a copy of a few values when acting); sums over the action's
components are additions in a fixed order; polyak averaging runs over flat
buffers padded as :class:`FlatAdam`'s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from iasa.learning.ddqn import (
    FlatAdam,
    denormals_flushed,
    first_non_finite,
    learning_rewards,
    restore_trained,
    trained_copies,
)
from iasa.learning.network import StackedMLP
from iasa.learning.replay import Batch
from iasa.learning.sac_config import SACConfig  # its home: RunConfig holds one
from iasa.seeding import member_rng, member_seed

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3's clamp of the actor's log-std
SQUASH_EPSILON = 1e-6  # SB3's tanh correction: log(1 - tanh(u)^2 + epsilon)
HALF_LOG_TWO_PI = 0.5 * math.log(2.0 * math.pi)
_LANES = 64  # elements; a multiple of every CPU vector width (and of PyTorch's 2x unroll)
_NOISE_CHUNK = 1 << 16  # noise is drawn this many values per member at a time


# -- pure pieces -------------------------------------------------------------------
def lanewise(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Elementwise ``fn(x)`` for ``x`` ``[P, ...]``, computed on each member's values padded
    to whole vector lanes, so every element takes the same instructions whatever ``P``."""
    members = x.shape[0]
    flat = x.reshape(members, -1)
    width = flat.shape[1]
    pad = -width % _LANES
    if pad:
        flat = torch.nn.functional.pad(flat, (0, pad))
    return fn(flat)[:, :width].reshape(x.shape)


def component_sum(x: torch.Tensor) -> torch.Tensor:
    """``x.sum(-1)`` as additions in a fixed order (a reduction kernel's order may depend
    on how many rows there are)."""
    total = x[..., 0]
    for k in range(1, x.shape[-1]):
        total = total + x[..., k]
    return total


def squashed_gaussian(
    head: torch.Tensor, noise: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Actions ``tanh(mean + std * noise)`` and their log-probabilities from the actor's
    output ``head`` ``[P, B, 2A]`` (mean, then log-std) and standard normals ``[P, B, A]``;
    ``noise=None``: the deterministic action ``tanh(mean)`` (log-probability ``None``).

    The Gaussian part of the log-probability is ``-noise^2 / 2 - log std - log(2 pi) / 2``
    per component: ``(u - mean) / std`` is ``noise``, and its gradient is the same.
    """
    size = head.shape[-1] // 2
    mean = head[..., :size]
    if noise is None:
        return lanewise(torch.tanh, mean), None
    log_std = head[..., size:].clamp(LOG_STD_MIN, LOG_STD_MAX)
    gaussian = mean + lanewise(torch.exp, log_std) * noise
    actions = lanewise(torch.tanh, gaussian)
    log_density = -0.5 * (noise * noise) - log_std - HALF_LOG_TWO_PI
    correction = lanewise(torch.log, 1.0 - actions * actions + SQUASH_EPSILON)
    return actions, component_sum(log_density) - component_sum(correction)


def soft_q_targets(
    next_values: torch.Tensor,
    next_log_probs: torch.Tensor,
    alpha: torch.Tensor,
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """``r + gamma * (1 - terminated) * (min(Q1', Q2') - alpha * log pi(a'|s'))``, ``[P, B]``.

    ``next_values`` ``[P, 2, B]`` (the target critics at ``(s', a')``), ``next_log_probs``
    ``[P, B]``, ``alpha`` ``[P]``.
    """
    soft = torch.minimum(next_values[:, 0], next_values[:, 1]) - alpha[:, None] * next_log_probs
    return rewards + gamma * (1.0 - terminated) * soft


def temperature_loss(
    log_alpha: torch.Tensor, log_probs: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """SB3's ``-(log_alpha * (log pi + target_entropy)).mean()`` per member, ``[P]``: its
    gradient lowers alpha while the policy's entropy ``-log pi`` is above the target."""
    return -(log_alpha[:, None] * (log_probs.detach() + target_entropy)).mean(dim=1)


def state_part(state: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """The arrays of ``state`` named ``{prefix}.*``, without the prefix: one network of a
    member's state (:meth:`PopulationSAC.member_state`), as its StackedMLP names them."""
    start = f"{prefix}."
    return {k.removeprefix(start): v for k, v in state.items() if k.startswith(start)}


# -- randomness -----------------------------------------------------------------------
class MemberDraws:
    """Draws from each member's own stream (``member_rng(seed, stream)``), in stream order.

    ``draw(count)`` gives ``[P, count]`` float32 values; they are pre-drawn in
    chunks, and NumPy fills arrays in order, so a member's values are the same
    whatever the chunks, the counts asked for and the other members.
    """

    def __init__(self, seeds: list[int], stream: str, kind: str = "normal") -> None:
        self.rngs = [member_rng(seed, stream) for seed in seeds]
        self.kind = kind
        self.buffer = np.empty((len(seeds), 0), dtype=np.float32)
        self.position = 0

    def _fresh(self, rng: np.random.Generator, count: int) -> np.ndarray:
        if self.kind == "normal":
            return rng.standard_normal(count, dtype=np.float32)
        return rng.random(count, dtype=np.float32) * 2.0 - 1.0  # uniform in [-1, 1)

    def draw(self, count: int) -> torch.Tensor:
        if self.position + count > self.buffer.shape[1]:
            more = max(_NOISE_CHUNK, count)
            fresh = np.stack([self._fresh(rng, more) for rng in self.rngs])
            self.buffer = np.concatenate([self.buffer[:, self.position :], fresh], axis=1)
            self.position = 0
        out = self.buffer[:, self.position : self.position + count]
        self.position += count
        return torch.from_numpy(np.ascontiguousarray(out))


def _flat_copy(params: list[torch.Tensor]) -> torch.Tensor:
    """Make ``params`` views of one flat buffer laid out (and padded) as :class:`FlatAdam`'s."""
    used = sum(p.numel() for p in params)
    flat = torch.zeros(-(-used // FlatAdam._PAD) * FlatAdam._PAD)
    offset = 0
    for p in params:
        n = p.numel()
        flat[offset : offset + n].copy_(p.detach().reshape(-1))
        p.data = flat[offset : offset + n].view_as(p)
        offset += n
    return flat


# -- the learner ---------------------------------------------------------------------
class PopulationSAC:
    """Actor, twin critics, their targets and temperatures of ``len(seeds)`` SAC members.

    ``obs_size`` inputs, ``action_size`` outputs in ``[-1, 1]``. Member ``i`` is
    built from ``seeds[i]`` alone; its exploration noise comes from its
    ``"sac-explore"`` stream and its update noise from ``"sac-update"``.
    """

    def __init__(
        self, obs_size: int, action_size: int, seeds: list[int], config: SACConfig
    ) -> None:
        self.config, self.members, self.seeds = config, len(seeds), list(seeds)
        self.obs_size, self.action_size = obs_size, action_size
        self.target_entropy = config.entropy_target(action_size)
        hidden = list(config.hidden)
        actor_seeds = [member_seed(seed, "sac-actor") for seed in seeds]
        critic_seeds = [member_seed(seed, f"sac-{q}") for seed in seeds for q in ("q1", "q2")]
        self.actor = StackedMLP([obs_size, *hidden, 2 * action_size], actor_seeds)
        critic_sizes = [obs_size + action_size, *hidden, 1]
        self.critic = StackedMLP(critic_sizes, critic_seeds)
        self.critic_target = StackedMLP(critic_sizes, critic_seeds)
        for p in self.critic_target.parameters():
            p.requires_grad_(False)
        start = math.log(config.initial_alpha)
        self.log_alpha = torch.nn.Parameter(torch.full((self.members,), start))
        lr = config.learning_rate
        self.actor_params = list(self.actor.parameters())
        self.actor_optimizer = FlatAdam(self.actor_params, lr=lr)
        self.critic_optimizer = FlatAdam(list(self.critic.parameters()), lr=lr)
        self.alpha_optimizer = FlatAdam([self.log_alpha], lr=lr)
        self.target_values = _flat_copy(list(self.critic_target.parameters()))
        self.target_values.copy_(self.critic_optimizer.values)
        self.exploration = MemberDraws(seeds, "sac-explore")
        self.update_noise = MemberDraws(seeds, "sac-update")

    def _trained(self) -> list[torch.Tensor]:
        optimizers = (self.actor_optimizer, self.critic_optimizer, self.alpha_optimizer)
        return [*(t for o in optimizers for t in o.trained()), self.target_values]

    def __getstate__(self) -> dict[str, Any]:
        """How it was built, what training changed (weights, targets, Adam's states) and its
        noise streams; unpickling builds it again and copies them in (as
        :class:`~iasa.learning.ddqn.PopulationLearner`)."""
        built = (self.obs_size, self.action_size, self.seeds, self.config)
        trained = trained_copies(self._trained())
        return {"built": built, "trained": trained, "noise": (self.exploration, self.update_noise)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(*state["built"])
        restore_trained(self._trained(), state["trained"])
        self.exploration, self.update_noise = state["noise"]

    @property
    def online(self) -> PopulationSAC:
        """Itself: the checkpoint rules (:mod:`iasa.learning.callbacks`) keep
        ``learner.online.member_state(i)``, a Double DQN learner's online network; a SAC
        member's kept state is all of :meth:`member_state`."""
        return self

    @property
    def alpha(self) -> torch.Tensor:
        """Each member's entropy temperature ``exp(log_alpha)``, ``[P]``."""
        return lanewise(torch.exp, self.log_alpha.detach())

    def act(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Actions ``[P, B, A]`` in ``[-1, 1]`` for observations ``[P, B, obs]``.

        Stochastic unless ``deterministic`` (``tanh`` of the mean); the standard
        normals are ``noise`` ``[P, B, A]`` if given, else the next of each
        member's exploration stream.
        """
        return self.act_and_gate(obs, deterministic, noise)[0]

    def act_and_gate(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`act`'s actions, and whether each deterministic action's gate (the last
        component, ``tanh`` of its mean: open where the mean is > 0) would be open, ``[P, B]``:
        what the deployed copilot would do (the adaptive method's greedy interventions)."""
        members, size = obs.shape[:2]
        with torch.no_grad():
            head = self.actor.forward(obs)
            gate_open = head[..., self.action_size - 1] > 0.0
            if deterministic:
                return squashed_gaussian(head, None)[0], gate_open
            if noise is None:
                noise = self.exploration.draw(size * self.action_size)
                noise = noise.view(members, size, self.action_size)
            return squashed_gaussian(head, noise)[0], gate_open

    def twin_values(
        self, critic: StackedMLP, obs: torch.Tensor, actions: torch.Tensor
    ) -> torch.Tensor:
        """Both critics' values ``[P, 2, B]`` of ``actions`` ``[P, B, A]`` in ``obs``."""
        members, size = obs.shape[:2]
        x = torch.cat([obs, actions], dim=2)
        x = x.unsqueeze(1).expand(members, 2, *x.shape[1:]).reshape(2 * members, size, -1)
        return critic.forward(x).view(members, 2, size)

    def critic_targets(
        self, batch: Batch, penalty: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        """Soft Bellman targets ``[P, B]`` (:func:`soft_q_targets`): next actions sampled with
        ``noise`` ``[P, B, A]``, valued by the target critics; the reward
        ``raw - penalty * charged`` with ``penalty`` ``[P]``, ``[P, 1]`` or ``[P, B]``."""
        with torch.no_grad():
            next_actions, next_log_probs = squashed_gaussian(self.actor(batch.next_obs), noise)
            next_values = self.twin_values(self.critic_target, batch.next_obs, next_actions)
            penalty = penalty[:, None] if penalty.dim() == 1 else penalty
            rewards = learning_rewards(batch.raw_rewards, batch.charged, penalty)
            return soft_q_targets(
                next_values,
                next_log_probs,
                self.alpha,
                rewards,
                batch.terminated,
                self.config.gamma,
            )

    def update(self, batch: Batch, penalty: torch.Tensor) -> dict[str, torch.Tensor]:
        """One gradient step of every member, in SB3's order: temperature, critics, actor,
        then the targets' polyak step. Returns per-member ``[P]`` ``critic_loss``,
        ``actor_loss``, ``alpha_loss`` and the ``alpha`` the step used."""
        members, size = batch.obs.shape[:2]
        noise = self.update_noise.draw(2 * size * self.action_size)
        noise = noise.view(members, 2, size, self.action_size)
        with denormals_flushed():
            actions_pi, log_probs = squashed_gaussian(self.actor(batch.obs), noise[:, 0])
            alpha = self.alpha  # before its own step, as SB3 (used by critics and actor)
            alpha_loss = temperature_loss(self.log_alpha, log_probs, self.target_entropy)
            self._step(self.alpha_optimizer, alpha_loss, [self.log_alpha])

            targets = self.critic_targets(batch, penalty, noise[:, 1])
            values = self.twin_values(self.critic, batch.obs, batch.actions)
            errors = values - targets[:, None]
            critic_loss = 0.5 * component_sum((errors * errors).mean(dim=2))  # 0.5 (mse1 + mse2)
            self._step(self.critic_optimizer, critic_loss, self.critic_optimizer.params)

            values_pi = self.twin_values(self.critic, batch.obs, actions_pi)
            min_pi = torch.minimum(values_pi[:, 0], values_pi[:, 1])
            actor_loss = (alpha[:, None] * log_probs - min_pi).mean(dim=1)
            self._step(self.actor_optimizer, actor_loss, self.actor_params)
            self._polyak()
        return {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "alpha_loss": alpha_loss.detach(),
            "alpha": alpha,
        }

    @staticmethod
    def _step(optimizer: FlatAdam, losses: torch.Tensor, params: list[torch.Tensor]) -> None:
        """Gradients of the members' summed losses (each member's own: d sum / d loss_i = 1)
        into ``params`` only, and one Adam step."""
        optimizer.zero_grad()
        losses.sum().backward(inputs=params)
        optimizer.step()

    def _polyak(self) -> None:
        """``target <- (1 - tau) target + tau online``, as SB3's ``polyak_update``."""
        tau = self.config.tau
        with torch.no_grad():
            self.target_values.mul_(1.0 - tau)
            self.target_values.add_(self.critic_optimizer.values * tau)

    def non_finite(self, losses: dict[str, torch.Tensor]) -> tuple[str, int] | None:
        """``(what, member)`` of the first NaN or infinity in an update's losses, or ``None``."""
        for what, values in losses.items():
            member = first_non_finite(values)
            if member is not None:
                return what, member
        return None

    def non_finite_weights(self) -> tuple[str, int] | None:
        """``("weights", member)`` of the first member with a non-finite weight, or ``None``."""
        buffers = (
            self.actor_optimizer.values,
            self.critic_optimizer.values,
            self.log_alpha.detach(),
        )
        if all(math.isfinite(float(b.sum())) for b in buffers):
            return None
        for member in range(self.members):
            state = self.member_state(member)
            if not all(np.isfinite(value).all() for value in state.values()):
                return "weights", member
        return None

    # -- saving -----------------------------------------------------------------------
    def member_state(self, index: int) -> dict[str, np.ndarray]:
        """Member ``index``'s weights as named arrays: ``actor.*``, ``q1.*``, ``q2.*``, their
        targets ``q1_target.*``, ``q2_target.*`` (as :meth:`StackedMLP.member_state`), and
        ``log_alpha``. Adam's moments are not included."""
        state = {f"actor.{k}": v for k, v in self.actor.member_state(index).items()}
        for twin, name in enumerate(("q1", "q2")):
            row = 2 * index + twin
            for prefix, critic in ((name, self.critic), (f"{name}_target", self.critic_target)):
                state.update({f"{prefix}.{k}": v for k, v in critic.member_state(row).items()})
        state["log_alpha"] = self.log_alpha.detach()[index : index + 1].numpy().copy()
        return state

    def load_member_state(self, index: int, state: dict[str, np.ndarray]) -> None:
        """Overwrite member ``index`` with arrays from :meth:`member_state`."""
        self.actor.load_member_state(index, state_part(state, "actor"))
        for twin, name in enumerate(("q1", "q2")):
            self.critic.load_member_state(2 * index + twin, state_part(state, name))
            target = state_part(state, f"{name}_target")
            self.critic_target.load_member_state(2 * index + twin, target)
        with torch.no_grad():
            self.log_alpha[index] = float(np.asarray(state["log_alpha"]).reshape(-1)[0])
