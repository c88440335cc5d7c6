"""Play on the continuous lander: keys and stick -> commands, a SAC copilot's gate, recording.

As in ``test_play.py``, a scripted person flies :class:`iasa.play.app.PlayApp` under
SDL's dummy video driver (set in ``conftest.py``); the copilots are SAC models with
untrained (seeded random) weights, whose gate opens on some steps and not on others.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pygame
import pytest
import typer
from play_helpers import app_episode, count_colour, save_random_copilot, save_sac_copilot
from typer.testing import CliRunner

from iasa.errors import ConfigError
from iasa.lander import PadLunarLander
from iasa.learning.continuous_policy import DeterministicActorPolicy
from iasa.models import STATE_NAMES, load_model
from iasa.play.app import PlayApp, PlayConfig
from iasa.play.commands import register
from iasa.play.dial import LEVELS
from iasa.play.hud import (
    HUD_COLOUR,
    OVERRIDE_COLOUR,
    Hud,
    HudState,
    describe_command_override,
    engine_power,
)
from iasa.play.keyboard import (
    STICK_DEADZONE,
    GamepadControls,
    HumanCommandPilot,
    StickPosition,
    command_from_controls,
    stick_command,
)
from iasa.play.session import load_session, step_fields, summarize_session

ENGINE_SETS = [
    frozenset(c) for n in range(4) for c in itertools.combinations(("main", "left", "right"), n)
]
#: The continuous columns of a step file, in order (between the state and ``intervened``).
COMMAND_COLUMNS = [
    "pilot_main", "pilot_lateral", "copilot_main", "copilot_lateral", "copilot_gate",
    "executed_main", "executed_lateral",
]  # fmt: skip
PILOT = ["pilot_main", "pilot_lateral"]
COPILOT = ["copilot_main", "copilot_lateral"]
EXECUTED = ["executed_main", "executed_lateral"]


@pytest.fixture(scope="module")
def sac_copilot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_sac_copilot(tmp_path_factory.mktemp("models") / "sac")


def person(frame) -> set:
    """Every combination of keys in turn, and the stick pushed part way on every 5th step."""
    held = set(ENGINE_SETS[frame.step % len(ENGINE_SETS)])
    if frame.step % 5 == 4:
        held.add(StickPosition(x=-0.6, y=-0.7))
    return held


def persons_command(step: int) -> np.ndarray:
    """What :func:`person` holds on ``step``, as a command (independent of the code under test):
    keys give full thrust on their engine, the stick the rest of its travel past the dead zone."""
    keys = ENGINE_SETS[step % len(ENGINE_SETS)]
    stick = step % 5 == 4
    past = lambda v: (v - STICK_DEADZONE) / (1 - STICK_DEADZONE)  # noqa: E731
    main = 1.0 if "main" in keys else past(0.7) if stick else 0.0
    lateral = float(("right" in keys) - ("left" in keys))
    if lateral == 0.0 and stick:
        lateral = -(0.5 + 0.5 * past(0.6))
    return np.array([main, lateral], dtype=np.float32)


def fly(out: Path, script=person, **config) -> tuple[pd.DataFrame, pd.DataFrame, PlayApp]:
    settings = {"fps": 0, "end_pause": 0, "scale": 0.5, "max_episode_steps": 40, **config}
    app = PlayApp(PlayConfig(out=str(out), actions="continuous", **settings), script)
    app.run()
    episodes, steps = load_session(out)
    return episodes, steps, app


def spy_on_lander(app: PlayApp, received: list[np.ndarray]) -> None:
    """Record every command that reaches the app's landers (not the stock reset's own step)."""
    for flight in app.flights.values():
        lander = flight.batch.landers[0]
        step = lander.step

        def spy(action, step=step, lander=lander):
            if not lander._in_stock_reset:
                received.append(np.array(action, dtype=np.float32))
            return step(action)

        lander.step = spy


# -- keys and stick -> commands ------------------------------------------------------------
@pytest.mark.parametrize("controls", ENGINE_SETS, ids=lambda c: "+".join(sorted(c)) or "none")
def test_keys_give_full_thrust_commands(controls: frozenset[str]) -> None:
    main, lateral = command_from_controls(controls).tolist()
    assert main == (1.0 if "main" in controls else 0.0)  # 0: off (main <= 0)
    left, right = "left" in controls, "right" in controls
    assert lateral == (-1.0 if left and not right else 1.0 if right and not left else 0.0)
    pilot = HumanCommandPilot()
    pilot.hold(controls | {"pause"})
    assert pilot.act(np.zeros((1, 8))).tolist() == [[main, lateral]]


def test_the_stick_gives_proportional_commands_past_its_dead_zone() -> None:
    inside = STICK_DEADZONE * 0.9
    assert stick_command(StickPosition(inside, -inside)) == (0.0, 0.0)
    assert stick_command(StickPosition(0.0, 1.0)) == (0.0, 0.0)  # pushing down does nothing
    assert stick_command(StickPosition(1.0, -1.0)) == (1.0, 1.0)
    assert stick_command(StickPosition(-1.0, 0.0)) == (0.0, -1.0)
    just_past = STICK_DEADZONE + 0.01
    main, lateral = stick_command(StickPosition(just_past, -just_past))
    assert 0.0 < main < 0.02  # the main engine fires (main > 0) at 50% power
    assert 0.5 < lateral < 0.52  # the side engine fires (|lateral| > 0.5) at 50% power
    halves = [stick_command(StickPosition(0.0, -y))[0] for y in (0.4, 0.6, 0.8)]
    assert halves == sorted(halves) and np.allclose(np.diff(halves), 0.2 / (1 - STICK_DEADZONE))
    # a key gives full thrust on its engine; the other engine follows the stick
    assert command_from_controls({"main"}, StickPosition(1.0, -0.5)).tolist() == [1.0, 1.0]
    assert command_from_controls({"left"}, StickPosition(1.0, -1.0)).tolist() == [1.0, -1.0]


class FakeStick:
    """A joystick as pygame reports it: axes, one hat, buttons."""

    def __init__(self, axes=(0.0, 0.0), hat=(0, 0), buttons=(0,) * 8) -> None:
        self.axes, self.hat, self.buttons = axes, hat, buttons

    def get_numaxes(self) -> int:
        return len(self.axes)

    def get_axis(self, index: int) -> float:
        return self.axes[index]

    def get_numhats(self) -> int:
        return 1

    def get_hat(self, index: int) -> tuple[int, int]:
        return self.hat

    def get_numbuttons(self) -> int:
        return len(self.buttons)

    def get_button(self, index: int) -> int:
        return self.buttons[index]


def test_the_gamepad_gives_its_stick_and_full_thrust_hat_and_button() -> None:
    pads = GamepadControls()
    pads.sticks = {0: FakeStick(axes=(0.3, -0.9)), 1: FakeStick(axes=(-0.2, 0.1), hat=(1, 0))}
    assert pads.stick() == StickPosition(0.3, -0.9)  # the one pushed furthest
    assert pads.controls() == {"right"}  # the hat, not the stick
    pads.sticks = {0: FakeStick(buttons=(1,) + (0,) * 7)}
    assert pads.controls() == {"main"}  # button A
    pads.sticks = {}
    assert pads.stick() == StickPosition(0.0, 0.0)


def test_the_discrete_lander_still_reads_the_stick_beyond_half_its_travel() -> None:
    from iasa.play.keyboard import HumanPilot

    pilot = HumanPilot()
    pilot.hold(set(), StickPosition(0.6, -0.4))
    assert pilot.action == 2  # toward +x, main off (-0.4 is within half the travel)
    pilot.hold({"main"}, StickPosition(-0.6, 0.0))
    assert pilot.action == 3


# -- flying ------------------------------------------------------------------------------
def test_solo_continuous_flight_executes_and_records_the_persons_commands(tmp_path: Path) -> None:
    received: list[np.ndarray] = []
    holder: dict[str, PlayApp] = {}

    def script(frame):
        if not received and frame.step == 0 and frame.phase == "flying":
            spy_on_lander(holder["app"], received)
        return person(frame)

    config = PlayConfig(
        out=str(tmp_path / "s"), actions="continuous", fps=0, end_pause=0, scale=0.5,
        episodes=2, max_episode_steps=40,
    )  # fmt: skip
    holder["app"] = PlayApp(config, script)
    holder["app"].run()
    episodes, steps = load_session(tmp_path / "s")
    header = (tmp_path / "s" / "episode-0000.csv").read_text().splitlines()[0].split(",")
    assert header == list(step_fields("center", "continuous"))
    assert header[5 + len(STATE_NAMES) : 12 + len(STATE_NAMES)] == COMMAND_COLUMNS
    assert json.loads((tmp_path / "s" / "session.json").read_text())["actions"] == "continuous"
    expected = np.stack([persons_command(t) for t in steps["step"]])
    np.testing.assert_allclose(steps[PILOT].to_numpy(np.float32), expected, atol=1e-7)
    np.testing.assert_array_equal(steps[EXECUTED].to_numpy(), steps[PILOT].to_numpy())
    np.testing.assert_array_equal(np.stack(received), steps[EXECUTED].to_numpy(np.float32))
    assert (steps["copilot_gate"] == -1.0).all() and not steps["intervened"].any()
    assert (steps[COPILOT].to_numpy() == steps[PILOT].to_numpy()).all()
    assert len(episodes) == 2 and set(episodes["method"]) == {"none"}
    assert (episodes["return"] == episodes["penalised_return"]).all()
    # as in a continuous evaluation's steps, the actions are also vectors
    assert steps["pilot_action"].iloc[4].tolist() == steps[PILOT].iloc[4].tolist()
    assert steps["copilot_action"].iloc[0].shape == (3,)


def test_the_copilot_flies_exactly_when_its_gate_is_open(tmp_path: Path, sac_copilot) -> None:
    received: list[np.ndarray] = []
    holder: dict[str, PlayApp] = {}

    def script(frame):
        if not received and frame.step == 0 and frame.phase == "flying":
            spy_on_lander(holder["app"], received)
        return person(frame)

    config = PlayConfig(
        copilot=str(sac_copilot), out=str(tmp_path / "s"), fps=0, end_pause=0, scale=0.5,
        episodes=2, max_episode_steps=40,
    )  # fmt: skip
    holder["app"] = app = PlayApp(config, script)
    assert app.actions == "continuous"  # from the copilot's model, without --actions
    app.run()
    episodes, steps = load_session(tmp_path / "s")
    gate_open = steps["copilot_gate"] > 0
    assert gate_open.any() and (~gate_open).any()  # both cases are exercised
    assert (steps["intervened"] == gate_open).all()
    assert (steps["charged"] == gate_open).all()  # penalty method: every intervention pays
    pilot, copilot = steps[PILOT].to_numpy(), steps[COPILOT].to_numpy()
    expected = np.where(gate_open.to_numpy()[:, None], copilot, pilot)
    np.testing.assert_array_equal(steps[EXECUTED].to_numpy(), expected)
    np.testing.assert_array_equal(np.stack(received), steps[EXECUTED].to_numpy(np.float32))
    np.testing.assert_allclose(steps["reward"], steps["raw_reward"] - 0.1 * gate_open)
    assert (episodes["interventions"] == steps.groupby("episode")["intervened"].sum()).all()
    # the copilot acts as in evaluation: the deterministic actor on state + your command
    observations = np.concatenate([steps[list(STATE_NAMES)], pilot], axis=1)
    proposed = DeterministicActorPolicy.from_models([load_model(sac_copilot)])(observations, pilot)
    np.testing.assert_allclose(steps[[*COPILOT, "copilot_gate"]], proposed, atol=1e-6)
    assert app.flights["assisted"].title.startswith("COPILOT SAC penalty 0.1 ")
    # replaying the executed commands from the recorded seeds gives the recorded flight
    for _, episode in episodes.iterrows():
        rows = steps[steps["episode"] == episode["episode"]]
        lander = PadLunarLander(max_episode_steps=40)
        state, _ = lander.reset(seed=int(episode["episode_seed"]))
        for _, row in rows.iterrows():
            assert np.allclose(state, row[list(STATE_NAMES)].to_numpy(float), atol=1e-6)
            command = row[EXECUTED].to_numpy(np.float32)
            state, raw, terminated, truncated, info = lander.step(command)
            assert raw == pytest.approx(row["raw_reward"], abs=1e-9)
        assert terminated or truncated
        assert info["outcome"] == episode["outcome"]


def test_a_budget_copilot_flies_while_its_budget_lasts(tmp_path: Path) -> None:
    copilot = save_sac_copilot(tmp_path / "budget", "budget", budget=5)
    episodes, steps, _ = fly(tmp_path / "s", copilot=str(copilot), episodes=1)
    gate_open = steps["copilot_gate"] > 0
    left_before = steps["budget_left"].shift(1, fill_value=5)
    assert (steps["intervened"] == (gate_open & (left_before > 0))).all()
    assert (steps["budget_left"] == 5 - steps["intervened"].cumsum()).all()
    exhausted = steps[left_before == 0]
    assert len(exhausted) > 0 and episodes["interventions"].iloc[0] == 5
    np.testing.assert_array_equal(exhausted[EXECUTED].to_numpy(), exhausted[PILOT].to_numpy())
    assert (exhausted["charged"] == (exhausted["copilot_gate"] > 0)).all()


def test_a_continuous_protocol_session_is_summarised(tmp_path: Path, sac_copilot) -> None:
    episodes, _, _ = fly(tmp_path / "s", copilot=str(sac_copilot), protocol=1, seed=1)
    assert episodes["condition"].tolist() == ["assisted", "solo"]  # odd seed: assisted first
    assert episodes["episode_seed"].tolist() == [1, 1]
    summary = summarize_session(episodes).set_index("condition")
    assert summary.loc["solo", "intervention_rate"] == 0.0
    assert summary.loc["assisted", "intervention_rate"] == episodes["intervention_rate"].iloc[0]
    app = typer.Typer()
    register(app)
    result = CliRunner().invoke(app, ["session-summary", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    assert "solo" in result.output and "assisted" in result.output
    from iasa.reporting.report import build_report

    report = build_report(tmp_path / "s")  # the heat maps take a continuous session's steps
    assert report.figures[0].png is not None and report.figures[0].png.is_file()


def test_the_dial_turns_a_conditioned_sac_copilots_lambda_live(tmp_path: Path) -> None:
    copilot = save_sac_copilot(tmp_path / "c", "penalty", seed=1, penalty_range=(0.01, 10.0))
    turns = {2: "assist_more", 3: "assist_more", 8: "assist_less"}  # before steps 2, 3, 8

    def script(frame) -> set:
        return person(frame) | ({turns[frame.step]} if frame.step in turns else set())

    _, steps, app = fly(tmp_path / "s", script, copilot=str(copilot), episodes=1, penalty=1.0)
    flight = app.flights["assisted"]
    values = flight.dial.values
    one = int(np.argmin(abs(np.log(values))))  # the level nearest lambda 1
    lambdas = steps["penalty"].to_numpy()
    assert len(lambdas) > 9 and (lambdas[:2] == 1.0).all()  # as asked, until the dial turns
    assert lambdas[2] == values[one - 1] and (lambdas[3:8] == values[one - 2]).all()
    assert (lambdas[8:] == values[one - 1]).all()
    gate_open = steps["copilot_gate"] > 0
    assert (steps["charged"] == gate_open).all() and gate_open.any()
    np.testing.assert_allclose(steps["reward"], steps["raw_reward"] - lambdas * gate_open)
    # the copilot observes the lambda in force: what it proposes follows the dial
    observations = np.concatenate(
        [steps[list(STATE_NAMES)], steps[PILOT], np.log10(lambdas)[:, None]], axis=1
    )
    proposed = DeterministicActorPolicy.from_models([load_model(copilot)])
    np.testing.assert_allclose(
        steps[[*COPILOT, "copilot_gate"]], proposed(observations, steps[PILOT]), atol=1e-6
    )
    assert flight.title.startswith("COPILOT SAC penalty conditioned, lambda 0.01-10")
    state = app._hud_state(app_episode(app, flight))
    assert state.assistance.startswith(f"assistance {LEVELS - (one - 1)}/{LEVELS}")


# -- the HUD ---------------------------------------------------------------------------------
def test_hud_words_for_commands() -> None:
    assert [engine_power("main", v) for v in (-0.3, 0.0, 0.5, 1.0)] == ["off", "off", "75%", "100%"]
    assert [engine_power("lateral", v) for v in (-1.0, -0.5, 0.3, 0.8)] == [
        "left 100%", "off", "off", "right 80%",
    ]  # fmt: skip
    assert describe_command_override((1.0, -1.0), (0.5, -1.0)) == "main 100%->75%"
    assert describe_command_override((0.0, 0.0), (0.2, 0.9)) == "main off->60%, side off->right 90%"


def test_hud_shows_both_commands_and_who_flies() -> None:
    def draw(intervened: bool) -> np.ndarray:
        surface = pygame.Surface((900, 600))
        state = HudState(
            "COPILOT SAC penalty 0.1", 1, 1, step=3, assisted=True, intervened=intervened,
            pilot_command=(1.0, 0.0), copilot_command=(-0.5, 0.9), gate=0.4 if intervened else -0.4,
            executed_command=(-0.5, 0.9) if intervened else (1.0, 0.0),
        )  # fmt: skip
        Hud(surface.get_size()).draw(surface, state)
        return pygame.surfarray.array3d(surface).swapaxes(0, 1)

    flying, closed = draw(True), draw(False)
    assert (
        count_colour(flying, OVERRIDE_COLOUR, 0) > count_colour(closed, OVERRIDE_COLOUR, 0) + 2000
    )
    assert count_colour(closed, HUD_COLOUR, 0) > 200
    panel = closed[:120, 450:]  # the commands panel, top right, with a bar for each command
    assert count_colour(panel, OVERRIDE_COLOUR, 0) > 100  # the copilot's bars and words
    assert count_colour(panel, (235, 235, 235), 0) > 100  # yours


# -- refusals ------------------------------------------------------------------------------
def one_line_error(*args: str) -> str:
    app = typer.Typer()
    register(app)
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    return result.output


def test_a_copilot_of_the_other_kind_is_refused_in_one_line(tmp_path: Path, sac_copilot) -> None:
    discrete = save_random_copilot(tmp_path / "dqn", "penalty")
    out = str(tmp_path / "s")
    wrong = one_line_error(
        "play", "--copilot", str(discrete), "--actions", "continuous", "--out", out
    )
    assert "discrete-action copilot cannot fly the continuous-action lander" in wrong
    wrong = one_line_error(
        "play", "--copilot", str(sac_copilot), "--actions", "discrete", "--out", out
    )
    assert "continuous-action copilot cannot fly the discrete-action lander" in wrong
    assert "actions: 'jet' is not allowed" in one_line_error(
        "play", "--actions", "jet", "--out", out
    )
    assert not Path(out).exists()
    assert PlayConfig(copilot=str(discrete)).actions == "discrete"  # its own kind by default


def test_the_dial_is_refused_for_a_sac_copilot_not_conditioned(tmp_path: Path, sac_copilot) -> None:
    out = ["--out", str(tmp_path / "s")]
    refused = one_line_error("play", "--copilot", str(sac_copilot), "--penalty", "0.5", *out)
    assert f"--penalty: model {sac_copilot} is not conditioned on the penalty" in refused
    refused = one_line_error("play", "--copilot", str(sac_copilot), "--target-rate", "0.2", *out)
    assert "--target-rate: model" in refused and "is not conditioned" in refused
    refused = one_line_error("play", "--actions", "continuous", "--target-rate", "0.2", *out)
    assert "need a conditioned copilot" in refused
    assert not (tmp_path / "s").exists()


def test_a_session_is_not_resumed_exported_or_pooled_across_landers(tmp_path: Path) -> None:
    fly(tmp_path / "s", episodes=1)
    with pytest.raises(ConfigError, match="its lander differs") as error:
        PlayApp(PlayConfig(out=str(tmp_path / "s"), episodes=2))  # discrete
    assert "\n" not in str(error.value)
    _, steps, _ = fly(tmp_path / "s", episodes=2)  # the same lander resumes it
    assert steps["episode"].tolist()[-1] == 1
    refused = one_line_error("export", str(tmp_path / "s"))
    assert "flown on the continuous lander" in refused
    PlayApp(PlayConfig(out=str(tmp_path / "d"), episodes=1, fps=0, end_pause=0, scale=0.5,
                       max_episode_steps=10), lambda frame: ()).run()  # fmt: skip
    refused = one_line_error("session-summary", str(tmp_path / "s"), str(tmp_path / "d"))
    assert "flown on the discrete and the continuous lander" in refused
