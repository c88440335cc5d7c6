"""Double DQN pieces on hand-made inputs: targets, per-member clipping, replay, stacked MLPs."""

from __future__ import annotations

import pickle
import re

import numpy as np
import pytest
import torch

from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig, penalised_reward
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.ddqn import (
    FlatAdam,
    PopulationLearner,
    clip_grad_norm_per_member,
    denormals_flushed,
    double_dqn_targets,
    learning_rewards,
)
from iasa.learning.network import BufferedForward, StackedMLP
from iasa.learning.policy import NetworkPolicy
from iasa.learning.population import TrainingLoop
from iasa.learning.replay import Batch, PopulationReplay, zeroed_table


def reference_update(
    learner: PopulationLearner, batch: Batch, penalty: torch.Tensor
) -> torch.Tensor:
    """:meth:`PopulationLearner.update` through autograd (how it was written first), for tests."""
    config = learner.config
    with denormals_flushed():
        targets = double_dqn_targets(learner.online, learner.target, batch, penalty, config.gamma)
        q = learner.online(batch.obs).gather(2, batch.actions.unsqueeze(2)).squeeze(2)
        losses = torch.nn.functional.huber_loss(q, targets, reduction="none").mean(dim=1)
        learner.optimizer.zero_grad()
        losses.sum().backward()
        learner.grad_norms = clip_grad_norm_per_member(learner.params, config.max_grad_norm)
        learner.optimizer.step()
    return losses.detach()


# -- Double DQN targets ----------------------------------------------------------
def linear_q(tables: list[list[list[float]]]) -> StackedMLP:
    """A one-layer StackedMLP: member ``i`` maps one-hot state ``e_s`` to ``tables[i][s]``."""
    tables_t = torch.tensor(tables, dtype=torch.float32)
    members, states, actions = tables_t.shape
    net = StackedMLP([states, actions], list(range(members)))
    with torch.no_grad():
        net.weights[0].copy_(tables_t)
        net.biases[0].zero_()
    return net


def one_hot_states(indices: list[list[int]], size: int = 3) -> torch.Tensor:
    return torch.nn.functional.one_hot(torch.tensor(indices), size).float()


# Two members, three next-states, three actions. In every next-state the online
# and target networks disagree on the best action, so Double DQN (online picks,
# target values) differs from both max_a Q_target and max_a Q_online.
ONLINE = [
    [[1.0, 5.0, 2.0], [8.0, 0.0, 1.0], [0.0, 1.0, 9.0]],
    [[3.0, 0.0, 1.0], [0.0, 2.0, 6.0], [7.0, 4.0, 0.0]],
]
TARGET = [
    [[10.0, 3.0, 7.0], [1.0, 4.0, 16.0], [20.0, 6.0, 2.0]],
    [[0.5, 6.0, 4.0], [12.0, 1.0, 8.0], [2.0, 30.0, 1.0]],
]


def hand_made_batch() -> Batch:
    # Each row: next-state index, raw reward, charged, terminated.
    next_states = [[0, 1, 2], [2, 0, 1]]
    return Batch(
        obs=one_hot_states([[2, 2, 2], [1, 1, 1]]),  # Q(s) must not enter the target
        actions=torch.zeros(2, 3, dtype=torch.int64),
        raw_rewards=torch.tensor([[1.0, -2.0, 4.0], [0.5, 3.0, -1.0]]),
        charged=torch.tensor([[1.0, 0.0, 1.0], [1.0, 1.0, 0.0]]),
        next_obs=one_hot_states(next_states),
        terminated=torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]),
    )


