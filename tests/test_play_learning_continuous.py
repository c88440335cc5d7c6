"""Learning during play on the continuous lander: a SAC copilot's online learner and ``--learn``.

As ``test_play_learning.py`` does for Double DQN: the learner is tested without a
window on the fake continuous lander, the play loop with a scripted person under
SDL's dummy driver; the copilot is an untrained SAC model with tiny settings.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from play_helpers import (
    FAKE_EPISODE_LENGTH,
    fake_learner,
    fly_steps,
    learning_person,
    save_sac_copilot,
    weights_equal,
)

from iasa.errors import ConfigError
from iasa.learning.continuous_policy import DeterministicActorPolicy
from iasa.learning.online import (
    LEARNER_FILE,
    OnlineConfig,
    OnlineLearner,
    SACOnlineLearner,
    fly_episode,
    saved_models,
)
from iasa.models import STATE_NAMES, load_model
from iasa.play.app import PlayApp, PlayConfig
from iasa.play.session import load_session

EPISODE_LENGTH = FAKE_EPISODE_LENGTH
COPILOT = ["copilot_main", "copilot_lateral", "copilot_gate"]


@pytest.fixture(scope="module")
def copilot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained SAC penalty copilot (centre pad: 8 state + 2 command inputs)."""
    return save_sac_copilot(tmp_path_factory.mktemp("models") / "sac")


def stored(learner: OnlineLearner, name: str) -> np.ndarray:
    """A field of the learner's replay, ``[size, width]``."""
    return learner.replay.table[0, : learner.replay.size, learner.replay.columns[name]].numpy()


# -- the online learner, no window -----------------------------------------------------
def test_it_acts_deterministically_unless_epsilon_says_otherwise(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=1_000)  # no updates
    assert isinstance(learner, SACOnlineLearner)
    for episode in range(2):
        fly_episode(batch, learner, seed=episode, episode=episode)
    obs, actions = stored(learner, "obs"), stored(learner, "actions")
    deployed = DeterministicActorPolicy.from_models([load_model(copilot)])
    np.testing.assert_array_equal(actions, deployed(obs, obs[:, 8:]))  # tanh(mean)
    np.testing.assert_array_equal(stored(learner, "charged")[:, 0], actions[:, 2] > 0)
    explorer, batch = fake_learner(copilot, learning_starts=1_000, epsilon=1.0)
    fly_episode(batch, explorer, seed=0, episode=0)
    obs = stored(explorer, "obs")
    assert (np.abs(stored(explorer, "actions") - deployed(obs, obs[:, 8:])) > 1e-3).all()


def test_a_tolerance_copilots_gate_stays_the_rules_while_it_explores(tmp_path: Path) -> None:
    copilot = save_sac_copilot(tmp_path / "tolerance", "tolerance", alpha=0.3)
    learner, batch = fake_learner(copilot, learning_starts=4, epsilon=1.0)
    fly_episode(batch, learner, seed=0, episode=0)
    gates = stored(learner, "actions")[:, 2]
    assert set(gates.tolist()) == {-1.0, 1.0} and learner.updates > 0  # never the actor's
    assert not stored(learner, "charged").any()  # a tolerance copilot pays no penalty


@pytest.mark.parametrize("ratio", [0.5, 2.0])
def test_updates_follow_the_owed_ratio_without_a_deadline(copilot: Path, ratio: float) -> None:
    learner, batch = fake_learner(copilot, updates_per_step=ratio, learning_starts=4)
    before = learner.state()
    for episode in range(3):
        fly_episode(batch, learner, seed=episode, episode=episode)
    due = 3 * EPISODE_LENGTH - 4 + 1  # transitions stored once the replay held 4
    assert learner.updates == int(due * ratio) == float(learner.learner.actor_optimizer.steps)
    after = learner.state()
    assert not np.array_equal(before["log_alpha"], after["log_alpha"])
    assert not np.array_equal(
        before["q1_target.layers.0.weight"], after["q1_target.layers.0.weight"]
    )


