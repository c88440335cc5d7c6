"""The optimal pilot's network acts on each row as it would in any batch."""

from __future__ import annotations

import numpy as np
import torch

from iasa.learning.network import StackedMLP
from iasa.learning.policy import NetworkPolicy
from iasa.pilot_factory import optimal_policy


def assert_rows_as_alone(policy: NetworkPolicy, observations: np.ndarray) -> None:
    together = policy.q_values(observations)
    for i in range(len(observations)):  # alone: a solo run, or one finished episode
        assert torch.equal(policy.q_values(observations[i : i + 1])[0], together[i])
    for rows in (2, 3, 5, 17, 64):  # a population's block of environments
        assert torch.equal(policy.q_values(observations[:rows]), together[:rows])
    for start in (1, 7, 30):  # the same rows elsewhere in the batch
        assert torch.equal(policy.q_values(observations[start:]), together[start:])


def test_a_rows_pilot_q_values_do_not_depend_on_the_batch_it_is_in() -> None:
    observations = np.random.default_rng(0).normal(size=(70, 8)).astype(np.float32)
    assert_rows_as_alone(optimal_policy("center"), observations)


def test_the_plain_batched_network_would_round_a_lone_row_differently() -> None:
    # why NetworkPolicy computes each row alone: ATen's small-product loop and BLAS disagree
    policy = optimal_policy("center")
    observations = np.random.default_rng(1).normal(size=(8, 8)).astype(np.float32)
    network: StackedMLP = policy.network
    with torch.no_grad():
        batch = network(torch.from_numpy(observations)[None])[0]
        alone = torch.cat([network(torch.from_numpy(o)[None, None])[0] for o in observations])
    assert not torch.equal(alone, batch)
    assert torch.equal(alone, policy.q_values(observations))


def test_a_small_networks_rows_are_independent_too() -> None:
    policy = NetworkPolicy(StackedMLP([3, 4, 2], [0]).member_state(0))
    assert_rows_as_alone(policy, np.random.default_rng(2).normal(size=(70, 3)).astype(np.float32))