def test_learning_rewards_are_the_envs_penalised_reward_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    raw = (rng.normal(0, 50, (4, 64)) * 10.0 ** rng.uniform(-6, 3, (4, 64))).astype(np.float32)
    charged = (rng.random((4, 64)) < 0.5).astype(np.float32)
    for penalty in (10.0 ** rng.uniform(-3, 2, (4, 64)), 10.0 ** rng.uniform(-3, 2, (4, 1))):
        penalty = torch.from_numpy(penalty.astype(np.float32))
        rewards = learning_rewards(torch.from_numpy(raw), torch.from_numpy(charged), penalty)
        expected = torch.from_numpy(raw) - penalty * torch.from_numpy(charged)  # in float32
        assert rewards.dtype == torch.float32 and torch.equal(rewards, expected)
        same = penalised_reward(raw, charged, penalty.numpy()).astype(np.float32)
        np.testing.assert_array_equal(rewards.numpy(), same)
        wide = penalty.double() * 1.001  # a float64 lambda: subtracted in float64, rounded
        rewards = learning_rewards(torch.from_numpy(raw), torch.from_numpy(charged), wide)
        same = penalised_reward(raw, charged, wide.numpy()).astype(np.float32)
        assert rewards.dtype == torch.float32
        np.testing.assert_array_equal(rewards.numpy(), same)


def test_double_dqn_target_uses_online_argmax_valued_by_target_network() -> None:
    penalty = torch.tensor([0.5, 2.0])  # lambda in force, one per member
    gamma = 0.5
    targets = double_dqn_targets(
        linear_q(ONLINE), linear_q(TARGET), hand_made_batch(), penalty, gamma
    )
    # member 0 (penalty 0.5):
    #   s'=0: online argmax 1, target Q=3  -> (1 - 0.5) + 0.5 * 3 = 2.0
    #   s'=1: online argmax 0, target Q=1  -> -2 + 0.5 * 1 = -1.5
    #   s'=2: terminated                  -> 4 - 0.5 = 3.5
    # member 1 (penalty 2.0):
    #   s'=2: online argmax 0, target Q=2  -> (0.5 - 2) + 0.5 * 2 = -0.5
    #   s'=0: terminated                  -> 3 - 2 = 1.0
    #   s'=1: online argmax 2, target Q=8  -> -1 + 0.5 * 8 = 3.0
    expected = torch.tensor([[2.0, -1.5, 3.5], [-0.5, 1.0, 3.0]])
    torch.testing.assert_close(targets, expected, rtol=0, atol=0)


def test_double_dqn_target_is_neither_max_target_nor_max_online() -> None:
    batch = hand_made_batch()
    penalty = torch.tensor([0.5, 2.0])
    targets = double_dqn_targets(linear_q(ONLINE), linear_q(TARGET), batch, penalty, 0.5)
    rewards = batch.raw_rewards - penalty[:, None] * batch.charged
    live = batch.terminated == 0
    for q in (linear_q(TARGET), linear_q(ONLINE)):
        with torch.no_grad():
            plain = rewards + 0.5 * (1 - batch.terminated) * q(batch.next_obs).max(dim=2).values
        assert not torch.any(plain[live] == targets[live])


def test_terminated_rows_do_not_bootstrap_whatever_the_next_values() -> None:
    batch = hand_made_batch()
    penalty = torch.tensor([0.5, 2.0])
    huge = [[[1e6] * 3] * 3] * 2
    targets = double_dqn_targets(linear_q(huge), linear_q(huge), batch, penalty, 0.99)
    rewards = batch.raw_rewards - penalty[:, None] * batch.charged
    terminated = batch.terminated == 1
    torch.testing.assert_close(targets[terminated], rewards[terminated], rtol=0, atol=0)
    assert torch.all(targets[~terminated] > 1e5)


def test_penalty_is_applied_per_member_at_learning_time() -> None:
    batch = hand_made_batch()
    zeros = [[[0.0] * 3] * 3] * 2
    net = linear_q(zeros)
    low = double_dqn_targets(net, net, batch, torch.tensor([0.0, 0.0]), 0.9)
    high = double_dqn_targets(net, net, batch, torch.tensor([0.0, 3.0]), 0.9)
    torch.testing.assert_close(low[0], high[0], rtol=0, atol=0)  # member 0's lambda unchanged
    torch.testing.assert_close(low[1] - high[1], 3.0 * batch.charged[1], rtol=0, atol=0)


