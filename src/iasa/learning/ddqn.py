"""Double DQN over a population: targets, loss, per-member clipping, and the learner.

The learner also says which member, if any, has a NaN or infinity in its loss,
gradient or weights (:meth:`PopulationLearner.non_finite`), so training can
stop before non-finite weights are kept.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from iasa.interventions import penalised_reward
from iasa.learning.config import DDQNConfig
from iasa.learning.network import StackedMLP
from iasa.learning.replay import Batch


def double_dqn_targets(
    online: StackedMLP,
    target: StackedMLP,
    batch: Batch,
    penalty: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """``r + gamma * (1 - terminated) * Q_target(s', argmax_a Q_online(s', a))``, ``[P, B]``.

    ``r`` is :func:`~iasa.interventions.penalised_reward` (the rule the
    environment pays by) with ``penalty`` ``[P]`` the lambda in force now
    (learning time), not when the transition was collected, or ``[P, B]`` (or
    ``[P, 1]``), one per transition (a conditioned copilot).
    """
    with torch.no_grad():
        next_actions = online(batch.next_obs).argmax(dim=2, keepdim=True)
        next_values = target(batch.next_obs).gather(2, next_actions).squeeze(2)
        penalty = penalty[:, None] if penalty.dim() == 1 else penalty
        rewards = learning_rewards(batch.raw_rewards, batch.charged, penalty)
        return rewards + gamma * (1.0 - batch.terminated) * next_values


def learning_rewards(
    raw_rewards: torch.Tensor, charged: torch.Tensor, penalty: torch.Tensor
) -> torch.Tensor:
    """:func:`~iasa.interventions.penalised_reward` of sampled transitions, as float32 tensors.

    It computes in float64; rounding that to float32 gives the float32 difference
    exactly (a double holds more than twice a float's digits), so learning is
    bit-identical to subtracting in float32.
    """
    rewards = penalised_reward(raw_rewards.numpy(), charged.numpy(), penalty.numpy())
    return torch.from_numpy(np.asarray(rewards, dtype=np.float32))


def clip_grad_norm_per_member(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scale each member's gradient (slice 0 of every parameter) to norm <= ``max_norm``."""
    squares = sum(p.grad.pow(2).flatten(1).sum(1) for p in params)
    norms = squares.sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for p in params:
        p.grad.mul_(scale.view(-1, *([1] * (p.grad.dim() - 1))))
    return norms


def first_non_finite(values: torch.Tensor) -> int | None:
    """The first member (row of ``values``, ``[P, ...]``) holding a NaN or infinity, or ``None``.

    One sum when all are finite (a NaN or infinity makes the sum one too); the
    member is searched for only when the sum is not.
    """
    if math.isfinite(float(values.sum())):
        return None
    bad = ~torch.isfinite(values).reshape(len(values), -1).all(dim=1)
    return int(bad.nonzero()[0, 0]) if bool(bad.any()) else None  # else: the sum overflowed


class FlatAdam:
    """PyTorch's fused Adam over parameters that are views of one flat, padded buffer.

    Adam is elementwise, so one optimizer over stacked weights equals one per
    member. The fused kernel makes one pass over memory instead of seven
    (3-4x faster here once the buffers have left the cache), but its vector
    body and scalar tail may round differently; the buffer is padded to a
    multiple of ``_PAD`` so no element falls in the tail, and every element is
    updated by the same instructions whatever the population's size. A
    member's weights therefore come out bit-identical alone or in a
    population (tested).
    """

    _PAD = 64  # elements; a multiple of every CPU vector width

    def __init__(
        self,
        params: list[torch.nn.Parameter],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        used = sum(p.numel() for p in params)
        total = -(-used // self._PAD) * self._PAD
        self.flat = torch.nn.Parameter(torch.zeros(total))
        self.flat.grad = torch.zeros(total)
        self.values, self.grads = self.flat.data, self.flat.grad
        offset = 0
        for p in params:
            n = p.numel()
            self.values[offset : offset + n].copy_(p.detach().reshape(-1))
            p.data = self.values[offset : offset + n].view_as(p)
            p.grad = self.grads[offset : offset + n].view_as(p)
            offset += n
        self.params = params
        self.adam = torch.optim.Adam([self.flat], lr=lr, betas=betas, eps=eps, fused=True)

    def zero_grad(self) -> None:
        self.grads.zero_()

    def step(self) -> None:
        for p in self.params:  # autograd must have accumulated into the flat buffer
            assert p.grad is not None and p.grad.data_ptr() >= self.grads.data_ptr()
        self.adam.step()


class PopulationLearner:
    """Online and target networks of ``P`` members with one Adam over the stacked weights."""

    def __init__(self, sizes: list[int], seeds: list[int], config: DDQNConfig) -> None:
        self.config = config
        self.online = StackedMLP(sizes, seeds)
        self.target = StackedMLP(sizes, seeds)
        self.target.load_state_dict(self.online.state_dict())
        self.params = list(self.online.parameters())
        self.optimizer = FlatAdam(self.params, lr=config.learning_rate)
        self.grad_norms = torch.zeros(len(seeds))  # each member's, before the last clip

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """Greedy-network Q-values for ``[P, B, obs]`` observations."""
        with torch.no_grad():
            return self.online(obs)

    def update(self, batch: Batch, penalty: torch.Tensor) -> torch.Tensor:
        """One gradient step for every member; returns each member's TD loss ``[P]``."""
        targets = double_dqn_targets(self.online, self.target, batch, penalty, self.config.gamma)
        q = self.online(batch.obs).gather(2, batch.actions.unsqueeze(2)).squeeze(2)
        losses = torch.nn.functional.huber_loss(q, targets, reduction="none").mean(dim=1)
        self.optimizer.zero_grad()
        losses.sum().backward()
        self.grad_norms = clip_grad_norm_per_member(self.params, self.config.max_grad_norm)
        self.optimizer.step()
        return losses.detach()

    def non_finite(self, losses: torch.Tensor) -> tuple[str, int] | None:
        """``(what, member)`` of the first NaN or infinity in the last update's ``losses``
        ``[P]`` (``"loss"``) or gradient norms (``"gradient"``), or ``None``."""
        for what, values in (("loss", losses), ("gradient", self.grad_norms)):
            member = first_non_finite(values)
            if member is not None:
                return what, member
        return None

    def non_finite_weights(self) -> tuple[str, int] | None:
        """``("weights", member)`` of the first member whose online weights are not all
        finite, or ``None``; one sum over the flat buffer when all are."""
        if math.isfinite(float(self.optimizer.values.sum())):
            return None
        finite = torch.stack([torch.isfinite(p).flatten(1).all(dim=1) for p in self.params])
        bad = ~finite.all(dim=0)
        return ("weights", int(bad.nonzero()[0, 0])) if bool(bad.any()) else None

    def sync_target(self) -> None:
        """Copy the online weights into the target network."""
        self.target.load_state_dict(self.online.state_dict())
