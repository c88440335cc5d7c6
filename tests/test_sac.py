"""Population SAC on hand-made inputs: targets, temperature, squashing, member independence."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch
from stable_baselines3 import SAC

import iasa  # noqa: F401  (registers iasa/CopilotLunarLanderContinuous-v0)
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.learning.continuous_replay import ContinuousReplay
from iasa.learning.replay import Batch
from iasa.learning.sac import (
    HALF_LOG_TWO_PI,
    SQUASH_EPSILON,
    MemberDraws,
    PopulationSAC,
    SACConfig,
    soft_q_targets,
    squashed_gaussian,
    temperature_loss,
)
from iasa.learning.sac_training import SAC_CURVE_COLUMNS, train_sac_population

OBS, ACTIONS = 4, 3
SMALL = SACConfig(hidden=(16, 16), learning_rate=1e-2, batch_size=8)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# -- critic targets ------------------------------------------------------------------
def test_soft_target_is_min_of_twins_minus_alpha_log_prob_and_terminals_do_not_bootstrap() -> None:
    # two members, three transitions; Q1 is the smaller in some rows, Q2 in others
    next_values = torch.tensor(
        [[[4.0, 1.0, 9.0], [2.0, 3.0, 8.0]], [[-1.0, 6.0, 0.5], [5.0, -2.0, 0.25]]]
    )
    next_log_probs = torch.tensor([[-1.0, 2.0, 0.5], [4.0, -3.0, 1.0]])
    alpha = torch.tensor([0.5, 0.25])
    rewards = torch.tensor([[1.0, -2.0, 3.0], [0.0, 1.5, -1.0]])
    terminated = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    targets = soft_q_targets(next_values, next_log_probs, alpha, rewards, terminated, gamma=0.5)
    # member 0 (alpha 0.5): min(4, 2) = 2 -> 1 + 0.5 * (2 + 0.5) = 2.25
    #   terminated -> -2;  min(9, 8) = 8 -> 3 + 0.5 * (8 - 0.25) = 6.875
    # member 1 (alpha 0.25): min(-1, 5) = -1 -> 0 + 0.5 * (-1 - 1) = -1
    #   min(6, -2) = -2 -> 1.5 + 0.5 * (-2 + 0.75) = 0.875;  terminated -> -1
    expected = torch.tensor([[2.25, -2.0, 6.875], [-1.0, 0.875, -1.0]])
    torch.testing.assert_close(targets, expected, rtol=0, atol=0)


def linear_learner(gamma: float) -> PopulationSAC:
    """Two members without hidden layers: an actor with mean 0 and log-std 0 whatever
    the state, and critics ``Q1(s, a) = 2 s_0``, ``Q2(s, a) = s_1 + 1`` (target copies)."""
    learner = PopulationSAC(2, 1, [0, 1], SACConfig(hidden=(), gamma=gamma, initial_alpha=0.5))
    with torch.no_grad():
        learner.actor.weights[0].zero_()
        learner.actor.biases[0].zero_()
        weights = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]]).repeat(2, 1)
        learner.critic_target.weights[0].copy_(weights[:, :, None])
        learner.critic_target.biases[0].copy_(torch.tensor([0.0, 1.0]).repeat(2)[:, None, None])
    return learner


def test_learners_critic_target_follows_a_hand_computation() -> None:
    learner = linear_learner(gamma=0.9)
    next_obs = torch.tensor([[[1.0, 5.0], [3.0, 0.0]], [[-1.0, -4.0], [0.5, 0.5]]])
    batch = Batch(
        obs=torch.zeros(2, 2, 2),  # Q(s) must not enter the target
        actions=torch.zeros(2, 2, 1),
        raw_rewards=torch.tensor([[1.0, 2.0], [-1.0, 0.0]]),
        charged=torch.tensor([[1.0, 0.0], [1.0, 1.0]]),
        next_obs=next_obs,
        terminated=torch.tensor([[0.0, 0.0], [1.0, 0.0]]),
    )
    penalty = torch.tensor([0.5, 2.0])
    noise = torch.zeros(2, 2, 1)  # a' = tanh(0) = 0
    targets = learner.critic_targets(batch, penalty, noise).numpy()
    log_prob = -HALF_LOG_TWO_PI - math.log(1.0 + SQUASH_EPSILON)  # one component, u = 0
    q1 = 2.0 * next_obs[..., 0].numpy()
    q2 = next_obs[..., 1].numpy() + 1.0
    rewards = batch.raw_rewards.numpy() - penalty.numpy()[:, None] * batch.charged.numpy()
    soft = np.minimum(q1, q2) - 0.5 * log_prob
    expected = rewards + 0.9 * (1.0 - batch.terminated.numpy()) * soft
    np.testing.assert_allclose(targets, expected, rtol=1e-6)
    assert targets[1, 0] == pytest.approx(-3.0)  # terminated: r - lambda only
    per_transition = learner.critic_targets(batch, torch.tensor([[0.5, 0.0], [2.0, 2.0]]), noise)
    np.testing.assert_allclose(per_transition[0, 1].item(), expected[0, 1] + 0.0, rtol=1e-6)
    np.testing.assert_allclose(per_transition[0, 0].item(), expected[0, 0], rtol=1e-6)


# -- temperature ---------------------------------------------------------------------
def test_temperature_falls_above_the_target_entropy_and_rises_below_it() -> None:
    learner = PopulationSAC(OBS, ACTIONS, [0, 1], SACConfig(learning_rate=0.1))
    target = learner.target_entropy
    assert target == -3.0
    # member 0: entropy -log pi = 10 > 3 (too random: lower alpha); member 1: -5 < 3
    log_probs = torch.tensor([[-10.0] * 4, [5.0] * 4])
    loss = temperature_loss(learner.log_alpha, log_probs, target)
    torch.testing.assert_close(loss, -learner.log_alpha.detach() * torch.tensor([-13.0, 2.0]))
    before = learner.log_alpha.detach().clone()
    learner._step(learner.alpha_optimizer, loss, [learner.log_alpha])
    moved = learner.log_alpha.detach() - before
    assert moved[0] < 0 < moved[1]
    assert torch.allclose(moved.abs(), torch.tensor([0.1, 0.1]))  # Adam's first step: lr
    assert not log_probs.requires_grad


# -- actions -----------------------------------------------------------------------
def test_actions_stay_in_bounds_and_log_probs_stay_finite_when_saturated() -> None:
    learner = PopulationSAC(OBS, ACTIONS, [0, 1, 2], SMALL)
    with torch.no_grad():  # huge means: tanh rounds to exactly +-1
        learner.actor.weights[-1].mul_(1e4)
    obs = torch.randn(3, 50, OBS, generator=torch.Generator().manual_seed(0)) * 5
    for deterministic in (False, True):
        actions = learner.act(obs, deterministic=deterministic)
        assert actions.shape == (3, 50, ACTIONS)
        assert actions.abs().max() <= 1.0
    assert (learner.act(obs).abs() == 1.0).any()
    head = learner.actor(obs)
    actions, log_probs = squashed_gaussian(head, torch.randn(3, 50, ACTIONS) * 10)
    assert actions.abs().max() <= 1.0 and torch.isfinite(log_probs).all()


def test_deterministic_action_is_tanh_of_the_mean() -> None:
    learner = PopulationSAC(OBS, ACTIONS, [0, 1], SMALL)
    obs = torch.randn(2, 7, OBS, generator=torch.Generator().manual_seed(1))
    expected = torch.tanh(learner.actor(obs)[..., :ACTIONS]).detach()
    torch.testing.assert_close(learner.act(obs, deterministic=True), expected)
    noisy = learner.act(obs, noise=torch.zeros(2, 7, ACTIONS))
    torch.testing.assert_close(noisy, expected)


# -- member independence -----------------------------------------------------------
def filled_replay(seeds: list[int], batch_size: int, data_of: list[int]) -> ContinuousReplay:
    """A replay whose member ``i`` holds the random transitions of data stream ``data_of[i]``."""
    replay = ContinuousReplay(300, OBS, ACTIONS, seeds, batch_size)
    streams = [np.random.default_rng(k) for k in data_of]
    for _ in range(300):
        rows = [
            (
                rng.normal(size=OBS),
                rng.uniform(-1, 1, ACTIONS),
                rng.normal() * 5,
                rng.random() < 0.5,
                rng.normal(size=OBS),
                rng.random() < 0.1,
            )
            for rng in streams
        ]
        replay.add(*(np.array(column) for column in zip(*rows, strict=True)))
    return replay


@pytest.mark.parametrize("batch_size", [5, 64])
def test_a_member_updates_bit_for_bit_as_it_would_alone(batch_size: int) -> None:
    config = SACConfig(hidden=(16, 16), learning_rate=1e-2, batch_size=batch_size, tau=0.1)
    alone = PopulationSAC(OBS, ACTIONS, [7], config)
    together = PopulationSAC(OBS, ACTIONS, [3, 7, 11], config)
    solo_replay = filled_replay([7], batch_size, data_of=[1])
    crowd_replay = filled_replay([3, 7, 11], batch_size, data_of=[0, 1, 2])
    obs = torch.randn(3, 1, OBS, generator=torch.Generator().manual_seed(2))
    for _ in range(12):
        solo = alone.update(solo_replay.sample(), torch.tensor([0.3]))
        crowd = together.update(crowd_replay.sample(), torch.tensor([1.0, 0.3, 0.0]))
        for name, values in solo.items():
            assert torch.equal(crowd[name][1:2], values), name
        assert torch.equal(together.act(obs)[1:2], alone.act(obs[1:2]))  # exploration noise
    mine, theirs = together.member_state(1), alone.member_state(0)
    assert mine.keys() == theirs.keys()
    for name, value in theirs.items():
        np.testing.assert_array_equal(mine[name], value, err_msg=name)
    assert not np.array_equal(
        together.member_state(0)["actor.layers.0.weight"], mine["actor.layers.0.weight"]
    )
    assert not np.array_equal(mine["q1_target.layers.0.weight"], mine["q1.layers.0.weight"])


def test_a_members_draws_depend_only_on_its_seed_not_on_how_they_are_asked_for() -> None:
    alone, together = MemberDraws([7], "sac-explore"), MemberDraws([3, 7], "sac-explore")
    # 70_000 values cross the pre-drawn chunk (65_536) in both; asked for in different pieces
    solo = torch.cat([alone.draw(40_000), alone.draw(30_000)], dim=1)
    crowd = torch.cat([together.draw(3) for _ in range(10)] + [together.draw(69_970)], dim=1)
    assert torch.equal(crowd[1:2], solo)
    assert not torch.equal(crowd[0:1], solo)
    uniform = MemberDraws([7], "sac-warmup", kind="uniform").draw(1000)
    assert uniform.min() >= -1.0 and uniform.max() < 1.0


def test_member_state_round_trip_gives_identical_actions_and_values() -> None:
    trained = PopulationSAC(OBS, ACTIONS, [4, 8], SMALL)
    replay = filled_replay([4, 8], 8, data_of=[0, 1])
    for _ in range(3):
        trained.update(replay.sample(), torch.zeros(2))
    fresh = PopulationSAC(OBS, ACTIONS, [0, 0], SMALL)
    fresh.load_member_state(0, trained.member_state(1))
    obs = torch.randn(1, 6, OBS, generator=torch.Generator().manual_seed(3)).expand(2, 6, OBS)
    actions = torch.rand(1, 6, ACTIONS).expand(2, 6, ACTIONS)
    assert torch.equal(fresh.act(obs, True)[0], trained.act(obs, True)[1])
    for critic in ("critic", "critic_target"):
        ours = fresh.twin_values(getattr(fresh, critic), obs, actions)[0]
        theirs = trained.twin_values(getattr(trained, critic), obs, actions)[1]
        assert torch.equal(ours, theirs)
    assert torch.equal(fresh.alpha[0], trained.alpha[1])


def test_target_critics_move_by_polyak_averaging() -> None:
    learner = PopulationSAC(OBS, ACTIONS, [0], SACConfig(hidden=(8,), tau=0.25, batch_size=8))
    before = learner.target_values.clone()
    learner.update(filled_replay([0], 8, data_of=[0]).sample(), torch.zeros(1))
    expected = 0.75 * before + 0.25 * learner.critic_optimizer.values
    torch.testing.assert_close(learner.target_values, expected)
    assert not torch.equal(learner.target_values, before)


# -- replay and config -------------------------------------------------------------
def test_continuous_replay_keeps_action_vectors_and_samples_only_stored_rows() -> None:
    replay = ContinuousReplay(4, 2, 3, [0], batch_size=32)
    for t in range(6):  # wraps: rows 2..5 remain
        replay.add(
            np.full((1, 2), t),
            np.array([[t, -t, 0.5]]),
            [t],
            [t % 2],
            np.full((1, 2), t + 0.5),
            [t == 5],
        )
    batch = replay.sample()
    tags = batch.obs[0, :, 0]
    assert set(tags.tolist()) <= {2.0, 3.0, 4.0, 5.0}
    assert torch.equal(batch.actions[0], torch.stack([tags, -tags, torch.full_like(tags, 0.5)], 1))
    assert torch.equal(batch.raw_rewards[0], tags) and torch.equal(batch.charged[0], tags % 2)
    assert torch.equal(batch.next_obs[0, :, 1], tags + 0.5)
    assert torch.equal(batch.terminated[0], (tags == 5).float())


@pytest.mark.parametrize(
    ("field", "value"),
    [("tau", 0.0), ("hidden", [0]), ("batch_size", 0), ("gamma", 1.5), ("initial_alpha", -1.0)],
)
def test_bad_sac_settings_are_refused_by_name(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"^{field}: "):
        SACConfig(**{field: value})


# -- training --------------------------------------------------------------------
def short_training(penalties: list[float], seeds: list[int], progress=None) -> list:
    config = SACConfig(hidden=(16, 16), batch_size=16, learning_starts=150, buffer_size=1000)
    interventions = [InterventionConfig("penalty", penalty=p) for p in penalties]
    return train_sac_population(
        config, interventions, seeds, steps=400, pilot="laggy", progress=progress
    )


def test_short_training_on_the_lander_gives_finite_weights_and_a_curve() -> None:
    reports: list[dict] = []
    results = short_training([0.1, 1.0], [0, 1], progress=reports.append)
    (report,) = reports  # 400 steps: one report, at the end
    rows = pd.concat([r.curve for r in results])  # under 20 episodes: all are the latest
    assert (report["step"], report["steps"], report["members"]) == (400, 400, 2)
    assert report["penalty"] == pytest.approx(0.55)
    assert set(report) == {"step", "steps", "resumed_from", "members", "return",
                           "intervention_rate", "penalty", "alpha"}  # fmt: skip
    assert report["resumed_from"] == 0  # a training from the start
    assert 0 < len(rows) <= 20
    for key in ("return", "intervention_rate", "alpha"):
        assert report[key] == pytest.approx(rows[key].mean()), key
    for result in results:
        assert all(np.isfinite(value).all() for value in result.state.values())
        assert list(result.curve.columns) == list(SAC_CURVE_COLUMNS)
        assert len(result.curve) >= 1 and result.curve["steps"].min() >= 1
    assert results[1].penalty == 1.0
    solo = short_training([1.0], [1])[0]  # the member trains as it would alone
    for name, value in solo.state.items():
        np.testing.assert_array_equal(results[1].state[name], value, err_msg=name)
    assert solo.curve.equals(results[1].curve)


def test_adaptive_sac_moves_lambda_on_greedy_gates_and_trains_beside_a_penalty_copilot() -> None:
    config = SACConfig(hidden=(16, 16), batch_size=16, learning_starts=150, buffer_size=1000)
    adaptive = InterventionConfig("adaptive", target_rate=0.1, dual="paper", dual_lr=0.01)
    penalty = InterventionConfig("penalty", penalty=0.5)
    together = train_sac_population(config, [penalty, adaptive], [0, 1], steps=400, pilot="noop")
    for index, (intervention, seed) in enumerate([(penalty, 0), (adaptive, 1)]):
        alone = train_sac_population(config, [intervention], [seed], steps=400, pilot="noop")[0]
        for name, value in alone.state.items():  # each trains as it would alone
            np.testing.assert_array_equal(together[index].state[name], value, err_msg=name)
        assert alone.curve.equals(together[index].curve)
    assert together[0].penalty == 0.5
    curve = together[1].curve
    assert curve["greedy_rate"].between(0, 1).all()
    # the paper's rule: lambda += lr * (executed - target) every step, floored at 0
    assert together[1].penalty != adaptive.initial_penalty
    assert together[1].penalty >= 0.0 and curve["interventions"].sum() > 0


def test_sb3_sac_learns_briefly_on_the_registered_continuous_copilot_env() -> None:
    env = gym.make(
        "iasa/CopilotLunarLanderContinuous-v0", pilot="laggy", method="penalty", penalty=0.1
    )
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=100,
        batch_size=32,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        device="cpu",
    )
    model.learn(300)
    assert model.replay_buffer.size() == 300 and model.num_timesteps == 300
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (3,) and np.abs(action).max() <= 1.0
    env.step(action)


def test_the_output_layers_rows_first_gradient_changes_no_bit() -> None:
    """Autograd through a StackedMLP whose narrow output layer is computed transposed: the
    gradient is made contiguous before the ReLU's (for speed); every gradient is the one
    of the plain composition, bit for bit, and the forward is unchanged."""
    from iasa.learning.network import StackedMLP, affine

    net = StackedMLP([13, 32, 32, 1], seeds=list(range(6)))
    assert net.transposed_output
    x = torch.randn(6, 64, 13, generator=torch.Generator().manual_seed(0))

    def plain(x: torch.Tensor) -> torch.Tensor:
        *hidden, (weight, bias) = net.layers
        for w, b in hidden:
            x = torch.relu(affine(x, w, b))
        return affine(x, weight, bias, transposed=True)

    grads = []
    for forward in (net.forward, plain):
        net.zero_grad()
        inputs = x.clone().requires_grad_(True)
        out = forward(inputs)
        (out * out).sum().backward()
        grads.append([inputs.grad, *(p.grad.clone() for p in net.parameters())])
        assert torch.equal(out, plain(x))
    for ours, reference in zip(*grads, strict=True):
        assert torch.equal(ours, reference)

    def nodes(fn: object) -> set[str]:  # the names of every node of an autograd graph
        names, seen, todo = set(), set(), [fn]
        while todo:
            node = todo.pop()
            if node is not None and id(node) not in seen:
                seen.add(id(node))
                names.add(type(node).__name__)
                todo += [n for n, _ in node.next_functions]
        return names

    learning = net.forward(x.clone().requires_grad_(True))
    assert "_RowsFirstGradientBackward" in nodes(learning.grad_fn)  # applied when learning
    with torch.no_grad():
        assert torch.equal(net.forward(x), plain(x))  # acting: no autograd, nothing added
