"""A decomposed conditioned copilot: two value heads, the task's and the interventions'."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.ddqn import PopulationLearner, clip_grad_norm_per_member, denormals_flushed
from iasa.learning.network import StackedMLP, penalty_of
from iasa.learning.policy import PopulationPolicy
from iasa.learning.replay import Batch, PopulationReplay
from iasa.models import load_model, save_model

DECOMPOSED = InterventionConfig("penalty", penalty_range=(0.01, 100.0), decompose=True)


def lambda_inputs(rng: np.random.Generator, rows: tuple[int, ...], size: int) -> torch.Tensor:
    """Random inputs whose last number is a ``log10 lambda`` in the range."""
    x = rng.normal(size=(*rows, size)).astype(np.float32)
    x[..., -1] = rng.uniform(-2.0, 2.0, size=rows)
    return torch.from_numpy(x)


def test_forward_combines_the_heads_at_each_inputs_lambda() -> None:
    net = StackedMLP([5, 8, 12], [0, 1], decomposed=True)
    x = lambda_inputs(np.random.default_rng(0), (2, 4), 5)
    outputs = net.forward_layers(x, net.layers)
    q = net(x)
    assert q.shape == (2, 4, 6)
    lam = 10.0 ** x[..., -1:]
    torch.testing.assert_close(q, outputs[..., :6] - lam * outputs[..., 6:])
    # the same weights at a larger lambda value the interventions' head more
    x_high = x.clone()
    x_high[..., -1] = 2.0
    assert not torch.equal(net(x_high), q)


def reference_decomposed_update(
    learner: PopulationLearner, batch: Batch, penalty: torch.Tensor
) -> torch.Tensor:
    """The decomposed update written plainly with autograd, for comparison."""
    config, n = learner.config, 6
    with denormals_flushed():
        with torch.no_grad():
            lam = penalty.unsqueeze(2)
            online_next = learner.online.forward_layers(batch.next_obs, learner.online.layers)
            combined = online_next[..., :n] - lam * online_next[..., n:]
            a_star = combined.argmax(dim=2, keepdim=True)
            target_next = learner.target.forward_layers(batch.next_obs, learner.target.layers)
            continues = config.gamma * (1.0 - batch.terminated)
            t_task = batch.raw_rewards + continues * target_next[..., :n].gather(2, a_star)[..., 0]
            t_charged = batch.charged + continues * target_next[..., n:].gather(2, a_star)[..., 0]
        out = learner.online.forward_layers(batch.obs, learner.online.layers)
        actions = batch.actions.unsqueeze(2)
        q_task = out[..., :n].gather(2, actions)[..., 0]
        q_charged = out[..., n:].gather(2, actions)[..., 0]
        huber = torch.nn.functional.huber_loss
        losses = huber(q_task, t_task, reduction="none").mean(1) + huber(
            q_charged, t_charged, reduction="none"
        ).mean(1)
        learner.optimizer.zero_grad()
        losses.sum().backward()
        learner.grad_norms = clip_grad_norm_per_member(learner.params, config.max_grad_norm)
        learner.optimizer.step()
    return losses.detach()


def filled_replay(members: int, batch_size: int, obs_size: int = 5) -> PopulationReplay:
    rng = np.random.default_rng(1)
    replay = PopulationReplay(200, obs_size, list(range(members)), batch_size)
    for _ in range(200):
        obs = lambda_inputs(rng, (members,), obs_size).numpy()
        next_obs = rng.normal(size=(members, obs_size))
        next_obs[:, -1] = obs[:, -1]  # lambda stays for the episode
        replay.add(
            obs,
            rng.integers(0, 6, members),
            rng.normal(size=members) * 5,
            rng.random(members) < 0.5,
            next_obs,
            rng.random(members) < 0.1,
        )
    return replay


@pytest.mark.parametrize(("members", "batch_size"), [(1, 16), (3, 5)])
def test_the_decomposed_update_is_the_two_heads_double_dqn(members: int, batch_size: int) -> None:
    config = DDQNConfig(learning_rate=0.01, max_grad_norm=1.0)
    sizes, seeds = [5, 16, 16, 12], list(range(members))
    ours = PopulationLearner(sizes, seeds, config, decomposed=True)
    plain = PopulationLearner(sizes, seeds, config, decomposed=True)
    replay = filled_replay(members, batch_size)
    for step in range(30):
        batch = replay.sample()
        penalty = penalty_of(batch.obs)[..., 0]
        torch.testing.assert_close(
            ours.update(batch, penalty), reference_decomposed_update(plain, batch, penalty)
        )
        if step % 10 == 9:
            ours.sync_target()
            plain.sync_target()
    for a, b in zip(ours.online.parameters(), plain.online.parameters(), strict=True):
        torch.testing.assert_close(a, b)


def test_each_head_learns_its_own_part_of_the_reward() -> None:
    """Terminal transitions of reward 3 charged 1 at one state: the task's head goes to 3,
    the interventions' head to 1, so the combined value is 3 - lambda whatever lambda."""
    config = DDQNConfig(learning_rate=0.01)
    learner = PopulationLearner([3, 16, 12], [0], config, decomposed=True)
    obs = torch.tensor([[[1.0, 0.0, 0.0]] * 8])  # log10 lambda 0: lambda 1
    batch = Batch(
        obs=obs,
        actions=torch.full((1, 8), 2, dtype=torch.int64),
        raw_rewards=torch.full((1, 8), 3.0),
        charged=torch.ones(1, 8),
        next_obs=obs,
        terminated=torch.ones(1, 8),
    )
    for _ in range(1500):
        learner.update(batch, torch.ones(1, 8))
    with torch.no_grad():
        out = learner.online.forward_layers(obs[:, :1], learner.online.layers)[0, 0]
    assert abs(float(out[2]) - 3.0) < 0.05 and abs(float(out[8]) - 1.0) < 0.05
    at_100 = torch.tensor([[[1.0, 0.0, 2.0]]])  # the same state, lambda 100
    with torch.no_grad():
        q = float(learner.online(at_100)[0, 0, 2])
        heads = learner.online.forward_layers(at_100, learner.online.layers)[0, 0]
    assert abs(q - (float(heads[2]) - 100.0 * float(heads[8]))) < 1e-3


