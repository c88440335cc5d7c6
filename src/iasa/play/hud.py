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

    def _status_panel(self, surface: pygame.Surface, state: HudState) -> None:
        lines: list[tuple[str, tuple[int, int, int]]] = [(state.title, HUD_COLOUR)]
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

    def _engine_panel(self, surface: pygame.Surface, state: HudState) -> None:
        if state.pilot_action is None:
            return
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
        if state.intervened:
            pygame.draw.rect(surface, OVERRIDE_COLOUR, surface.get_rect(), width=self.border)
            caption = "COPILOT: " + describe_override(state.pilot_action, state.executed_action)
            image = self.font.render(caption, True, OVERRIDE_COLOUR)
            rect = image.get_rect(midbottom=(self.width // 2, self.height - 3 * self.pad - 12))
            self._panel(surface, rect.inflate(2 * self.pad, self.pad), OVERRIDE_COLOUR)
            surface.blit(image, rect)
        self._status_panel(surface, state)
        self._engine_panel(surface, state)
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
