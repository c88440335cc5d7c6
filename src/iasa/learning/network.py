"""A population of MLP Q-networks with stacked weights: one batched matmul for all members."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from iasa.seeding import member_seed


def layer_sizes(state: dict[str, np.ndarray], prefix: str = "") -> list[int]:
    """Layer sizes (inputs, hidden..., outputs) of the MLP ``{prefix}layers.{k}.*`` in ``state``
    (:meth:`StackedMLP.member_state`'s names)."""
    layers = sum(1 for k in state if k.startswith(f"{prefix}layers.") and k.endswith(".weight"))
    return [int(state[f"{prefix}layers.0.weight"].shape[0])] + [
        int(state[f"{prefix}layers.{k}.weight"].shape[1]) for k in range(layers)
    ]


class without_grad:  # noqa: N801 (used like a function: ``with without_grad():``)
    """``torch.no_grad()`` for the hot paths (an update, a step's forward): the same switch,
    without ``no_grad``'s decorator machinery, which cost a population of one several
    microseconds per use (its ``__new__``, ``__init__``, ``__enter__`` and ``__exit__``)."""

    __slots__ = ("enabled",)

    def __enter__(self) -> None:
        self.enabled = torch.is_grad_enabled()
        torch._C._set_grad_enabled(False)

    def __exit__(self, *exc: object) -> None:
        torch._C._set_grad_enabled(self.enabled)


#: an output layer with fewer outputs than this is computed transposed (see :func:`affine`)
NARROW_OUTPUTS = 16


def affine(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    out: torch.Tensor | None = None,
    transposed: bool = False,
) -> torch.Tensor:
    """``x @ weight + bias`` for ``[P, R, in]`` inputs and a stacked layer (``[P, in, out]``,
    ``[P, 1, out]``); ``out``, if given, is written into (``[P, out, R]`` when ``transposed``).

    ``transposed`` computes ``(weight^T x^T + bias^T)^T`` and returns that
    transposed view: for a narrow output layer (such as the six Q-values) MKL's
    batched kernels for a few output columns ran 4x slower here than for a few
    output rows (six outputs, 64 members of batch 32: 1.37 against 0.34 ms).
    """
    if transposed:
        product = torch.baddbmm(
            bias.transpose(1, 2), weight.transpose(1, 2), x.transpose(1, 2), out=out
        )
        return product.transpose(1, 2)
    return torch.baddbmm(bias, x, weight, out=out)


class BufferedForward:
    """``network``'s layers over ``[members, rows, in]`` inputs, into outputs made once, with
    the transposed views of its operands made once too: the products of
    :meth:`StackedMLP.forward_layers` (:func:`affine`'s, so the same bits), without a
    population of one paying for four views and an allocation per layer at every call.
    The outputs are overwritten by the next call; the network's parameters must keep
    their storage (they are updated in place, as Adam and ``load_state_dict`` do)."""

    def __init__(self, network: StackedMLP, members: int, rows: int) -> None:
        self.shape = (members, rows)
        last = len(network.layers) - 1
        #: per layer: (bias, weight, its input's transposed view or None, out, transposed)
        self.calls: list[tuple] = []
        self.outputs: list[torch.Tensor] = []  # each layer's, as the next layer reads it
        for k, (w, b) in enumerate(network.layers):
            if k == last and network.transposed_output:  # (w^T x^T + b^T)^T
                out = torch.empty(members, w.shape[2], rows)
                previous = self.outputs[-1].transpose(1, 2) if k else None
                self.calls.append((b.transpose(1, 2), w.transpose(1, 2), previous, out, True))
                self.outputs.append(out.transpose(1, 2))
            else:
                out = torch.empty(members, rows, w.shape[2])
                self.calls.append((b, w, None, out, False))
                self.outputs.append(out)

    def __call__(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Every layer's output on ``x`` (the hidden ones after relu); ``x`` is read, not kept."""
        last = len(self.calls) - 1
        for k, (b, w, previous, out, transposed) in enumerate(self.calls):
            if transposed:
                torch.baddbmm(b, w, x.transpose(1, 2) if previous is None else previous, out=out)
            else:
                torch.baddbmm(b, x, w, out=out)
                if k < last:
                    out.relu_()
            x = self.outputs[k]
        return self.outputs


class _RowsFirstGradient(torch.autograd.Function):
    """The identity, whose gradient is made contiguous (rows first) on its way back.

    Placed before an output layer computed transposed (:func:`affine`): that layer's
    gradient with respect to its input arrives transposed, and the ReLU's gradient
    (``threshold_backward``) over a transposed and a rows-first tensor ran several
    times slower than over two rows-first ones (a SAC update of 44 members: 8.4 ms
    per call, a quarter of the update). A copy and a mask change no bit (tested).
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        return x.view_as(x)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        return grad.contiguous()


def penalty_of(x: torch.Tensor) -> torch.Tensor:
    """The lambda a conditioned copilot's inputs ``[..., in]`` hold: their last is
    ``log10 lambda`` (:func:`iasa.copilot_env.penalty_feature`), ``[..., 1]``."""
    return torch.pow(10.0, x[..., -1:])


def combined_values(outputs: torch.Tensor, penalty: torch.Tensor) -> torch.Tensor:
    """A decomposed copilot's action values ``Q_task - lambda * Q_charged`` from its two
    heads (``outputs[..., :n]`` and ``outputs[..., n:]``) and ``penalty`` (broadcastable
    to ``[..., 1]``)."""
    half = outputs.shape[-1] // 2
    return outputs[..., :half] - penalty * outputs[..., half:]


class StackedMLP(torch.nn.Module):
    """``P`` independent ReLU MLPs whose layer ``k`` weights are one ``[P, in, out]`` tensor.

    Member ``i`` is initialised from ``seeds[i]`` alone (PyTorch's ``nn.Linear``
    initialisation: uniform in +-1/sqrt(fan_in)), so a member's weights do not
    depend on the other members.

    ``decomposed``: the outputs are two heads of action values, the task's and the
    interventions' (a conditioned copilot learning them apart, :mod:`iasa.learning.ddqn`),
    and :meth:`forward` returns what the copilot acts on, ``Q_task - lambda * Q_charged``
    with the lambda of each input (its last number).
    """

    def __init__(self, sizes: list[int], seeds: list[int], decomposed: bool = False) -> None:
        super().__init__()
        self.sizes = list(sizes)
        self.decomposed = decomposed
        if decomposed and sizes[-1] % 2:
            raise ValueError(f"a decomposed network needs an even output size, not {sizes[-1]}")
        self.members = len(seeds)
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        per_member = [self._init_member(seed) for seed in seeds]
        for layer in range(len(sizes) - 1):
            self.weights.append(torch.nn.Parameter(torch.stack([m[layer][0] for m in per_member])))
            self.biases.append(torch.nn.Parameter(torch.stack([m[layer][1] for m in per_member])))
        #: whether the output layer is computed transposed (see :func:`affine`)
        self.transposed_output = sizes[-1] < NARROW_OUTPUTS
        # (weight, bias) per layer, as a plain list: indexing a ParameterList costs
        # microseconds, which a population of one pays dozens of times per step
        self.layers = list(zip(self.weights, self.biases, strict=True))

    def _init_member(self, seed: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        generator = torch.Generator().manual_seed(member_seed(seed, "init"))
        layers = []
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            w = (torch.rand(fan_in, fan_out, generator=generator) * 2 - 1) * bound
            b = (torch.rand(1, fan_out, generator=generator) * 2 - 1) * bound
            layers.append((w, b))
        return layers

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``[P, B, in]`` -> Q-values ``[P, B, out]`` (decomposed: ``out / 2``, the
        heads combined at each input's lambda)."""
        return self.action_values(self.forward_layers(x, self.layers), x)

    def action_values(self, outputs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """What the copilot acts on from its output layer's ``outputs`` on inputs ``x``:
        the outputs, or for a decomposed network its heads combined at each input's lambda."""
        return combined_values(outputs, penalty_of(x)) if self.decomposed else outputs

    def forward_layers(
        self, x: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]]
    ) -> torch.Tensor:
        """:meth:`forward` through other ``(weight, bias)`` of this network's shapes (copies of
        its layers stacked otherwise, as :class:`~iasa.learning.policy.NetworkPolicy` does)."""
        *hidden, (weight, bias) = layers
        for w, b in hidden:
            x = torch.relu(affine(x, w, b))
        if self.transposed_output and x.requires_grad:  # learning through autograd (SAC)
            x = _RowsFirstGradient.apply(x)
        return affine(x, weight, bias, transposed=self.transposed_output)

    def member_state(self, index: int) -> dict[str, np.ndarray]:
        """Member ``index``'s weights as named arrays (``layers.{k}.weight/bias``)."""
        state = {}
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            state[f"layers.{k}.weight"] = w[index].detach().numpy().copy()
            state[f"layers.{k}.bias"] = b[index, 0].detach().numpy().copy()
        return state

    def load_member_state(self, index: int, state: dict[str, np.ndarray]) -> None:
        """Overwrite member ``index`` with weights from :meth:`member_state`."""
        with torch.no_grad():
            for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
                w[index] = torch.as_tensor(state[f"layers.{k}.weight"])
                b[index, 0] = torch.as_tensor(state[f"layers.{k}.bias"])

    @classmethod
    def from_states(
        cls, states: list[dict[str, np.ndarray]], decomposed: bool = False
    ) -> StackedMLP:
        """A population holding the given members' weights."""
        net = cls(layer_sizes(states[0]), [0] * len(states), decomposed)
        for index, state in enumerate(states):
            net.load_member_state(index, state)
        return net
