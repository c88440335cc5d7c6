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
from iasa.learning.replay import Batch, MemberRows


class ContinuousReplay(MemberRows):
    """``capacity`` transitions with ``action_size``-vector actions for each of ``len(seeds)``.

    A transition is one float32 row: ``s``, ``s'``, action, raw reward,
    charged, terminated. A sample is one NumPy ``take`` of rows; its fields are
    contiguous ``[P, B, ...]`` tensors (``actions`` float32 ``[P, B, action_size]``).
    """

    def __init__(
        self, capacity: int, obs_size: int, action_size: int, seeds: list[int], batch_size: int
    ) -> None:
        capacity = check_whole("buffer_size", capacity, 1)
        batch_size = check_whole("batch_size", batch_size, 1)
        super().__init__(capacity, 2 * obs_size + action_size + 3, seeds, batch_size)
        self.obs_size, self.action_size = n, a = obs_size, action_size
        self.columns = {
            "obs": slice(0, n),
            "next_obs": slice(n, 2 * n),
            "actions": slice(2 * n, 2 * n + a),
            "raw_rewards": slice(2 * n + a, 2 * n + a + 1),
            "charged": slice(2 * n + a + 1, 2 * n + a + 2),
            "terminated": slice(2 * n + a + 2, 2 * n + a + 3),
        }

    def sample(self) -> Batch:
        """``batch_size`` transitions per member, uniformly from what it has stored."""
        rows = self._sampled_rows()
        fields = {
            name: torch.from_numpy(np.ascontiguousarray(rows[:, :, columns]))
            for name, columns in self.columns.items()
        }
        for name in ("raw_rewards", "charged", "terminated"):
            fields[name] = fields[name].squeeze(2)
        return Batch(**fields)