def test_the_models_sac_settings_are_the_default(copilot: Path) -> None:
    learner, _ = fake_learner(copilot)
    sac = load_model(copilot).run.sac
    assert learner.settings == sac and learner.learner.config == sac
    assert learner.ratio == 1.0 / sac.train_freq and learner.learning_starts == sac.batch_size
    assert fake_learner(copilot, learning_rate=1e-4)[0].learner.actor_optimizer.lr == 1e-4


def test_a_deadline_defers_updates_without_dropping_them(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=1)
    fly_steps(learner, batch, 5, work=False)
    assert learner.work(deadline=time.perf_counter() - 1.0) == 0  # no time left this frame
    assert learner.owed == 4.0  # the fifth transition waits for its successor
    assert learner.work(None) == 4 and learner.updates == 4 and learner.owed == 0.0


def test_frozen_episodes_store_and_learn_nothing(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=1)
    before = learner.state()
    fly_steps(learner, batch, EPISODE_LENGTH, learning=False)
    assert not learner.end_episode(batch.observations())
    assert learner.replay.size == learner.updates == 0 and learner.learned_from == []
    assert weights_equal(before, learner.state())


def test_each_learning_episode_saves_a_changed_model_with_its_sidecar(
    copilot: Path, tmp_path: Path
) -> None:
    learner, batch = fake_learner(copilot, learning_starts=4)
    base = load_model(copilot)
    for episode in range(2):
        fly_episode(batch, learner, seed=episode, episode=episode)
        learner.save(tmp_path, episode)
    saved = saved_models(tmp_path)
    assert [p.name for p in saved] == ["model-0000", "model-0001"]
    assert not (saved[0] / LEARNER_FILE).exists() and (saved[1] / LEARNER_FILE).is_file()
    first, second = load_model(saved[0]), load_model(saved[1])
    assert second.actions == "continuous" and second.run == base.run
    assert second.layout == base.layout and second.meta["critic"] == base.meta["critic"]
    assert not weights_equal(first.state, base.state) and not weights_equal(
        second.state, first.state
    )
    assert weights_equal(second.state, learner.state())
    online = second.meta["online"]
    assert online["learned_from"] == [0, 1] and online["after_episode"] == 1
    assert online["updates"] == learner.updates and online["base_model"] == str(base.path)
    assert first.meta["online"]["learned_from"] == [0]


def test_a_saved_learner_resumes_to_identical_state(copilot: Path, tmp_path: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=4)
    for episode in range(2):
        fly_episode(batch, learner, seed=episode, episode=episode)
    learner.save(tmp_path, 1)
    base = load_model(copilot)

    def resumed() -> OnlineLearner:
        return OnlineLearner.resume(tmp_path, base, batch.rule, OnlineConfig(learning_starts=4))

    again = resumed()
    # the weights: actor, critics, target critics and log_alpha
    assert weights_equal(again.state(), learner.state())
    assert float(again.learner.alpha[0]) == float(learner.learner.alpha[0])
    assert (again.transitions, again.updates, again.learned_from) == (20, learner.updates, [0, 1])
    size = learner.replay.size
    assert again.replay.size == size == 20 and again.replay.position == learner.replay.position
    assert np.array_equal(again.replay.table[0, :size], learner.replay.table[0, :size])
    assert again.row_episodes[:size].tolist() == [0] * 10 + [1] * 10
    for name in ("actor_optimizer", "critic_optimizer", "alpha_optimizer"):
        ours, theirs = getattr(learner.learner, name), getattr(again.learner, name)
        assert np.array_equal(ours.exp_avg, theirs.exp_avg)
        assert np.array_equal(ours.exp_avg_sq, theirs.exp_avg_sq)
        assert float(ours.steps) == float(theirs.steps) == learner.updates
    # and it goes on learning, deterministically
    other = resumed()
    for going_on in (again, other):
        fly_episode(batch, going_on, seed=5, episode=2)
    assert again.updates == learner.updates + EPISODE_LENGTH
    assert weights_equal(again.state(), other.state())
    assert not weights_equal(again.state(), learner.state())


