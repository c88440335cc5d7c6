"""The game loop: a person flies the lander, a copilot assists, everything is recorded.

The copilot acts through exactly the code used in training and evaluation: a
:class:`~iasa.copilot_env.CopilotBatch` of one lander whose pilot is the
:class:`~iasa.play.keyboard.HumanPilot`, the model's own intervention rule
(lambda frozen at its trained value) and the greedy
:class:`~iasa.learning.policy.PopulationPolicy`. Solo flight is the penalty
method with penalty 0 and the pilot-alone policy, as in
:func:`iasa.evaluation.evaluate_pilot_alone`.

On the continuous lander (``actions="continuous"``) the batch is a
:class:`~iasa.continuous_env.ContinuousCopilotBatch` whose pilot is the
:class:`~iasa.play.keyboard.HumanCommandPilot` (``[main, lateral]`` commands), a
SAC copilot acts with its deterministic policy
(:func:`~iasa.learning.continuous_policy.copilot_policy`, as evaluation does), and
solo flight keeps the gate closed (:func:`~iasa.rollout.gate_closed`). A conditioned
copilot of either kind has the assistance dial (:mod:`iasa.play.dial`).

Each frame: read the controls (pygame events, a gamepad, and an optional
*control script* for tests), let the human pilot act on them
(``observe_pilot``), ask the copilot, step, record the step, draw the
lander's ``rgb_array`` picture scaled into the window with the HUD on top.

With ``learn`` the copilot keeps learning (:mod:`iasa.learning.online`: its
training's replay and update, Double DQN or SAC): each step's transition is
stored, owed updates run in the frame's spare time, and the model is saved in
the session folder after each learning episode. A session folder that already
holds a session with the same settings is resumed: finished episodes count, the
plan continues, and a learning copilot continues from its last saved model.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pygame
import torch

from iasa import __version__
from iasa.calibration import at_penalty, calibrate, check_conditioned, deploy_calibrated
from iasa.console import print_notice
from iasa.continuous_env import ContinuousCopilotBatch
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError, check_choice, check_range, renaming
from iasa.evaluation import _config_columns
from iasa.interventions import InterventionConfig
from iasa.io import FolderLock, check_writable
from iasa.lander import MAX_EPISODE_STEPS, PAD_MODES
from iasa.learning.config import ACTION_KINDS
from iasa.learning.continuous_policy import copilot_policy
from iasa.learning.online import OnlineConfig, OnlineLearner
from iasa.models import Model, load_model, model_dir, observation_layout
from iasa.play.dial import AssistanceDial
from iasa.play.hud import Hud, HudState
from iasa.play.keyboard import (
    CENTRED,
    COMMANDS,
    GamepadControls,
    HumanCommandPilot,
    HumanPilot,
    KeyboardControls,
    StickPosition,
)
from iasa.play.protocol import PlannedEpisode, plain_plan, protocol_plan
from iasa.play.session import (
    ACTION_COLUMNS,
    SESSION_FILE,
    SessionWriter,
    action_fields,
    load_session,
    read_meta,
    recorded_episodes,
    session_actions,
    state_fields,
)
from iasa.play.window import open_window
from iasa.rollout import CopilotPolicy, gate_closed, pilot_alone
from iasa.seeding import CALIBRATION_EPISODES

VIEW_SIZE = (600, 400)  # Gymnasium's Lunar Lander viewport
DEFAULT_FPS = 50  # the environment's own render_fps
#: Per lander (``actions``): its batch, and the copilot that always agrees (solo flight).
LANDERS: dict[str, tuple[type[CopilotBatch], CopilotPolicy]] = {
    "discrete": (CopilotBatch, pilot_alone),
    "continuous": (ContinuousCopilotBatch, gate_closed),
}


#: PlayConfig's learning options and the OnlineConfig field each sets
LEARNING_OPTIONS = {
    "updates_per_step": "updates_per_step",
    "defer": "defer",
    "learning_rate": "learning_rate",
    "explore": "epsilon",
    "rehearsal": "rehearsal",
    "learn_penalty": "penalty",
}


def option_name(name: str) -> str:
    """A PlayConfig field as ``iasa play`` spells its option (``updates-per-step``)."""
    return name.replace("_", "-")


#: an OnlineConfig field as ``iasa play`` names its option, in error messages
ONLINE_OPTION_NAMES = {key: option_name(name) for name, key in LEARNING_OPTIONS.items()}


@dataclass
class PlayConfig:
    """What to fly, validated at construction."""

    copilot: str = "none"  # a model folder (or file), or "none" for solo flight
    pad: str | None = None  # None: the copilot's own pad ("center" when solo)
    episodes: int | None = None  # None: 5 (or the protocol's 2 x N)
    seed: int = 0  # episode k is reset with seed + k
    fps: float = DEFAULT_FPS  # frames (= steps) per second; 0 runs as fast as possible
    scale: float = 1.5  # window size = 600x400 x scale
    out: str | None = None  # session folder; None: sessions/play-{time}
    protocol: int | None = None  # episodes per block of the study protocol
    end_pause: float = 1.5  # seconds the outcome banner stays up
    max_episode_steps: int = MAX_EPISODE_STEPS
    title: str = "iasa play"
    penalty: float | None = None  # a conditioned copilot's starting lambda
    target_rate: float | None = None  # ... or the rate to calibrate its lambda to
    learn: bool = False  # the copilot keeps learning from the assisted episodes
    # with learn, how it learns (the OnlineConfig field of each: LEARNING_OPTIONS):
    updates_per_step: float | None = None  # None: the model's own ratio
    defer: float = 0.0  # share of learning steps it proposes the person's action
    learning_rate: float | None = None  # Adam's step size; None: the model's
    explore: float = 0.0  # share of learning steps that explore
    rehearsal: int = 0  # Double DQN: transitions with its own training pilot, first
    learn_penalty: float | None = None  # the lambda it learns with; None: the one it flies with
    actions: str | None = None  # discrete or continuous; None: the copilot's own (solo: discrete)

    def __post_init__(self) -> None:
        if self.actions is not None:
            check_choice("actions", self.actions, ACTION_KINDS)
        self.actions = self._lander_flown()
        if self.pad is not None:
            check_choice("pad", self.pad, PAD_MODES)
        if self.episodes is not None:
            check_range("episodes", self.episodes, 1)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed: {self.seed!r} is not allowed; it must be a whole number >= 0")
        check_range("fps", self.fps, 0.0, 1000.0)
        check_range("scale", self.scale, 0.25, 6.0)
        check_range("end_pause", self.end_pause, 0.0, 60.0)
        check_range("max_episode_steps", self.max_episode_steps, 1)
        if self.protocol is not None:
            check_range("protocol", self.protocol, 1)
            if self.copilot == "none":
                raise ConfigError("protocol: needs a copilot (--copilot MODEL), not 'none'")
            if self.episodes is not None:
                raise ConfigError("episodes: not with --protocol (it flies 2 x N episodes)")
        if self.penalty is not None and self.target_rate is not None:
            raise ConfigError("penalty and target-rate: give one of them, not both")
        if self.copilot == "none" and (self.penalty is not None or self.target_rate is not None):
            raise ConfigError("penalty/target-rate: need a conditioned copilot (--copilot MODEL)")
        self._check_learning()

    def _lander_flown(self) -> str:
        """The lander flown: the copilot's kind (refused if ``actions`` asks for the other),
        else ``actions`` (solo: discrete by default)."""
        if self.copilot == "none":
            return self.actions or "discrete"
        model = load_model(self.copilot)
        if self.actions is not None:
            model.check_actions(self.actions)
        return model.actions

    def _check_learning(self) -> None:
        if not self.learn:
            defaults = {f.name: f.default for f in fields(self)}
            for name in LEARNING_OPTIONS:
                value = getattr(self, name)
                if value != defaults[name]:  # nan included
                    raise ConfigError(f"{option_name(name)}: {value} is only used with --learn")
            return
        if self.copilot == "none":
            raise ConfigError("learn: needs a copilot to learn (--copilot MODEL), not 'none'")
        if self.out is None:
            raise ConfigError(
                "learn: needs --out FOLDER, the session folder its models are saved in "
                "(and resumed from)"
            )
        self.online()  # checks each learning option

    def online(self) -> OnlineConfig:
        """How the copilot learns (with ``learn``); a bad value is named as its option."""
        values = {key: getattr(self, name) for name, key in LEARNING_OPTIONS.items()}
        with renaming(ONLINE_OPTION_NAMES):
            return OnlineConfig(**values)

    def plan(self) -> list[PlannedEpisode]:
        if self.protocol is not None:
            return protocol_plan(self.protocol, self.seed, learning=self.learn)
        assisted = self.copilot != "none"
        return plain_plan(self.episodes or 5, self.seed, assisted, learning=self.learn)

    def window_size(self) -> tuple[int, int]:
        return round(VIEW_SIZE[0] * self.scale), round(VIEW_SIZE[1] * self.scale)


@dataclass
class Flight:
    """One condition: the batch of one lander, the copilot's policy and how to show it."""

    condition: str  # "solo" or "assisted"
    batch: CopilotBatch
    policy: CopilotPolicy
    title: str
    columns: dict[str, Any]  # the evaluation's config columns for its rows
    dial: AssistanceDial | None = None  # a conditioned copilot's live lambda
    model: Model | None = None  # the copilot as deployed (None: solo)
    pieced: Model | None = None  # a pieced copilot, whose piece follows the dial

    def turn(self, command: str) -> None:
        """Turn the assistance dial (``assist_more`` / ``assist_less``), if there is one."""
        if self.dial is None:
            return
        self.set_penalty(self.dial.more() if command == "assist_more" else self.dial.less())

    def set_penalty(self, value: float) -> None:
        """Fly at lambda ``value`` from the next step (a pieced copilot: with the piece
        whose range holds it)."""
        self.batch.rule.set_penalty(value)
        if self.pieced is not None:
            flown, self.model = self.model.meta["piece"], at_penalty(self.pieced, value)
            if self.model.meta["piece"] != flown:  # a new piece's network (else the same)
                self.policy = copilot_policy([self.model], self.batch)

    @property
    def budget(self) -> int | None:
        return int(self.batch.rule.budget[0]) if self.batch.rule.uses_budget else None


