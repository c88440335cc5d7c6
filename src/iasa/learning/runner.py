"""Train many runs: group them into populations, spread them over processes, save each run.

Each work unit is part of one population (compatible runs, see
:meth:`RunConfig.population_key`) trained by :func:`train_population` in its
own process, so two workers use both cores. Because a member's streams derive
from its own seed alone, splitting a population over workers changes no
result. Each finished run is written atomically under ``out/{run.name}/``:
the model, ``training.csv`` (one row per training episode), ``evaluations.csv``
and TensorBoard scalars.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from iasa.errors import ConfigError
from iasa.io import write_atomic
from iasa.learning.config import RunConfig
from iasa.learning.population import TrainResult, train_population
from iasa.models import model_files, model_meta


def plan_units(
    runs: list[RunConfig], workers: int = 2, max_members: int = 64
) -> list[list[RunConfig]]:
    """Work units: populations of compatible runs of at most ``max_members``, largest first.

    A population is split only to give every worker a unit: a bigger
    population costs less per copilot, so splitting beyond that is a loss.
    """
    populations: dict[tuple, list[RunConfig]] = {}
    for run in runs:
        populations.setdefault(run.population_key(), []).append(run)
    units = [
        members[i : i + max_members]
        for members in populations.values()
        for i in range(0, len(members), max_members)
    ]
    while units and len(units) < workers:
        largest = max(range(len(units)), key=lambda i: len(units[i]))
        unit = units[largest]
        if len(unit) < 2:
            break
        half = -(-len(unit) // 2)
        units[largest : largest + 1] = [unit[:half], unit[half:]]
    return sorted(units, key=len, reverse=True)  # the longest start first


class _RunLogger:
    """TensorBoard scalars per run (namespaced as in CleanRL), opened lazily."""

    def __init__(self, out: Path | None, runs: list[RunConfig], tensorboard: bool) -> None:
        self.writers: dict[int, Any] = {}
        self.out, self.runs, self.tensorboard = out, runs, tensorboard and out is not None

    def on_episode(self, member: int, row: dict[str, Any]) -> None:
        if not self.tensorboard:
            return
        writer = self.writers.get(member)
        if writer is None:
            from torch.utils.tensorboard import SummaryWriter

            log_dir = self.out / self.runs[member].name / "tensorboard"
            writer = self.writers[member] = SummaryWriter(str(log_dir), flush_secs=30)
        step = row["step"]
        writer.add_scalar("charts/episodic_return", row["return"], step)
        writer.add_scalar("charts/episodic_raw_return", row["raw_return"], step)
        writer.add_scalar("charts/intervention_rate", row["intervention_rate"], step)
        writer.add_scalar("charts/episodic_length", row["steps"], step)
        writer.add_scalar("charts/penalty", row["penalty"], step)
        writer.add_scalar("charts/success", float(row["outcome"] == "success"), step)

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()


def result_files(result: TrainResult) -> dict[str, bytes]:
    """One run's files: training curve, periodic evaluations, then the model."""
    curve = result.curve.tail(100)
    score = {
        "training_mean_return_last100": float(curve["return"].mean()) if len(curve) else None,
        "training_intervention_rate_last100": (
            float(curve["intervention_rate"].mean()) if len(curve) else None
        ),
        "best_eval_return": result.best_eval_return,
        "checkpoint": result.extra.get("checkpoint"),
        "checkpoint_step": result.extra.get("checkpoint_step"),
        "train_seconds": result.seconds,
    }
    meta = model_meta(result.run, result.state, result.penalty, score)
    return {
        "training.csv": result.curve.to_csv(index=False).encode(),
        "evaluations.csv": result.evaluations.to_csv(index=False).encode(),
        **model_files(meta, result.state),
    }


def write_files(folder: Path, files: dict[str, bytes]) -> Path:
    """Write each file atomically, in order (the last one marks the folder complete)."""
    for name, data in files.items():
        write_atomic(folder / name, lambda tmp, data=data: tmp.write_bytes(data))
    return folder


def save_result(out: Path, result: TrainResult) -> Path:
    """Write one run's model, training curve and evaluations under ``out/{run.name}``."""
    return write_files(out / result.run.name, result_files(result))


def _train_unit(
    runs: list[RunConfig],
    out: str | None,
    tensorboard: bool,
    progress_queue: Any = None,
    unit: int = 0,
) -> list[TrainResult]:
    out_path = None if out is None else Path(out)
    logger = _RunLogger(out_path, runs, tensorboard)

    def progress(info: dict[str, Any]) -> None:
        if progress_queue is not None:
            progress_queue.put((unit, info))

    try:
        results = train_population(runs, progress=progress, on_episode=logger.on_episode)
    finally:
        logger.close()
    if out_path is not None:
        for result in results:
            save_result(out_path, result)
    return results


ProgressFn = Callable[[int, dict[str, Any]], None]


def train_runs(
    runs: list[RunConfig],
    out: str | Path | None = None,
    workers: int = 2,
    progress: ProgressFn | None = None,
    tensorboard: bool = True,
    max_members: int = 64,
) -> list[TrainResult]:
    """Train every run (in the given order of results) and save each under ``out``.

    ``progress(unit, info)`` is called in this process with the summaries of
    each work unit (see :func:`train_population`).
    """
    names = [run.name for run in runs]
    if len(set(names)) != len(names):
        duplicated = sorted({n for n in names if names.count(n) > 1})
        raise ConfigError(f"runs: the same run is listed twice: {', '.join(duplicated)}")
    units = plan_units(runs, workers, max_members)
    out_str = None if out is None else str(out)
    by_name: dict[str, TrainResult] = {}
    if workers <= 1 or len(units) == 1:
        for index, unit in enumerate(units):
            callback = None if progress is None else (lambda info, i=index: progress(i, info))
            results = _train_unit_inline(unit, out_str, tensorboard, callback)
            by_name.update({r.run.name: r for r in results})
    else:
        context = mp.get_context("spawn")
        with context.Manager() as manager, ProcessPoolExecutor(workers, mp_context=context) as pool:
            messages = manager.Queue()
            pending: dict[Future, int] = {
                pool.submit(_train_unit, unit, out_str, tensorboard, messages, index): index
                for index, unit in enumerate(units)
            }
            while pending:
                done, _ = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                _drain(messages, progress)
                for future in done:
                    pending.pop(future)
                    by_name.update({r.run.name: r for r in future.result()})
            _drain(messages, progress)
    return [by_name[run.name] for run in runs]


def _train_unit_inline(
    runs: list[RunConfig], out: str | None, tensorboard: bool, progress: Callable | None
) -> list[TrainResult]:
    class _Direct:
        def put(self, item: tuple[int, dict[str, Any]]) -> None:
            if progress is not None:
                progress(item[1])

    return _train_unit(runs, out, tensorboard, _Direct())


def _drain(messages: Any, progress: ProgressFn | None) -> None:
    while True:
        try:
            unit, info = messages.get_nowait()
        except queue.Empty:
            return
        if progress is not None:
            progress(unit, info)
