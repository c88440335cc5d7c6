"""Progress of long trainings: a live bar in a terminal, plain lines in a log.

One :class:`TrainingProgress` follows every work unit of ``iasa train``,
``iasa train-pilot``, ``iasa sweep`` and ``iasa reproduce``. When standard
output is not a terminal (a log file, a batch job) it prints a plain line at
least every :data:`LOG_EVERY` seconds while training goes on: steps done,
aggregate steps/s, copilots finished, time left and the latest training means.
"""

from __future__ import annotations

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
        self.latest: dict[int, dict[str, Any]] = {}
        self.total, self.copilots, self.finished = total, copilots, 0
        self.started = self.last_line = time.perf_counter()

    def __enter__(self) -> TrainingProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)

    def update(self, unit: int, info: dict[str, Any]) -> None:
        """A work unit's summary (see :func:`iasa.learning.population.train_population`)."""
        self.done[unit] = info["step"] * info["members"]
        if info["step"] == info["steps"]:
            self.finished += info["members"]
        self.latest[unit] = info
        completed = sum(self.done.values())
        elapsed = max(1e-9, time.perf_counter() - self.started)
        rate = completed / elapsed
        infos = list(self.latest.values())

        def mean(key: str) -> float:
            return sum(i[key] for i in infos) / len(infos)

        stats = (
            f"return {mean('return'):7.1f}  interventions {mean('intervention_rate'):5.1%}"
            f"  lambda {mean('penalty'):.3g}"
        )
        self.progress.update(self.task, completed=completed, rate=rate, stats=stats)
        now = time.perf_counter()
        if not console.is_terminal and now - self.last_line >= LOG_EVERY:
            self.last_line = now
            console.print(self.line(completed, rate, stats), highlight=False)

    def line(self, completed: int, rate: float, stats: str) -> str:
        """The plain progress line of a log."""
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
