"""The heads-up display drawn over Gymnasium's Lunar Lander picture.

Legend (see ``docs/play.md``):

- top-left panel (cyan frame): who flies (solo, or the copilot's method and
  parameter), episode and step, the score (the game's reward summed over the
  episode, without the copilot's intervention penalty), the interventions so
  far and their rate, for budget copilots the budget left with a bar, and for
  a copilot conditioned on the penalty the assistance dial (level, lambda);
- top-right panel: the engines, one row for the person ("you") and one for
  what the lander executes ("ship"): left arrow = lateral engine pushing
  toward -x, up arrow = main engine, right arrow = toward +x; a lit box is an
  engine on; a box drawn orange is an engine the copilot changed;
- on the continuous lander the top-right panel holds bars instead: one row for
  your ``[main, lateral]`` command ("you") and one for the copilot's ("copilot"),
  each engine's bar filled from 0 to the command (bright where the engine fires:
  main > 0, |lateral| > 0.5; the shaded part of a bar is where it is off) with the
  power it gives, the row being executed marked, and the gate below them (open:
  the copilot flies; closed: you fly);
- an orange frame around the whole picture, and a caption saying which engine
  was changed, on every frame where the copilot overrode the person;
- at the end of an episode a banner with the outcome (landed, landed off the
  pad, crashed, timed out), the score and the intervention rate; "PAUSED" while paused;
- the key reminder at the bottom.
"""

from __future__ import annotations

from dataclasses import dataclass

import pygame

from iasa.actions import lateral_engine, main_engine
from iasa.play.keyboard import LATERAL_THRESHOLD, MAIN_THRESHOLD

HUD_COLOUR = (0, 200, 255)  # panel frames and titles
TEXT_COLOUR = (235, 235, 235)
DIM_COLOUR = (120, 120, 120)
OVERRIDE_COLOUR = (255, 140, 0)  # the copilot changed the person's action
PANEL_FILL = (10, 10, 30, 190)
OUTCOME_STYLE = {
    "success": ("LANDED", (70, 220, 90)),
    "off_pad": ("LANDED OFF THE PAD", (170, 210, 80)),
    "crash": ("CRASHED", (240, 70, 60)),
    "timeout": ("TIMED OUT", (240, 200, 60)),
}
LATERAL_NAMES = ("left", "off", "right")
KEY_HELP = "W/Up main engine   A/Left, D/Right side engines   P pause   R restart   Esc/Q quit"
BAR_OFF_FILL = (55, 55, 75)  # the part of a command bar where the engine is off


@dataclass
class HudState:
    """Everything the display shows for one frame."""

    title: str  # "SOLO" or the copilot's description
    episode: int  # 1-based
    episodes: int
    step: int = 0
    score: float = 0.0  # raw return so far
    assisted: bool = False
    interventions: int = 0
    intervention_rate: float = 0.0
    budget: int | None = None
    budget_left: int | None = None
    pilot_action: int | None = None
    executed_action: int | None = None
    intervened: bool = False
    paused: bool = False
    outcome: str | None = None  # set during the end-of-episode pause
    note: str = ""  # e.g. the protocol block
    assistance: str = ""  # the assistance dial of a conditioned copilot
    # the continuous lander (pilot_command set): [main, lateral] commands and the gate
    pilot_command: tuple[float, float] | None = None  # yours
    copilot_command: tuple[float, float] | None = None  # the copilot's proposal
    gate: float | None = None  # > 0: the copilot asks to fly
    executed_command: tuple[float, float] | None = None


def describe_override(pilot_action: int, executed_action: int) -> str:
    """Which engine the copilot changed, e.g. ``"main engine off->on, side right->off"``."""
    parts = []
    main_pilot, main_done = int(main_engine(pilot_action)), int(main_engine(executed_action))
    if main_pilot != main_done:
        parts.append(f"main engine {'on' if main_pilot else 'off'}->{'on' if main_done else 'off'}")
    side_pilot, side_done = int(lateral_engine(pilot_action)), int(lateral_engine(executed_action))
    if side_pilot != side_done:
        parts.append(f"side {LATERAL_NAMES[side_pilot]}->{LATERAL_NAMES[side_done]}")
    return ", ".join(parts)


