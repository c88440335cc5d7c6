"""Learning during play (``iasa play --learn``): the online learner, saving, kills, resuming.

The learner is tested without a window on the fake lander; the play loop with
a scripted person under SDL's dummy driver and, for the kill and the resume,
in a real window under Xvfb (skipped only when Xvfb is absent).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import typer
from fake_lander import FakeLander, cycling_pilot
from play_helpers import (
    FAKE_EPISODE_LENGTH,
    fake_learner,
    fly_steps,
    kill_mid_episode,
    learning_person,
    save_random_copilot,
    save_sac_copilot,
    weights_equal,
    xvfb_server,
)
from typer.testing import CliRunner

from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError
from iasa.learning.online import (
    LEARNER_FILE,
    OnlineConfig,
    OnlineLearner,
    fly_episode,
    saved_models,
)
from iasa.models import load_model
from iasa.play.app import PlayApp, PlayConfig
from iasa.play.commands import register
from iasa.play.keyboard import action_from_controls
from iasa.play.protocol import protocol_plan
from iasa.play.session import load_session, read_meta, summarize_session

TESTS = Path(__file__).parent
SRC = TESTS.parent / "src"
EPISODE_LENGTH = FAKE_EPISODE_LENGTH


@pytest.fixture(scope="module")
def copilot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained penalty copilot (centre pad: 8 state + 6 one-hot inputs)."""
    return save_random_copilot(tmp_path_factory.mktemp("models") / "penalty", "penalty")


# -- the online learner, no window -----------------------------------------------------
def test_transitions_go_to_replay_as_flown(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=1_000)
    lander = batch.landers[0]
    for episode in range(3):
        fly_episode(batch, learner, seed=episode, episode=episode)
    replay, n = learner.replay, 3 * EPISODE_LENGTH
    assert replay.size == learner.transitions == n
    obs, next_obs = replay.obs[0, :n].numpy(), replay.next_obs[0, :n].numpy()
    steps = np.rint(obs[:, 0] * 100).astype(int)
    assert steps.tolist() == list(range(EPISODE_LENGTH)) * 3  # the fake lander's step index
    within = np.flatnonzero(steps < EPISODE_LENGTH - 1)
    assert np.array_equal(next_obs[within], obs[within + 1])  # s' is the next step's s
    assert np.allclose(next_obs[steps == EPISODE_LENGTH - 1, 0], EPISODE_LENGTH / 100)
    actions = replay.actions[0, :n].numpy().astype(int)
    assert actions.tolist() == lander.executed  # penalty: the copilot's action is executed
    pilot = obs[:, 8:14].argmax(axis=1)
    assert np.array_equal(replay.charged[0, :n].numpy(), actions != pilot)
    assert np.allclose(replay.raw_rewards[0, :n].numpy(), 0.5)
    assert replay.terminated[0, :n].numpy().tolist() == ([0.0] * 9 + [1.0]) * 3
    assert learner.learned_from == [0, 1, 2] and learner.updates == 0


@pytest.mark.parametrize("ratio", [0.5, 1.0, 3.0])
def test_updates_follow_the_configured_ratio(copilot: Path, ratio: float) -> None:
    learner, batch = fake_learner(copilot, updates_per_step=ratio, learning_starts=4)
    before = learner.state()
    for episode in range(3):
        fly_episode(batch, learner, seed=episode, episode=episode)
    due = 3 * EPISODE_LENGTH - 4 + 1  # transitions stored once the replay held 4
    assert learner.updates == int(due * ratio)
    assert not weights_equal(before, learner.state())


def test_the_model_ratio_is_the_default(copilot: Path) -> None:
    learner, _ = fake_learner(copilot)
    run = load_model(copilot).run
    assert learner.ratio == 1.0 / run.ddqn.train_freq
    assert learner.learning_starts == run.ddqn.batch_size


def test_frozen_episodes_store_and_learn_nothing(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=1)
    before = learner.state()
    fly_steps(learner, batch, EPISODE_LENGTH, learning=False)
    assert not learner.end_episode(batch.observations())
    assert learner.replay.size == learner.updates == 0 and learner.learned_from == []
    assert weights_equal(before, learner.state())