# -- per-member gradient clipping ------------------------------------------------
def test_clipping_scales_only_the_member_whose_norm_is_too_big() -> None:
    generator = torch.Generator().manual_seed(0)
    weight = torch.zeros(2, 3, 4, requires_grad=True)
    bias = torch.zeros(2, 1, 4, requires_grad=True)
    weight.grad = torch.randn(2, 3, 4, generator=generator)
    bias.grad = torch.randn(2, 1, 4, generator=generator)
    # member 0 gets norm 50, member 1 norm 0.5
    norms = torch.sqrt(weight.grad.pow(2).flatten(1).sum(1) + bias.grad.pow(2).flatten(1).sum(1))
    for member, wanted in ((0, 50.0), (1, 0.5)):
        weight.grad[member] *= wanted / norms[member]
        bias.grad[member] *= wanted / norms[member]
    before_w, before_b = weight.grad.clone(), bias.grad.clone()

    returned = clip_grad_norm_per_member([weight, bias], max_norm=10.0)

    torch.testing.assert_close(returned, torch.tensor([50.0, 0.5]))  # norms before clipping
    after = torch.sqrt(weight.grad[0].pow(2).sum() + bias.grad[0].pow(2).sum())
    assert after.item() == pytest.approx(10.0, rel=1e-5)
    torch.testing.assert_close(weight.grad[0], before_w[0] * 0.2)  # same direction
    torch.testing.assert_close(bias.grad[0], before_b[0] * 0.2)
    assert torch.equal(weight.grad[1], before_w[1])  # the small member is untouched
    assert torch.equal(bias.grad[1], before_b[1])


def test_clip_computes_pytorchs_norm_and_scale_bit_for_bit() -> None:
    """The clip's per-member arithmetic (partly NumPy's) against the same operations in
    PyTorch; a NumPy ``sqrt`` differed from PyTorch's by an ulp in a quarter of these."""
    generator = torch.Generator().manual_seed(1)
    shapes = [(8, 64), (1, 64), (64, 64), (1, 64), (64, 6), (1, 6)]
    for draw in range(60):
        members = 1 + draw % 3
        size = 10.0 ** (draw / 20 - 1.5)  # norms from about 2 to 200: clipped and not
        grads = [size * torch.randn(members, *shape, generator=generator) for shape in shapes]
        total = grads[0].pow(2).flatten(1).sum(1)
        for grad in grads[1:]:
            total.add_(grad.pow(2).flatten(1).sum(1))
        norms = total.sqrt_()
        scale = torch.add(norms, 1e-6).reciprocal_().mul_(10.0).clamp_(max=1.0)
        params = [torch.zeros(members, *shape, requires_grad=True) for shape in shapes]
        for param, grad in zip(params, grads, strict=True):
            param.grad = grad.clone()
        assert torch.equal(clip_grad_norm_per_member(params, 10.0), norms)
        for param, grad in zip(params, grads, strict=True):
            assert torch.equal(param.grad, grad * scale.view(-1, 1, 1))


# -- the optimizer ------------------------------------------------------------------
def adam_trajectory(sizes: list[int], steps: int = 30) -> list[torch.Tensor]:
    """Final values of parameters of ``sizes`` after ``steps`` FlatAdam steps on fixed grads."""
    generator = torch.Generator().manual_seed(0)
    draws = [torch.randn(2, n, generator=generator) for n in sizes]  # value, gradient
    params = [torch.nn.Parameter(d[0].clone()) for d in draws]
    grads = [d[1] for d in draws]
    optimizer = FlatAdam(params, lr=1e-2)
    for step in range(steps):
        optimizer.zero_grad()
        for p, g in zip(params, grads, strict=True):
            p.grad.add_(g * (1 + step % 3))  # writes through into the flat buffer
        optimizer.step()
    return [p.detach().clone() for p in params]


