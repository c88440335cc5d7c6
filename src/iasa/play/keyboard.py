"""Keys and gamepads -> the six actions or a continuous command; the person as a pilot.

Three *engine controls* can be held at once: ``"main"`` (W or Up), ``"left"``
(A or Left: the lateral engine pushing toward -x) and ``"right"`` (D or Right:
toward +x). They combine into one of the six actions with
:func:`action_from_controls`: ``main = a // 3``, ``lateral = a % 3`` with 0
toward -x, 1 off, 2 toward +x; holding left and right together cancels out.
On the continuous lander they give a full-thrust ``[main, lateral]`` command
(:func:`command_from_controls`), and a gamepad's left stick a proportional one
(:func:`stick_command`); :class:`HumanCommandPilot` flies it.
Commands act once per press: ``"pause"`` (P), ``"restart"`` (R), ``"quit"``
(Esc or Q), and for a copilot conditioned on the penalty ``"assist_more"``
(+, = or ]) and ``"assist_less"`` (- or [), which turn the assistance dial.

Held keys are tracked from KEYDOWN/KEYUP events rather than read from
``pygame.key.get_pressed()``, so events posted with ``pygame.event.post``
(headless tests) steer the lander exactly like real key presses.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pygame

from iasa.actions import compose
from iasa.pilots import Pilot

ENGINE_CONTROLS = ("main", "left", "right")
COMMANDS = ("pause", "restart", "quit", "assist_more", "assist_less")

#: Keys held to fire an engine.
KEY_CONTROLS: dict[int, str] = {
    pygame.K_w: "main",
    pygame.K_UP: "main",
    pygame.K_a: "left",
    pygame.K_LEFT: "left",
    pygame.K_d: "right",
    pygame.K_RIGHT: "right",
}
#: Keys pressed once for a command.
KEY_COMMANDS: dict[int, str] = {
    pygame.K_p: "pause",
    pygame.K_r: "restart",
    pygame.K_ESCAPE: "quit",
    pygame.K_q: "quit",
    pygame.K_EQUALS: "assist_more",
    pygame.K_PLUS: "assist_more",
    pygame.K_KP_PLUS: "assist_more",
    pygame.K_RIGHTBRACKET: "assist_more",
    pygame.K_MINUS: "assist_less",
    pygame.K_KP_MINUS: "assist_less",
    pygame.K_LEFTBRACKET: "assist_less",
}

#: Gamepad (SDL's usual Xbox-style numbering): stick or hat left/right steer, A, stick
#: up or hat up fire the main engine; Start pauses, Back restarts; the right and left
#: shoulder buttons turn the assistance up and down.
GAMEPAD_MAIN_BUTTON = 0
GAMEPAD_MORE_BUTTON = 5
GAMEPAD_LESS_BUTTON = 4
GAMEPAD_PAUSE_BUTTON = 7
GAMEPAD_RESTART_BUTTON = 6
GAMEPAD_DEADZONE = 0.5  # discrete: the stick fires an engine beyond half its travel
#: Continuous: the left stick's dead zone (worn sticks rest up to ~0.1 off centre).
STICK_DEADZONE = 0.15
#: Where Gymnasium's continuous lander starts firing: main > 0 (50-100% power over
#: (0, 1]) and |lateral| > 0.5 (50-100% over (0.5, 1]).
MAIN_THRESHOLD, LATERAL_THRESHOLD = 0.0, 0.5


@dataclass(frozen=True)
class StickPosition:
    """An analogue stick held at ``(x, y)`` (SDL's axes: x right, y *down*, each in [-1, 1]);
    a control script may hold one on a frame, as a gamepad's left stick."""

    x: float = 0.0
    y: float = 0.0

    def deflection(self) -> float:
        return max(abs(self.x), abs(self.y))


CENTRED = StickPosition()


def action_from_controls(controls: Iterable[str]) -> int:
    """The action for a set of held engine controls (other names are ignored)."""
    held = set(controls)
    main = int("main" in held)
    left, right = "left" in held, "right" in held
    lateral = 0 if left and not right else 2 if right and not left else 1
    return int(compose(main, lateral))


def controls_of_action(action: int) -> frozenset[str]:
    """The engine controls that fire in ``action`` (the inverse of the above)."""
    main, lateral = divmod(int(action), 3)
    controls = {"main"} if main else set()
    if lateral != 1:
        controls.add("left" if lateral == 0 else "right")
    return frozenset(controls)


def stick_controls(stick: StickPosition) -> set[str]:
    """The engine controls a stick fires on the discrete lander (beyond half its travel)."""
    held: set[str] = set()
    if stick.x < -GAMEPAD_DEADZONE:
        held.add("left")
    if stick.x > GAMEPAD_DEADZONE:
        held.add("right")
    if stick.y < -GAMEPAD_DEADZONE:
        held.add("main")
    return held


def _throttle(value: float) -> float:
    """0 inside the dead zone, else the travel past it scaled to (0, 1]."""
    travel = (min(abs(float(value)), 1.0) - STICK_DEADZONE) / (1.0 - STICK_DEADZONE)
    return max(0.0, travel)


def stick_command(stick: StickPosition) -> tuple[float, float]:
    """The proportional ``(main, lateral)`` command of a stick on the continuous lander.

    Up (``-y``) is the main engine, left/right the lateral one; inside the dead zone
    an engine is off (0), and past it the rest of the travel spans the engine's whole
    throttle, 50% just past the dead zone to 100% at full deflection (main ``(0, 1]``,
    lateral ``±(0.5, 1]``, where Gymnasium's lander fires). Pushing down does nothing.

    >>> stick_command(StickPosition(x=0.1, y=-1.0))  # straight up, x inside the dead zone
    (1.0, 0.0)
    """
    main = _throttle(min(0.0, stick.y))
    side = _throttle(stick.x)
    lateral = (
        0.0
        if side == 0.0
        else float(np.sign(stick.x)) * (LATERAL_THRESHOLD + (1 - LATERAL_THRESHOLD) * side)
    )
    return main, lateral


def command_from_controls(controls: Iterable[str], stick: StickPosition = CENTRED) -> np.ndarray:
    """The person's ``[main, lateral]`` float32 command on the continuous lander.

    Held engine controls (keys, the A button, the hat) give full thrust on their
    engine (main 1, lateral -1 toward -x / +1 toward +x; left and right together
    cancel out); an engine without one follows the stick (:func:`stick_command`);
    nothing held and the stick centred is ``[0, 0]``, both engines off.
    """
    held = set(controls)
    main, lateral = stick_command(stick)
    if "main" in held:
        main = 1.0
    keys = int("right" in held) - int("left" in held)
    if keys:
        lateral = float(keys)
    return np.array([main, lateral], dtype=np.float32)


class KeyboardControls:
    """Held keys from KEYDOWN/KEYUP events; command keys reported once per press."""

    def __init__(self) -> None:
        self.held: set[int] = set()

    def handle(self, event: pygame.event.Event) -> str | None:
        """Update from one event; returns the command it triggers, if any."""
        if event.type == pygame.KEYDOWN:
            if event.key in KEY_COMMANDS:
                return KEY_COMMANDS[event.key]
            self.held.add(event.key)
        elif event.type == pygame.KEYUP:
            self.held.discard(event.key)
        elif event.type == pygame.WINDOWFOCUSLOST:
            self.held.clear()  # the key-up events go to another window
        return None

    def controls(self) -> set[str]:
        return {KEY_CONTROLS[key] for key in self.held if key in KEY_CONTROLS}


class GamepadControls:
    """Every connected joystick, opened as it is plugged in."""

    def __init__(self) -> None:
        pygame.joystick.init()
        self.sticks: dict[int, pygame.joystick.JoystickType] = {}
        for index in range(pygame.joystick.get_count()):
            self._open(index)

    def _open(self, index: int) -> None:
        try:
            stick = pygame.joystick.Joystick(index)
            stick.init()
            self.sticks[stick.get_instance_id()] = stick
        except pygame.error:
            pass  # unplugged between the event and now

    def handle(self, event: pygame.event.Event) -> str | None:
        if event.type == pygame.JOYDEVICEADDED:
            self._open(event.device_index)
        elif event.type == pygame.JOYDEVICEREMOVED:
            self.sticks.pop(event.instance_id, None)
        elif event.type == pygame.JOYBUTTONDOWN:
            if event.button == GAMEPAD_PAUSE_BUTTON:
                return "pause"
            if event.button == GAMEPAD_RESTART_BUTTON:
                return "restart"
            if event.button == GAMEPAD_MORE_BUTTON:
                return "assist_more"
            if event.button == GAMEPAD_LESS_BUTTON:
                return "assist_less"
        return None

    def controls(self) -> set[str]:
        """The full-thrust engine controls held: the hat and the A button (not the stick)."""
        held: set[str] = set()
        for stick in self.sticks.values():
            hat_x, hat_y = stick.get_hat(0) if stick.get_numhats() > 0 else (0, 0)
            if hat_x < 0:
                held.add("left")
            if hat_x > 0:
                held.add("right")
            button = stick.get_numbuttons() > GAMEPAD_MAIN_BUTTON and stick.get_button(
                GAMEPAD_MAIN_BUTTON
            )
            if button or hat_y > 0:
                held.add("main")
        return held

    def stick(self) -> StickPosition:
        """The left stick (axes 0 and 1) pushed furthest of the connected gamepads."""
        positions = [
            StickPosition(
                stick.get_axis(0) if stick.get_numaxes() > 0 else 0.0,
                stick.get_axis(1) if stick.get_numaxes() > 1 else 0.0,
            )
            for stick in self.sticks.values()
        ]
        return max(positions, key=StickPosition.deflection, default=CENTRED)


class HumanPilot(Pilot):
    """The person at the controls: :meth:`act` returns the action of the controls held now.

    The game loop calls :meth:`hold` each frame with the held controls, then
    ``CopilotBatch.observe_pilot()``, so the copilot sees this frame's keys.

    >>> pilot = HumanPilot()
    >>> pilot.hold({"main", "left"})
    >>> int(pilot.act(np.zeros((1, 8)))[0])  # main + lateral toward -x
    3
    """

    name = "human"
    actions = "discrete"  # the lander it flies

    def __init__(self) -> None:
        super().__init__(num_envs=1)
        self.controls: frozenset[str] = frozenset()

    def hold(self, controls: Iterable[str], stick: StickPosition = CENTRED) -> None:
        """Set the engine controls held now (commands and unknown names are ignored) and
        the stick's position (it fires an engine beyond half its travel)."""
        self.controls = (frozenset(controls) | stick_controls(stick)) & frozenset(ENGINE_CONTROLS)

    @property
    def action(self) -> int:
        return action_from_controls(self.controls)

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        return np.full(len(observations), self.action, dtype=np.int64)


class HumanCommandPilot(Pilot):
    """The person on the continuous lander: :meth:`act` returns the ``[main, lateral]``
    command of the controls and stick held now (:func:`command_from_controls`).

    >>> pilot = HumanCommandPilot()
    >>> pilot.hold({"main", "left"})
    >>> pilot.act(np.zeros((1, 8))).tolist()  # full main, full lateral toward -x
    [[1.0, -1.0]]
    """

    name = "human"
    actions = "continuous"
    action_dtype = np.float32
    action_shape = (2,)

    def __init__(self) -> None:
        super().__init__(num_envs=1)
        self.command = np.zeros(2, dtype=np.float32)

    def hold(self, controls: Iterable[str], stick: StickPosition = CENTRED) -> None:
        """Set the command from the engine controls held now and the stick's position."""
        self.command = command_from_controls(controls, stick)

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        return np.tile(self.command, (len(observations), 1))
