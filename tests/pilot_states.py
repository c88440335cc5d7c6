"""Constructed observations for pilot tests, and pilots seeded the way the env seeds them."""

from __future__ import annotations

from typing import Any

import numpy as np

from iasa.pilots import Pilot, pilot_rng


def seeded(pilot: Pilot, seeds: list[int]) -> Pilot:
    """``pilot`` with environment ``i`` reset on :func:`~iasa.pilots.pilot_rng` of ``seeds[i]``."""
    for index, seed in enumerate(seeds):
        pilot.reset(index, pilot_rng(seed))
    return pilot


def states(n: int, pad_x: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """``n`` plausible full observations (8 values, or 9 with the pad x)."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-0.6, 0.6, size=(n, 8))
    obs[:, 6:] = rng.integers(0, 2, size=(n, 2))
    if pad_x is not None:
        obs = np.column_stack([obs, pad_x])
    return obs.astype(np.float32)


def noisy_samples(pilot: Any, policy: Any, steps: int) -> tuple[np.ndarray, ...]:
    """(fresh, acted, in_burst) over ``steps`` calls of a noisy ``pilot`` flying ``policy``
    (whose ``last`` holds its latest output), each ``[steps, num_envs, ...]``."""
    obs = states(pilot.num_envs)
    fresh, acted, in_burst = [], [], []
    for _ in range(steps):
        acted.append(pilot.act(obs))
        fresh.append(policy.last.copy())
        in_burst.append(pilot.in_burst.copy())
    return np.array(fresh), np.array(acted), np.array(in_burst)