def solo_flight(pilot: HumanPilot | HumanCommandPilot, pad: str, max_episode_steps: int) -> Flight:
    """The person alone on the pilot's lander: penalty method with penalty 0, the copilot
    that always agrees."""
    batch_class, agree = LANDERS[pilot.actions]
    batch = batch_class(
        1,
        pilot=pilot,
        intervention=InterventionConfig.pilot_alone(),
        pad=pad,
        adapt_penalty=False,
        max_episode_steps=max_episode_steps,
        render_mode="rgb_array",
    )
    return Flight("solo", batch, agree, "SOLO FLIGHT", _config_columns(None, "human", pad))


def _count(number: int) -> str:
    """150000 -> "150k", 2000000 -> "2M"."""
    for size, suffix in ((1_000_000, "M"), (1_000, "k")):
        if number >= size:
            return f"{number / size:.3g}{suffix}"
    return str(number)


def copilot_title(model_run: Any, penalty: float) -> str:
    """E.g. ``COPILOT budget 50 (laggy, 500k steps)``, ``COPILOT tolerance alpha=0.7 (...)``;
    a continuous-action copilot ``COPILOT SAC penalty 0.1 (...)``."""
    intervention = model_run.intervention
    name, value = intervention.parameter_name, intervention.parameter
    setting = f"{value:g}" if name == model_run.method else f"{name}={value:g}"
    if model_run.method == "adaptive":
        setting += f", lambda {penalty:.3g}"
    if model_run.conditioned:
        low, high = intervention.penalty_range
        setting = f"conditioned, lambda {low:g}-{high:g}"
    trained = f"{model_run.pilot}, {_count(model_run.steps)} steps"
    kind = "SAC " if model_run.actions == "continuous" else ""
    return f"COPILOT {kind}{model_run.method} {setting} (trained with {trained})"