def test_decompose_is_a_conditioned_flag_with_clear_errors() -> None:
    assert DECOMPOSED.value_heads == 2 and DECOMPOSED.label == "penalty-0.01to100-decompose"
    assert InterventionConfig("penalty", penalty_range=(0.1, 1.0)).value_heads == 1
    with pytest.raises(ConfigError, match=r"decompose.*penalty_range"):
        InterventionConfig("penalty", penalty=0.5, decompose=True)
    with pytest.raises(ConfigError, match="normalise and decompose"):
        InterventionConfig("penalty", penalty_range=(0.1, 1.0), decompose=True, normalise=True)
    with pytest.raises(ConfigError, match="decompose: True is for Double DQN copilots"):
        RunConfig(pilot="laggy", intervention=DECOMPOSED, actions="continuous")
    round_trip = InterventionConfig.from_dict(DECOMPOSED.to_dict())
    assert round_trip == DECOMPOSED


def test_decomposed_copilots_train_apart_from_plain_ones() -> None:
    plain = InterventionConfig("penalty", penalty_range=(0.01, 100.0))
    runs = [RunConfig(pilot="laggy", intervention=i, steps=10) for i in (plain, DECOMPOSED)]
    assert runs[0].population_key() != runs[1].population_key()
    assert runs[1].value_heads == 2 and runs[0].value_heads == 1


def test_a_saved_decomposed_copilot_acts_on_its_combined_values(tmp_path: Path) -> None:
    run = RunConfig(pilot="noop", intervention=DECOMPOSED)
    net = StackedMLP([15, 8, 12], [3], decomposed=True)
    model = load_model(save_model(tmp_path / "m", run, net.member_state(0), 1.0))
    assert model.meta["network"]["sizes"] == [15, 8, 12]
    obs = lambda_inputs(np.random.default_rng(2), (7,), 15).numpy()
    policy = PopulationPolicy.from_models([model], envs_per_member=7)
    with torch.no_grad():
        expected = net(torch.from_numpy(obs)[None])[0].numpy()
    np.testing.assert_array_equal(policy.q_values(obs), expected)
    one_head = StackedMLP([15, 8, 6], [3]).member_state(0)
    with pytest.raises(ConfigError, match="two value heads"):
        load_model(save_model(tmp_path / "bad", run, one_head, 1.0))