def test_flat_adam_follows_torch_adam() -> None:
    generator = torch.Generator().manual_seed(0)
    ours = [torch.nn.Parameter(torch.randn(n, generator=generator)) for n in (7, 130)]
    theirs = [torch.nn.Parameter(p.detach().clone()) for p in ours]
    flat, reference = FlatAdam(ours, lr=1e-2), torch.optim.Adam(theirs, lr=1e-2)
    for _ in range(25):
        flat.zero_grad()
        reference.zero_grad()
        for a, b in zip(ours, theirs, strict=True):
            g = torch.randn(a.shape, generator=generator)
            a.grad.copy_(g)
            b.grad = g.clone()
        flat.step()
        reference.step()
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a.detach(), b.detach(), rtol=1e-5, atol=1e-6)
        assert not torch.equal(a.detach(), torch.zeros_like(a))


def test_flat_adam_updates_an_element_the_same_whatever_the_buffer_size() -> None:
    # Sizes chosen so the element's position and the buffer's length differ
    # with respect to every vector width: no element may take a different path.
    alone = adam_trajectory([100])
    crowded = adam_trajectory([100, 1001, 3])
    assert torch.equal(alone[0], crowded[0])


# -- replay -----------------------------------------------------------------------
def fill(replay: PopulationReplay, count: int, member_ids: list[int]) -> None:
    """Add ``count`` transitions; transition ``t`` of a member is tagged ``id * 1000 + t``
    in every field, so a sampled row tells which stored transition it came from."""
    members = len(member_ids)
    for t in range(count):
        tag = np.array([i * 1000 + t for i in member_ids], dtype=np.float64)
        obs = np.repeat(tag[:, None], replay.obs.shape[2], axis=1)
        replay.add(obs, tag % 6, tag, tag % 2, obs + 0.5, (tag + 1) % 2)
    assert replay.members == members


def sampled_tags(replay: PopulationReplay, draws: int) -> np.ndarray:
    """``[draws, P, B]`` tags of sampled transitions (checking all fields agree)."""
    out = []
    for _ in range(draws):
        batch = replay.sample()
        tag = batch.obs[..., 0]
        assert torch.equal(batch.obs, tag[..., None].expand_as(batch.obs))
        assert torch.equal(batch.next_obs, batch.obs + 0.5)
        assert torch.equal(batch.raw_rewards, tag)
        assert torch.equal(batch.actions, (tag % 6).long())
        assert torch.equal(batch.charged, tag % 2)
        assert torch.equal(batch.terminated, (tag + 1) % 2)
        out.append(tag.numpy())
    return np.stack(out)


def test_member_replay_samples_depend_only_on_its_own_seed() -> None:
    alone = PopulationReplay(50, 3, seeds=[7], batch_size=8)
    together = PopulationReplay(50, 3, seeds=[3, 7, 11], batch_size=8)
    fill(alone, 30, member_ids=[5])
    fill(together, 30, member_ids=[1, 5, 2])  # member 1 holds the same data as ``alone``
    # 300 draws cross the sampler's chunk boundary (it pre-draws 256 at a time)
    tags_alone = sampled_tags(alone, 300)[:, 0]
    tags_together = sampled_tags(together, 300)
    np.testing.assert_array_equal(tags_together[:, 1], tags_alone)
    assert not np.array_equal(tags_together[:, 0] - 1000, tags_alone - 5000)  # seeds 3 != 7


def test_replay_samples_only_stored_transitions_and_all_of_them() -> None:
    replay = PopulationReplay(100, 2, seeds=[0, 1], batch_size=16)
    fill(replay, 10, member_ids=[0, 1])
    tags = sampled_tags(replay, 50)
    for member in (0, 1):
        stored = set(tags[:, member].ravel().astype(int) - member * 1000)
        assert stored == set(range(10))


def test_replay_ring_buffer_overwrites_oldest_at_capacity() -> None:
    replay = PopulationReplay(5, 2, seeds=[0], batch_size=16)
    fill(replay, 7, member_ids=[0])
    assert replay.size == 5 and replay.position == 2
    np.testing.assert_array_equal(replay.raw_rewards[0].numpy(), [5, 6, 2, 3, 4])
    assert set(sampled_tags(replay, 40).ravel().astype(int)) == {2, 3, 4, 5, 6}