def test_a_deadline_defers_updates_without_dropping_them(copilot: Path) -> None:
    learner, batch = fake_learner(copilot, learning_starts=1)
    fly_steps(learner, batch, 5, work=False)
    assert learner.work(deadline=time.perf_counter() - 1.0) == 0  # no time left this frame
    assert learner.owed == 4.0  # the fifth transition waits for its successor
    assert learner.worst_frame_seconds == learner.worst_catch_up_seconds == 0.0
    assert learner.work(None) == 4 and learner.updates == 4 and learner.owed == 0.0
    # paid without a deadline (an episode's end): a catch-up, not a frame's time
    assert learner.worst_frame_seconds == 0.0 and learner.worst_catch_up_seconds > 0.0


def test_a_saved_model_has_the_usual_sidecar_and_resumes_where_it_was(
    copilot: Path, tmp_path: Path
) -> None:
    learner, batch = fake_learner(copilot, learning_starts=4)
    for episode in range(2):
        fly_episode(batch, learner, seed=episode, episode=episode)
        learner.save(tmp_path, episode)
    saved = saved_models(tmp_path)
    assert [p.name for p in saved] == ["model-0000", "model-0001"]
    assert not (saved[0] / LEARNER_FILE).exists() and (saved[1] / LEARNER_FILE).is_file()
    model = load_model(saved[1])
    base = load_model(copilot)
    assert model.run == base.run and model.layout == base.layout
    online = model.meta["online"]
    assert online["learned_from"] == [0, 1] and online["after_episode"] == 1
    assert online["updates"] == learner.updates and online["base_model"] == str(base.path)
    assert load_model(saved[0]).meta["online"]["learned_from"] == [0]
    assert weights_equal(model.state, learner.state())
    resumed = OnlineLearner.resume(tmp_path, base, batch.rule, OnlineConfig(learning_starts=4))
    assert weights_equal(resumed.state(), learner.state())
    assert weights_equal(
        resumed.learner.target.member_state(0), learner.learner.target.member_state(0)
    )
    assert (resumed.transitions, resumed.updates) == (learner.transitions, learner.updates)
    assert resumed.learned_from == [0, 1]
    size = learner.replay.size
    assert resumed.replay.size == size
    assert np.array_equal(resumed.replay.table[0, :size], learner.replay.table[0, :size])
    optimizer, restored = learner.learner.optimizer, resumed.learner.optimizer
    assert np.array_equal(optimizer.exp_avg, restored.exp_avg)
    assert np.array_equal(optimizer.exp_avg_sq, restored.exp_avg_sq)
    assert float(optimizer.steps) == float(restored.steps) == learner.updates
    fly_episode(batch, resumed, seed=5, episode=2)  # and it goes on learning
    assert resumed.updates == learner.updates + EPISODE_LENGTH


def test_learning_protocol_learns_before_its_frozen_evaluation() -> None:
    plan = protocol_plan(2, seed=4, learning=True)
    assert [(p.condition, p.learning, p.seed, p.block) for p in plan] == [
        ("solo", False, 4, 0), ("solo", False, 5, 0),
        ("assisted", True, 6, 1), ("assisted", True, 7, 1),
        ("assisted", False, 4, 2), ("assisted", False, 5, 2),
    ]  # fmt: skip
    odd = protocol_plan(2, seed=3, learning=True)
    assert [(p.condition, p.learning) for p in odd] == [("assisted", True)] * 2 + [
        ("assisted", False)
    ] * 2 + [("solo", False)] * 2
    assert [p.seed for p in odd] == [5, 6, 3, 4, 3, 4]
    assert [p.learning for p in protocol_plan(2, seed=4)] == [False] * 4  # unchanged without


# -- the play loop (SDL's dummy driver) ---------------------------------------------------
def play(out: Path, copilot: Path, script=learning_person, **config) -> PlayApp:
    settings = {"fps": 0, "end_pause": 0, "scale": 0.5, "max_episode_steps": 40, **config}
    app = PlayApp(PlayConfig(copilot=str(copilot), out=str(out), learn=True, **settings), script)
    app.run()
    return app


