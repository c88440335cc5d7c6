"""Run a sweep so that it can be killed at any moment and resumed with the same command.

Layout of a sweep folder::

    sweep.json               the config (a different config is refused) and timings
    runs/{run}/              each copilot: model, training.csv, evaluation.parquet[, positions]
    baselines/{pilot}-{pad}.parquet   each pilot alone
    episodes.parquet, copilots.parquet, positions.parquet, training.parquet   tidy tables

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

import pandas as pd

from iasa import __version__
from iasa.calibration import at_penalty, calibrate
from iasa.errors import ConfigError
from iasa.evaluation import CONDITIONED, EVAL_SEED, evaluate_models, evaluate_pilot_alone, per_seed
from iasa.experiments.sweep_config import ConditionedConfig, SweepConfig
from iasa.io import write_atomic, write_json_atomic
from iasa.learning.config import RunConfig
from iasa.learning.population import train_population
from iasa.learning.runner import plan_units, result_files, write_files
from iasa.models import SIDECAR_FILE, Model

EVALUATION_FILE = "evaluation.parquet"
POSITIONS_FILE = "positions.parquet"
CALIBRATION_FILE = "calibration.parquet"  # a conditioned copilot's lambdas tried per target
#: Figure 3's reference settings: evaluation positions are recorded for these.
FIGURE3_SETTINGS = {"tolerance": 0.7, "penalty": 5.0, "budget": 50.0, "adaptive": 0.7}


def _write_parquet(path: Path, table: pd.DataFrame) -> None:
    write_atomic(path, lambda tmp: table.to_parquet(tmp, index=False))


def run_folder(out: Path, run: RunConfig) -> Path:
    return out / "runs" / run.name


def is_finished(out: Path, run: RunConfig) -> bool:
    return (run_folder(out, run) / EVALUATION_FILE).is_file()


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
        for target in conditioned.target_rates:
            found = calibrate(model, target, conditioned.calibration_episodes)
            deployed.append(at_penalty(model, found.penalty, target))
            tables.append(found.tried.assign(target_rate=target, chosen=found.penalty))
        if tables:
            calibrations[str(model.path)] = _parquet_bytes(pd.concat(tables, ignore_index=True))
    return deployed, calibrations


def train_and_evaluate_unit(
    runs: list[RunConfig],
    eval_episodes: int,
    positions_for: list[str],
    cross_pilots: list[str],
    conditioned: ConditionedConfig | None = None,
) -> dict[str, dict[str, bytes]]:
    """One work unit: train a population and evaluate each copilot.

    Returns each run's files (relative folder -> file name -> bytes) for the
    caller to write, so workers need no shared filesystem (a Ray cluster).
    The evaluation file comes last: it marks the run finished.
    """
    results = train_population(runs)
    files = {f"runs/{r.run.name}": result_files(r) for r in results}
    models = []
    for result in results:
        folder = f"runs/{result.run.name}"
        meta = json.loads(files[folder][SIDECAR_FILE])
        models.append(Model(Path(folder), meta, result.state))
    models, calibrations = deployments(models, conditioned)
    record = runs[0].pad == "center" and any(run.pilot in positions_for for run in runs)
    evaluation = evaluate_models(models, eval_episodes, EVAL_SEED, record_steps=record)
    if evaluation.steps is not None:  # positions only at Figure 3's reference settings
        steps = evaluation.steps
        reference = steps["value"] == steps["method"].map(FIGURE3_SETTINGS)
        evaluation.steps = steps[reference & steps["pilot"].isin(positions_for)]
    tables = [evaluation.episodes]
    if runs[0].pad == "random":  # cross-evaluation: the same copilots with every other pilot
        for pilot in cross_pilots:
            crossed = evaluate_models(models, eval_episodes, EVAL_SEED, pilot).episodes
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
    path = out / "sweep.json"
    wanted = config.to_dict()
    if path.is_file():
        try:
            found = json.loads(path.read_text()).get("config")
        except json.JSONDecodeError:
            raise ConfigError(f"sweep folder {out}: sweep.json is not valid JSON") from None
        if found != wanted:
            differ = sorted(
                k for k in set(found or {}) | set(wanted) if (found or {}).get(k) != wanted.get(k)
            )
            raise ConfigError(
                f"sweep folder {out} holds a different sweep (differs in: {', '.join(differ)}); "
                "use another --out folder or the same config"
            )
        return
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"sweep folder {out}: exists, is not empty and holds no sweep.json")
    write_json_atomic(
        path,
        {"preset": config.name, "config": wanted, "package_version": __version__, "timings": {}},
    )


def run_sweep(
    config: SweepConfig,
    out: str | Path,
    workers: int = 2,
    executor: str = "local",
    address: str | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, pd.DataFrame]:
    """Train and evaluate every unfinished run, then (re)build the tidy tables."""
    from iasa.experiments.executors import run_units

    out = Path(out)
    started = time.perf_counter()
    check_or_write_config(out, config)
    runs = config.runs()
    pending = [run for run in runs if not is_finished(out, run)]
    log(f"sweep {config.name}: {len(runs)} copilots, {len(runs) - len(pending)} already done")
    cross = list(config.cross_eval.pilots) if config.cross_eval else []
    units = plan_units(pending, workers)
    args = (config.eval_episodes, list(config.positions_for), cross, config.conditioned)
    run_units(
        units,
        train_and_evaluate_unit,
        args,
        lambda files: save_unit(out, files),
        executor,
        workers,
        address,
        log,
    )
    baselines = pilot_baselines(config, out)
    tables = collect(config, out, baselines)
    for name, table in tables.items():
        _write_parquet(out / f"{name}.parquet", table)
    meta = json.loads((out / "sweep.json").read_text())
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
    write_json_atomic(out / "sweep.json", meta)
    return tables


def pilot_baselines(config: SweepConfig, out: Path) -> pd.DataFrame:
    """Each pilot alone on each pad of the sweep (cached per pilot and pad)."""
    pairs = {(pilot, config.pad) for pilot in config.pilots}
    if config.cross_eval is not None:
        pairs |= {(pilot, "random") for pilot in config.cross_eval.pilots}
    tables = []
    for pilot, pad in sorted(pairs):
        path = out / "baselines" / f"{pilot}-{pad}.parquet"
        if not path.is_file():
            table = evaluate_pilot_alone(pilot, pad, config.eval_episodes, EVAL_SEED).episodes
            _write_parquet(path, table)
        tables.append(pd.read_parquet(path))
    return pd.concat(tables, ignore_index=True)


def _read_all(out: Path, runs: list[RunConfig], file: str) -> list[pd.DataFrame]:
    return [pd.read_parquet(p) for run in runs if (p := run_folder(out, run) / file).is_file()]


def collect(config: SweepConfig, out: Path, baselines: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """The tidy tables from every finished run (plus the pilot-alone baselines)."""
    runs = config.runs()
    episodes = pd.concat([*_read_all(out, runs, EVALUATION_FILE), baselines], ignore_index=True)
    copilots = per_seed(episodes)
    saved_penalty = episodes.groupby(
        ["pilot", "trained_pilot", "pad", "method", "parameter", "value", "seed"], dropna=False
    )["penalty"].first()
    copilots = copilots.merge(saved_penalty.rename("saved_penalty").reset_index(), how="left")
    positions = _read_all(out, runs, POSITIONS_FILE)
    positions_table = pd.concat(positions, ignore_index=True) if positions else pd.DataFrame()
    curves = []
    for run in runs:
        path = run_folder(out, run) / "training.csv"
        if path.is_file():
            intervention = run.intervention
            curves.append(
                pd.read_csv(path).assign(
                    pilot=run.pilot,
                    pad=run.pad,
                    method=CONDITIONED if run.conditioned else run.method,
                    parameter=intervention.parameter_name,
                    value=intervention.parameter,
                    seed=run.seed,
                )
            )
    training = pd.concat(curves, ignore_index=True) if curves else pd.DataFrame()
    return {
        "episodes": episodes,
        "copilots": copilots,
        "positions": positions_table,
        "training": training,
    }
