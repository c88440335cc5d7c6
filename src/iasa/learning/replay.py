"""One replay buffer per population member, stored as stacked tensors.

Members step in lockstep (one environment each), so they share the write
position and size; each samples its own indices from its own generator.
Rewards are stored raw, with the flag that says whether the step is charged
the penalty, so the penalty is applied with the lambda in force when a
transition is learned from (see :func:`iasa.learning.ddqn.double_dqn_targets`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from iasa.seeding import member_rng

_CHUNK = 256  # sampling draws are made this many updates at a time


class Batch(NamedTuple):
    """Sampled transitions, each ``[P, B, ...]``."""

    obs: torch.Tensor
    actions: torch.Tensor
    raw_rewards: torch.Tensor
    charged: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


class PopulationReplay:
    """``capacity`` transitions for each of ``len(seeds)`` members."""

    def __init__(self, capacity: int, obs_size: int, seeds: list[int], batch_size: int) -> None:
        members = len(seeds)
        self.capacity, self.batch_size, self.members = capacity, batch_size, members
        self.obs = torch.zeros(members, capacity, obs_size)
        self.next_obs = torch.zeros(members, capacity, obs_size)
        self.actions = torch.zeros(members, capacity, dtype=torch.int64)
        self.raw_rewards = torch.zeros(members, capacity)
        self.charged = torch.zeros(members, capacity)
        self.terminated = torch.zeros(members, capacity)
        self.position = 0
        self.size = 0
        self._rngs = [member_rng(seed, "replay") for seed in seeds]
        self._uniforms = np.empty((members, 0, batch_size))
        self._offsets = np.arange(members)[:, None] * capacity  # row starts in the flat view

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        raw_rewards: np.ndarray,
        charged: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Store one transition per member (each argument has ``P`` rows)."""
        i = self.position
        self.obs[:, i] = torch.from_numpy(np.asarray(obs, dtype=np.float32))
        self.next_obs[:, i] = torch.from_numpy(np.asarray(next_obs, dtype=np.float32))
        self.actions[:, i] = torch.from_numpy(np.asarray(actions, dtype=np.int64))
        self.raw_rewards[:, i] = torch.from_numpy(np.asarray(raw_rewards, dtype=np.float32))
        self.charged[:, i] = torch.from_numpy(np.asarray(charged, dtype=np.float32))
        self.terminated[:, i] = torch.from_numpy(np.asarray(terminated, dtype=np.float32))
        self.position = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _next_uniforms(self) -> np.ndarray:
        if self._uniforms.shape[1] == 0:
            self._uniforms = np.stack([rng.random((_CHUNK, self.batch_size)) for rng in self._rngs])
        u, self._uniforms = self._uniforms[:, 0], self._uniforms[:, 1:]
        return u

    def sample(self) -> Batch:
        """``batch_size`` transitions per member, uniformly from what it has stored."""
        local = (self._next_uniforms() * self.size).astype(np.int64)
        flat = torch.from_numpy((local + self._offsets).reshape(-1))
        shape = (self.members, self.batch_size)

        def take(buffer: torch.Tensor) -> torch.Tensor:
            rows = buffer.view(self.members * self.capacity, *buffer.shape[2:])
            return rows.index_select(0, flat).view(*shape, *buffer.shape[2:])

        return Batch(
            take(self.obs),
            take(self.actions),
            take(self.raw_rewards),
            take(self.charged),
            take(self.next_obs),
            take(self.terminated),
        )
