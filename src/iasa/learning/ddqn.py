"""Double DQN over a population: targets, loss, per-member clipping, and the learner.

The learner also says which member, if any, has a NaN or infinity in its loss,
gradient or weights (:meth:`PopulationLearner.non_finite`), so training can
stop before non-finite weights are kept.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from iasa.learning.config import DDQNConfig
from iasa.learning.network import BufferedForward, StackedMLP, combined_values, without_grad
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

    That function computes in float64; rounding its result to float32 gives the
    float32 difference exactly (a double holds more than twice a float's digits, and
    ``penalty * charged`` is exact, ``charged`` being 0 or 1), so float32 operands are
    subtracted in float32 here, by NumPy (cheaper than ATen for a population of one);
    a float64 ``penalty`` is subtracted in float64 and rounded, as that function does.
    """
    rewards = raw_rewards.numpy() - penalty.numpy() * charged.numpy()
    return torch.from_numpy(rewards.astype(np.float32, copy=False))


def clip_grad_norm_per_member(
    params: list[torch.Tensor], max_norm: float, squares: list[torch.Tensor] | None = None
) -> torch.Tensor:
    """Scale each member's gradient (slice 0 of every parameter) to norm <= ``max_norm``.

    ``squares``, if given, holds every parameter's gradient squared, as ``[P, n]``
    views (:class:`_UpdateBuffers` keeps them over one buffer, to skip the slicing).
    The operations are PyTorch's ``sum`` of each parameter's squares and ``sqrt`` of
    their total, and ``+``, ``+ 1e-6``, ``max_norm / x`` (which is ``x.reciprocal() *
    max_norm``) and ``min(x, 1)`` over the ``[P]`` per-member numbers, which NumPy
    computes: its float32 ``+``, ``/``, ``*`` and ``min`` round as PyTorch's do (IEEE), so
    the bits are the same, for a fifth of the cost of as many tensor operations
    (PyTorch's ``sqrt`` is SLEEF's, within half an ulp, not NumPy's: it stays).
    """
    if squares is None:
        squares = [p.grad.pow(2).flatten(1) for p in params]
    total = squares[0].sum(1).numpy()
    for square in squares[1:]:
        total += square.sum(1).numpy()
    norms = torch.from_numpy(total).sqrt_().numpy()  # ATen's sqrt (SLEEF's, within 0.5 ulp)
    scale = np.minimum(np.reciprocal(norms + np.float32(1e-6)) * np.float32(max_norm), 1.0)
    if scale.min() < 1.0:  # scaling by exactly 1 changes nothing: skip it
        factors = torch.from_numpy(scale)
        for p in params:
            p.grad.mul_(factors.view(-1, *([1] * (p.grad.dim() - 1))))
    return torch.from_numpy(norms)


