"""Every random stream of a run derives from the run's own seed and a stream name."""

from __future__ import annotations

import zlib

import numpy as np


def _stream_id(stream: str) -> int:
    return zlib.crc32(stream.encode())


def member_seed(seed: int, stream: str) -> int:
    """A 63-bit seed for ``stream`` of the run seeded ``seed`` (for torch generators)."""
    state = np.random.SeedSequence([int(seed), _stream_id(stream)]).generate_state(2, np.uint64)
    return int(state[0] >> np.uint64(1))


def member_rng(seed: int, stream: str) -> np.random.Generator:
    """A NumPy generator for ``stream`` of the run seeded ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _stream_id(stream)]))


# Held-out episode seeds, disjoint from each other and from training episodes
# (which draw from each run's own "env" stream): episode k uses BASE + k.
EVAL_SEED = 1_000_000  # evaluation: every model faces the same episodes
TRAINING_EVAL_SEED = 2_000_000  # periodic evaluations during training (checkpoints)
CALIBRATION_SEED = 3_000_000  # finding a conditioned copilot's lambda for a target rate
RECHECK_SEED = 4_000_000  # an adaptive copilot's second look at its candidate weights
