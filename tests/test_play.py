"""Play mode: keys -> actions, the live copilot, the HUD, recording, and a real X server.

Headless tests drive :class:`iasa.play.app.PlayApp` under SDL's dummy video
driver (set in ``conftest.py``) with a *control script*: a callable returning
the controls held on each frame. One test runs the real command under Xvfb
and presses keys with xdotool.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pygame
import pytest
import typer
from play_helpers import (
    app_episode,
    count_colour,
    kill_mid_episode,
    read_xvfb_screen,
    save_constant_piece,
    save_random_copilot,
    xvfb_server,
)
from typer.testing import CliRunner

from iasa.actions import NUM_ACTIONS
from iasa.errors import ConfigError
from iasa.lander import OUTCOMES, make_lander
from iasa.play.app import PlayApp, PlayConfig
from iasa.play.commands import register
from iasa.play.hud import HUD_COLOUR, OVERRIDE_COLOUR, Hud, HudState, describe_override
from iasa.play.keyboard import (
    KEY_CONTROLS,
    HumanPilot,
    KeyboardControls,
    action_from_controls,
    controls_of_action,
)
from iasa.play.protocol import block_order, protocol_plan
from iasa.play.session import load_session, summarize_session
from iasa.play.window import DisplayError, open_window
from iasa.rollout import EPISODE_COLUMNS, STEP_COLUMNS

TESTS = Path(__file__).parent
SRC = TESTS.parent / "src"
LANDER_PURPLE = (128, 102, 230)  # Gymnasium's lander body
ENGINE_SETS = [
    frozenset(c) for n in range(4) for c in itertools.combinations(("main", "left", "right"), n)
]


@pytest.fixture(scope="module")
def budget_copilot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_random_copilot(tmp_path_factory.mktemp("models") / "budget", "budget", budget=5)


def fly(out: Path, script, **config) -> tuple[pd.DataFrame, pd.DataFrame, PlayApp]:
    """Run a scripted session as fast as possible; returns its tables and the app."""
    settings = {"fps": 0, "end_pause": 0, "scale": 0.5, "max_episode_steps": 60, **config}
    app = PlayApp(PlayConfig(out=str(out), **settings), script)
    app.run()
    episodes, steps = load_session(out)
    return episodes, steps, app


def cycling_keys(frame) -> frozenset[str]:
    """Every combination of engine keys in turn, one per step."""
    return ENGINE_SETS[frame.step % len(ENGINE_SETS)]


def subprocess_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "SDL_VIDEODRIVER")}
    env["PYTHONPATH"] = os.pathsep.join([str(SRC), str(TESTS), env.get("PYTHONPATH", "")])
    return {**env, **extra}


# -- keys -> actions -----------------------------------------------------------------
@pytest.mark.parametrize("controls", ENGINE_SETS, ids=lambda c: "+".join(sorted(c)) or "none")
def test_every_key_combination_gives_its_action(controls: frozenset[str]) -> None:
    action = action_from_controls(controls)
    assert action // 3 == int("main" in controls)
    left, right = "left" in controls, "right" in controls
    expected_lateral = 0 if left and not right else 2 if right and not left else 1
    assert action % 3 == expected_lateral  # 0 pushes toward -x (A/Left), 2 toward +x
    # Both keys of each engine, pressed as real key events, give the same action.
    for keys in itertools.product(
        *[[k for k, name in KEY_CONTROLS.items() if name == c] for c in sorted(controls)]
    ):
        keyboard = KeyboardControls()
        for key in keys:
            keyboard.handle(pygame.event.Event(pygame.KEYDOWN, key=key))
        assert action_from_controls(keyboard.controls()) == action


def test_key_up_releases_an_engine_and_commands_are_not_engines() -> None:
    keyboard = KeyboardControls()
    keyboard.handle(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_UP))
    keyboard.handle(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_d))
    assert action_from_controls(keyboard.controls()) == 5  # main + toward +x
    keyboard.handle(pygame.event.Event(pygame.KEYUP, key=pygame.K_UP))
    assert action_from_controls(keyboard.controls()) == 2
    assert keyboard.handle(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_p)) == "pause"
    assert keyboard.handle(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE)) == "quit"
    assert keyboard.controls() == {"right"}


def test_controls_of_action_inverts_the_mapping() -> None:
    for action in range(NUM_ACTIONS):
        assert action_from_controls(controls_of_action(action)) == action


def test_human_pilot_acts_with_the_held_controls() -> None:
    pilot = HumanPilot()
    pilot.hold({"main", "right", "pause"})
    assert pilot.act(np.zeros((1, 8))).tolist() == [5]


# -- the live copilot -------------------------------------------------------------------
def test_copilot_sees_the_keys_pressed_on_each_frame(tmp_path: Path, budget_copilot) -> None:
    seen: list[int] = []
    app_holder: dict[str, PlayApp] = {}

    def script(frame):
        if "spy" not in app_holder:  # wrap the copilot once the app exists
            flight = app_holder["app"].flights["assisted"]
            policy = flight.policy

            def spy(observations, pilot_actions):
                one_hot = observations[0, 8:14]
                assert one_hot.sum() == 1.0
                seen.append(int(one_hot.argmax()))
                return policy(observations, pilot_actions)

            flight.policy = spy
            app_holder["spy"] = True
        return cycling_keys(frame)

    config = PlayConfig(
        copilot=str(budget_copilot), out=str(tmp_path / "s"), fps=0, end_pause=0,
        scale=0.5, episodes=1, max_episode_steps=40,
    )  # fmt: skip
    app = app_holder["app"] = PlayApp(config, script)
    app.run()
    _, steps = load_session(tmp_path / "s")
    expected = [action_from_controls(ENGINE_SETS[t % len(ENGINE_SETS)]) for t in steps["step"]]
    assert seen == expected
    assert steps["pilot_action"].tolist() == expected


def test_posted_key_events_steer_the_lander(tmp_path: Path) -> None:
    presses = {3: (pygame.KEYDOWN, pygame.K_UP), 6: (pygame.KEYDOWN, pygame.K_a),
               9: (pygame.KEYUP, pygame.K_UP), 12: (pygame.KEYUP, pygame.K_a)}  # fmt: skip

    def script(frame):
        if frame.step in presses:
            kind, key = presses[frame.step]
            pygame.event.post(pygame.event.Event(kind, key=key))
        return ()

    _, steps, _ = fly(tmp_path / "s", script, episodes=1, max_episode_steps=15)
    expected = [1] * 3 + [4] * 3 + [3] * 3 + [0] * 3 + [1] * 3
    assert steps["pilot_action"].tolist()[:15] == expected[: len(steps)]


def test_solo_flight_executes_the_persons_action_every_step(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    keys = [ENGINE_SETS[i] for i in rng.integers(len(ENGINE_SETS), size=500)]
    episodes, steps, _ = fly(tmp_path / "s", lambda f: keys[f.number % 500], episodes=2)
    assert len(episodes) == 2 and not episodes["partial"].any()
    assert (steps["executed_action"] == steps["pilot_action"]).all()
    assert (steps["copilot_action"] == steps["pilot_action"]).all()
    assert not steps["intervened"].any()
    assert steps["pilot_action"].nunique() == NUM_ACTIONS
    assert set(episodes["method"]) == {"none"} and set(episodes["pilot"]) == {"human"}
    assert (episodes["return"] == episodes["penalised_return"]).all()


def test_budget_copilot_stops_intervening_at_the_budget(tmp_path: Path, budget_copilot) -> None:
    episodes, steps, _ = fly(
        tmp_path / "s", lambda f: (), copilot=str(budget_copilot), episodes=2,
        max_episode_steps=80,
    )  # fmt: skip
    assert (episodes["interventions"] == 5).all()  # an untrained copilot disagrees often
    for _, episode in steps.groupby("episode"):
        spent = episode["intervened"].cumsum()
        assert (episode["budget_left"] == 5 - spent).all()
        exhausted = episode[episode["budget_left"].shift(1, fill_value=5) == 0]
        assert len(exhausted) > 0
        assert (exhausted["executed_action"] == exhausted["pilot_action"]).all()
        attempts = exhausted["copilot_action"] != exhausted["pilot_action"]
        assert (exhausted["charged"] == attempts).all()
        penalised = exhausted["raw_reward"] - attempts * 1.0  # exhausted_penalty defaults to 1
        assert np.allclose(exhausted["reward"], penalised, atol=1e-12)


def test_recorded_table_matches_what_was_executed(tmp_path: Path, budget_copilot) -> None:
    received: list[int] = []
    app_holder: dict[str, PlayApp] = {}

    def script(frame):
        lander = app_holder["app"].flights["assisted"].batch.landers[0]
        if not hasattr(lander, "_spied"):
            step = lander.step

            def spy(action):
                received.append(int(action))
                return step(action)

            lander.step, lander._spied = spy, True
        return cycling_keys(frame)

    config = PlayConfig(
        copilot=str(budget_copilot), out=str(tmp_path / "s"), fps=0, end_pause=0,
        scale=0.5, episodes=2, max_episode_steps=60,
    )  # fmt: skip
    app_holder["app"] = PlayApp(config, script)
    app_holder["app"].run()
    episodes, steps = load_session(tmp_path / "s")
    assert steps["executed_action"].tolist() == received
    assert (steps["intervened"] == (steps["executed_action"] != steps["pilot_action"])).all()
    # Replaying the executed actions from the recorded seeds gives the recorded flight.
    for _, episode in episodes.iterrows():
        rows = steps[steps["episode"] == episode["episode"]]
        lander = make_lander(max_episode_steps=60)
        state, _ = lander.reset(seed=int(episode["episode_seed"]))
        for _, row in rows.iterrows():
            assert np.allclose(state[:2], [row["x"], row["y"]], atol=1e-6)
            state, raw, terminated, truncated, info = lander.step(int(row["executed_action"]))
            assert raw == pytest.approx(row["raw_reward"], abs=1e-9)
        assert terminated or truncated
        assert info["outcome"] == episode["outcome"] == rows["outcome"].iloc[-1]
        assert episode["steps"] == len(rows)
        assert episode["return"] == pytest.approx(rows["raw_reward"].sum())
        assert episode["penalised_return"] == pytest.approx(rows["reward"].sum())


@pytest.mark.parametrize(
    ("method", "params", "penalty"),
    [("tolerance", {"alpha": 0.4}, None), ("penalty", {"penalty": 0.2}, None),
     ("adaptive", {"target_rate": 0.3}, 0.37)],
)  # fmt: skip
def test_copilot_acts_as_in_evaluation_with_lambda_frozen(
    tmp_path: Path, method: str, params: dict, penalty: float | None
) -> None:
    from iasa.actions import one_hot
    from iasa.learning.network import StackedMLP
    from iasa.learning.policy import PopulationPolicy
    from iasa.models import load_model

    folder = save_random_copilot(tmp_path / method, method, saved_penalty=penalty, **params)
    model = load_model(folder)
    _, steps, app = fly(tmp_path / "s", cycling_keys, copilot=str(folder), episodes=1)
    states = steps[["x", "y", "vx", "vy", "angle", "angular_velocity", "left_leg", "right_leg"]]
    observations = np.concatenate(
        [states.to_numpy(np.float32), one_hot(steps["pilot_action"].to_numpy())], axis=1
    )
    alpha = np.array([params["alpha"]]) if method == "tolerance" else None
    policy = PopulationPolicy(StackedMLP.from_states([model.state]), 1, alpha)
    expected = [int(policy(row[None], np.array([a]))[0])
                for row, a in zip(observations, steps["pilot_action"], strict=True)]  # fmt: skip
    assert steps["copilot_action"].tolist() == expected
    assert steps["intervened"].any()
    assert (steps["penalty"] == model.penalty).all()  # adaptive lambda does not move in play
    charged = steps["intervened"] if method != "tolerance" else False
    assert np.allclose(steps["reward"], steps["raw_reward"] - model.penalty * charged)
    assert app.flights["assisted"].title.startswith(f"COPILOT {method} ")


def test_restart_and_quit_are_recorded_as_partial_episodes(tmp_path: Path) -> None:
    def script(frame):
        if frame.episode == 0 and frame.step == 5:
            return {"restart"}
        if frame.episode == 2 and frame.step == 7:
            return {"quit"}
        return {"main"} if frame.step % 10 < 4 else set()

    episodes, _, _ = fly(tmp_path / "s", script, episodes=3)
    assert episodes["outcome"].tolist()[0] == "restarted"
    assert episodes["outcome"].tolist()[2] == "quit"
    assert episodes["partial"].tolist() == [True, False, True]
    assert episodes["outcome"].iloc[1] in OUTCOMES
    assert episodes["episode_seed"].tolist() == [0, 0, 1]  # a restart flies the same episode
    assert episodes["steps"].tolist()[::2] == [5, 7]


def test_session_killed_mid_episode_keeps_finished_and_partial_episodes(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    process = subprocess.Popen(
        [sys.executable, str(TESTS / "play_helpers.py"), "fly", str(out)],
        env=subprocess_env(SDL_VIDEODRIVER="dummy"),
    )
    kill_mid_episode(process, out / "episode-0001.partial.csv", timeout=120)
    episodes, steps = load_session(out)
    assert episodes["episode"].tolist() == [0, 1]
    assert episodes["partial"].tolist() == [False, True]
    assert episodes["outcome"].iloc[0] in OUTCOMES
    assert episodes["outcome"].iloc[1] == "unfinished"
    assert episodes["steps"].iloc[1] >= 10
    assert steps[steps["episode"] == 1]["partial"].all()


# -- tables, summary, protocol ---------------------------------------------------------
def test_session_tables_have_the_evaluation_columns(tmp_path: Path, budget_copilot) -> None:
    from iasa.evaluation import evaluate_models
    from iasa.models import load_model

    episodes, steps, _ = fly(tmp_path / "s", cycling_keys, copilot=str(budget_copilot), episodes=1)
    evaluation = evaluate_models([load_model(budget_copilot)], episodes=1, record_steps=True)
    assert list(episodes.columns[: len(EPISODE_COLUMNS)]) == list(EPISODE_COLUMNS)
    assert set(evaluation.episodes.columns) <= set(episodes.columns)
    assert list(steps.columns[: len(STEP_COLUMNS)]) == list(STEP_COLUMNS)
    assert set(evaluation.steps.columns) <= set(steps.columns)
    for column in ("method", "parameter", "value", "seed", "pad", "trained_pilot"):
        assert episodes[column].iloc[0] == evaluation.episodes[column].iloc[0], column
    assert episodes["pilot"].iloc[0] == "human"


def test_session_steps_feed_the_heat_maps(tmp_path: Path, budget_copilot) -> None:
    from iasa.reporting.figures import HeatmapPanel, heatmap_figure

    _, steps, _ = fly(tmp_path / "s", cycling_keys, copilot=str(budget_copilot), episodes=1)
    figure = heatmap_figure([HeatmapPanel("human + budget copilot", steps)])
    assert figure is not None and len(figure.axes) >= 2


def test_protocol_alternates_block_order_by_seed() -> None:
    assert block_order(0) == ("solo", "assisted") and block_order(7) == ("assisted", "solo")
    plan = protocol_plan(3, seed=4)
    assert [p.condition for p in plan] == ["solo"] * 3 + ["assisted"] * 3
    assert [p.seed for p in plan] == [4, 5, 6, 4, 5, 6]
    assert [p.condition for p in protocol_plan(2, seed=5)] == ["assisted"] * 2 + ["solo"] * 2


def test_protocol_session_is_summarised_solo_vs_assisted(tmp_path: Path, budget_copilot) -> None:
    episodes, _, _ = fly(
        tmp_path / "s", cycling_keys, copilot=str(budget_copilot), protocol=2, seed=1
    )
    assert episodes["condition"].tolist() == ["assisted"] * 2 + ["solo"] * 2
    assert episodes["method"].tolist() == ["budget"] * 2 + ["none"] * 2
    summary = summarize_session(episodes).set_index("condition")
    assert summary.loc["solo", "intervention_rate"] == 0.0
    assert summary.loc["assisted", "episodes"] == 2
    app = typer.Typer()
    register(app)
    result = CliRunner().invoke(app, ["session-summary", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    assert "solo" in result.output and "assisted" in result.output


def test_hud_marks_an_override_with_its_engines() -> None:
    assert describe_override(4, 3) == "side off->left"
    assert describe_override(1, 5) == "main engine off->on, side off->right"
    surface = pygame.Surface((600, 400))
    state = HudState("COPILOT", 1, 1, step=3, assisted=True, pilot_action=4,
                     executed_action=3, intervened=True)  # fmt: skip
    Hud(surface.get_size()).draw(surface, state)
    picture = pygame.surfarray.array3d(surface).swapaxes(0, 1)
    assert count_colour(picture, OVERRIDE_COLOUR, 0) > 2000  # the frame around the picture
    assert count_colour(picture, HUD_COLOUR, 0) > 200


# -- bad input and no display --------------------------------------------------------------
def test_bad_copilot_files_are_reported(tmp_path: Path, budget_copilot) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        PlayApp(PlayConfig(copilot=str(tmp_path / "missing")))
    with pytest.raises(ConfigError, match="reads observations"):
        PlayApp(PlayConfig(copilot=str(budget_copilot), pad="random"))
    with pytest.raises(ConfigError, match="protocol"):
        PlayConfig(protocol=3)


def test_play_without_display_says_so(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith("linux"):
        with pytest.raises(DisplayError, match="no display"):
            open_window((60, 40), "t")
    app = typer.Typer()
    register(app)
    result = CliRunner().invoke(app, ["play", "--out", str(tmp_path / "s")])
    assert result.exit_code == 2
    assert "display" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "s").exists()


def test_play_with_an_unreachable_display_exits_quickly_without_traceback(tmp_path) -> None:
    started = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-m", "iasa.play", "play", "--out", str(tmp_path / "s")],
        env=subprocess_env(DISPLAY=":987"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert "cannot open a window on display ':987'" in result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    assert time.monotonic() - started < 120


# -- a real X server --------------------------------------------------------------------------
@pytest.fixture
def xvfb(tmp_path: Path):
    """A fresh Xvfb server (its screen mirrored to a file); yields (display, screen file)."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb xdotool)")
    with xvfb_server(tmp_path) as server:
        yield server


