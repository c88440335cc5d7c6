"""Run a sweep so that it can be killed at any moment and resumed with the same command.

Layout of a sweep folder::

    sweep.json               the config (a different config is refused) and timings
    runs/{run}/              each copilot: model, training.csv, evaluation.parquet[, positions]
    baselines/{pilot}-{pad}[-continuous].parquet   each pilot alone
    episodes.parquet, copilots.parquet, positions.parquet, training.parquet   tidy tables

Every tidy table has an ``actions`` column, the sweep's kind of action
(``discrete``: Double DQN copilots; ``continuous``: SAC copilots on the
continuous lander, whose pilots fly alone on that lander too).

A run counts as finished when its ``evaluation.parquet`` exists; every file
is written atomically, so a killed sweep leaves finished runs complete and
unfinished ones absent, and a restart repeats only the unfinished ones.
Members' streams depend on their own seed only, so regrouping the remaining
runs into populations changes no number.
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from iasa import __version__
from iasa.calibration import at_penalty, calibrated
from iasa.errors import ConfigError, check_choice
from iasa.evaluation import evaluate_models, evaluate_pilot_alone, per_seed
from iasa.experiments.sweep_config import ConditionedConfig, SweepConfig
from iasa.interventions import MAIN_PARAMETER
from iasa.io import (
    LOCK_FILE,
    FolderLock,
    check_writable,
    remove_leftovers,
    write_atomic,
    write_files,
    write_json_atomic,
)
from iasa.learning.config import RunConfig
from iasa.learning.runner import (
    EXECUTORS,
    ProgressFn,
    check_pilot_weights,
    never_updated,
    plan_units,
    result_files,
    run_units,
    train_unit,
)
from iasa.learning.snapshot import Snapshots
from iasa.models import SIDECAR_FILE, Model
from iasa.schema import (
    CALIBRATION_FILE,
    CONDITIONED,
    CURVE_FILE,
    EVALUATION_FILE,
    GROUP_COLUMNS,
    POSITIONS_FILE,
    RESULTS_LAYOUT,
    SNAPSHOT_EVERY,
    SNAPSHOT_FOLDER,
    SWEEP_FILE,
    SWEEP_TABLES,
    read_table,
)
from iasa.seeding import EVAL_SEED


def _write_parquet(path: Path, table: pd.DataFrame) -> None:
    write_atomic(path, lambda tmp: table.to_parquet(tmp, index=False))


RUNS_FOLDER = "runs"
#: the parameter each method's Figure 3 setting is a value of: its main one, and a
#: conditioned copilot's lambda (not the target rates it is also calibrated to)
FIGURE3_PARAMETER = {**MAIN_PARAMETER, CONDITIONED: "penalty"}


def run_folder(out: Path, run: RunConfig) -> Path:
    return out / RUNS_FOLDER / run.name


def is_finished(out: Path, run: RunConfig) -> bool:
    """Whether ``run`` is trained and evaluated in the sweep folder ``out`` (refused if
    it was trained with other pilot weights than its pilot has now)."""
    folder = run_folder(out, run)
    if not (folder / EVALUATION_FILE).is_file():
        return False
    check_pilot_weights(folder, run)
    return True


def _parquet_bytes(table: pd.DataFrame) -> bytes:
    buffer = io.BytesIO()
    table.to_parquet(buffer, index=False)
    return buffer.getvalue()


def deployments(
    models: list[Model], conditioned: ConditionedConfig | None
) -> tuple[list[Model], dict[str, bytes]]:
    """What to evaluate: plain models as they are; each conditioned one at every penalty
    and calibrated to every target rate. Also each conditioned model's calibration
    table (``calibration.parquet`` bytes by model folder)."""
    if conditioned is None:
        return models, {}
    deployed = [m for m in models if not m.conditioned]
    calibrations = {}
    for model in models:
        if not model.conditioned:
            continue
        deployed += [at_penalty(model, value) for value in conditioned.penalties]
        tables = []
        targets = conditioned.target_rates
        for found, flown in calibrated(model, targets, conditioned.calibration_episodes):
            deployed.append(flown)
            tables.append(found.tried.assign(target_rate=found.target_rate, chosen=found.penalty))
        if tables:
            calibrations[str(model.path)] = _parquet_bytes(pd.concat(tables, ignore_index=True))
    return deployed, calibrations


def train_and_evaluate_unit(
    runs: list[RunConfig],
    eval_episodes: int,
    positions_for: list[str],
    figure3: dict[str, float],
    cross_pilots: list[str],
    conditioned: ConditionedConfig | None,
    tensorboard: str | None,
    snapshots: Snapshots | None = None,
    progress: Any = None,
    unit: int = 0,
) -> dict[str, dict[str, bytes]]:
    """One work unit: train a population (:func:`train_unit`) and evaluate each copilot.

    Returns each run's files (relative folder -> file name -> bytes) for the
    caller to write, so workers need no shared filesystem (a Ray cluster).
    The evaluation file comes last: it marks the run finished.
    """
    trained = train_unit(runs, tensorboard, snapshots, progress, unit)
    results = [result for result, _ in trained]
    files = {
        f"{RUNS_FOLDER}/{r.run.name}": {**(logs if tensorboard == "" else {}), **result_files(r)}
        for r, logs in trained
    }
    models = []
    for result in results:
        folder = f"{RUNS_FOLDER}/{result.run.name}"
        meta = json.loads(files[folder][SIDECAR_FILE])
        models.append(Model(Path(folder), meta, result.state))
    models, calibrations = deployments(models, conditioned)
    # a unit may hold copilots of both pads (random-pad ones beside budget or conditioned)
    record = any(run.pad == "center" and run.pilot in positions_for for run in runs)
    evaluation = evaluate_models(models, eval_episodes, EVAL_SEED, record_steps=record)
    if evaluation.steps is not None:  # positions only at Figure 3's settings (``figure3``)
        steps = evaluation.steps
        setting = steps["method"].map(figure3), steps["method"].map(FIGURE3_PARAMETER)
        reference = (steps["value"] == setting[0]) & (steps["parameter"] == setting[1])
        centre = steps["pad"] == "center"
        evaluation.steps = steps[reference & centre & steps["pilot"].isin(positions_for)]
    tables = [evaluation.episodes]
    crossed_models = [m for m in models if m.run.pad == "random"]
    if crossed_models:  # cross-evaluation: the random-pad copilots with every other pilot
        for pilot in cross_pilots:
            crossed = evaluate_models(crossed_models, eval_episodes, EVAL_SEED, pilot).episodes
            tables.append(crossed[crossed["trained_pilot"] != pilot])  # own pilot: done above
    episodes = pd.concat(tables, ignore_index=True)
    for folder, table in calibrations.items():
        files[folder][CALIBRATION_FILE] = table
    for folder in files:
        if evaluation.steps is not None:
            steps = evaluation.steps[evaluation.steps["model"] == folder]
            if len(steps):
                files[folder][POSITIONS_FILE] = _parquet_bytes(steps)
        files[folder][EVALUATION_FILE] = _parquet_bytes(episodes[episodes["model"] == folder])
    return files


def save_unit(out: Path, files: dict[str, dict[str, bytes]]) -> list[str]:
    """Write a unit's files under the sweep folder; returns the finished run names."""
    for folder, contents in files.items():
        write_files(out / folder, contents)
    return [Path(folder).name for folder in files]


