"""The pilot ``bc:PATH``: a behaviour-cloned person, flown like any batched pilot.

A clone (trained by :mod:`iasa.cloning` from recorded sessions) is a small
classifier over the six actions; flying, it draws each action from its
probabilities, one uniform draw per environment and step from that
environment's pilot generator, so it is as variable as the person and
reproducible from the seed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from iasa.actions import NUM_ACTIONS
from iasa.errors import ConfigError
from iasa.learning.network import StackedMLP
from iasa.learning.policy import NetworkPolicy
from iasa.models import SIDECAR_FILE, load_clone
from iasa.pilots import CLONE_PILOT, Pilot


def log_probabilities(network: StackedMLP, observations: np.ndarray | torch.Tensor) -> torch.Tensor:
    """``[N, 6]`` log-probabilities of each action under a one-member network."""
    if isinstance(observations, np.ndarray):
        observations = torch.from_numpy(np.ascontiguousarray(observations, dtype=np.float32))
    return torch.log_softmax(network(observations.unsqueeze(0))[0], dim=1)


class ClonePilot(Pilot):
    """Acts like the person: draws each action from the clone's probabilities (``greedy``:
    always its likeliest action). One uniform draw per environment and step, from that
    environment's generator."""

    name = CLONE_PILOT

    def __init__(
        self, state: dict[str, np.ndarray], num_envs: int = 1, greedy: bool = False
    ) -> None:
        super().__init__(num_envs)
        self.policy = NetworkPolicy(state)  # its padding keeps rows independent of the batch
        self.greedy = greedy

    def probabilities(self, observations: np.ndarray) -> np.ndarray:
        """``[N, 6]`` action probabilities (float64)."""
        log_p = torch.log_softmax(self.policy.q_values(observations), dim=1)  # rows as alone
        return np.exp(log_p.numpy().astype(np.float64))

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        if self.greedy:
            return self.policy(observations).astype(np.int64)
        draws = np.array([self.rngs[i].random() for i in self._indices(indices)])
        cumulative = np.cumsum(self.probabilities(observations), axis=1)
        cumulative /= cumulative[:, -1:]
        return np.minimum((cumulative <= draws[:, None]).sum(axis=1), NUM_ACTIONS - 1)


_CLONE_CACHE: dict[tuple[str, int], Any] = {}


def make_clone_pilot(path: str, num_envs: int = 1, pad: str = "center") -> ClonePilot:
    """The pilot ``bc:PATH`` on ``pad``: the clone saved at ``path`` (read once), which
    must have been cloned from sessions on that pad."""
    key = (path, Path(path, SIDECAR_FILE).stat().st_mtime_ns)
    if key not in _CLONE_CACHE:
        _CLONE_CACHE[key] = load_clone(path)
    model = _CLONE_CACHE[key]
    if model.meta["pad"] != pad:
        raise ConfigError(
            f"pilot bc:{path}: cloned from {model.meta['pad']}-pad sessions, it cannot fly "
            f"the {pad} pad"
        )
    return ClonePilot(model.state, num_envs)
