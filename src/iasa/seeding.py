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
#: an adaptive copilot's periodic evaluations: a new set each time (evaluation i of e
#: episodes: ROTATING_EVAL_SEED + i e + k), as one fixed set can read every rate high or low
ROTATING_EVAL_SEED = 2_100_000
CALIBRATION_SEED = 3_000_000  # finding a conditioned copilot's lambda for a target rate
#: Calibration episodes per lambda tried, by default. 100: at 500k steps (3 seeds, 4 pilots
#: x 5 targets) 20 or 30 hit 18 of 20 targets within 0.03, 100 all 20 (README, "Assistance
#: you can dial"; ``benchmarks/recalibrate.py``).
CALIBRATION_EPISODES = 100
RECHECK_SEED = 4_000_000  # an adaptive copilot's second look at its candidate weights
