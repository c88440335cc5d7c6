"""Progress of long trainings: a live bar in a terminal, plain lines in a log.

One :class:`TrainingProgress` follows every work unit of ``iasa train``,
``iasa train-pilot``, ``iasa sweep`` and ``iasa reproduce``. When standard
output is not a terminal (a log file, a batch job) a background thread prints
a plain line every :data:`LOG_EVERY` seconds for as long as the command runs,
also while nothing reports (a sweep evaluating or calibrating): steps done,
aggregate steps/s, copilots finished, time left and the latest training means.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from iasa.console import console

LOG_EVERY = 30.0  # seconds between plain progress lines in a log


class TrainingProgress:
    """A rich progress bar over all work units: aggregate steps/s, return, interventions, lambda."""

    def __init__(self, total: int, description: str, copilots: int = 0) -> None:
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
        self.started = time.perf_counter()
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
        completed, rate = sum(self.done.values()), self.rate()
        infos = list(self.latest.values())

        def mean(key: str) -> float:
            return sum(i[key] for i in infos) / len(infos)

        stats = (
            f"return {mean('return'):7.1f}  interventions {mean('intervention_rate'):5.1%}"
            f"  lambda {mean('penalty'):.3g}"
        )
        self.stats = stats
        self.progress.update(self.task, completed=completed, rate=rate, stats=stats)

    def rate(self) -> float:
        """Steps per second of this command's training (steps resumed from are not its)."""
        new = sum(self.done.values()) - sum(self.resumed.values())
        return new / max(1e-9, time.perf_counter() - self.started)

    def line(self) -> str:
        """The plain progress line of a log: where all units are now."""
        with self._lock:
            completed, stats, rate = sum(self.done.values()), self.stats, self.rate()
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