def piece_label(index: int, pieced: Model) -> str:
    """How the person is told which piece of a pieced copilot flies: ``piece 2/3``."""
    return f"piece {index + 1}/{len(pieced.pieces)}"


def deployed_model(model: Model, penalty: float | None, target_rate: float | None) -> Model:
    """A conditioned copilot at its starting lambda: ``penalty``, the one calibrated to
    ``target_rate`` with its own trained pilot, or the middle of its range."""
    if penalty is None and target_rate is None:
        if not model.conditioned:
            return model
        penalty = model.run.intervention.parameter  # the range's geometric middle
    if target_rate is not None:
        check_conditioned(model, "--target-rate")  # before saying that it calibrates
        print_notice(
            f"calibrating lambda to an intervention rate of {target_rate:g} "
            f"({CALIBRATION_EPISODES} held-out episodes per lambda tried) ..."
        )
        found = calibrate(model, target_rate, CALIBRATION_EPISODES)
        piece = "" if found.piece is None else f", {piece_label(found.piece, model)}"
        print_notice(f"lambda {found.penalty:.3g}{piece} (rate {found.rate:.3f} on those episodes)")
        return deploy_calibrated(model, found)
    return at_penalty(model, penalty)


def copilot_flight(
    path: str,
    pilot: HumanPilot | HumanCommandPilot,
    pad: str | None,
    max_episode_steps: int,
    penalty: float | None = None,
    target_rate: float | None = None,
) -> Flight:
    """A saved copilot of any method, acting through the training/evaluation code (on the
    pilot's lander: a copilot of the other kind is refused)."""
    model = load_model(path)
    run = model.run
    if run.intervention is None:
        raise ConfigError(f"copilot: {path} is a pilot model, not a copilot")
    pad = pad or run.pad
    layout = observation_layout(pad, run.method, run.conditioned, pilot.actions)
    model.check_fits(layout, pilot.actions)
    loaded, model = model, deployed_model(model, penalty, target_rate)
    batch = LANDERS[pilot.actions][0](
        1,
        pilot=pilot,
        intervention=run.intervention,
        pad=pad,
        adapt_penalty=False,
        max_episode_steps=max_episode_steps,
        render_mode="rgb_array",
    )
    batch.rule.set_penalty(model.penalty)  # adaptive lambda frozen at its trained value
    policy = copilot_policy([model], batch)
    title = copilot_title(run, model.penalty)
    dial = (
        AssistanceDial(run.intervention.penalty_range, model.penalty) if model.conditioned else None
    )
    columns = _config_columns(model, "human", pad)
    pieced = loaded if loaded.pieces else None
    return Flight("assisted", batch, policy, title, columns, dial, model, pieced)


