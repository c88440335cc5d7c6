"""Snapshots of a training run in progress: a killed population resumes where it was saved.

Every :data:`~iasa.schema.SNAPSHOT_EVERY` seconds of training (looked at every
:data:`CHECK_EVERY` steps) the whole training loop is pickled into one file,
atomically: its environments (each lander rebuilt on unpickling from its
episode's start and the commands stepped since, see
:class:`~iasa.lander.PadLunarLander`), pilots and intervention rule, the
learner (weights, targets, Adam's state), the replay, every random stream, the
training curves, and the state of the rules that keep weights. A run started
again with the same runs finds the file, continues from its step and ends with
the numbers it would have had without the interruption, bit for bit (tested
against runs never interrupted), having lost at most the training since the
last snapshot. A finished unit's snapshot is deleted once its results are saved.

A snapshot is read back only by the same package version, torch version and
runs (same settings, seeds and steps); any other, or one that cannot be read,
is ignored and training starts over. It is not a format to keep: it holds
Python objects, and code changed in between could read it differently.
"""

from __future__ import annotations

import hashlib
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from iasa import __version__
from iasa.console import console
from iasa.io import write_atomic
from iasa.learning.callbacks import Callback
from iasa.learning.config import RunConfig
from iasa.schema import SNAPSHOT_EVERY

CHECK_EVERY = 1000  # steps between looks at the clock
FORMAT = 1


def snapshot_path(folder: str | Path, names: list[str]) -> Path:
    """The snapshot file of the unit training the runs ``names`` (in any order)."""
    digest = hashlib.sha256("\n".join(sorted(names)).encode()).hexdigest()[:16]
    return Path(folder) / f"unit-{digest}.pkl"


@dataclass(frozen=True)
class Snapshots:
    """Where the units of a training (or sweep) folder are snapshotted, and how often
    (seconds of training; 0: at every look at the clock)."""

    folder: str
    every: float = SNAPSHOT_EVERY

    def store(self, runs: list[RunConfig]) -> SnapshotStore:
        """The store of the unit training ``runs``."""
        path = snapshot_path(self.folder, [run.name for run in runs])
        return SnapshotStore(path, list(runs), self.every)

    def forget(self, names: list[str]) -> None:
        """Delete the snapshot of the unit that trained the runs ``names``, whose results
        are saved."""
        snapshot_path(self.folder, names).unlink(missing_ok=True)


@dataclass
class SnapshotStore:
    """Where one unit's snapshot lives, and what it must have been made from."""

    path: Path
    runs: list[RunConfig]
    every: float = SNAPSHOT_EVERY
    #: why the last :meth:`load` found nothing usable (for the log), if it did not
    ignored: str | None = field(default=None, init=False)

    def _header(self) -> dict[str, Any]:
        import torch  # here: the CLI imports this module, and starts without torch

        return {
            "format": FORMAT,
            "iasa": __version__,
            "torch": torch.__version__,
            "runs": [run.to_dict() for run in self.runs],
        }

    def save(self, payload: dict[str, Any]) -> None:
        """Write ``payload`` (the loop and the rules' state) atomically."""

        def write(temporary: Path) -> None:
            with open(temporary, "wb") as file:
                pickle.dump(self._header(), file, protocol=pickle.HIGHEST_PROTOCOL)
                pickle.dump(payload, file, protocol=pickle.HIGHEST_PROTOCOL)

        write_atomic(self.path, write)

    def load(self) -> dict[str, Any] | None:
        """The saved payload, or ``None`` (no snapshot, or one of other runs or code)."""
        self.ignored = None
        if not self.path.is_file():
            return None
        try:
            with open(self.path, "rb") as file:
                header = pickle.load(file)
                if header != self._header():
                    self.ignored = "made by other runs or another version"
                    return None
                return pickle.load(file)
        except Exception as error:  # a broken snapshot costs only a restart
            self.ignored = f"unreadable ({type(error).__name__})"
            return None

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


class SnapshotEvery(Callback):
    """Saves ``parts`` (the loop and the state of the rules that keep weights) every
    ``store.every`` seconds, with the training seconds so far and the steps resumed at.

    It must come after every callback whose state is in ``parts``, so a snapshot
    holds each step's work complete."""

    def __init__(
        self,
        store: SnapshotStore,
        parts: dict[str, Any],
        started: float,
        resumed_at: tuple[int, ...] = (),
    ) -> None:
        self.store, self.parts, self.resumed_at = store, parts, resumed_at
        self.started = started  # perf_counter() at the start, less any earlier parts' seconds
        self.last = time.monotonic()

    def seconds(self) -> float:
        """Training seconds so far, over every part of an interrupted run."""
        return time.perf_counter() - self.started

    def on_step(self, loop: Any) -> None:
        if loop.step % CHECK_EVERY or loop.step >= loop.steps:
            return
        if time.monotonic() - self.last < self.store.every:
            return
        self.store.save({**self.parts, "seconds": self.seconds(), "resumed_at": self.resumed_at})
        self.last = time.monotonic()


def resume_or_start(
    store: SnapshotStore | None, start: Any, on_episode: Any = None
) -> tuple[dict[str, Any], SnapshotEvery | None]:
    """The parts to train with, from ``store``'s snapshot if it has one, else ``start()``;
    and the callback that snapshots them (``None`` without a store). Resumed, every
    curve row so far is given to ``on_episode(member, row)`` again (TensorBoard logs
    start afresh)."""
    started = time.perf_counter()
    saved = None if store is None else store.load()
    if store is not None and store.ignored is not None:  # said, not silently retrained
        console.print(
            f"  snapshot {store.path} not used ({store.ignored}): its "
            f"{len(store.runs)} copilot(s) are trained from the start",
            highlight=False,
            soft_wrap=True,
        )
    if saved is None:
        parts, seconds, resumed = start(), 0.0, ()
    else:
        seconds, resumed = saved.pop("seconds"), saved.pop("resumed_at")
        parts = saved
        resumed = (*resumed, int(parts["loop"].step))
        if on_episode is not None:
            for member, rows in enumerate(parts["loop"].curves):
                for row in rows:
                    on_episode(member, row)
    every = None if store is None else SnapshotEvery(store, parts, started - seconds, resumed)
    return parts, every
