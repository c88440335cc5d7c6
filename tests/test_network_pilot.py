"""The optimal pilot's network acts on each row as it would in any batch."""

from __future__ import annotations

import numpy as np
import torch

from iasa.learning.network import StackedMLP
from iasa.learning.policy import SMALL_PRODUCT, NetworkPolicy
from iasa.pilot_factory import optimal_policy


def test_a_rows_pilot_q_values_do_not_depend_on_how_many_rows_share_the_batch() -> None:
    policy = optimal_policy("center")
    observations = np.random.default_rng(0).normal(size=(70, 8)).astype(np.float32)
    together = policy.q_values(observations)
    for i in range(len(observations)):  # alone: a solo run, or one finished episode
        assert torch.equal(policy.q_values(observations[i : i + 1])[0], together[i])
    for rows in (2, 3, 17, 64):  # a population's block of environments
        assert torch.equal(policy.q_values(observations[:rows]), together[:rows])


def test_the_unpadded_network_would_round_a_lone_row_differently() -> None:
    # why NetworkPolicy pads: ATen's small-product loop and BLAS disagree in the last bits
    policy = optimal_policy("center")
    observations = np.random.default_rng(1).normal(size=(8, 8)).astype(np.float32)
    network: StackedMLP = policy.network
    with torch.no_grad():
        batch = network(torch.from_numpy(observations)[None])[0]
        alone = torch.cat([network(torch.from_numpy(o)[None, None])[0] for o in observations])
    assert not torch.equal(alone, batch)
    assert policy.min_rows * 64 * 6 >= SMALL_PRODUCT


def test_a_small_network_is_padded_enough() -> None:
    state = StackedMLP([3, 4, 2], [0]).member_state(0)
    policy = NetworkPolicy(state)
    assert policy.min_rows * 2 * 4 >= SMALL_PRODUCT and policy.min_rows * 3 * 4 >= SMALL_PRODUCT
    observations = np.random.default_rng(2).normal(size=(60, 3)).astype(np.float32)
    together = policy.q_values(observations)
    for i in range(len(observations)):
        assert torch.equal(policy.q_values(observations[i : i + 1])[0], together[i])
