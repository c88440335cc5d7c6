"""The online learner's own settings (:class:`iasa.learning.online.OnlineConfig`): learning
rate, target copies and exploration in learning episodes, on the fake lander."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from play_helpers import FAKE_EPISODE_LENGTH, fake_learner, fly_steps, save_random_copilot

from iasa.errors import ConfigError
from iasa.learning.online import OnlineConfig, OnlineLearner, fly_episode
from iasa.models import load_model

EPISODE_LENGTH = FAKE_EPISODE_LENGTH


@pytest.fixture(scope="module")
def copilot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained penalty copilot (centre pad: 8 state + 6 one-hot inputs)."""
    return save_random_copilot(tmp_path_factory.mktemp("models") / "penalty", "penalty")


def state_equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def greedy_replayed(learner: OnlineLearner, copilot: Path) -> np.ndarray:
    """Whether each stored action is what the copilot, untrained further, proposes."""
    n = learner.replay.size
    obs = learner.replay.obs[0, :n].numpy()
    fresh, _ = fake_learner(copilot)
    return learner.replay.actions[0, :n].numpy().astype(int) == one_by_one(fresh.greedy, obs)


def one_by_one(policy, obs: np.ndarray) -> np.ndarray:
    """``policy``'s actions on each observation alone (it acts on one lander)."""
    pilot = obs[:, 8:14].argmax(axis=1)
    return np.array([policy(obs[i : i + 1], pilot[i : i + 1])[0] for i in range(len(obs))])


def test_the_learning_rate_and_target_copies_default_to_the_models(copilot: Path) -> None:
    ddqn = load_model(copilot).run.ddqn
    learner, _ = fake_learner(copilot)
    assert learner.learner.optimizer.lr == ddqn.learning_rate
    assert learner.target_every == ddqn.target_update  # one update per step
    tuned, _ = fake_learner(copilot, learning_rate=1e-4, target_update=7)
    assert tuned.learner.optimizer.lr == 1e-4 and tuned.target_every == 7


def test_the_target_network_is_copied_every_target_update_updates(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=1, target_update=4)
    online, target = learner.learner.online, learner.learner.target
    copies = []

    def after(made: int) -> None:
        if made:
            copies.append(state_equal(online.member_state(0), target.member_state(0)))

    fly_steps(learner, batch, EPISODE_LENGTH, after=after)
    assert copies == [(k + 1) % 4 == 0 for k in range(EPISODE_LENGTH - 1)]


def test_epsilon_explores_in_learning_episodes_only(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, epsilon=1.0, learning_starts=1_000)
    for episode in range(5):
        fly_episode(batch, learner, seed=episode, episode=episode)
    assert (~greedy_replayed(learner, copilot)).sum() > 20  # random: 5 in 6 differ
    learner.start_episode(5, learning=False)
    obs = learner.replay.obs[0, :50].numpy()
    assert np.array_equal(one_by_one(learner.policy, obs), one_by_one(learner.greedy, obs))
    greedy, batch = fake_learner(copilot, learning_starts=1_000)  # epsilon 0: never explores
    for episode in range(5):
        fly_episode(batch, greedy, seed=episode, episode=episode)
    assert greedy_replayed(greedy, copilot).all()


def test_a_small_epsilon_explores_about_that_often(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, epsilon=0.25, learning_starts=1_000)
    for episode in range(40):
        fly_episode(batch, learner, seed=episode, episode=episode)
    random_share = (~greedy_replayed(learner, copilot)).mean() * 6 / 5  # 1 in 6 agree
    assert 0.15 < random_share < 0.35


