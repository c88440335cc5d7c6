"""Greedy action choice from Q-values: one place for training, evaluation and play."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from iasa.interventions import tolerance_action
from iasa.learning.network import BufferedForward, StackedMLP, without_grad

if TYPE_CHECKING:
    from iasa.learning.config import RunConfig
    from iasa.models import Model


def greedy_actions(
    q_values: np.ndarray, pilot_actions: np.ndarray, alpha: np.ndarray | None = None
) -> np.ndarray:
    """Best actions of ``[N, 6]`` Q-values; with ``alpha`` (tolerance method) the cascade's,
    in the rows whose alpha is not NaN (a population of several methods)."""
    if alpha is None:
        return q_values.argmax(axis=1)
    tolerance = ~np.isnan(alpha)
    if tolerance.all():
        return tolerance_action(q_values, pilot_actions, alpha)
    actions = q_values.argmax(axis=1)
    actions[tolerance] = tolerance_action(
        q_values[tolerance], np.asarray(pilot_actions)[tolerance], alpha[tolerance]
    )
    return actions


def tolerance_alphas(runs: Sequence[RunConfig]) -> np.ndarray | None:
    """Each run's alpha where the method is tolerance (its cascade needs it; NaN for the
    other runs), or ``None`` when no run is a tolerance copilot."""
    if not any(run.method == "tolerance" for run in runs):
        return None
    return np.array(
        [run.intervention.alpha if run.method == "tolerance" else np.nan for run in runs]
    )


class PopulationPolicy:
    """The greedy copilot policy of every member of a population.

    The batch it acts on holds ``envs_per_member`` consecutive environments per
    member (member ``i`` owns rows ``i*k .. i*k + k - 1``).
    """

    def __init__(
        self, network: StackedMLP, envs_per_member: int = 1, alpha: np.ndarray | None = None
    ) -> None:
        self.network = network
        self.envs_per_member = envs_per_member
        self.alpha = None if alpha is None else np.repeat(np.asarray(alpha), envs_per_member)

    @classmethod
    def of_runs(
        cls, network: StackedMLP, runs: Sequence[RunConfig], envs_per_member: int = 1
    ) -> PopulationPolicy:
        """The policy of ``network``'s members, trained as ``runs`` (one method)."""
        return cls(network, envs_per_member, tolerance_alphas(runs))

    @classmethod
    def from_models(cls, models: Sequence[Model], envs_per_member: int = 1) -> PopulationPolicy:
        """The policy of saved copilots of one method, one member each, in order."""
        heads = {model.run.value_heads for model in models}
        if len(heads) > 1:
            raise ValueError("copilots with one and two value heads cannot share a policy")
        network = StackedMLP.from_states([model.state for model in models], heads == {2})
        return cls.of_runs(network, [model.run for model in models], envs_per_member)

    def q_values(self, observations: np.ndarray) -> np.ndarray:
        """``[P * k, 6]`` Q-values, each row from its own member's network."""
        members = self.network.members
        obs = torch.from_numpy(np.ascontiguousarray(observations, dtype=np.float32))
        with without_grad():
            q = self.network(obs.view(members, self.envs_per_member, -1))
        return q.reshape(members * self.envs_per_member, -1).numpy()

    def __call__(self, observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        return greedy_actions(self.q_values(observations), pilot_actions, self.alpha)


class NetworkPolicy:
    """A single Q-network as a batched policy (observations -> greedy actions).

    This is how a trained optimal pilot acts: one batched product per layer for
    the whole batch. A row's actions do not depend on how many rows share the
    batch, nor on its place in it (see :meth:`q_values`).
    """

    def __init__(self, state: dict[str, np.ndarray]) -> None:
        self.network = StackedMLP.from_states([state])
        self._capacity = 0
        self._repeated: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._alone: BufferedForward | None = None  # the forward of one row

    def __getstate__(self) -> dict[str, Any]:
        """Without the one-row forward's buffers (views of the weights: made again)."""
        return {**self.__dict__, "_alone": None}

    def q_values(self, observations: np.ndarray) -> torch.Tensor:
        """``[N, actions]`` Q-values of ``[N, obs]`` observations, each row as if alone.

        Each row is its own one-row product (a batch of ``N`` products over copies
        of the weights): MKL rounds a row of a many-row product by its place in it
        (seen on an AMD EPYC), and ATen computes small products with its own loop,
        so a row computed among others would not be the row computed alone.
        """
        obs = torch.from_numpy(np.ascontiguousarray(observations, dtype=np.float32))
        rows = len(obs)
        with without_grad():
            if rows == 1:  # a pilot of one environment: into buffers made once, copied out
                if self._alone is None:
                    self._alone = BufferedForward(self.network, 1, 1)
                return self._alone(obs[None])[-1][0].clone()
            if rows > self._capacity:
                self._capacity = max(rows, 2 * self._capacity)
                self._repeated = [
                    (
                        w.expand(self._capacity, -1, -1).contiguous(),
                        b.expand(self._capacity, -1, -1).contiguous(),
                    )
                    for w, b in self.network.layers
                ]
            layers = [(w[:rows], b[:rows]) for w, b in self._repeated]
            return self.network.forward_layers(obs[:, None], layers)[:, 0]

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return self.q_values(observations).argmax(dim=1).numpy()


#: ATen's bmm takes its naive loop below this many (rows x inner x outer) multiply-adds
SMALL_PRODUCT = 400