def test_a_large_replay_table_starts_at_zero_and_is_shared_with_torch() -> None:
    table = zeroed_table((3, 100_000, 4))  # 4.8 MB: in huge pages where the OS has them
    assert table.shape == (3, 100_000, 4) and table.dtype == np.float32 and not table.any()
    shared = torch.from_numpy(table)
    table[1, 5, 2] = 7.0
    assert shared[1, 5, 2] == 7.0


# -- stacked MLP -------------------------------------------------------------------
SIZES = [10, 16, 16, 6]


def test_member_initialisation_depends_only_on_its_seed() -> None:
    alone = StackedMLP(SIZES, [5]).member_state(0)
    together = StackedMLP(SIZES, [1, 5, 9])
    for name, value in alone.items():
        np.testing.assert_array_equal(together.member_state(1)[name], value)
        assert not np.array_equal(together.member_state(0)[name], value)


def test_initialisation_is_uniform_within_the_fan_in_bound() -> None:
    state = StackedMLP(SIZES, [0]).member_state(0)
    for k, fan_in in enumerate(SIZES[:-1]):
        for part in ("weight", "bias"):
            values = state[f"layers.{k}.{part}"]
            assert np.abs(values).max() <= 1 / np.sqrt(fan_in)
        weights = state[f"layers.{k}.weight"]
        assert np.abs(weights).max() > 0.9 / np.sqrt(fan_in)  # spread over the range
        assert abs(weights.mean()) < 0.2 / np.sqrt(fan_in)  # centred


def test_each_member_computes_its_own_network() -> None:
    net = StackedMLP(SIZES, [1, 2, 3])
    x = torch.randn(3, 4, 10, generator=torch.Generator().manual_seed(0))
    out = net(x)
    for member, seed in enumerate([1, 2, 3]):
        solo = StackedMLP(SIZES, [seed])
        assert torch.equal(solo(x[member : member + 1])[0], out[member])


def test_member_state_round_trip_gives_identical_outputs() -> None:
    net = StackedMLP(SIZES, [4, 8, 15])
    with torch.no_grad():  # weights that are not an initialisation
        for w in net.weights:
            w.mul_(3.0).add_(0.1)
    # the same 7 inputs for every member
    x = torch.randn(1, 7, 10, generator=torch.Generator().manual_seed(1)).expand(3, 7, 10)
    rebuilt = StackedMLP.from_states([net.member_state(i) for i in range(3)])
    assert rebuilt.sizes == SIZES and rebuilt.members == 3
    assert torch.equal(rebuilt(x), net(x))
    other = StackedMLP(SIZES, [0, 0, 0])
    other.load_member_state(2, net.member_state(0))
    assert torch.equal(other(x)[2], net(x)[0])
    assert torch.equal(other(x)[0], StackedMLP(SIZES, [0])(x[:1])[0])  # others untouched


@pytest.mark.parametrize("sizes", [SIZES, [10, 8, 20], [10, 6], [10, 20], [10, 16, 16, 12]])
@pytest.mark.parametrize("rows", [1, 7])
def test_a_buffered_forward_is_the_networks_bit_for_bit_and_follows_its_weights(
    sizes: list[int], rows: int
) -> None:
    # narrow outputs (6, 12) are computed transposed, wide ones (20) not; [10, 6] and
    # [10, 20]: one layer, whose input is the one given
    net = StackedMLP(sizes, [1, 2, 3])
    forward = BufferedForward(net, 3, rows)
    generator = torch.Generator().manual_seed(rows)
    for _ in range(3):
        x = torch.randn(3, rows, 10, generator=generator)
        with torch.no_grad():
            outputs = forward(x)
            assert torch.equal(outputs[-1], net.forward_layers(x, net.layers))
            assert len(outputs) == len(sizes) - 1
            for w in net.weights:  # updated in place, as Adam does: the forward follows
                w.mul_(1.5)