def engine_power(engine: str, command: float) -> str:
    """What a command does to Gymnasium's continuous lander: ``"off"``, ``"75%"``
    (main) or ``"left 60%"`` / ``"right 100%"`` (lateral)."""
    if engine == "main":
        return "off" if command <= MAIN_THRESHOLD else f"{50 + 50 * min(command, 1.0):.0f}%"
    if abs(command) <= LATERAL_THRESHOLD:
        return "off"
    return f"{'left' if command < 0 else 'right'} {100 * min(abs(command), 1.0):.0f}%"


def describe_command_override(pilot: tuple[float, float], executed: tuple[float, float]) -> str:
    """What the copilot's command changed, e.g. ``"main off->78%, side left 100%->off"``."""
    parts = []
    for k, (engine, label) in enumerate((("main", "main"), ("lateral", "side"))):
        before, after = engine_power(engine, pilot[k]), engine_power(engine, executed[k])
        if before != after:
            parts.append(f"{label} {before}->{after}")
    return ", ".join(parts) or "same engines as yours"


class Hud:
    """Draws a :class:`HudState` onto the window surface."""

    def __init__(self, size: tuple[int, int]) -> None:
        pygame.font.init()
        self.width, self.height = size
        unit = max(16, round(self.height / 28))
        self.font = pygame.font.Font(None, unit + 4)
        self.small = pygame.font.Font(None, unit)
        self.big = pygame.font.Font(None, unit * 4)
        self.pad = max(4, unit // 3)
        self.border = max(4, unit // 3)

    # -- pieces ------------------------------------------------------------------
    def _text(
        self, surface: pygame.Surface, text: str, pos: tuple[int, int], font=None, colour=None
    ) -> pygame.Rect:
        image = (font or self.font).render(text, True, colour or TEXT_COLOUR)
        return surface.blit(image, pos)

    def _panel(self, surface: pygame.Surface, rect: pygame.Rect, colour=HUD_COLOUR) -> None:
        fill = pygame.Surface(rect.size, pygame.SRCALPHA)
        fill.fill(PANEL_FILL)
        surface.blit(fill, rect.topleft)
        pygame.draw.rect(surface, colour, rect, width=2)

    def _status_panel(self, surface: pygame.Surface, state: HudState, right: int) -> None:
        """The status panel, kept left of ``right`` (a long title is split at its " (")."""
        title = [state.title]
        if self.font.size(state.title)[0] + 3 * self.pad > right and " (" in state.title:
            head, _, tail = state.title.partition(" (")
            title = [head, "(" + tail]
        lines: list[tuple[str, tuple[int, int, int]]] = [(t, HUD_COLOUR) for t in title]
        if state.note:
            lines.append((state.note, TEXT_COLOUR))
        lines.append((f"episode {state.episode}/{state.episodes}   step {state.step}", TEXT_COLOUR))
        lines.append((f"score {state.score:8.1f}", TEXT_COLOUR))
        if state.assisted:
            rate = f"{state.intervention_rate:.0%}" if state.step else "-"
            lines.append((f"interventions {state.interventions} ({rate})", TEXT_COLOUR))
        if state.budget is not None:
            lines.append((f"budget left {state.budget_left}/{state.budget}", TEXT_COLOUR))
        if state.assistance:
            lines.append((state.assistance, HUD_COLOUR))
        line_height = self.font.get_linesize()
        width = max(self.font.size(text)[0] for text, _ in lines) + 2 * self.pad
        width = max(width, self.width // 4)
        bar = state.budget is not None
        height = len(lines) * line_height + 2 * self.pad + (line_height // 2 if bar else 0)
        rect = pygame.Rect(self.pad, self.pad, width, height)
        self._panel(surface, rect)
        y = rect.top + self.pad
        for text, colour in lines:
            self._text(surface, text, (rect.left + self.pad, y), colour=colour)
            y += line_height
        if bar:
            outline = pygame.Rect(rect.left + self.pad, y, width - 2 * self.pad, line_height // 3)
            fraction = (state.budget_left or 0) / max(1, state.budget or 0)
            filled = outline.copy()
            filled.width = round(outline.width * fraction)
            pygame.draw.rect(surface, HUD_COLOUR, filled)
            pygame.draw.rect(surface, TEXT_COLOUR, outline, width=1)

    def _engine_box(
        self, surface: pygame.Surface, rect: pygame.Rect, kind: str, on: bool, changed: bool
    ) -> None:
        colour = OVERRIDE_COLOUR if changed else (TEXT_COLOUR if on else DIM_COLOUR)
        pygame.draw.rect(surface, colour, rect, width=2)
        cx, cy = rect.center
        r = rect.width // 3
        points = {
            "left": [(cx - r, cy), (cx + r, cy - r), (cx + r, cy + r)],
            "main": [(cx, cy - r), (cx - r, cy + r), (cx + r, cy + r)],
            "right": [(cx + r, cy), (cx - r, cy - r), (cx - r, cy + r)],
        }[kind]
        if on:
            pygame.draw.polygon(surface, colour, points)
        else:
            pygame.draw.polygon(surface, colour, points, width=1)

    @staticmethod
    def _engines(action: int) -> dict[str, bool]:
        lateral = int(lateral_engine(action))
        return {"left": lateral == 0, "main": bool(main_engine(action)), "right": lateral == 2}

    def _engine_panel(self, surface: pygame.Surface, state: HudState) -> int:
        """The discrete lander's engines (yours, the ship's); returns the panel's left edge."""
        if state.pilot_action is None:
            return self.width
        box = self.font.get_linesize() + self.pad
        label_width = max(self.small.size(t)[0] for t in ("you", "ship")) + self.pad
        rows = [("you", state.pilot_action)]
        if state.assisted and state.executed_action is not None:
            rows.append(("ship", state.executed_action))
        width = label_width + 3 * (box + self.pad) + 2 * self.pad
        height = len(rows) * (box + self.pad) + self.pad
        rect = pygame.Rect(self.width - width - self.pad, self.pad, width, height)
        self._panel(surface, rect)
        person = self._engines(state.pilot_action)
        for row, (label, action) in enumerate(rows):
            y = rect.top + self.pad + row * (box + self.pad)
            self._text(surface, label, (rect.left + self.pad, y + box // 4), font=self.small)
            engines = self._engines(action)
            for column, kind in enumerate(("left", "main", "right")):
                x = rect.left + self.pad + label_width + column * (box + self.pad)
                changed = label == "ship" and engines[kind] != person[kind]
                self._engine_box(surface, pygame.Rect(x, y, box, box), kind, engines[kind], changed)
        return rect.left

    def _command_bar(
        self, surface: pygame.Surface, rect: pygame.Rect, engine: str, command: float, colour
    ) -> None:
        """One engine's command over [-1, 1], filled from 0; shaded where it is off."""
        threshold = MAIN_THRESHOLD if engine == "main" else LATERAL_THRESHOLD
        centre = rect.centerx
        half = rect.width / 2

        def x_of(value: float) -> int:
            return round(centre + half * max(-1.0, min(1.0, value)))

        low = -1.0 if engine == "main" else -threshold
        off = pygame.Rect(x_of(low), rect.top, x_of(threshold) - x_of(low), rect.height)
        pygame.draw.rect(surface, BAR_OFF_FILL, off)
        fires = (command > threshold) if engine == "main" else abs(command) > threshold
        left, right = sorted((x_of(0.0), x_of(command)))
        inner = rect.inflate(0, -rect.height // 3)
        fill = pygame.Rect(left, inner.top, max(2, right - left), inner.height)
        pygame.draw.rect(surface, colour if fires else DIM_COLOUR, fill)
        pygame.draw.line(surface, TEXT_COLOUR, (centre, rect.top), (centre, rect.bottom - 1))
        pygame.draw.rect(surface, DIM_COLOUR, rect, width=1)

    def _gate_line(self, state: HudState) -> tuple[str, str, tuple[int, int, int]]:
        """The gate's state (text, detail, colour): who flies."""
        detail = "" if state.gate is None else f"  (gate {state.gate:+.2f})"
        if state.intervened:
            return "GATE OPEN: copilot flies", detail, OVERRIDE_COLOUR
        if state.gate is not None and state.gate > 0:  # a budget copilot with none left
            return "GATE OPEN, no budget: you fly", detail, TEXT_COLOUR
        return "GATE CLOSED: you fly", detail, TEXT_COLOUR

    def _command_panel(self, surface: pygame.Surface, state: HudState) -> int:
        """The continuous lander's commands (yours, the copilot's) and the gate; returns
        the panel's left edge."""
        line, small = self.font.get_linesize(), self.small.get_linesize()
        label_width = max(self.small.size(t)[0] for t in ("you", "copilot")) + self.pad
        bar = max(48, self.width // 14)
        column = bar + self.pad + self.small.size("R 100%")[0] + self.pad
        rows = [("you", state.pilot_command)]
        if state.assisted and state.copilot_command is not None:
            rows.append(("copilot", state.copilot_command))
        width = 2 * self.pad + label_width + 2 * column
        height = 2 * self.pad + small + len(rows) * (line + self.pad)
        if state.assisted:
            gate, detail, gate_colour = self._gate_line(state)
            gate_width = self.font.size(gate)[0] + self.small.size(detail)[0]
            width = max(width, gate_width + 2 * self.pad)
            height += line
        rect = pygame.Rect(self.width - width - self.pad, self.pad, width, height)
        self._panel(surface, rect)
        x = rect.left + self.pad + label_width
        y = rect.top + self.pad
        for k, name in enumerate(("main engine", "side engine")):
            self._text(surface, name, (x + k * column, y), self.small, DIM_COLOUR)
        y += small
        for label, command in rows:
            flying = (label == "copilot") == state.intervened  # the row the lander executes
            colour = OVERRIDE_COLOUR if label == "copilot" else TEXT_COLOUR
            text_y = y + (line - small) // 2
            self._text(surface, label, (rect.left + self.pad, text_y), self.small,
                       colour if flying else DIM_COLOUR)  # fmt: skip
            for k, engine in enumerate(("main", "lateral")):
                value = float(command[k])
                bar_rect = pygame.Rect(x + k * column, y, bar, line)
                self._command_bar(surface, bar_rect, engine, value, colour)
                power = engine_power(engine, value).replace("left ", "L ").replace("right ", "R ")
                self._text(surface, power, (bar_rect.right + self.pad, text_y), self.small, colour)
            if flying and state.assisted:
                frame = pygame.Rect(rect.left + 2, y - 2, rect.width - 4, line + 4)
                pygame.draw.rect(surface, colour, frame, width=1)
            y += line + self.pad
        if state.assisted:
            shown = self._text(surface, gate, (rect.left + self.pad, y), colour=gate_colour)
            self._text(surface, detail, (shown.right, y + (line - small) // 2), self.small,
                       DIM_COLOUR)  # fmt: skip
        return rect.left

    def _centered(self, surface: pygame.Surface, lines, y: int) -> None:
        for text, font, colour in lines:
            image = font.render(text, True, colour)
            rect = image.get_rect(midtop=(self.width // 2, y))
            backdrop = rect.inflate(2 * self.pad, self.pad)
            self._panel(surface, backdrop, colour)
            surface.blit(image, rect)
            y = backdrop.bottom + self.pad

    # -- the whole display ---------------------------------------------------------
    def draw(self, surface: pygame.Surface, state: HudState) -> None:
        continuous = state.pilot_command is not None
        if state.intervened and state.outcome is None:  # not on the episode's outcome banner
            pygame.draw.rect(surface, OVERRIDE_COLOUR, surface.get_rect(), width=self.border)
            if continuous:
                change = describe_command_override(state.pilot_command, state.executed_command)
                caption = "COPILOT FLYING: " + change
            else:
                caption = "COPILOT: " + describe_override(state.pilot_action, state.executed_action)
            image = self.font.render(caption, True, OVERRIDE_COLOUR)
            rect = image.get_rect(midbottom=(self.width // 2, self.height - 3 * self.pad - 12))
            self._panel(surface, rect.inflate(2 * self.pad, self.pad), OVERRIDE_COLOUR)
            surface.blit(image, rect)
        if continuous:
            right = self._command_panel(surface, state)
        else:
            right = self._engine_panel(surface, state)
        self._status_panel(surface, state, right)
        self._text(
            surface,
            KEY_HELP,
            (self.pad + self.border, self.height - self.small.get_linesize() - self.border),
            font=self.small,
            colour=DIM_COLOUR,
        )
        if state.outcome is not None:
            label, colour = OUTCOME_STYLE.get(state.outcome, (state.outcome.upper(), TEXT_COLOUR))
            detail = f"score {state.score:.1f}"
            if state.assisted:
                detail += f"   interventions {state.intervention_rate:.0%}"
            self._centered(
                surface,
                [(label, self.big, colour), (detail, self.font, TEXT_COLOUR)],
                self.height // 3,
            )
        elif state.paused:
            self._centered(
                surface,
                [
                    ("PAUSED", self.big, HUD_COLOUR),
                    ("P resume   R restart   Esc quit", self.font, TEXT_COLOUR),
                ],
                self.height // 3,
            )
