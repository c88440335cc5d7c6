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

Stopped on purpose (Ctrl-C, SIGTERM: a batch system's time limit, or a sweep
stopping its workers), a training loses nothing: while a loop trains with a
store, the first signal only asks for a snapshot, which is taken at the end of
the step in progress, and then the command stops as it would have
(:func:`snapshot_on_interrupt`); a second Ctrl-C stops at once.

A snapshot is read back only by the same code (the package version, a digest of
its Python sources, so an edited checkout of one version counts as other code),
torch version and runs (same settings, seeds and steps); any other, or one that
cannot be read, is ignored and training starts over. It is not a format to keep:
it holds Python objects, and code changed in between could read it differently.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from iasa import __version__
from iasa.console import Interrupted, console
from iasa.io import write_atomic
from iasa.learning.callbacks import Callback
from iasa.learning.config import RunConfig
from iasa.pilot_factory import pilot_weights_digest
from iasa.schema import SNAPSHOT_EVERY

CHECK_EVERY = 1000  # steps between looks at the clock
FORMAT = 1


@functools.cache
def source_digest() -> str:
    """A digest of the ``iasa`` package's Python sources (paths and bytes), the code a
    snapshot was made by: one version's checkout edited in between is other code."""
    package = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        digest.update(path.relative_to(package).as_posix().encode() + b"\0")
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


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
            "code": source_digest(),
            "pilots": pilot_weights_digest(run.pilot for run in self.runs),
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
                    self.ignored = "made by other runs, other code or other pilot weights"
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
        if _requested.signum is not None:  # Ctrl-C or SIGTERM during this step
            self.save()
            _stop(_requested.signum)
        if loop.step % CHECK_EVERY or loop.step >= loop.steps:
            return
        if time.monotonic() - self.last < self.store.every:
            return
        self.save()

    def save(self) -> None:
        self.store.save({**self.parts, "seconds": self.seconds(), "resumed_at": self.resumed_at})
        self.last = time.monotonic()


# -- interrupted on purpose: a snapshot first ------------------------------------------------


class _Requested:
    """The signal that asked for a snapshot while a loop trains (set by its handler), and
    whether this process is a pool's worker (:func:`mark_worker`)."""

    signum: int | None = None
    worker: bool = False


_requested = _Requested()
_SAVING = "saving a snapshot at the end of this step (Ctrl-C again to stop at once)"


def mark_worker() -> None:
    """This process is a pool's worker (called by its initializer): a stop asked for here
    ends the process, and its parent says what happens."""
    _requested.worker = True


def _in_worker() -> bool:
    """Whether this process is a worker of a sweep's or ``train_runs``' pool (not any
    child process: a user's script run by multiprocessing stops as a main process does)."""
    return _requested.worker


def _ask_for_snapshot(signum: int, frame: object) -> None:
    if _requested.signum is not None and not _in_worker():  # asked again: now
        raise Interrupted(signum)
    _requested.signum = signum
    if not _in_worker():  # a worker's parent says what happens
        name = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
        os.write(2, f"{name}: {_SAVING}\n".encode())


def _stop(signum: int) -> None:
    """Stop as the signal would have, its snapshot saved: :class:`Interrupted` in the main
    process (the command says what is kept); a worker exits (its parent is stopping)."""
    if _in_worker():
        os._exit(128 + signum)
    raise Interrupted(signum)


@contextmanager
def snapshot_on_interrupt(every: SnapshotEvery | None) -> Iterator[None]:
    """While a loop trains with ``every``, SIGINT and SIGTERM ask for a snapshot at the
    end of the step in progress, after which ``every`` stops the command as the signal
    would have. A signal ignored stays ignored (a pool's workers ignore Ctrl-C: their
    parent stops them with SIGTERM); without ``every``, or outside the main thread,
    nothing changes. A signal that comes after the last step (during the loop's end) is
    delivered again as it would have been, once the usual handlers are back."""
    if every is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous: dict[int, Any] = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(signum)
        if handler not in (signal.SIG_IGN, None):
            previous[signum] = signal.signal(signum, _ask_for_snapshot)
    _requested.signum = None
    try:
        yield
    except BaseException:  # stopped (by the snapshot's Interrupted, or anything else)
        _restore(previous)
        raise
    pending = _restore(previous)
    if pending is not None:
        signal.raise_signal(pending)


def _restore(previous: dict[int, Any]) -> int | None:
    """Put the handlers back; the signal that asked for a snapshot, if one did."""
    for signum, handler in previous.items():
        signal.signal(signum, handler)
    pending, _requested.signum = _requested.signum, None
    return pending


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