# -- the loop ------------------------------------------------------------------------
@dataclass
class Frame:
    """What a control script is told about the frame it is asked controls for."""

    number: int  # frames since the session started (paused and banner frames included)
    episode: int  # index of the episode being flown
    step: int  # steps already taken in it
    condition: str
    phase: str = "flying"  # "flying", "paused" or "ended" (outcome banner)


#: A control script: the controls held (and commands given) on a frame, and optionally a
#: :class:`~iasa.play.keyboard.StickPosition` held as a gamepad's left stick.
ControlScript = Callable[[Frame], Iterable[str | StickPosition]]


@dataclass
class _Episode:
    """The running episode's numbers for the HUD."""

    number: int
    planned: PlannedEpisode
    flight: Flight
    step: int = 0
    score: float = 0.0
    interventions: int = 0
    last: dict[str, Any] = field(default_factory=dict)


class PlayApp:
    """A play session: ``PlayApp(config).run()`` flies the planned episodes and records them.

    ``script`` (tests, demos) is called every frame; the engine controls it
    returns are held on that frame together with the keyboard's and gamepad's
    (a stick position it returns stands for the gamepad's stick, if pushed further),
    and the commands it returns (pause, restart, quit) are given once.
    """

    def __init__(self, config: PlayConfig, script: ControlScript | None = None) -> None:
        # the copilot's and pilots' networks are tiny: a second thread costs more than it
        # gives, and on a busy machine it made single frames take 50 ms (as in training)
        torch.set_num_threads(1)
        self.config = config
        self.script = script
        self.actions: str = config.actions  # resolved by the config: "discrete" or "continuous"
        self.pilot = HumanCommandPilot() if self.actions == "continuous" else HumanPilot()
        self.plan = config.plan()
        self.flights: dict[str, Flight] = {}
        if config.copilot != "none":
            flight = copilot_flight(
                config.copilot,
                self.pilot,
                config.pad,
                config.max_episode_steps,
                config.penalty,
                config.target_rate,
            )
            self.flights["assisted"] = flight
            self.pad = flight.batch.pad
        else:
            self.pad = config.pad or "center"
        if any(p.condition == "solo" for p in self.plan):
            self.flights["solo"] = solo_flight(self.pilot, self.pad, config.max_episode_steps)
        self.keyboard: KeyboardControls | None = None
        self.gamepads: GamepadControls | None = None
        self.frame_number = 0
        self.quit_requested = False
        self.folder = Path(config.out or f"sessions/play-{datetime.now():%Y%m%d-%H%M%S}")
        created = not self.folder.exists()
        check_writable(self.folder)  # before the window opens, not at the first episode
        # one session per folder: a second ``iasa play`` given it is refused before it
        # reads the session (released when run() ends, or here if setting up fails)
        self._lock: FolderLock | None = FolderLock(self.folder).__enter__()
        try:
            self._open_session()
        except BaseException:
            self.close()
            if created and not any(self.folder.iterdir()):  # refused: leave no empty folder
                self.folder.rmdir()
            raise

    def _open_session(self) -> None:
        """Read where the session in the folder stands (if any) and set up learning."""
        config = self.config
        self.resumed = (self.folder / SESSION_FILE).exists()
        if self.resumed:
            check_resumable(self.folder, read_meta(self.folder), self.session_meta())
        self.position, self.next_number, self.time_offset, finished = self._progress()
        self._finished: list[str] = finished
        self.learner: OnlineLearner | None = None
        if config.learn:
            flight = self.flights["assisted"]
            with renaming(ONLINE_OPTION_NAMES):  # e.g. rehearsal for a SAC copilot
                self.learner = OnlineLearner.resume(
                    self.folder, flight.model, flight.batch.rule, config.online(), config.seed
                )
            flight.policy = self.learner.policy  # it flies with the weights it learns

    def close(self) -> None:
        """Release the session folder (:meth:`run` does when it ends)."""
        if self._lock is not None:
            self._lock.__exit__()
            self._lock = None

    def _progress(self) -> tuple[int, int, float, list[str]]:
        """Where a resumed session stands: the plan position (episodes finished by the
        lander), the next episode number, the last recorded time and the outcomes."""
        if not self.resumed:
            return 0, 0, 0.0, []
        recorded = recorded_episodes(self.folder)
        episodes, steps = load_session(self.folder)
        self._restore_dial(steps)
        finished = episodes[~episodes["partial"]]["outcome"].tolist()
        if len(finished) >= len(self.plan):
            raise ConfigError(
                f"out: {str(self.folder)!r} holds a finished session (all {len(self.plan)} "
                "planned episodes are recorded); choose another folder"
            )
        number = max((n for n, _ in recorded), default=-1) + 1
        offset = float(steps["time"].max()) if len(steps) else 0.0
        return len(finished), number, offset, finished

    def _restore_dial(self, steps: pd.DataFrame) -> None:
        """A resumed session's dial stands where the person left it: at the lambda of the
        last assisted step recorded (left where it started, a pieced copilot keeps the
        piece its calibration chose, which in an overlap may not be the dial's)."""
        flight = self.flights.get("assisted")
        if flight is None or flight.dial is None or not len(steps):
            return
        assisted = steps[steps["condition"] == "assisted"]
        if len(assisted) and float(assisted["penalty"].iloc[-1]) != flight.dial.penalty:
            flight.dial.set_penalty(float(assisted["penalty"].iloc[-1]))
            flight.set_penalty(flight.dial.penalty)

    @staticmethod
    def _assistance(flight: Flight) -> str:
        """The HUD's dial line (a pieced copilot: and which of its pieces flies)."""
        if flight.dial is None:
            return ""
        if flight.pieced is None or flight.model is None:
            return flight.dial.describe()
        return flight.dial.describe(piece_label(flight.model.meta["piece"], flight.pieced))

    # -- input -----------------------------------------------------------------------
    def poll(self, episode: _Episode, phase: str) -> tuple[set[str], StickPosition, set[str]]:
        """This frame's held engine controls, stick position and given commands."""
        held: set[str] = set()
        commands: set[str] = set()
        stick = CENTRED
        if self.script is not None:
            frame = Frame(
                self.frame_number, episode.number, episode.step, episode.flight.condition, phase
            )
            for name in self.script(frame):
                if isinstance(name, StickPosition):
                    stick = name
                else:
                    (commands if name in COMMANDS else held).add(name)
        for event in pygame.event.get():
            if event.type == pygame.QUIT:
                commands.add("quit")
                continue
            for source in (self.keyboard, self.gamepads):
                command = source.handle(event)
                if command is not None:
                    commands.add(command)
        held |= self.keyboard.controls() | self.gamepads.controls()
        stick = max(stick, self.gamepads.stick(), key=StickPosition.deflection)
        self.frame_number += 1
        return held, stick, commands

    # -- drawing -------------------------------------------------------------------
    def _picture(self, flight: Flight) -> pygame.Surface:
        frame = flight.batch.landers[0].render()  # [height, width, 3] RGB
        height, width, _ = frame.shape
        surface = pygame.image.frombuffer(frame.tobytes(), (width, height), "RGB").convert()
        return pygame.transform.smoothscale(surface, self.screen.get_size())

    def _hud_state(self, episode: _Episode, **overrides: Any) -> HudState:
        flight, last = episode.flight, episode.last
        note = ""
        phase = flight.condition
        if self.learner is not None and flight.condition == "assisted":
            phase += ", learning" if episode.planned.learning else ", frozen"
        if self.config.protocol is not None:
            block = episode.planned.block
            blocks = 3 if self.config.learn else 2
            note = f"protocol block {block + 1}/{blocks}: {phase}"
        if self.learner is not None and episode.planned.learning:
            learner = self.learner
            note += f"{'   ' if note else ''}LEARNING: {learner.updates} updates"
        state = HudState(
            title=flight.title,
            episode=len(self._finished) + 1,
            episodes=len(self.plan),
            step=episode.step,
            score=episode.score,
            assisted=flight.condition == "assisted",
            interventions=episode.interventions,
            intervention_rate=episode.interventions / max(1, episode.step),
            budget=flight.budget,
            budget_left=last.get("budget_left", flight.budget),
            **self._actions_shown(last),
            intervened=bool(last.get("intervened", False)),
            note=note,
            assistance=self._assistance(flight),
        )
        for name, value in overrides.items():
            setattr(state, name, value)
        return state

    def _actions_shown(self, last: dict[str, Any]) -> dict[str, Any]:
        """The HUD's actions: the last step's (before an episode's first step, yours as
        held now); on the continuous lander commands, the copilot's and the gate."""
        if self.actions == "discrete":
            pilot_action = last.get("pilot_action", self.pilot.action)
            return {"pilot_action": pilot_action, "executed_action": last.get("executed_action")}
        if not last:
            return {"pilot_command": tuple(self.pilot.command.tolist())}
        return {
            "pilot_command": (last["pilot_main"], last["pilot_lateral"]),
            "copilot_command": (last["copilot_main"], last["copilot_lateral"]),
            "gate": last["copilot_gate"],
            "executed_command": (last["executed_main"], last["executed_lateral"]),
        }

    def _show(self, picture: pygame.Surface, state: HudState) -> None:
        self.screen.blit(picture, (0, 0))
        self.hud.draw(self.screen, state)
        pygame.display.flip()

    # -- one episode -------------------------------------------------------------------
    def _step(
        self, episode: _Episode, held: set[str], stick: StickPosition
    ) -> tuple[bool, dict[str, Any]]:
        """One step of the running episode; returns whether it ended and the recorded row."""
        batch = episode.flight.batch
        self.pilot.hold(held, stick)
        batch.observe_pilot()  # the copilot sees this frame's keys
        observations = batch.observations()
        state = batch.states[0].copy()
        copilot_action = episode.flight.policy(observations, batch.pilot_actions)
        reward, terminated, truncated, infos = batch.step(np.asarray(copilot_action))
        learning = episode.planned.learning and self.learner is not None
        if learning:
            self.learner.record(
                observations,
                infos["copilot_action"][0],
                float(infos["raw_reward"][0]),
                bool(infos["charged"][0]),
                bool(terminated[0]),
            )
        row: dict[str, Any] = {
            "time": round(time.perf_counter() - self.started, 4),
            "episode": episode.number,
            "episode_seed": episode.planned.seed,
            "condition": episode.flight.condition,
            "step": episode.step,
            **dict(zip(state_fields(batch.pad), state.tolist(), strict=True)),
            **action_fields(self.actions, *(infos[k][0] for k in ACTION_COLUMNS)),
            "intervened": int(infos["intervened"][0]),
            "charged": int(infos["charged"][0]),
            "reward": float(reward[0]),
            "raw_reward": float(infos["raw_reward"][0]),
            "penalty": float(infos["penalty"][0]),
            "budget_left": int(infos["budget_left"][0]) if "budget_left" in infos else -1,
            "outcome": str(infos["outcome"][0]),
            "learning": int(learning),
        }
        self.writer.record(row)
        episode.step += 1
        episode.score += row["raw_reward"]
        episode.interventions = int(infos["interventions"][0])
        episode.last = row
        return bool(terminated[0] or truncated[0]), row

    def _learn_until(self, frame_started: float, fps: float) -> None:
        """Owed updates in the frame's spare time (see :mod:`iasa.learning.online`)."""
        if self.learner is None:
            return
        deadline = None if not fps else frame_started + self.learner.config.frame_share / fps
        self.learner.work(deadline)

    def _end_episode(self, episode: _Episode, status: str) -> None:
        """Close the episode's file; after a learning episode save the model it made."""
        self.writer.end_episode(status)
        if self.learner is None or not episode.planned.learning:
            return
        if self.learner.end_episode(episode.flight.batch.observations()):
            self.learner.save(self.folder, episode.number)

    def _fly(self, planned: PlannedEpisode, number: int) -> str:
        """Fly one episode: ``"finished"``, ``"restarted"`` or ``"quit"``."""
        flight = self.flights[planned.condition]
        episode = _Episode(number, planned, flight)
        flight.batch.reset_one(0, planned.seed)
        if self.learner is not None:
            self.learner.start_episode(number, planned.learning and flight.condition == "assisted")
        self.writer.start_episode(number)
        picture = self._picture(flight)
        paused = False
        fps = self.config.fps
        while True:
            frame_started = time.perf_counter()
            held, stick, commands = self.poll(episode, "paused" if paused else "flying")
            if "quit" in commands:
                self._end_episode(episode, "quit")
                return "quit"
            if "restart" in commands:
                self._end_episode(episode, "restarted")
                return "restarted"
            if "pause" in commands:
                paused = not paused
            for command in commands & {"assist_more", "assist_less"}:
                flight.turn(command)
            if paused:
                self._show(picture, self._hud_state(episode, paused=True))
                self._learn_until(frame_started, min(fps or 30, 30))
                self.clock.tick(min(fps or 30, 30))
                continue
            ended, row = self._step(episode, held, stick)
            picture = self._picture(flight)
            self._show(picture, self._hud_state(episode))
            self._learn_until(frame_started, fps)
            self.clock.tick(fps)
            if ended:
                self._end_episode(episode, "finished")
                self._finished.append(row["outcome"])
                return self._banner(episode, picture, row["outcome"])

    def _banner(self, episode: _Episode, picture: pygame.Surface, outcome: str) -> str:
        """Show the outcome for ``end_pause`` seconds (quit still works)."""
        state = self._hud_state(episode, outcome=outcome)
        state.episode -= 1  # the counter already moved on
        until = time.perf_counter() + self.config.end_pause
        while True:
            _, _, commands = self.poll(episode, "ended")
            self._show(picture, state)
            if "quit" in commands:
                self.quit_requested = True
                return "finished"
            if time.perf_counter() >= until:
                return "finished"
            self.clock.tick(min(self.config.fps or 30, 30))

    # -- the session -------------------------------------------------------------------
    def session_meta(self) -> dict[str, Any]:
        config = self.config
        return {
            "package_version": __version__,
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "pilot": "human",
            "actions": self.actions,
            "pad": self.pad,
            "seed": config.seed,
            "fps": config.fps,
            "copilot": config.copilot,
            "copilot_path": _resolved(config.copilot),
            "protocol": config.protocol,
            "max_episode_steps": config.max_episode_steps,
            "learn": config.learn,
            "online": asdict(config.online()) if config.learn else None,
            "plan": [
                {"condition": p.condition, "seed": p.seed, "block": p.block, "learning": p.learning}
                for p in self.plan
            ],
            "columns": {name: flight.columns for name, flight in self.flights.items()},
            "titles": {name: flight.title for name, flight in self.flights.items()},
        }

    def run(self) -> Path:
        """Open the window, fly the plan, record it; returns the session folder."""
        try:
            self.screen = open_window(self.config.window_size(), self.config.title)
            self.hud = Hud(self.screen.get_size())
            self.keyboard = KeyboardControls()
            self.gamepads = GamepadControls()
            self.clock = pygame.time.Clock()
            self.writer = SessionWriter(self.folder, self.session_meta(), resume=self.resumed)
            self.started = time.perf_counter() - self.time_offset
            position, number = self.position, self.next_number
            try:
                while position < len(self.plan) and not self.quit_requested:
                    result = self._fly(self.plan[position], number)
                    number += 1
                    if result == "quit":
                        break
                    if result == "finished":
                        position += 1
            finally:
                self.writer.close("quit")
        finally:
            for flight in self.flights.values():
                flight.batch.landers[0].close()
            pygame.joystick.quit()
            pygame.display.quit()
            self.close()
        return self.folder


