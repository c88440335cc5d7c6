"""Run many trainings: plan work units, run them in processes or on Ray, write run folders.

This is the one way runs are trained, by ``iasa train``, ``iasa train-pilot``
and every sweep. Each work unit is part of one population (compatible runs,
see :meth:`RunConfig.population_key`) trained by :func:`train_population`
(continuous runs: :func:`~iasa.learning.sac_training.train_continuous_population`) in
its own process, so two workers use both cores. Because a member's streams
derive from its own seed alone, splitting a population over workers changes
no result.

A run folder holds, each file written atomically and the sidecar last but
for a sweep's evaluation (which marks a sweep's run finished): ``training.csv``
(one row per training episode), ``evaluations.csv`` (periodic evaluations),
``tensorboard/`` (scalars per episode), ``model.safetensors`` and ``model.json``.
Workers return files as bytes, so a Ray cluster needs no shared filesystem;
with the local executor TensorBoard files are written live.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import queue
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import Any

import pandas as pd

from iasa.console import Interrupted, print_notice
from iasa.errors import ConfigError, TrainingDivergedError, check_choice
from iasa.io import FolderLock, check_writable, remove_leftovers, write_files
from iasa.learning.config import RunConfig
from iasa.learning.population import TrainResult, train_population
from iasa.learning.snapshot import Snapshots, SnapshotStore, mark_worker
from iasa.models import SIDECAR_FILE, load_model, model_files, model_meta
from iasa.pilot_factory import pilot_weights_digest
from iasa.schema import (
    CHECKPOINT_EVALUATIONS_FILE,
    CURVE_FILE,
    SNAPSHOT_EVERY,
    SNAPSHOT_FOLDER,
)

EXECUTORS = ("local", "ray")
TENSORBOARD_FOLDER = "tensorboard"
STOP_WAIT = 120  # seconds a stopped worker has to save its snapshot before it is killed

#: ``progress(unit, info)``: the summaries of work unit ``unit`` (see :func:`train_population`)
ProgressFn = Callable[[int, dict[str, Any]], None]
RunFiles = dict[str, bytes]  # file name (may hold a subfolder) -> bytes


def plan_units(
    runs: list[RunConfig], workers: int = 2, max_members: int = 64
) -> list[list[RunConfig]]:
    """Work units: populations of compatible runs of at most ``max_members``, costliest first.

    A population is split to give every worker a unit, and where
    :func:`balance_units` finds that a cut shortens the busiest worker's load;
    otherwise not: a bigger population costs less per copilot.
    Each population's runs are ordered by pilot and pad (otherwise as given), so
    that the members one pilot flies for are neighbours: the batch runs one pilot
    per block of neighbours (:func:`~iasa.pilots.group_pilots`), one network
    forward for each block of laggy or noisy members (the quick preset's second
    unit: 7 blocks instead of 11). Members train as alone, so no number changes.
    """
    populations: dict[tuple, list[RunConfig]] = {}
    for run in runs:
        populations.setdefault(run.population_key(), []).append(run)
    for members in populations.values():
        members.sort(key=lambda run: (str(run.pilot), run.pad))
    units = list(populations.values())
    while units and len(units) < workers:
        largest = max(range(len(units)), key=lambda i: len(units[i]))
        unit = units[largest]
        if len(unit) < 2:
            break
        half = -(-len(unit) // 2)
        units[largest : largest + 1] = [unit[:half], unit[half:]]
    balanced = balance_units(sorted(units, key=unit_cost, reverse=True), workers)
    capped = [
        unit[i : i + max_members] for unit in balanced for i in range(0, len(unit), max_members)
    ]  # after balancing: a cut of a population of 72 is 46 + 26, not 64 + 8 cut again
    return sorted(capped, key=unit_cost, reverse=True)  # costliest first


#: what a training step of a population of ``P`` costs, per kind of copilot: about
#: ``(overhead + P) * member`` seconds, as ``(overhead, member)``. Measured on this
#: machine: Double DQN on pieces of 1-40 of the quick preset's population
#: (``benchmarks/population_cost.py``, 2026-12-24: overhead 5.4 and 6.1, 0.144 and 0.130 ms
#: per member, in two runs), SAC from the throughput benchmark (2026-12-22: one copilot
#: at 199.6 steps/s, 16 at 747.6 copilot-steps/s: overhead 3.6, 1.09 ms per member).
STEP_COST = {"discrete": (6.0, 0.13e-3), "continuous": (3.6, 1.09e-3)}


def unit_cost(unit: list[RunConfig]) -> float:
    """About how many seconds training ``unit`` (one population's runs) takes on one core
    here: ``steps * member * (overhead + P)`` (:data:`STEP_COST`)."""
    overhead, member = STEP_COST[unit[0].actions]
    return unit[0].steps * member * (overhead + len(unit))


def _makespan(costs: list[float], workers: int) -> float:
    """The busiest worker's load when units run costliest first, each on the first free
    worker (as the process pool runs them)."""
    loads = [0.0] * workers
    for cost in sorted(costs, reverse=True):
        loads[loads.index(min(loads))] += cost
    return max(loads)


def balance_units(
    units: list[list[RunConfig]], workers: int, least_gain: float = 0.03, least_members: int = 4
) -> list[list[RunConfig]]:
    """``units`` (each one population's runs) cut in two, one cut at a time, where that
    shortens the busiest worker's load (:func:`unit_cost`) most, while a cut shortens it
    by at least ``least_gain``; no piece has fewer than ``least_members``. Costliest
    first (``units`` itself when nothing is cut).

    :func:`plan_units` keeps populations whole where it can, as a bigger population
    costs less per copilot; but populations of very different sizes leave a core idle
    for hours (continuous-quick: 72 penalty, adaptive and tolerance copilots in one
    population, 16 budget ones in the other: cut into 46 + 26 beside the 16; quick: 40
    tolerance, penalty and adaptive ones and 22 budget and random-pad ones: 34 + 6
    beside the 22). Each piece pays a population's overhead, which the cost counts: the
    quick preset's even cut before 2026-12-24, 31 + 9 beside the 22, left one core idle
    for the last 5 minutes. Cutting changes no number (members' streams depend on
    their own seed only).
    """
    if workers < 2:
        return units
    costs = [unit_cost(unit) for unit in units]
    best, given = _makespan(costs, workers), units
    while True:
        trials = []
        for i, unit in enumerate(units):
            rest = costs[:i] + costs[i + 1 :]
            for k in range(least_members, len(unit) - least_members + 1):
                pieces = [unit_cost(unit[:k]), unit_cost(unit[k:])]
                trials.append((_makespan(rest + pieces, workers), i, k))
        if not trials:
            break
        span, i, k = min(trials)  # among equals the first unit, the first cut
        if span > (1 - least_gain) * best:
            break
        units = [*units[:i], units[i][:k], units[i][k:], *units[i + 1 :]]
        costs, best = [unit_cost(unit) for unit in units], span
    return given if units is given else sorted(units, key=unit_cost, reverse=True)


def check_unique(runs: list[RunConfig]) -> None:
    """Raise if a run is listed twice (two trainings would write one folder)."""
    names = [run.name for run in runs]
    if len(set(names)) != len(names):
        duplicated = sorted({n for n in names if names.count(n) > 1})
        raise ConfigError(f"runs: the same run is listed twice: {', '.join(duplicated)}")


def never_updated(runs: list[RunConfig]) -> str | None:
    """A warning when some runs end before their first update (``learning_starts >= steps``):
    allowed (an untrained copilot is a baseline), but rarely what was meant."""
    idle = [run for run in runs if learning_starts(run) >= run.steps]
    if not idle:
        return None
    first = idle[0]
    return (
        f"warning: learning_starts ({learning_starts(first)}) is not below steps "
        f"({first.steps}) for {len(idle)} of {len(runs)} runs: they are never updated and keep "
        "their initial weights (give more steps or a smaller learning_starts)"
    )


def learning_starts(run: RunConfig) -> int:
    """Steps before a run's first update (its SAC or its Double DQN setting)."""
    return run.sac.learning_starts if run.actions == "continuous" else run.ddqn.learning_starts


def train_members(
    runs: list[RunConfig],
    progress: Callable[[dict[str, Any]], None] | None = None,
    on_episode: Callable[[int, dict[str, Any]], None] | None = None,
    snapshot: SnapshotStore | None = None,
) -> list[TrainResult]:
    """Train one population with the trainer of its kind of action (Double DQN or SAC)."""
    if runs[0].actions == "continuous":
        from iasa.learning.sac_training import train_continuous_population

        return train_continuous_population(runs, progress, on_episode, snapshot)
    return train_population(runs, progress=progress, on_episode=on_episode, snapshot=snapshot)


# -- one run folder -----------------------------------------------------------------------


class RunLogger:
    """TensorBoard scalars per run (namespaced as in CleanRL), opened lazily.

    Writes under ``root/{run.name}/tensorboard``; :meth:`files` reads them back as bytes.
    """

    def __init__(self, root: Path, runs: list[RunConfig]) -> None:
        self.root, self.runs = root, runs
        self.writers: dict[int, Any] = {}

    def folder(self, member: int) -> Path:
        return self.root / self.runs[member].name / TENSORBOARD_FOLDER

    def on_episode(self, member: int, row: dict[str, Any]) -> None:
        writer = self.writers.get(member)
        if writer is None:
            from torch.utils.tensorboard import SummaryWriter

            writer = self.writers[member] = SummaryWriter(str(self.folder(member)), flush_secs=30)
        step = row["step"]
        writer.add_scalar("charts/episodic_return", row["return"], step)
        writer.add_scalar("charts/episodic_penalised_return", row["penalised_return"], step)
        writer.add_scalar("charts/intervention_rate", row["intervention_rate"], step)
        writer.add_scalar("charts/episodic_length", row["steps"], step)
        writer.add_scalar("charts/penalty", row["penalty"], step)
        writer.add_scalar("charts/success", float(row["outcome"] == "success"), step)

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()

    def files(self, member: int) -> RunFiles:
        """The member's TensorBoard files, by name relative to its run folder."""
        folder = self.folder(member)
        if not folder.is_dir():
            return {}
        return {
            f"{TENSORBOARD_FOLDER}/{path.name}": path.read_bytes()
            for path in sorted(folder.iterdir())
            if path.is_file()
        }


#: the sidecar key of the digest of the pilot weights a run was trained with
PILOT_WEIGHTS_KEY = "pilot_weights"


def result_files(result: TrainResult) -> RunFiles:
    """One run's files: training curve, periodic evaluations, then the model."""
    curve = result.curve.tail(100)
    score = {
        "training_mean_return_last100": float(curve["return"].mean()) if len(curve) else None,
        "training_mean_penalised_return_last100": (
            float(curve["penalised_return"].mean()) if len(curve) else None
        ),
        "training_intervention_rate_last100": (
            float(curve["intervention_rate"].mean()) if len(curve) else None
        ),
        "best_eval_penalised_return": result.best_eval_penalised_return,
        "checkpoint": result.checkpoint,
        "checkpoint_step": result.checkpoint_step,
        "train_seconds": result.seconds,
        "resumed_at": list(result.resumed_at),  # steps at which a snapshot was resumed
    }
    meta = model_meta(result.run, result.state, result.penalty, score)
    if result.run.pilot is not None:  # a copilot's (a pilot's own training flies none)
        meta[PILOT_WEIGHTS_KEY] = pilot_weights_digest([result.run.pilot])
    return {
        CURVE_FILE: result.curve.to_csv(index=False).encode(),
        CHECKPOINT_EVALUATIONS_FILE: result.evaluations.to_csv(index=False).encode(),
        **model_files(meta, result.state),
    }


def save_result(out: Path, result: TrainResult) -> Path:
    """Write one run's model, training curve and evaluations under ``out/{run.name}``."""
    return write_files(out / result.run.name, result_files(result))


def recorded_run(folder: Path) -> RunConfig | None:
    """The run a folder's model sidecar records, or ``None`` if it holds no finished model.

    Only the sidecar is read: a folder whose weights are broken can still be replaced.
    """
    found = _recorded(folder)
    return None if found is None else found[0]


def _recorded(folder: Path) -> tuple[RunConfig, dict] | None:
    """The run a folder's sidecar records and the sidecar itself, read once, or ``None``."""
    sidecar = folder / SIDECAR_FILE
    if not sidecar.is_file():
        return None
    try:
        meta = json.loads(sidecar.read_text())
        return RunConfig.from_dict(meta["run"]), meta
    except (ConfigError, json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as error:
        raise ConfigError(
            f"out: {folder} holds a model this run cannot read ({error}); "
            "choose another --out folder, or pass --overwrite to replace it"
        ) from None


def check_folder(folder: Path, run: RunConfig, overwrite: bool = False) -> bool:
    """Whether ``run`` is already trained in ``folder``.

    A folder without a finished model (absent, or left by a killed run) is
    trained (again); one holding a different run is refused unless ``overwrite``.
    """
    if overwrite:
        return False
    recorded = _recorded(folder)
    if recorded is None:
        return False
    found, meta = recorded
    if found != run:
        raise ConfigError(
            f"out: {folder} holds a different run ({found.label}, {found.steps} steps); "
            "choose another --out folder, or pass --overwrite to replace it"
        )
    _check_digest(folder, run, meta)
    return True


def check_pilot_weights(folder: Path, run: RunConfig) -> None:
    """Refuse a finished ``run`` in ``folder`` whose sidecar records other pilot weights
    than its pilot has now (a clone trained again at the same path): the same config,
    another pilot. Sidecars without the digest (older runs) are not checked."""
    try:
        meta = json.loads((folder / SIDECAR_FILE).read_text())
    except (OSError, ValueError):
        return
    _check_digest(folder, run, meta)


def _check_digest(folder: Path, run: RunConfig, meta: object) -> None:
    """:func:`check_pilot_weights` on a sidecar already read (``meta``)."""
    recorded = meta.get(PILOT_WEIGHTS_KEY) if isinstance(meta, dict) else None
    if recorded is not None and recorded != pilot_weights_digest([run.pilot]):
        raise ConfigError(
            f"out: {folder} holds this run trained with other pilot weights (pilot "
            f"{run.pilot}: a clone trained again, or other shipped pilots); give another "
            "output folder, or delete that run's folder to train it again"
        )


def load_result(folder: Path) -> TrainResult:
    """A finished run's result, read back from its folder."""
    model = load_model(folder)
    score = model.meta.get("score", {})

    def table(name: str) -> pd.DataFrame:
        try:
            return pd.read_csv(folder / name)
        except pd.errors.EmptyDataError:  # no periodic evaluations
            return pd.DataFrame()

    return TrainResult(
        run=model.run,
        state=model.state,
        penalty=model.penalty,
        curve=table(CURVE_FILE),
        evaluations=table(CHECKPOINT_EVALUATIONS_FILE),
        seconds=float(score.get("train_seconds") or 0.0),
        checkpoint=str(score.get("checkpoint", "final")),
        checkpoint_step=int(score.get("checkpoint_step") or model.run.steps),
        reloaded=True,
        resumed_at=tuple(score.get("resumed_at") or ()),
    )


# -- one work unit, in a worker -----------------------------------------------------------


class _Direct:
    """The progress queue of a unit run in this process: calls the function at once."""

    def __init__(self, progress: ProgressFn | None) -> None:
        self.progress = progress

    def put(self, item: tuple[int, dict[str, Any]]) -> None:
        if self.progress is not None:
            self.progress(*item)


def train_unit(
    runs: list[RunConfig],
    tensorboard: str | None,
    snapshots: Snapshots | None = None,
    progress: Any = None,
    unit: int = 0,
) -> list[tuple[TrainResult, RunFiles]]:
    """Train one unit; each result with its TensorBoard files (unless ``tensorboard`` is None).

    ``tensorboard`` is the folder holding the run folders, where TensorBoard
    files are written live; ``""`` writes them to a temporary folder and
    returns them only (a Ray worker). With ``snapshots`` the unit's training is
    snapshotted every few minutes and resumed from after a kill
    (:mod:`iasa.learning.snapshot`; the caller deletes the snapshot once the
    results are saved: :meth:`~iasa.learning.snapshot.Snapshots.forget`).
    ``progress.put((unit, info))`` receives the unit's summaries.
    """

    def report(info: dict[str, Any]) -> None:
        if progress is not None:
            progress.put((unit, info))

    # a scratch folder only where the files are sent back: a worker stopped with its
    # snapshot leaves by os._exit, which would leave an unused one behind in /tmp
    scratch = tempfile.TemporaryDirectory(prefix="iasa-tb-") if tensorboard == "" else None
    with scratch or contextlib.nullcontext():
        logger = None
        if tensorboard is not None:
            root = Path(tensorboard or scratch.name)
            logger = RunLogger(root, runs)
            for member in range(len(runs)):  # an earlier, killed attempt's files
                shutil.rmtree(logger.folder(member), ignore_errors=True)
        on_episode = None if logger is None else logger.on_episode
        store = None if snapshots is None else snapshots.store(runs)
        try:
            results = train_members(runs, report, on_episode, store)
        finally:
            if logger is not None:
                logger.close()
        returned = logger is not None and not tensorboard  # written to scratch: send back
        logs = [logger.files(k) if returned else {} for k in range(len(runs))]
    return list(zip(results, logs, strict=True))


# -- running units ------------------------------------------------------------------------


def run_units(
    units: list[list[RunConfig]],
    function: Callable[..., Any],
    args: tuple,
    save: Callable[[Any], list[str]],
    executor: str = "local",
    workers: int = 2,
    address: str | None = None,
    log: Callable[[str], None] | None = print,
    progress: ProgressFn | None = None,
) -> None:
    """Run ``function(unit, *args, progress_queue, unit_index)`` for every unit.

    ``save(result)`` is called here with each unit's result as it comes and
    returns the names of the runs it finished (for the log);
    ``progress(unit_index, info)`` receives the units' summaries. A unit whose
    training diverges (:class:`TrainingDivergedError`) does not stop the others:
    they are trained and saved, then one error names every diverged run.
    """
    check_choice("executor", executor, EXECUTORS)
    if address is not None and executor != "ray":
        raise ConfigError("address: only used with --executor ray")
    if not units:
        return
    total = sum(len(unit) for unit in units)
    done = 0

    diverged: list[str] = []

    def report(outcome: Any) -> None:
        nonlocal done
        if isinstance(outcome, _Diverged):
            diverged.append(outcome.message)
            if log is not None:
                log(f"  diverged: {outcome.message}")
            return
        names = save(outcome)
        done += len(names)
        if log is not None:
            more = " ..." if len(names) > 1 else ""
            log(f"  finished {done}/{total} copilots ({names[0]}{more})")

    guarded = (function, *args)  # each unit runs as _guarded(unit, function, *args, ...)
    if executor == "ray":
        _run_ray(units, _guarded, guarded, address, report, progress)
    elif workers <= 1 or len(units) == 1:
        direct = _Direct(progress)
        for index, unit in enumerate(units):
            report(_guarded(unit, *guarded, direct, index))
    else:
        _run_pool(units, _guarded, guarded, workers, report, progress)
    if diverged:
        kept = f"; the other {done} run(s) are saved" if done else ""
        raise TrainingDivergedError(" | ".join(diverged) + kept)


@dataclass(frozen=True)
class _Diverged:
    """A unit's training diverged: its one-line message, in place of its result."""

    message: str


def _guarded(unit: list[RunConfig], function: Callable[..., Any], *args: Any) -> Any:
    """``function(unit, *args)``, a diverged training returned as :class:`_Diverged`
    (picklable: it reaches this process from any worker whole, without a remote traceback)."""
    try:
        return function(unit, *args)
    except TrainingDivergedError as error:
        return _Diverged(str(error))


def _ignore_interrupts() -> None:
    """In the manager's and the workers' processes: Ctrl-C is for the main process, which
    stops the workers itself (SIGTERM)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start_worker() -> None:
    """A pool worker's initializer: Ctrl-C ignored, and marked as a worker."""
    _ignore_interrupts()
    mark_worker()


@contextmanager
def _spawning_without_interrupts() -> Iterator[None]:
    """Start processes with Ctrl-C ignored from their first instruction: an ignored signal
    stays ignored across ``exec`` and Python keeps it so, whereas a worker's initializer
    runs only after its start-up (imports, unpickling), during which a Ctrl-C sent to the
    whole process group printed the worker's traceback. The main process ignores it only
    while it starts them (in the main thread; elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _run_pool(
    units: list[list[RunConfig]],
    function: Callable[..., Any],
    args: tuple,
    workers: int,
    report: Callable[[Any], None],
    progress: ProgressFn | None,
) -> None:
    """Units on a process pool; interrupted (Ctrl-C, SIGTERM), the workers are stopped at once.

    Each unit's result is saved here as soon as it arrives, so an interrupt
    loses only the units still training.
    """
    context = mp.get_context("spawn")
    manager = SyncManager(ctx=context)
    with _spawning_without_interrupts():
        manager.start(_ignore_interrupts)
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker)
    try:
        messages = manager.Queue()
        with _spawning_without_interrupts():  # a spawn-context pool starts workers on submit
            pending = {
                pool.submit(function, unit, *args, messages, index)
                for index, unit in enumerate(units)
            }
        while pending:
            finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            _drain(messages, progress)
            for future in finished:
                report(future.result())
        _drain(messages, progress)
    except BaseException:
        _stop(pool)
        raise
    else:
        pool.shutdown()
    finally:
        manager.shutdown()


def _stop(pool: ProcessPoolExecutor) -> None:
    """Stop a pool's workers and drop the queued units. SIGTERM asks each worker training
    with snapshots to save one at the end of its step (:mod:`iasa.learning.snapshot`),
    which it is given :data:`STOP_WAIT` seconds to do; then, or at a second Ctrl-C, the
    workers left are killed (their units go on from their last snapshot)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for process in processes:
        process.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + STOP_WAIT
    try:
        if not _joined(processes, time.monotonic() + 1):
            print_notice(
                "stopping: the units in training save their snapshots at the end of "
                "their step (Ctrl-C again to stop at once)"
            )
            _joined(processes, deadline)
    except Interrupted:  # asked again: at once
        pass
    for process in processes:
        if process.is_alive():
            process.kill()
            process.join(timeout=5)


def _joined(processes: list[Any], until: float) -> bool:
    """Wait until ``until`` (``time.monotonic``) for the processes to end; whether all did."""
    for process in processes:
        process.join(timeout=max(0.0, until - time.monotonic()))
    return not any(process.is_alive() for process in processes)


def _drain(messages: Any, progress: ProgressFn | None) -> None:
    while True:
        try:
            unit, info = messages.get_nowait()
        except (queue.Empty, EOFError):
            return
        if progress is not None:
            progress(unit, info)


def _run_ray(
    units: list[list[RunConfig]],
    function: Callable[..., Any],
    args: tuple,
    address: str | None,
    report: Callable[[Any], None],
    progress: ProgressFn | None,
) -> None:
    try:
        import ray
        from ray.util.queue import Queue
    except ImportError:
        raise ConfigError(
            "executor: 'ray' needs Ray; install it with pip install 'iasa[ray]'"
        ) from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(
            address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True
        )
    try:
        messages = Queue()
        remote = ray.remote(num_cpus=1)(function)
        pending = [remote.remote(unit, *args, messages, i) for i, unit in enumerate(units)]
        try:
            while pending:
                finished, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                _drain(messages, progress)
                for ref in finished:
                    report(ray.get(ref))
            _drain(messages, progress)
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started_here:
            ray.shutdown()


def train_runs(
    runs: list[RunConfig],
    out: str | Path | None = None,
    workers: int = 2,
    progress: ProgressFn | None = None,
    tensorboard: bool = True,
    max_members: int = 64,
    executor: str = "local",
    address: str | None = None,
    log: Callable[[str], None] | None = None,
    overwrite: bool = False,
    snapshot_every: float | None = SNAPSHOT_EVERY,
) -> list[TrainResult]:
    """Train every run (results in the given order) and save each under ``out/{run.name}``.

    With the local executor each unit's training is snapshotted in
    ``out/.snapshots`` every ``snapshot_every`` seconds (``None``: never) and a
    killed one resumes from its snapshot (:mod:`iasa.learning.snapshot`).

    A run already finished in ``out`` is not trained again (its result is read
    back) unless ``overwrite`` (which also drops the snapshots of the units to
    train); a folder holding a different run is refused before anything is trained.
    ``progress(unit, info)`` is called in this process with the summaries of each
    work unit (see :func:`train_population`).
    """
    check_unique(runs)
    check_choice("executor", executor, EXECUTORS)
    if log is not None and (warning := never_updated(runs)):
        log(warning)
    out_path = None if out is None else Path(out)
    if out_path is not None:
        check_writable(out_path)
    with FolderLock(out_path) if out_path is not None else contextlib.nullcontext():
        return _train_runs(
            runs, out_path, workers, progress, tensorboard, max_members, executor, address,
            log, overwrite, snapshot_every,
        )  # fmt: skip


def _train_runs(
    runs: list[RunConfig],
    out_path: Path | None,
    workers: int,
    progress: ProgressFn | None,
    tensorboard: bool,
    max_members: int,
    executor: str,
    address: str | None,
    log: Callable[[str], None] | None,
    overwrite: bool,
    snapshot_every: float | None,
) -> list[TrainResult]:
    """:func:`train_runs` (with ``out_path``: in a writable folder this process holds)."""
    by_name: dict[str, TrainResult] = {}
    if out_path is not None:
        remove_leftovers(out_path)
        for run in runs:
            if check_folder(out_path / run.name, run, overwrite):
                by_name[run.name] = load_result(out_path / run.name)
        if by_name and log is not None:
            log(f"{len(by_name)} of {len(runs)} runs already trained in {out_path}: kept")
    pending = [run for run in runs if run.name not in by_name]
    live = "" if executor == "ray" or out_path is None else str(out_path)

    snapshots = None
    if live and snapshot_every is not None:
        snapshots = Snapshots(str(out_path / SNAPSHOT_FOLDER), snapshot_every)

    def save(pairs: list[tuple[TrainResult, RunFiles]]) -> list[str]:
        for result, logs in pairs:
            by_name[result.run.name] = result
            if out_path is not None:
                files = result_files(result)
                if live == "":  # TensorBoard files came back as bytes: write them first
                    files = {**logs, **files}
                write_files(out_path / result.run.name, files)
        names = [result.run.name for result, _ in pairs]
        if snapshots is not None:
            snapshots.forget(names)
        return names

    units = plan_units(pending, workers, max_members)
    if overwrite and snapshots is not None:  # retrain means from the start
        for unit in units:
            snapshots.forget([run.name for run in unit])
    args = (live if tensorboard else None, snapshots)
    run_units(units, train_unit, args, save, executor, workers, address, log, progress)
    return [by_name[run.name] for run in runs]