def check_or_write_config(out: Path, config: SweepConfig) -> None:
    """Refuse a folder that holds a different sweep; record the config in a new one."""
    path = out / SWEEP_FILE
    wanted = config.to_dict()
    if path.is_file():
        try:
            meta = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise ConfigError(f"sweep folder {out}: {SWEEP_FILE} is not valid JSON") from None
        if meta.get("results_layout") != RESULTS_LAYOUT:
            raise ConfigError(
                f"sweep folder {out}: written by an older iasa (results layout "
                f"{meta.get('results_layout', 1)}, this one writes {RESULTS_LAYOUT}: return "
                "after penalties, off-pad landings counted as crashes); resume it with that "
                "version or use another --out folder"
            )
        # the name is the config file's: a renamed copy of the same sweep resumes it
        found = {k: v for k, v in (meta.get("config") or {}).items() if k != "name"}
        if found != {k: v for k, v in wanted.items() if k != "name"}:
            differ = sorted(
                k for k in set(found) | set(wanted) if k != "name" and found.get(k) != wanted.get(k)
            )
            raise ConfigError(
                f"sweep folder {out} holds a different sweep (differs in: {', '.join(differ)}); "
                "use another --out folder or the same config"
            )
        return
    if out.exists() and any(p.name != LOCK_FILE for p in out.iterdir()):  # this one's lock
        raise ConfigError(f"sweep folder {out}: exists, is not empty and holds no {SWEEP_FILE}")
    write_json_atomic(
        path,
        {
            "preset": config.name,
            "config": wanted,
            "package_version": __version__,
            "results_layout": RESULTS_LAYOUT,
            "timings": {},
        },
    )


def pending_runs(config: SweepConfig, out: str | Path) -> list[RunConfig]:
    """The runs of the sweep not yet finished in folder ``out``."""
    return [run for run in config.runs() if not is_finished(Path(out), run)]


def run_sweep(
    config: SweepConfig,
    out: str | Path,
    workers: int = 2,
    executor: str = "local",
    address: str | None = None,
    log: Callable[[str], None] = print,
    progress: ProgressFn | None = None,
    snapshot_every: float | None = SNAPSHOT_EVERY,
) -> dict[str, pd.DataFrame]:
    """Train and evaluate every unfinished run, then (re)build the tidy tables.

    ``progress(unit, info)`` receives the training summaries of each work unit.
    With the local executor each unit's training is snapshotted in
    ``out/.snapshots`` every ``snapshot_every`` seconds (``None``: never), so a
    killed sweep resumes mid-training (:mod:`iasa.learning.snapshot`).
    """
    out = Path(out)
    check_choice("executor", executor, EXECUTORS)
    check_writable(out)
    with FolderLock(out):
        return _run_sweep(config, out, workers, executor, address, log, progress, snapshot_every)