def test_the_next_observation_holds_the_persons_next_keys(copilot: Path, tmp_path: Path) -> None:
    keys = [frozenset(), frozenset({"main"}), frozenset({"left"}), frozenset({"main", "right"})]
    app = play(tmp_path / "s", copilot, lambda f: keys[f.step % 4], episodes=1)
    _, steps = load_session(tmp_path / "s")
    replay, n = app.learner.replay, len(steps)
    assert replay.size == n
    pilot = replay.obs[0, :n, 8:14].numpy().argmax(axis=1)
    next_pilot = replay.next_obs[0, :n, 8:14].numpy().argmax(axis=1)
    assert pilot.tolist() == steps["pilot_action"].tolist()
    assert next_pilot[:-1].tolist() == steps["pilot_action"].tolist()[1:]
    assert steps["pilot_action"].tolist()[:4] == [action_from_controls(k) for k in keys]
    assert replay.actions[0, :n].numpy().astype(int).tolist() == steps["copilot_action"].tolist()


def test_play_defer_reaches_the_learner_and_the_session(copilot: Path, tmp_path: Path) -> None:
    """``iasa play --learn --defer 1``: every learning step the copilot proposes the
    person's own action, which is executed and recorded, and the session says so."""
    keys = [frozenset({"main"}), frozenset({"left"}), frozenset(), frozenset({"right"})]
    app = play(tmp_path / "s", copilot, lambda f: keys[f.step % 4], episodes=1, defer=1.0)
    _, steps = load_session(tmp_path / "s")
    n = app.learner.replay.size
    assert n == len(steps) and read_meta(tmp_path / "s")["online"]["defer"] == 1.0
    assert steps["copilot_action"].tolist() == steps["pilot_action"].tolist()
    assert not steps["intervened"].any()
    assert app.learner.replay.actions[0, :n].numpy().astype(int).tolist() == (
        steps["pilot_action"].tolist()
    )


def test_play_learning_options_reach_the_learner_and_the_session(
    copilot: Path, tmp_path: Path
) -> None:
    """``--learning-rate``, ``--explore``, ``--rehearsal`` and ``--learn-penalty`` set
    the learner's step size, exploration, rehearsal and lambda, and the session says so."""
    app = play(tmp_path / "s", copilot, episodes=1, learning_rate=1e-3, explore=0.5,
               rehearsal=30, learn_penalty=0.2)  # fmt: skip
    _, steps = load_session(tmp_path / "s")
    learner = app.learner
    expected = OnlineConfig(learning_rate=1e-3, epsilon=0.5, rehearsal=30, penalty=0.2)
    assert learner.config == expected
    assert read_meta(tmp_path / "s")["online"] == asdict(expected)
    assert learner.settings.learning_rate == 1e-3
    assert learner.learning_penalty.tolist() == [0.2]
    assert learner.replay.size == 30 + len(steps)  # the rehearsal's rows, then the person's


def test_a_learning_protocol_records_learning_and_frozen_episodes(
    copilot: Path, tmp_path: Path
) -> None:
    app = play(tmp_path / "s", copilot, protocol=2, seed=0)
    episodes, steps = load_session(tmp_path / "s")
    assert episodes["condition"].tolist() == ["solo"] * 2 + ["assisted"] * 4
    assert episodes["learning"].tolist() == [False] * 2 + [True] * 2 + [False] * 2
    assert (steps.groupby("episode")["learning"].nunique() == 1).all()
    saved = saved_models(tmp_path / "s")
    assert [p.name for p in saved] == ["model-0002", "model-0003"]  # after learning episodes
    frozen = load_model(saved[-1])
    assert weights_equal(frozen.state, app.learner.state())  # nothing learned while frozen
    assert frozen.meta["online"]["learned_from"] == [2, 3]
    # the frozen episodes flew the last saved model
    from iasa.learning.policy import PopulationPolicy

    policy = PopulationPolicy.from_models([frozen])
    rows = steps[steps["episode"] >= 4]
    states = rows[["x", "y", "vx", "vy", "angle", "angular_velocity", "left_leg", "right_leg"]]
    one_hot = np.eye(6, dtype=np.float32)[rows["pilot_action"].to_numpy()]
    observations = np.concatenate([states.to_numpy(np.float32), one_hot], axis=1)
    pilot = rows["pilot_action"].to_numpy()
    expected = [int(policy(o[None], pilot[i : i + 1])[0]) for i, o in enumerate(observations)]
    assert rows["copilot_action"].tolist() == expected
    summary = summarize_session(episodes)
    assert summary["condition"].tolist() == ["solo", "assisted, learning", "assisted, frozen"]


