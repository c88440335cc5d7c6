"""Opening the game window, or saying clearly why there is none (light: pygame only).

Without a display ``iasa play`` must fail at once with a one-line reason,
before the slow imports (PyTorch) and without hanging: :func:`check_display`
looks at the environment, :func:`probe_display` asks SDL which video driver
it found (it silently falls back to an invisible one when no real one works).
"""

from __future__ import annotations

import os
import sys

import pygame

from iasa.errors import ConfigError

HEADLESS_DRIVERS = ("dummy", "offscreen")  # SDL video drivers that show nothing


class DisplayError(ConfigError):
    """No window can be opened (no display, or SDL cannot use it)."""


def _display_name() -> str:
    return os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or "none"


def check_display() -> None:
    """Raise :class:`DisplayError` quickly when there is obviously no display to use."""
    driver = os.environ.get("SDL_VIDEODRIVER", "").lower()
    if driver in HEADLESS_DRIVERS:
        return
    no_display = not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")
    if sys.platform.startswith("linux") and no_display:
        raise DisplayError(
            "no display: neither DISPLAY nor WAYLAND_DISPLAY is set, so no window can open "
            "(run it on a desktop or under Xvfb, or set SDL_VIDEODRIVER=dummy for a headless run)"
        )


def probe_display() -> None:
    """Initialise SDL's video and raise :class:`DisplayError` unless a real window can open."""
    check_display()
    shown = _display_name()
    try:
        pygame.display.init()
    except pygame.error as error:
        pygame.display.quit()
        raise DisplayError(f"cannot open a window on display {shown!r}: {error}") from None
    driver = pygame.display.get_driver()
    asked = os.environ.get("SDL_VIDEODRIVER", "").lower()
    if driver in HEADLESS_DRIVERS and driver != asked:
        # SDL falls back to an invisible driver when no real one works.
        pygame.display.quit()
        raise DisplayError(
            f"cannot open a window on display {shown!r}: SDL found no usable video driver "
            "(is the X server or Wayland compositor running and reachable?)"
        )


def open_window(size: tuple[int, int], title: str) -> pygame.Surface:
    """Open the game window or raise :class:`DisplayError` saying why not."""
    probe_display()
    shown = _display_name()
    try:
        pygame.display.set_caption(title)
        return pygame.display.set_mode(size)
    except pygame.error as error:
        pygame.display.quit()
        raise DisplayError(f"cannot open a window on display {shown!r}: {error}") from None