def trained_copies(tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    """Copies of ``tensors`` to pickle (a view of a flat buffer would pickle all of it)."""
    return [tensor.detach().clone() for tensor in tensors]


def restore_trained(tensors: list[torch.Tensor], saved: list[torch.Tensor]) -> None:
    """Copy :func:`trained_copies` back into a freshly built learner's tensors."""
    with torch.no_grad():
        for tensor, value in zip(tensors, saved, strict=True):
            tensor.copy_(value)


def first_non_finite(values: torch.Tensor) -> int | None:
    """The first member (row of ``values``, ``[P, ...]``) holding a NaN or infinity, or ``None``.

    One sum when all are finite (a NaN or infinity makes the sum one too); the
    member is searched for only when the sum is not.
    """
    if math.isfinite(float(values.sum())):
        return None
    bad = ~torch.isfinite(values).reshape(len(values), -1).all(dim=1)
    return int(bad.nonzero()[0, 0]) if bool(bad.any()) else None  # else: the sum overflowed


class denormals_flushed:  # noqa: N801 (used like a function: ``with denormals_flushed():``)
    """Treat subnormal floats as zero (FTZ/DAZ) inside the block, on this thread.

    Adam's first moment of a weight whose gradient stays zero (a dead unit, an
    input that is always 0) decays by ``beta1`` per step into the subnormal
    range, where every operation costs about 50x a normal one: at 64 copilots
    an eighth of the moments were subnormal and Adam took 2.2 ms instead of
    0.33. Such a moment moves its weight by about 1e-40, which rounds away, so
    the weights come out the same (tested against runs without it). Only the
    update runs flushed; the physics and the pilots never do (the flag is per
    thread and PyTorch has no getter, so it is switched back off after).

    A class rather than ``contextlib.contextmanager``: it is entered once per
    update, and a generator-based manager costs several microseconds each time.
    """

    def __enter__(self) -> None:
        torch.set_flush_denormal(True)

    def __exit__(self, *exc: object) -> None:
        torch.set_flush_denormal(False)


class FlatAdam:
    """PyTorch's fused Adam kernel over parameters that are views of one flat, padded buffer.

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
        self.lr, self.betas, self.eps = lr, betas, eps
        self.exp_avg = torch.zeros(total)
        self.exp_avg_sq = torch.zeros(total)
        self.steps = torch.tensor(0.0)  # float32, as torch.optim.Adam keeps it

    def zero_grad(self) -> None:
        self.grads.zero_()

    def trained(self) -> list[torch.Tensor]:
        """What its steps change: the (flat) parameters, both moments and the step count."""
        return [self.values, self.exp_avg, self.exp_avg_sq, self.steps]

    def step(self) -> None:
        """What ``torch.optim.Adam(fused=True).step()`` does, without its per-call overhead."""
        for p in self.params:  # gradients must have gone into the flat buffer
            assert p.grad is not None and p.grad.data_ptr() >= self.grads.data_ptr()
        self.steps.add_(1)
        torch._fused_adam_(
            [self.values],
            [self.grads],
            [self.exp_avg],
            [self.exp_avg_sq],
            [],
            [self.steps],
            amsgrad=False,
            lr=self.lr,
            beta1=self.betas[0],
            beta2=self.betas[1],
            weight_decay=0.0,
            eps=self.eps,
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )


class PopulationLearner:
    """Online and target networks of ``P`` members with one Adam over the stacked weights.

    :meth:`update` does by hand, into buffers allocated once, exactly the
    operations autograd would (the same products on the same operands, so the
    same bits: tested against an autograd reference in ``tests/test_ddqn.py``): the
    online network's forward over ``s`` and over ``s'`` (separately: one product over
    both gave other bits on an AMD EPYC, and cost no less), the target network's
    over ``s'``, and the backward pass of the loss through the online network's
    ``s`` rows. Autograd's graph, its temporaries and its per-op overhead were
    most of an update's cost for a small population.

    ``decomposed`` (a conditioned copilot's two value heads, :class:`StackedMLP`):
    the task's head learns ``raw + gamma * Q_task'(s', a*)`` and the interventions'
    head ``charged + gamma * Q_charged'(s', a*)``, with one next action
    ``a* = argmax_a Q_task(s', a) - lambda * Q_charged(s', a)`` at each
    transition's lambda (the Double DQN target of each part of the reward; their
    combination is the target of ``raw - lambda * charged``). The loss is the sum
    of the two heads' Huber losses. Neither head's scale depends on lambda, so
    one network holds every level's values without the largest lambdas' returns
    (thousands below zero at lambda 100) dwarfing the others.
    """

    def __init__(
        self, sizes: list[int], seeds: list[int], config: DDQNConfig, decomposed: bool = False
    ) -> None:
        self.config, self.seeds = config, list(seeds)
        self.decomposed = decomposed
        self.online = StackedMLP(sizes, seeds, decomposed)
        self.target = StackedMLP(sizes, seeds, decomposed)
        self.target.load_state_dict(self.online.state_dict())
        self.params = list(self.online.parameters())
        self.optimizer = FlatAdam(self.params, lr=config.learning_rate)
        self.grad_norms = torch.zeros(len(seeds))  # each member's, before the last clip
        self._buffers: _UpdateBuffers | None = None
        self._acting: BufferedForward | None = None  # the forward that acts, at its last shape

    def _trained(self) -> list[torch.Tensor]:
        return [*self.optimizer.trained(), *self.target.parameters(), self.grad_norms]

    def __getstate__(self) -> dict[str, Any]:
        """How it was built and what training changed (online weights and Adam's state, the
        target): its parameters are views of Adam's flat buffer, which pickle would not
        keep, so unpickling builds it again and copies those in."""
        built = (self.online.sizes, self.seeds, self.config, self.decomposed)
        return {"built": built, "trained": trained_copies(self._trained())}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(*state["built"])
        restore_trained(self._trained(), state["trained"])

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """Greedy-network Q-values for ``[P, B, obs]`` observations (as ``online(obs)``
        computes them), in a buffer that the next call of the same shape overwrites."""
        acting = self._acting
        if acting is None or acting.shape != obs.shape[:2]:
            self._acting = acting = BufferedForward(self.online, *obs.shape[:2])
        with without_grad():
            return self.online.action_values(acting(obs)[-1], obs)

    def update(self, batch: Batch, penalty: torch.Tensor) -> torch.Tensor:
        """One gradient step for every member; returns each member's TD loss ``[P]``."""
        members, size = batch.obs.shape[:2]
        if self._buffers is None or self._buffers.shape != (members, size):
            self._buffers = _UpdateBuffers(self, members, size)
        buffers = self._buffers
        with denormals_flushed(), without_grad():
            # s and s' in separate products: a matrix product's bits may depend on its
            # row count (MKL's kernels for 6 outputs do on some CPUs), so each is computed
            # with autograd's shapes
            hidden = buffers.online(batch.obs)
            next_q = buffers.online_next(batch.next_obs)[-1]
            penalty = penalty[:, None] if penalty.dim() == 1 else penalty
            if self.decomposed:  # each head learns its part of the reward
                next_q = combined_values(next_q, penalty.unsqueeze(2))
            next_actions = _argmax_actions(next_q)
            next_values = buffers.target(batch.next_obs)[-1]
            if self.decomposed:
                rewards = (batch.raw_rewards, batch.charged)
                split = hidden[-1].chunk(2, dim=2), next_values.chunk(2, dim=2), rewards
                heads = zip(*split, strict=True)
            else:
                rewards = learning_rewards(batch.raw_rewards, batch.charged, penalty)
                heads = ((hidden[-1], next_values, rewards),)
            continues = torch.from_numpy(_continues(batch.terminated.numpy(), self.config.gamma))
            actions = batch.actions.unsqueeze(2)
            d_out = buffers.d_output.zero_()
            losses = None
            for part, (outputs, following, reward) in enumerate(heads):
                # reward + gamma * (1 - terminated) * next value, the same products in place
                targets = following.gather(2, next_actions).squeeze(2).mul_(continues)
                targets.add_(reward)
                q = outputs.gather(2, actions).squeeze(2)
                loss = _huber(q, targets, 0, 1.0).mean(dim=1)  # F.huber_loss's kernel
                losses = loss if losses is None else losses.add_(loss)
                # d loss / d q: huber's gradient (delta 1) times the mean's 1/B
                d_q = torch.sub(q, targets).clamp_(-1.0, 1.0).mul_(buffers.inverse_size)
                columns = actions if part == 0 else actions + part * next_q.shape[2]
                d_out.scatter_add_(2, columns, d_q.unsqueeze(2))
            self._backward(batch.obs, d_out)
            grads = self.optimizer.grads
            torch.mul(grads, grads, out=buffers.squares)  # pow(2) is x * x
            max_norm = self.config.max_grad_norm
            self.grad_norms = clip_grad_norm_per_member(self.params, max_norm, buffers.blocks)
            self.optimizer.step()
        return losses

    def _backward(self, obs: torch.Tensor, d_out: torch.Tensor) -> None:
        """Gradients of the ``s`` rows into the parameters' (flat) grad buffers, as autograd
        computes them for ``baddbmm`` and ``relu``: ``x^T d``, ``d.sum(1)``, ``d W^T``; for
        a narrow output layer, computed transposed (:func:`~iasa.learning.network.affine`),
        the same products of the transposed operands: ``(d^T x)^T``, ``d^T.sum(2)``,
        ``(W d^T)^T``. Every operand but ``obs`` is a buffer of :class:`_UpdateBuffers`
        (or a parameter), whose transposed views are made once (:class:`_BackwardLayer`)."""
        for layer in self._buffers.backward:
            d_out = layer(obs, d_out)

    def non_finite(self, losses: torch.Tensor) -> tuple[str, int] | None:
        """``(what, member)`` of the first NaN or infinity in the last update's ``losses``
        ``[P]`` (``"loss"``) or gradient norms (``"gradient"``), or ``None``."""
        grad_total = float(self.grad_norms.numpy().sum())  # the norms are NumPy's (the clip)
        if math.isfinite(float(losses.sum())) and math.isfinite(grad_total):  # all finite
            return None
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


def _argmax_actions(q: torch.Tensor) -> torch.Tensor:
    """``q.argmax(dim=2, keepdim=True)`` for ``[P, B, actions]`` Q-values, over the
    memory's own order when ``q`` is a transposed view: there ATen's ``max`` (the same
    first index of the largest value) took 29 us where ``argmax`` took 275 (32 members)."""
    if q.stride(2) == 1:
        return q.argmax(dim=2, keepdim=True)
    return q.transpose(1, 2).max(dim=1).indices.unsqueeze(2)


def _continues(terminated: np.ndarray, gamma: float) -> np.ndarray:
    """``gamma * (1 - terminated)`` in float32, as ``torch.rsub(t, 1.0).mul_(gamma)`` computes
    it (each step rounded to float32; ``terminated`` is 0 or 1, so it is exact), by NumPy:
    two small tensor operations cost a population of one several times as much."""
    return np.multiply(np.subtract(np.float32(1.0), terminated), np.float32(gamma))


_threshold_backward = torch.ops.aten.threshold_backward.grad_input  # what autograd calls for relu
#: the operator without its Python wrapper's dispatch (2 us of a population of one's 7 per call)
_relu_backward = getattr(_threshold_backward, "_op", _threshold_backward)
_huber = torch._C._nn.huber_loss  # (input, target, reduction 0 = none, delta)


class _BackwardLayer:
    """One layer's step of :meth:`PopulationLearner._backward`, with its operands' views made
    once; called with the gradient of its output, returns that of its input (or ``None``)."""

    def __init__(self, learner: PopulationLearner, buffers: _UpdateBuffers, k: int) -> None:
        network, members, rows = learner.online, *buffers.shape
        weight, bias = network.layers[k]
        self.k, self.weight = k, weight
        self.weight_grad, self.bias_grad = weight.grad, bias.grad
        self.transposed = k == len(network.layers) - 1 and network.transposed_output
        layer_input = buffers.online.outputs[k - 1] if k else None
        self.layer_input = layer_input
        if self.transposed:
            self.products = torch.empty(members, weight.shape[2], weight.shape[1])
            self.products_t = self.products.transpose(1, 2)
            self.bias_grad_t = bias.grad.transpose(1, 2)
        else:
            self.input_t = layer_input.transpose(1, 2) if k else None
            self.weight_t = weight.transpose(1, 2)
        if k:  # the gradient of the input: rows first (relu's gradient is slow strided)
            self.d_in = torch.empty(members, rows, weight.shape[1])
            if self.transposed:
                self.d_in_t = torch.empty(members, weight.shape[1], rows)
                self.d_in_t_t = self.d_in_t.transpose(1, 2)

    def __call__(self, obs: torch.Tensor, d_out: torch.Tensor) -> torch.Tensor | None:
        layer_input = obs if self.k == 0 else self.layer_input
        if self.transposed:
            d_t = d_out.transpose(1, 2)
            torch.bmm(d_t, layer_input, out=self.products)
            self.weight_grad.copy_(self.products_t)
            torch.sum(d_t, dim=2, keepdim=True, out=self.bias_grad_t)
        else:
            input_t = obs.transpose(1, 2) if self.k == 0 else self.input_t
            torch.bmm(input_t, d_out, out=self.weight_grad)
            torch.sum(d_out, dim=1, keepdim=True, out=self.bias_grad)
        if self.k == 0:
            return None
        if self.transposed:
            torch.bmm(self.weight, d_t, out=self.d_in_t)
            self.d_in.copy_(self.d_in_t_t)
        else:
            torch.bmm(d_out, self.weight_t, out=self.d_in)
        return _relu_backward(self.d_in, layer_input, 0.0, grad_input=self.d_in)


class _UpdateBuffers:
    """What one update of ``members`` members on batches of ``size`` writes into, made once."""

    def __init__(self, learner: PopulationLearner, members: int, size: int) -> None:
        self.shape = (members, size)
        self.squares = torch.empty_like(learner.optimizer.grads)
        self.blocks = []  # each parameter's [P, n] view of squares (FlatAdam's layout)
        offset = 0
        for p in learner.params:
            self.blocks.append(self.squares[offset : offset + p.numel()].view(len(p), -1))
            offset += p.numel()
        self.online = BufferedForward(learner.online, members, size)  # over s
        self.online_next = BufferedForward(learner.online, members, size)  # over s'
        self.target = BufferedForward(learner.target, members, size)  # over s'
        self.d_output = torch.empty(members, size, learner.online.sizes[-1])
        layers = range(len(learner.online.layers) - 1, -1, -1)
        self.backward = [_BackwardLayer(learner, self, k) for k in layers]
        self.inverse_size = float(np.float32(1.0) / np.float32(size))