def test_the_learners_acting_values_and_a_pilots_one_row_actions_are_the_networks() -> None:
    learner = PopulationLearner([5, 16, 16, 6], [0, 1], DDQNConfig(learning_rate=0.05))
    replay = filled_replay(2, 8)
    x = torch.randn(2, 1, 5, generator=torch.Generator().manual_seed(3))
    for _ in range(3):  # acting between updates sees the updated weights
        assert torch.equal(learner.q_values(x), learner.online(x))
        learner.update(replay.sample(), torch.zeros(2))
    assert torch.equal(learner.q_values(x.expand(2, 4, 5)), learner.online(x.expand(2, 4, 5)))
    pilot = NetworkPolicy(learner.online.member_state(1))
    rows = np.random.default_rng(0).normal(size=(30, 5)).astype(np.float32)
    expected = pilot.q_values(rows).argmax(dim=1).numpy()
    alone = [int(pilot(rows[i : i + 1])[0]) for i in range(30)]
    assert alone == expected.tolist() and len(set(alone)) > 1
    restored = pickle.loads(pickle.dumps(pilot))  # without its buffers, which it makes again
    assert restored._alone is None
    assert [int(restored(rows[i : i + 1])[0]) for i in range(30)] == alone


# -- learner ------------------------------------------------------------------------
def test_target_network_changes_only_on_sync() -> None:
    learner = PopulationLearner([3, 4, 6], [0, 1], DDQNConfig(learning_rate=0.1))
    replay = PopulationReplay(20, 3, [0, 1], batch_size=4)
    fill(replay, 20, member_ids=[0, 0])
    before = [p.detach().clone() for p in learner.target.parameters()]
    learner.update(replay.sample(), torch.zeros(2))
    assert all(torch.equal(a, b) for a, b in zip(before, learner.target.parameters(), strict=True))
    assert not all(
        torch.equal(a, b) for a, b in zip(before, learner.online.parameters(), strict=True)
    )
    learner.sync_target()
    for a, b in zip(learner.online.parameters(), learner.target.parameters(), strict=True):
        assert torch.equal(a, b)


def filled_replay(members: int, batch_size: int, obs_size: int = 5) -> PopulationReplay:
    """A replay of random transitions (some terminated, some charged)."""
    rng = np.random.default_rng(0)
    replay = PopulationReplay(200, obs_size, list(range(members)), batch_size)
    for _ in range(200):
        replay.add(
            rng.normal(size=(members, obs_size)),
            rng.integers(0, 6, members),
            rng.normal(size=members) * 5,
            rng.random(members) < 0.5,
            rng.normal(size=(members, obs_size)),
            rng.random(members) < 0.1,
        )
    return replay