def test_play_under_a_real_x_server(tmp_path: Path, xvfb) -> None:
    display, screen_file = xvfb
    assert shutil.which("xdotool"), "xdotool is needed to press keys (apt-get install xdotool)"
    out = tmp_path / "session"
    env = subprocess_env(DISPLAY=display)
    game = subprocess.Popen(
        [sys.executable, "-m", "iasa.play", "play", "--copilot", "none", "--episodes", "3",
         "--fps", "20", "--scale", "1", "--out", str(out)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip

    def xdotool(*args: str) -> str:
        done = subprocess.run(
            ["xdotool", *args], env=env, capture_output=True, text=True, timeout=20
        )
        return done.stdout.strip()

    def recorded() -> pd.DataFrame:
        """The steps recorded so far of the latest episode (partial or not)."""
        try:
            steps = load_session(out)[1]
        except (ConfigError, FileNotFoundError):
            return pd.DataFrame(columns=["episode", "time", "pilot_action", "y"])
        return steps[steps["episode"] == steps["episode"].max()]

    def wait_for(condition) -> None:
        while time.monotonic() < deadline and not condition(recorded()):
            time.sleep(0.05)

    def hold_until(key: str, action: int, rows: int) -> None:
        """Hold ``key`` until ``rows`` steps with ``action`` are recorded after the press."""
        before = len(recorded())
        xdotool("keydown", key)
        wait_for(lambda steps: (steps["pilot_action"].iloc[before:] == action).sum() >= rows)

    try:
        deadline = time.monotonic() + 150  # imports are slow on a busy machine
        window = ""
        while not window and time.monotonic() < deadline and game.poll() is None:
            window = xdotool("search", "--pid", str(game.pid))  # --name misses SDL's UTF-8 title
            time.sleep(0.2)
        assert window, f"no window appeared: {game.poll()} {game.stderr and game.stderr.read()}"
        xdotool("windowfocus", "--sync", window.split()[0])
        wait_for(lambda steps: not steps.empty)
        hold_until("a", 0, rows=2)  # side engine toward -x
        xdotool("keyup", "a")
        # The lander starts at the top edge: let it fall into full view, then brake.
        wait_for(lambda steps: (steps["y"] < 1.0).any())
        hold_until("Up", 4, rows=3)
        picture = read_xvfb_screen(screen_file)
        xdotool("keyup", "Up")
        xdotool("key", "Escape")
        game.wait(30)
    finally:
        if game.poll() is None:
            game.kill()
    assert game.returncode == 0, game.stderr.read()
    screenshot = tmp_path / "screen.png"  # kept for a look when the test fails
    pygame.image.save(pygame.surfarray.make_surface(picture.swapaxes(0, 1).copy()), screenshot)
    assert count_colour(picture, LANDER_PURPLE) > 100, "no lander on screen"
    assert count_colour(picture, HUD_COLOUR) > 200, "no HUD on screen"
    episodes, steps = load_session(out)
    pressed = set(steps["pilot_action"])
    assert 4 in pressed, "Up (main engine) was not recorded"
    assert 0 in pressed, "A (toward -x) was not recorded"
    assert (steps["executed_action"] == steps["pilot_action"]).all()
    assert episodes["outcome"].iloc[-1] == "quit" or not episodes["partial"].iloc[-1]


def test_iasa_report_accepts_a_play_session(tmp_path: Path, budget_copilot) -> None:
    from iasa.reporting.report import build_report

    episodes, _, _ = fly(tmp_path / "s", cycling_keys, copilot=str(budget_copilot), episodes=1)
    written = build_report(tmp_path / "s")
    html_text = written.html.read_text()
    assert "Session summary" in html_text and "data:image/png;base64," in html_text
    assert f"{episodes['return'].iloc[0]:.1f}" in html_text
    assert written.figures[0].png is not None and written.figures[0].png.is_file()


def test_the_assistance_dial_turns_a_conditioned_copilots_lambda_live(tmp_path: Path) -> None:
    from iasa.play.dial import LEVELS

    folder = save_random_copilot(tmp_path / "c", "penalty", penalty_range=(0.01, 10.0))
    turns = {2: "assist_more", 3: "assist_more", 8: "assist_less"}  # before steps 2, 3, 8

    def script(frame) -> set[str]:
        return {turns[frame.step]} if frame.step in turns else set()

    _, steps, app = fly(tmp_path / "s", script, copilot=str(folder), episodes=1, penalty=1.0)
    flight = app.flights["assisted"]
    values = flight.dial.values
    one = int(np.argmin(abs(np.log(values))))  # the level nearest lambda 1
    lambdas = steps["penalty"].to_numpy()
    assert len(lambdas) > 9
    assert (lambdas[:2] == 1.0).all()  # as asked, until the dial turns
    assert lambdas[2] == values[one - 1] and (lambdas[3:8] == values[one - 2]).all()
    assert (lambdas[8:] == values[one - 1]).all()
    # the copilot observes the lambda in force, so what it proposes follows the dial
    assert app.flights["assisted"].title.startswith("COPILOT penalty conditioned")
    assert np.allclose(steps["reward"], steps["raw_reward"] - lambdas * steps["charged"])
    state = app._hud_state(app_episode(app, flight))
    assert state.assistance.startswith(f"assistance {LEVELS - (one - 1)}/{LEVELS}")


def test_a_resumed_session_keeps_the_dial_where_it_was_left(tmp_path: Path) -> None:
    folder = save_random_copilot(tmp_path / "c", "penalty", penalty_range=(0.01, 10.0))
    turns = {2: "assist_more", 3: "assist_more"}

    def script(frame) -> set[str]:
        return {turns[frame.step]} if frame.step in turns and frame.episode == 0 else set()

    _, first, app = fly(tmp_path / "s", script, copilot=str(folder), episodes=1, penalty=1.0)
    left = first["penalty"].iloc[-1]
    assert left != 1.0 and app.flights["assisted"].dial.penalty == left
    _, steps, app = fly(tmp_path / "s", script, copilot=str(folder), episodes=2, penalty=1.0)
    resumed = steps[steps["episode"] == 1]["penalty"].to_numpy()
    assert len(resumed) and (resumed == left).all()  # not back at the --penalty asked for
    assert app.flights["assisted"].dial.level == app.flights["assisted"].dial.values.tolist().index(
        left
    )


def test_the_dial_of_a_pieced_copilot_flies_the_piece_of_the_lambda_in_force(
    tmp_path: Path,
) -> None:
    """Lambda 0.01-1: a piece that always takes over; 1-10: one that never does. Turned
    from 0.5 past 1, the person's actions are executed from then on; resumed, the dial
    and the piece stand where they were left."""
    from iasa.models import load_model, save_pieced

    pieces = [
        load_model(save_constant_piece(tmp_path / "low", (0.01, 1.0), takes_over=True)),
        load_model(save_constant_piece(tmp_path / "high", (1.0, 10.0), takes_over=False)),
    ]
    folder = save_pieced(tmp_path / "dial", pieces)
    turns = range(2, 12)  # assist_less before each of these steps: lambda rises past 1

    def script(frame) -> set[str]:
        return {"assist_less"} if frame.step in turns and frame.episode == 0 else set()

    _, steps, app = fly(tmp_path / "s", script, copilot=str(folder), episodes=1, penalty=0.5)
    above = steps["penalty"] > 1.0
    assert above.any() and (~above).any() and (steps["penalty"].iloc[:2] == 0.5).all()
    took_over = steps["executed_action"] != steps["pilot_action"]
    assert took_over[~above].all() and not took_over[above].any()
    assert app.flights["assisted"].model.meta["piece"] == 1
    hud = app._hud_state(app_episode(app, app.flights["assisted"]))
    assert "piece 2/2)" in hud.assistance and hud.assistance.startswith("assistance ")
    _, steps, app = fly(tmp_path / "s", script, copilot=str(folder), episodes=2, penalty=0.5)
    resumed = steps[steps["episode"] == 1]
    assert (resumed["penalty"] > 1.0).all()
    assert (resumed["executed_action"] == resumed["pilot_action"]).all()
    with pytest.raises(ConfigError, match="is a pieced copilot, and learning needs one network"):
        PlayApp(PlayConfig(copilot=str(folder), learn=True, out=str(tmp_path / "learn")))


def test_a_resumed_dial_left_where_it_started_keeps_the_calibrated_piece(
    tmp_path: Path,
) -> None:
    """Overlapping pieces 0.01-1 and 0.5-10 (the dial's cut at 0.71): started at lambda 0.8
    on the lower piece (as a calibration may choose), a resumed session whose dial was
    never turned keeps that piece; one whose dial stood elsewhere flies the dial's."""
    from types import SimpleNamespace

    from iasa.calibration import at_penalty
    from iasa.models import load_model, save_pieced
    from iasa.play.app import copilot_flight

    pieces = [
        load_model(save_constant_piece(tmp_path / "low", (0.01, 1.0), takes_over=True)),
        load_model(save_constant_piece(tmp_path / "high", (0.5, 10.0), takes_over=False)),
    ]
    folder = save_pieced(tmp_path / "dial", pieces)
    pieced = load_model(folder)
    assert pieced.piece_at(0.8)[0] == 1  # the dial's piece at 0.8
    flight = copilot_flight(str(folder), HumanPilot(), "center", 100, penalty=0.8)
    flight.model = at_penalty(pieced, 0.8, piece=0)  # the calibrated start
    app = SimpleNamespace(flights={"assisted": flight})
    steps = pd.DataFrame({"condition": ["solo", "assisted"], "penalty": [0.0, 0.8]})
    PlayApp._restore_dial(app, steps)
    assert flight.model.meta["piece"] == 0 and flight.dial.penalty == 0.8
    PlayApp._restore_dial(app, steps.assign(penalty=[0.0, 2.0]))
    assert flight.model.meta["piece"] == 1 and flight.dial.penalty == 2.0


def test_dial_options_are_checked(tmp_path: Path, budget_copilot) -> None:
    with pytest.raises(ConfigError, match="give one of them"):
        PlayConfig(copilot=str(budget_copilot), penalty=1.0, target_rate=0.2)
    with pytest.raises(ConfigError, match="need a conditioned copilot"):
        PlayConfig(penalty=1.0)
    with pytest.raises(ConfigError, match="is not conditioned on the penalty"):
        fly(tmp_path / "s", cycling_keys, copilot=str(budget_copilot), episodes=1, penalty=1.0)
