"""Keys and gamepads -> the six actions, and the person at the controls as a pilot.

Three *engine controls* can be held at once: ``"main"`` (W or Up), ``"left"``
(A or Left: the lateral engine pushing toward -x) and ``"right"`` (D or Right:
toward +x). They combine into one of the six actions with
:func:`action_from_controls`: ``main = a // 3``, ``lateral = a % 3`` with 0
toward -x, 1 off, 2 toward +x; holding left and right together cancels out.
Commands act once per press: ``"pause"`` (P), ``"restart"`` (R), ``"quit"``
(Esc or Q), and for a copilot conditioned on the penalty ``"assist_more"``
(+, = or ]) and ``"assist_less"`` (- or [), which turn the assistance dial.

Held keys are tracked from KEYDOWN/KEYUP events rather than read from
``pygame.key.get_pressed()``, so events posted with ``pygame.event.post``
(headless tests) steer the lander exactly like real key presses.
"""

from __future__ import annotations

from collections.abc import Iterable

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
GAMEPAD_DEADZONE = 0.5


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
        held: set[str] = set()
        for stick in self.sticks.values():
            x = stick.get_axis(0) if stick.get_numaxes() > 0 else 0.0
            y = stick.get_axis(1) if stick.get_numaxes() > 1 else 0.0
            hat_x, hat_y = stick.get_hat(0) if stick.get_numhats() > 0 else (0, 0)
            if x < -GAMEPAD_DEADZONE or hat_x < 0:
                held.add("left")
            if x > GAMEPAD_DEADZONE or hat_x > 0:
                held.add("right")
            button = stick.get_numbuttons() > GAMEPAD_MAIN_BUTTON and stick.get_button(
                GAMEPAD_MAIN_BUTTON
            )
            if button or y < -GAMEPAD_DEADZONE or hat_y > 0:
                held.add("main")
        return held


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

    def __init__(self) -> None:
        super().__init__(num_envs=1)
        self.controls: frozenset[str] = frozenset()

    def hold(self, controls: Iterable[str]) -> None:
        """Set the engine controls held now (commands and unknown names are ignored)."""
        self.controls = frozenset(controls) & frozenset(ENGINE_CONTROLS)

    @property
    def action(self) -> int:
        return action_from_controls(self.controls)

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        return np.full(len(observations), self.action, dtype=np.int64)