@pytest.mark.parametrize(
    ("members", "batch_size", "hidden"),
    # (2, 7, [8, 12]): narrow hidden layers; (2, 4, []): one layer, computed transposed
    [(1, 32, [16, 16]), (3, 5, [16, 16]), (2, 7, [8, 12]), (2, 4, [])],
)
def test_the_hand_written_update_is_autograds_bit_for_bit(
    members: int, batch_size: int, hidden: list[int]
) -> None:
    # a big learning rate so that clipping, dead units and large TD errors all occur
    config = DDQNConfig(learning_rate=0.05, max_grad_norm=1.0)
    sizes, seeds = [5, *hidden, 6], list(range(members))
    ours, autograd = (
        PopulationLearner(sizes, seeds, config),
        PopulationLearner(sizes, seeds, config),
    )
    replay = filled_replay(members, batch_size)
    penalty = torch.linspace(0.0, 2.0, members)
    clipped = 0
    for step in range(40):
        batch = replay.sample()
        torch.testing.assert_close(
            ours.update(batch, penalty), reference_update(autograd, batch, penalty), rtol=0, atol=0
        )
        assert torch.equal(ours.grad_norms, autograd.grad_norms)
        clipped += int((ours.grad_norms > config.max_grad_norm).sum())
        if step % 10 == 9:
            ours.sync_target()
            autograd.sync_target()
    assert clipped > 0
    for a, b in zip(ours.online.parameters(), autograd.online.parameters(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(ours.optimizer.exp_avg, autograd.optimizer.exp_avg)


def test_subnormals_are_flushed_only_inside_the_update() -> None:
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush subnormals")
    tiny = torch.tensor([1e-39])  # subnormal in float32
    with denormals_flushed():
        assert (tiny * 1.0).item() == 0.0
    assert (tiny * 1.0).item() != 0.0
    learner = PopulationLearner([5, 8, 6], [0], DDQNConfig())
    learner.update(filled_replay(1, 4).sample(), torch.zeros(1))
    assert (tiny * 1.0).item() != 0.0  # the physics and pilots never run flushed


# -- configs ----------------------------------------------------------------------
def test_a_default_copilot_is_built_and_trained_as_the_reference_setup_says() -> None:
    # reference setup: 64x64 ReLU network, replay of 50k, batches of 32, first update at
    # step 1,000, target copied every 1,500 steps (see docs/reference-setup)
    run = RunConfig(pilot="noop", intervention=InterventionConfig("penalty", penalty=0.1))
    loop = TrainingLoop([run])
    sizes = [p.shape[-1] for name, p in loop.learner.online.named_parameters() if "bias" in name]
    assert sizes == [64, 64, 6]
    assert loop.replay.capacity == 50_000
    zeros = np.zeros(1)
    for _ in range(40):
        loop.replay.add(loop.obs, zeros.astype(np.int64), zeros, zeros, loop.obs, zeros > 0)
    assert loop.replay.sample().obs.shape[1] == 32
    config = loop.config
    assert config.learning_starts == 1_000 and config.target_update == 1_500


def test_epsilon_decays_linearly_over_the_exploration_fraction_then_stays() -> None:
    config = DDQNConfig()  # 1.0 -> 0.02 over the first 10%
    assert config.epsilon(0, 1000) == 1.0
    assert config.epsilon(50, 1000) == pytest.approx(0.51)
    assert config.epsilon(100, 1000) == pytest.approx(0.02)
    assert config.epsilon(999, 1000) == pytest.approx(0.02)


@pytest.mark.parametrize(
    ("field", "value"),
    [("gamma", 1.5), ("buffer_size", 0), ("hidden", ()), ("learning_starts", -1)],
)
def test_bad_ddqn_settings_name_the_field_and_value(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match="^" + re.escape(f"{field}: {value!r} is not allowed")):
        DDQNConfig(**{field: value})


def test_bad_run_settings_are_config_errors() -> None:
    penalty = InterventionConfig("penalty", penalty=0.1)
    with pytest.raises(ConfigError, match="seed: -1"):
        RunConfig(pilot="sensor", intervention=penalty, seed=-1)
    with pytest.raises(ConfigError, match="pilot: 'pilott'"):
        RunConfig(pilot="pilott", intervention=penalty)
    with pytest.raises(ConfigError, match="give both"):
        RunConfig(pilot=None, intervention=penalty)
    with pytest.raises(ConfigError, match="unknown run setting"):
        RunConfig.from_dict({"pilot": "sensor", "intervention": None, "color": "red"})


def test_run_config_round_trips_through_a_dict() -> None:
    run = RunConfig(
        pilot="noisy",
        intervention=InterventionConfig("adaptive", target_rate=0.3, dual_lr=0.05),
        seed=4,
        steps=123,
        pad="random",
        pilot_params={"p": 0.2},
        ddqn=DDQNConfig(hidden=(8,), batch_size=4),
    )
    assert RunConfig.from_dict(run.to_dict()) == run
    assert run.pilot == "noisy:p=0.2" and run.pilot_params == {}  # one name: the spec
    assert run.label == "noisy-p=0.2__adaptive-0.3-pid__random__s4"  # the default dual rule