def test_resuming_continues_from_the_saved_model(copilot: Path, tmp_path: Path) -> None:
    out = tmp_path / "s"
    first = play(out, copilot, episodes=2)
    saved = saved_models(out)[-1]
    model = load_model(saved)
    app = PlayApp(
        PlayConfig(copilot=str(copilot), out=str(out), learn=True, fps=0, end_pause=0,
                   scale=0.5, max_episode_steps=40, episodes=4),
        learning_person,
    )  # fmt: skip
    assert app.resumed and app.position == 2 and app.next_number == 2
    assert weights_equal(app.learner.state(), model.state)
    assert app.learner.updates == first.learner.updates == model.meta["online"]["updates"]
    app.run()
    episodes, _ = load_session(out)
    assert episodes["episode"].tolist() == [0, 1, 2, 3]
    last = load_model(saved_models(out)[-1]).meta["online"]
    assert last["learned_from"] == [0, 1, 2, 3]
    assert last["transitions"] == int(episodes["steps"].sum())
    assert json.loads((out / "session.json").read_text())["resumed"]


def test_resuming_another_session_is_refused_in_one_line(copilot: Path, tmp_path: Path) -> None:
    out = tmp_path / "s"
    play(out, copilot, episodes=1)
    other = save_random_copilot(tmp_path / "other", "penalty", seed=1)
    cases = {
        "copilot": dict(copilot=str(other)),
        "learn": dict(learn=False),
        "seed": dict(seed=3),
    }
    for what, change in cases.items():
        settings = {"copilot": str(copilot), "out": str(out), "learn": True, "episodes": 3,
                    "max_episode_steps": 40, **change}  # fmt: skip
        with pytest.raises(ConfigError, match=f"holds another session \\(its {what}"):
            PlayApp(PlayConfig(**settings))
    with pytest.raises(ConfigError, match="holds a finished session"):
        PlayApp(PlayConfig(copilot=str(copilot), out=str(out), learn=True, episodes=1,
                           max_episode_steps=40))  # fmt: skip


LEARNING = ["--learn", "--copilot", "COPILOT", "--out", "OUT"]
#: (option, value, as shown) without --learn, and bad values with it
NOT_LEARNING = [("updates-per-step", "2", "2.0"), ("explore", "0.2", "0.2"),
                ("learn-penalty", "0.1", "0.1"), ("rehearsal", "5", "5"),
                ("defer", "0.3", "0.3")]  # fmt: skip
BAD_VALUES = [("updates-per-step", "0", "0.0"), ("rehearsal", "-1", "-1"),
              ("learning-rate", "0", "0.0"), ("explore", "2", "2.0"),
              ("learn-penalty", "nan", "nan"), ("defer", "1.5", "1.5"), ("defer", "nan", "nan"),
              ("protocol", "0", "0")]  # fmt: skip


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--learn"], "learn: needs a copilot"),
        (["--learn", "--copilot", "COPILOT"], "learn: needs --out"),
        *[([*LEARNING[1:], f"--{option}", value], f"{option}: {shown} is only used with --learn")
          for option, value, shown in NOT_LEARNING],
        *[([*LEARNING, f"--{option}", value], f"{option}: {shown} is not allowed")
          for option, value, shown in BAD_VALUES],
        (["--learn", "--copilot", "BUDGET", "--out", "OUT", "--learn-penalty", "0.1"],
         "learn-penalty: ...budget is a budget-5 copilot; a learning penalty is for penalty"),
        (["--learn", "--copilot", "SAC", "--out", "OUT", "--rehearsal", "10"],
         "rehearsal: Double DQN copilots only"),
    ],
)  # fmt: skip
def test_learning_mistakes_are_one_line_errors(
    copilot: Path, tmp_path: Path, arguments: list[str], message: str
) -> None:
    app = typer.Typer()
    register(app)
    names = {"COPILOT": str(copilot), "OUT": str(tmp_path / "s")}
    if "BUDGET" in arguments:
        names["BUDGET"] = str(save_random_copilot(tmp_path / "budget", "budget"))
    if "SAC" in arguments:
        names["SAC"] = str(save_sac_copilot(tmp_path / "sac"))
    arguments = [names.get(a, a) for a in arguments]
    result = CliRunner().invoke(app, ["play", *arguments])
    assert result.exit_code == 2, result.output
    parts = message.split("...")  # "A...B": A, then B (a path between them)
    assert re.search(".*".join(map(re.escape, parts)), result.output), result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()  # refused: no session folder left behind


