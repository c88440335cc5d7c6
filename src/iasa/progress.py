"""Progress of long trainings: a live bar in a terminal, plain lines in a log.

One :class:`TrainingProgress` follows every work unit of ``iasa train``,
``iasa train-pilot``, ``iasa sweep`` and ``iasa reproduce``. When standard
output is not a terminal (a log file, a batch job) a background thread prints
a plain line every :data:`LOG_EVERY` seconds for as long as the command runs,
also while nothing reports (a sweep evaluating or calibrating): steps done,
steps/s, copilots finished, time left and the latest training means. Steps/s and
the time left are measured over the last :data:`RECENT` seconds, not since the
start: training slows as it goes (SAC's random warm-up steps are fast, units
finish and leave a core idle), and an average since the start promised too little.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from iasa.console import console

LOG_EVERY = 30.0  # seconds between plain progress lines in a log
RECENT = 300.0  # seconds over which steps/s and the time left are measured
MIN_SPAN = 60.0  # ... once there is this much history (before: since the start)


class TrainingProgress:
    """A rich progress bar over all work units: aggregate steps/s, return, interventions, lambda."""

    def __init__(
        self,
        total: int,
        description: str,
        copilots: int = 0,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]:>7.0f} steps/s"),
            TextColumn("{task.fields[stats]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            disable=not console.is_terminal,
        )
        self.task = self.progress.add_task(description, total=total, rate=0.0, stats="")
        self.done: dict[int, int] = {}
        self.resumed: dict[int, int] = {}  # steps a unit had done before (its snapshot's)
        self.latest: dict[int, dict[str, Any]] = {}
        self.total, self.copilots, self.finished = total, copilots, 0
        self.clock = clock
        self.started = clock()
        self._history: deque[tuple[float, int]] = deque()  # (time, new steps) at updates
        self.stats = "starting"
        self._stop = threading.Event()
        self._lock = threading.Lock()  # the log thread reads what updates write
        self._logger: threading.Thread | None = None

    def __enter__(self) -> TrainingProgress:
        self.progress.__enter__()
        if not console.is_terminal:  # a log: plain lines from a thread, whatever happens
            self._logger = threading.Thread(target=self._log_lines, daemon=True)
            self._logger.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._logger is not None:
            self._logger.join(timeout=1)
        self.progress.__exit__(*exc)

    def _log_lines(self) -> None:
        while not self._stop.wait(LOG_EVERY):
            console.print(self.line(), highlight=False)

    def update(self, unit: int, info: dict[str, Any]) -> None:
        """A work unit's summary (see :func:`iasa.learning.population.train_population`)."""
        resumed_from = info.get("resumed_from", 0)
        if resumed_from and unit not in self.resumed:
            console.print(
                f"  a unit of {info['members']} copilot{'s' * (info['members'] != 1)} resumed "
                f"from its snapshot at step "
                f"{resumed_from:,} of {info['steps']:,}",
                highlight=False,
                soft_wrap=True,
            )
        with self._lock:
            self.done[unit] = info["step"] * info["members"]
            self.resumed[unit] = resumed_from * info["members"]
            if info["step"] == info["steps"]:
                self.finished += info["members"]
            self.latest[unit] = info
            self._note()
        completed, rate = sum(self.done.values()), self.recent_rate()
        infos = list(self.latest.values())

        def mean(key: str) -> float:
            return sum(i[key] for i in infos) / len(infos)

        stats = (
            f"return {mean('return'):7.1f}  interventions {mean('intervention_rate'):5.1%}"
            f"  lambda {mean('penalty'):.3g}"
        )
        self.stats = stats
        self.progress.update(self.task, completed=completed, rate=rate, stats=stats)

    def _new_steps(self) -> int:
        return sum(self.done.values()) - sum(self.resumed.values())

    def _note(self) -> None:
        """Remember the new steps now, keeping :data:`RECENT` seconds (and one before)."""
        now = self.clock()
        self._history.append((now, self._new_steps()))
        while len(self._history) > 2 and self._history[1][0] <= now - RECENT:
            self._history.popleft()

    def rate(self) -> float:
        """Steps per second of this command's training since it started (steps resumed
        from are not its)."""
        return self._new_steps() / max(1e-9, self.clock() - self.started)

    def recent_rate(self) -> float:
        """Steps per second over about the last :data:`RECENT` seconds; :meth:`rate`
        until there are :data:`MIN_SPAN` seconds of history."""
        now = self.clock()
        if self._history and now - self._history[0][0] >= MIN_SPAN:
            then, steps = self._history[0]
            return (self._new_steps() - steps) / (now - then)
        return self.rate()

    def line(self) -> str:
        """The plain progress line of a log: where all units are now."""
        with self._lock:
            completed, stats, rate = sum(self.done.values()), self.stats, self.recent_rate()
        if self.total and completed >= self.total:
            stats = f"training done; evaluating and saving  (last: {stats})"
        left = (self.total - completed) / rate if rate > 0 else float("inf")
        copilots = f"  {self.finished}/{self.copilots} copilots trained" if self.copilots else ""
        return (
            f"{completed:,}/{self.total:,} steps  {rate:,.0f} steps/s{copilots}"
            f"  {_duration(left)} left  {stats}"
        )


def _duration(seconds: float) -> str:
    if seconds == float("inf"):
        return "?"
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"