def test_settings_without_a_use_for_sac_are_refused(copilot: Path) -> None:
    with pytest.raises(ConfigError, match="target_update: a SAC copilot's target critics"):
        fake_learner(copilot, target_update=5)
    with pytest.raises(ConfigError, match="rehearsal: Double DQN copilots only"):
        fake_learner(copilot, rehearsal=100)


# -- the play loop (SDL's dummy driver) ---------------------------------------------------
def play(out: Path, copilot: Path, **config) -> PlayApp:
    settings = {"fps": 0, "end_pause": 0, "scale": 0.5, "max_episode_steps": 40, **config}
    app = PlayApp(PlayConfig(copilot=str(copilot), out=str(out), learn=True, **settings),
                  learning_person)  # fmt: skip
    app.run()
    return app


def test_a_learning_session_on_the_continuous_lander_saves_and_resumes(
    copilot: Path, tmp_path: Path
) -> None:
    out = tmp_path / "s"
    first = play(out, copilot, episodes=2)
    episodes, steps = load_session(out)
    assert first.actions == "continuous" and episodes["learning"].all()
    proposed = stored(first.learner, "actions")
    np.testing.assert_array_equal(proposed, steps[COPILOT].to_numpy(np.float32))
    saved = saved_models(out)
    assert [p.name for p in saved] == ["model-0000", "model-0001"]
    model = load_model(saved[-1])
    assert not weights_equal(model.state, load_model(copilot).state)
    assert weights_equal(model.state, first.learner.state())
    assert model.meta["online"]["transitions"] == len(steps) == first.learner.replay.size

    app = PlayApp(
        PlayConfig(copilot=str(copilot), out=str(out), learn=True, fps=0, end_pause=0,
                   scale=0.5, max_episode_steps=40, episodes=3),
        learning_person,
    )  # fmt: skip
    assert app.resumed and app.position == 2 and app.next_number == 2
    assert weights_equal(app.learner.state(), model.state)
    assert app.learner.updates == first.learner.updates == model.meta["online"]["updates"]
    app.run()
    episodes, steps = load_session(out)
    assert episodes["episode"].tolist() == [0, 1, 2]
    last = load_model(saved_models(out)[-1]).meta["online"]
    assert last["learned_from"] == [0, 1, 2] and last["transitions"] == len(steps)


def test_a_learning_protocol_flies_its_frozen_episodes_with_the_last_saved_model(
    copilot: Path, tmp_path: Path
) -> None:
    app = play(tmp_path / "s", copilot, protocol=1, seed=0)
    episodes, steps = load_session(tmp_path / "s")
    assert episodes["condition"].tolist() == ["solo", "assisted", "assisted"]
    assert episodes["learning"].tolist() == [False, True, False]
    saved = saved_models(tmp_path / "s")
    assert [p.name for p in saved] == ["model-0001"]  # after the learning episode only
    frozen = load_model(saved[-1])
    assert weights_equal(frozen.state, app.learner.state())  # nothing learned while frozen
    rows = steps[steps["episode"] == 2]
    pilot = rows[["pilot_main", "pilot_lateral"]].to_numpy(np.float32)
    observations = np.concatenate([rows[list(STATE_NAMES)].to_numpy(np.float32), pilot], axis=1)
    expected = DeterministicActorPolicy.from_models([frozen])(observations, pilot)
    np.testing.assert_allclose(rows[COPILOT].to_numpy(np.float32), expected, atol=1e-6)


def test_defer_closes_the_gate_in_learning_episodes(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=1_000, defer=1.0)
    fly_episode(batch, learner, seed=0, episode=0)
    assert (stored(learner, "actions")[:, 2] == -1.0).all()  # the person's command flown
    assert not stored(learner, "charged").any()
