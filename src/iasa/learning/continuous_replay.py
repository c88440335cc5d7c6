"""One replay buffer per population member for continuous (vector) actions.

:class:`~iasa.learning.replay.PopulationReplay` keeps one action *index* per
transition; a continuous copilot's action is a vector (``[main, lateral,
gate]``), so this replay keeps ``action_size`` columns instead. Everything
else is the same: members step in lockstep and share the write position, each
samples from its own ``"replay"`` stream, and rewards are stored raw with the
``charged`` flag, so the penalty is applied when a transition is learned from.
"""

from __future__ import annotations

import numpy as np
import torch

from iasa.errors import check_whole
from iasa.learning.replay import Batch, zeroed_table
from iasa.seeding import member_rng

_CHUNK = 256  # sampling draws are made this many updates at a time


class ContinuousReplay:
    """``capacity`` transitions with ``action_size``-vector actions for each of ``len(seeds)``.

    A transition is one float32 row: ``s``, ``s'``, action, raw reward,
    charged, terminated. A sample is one NumPy ``take`` of rows; its fields are
    contiguous ``[P, B, ...]`` tensors (``actions`` float32 ``[P, B, action_size]``).
    """

    def __init__(
        self, capacity: int, obs_size: int, action_size: int, seeds: list[int], batch_size: int
    ) -> None:
        self.capacity = check_whole("buffer_size", capacity, 1)
        self.batch_size = check_whole("batch_size", batch_size, 1)
        self.members = len(seeds)
        self.obs_size, self.action_size = obs_size, action_size
        self.width = 2 * obs_size + action_size + 3
        self._table = zeroed_table((self.members, capacity, self.width))
        self._row = np.zeros((self.members, self.width), dtype=np.float32)
        self.table = torch.from_numpy(self._table)
        self.position = 0
        self.size = 0
        self._rngs = [member_rng(seed, "replay") for seed in seeds]
        self._uniforms = np.empty((self.members, 0, batch_size))
        self._offsets = np.arange(self.members)[:, None] * capacity  # row starts, flat view

    def _columns(self) -> dict[str, slice]:
        n, a = self.obs_size, self.action_size
        return {
            "obs": slice(0, n),
            "next_obs": slice(n, 2 * n),
            "actions": slice(2 * n, 2 * n + a),
            "raw_rewards": slice(2 * n + a, 2 * n + a + 1),
            "charged": slice(2 * n + a + 1, 2 * n + a + 2),
            "terminated": slice(2 * n + a + 2, 2 * n + a + 3),
        }

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        raw_rewards: np.ndarray,
        charged: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Store one transition per member (each argument has ``P`` rows; actions ``[P, A]``)."""
        row, columns = self._row, self._columns()
        row[:, columns["obs"]] = obs
        row[:, columns["next_obs"]] = next_obs
        row[:, columns["actions"]] = np.asarray(actions).reshape(self.members, self.action_size)
        row[:, columns["raw_rewards"]] = np.asarray(raw_rewards).reshape(-1, 1)
        row[:, columns["charged"]] = np.asarray(charged).reshape(-1, 1)
        row[:, columns["terminated"]] = np.asarray(terminated).reshape(-1, 1)
        self._table[:, self.position] = row
        self.position = (self.position + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _next_uniforms(self) -> np.ndarray:
        if self._uniforms.shape[1] == 0:
            self._uniforms = np.stack([rng.random((_CHUNK, self.batch_size)) for rng in self._rngs])
        u, self._uniforms = self._uniforms[:, 0], self._uniforms[:, 1:]
        return u

    def sample(self) -> Batch:
        """``batch_size`` transitions per member, uniformly from what it has stored."""
        local = (self._next_uniforms() * self.size).astype(np.int64)
        rows = self._table.reshape(-1, self.width)[(local + self._offsets).reshape(-1)]
        rows = rows.reshape(self.members, self.batch_size, self.width)
        fields = {
            name: torch.from_numpy(np.ascontiguousarray(rows[:, :, columns]))
            for name, columns in self._columns().items()
        }
        for name in ("raw_rewards", "charged", "terminated"):
            fields[name] = fields[name].squeeze(2)
        return Batch(**fields)