# -- a real window under Xvfb: killed, then resumed ---------------------------------------
@pytest.fixture
def display(tmp_path: Path):
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb)")
    with xvfb_server(tmp_path) as (name, _):
        yield name


def window_env(display: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "SDL_VIDEODRIVER")}
    env["PYTHONPATH"] = os.pathsep.join([str(SRC), str(TESTS), env.get("PYTHONPATH", "")])
    return {**env, "DISPLAY": display}


def fly_in_window(display: str, out: Path, copilot: Path, episodes: int, slow_from: int):
    command = [sys.executable, str(TESTS / "play_helpers.py"), "learn", str(out), str(copilot),
               str(episodes), str(slow_from)]  # fmt: skip
    return subprocess.Popen(command, env=window_env(display), stderr=subprocess.PIPE, text=True)


@pytest.fixture(params=["discrete", "continuous"])
def any_copilot(request: pytest.FixtureRequest, copilot: Path, tmp_path: Path) -> Path:
    """The untrained Double DQN copilot, or an untrained SAC one (the continuous lander)."""
    if request.param == "discrete":
        return copilot
    return save_sac_copilot(tmp_path / "sac-copilot")


def test_a_killed_learning_session_keeps_its_model_and_resumes_from_it(
    display: str, any_copilot: Path, tmp_path: Path
) -> None:
    copilot = any_copilot
    out = tmp_path / "session"
    game = fly_in_window(display, out, copilot, episodes=4, slow_from=2)
    kill_mid_episode(game, out / "episode-0002.partial.csv", timeout=150)
    episodes, _ = load_session(out)
    assert episodes["partial"].tolist() == [False, False, True]
    assert episodes["learning"].all()
    saved = saved_models(out)
    assert [p.name for p in saved] == ["model-0000", "model-0001"]  # one after each episode
    base = load_model(copilot)
    first, second = load_model(saved[0]), load_model(saved[1])
    assert not weights_equal(first.state, base.state)  # it learned from the first episode
    assert not weights_equal(second.state, first.state)
    assert first.meta["online"]["learned_from"] == [0]
    assert second.meta["online"]["learned_from"] == [0, 1]
    assert second.meta["online"]["transitions"] == int(episodes["steps"].iloc[:2].sum())

    # the same command again: the plan continues (2 episodes left), learning from model-0001
    game = fly_in_window(display, out, copilot, episodes=4, slow_from=99)
    assert game.wait(150) == 0, game.stderr.read()
    episodes, _ = load_session(out)
    assert episodes["episode"].tolist() == [0, 1, 2, 3, 4]
    assert episodes["partial"].tolist() == [False, False, True, False, False]
    saved = saved_models(out)
    assert [p.name for p in saved] == ["model-0000", "model-0001", "model-0003", "model-0004"]
    last = load_model(saved[-1]).meta["online"]
    assert last["learned_from"] == [0, 1, 3, 4]  # the killed episode's transitions were lost
    finished = episodes[~episodes["partial"]]
    assert last["transitions"] == int(finished["steps"].sum())
    assert last["updates"] > second.meta["online"]["updates"]


def test_a_decomposed_copilot_learns_during_play_with_both_heads(tmp_path: Path) -> None:
    """Its online learner is built with two value heads and acts on their combination."""
    folder = save_random_copilot(
        tmp_path / "d", "penalty", penalty_range=(0.01, 10.0), decompose=True
    )
    model = load_model(folder)
    batch = CopilotBatch(
        1, cycling_pilot(), model.run.intervention, adapt_penalty=False,
        landers=[FakeLander(EPISODE_LENGTH)],
    )  # fmt: skip
    batch.rule.set_penalty(np.array([0.5]))
    learner = OnlineLearner(model, batch.rule, OnlineConfig(learning_starts=4), seed=0)
    assert learner.learner.decomposed and learner.learner.online.sizes[-1] == 12
    before = learner.state()
    for episode in range(2):
        fly_episode(batch, learner, seed=episode, episode=episode)
    assert learner.updates > 0 and not weights_equal(before, learner.state())
