"""One replay buffer per population member, stored as stacked tensors.

Members step in lockstep (one environment each), so they share the write
position and size; each samples its own indices from its own generator.
Rewards are stored raw, with the flag that says whether the step is charged
the penalty, so the penalty is applied with the lambda in force when a
transition is learned from (see :func:`iasa.learning.ddqn.double_dqn_targets`).
"""

from __future__ import annotations

import mmap
from typing import Any, NamedTuple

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


def zeroed_table(shape: tuple[int, ...]) -> np.ndarray:
    """A float32 array of zeros, in transparent huge pages where the OS offers them.

    A population's replay is large (64 copilots: 410 MB) and its memory is
    faulted in as it fills; in 4 KB pages that cost 1.9-3.7 s per 410 MB here
    (most of a short run's set-up), in 2 MB pages 0.2 s.
    """
    size = int(np.prod(shape)) * 4
    if size < 2**21 or not hasattr(mmap, "MADV_HUGEPAGE"):
        return np.zeros(shape, dtype=np.float32)
    memory = mmap.mmap(-1, size)  # anonymous: zero-filled, page by page on first touch
    memory.madvise(mmap.MADV_HUGEPAGE)
    return np.frombuffer(memory, dtype=np.float32).reshape(shape)


class MemberRows:
    """Rows of one float32 table per member, written in lockstep, sampled per member.

    Members share the write position and size; each samples its own rows, uniformly
    from what it has stored, with its own ``"replay"`` generator. Subclasses say
    what a row holds (:class:`PopulationReplay`, and the continuous copilots'
    :class:`~iasa.learning.continuous_replay.ContinuousReplay`).
    """

    def __init__(self, capacity: int, width: int, seeds: list[int], batch_size: int) -> None:
        self.capacity, self.batch_size, self.width = capacity, batch_size, width
        self.members = members = len(seeds)
        self._table = zeroed_table((members, capacity, width))
        self._row = np.zeros((members, width), dtype=np.float32)
        self._share()
        self.position = 0
        self.size = 0
        self._rngs = [member_rng(seed, "replay") for seed in seeds]
        self._uniforms = np.empty((members, 0, batch_size))
        self._offsets = np.arange(members)[:, None] * capacity  # row starts in the flat view

    #: where each field of a transition sits in a row (set by the subclass)
    columns: dict[str, slice]

    def __getstate__(self) -> dict[str, Any]:
        """The stored rows (only those written) and the sampling streams; the tensors that
        view the table are made again when unpickled (:meth:`_share`)."""
        state = {k: v for k, v in self.__dict__.items() if not isinstance(v, torch.Tensor)}
        state["_table"] = self._table[:, : self.size]  # pickled now: a view will do
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        rows = state.pop("_table")
        self.__dict__.update(state)
        self._table = zeroed_table((self.members, self.capacity, self.width))
        self._table[:, : self.size] = rows
        self._share()

    def _share(self) -> None:
        """The table as a tensor sharing its memory (subclasses add their views of it)."""
        self.table = torch.from_numpy(self._table)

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
        fields = {
            "obs": obs,
            "next_obs": next_obs,
            "actions": actions,
            "raw_rewards": raw_rewards,
            "charged": charged,
            "terminated": terminated,
        }
        row = self._row  # assembled where it is contiguous, then stored in one copy
        for name, values in fields.items():
            row[:, self.columns[name]] = np.asarray(values).reshape(self.members, -1)
        self._table[:, self.position] = row
        self.position = (self.position + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _next_uniforms(self) -> np.ndarray:
        if self._uniforms.shape[1] == 0:
            self._uniforms = np.stack([rng.random((_CHUNK, self.batch_size)) for rng in self._rngs])
        u, self._uniforms = self._uniforms[:, 0], self._uniforms[:, 1:]
        return u

    def _sampled_rows(self) -> np.ndarray:
        """``[P, batch_size, width]`` rows: each member's own, drawn uniformly."""
        local = (self._next_uniforms() * self.size).astype(np.int64)
        rows = self._table.reshape(-1, self.width)[(local + self._offsets).reshape(-1)]
        return rows.reshape(self.members, self.batch_size, self.width)


class PopulationReplay(MemberRows):
    """``capacity`` transitions for each of ``len(seeds)`` members.

    A transition is one row of one float32 table (``s``, ``s'``, action, raw
    reward, charged, terminated; an action index is exact in float32), held by
    NumPy for cheap writes and reads (a sample is one NumPy ``take`` of rows)
    and shared with PyTorch; ``obs``, ``actions``, ... are views of the table.
    """

    def __init__(self, capacity: int, obs_size: int, seeds: list[int], batch_size: int) -> None:
        self.obs_size = n = obs_size
        super().__init__(capacity, 2 * obs_size + 4, seeds, batch_size)
        self.columns = {
            "obs": slice(0, n),
            "next_obs": slice(n, 2 * n),
            "actions": slice(2 * n, 2 * n + 1),
            "raw_rewards": slice(2 * n + 1, 2 * n + 2),
            "charged": slice(2 * n + 2, 2 * n + 3),
            "terminated": slice(2 * n + 3, 2 * n + 4),
        }

    def _share(self) -> None:
        super()._share()
        n = self.obs_size
        self.obs = self.table[:, :, :n]
        self.next_obs = self.table[:, :, n : 2 * n]
        self.actions = self.table[:, :, 2 * n]
        self.raw_rewards = self.table[:, :, 2 * n + 1]
        self.charged = self.table[:, :, 2 * n + 2]
        self.terminated = self.table[:, :, 2 * n + 3]

    def sample(self) -> Batch:
        """``batch_size`` transitions per member, uniformly from what it has stored."""
        rows, n, tensor = self._sampled_rows(), self.obs_size, torch.from_numpy
        # fields sliced by NumPy, then shared: the same views as slicing a tensor six
        # times, for a third of the cost (most of a sample's for a population of one)
        return Batch(
            tensor(rows[:, :, :n]),
            tensor(rows[:, :, 2 * n].astype(np.int64)),
            tensor(rows[:, :, 2 * n + 1]),
            tensor(rows[:, :, 2 * n + 2]),
            tensor(rows[:, :, n : 2 * n]),
            tensor(rows[:, :, 2 * n + 3]),
        )
