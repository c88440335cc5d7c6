"""Saved copilots as policies: the deterministic SAC actor, and the policy for an environment.

A continuous (SAC) copilot is deployed as SAC is evaluated: deterministically,
``tanh`` of its actor's mean (:func:`~iasa.learning.sac.squashed_gaussian` without
noise), giving ``[main, lateral, gate]`` per environment. :func:`copilot_policy`
is where a saved model meets an environment: a model is refused by an environment
whose actions are of the other kind.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from gymnasium import spaces

from iasa.learning.network import StackedMLP
from iasa.learning.policy import SMALL_PRODUCT, PopulationPolicy
from iasa.learning.sac import squashed_gaussian

if TYPE_CHECKING:
    from iasa.copilot_env import CopilotBatch
    from iasa.models import Model
    from iasa.rollout import CopilotPolicy


def action_kind(batch: CopilotBatch) -> str:
    """``continuous`` for a batch whose copilot action is a vector (a Box), else ``discrete``."""
    return "continuous" if isinstance(batch.action_space, spaces.Box) else "discrete"


class DeterministicActorPolicy:
    """The deterministic actions ``tanh(mean)`` of every member's SAC actor.

    The ``N`` rows it acts on are split evenly and in order among the members
    (``N / P`` consecutive rows each, as :class:`PopulationPolicy`'s environments).
    A row's action does not depend on how many rows share the batch: as in
    :class:`~iasa.learning.policy.NetworkPolicy`, each member's rows are padded to
    :attr:`min_rows` so every product takes BLAS (a continuous action, unlike an
    argmax, carries any rounding difference into the flight).
    """

    def __init__(self, actor: StackedMLP) -> None:
        self.actor = actor
        smallest = min(a * b for a, b in itertools.pairwise(actor.sizes))
        self.min_rows = math.ceil(SMALL_PRODUCT / smallest)

    @classmethod
    def from_models(cls, models: Sequence[Model]) -> DeterministicActorPolicy:
        """The policy of saved continuous copilots, one member each, in order."""
        for model in models:
            model.check_actions("continuous")
        return cls(StackedMLP.from_states([m.actor_state for m in models]))

    def actions(self, observations: np.ndarray) -> np.ndarray:
        """``[N, A]`` float32 actions in ``[-1, 1]`` of ``[N, obs]`` observations."""
        members = self.actor.members
        obs = np.ascontiguousarray(observations, dtype=np.float32)
        obs = obs.reshape(members, len(obs) // members, obs.shape[1])
        rows = obs.shape[1]
        if rows < self.min_rows:
            padding = np.zeros((members, self.min_rows - rows, obs.shape[2]), dtype=np.float32)
            obs = np.concatenate([obs, padding], axis=1)
        with torch.no_grad():
            head = self.actor(torch.from_numpy(obs))[:, :rows]
            actions = squashed_gaussian(head.contiguous(), None)[0]
        return actions.reshape(members * rows, -1).numpy()

    def __call__(self, observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        return self.actions(observations)


def copilot_policy(
    models: Sequence[Model], batch: CopilotBatch, envs_per_member: int = 1
) -> CopilotPolicy:
    """The greedy (discrete) or deterministic (continuous) policy of saved copilots of one
    method flying ``batch``; a model whose actions are not the batch's is refused."""
    kind = action_kind(batch)
    for model in models:
        model.check_actions(kind)
    if kind == "continuous":
        return DeterministicActorPolicy.from_models(models)
    return PopulationPolicy.from_models(models, envs_per_member)
