"""The assistance dial: a person turns a penalty-conditioned copilot's lambda up and down.

Lower lambda means more assistance (interventions cost the copilot less).
The dial moves over :data:`LEVELS` log-spaced lambdas spanning the copilot's
training range, one level per key press.
"""

from __future__ import annotations

import numpy as np

LEVELS = 13  # positions of the dial over the penalty range


class AssistanceDial:
    """Levels ``0`` (most assistance: the range's low lambda) to ``LEVELS - 1`` (least).

    >>> dial = AssistanceDial((0.01, 10.0), start=1.0)
    >>> round(dial.more(), 4)  # one step toward more assistance: a lower lambda
    0.5623
    """

    def __init__(self, penalty_range: tuple[float, float], start: float) -> None:
        low, high = penalty_range
        self.values = np.geomspace(low, high, LEVELS)
        self.values[0], self.values[-1] = low, high
        self.set_penalty(start)

    def set_penalty(self, value: float) -> None:
        """Stand at ``value`` (exactly, until the dial is turned: at the start, or where a
        resumed session left it), on the level nearest it."""
        self.level = int(np.argmin(np.abs(np.log(self.values) - np.log(value))))
        self.penalty = float(value)

    def _set(self, level: int) -> float:
        self.level = min(LEVELS - 1, max(0, level))
        self.penalty = float(self.values[self.level])
        return self.penalty

    def more(self) -> float:
        """One step toward more assistance (a lower lambda); returns the new lambda."""
        return self._set(self.level - 1)

    def less(self) -> float:
        """One step toward less assistance (a higher lambda)."""
        return self._set(self.level + 1)

    def describe(self, detail: str = "") -> str:
        """For the HUD: e.g. ``assistance 7/13 (lambda 0.316)   -/+ to change``; ``detail``
        is added inside the brackets (a pieced copilot's ``piece 2/3``)."""
        inside = f"lambda {self.penalty:.3g}" + (f", {detail}" if detail else "")
        return f"assistance {LEVELS - self.level}/{LEVELS} ({inside})   -/+ to change"