def _run_sweep(
    config: SweepConfig,
    out: Path,
    workers: int,
    executor: str,
    address: str | None,
    log: Callable[[str], None],
    progress: ProgressFn | None,
    snapshot_every: float | None,
) -> dict[str, pd.DataFrame]:
    """:func:`run_sweep` in a writable folder this process holds."""
    started = time.perf_counter()
    check_or_write_config(out, config)
    remove_leftovers(out)
    runs = config.runs()
    pending = pending_runs(config, out)
    log(f"sweep {config.name}: {len(runs)} copilots, {len(runs) - len(pending)} already done")
    if warning := never_updated(runs):
        log(warning)
    cross = list(config.cross_eval.pilots) if config.cross_eval else []
    units = plan_units(pending, workers)
    tensorboard = "" if executor == "ray" else str(out / RUNS_FOLDER)
    snapshots = None
    if executor != "ray" and snapshot_every is not None:
        snapshots = Snapshots(str(out / SNAPSHOT_FOLDER), snapshot_every)
    args = (
        config.eval_episodes,
        list(config.positions_for),
        config.figure3_settings(),
        cross,
        config.conditioned,
        tensorboard,
        snapshots,
    )

    def save(files: dict[str, dict[str, bytes]]) -> list[str]:
        names = save_unit(out, files)
        if snapshots is not None:
            snapshots.forget(names)
        return names

    run_units(units, train_and_evaluate_unit, args, save, executor, workers, address, log, progress)
    baselines = pilot_baselines(config, out)
    tables = collect(config, out, baselines)
    for name, table in tables.items():
        _write_parquet(out / SWEEP_TABLES[name], table)
    meta = json.loads((out / SWEEP_FILE).read_text())
    seconds = time.perf_counter() - started
    timings = meta.get("timings", {})
    meta["timings"] = {
        # wall time summed over invocations (a killed invocation's time is not counted)
        "wall_seconds": timings.get("wall_seconds", 0.0) + seconds,
        "invocations": timings.get("invocations", 0) + 1,
        "last_invocation_seconds": seconds,
        "trained_last_invocation": len(pending),
        "copilots": len(runs),
        "workers": workers,
        "executor": executor,
    }
    write_json_atomic(out / SWEEP_FILE, meta)
    return tables


def pilot_baselines(config: SweepConfig, out: Path) -> pd.DataFrame:
    """Each pilot alone on each pad of the sweep, on the lander of the sweep's actions
    (cached per pilot and pad)."""
    pairs = {(pilot, config.pad) for pilot in config.pilots}
    if config.cross_eval is not None:
        pairs |= {(pilot, "random") for pilot in config.cross_eval.pilots}
    kind = "-continuous" if config.continuous else ""
    tables = []
    for pilot, pad in sorted(pairs):
        path = out / "baselines" / f"{pilot}-{pad}{kind}.parquet"
        if not path.is_file():
            table = evaluate_pilot_alone(
                pilot, pad, config.eval_episodes, EVAL_SEED, actions=config.actions
            ).episodes
            _write_parquet(path, table)
        tables.append(read_table(path, refuse_old=True))
    return pd.concat(tables, ignore_index=True)


def _read_all(out: Path, runs: list[RunConfig], file: str) -> list[pd.DataFrame]:
    paths = [run_folder(out, run) / file for run in runs]
    return [read_table(p, refuse_old=True) for p in paths if p.is_file()]


def collect(config: SweepConfig, out: Path, baselines: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """The tidy tables from every finished run (plus the pilot-alone baselines)."""
    runs = config.runs()
    episodes = pd.concat([*_read_all(out, runs, EVALUATION_FILE), baselines], ignore_index=True)
    copilots = per_seed(episodes)
    saved_penalty = episodes.groupby([*GROUP_COLUMNS, "seed"], dropna=False)["penalty"].first()
    copilots = copilots.merge(saved_penalty.rename("saved_penalty").reset_index(), how="left")
    positions = _read_all(out, runs, POSITIONS_FILE)
    positions_table = pd.concat(positions, ignore_index=True) if positions else pd.DataFrame()
    curves = []
    for run in runs:
        path = run_folder(out, run) / CURVE_FILE
        if path.is_file():
            intervention = run.intervention
            curves.append(
                read_table(path, refuse_old=True).assign(
                    pilot=run.pilot,
                    pad=run.pad,
                    method=CONDITIONED if run.conditioned else run.method,
                    parameter=intervention.parameter_name,
                    value=intervention.parameter,
                    seed=run.seed,
                )
            )
    training = pd.concat(curves, ignore_index=True) if curves else pd.DataFrame()
    tables = {
        "episodes": episodes,
        "copilots": copilots,
        "positions": positions_table,
        "training": training,
    }
    # an empty table stays column-less: what the reports read as "not recorded"
    return {k: t.assign(actions=config.actions) if len(t) else t for k, t in tables.items()}