def _resolved(copilot: str) -> str:
    return copilot if copilot == "none" else str(model_dir(copilot).resolve())


#: What a session folder must agree on to be resumed (fps, window and pauses may differ).
RESUME_KEYS = (
    "pilot", "actions", "pad", "seed", "copilot_path", "protocol", "max_episode_steps", "learn",
    "online", "columns",
)  # fmt: skip


def _comparable(key: str, meta: dict[str, Any]) -> Any:
    """``meta[key]`` as it compares across versions (JSON text: NaN equals NaN)."""
    value = meta.get(key)
    if key == "copilot_path" and value is None:  # sessions before resuming: the path given
        value = _resolved(meta.get("copilot", "none"))
    if key == "columns":  # the model's path as given differs by working folder
        value = {c: {k: v for k, v in cols.items() if k != "model"} for c, cols in value.items()}
    if key == "learn":
        value = bool(value)
    if key == "actions":  # sessions before the continuous lander: discrete
        value = session_actions(meta)
    return json.dumps(value, sort_keys=True)


def check_resumable(folder: Path, recorded: dict[str, Any], wanted: dict[str, Any]) -> None:
    """Raise unless the session in ``folder`` was started with the settings wanted now."""
    for key in RESUME_KEYS:
        before, now = _comparable(key, recorded), _comparable(key, wanted)
        if before != now:
            shown = {"copilot_path": "copilot", "columns": "copilot settings", "actions": "lander"}
            shown = shown.get(key, key)
            detail = f": {before} there, {now} now" if len(before) + len(now) < 160 else ""
            raise ConfigError(
                f"out: {str(folder)!r} holds another session (its {shown} differs{detail}); "
                "choose another folder, or the same options to resume it"
            )
    # more episodes (a larger --episodes) extend a plan; others must match it
    before, now = ([{"learning": False, **e} for e in m["plan"]] for m in (recorded, wanted))
    shared = min(len(before), len(now))
    if before[:shared] != now[:shared]:
        raise ConfigError(
            f"out: {str(folder)!r} holds another session (its episode plan differs: other "
            "seeds, protocol or conditions); choose another folder, or the same options to "
            "resume it"
        )
