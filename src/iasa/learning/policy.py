"""Greedy action choice from Q-values: one place for training, evaluation and play."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from iasa.interventions import tolerance_action
from iasa.learning.network import StackedMLP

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
        network = StackedMLP.from_states([model.state for model in models])
        return cls.of_runs(network, [model.run for model in models], envs_per_member)

    def q_values(self, observations: np.ndarray) -> np.ndarray:
        """``[P * k, 6]`` Q-values, each row from its own member's network."""
        members = self.network.members
        obs = torch.from_numpy(np.ascontiguousarray(observations, dtype=np.float32))
        with torch.no_grad():
            q = self.network(obs.view(members, self.envs_per_member, -1))
        return q.reshape(members * self.envs_per_member, -1).numpy()

    def __call__(self, observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        return greedy_actions(self.q_values(observations), pilot_actions, self.alpha)


class NetworkPolicy:
    """A single Q-network as a batched policy (observations -> greedy actions).

    This is how a trained optimal pilot acts: one forward pass for the whole batch.
    A row's actions do not depend on how many rows share the batch: ATen
    computes a matrix product smaller than :data:`SMALL_PRODUCT` multiply-adds
    with its own loop instead of BLAS, which rounds differently, so a batch
    with too few rows (one environment, or one finished episode) is padded up
    to :attr:`min_rows` and always takes the BLAS path.
    """

    def __init__(self, state: dict[str, np.ndarray]) -> None:
        self.network = StackedMLP.from_states([state])
        sizes = self.network.sizes
        smallest = min(a * b for a, b in itertools.pairwise(sizes))
        self.min_rows = math.ceil(SMALL_PRODUCT / smallest)

    def q_values(self, observations: np.ndarray) -> torch.Tensor:
        """``[N, actions]`` Q-values of ``[N, obs]`` observations, each row as in any batch."""
        obs = np.ascontiguousarray(observations, dtype=np.float32)
        rows = len(obs)
        if rows < self.min_rows:
            obs = np.concatenate([obs, np.zeros((self.min_rows - rows, obs.shape[1]), obs.dtype)])
        with torch.no_grad():
            return self.network.forward(torch.from_numpy(obs).unsqueeze(0))[0, :rows]

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return self.q_values(observations).argmax(dim=1).numpy()


#: ATen's bmm takes its naive loop below this many (rows x inner x outer) multiply-adds
SMALL_PRODUCT = 400