def test_learning_with_exploration_is_deterministic_per_seed(copilot: Path) -> None:
    def session(seed: int) -> OnlineLearner:
        learner, batch = fake_learner(
            copilot, seed=seed, epsilon=0.3, learning_starts=4, learning_rate=3e-4, target_update=5
        )
        for episode in range(3):
            fly_episode(batch, learner, seed=episode, episode=episode)
        return learner

    first, again, other = session(0), session(0), session(1)
    assert state_equal(first.state(), again.state())
    size = first.replay.size
    assert np.array_equal(first.replay.table[0, :size], again.replay.table[0, :size])
    assert not np.array_equal(first.replay.actions[0, :size], other.replay.actions[0, :size])


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("epsilon", 1.5, "epsilon: 1.5 is not allowed"),
        ("epsilon", -0.1, "epsilon: -0.1 is not allowed"),
        ("target_update", 0, "target_update: 0 is not allowed"),
        ("target_update", 2.5, "target_update: 2.5 is not allowed"),
        ("learning_rate", 0.0, "learning_rate: 0.0 is not allowed"),
    ],
)
def test_bad_settings_are_refused(field: str, value: float, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        OnlineConfig(**{field: value})


def test_rehearsal_fills_the_replay_with_the_copilots_training_flight(copilot: Path) -> None:
    learner, _ = fake_learner(copilot, rehearsal=200)
    replay, envs = learner.replay, 8  # rows of 8 landers flown side by side
    assert replay.size == 200 and learner.transitions == 0 and learner.learned_from == []
    assert (learner.row_episodes[:200] == -1).all()
    obs, next_obs = replay.obs[0, :200].numpy(), replay.next_obs[0, :200].numpy()
    ended = replay.terminated[0, :200].numpy() > 0
    assert len(np.unique(obs[:, 1])) > 100  # the real lander's heights, not the fake's
    # s' is the same lander's next s, except where its episode ended (and it was reset)
    moved_on = np.abs(next_obs[:-envs] - obs[envs:]).max(axis=1) > 0
    assert np.array_equal(moved_on, ended[:-envs])
    pilot = obs[:, 8:14].argmax(axis=1)
    actions = replay.actions[0, :200].numpy().astype(int)
    assert np.array_equal(replay.charged[0, :200].numpy(), actions != pilot)
    again, _ = fake_learner(copilot, rehearsal=200)
    assert np.array_equal(again.replay.table[0, :200], replay.table[0, :200])


def test_rehearsed_learning_starts_at_once_and_resumes_without_rehearsing(
    copilot: Path, tmp_path: Path
) -> None:
    learner, batch = fake_learner(copilot, rehearsal=40)  # more than a batch (32)
    fly_episode(batch, learner, seed=0, episode=0)
    assert learner.updates == EPISODE_LENGTH and learner.replay.size == 40 + EPISODE_LENGTH
    learner.save(tmp_path, 0)
    base = load_model(copilot)
    resumed = OnlineLearner.resume(tmp_path, base, batch.rule, OnlineConfig(rehearsal=40))
    size = learner.replay.size
    assert resumed.replay.size == size
    assert np.array_equal(resumed.replay.table[0, :size], learner.replay.table[0, :size])
    assert resumed.row_episodes[:size].tolist() == [-1] * 40 + [0] * EPISODE_LENGTH


def test_defer_proposes_the_persons_action_in_learning_episodes_only(copilot: Path) -> None:
    """``defer``: the copilot proposes the person's own action (no intervention, nothing
    charged) on that share of learning steps, so its replay holds what deferring to this
    person is worth; frozen episodes fly greedily."""
    learner, batch = fake_learner(copilot, defer=1.0, learning_starts=1_000)
    for episode in range(3):
        fly_episode(batch, learner, seed=episode, episode=episode)
    n = learner.replay.size
    pilot = learner.replay.obs[0, :n, 8:14].numpy().argmax(axis=1)
    assert np.array_equal(learner.replay.actions[0, :n].numpy().astype(int), pilot)
    assert not learner.replay.charged[0, :n].numpy().any()
    learner.start_episode(3, learning=False)
    obs = learner.replay.obs[0, :20].numpy()
    assert np.array_equal(one_by_one(learner.policy, obs), one_by_one(learner.greedy, obs))
    half, batch = fake_learner(copilot, defer=0.5, learning_starts=1_000)
    for episode in range(20):
        fly_episode(batch, half, seed=episode, episode=episode)
    n = half.replay.size
    pilot = half.replay.obs[0, :n, 8:14].numpy().argmax(axis=1)
    agrees = half.replay.actions[0, :n].numpy().astype(int) == pilot
    assert 0.4 < agrees.mean() < 0.8  # half deferred, and the greedy choice agrees sometimes
    with pytest.raises(ConfigError, match=r"defer: 1\.5 is not allowed"):
        OnlineConfig(defer=1.5)


def test_a_learning_penalty_changes_only_the_lambda_learned_with(
    copilot: Path, tmp_path: Path
) -> None:
    """``penalty``: the reward learned from is ``raw - penalty * charged`` with that lambda
    (the rule it flies with keeps its own)."""

    def session(**config) -> OnlineLearner:
        learner, batch = fake_learner(copilot, learning_starts=4, **config)
        for episode in range(3):
            fly_episode(batch, learner, seed=episode, episode=episode)
        return learner

    plain, same, lower = session(), session(penalty=0.5), session(penalty=0.0)
    assert np.array_equal(same.learning_penalty, plain.rule.penalty)  # the rule's: 0.5
    assert np.array_equal(lower.learning_penalty, np.zeros(1)) and lower.rule.penalty[0] == 0.5
    assert plain.replay.charged[0, : plain.replay.size].numpy().any()  # something to charge
    assert state_equal(plain.state(), same.state())
    assert not state_equal(plain.state(), lower.state())
    tolerance = save_random_copilot(tmp_path / "tolerance", "tolerance")
    with pytest.raises(ConfigError, match="a learning penalty is for penalty and adaptive"):
        fake_learner(tolerance, penalty=0.1)
    with pytest.raises(ConfigError, match=r"penalty: -1\.0 is not allowed"):
        OnlineConfig(penalty=-1.0)
