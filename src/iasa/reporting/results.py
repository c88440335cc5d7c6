"""A sweep's results folder, loaded and checked: the tables every figure and table reads.

Required: ``episodes.parquet``, ``copilots.parquet`` and ``sweep.json``.
Optional: ``positions.parquet`` (per-step positions, for Figure 3) and
``training.parquet`` (training curves); when absent or empty they load as
``None`` and the figures that need them are skipped, not failed. Tables of
the old layout are read in the current one (:func:`iasa.schema.current_layout`),
and the notes say what they cannot tell (off-pad landings among crashes).

A folder holds one kind of action (:attr:`Results.actions`): its tables' ``actions``
column, or, in tables written before it, its sweep config's (discrete when absent).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from iasa.errors import ConfigError
from iasa.schema import (
    COPILOTS_FILE,
    EPISODES_FILE,
    GROUP_COLUMNS,
    METHODS,
    OFF_PAD,
    POSITIONS_FILE,
    SETTING_COLUMNS,
    SUMMARY_METRICS,
    SWEEP_FILE,
    TRAINING_FILE,
    read_table,
)

REQUIRED_FILES = (EPISODES_FILE, COPILOTS_FILE, SWEEP_FILE)
#: Pilots in display order; any other pilot follows, alphabetically.
PILOT_ORDER = ("optimal", "laggy", "noisy", "sensor", "noop", "human")
#: What :attr:`Results.notes` says of results written before ``off_pad`` was an outcome.
NO_OFF_PAD_NOTE = (
    f"{COPILOTS_FILE}: written before off_pad was an outcome; its crash rate also counts "
    "coming to rest off the pad, and off_pad is unknown (shown as -)"
)

#: The column of a sweep's tables naming its kind of action (``RunConfig.actions``).
ACTIONS = "actions"
#: Each kind of action as titles and captions name it.
ACTION_LABELS = {
    "discrete": "six discrete actions, Double DQN copilots",
    "continuous": "continuous actions, SAC copilots",
}
#: What counts as an intervention with each kind of action (captions say it).
INTERVENTION_MEANING = {
    "discrete": "the executed action differed from the pilot's",
    "continuous": "the copilot's gate was open, so its [main, lateral] command was executed "
    "instead of the pilot's",
}

EPISODE_COLUMNS = ("episode", "return", "intervention_rate", "outcome", *GROUP_COLUMNS, "seed")
COPILOT_COLUMNS = (*GROUP_COLUMNS, "seed", *SUMMARY_METRICS)
POSITION_COLUMNS = ("episode", "x", "y", "intervened", "pilot", "pad", *SETTING_COLUMNS, "seed")
TRAINING_COLUMNS = (
    "step",
    "return",
    "intervention_rate",
    "penalty",
    "pilot",
    "pad",
    *SETTING_COLUMNS,
    "seed",
)


@dataclass
class Results:
    """The tables of one results folder (optional ones are ``None`` when absent or empty)."""

    folder: Path
    episodes: pd.DataFrame
    copilots: pd.DataFrame
    sweep: dict[str, Any]
    positions: pd.DataFrame | None = None
    training: pd.DataFrame | None = None
    notes: list[str] = field(default_factory=list)
    actions: str = "discrete"  # the copilots' kind of action (a key of ACTION_LABELS)

    @property
    def actions_label(self) -> str:
        """``"continuous actions, SAC copilots"``: the kind of action, for titles."""
        return ACTION_LABELS[self.actions]

    @property
    def continuous(self) -> bool:
        return self.actions == "continuous"

    @property
    def preset(self) -> str:
        """The sweep's preset (or its config's name, or the folder's name)."""
        return str(self.sweep.get("preset") or self.config.get("name") or self.folder.name)

    @property
    def config(self) -> dict[str, Any]:
        return dict(self.sweep.get("config") or {})

    @property
    def timings(self) -> dict[str, Any]:
        return dict(self.sweep.get("timings") or {})


def order_pilots(pilots: Any) -> list[str]:
    """Distinct pilot names in display order (known pilots first, then alphabetically)."""
    names = {str(p) for p in pilots}
    known = [p for p in PILOT_ORDER if p in names]
    return known + sorted(names - set(known))


def order_methods(methods: Any) -> list[str]:
    """Distinct method names in display order (:data:`~iasa.schema.METHODS` first; "none",
    the pilot alone, left out)."""
    names = {str(m) for m in methods}
    known = [m for m in METHODS if m in names]
    return known + sorted(names - set(known) - {"none"})


def _check_columns(table: pd.DataFrame, required: tuple[str, ...], path: Path) -> None:
    missing = [c for c in required if c not in table.columns]
    if missing:
        raise ConfigError(
            f"{path}: missing column(s) {', '.join(missing)}; "
            f"a results table needs {', '.join(required)}"
        )


def _read_table(path: Path, required: tuple[str, ...]) -> pd.DataFrame:
    table = read_table(path)
    _check_columns(table, required, path)
    return table


def _read_optional(path: Path, required: tuple[str, ...]) -> pd.DataFrame | None:
    """An optional table, or ``None`` when absent or empty (a sweep writes an empty,
    column-less table when it recorded nothing)."""
    if not path.exists():
        return None
    table = read_table(path)
    if table.empty:
        return None
    _check_columns(table, required, path)
    return table


def _read_sweep(path: Path) -> dict[str, Any]:
    try:
        sweep = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ConfigError(f"{path}: not a readable JSON file ({error})") from None
    if not isinstance(sweep, dict):
        raise ConfigError(f"{path}: must hold a JSON object with preset, config, timings")
    return sweep


def _actions(copilots: pd.DataFrame, sweep: dict[str, Any], path: Path) -> str:
    """The one kind of action of a folder's copilots (see :data:`ACTIONS`)."""
    if ACTIONS in copilots.columns:
        kinds = sorted({str(k) for k in copilots[ACTIONS].dropna()})
    else:  # written before the column: the sweep's config says (discrete when it does not)
        kinds = [str((sweep.get("config") or {}).get(ACTIONS, "discrete"))]
    unknown = [k for k in kinds if k not in ACTION_LABELS]
    if unknown or len(kinds) != 1:
        raise ConfigError(
            f"{path}: {ACTIONS} {', '.join(map(repr, kinds)) or 'empty'}; a results folder "
            f"holds one of {', '.join(map(repr, ACTION_LABELS))} (report other kinds apart)"
        )
    return kinds[0]


def load_results(folder: str | Path) -> Results:
    """Read and check a results folder; a folder that is not one raises :class:`ConfigError`."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(
            f"results: {str(folder)!r} is not a folder; give a sweep's results folder"
        )
    for name in REQUIRED_FILES:
        if not (folder / name).is_file():
            raise ConfigError(
                f"results: {str(folder)!r} is not a results folder: {name} is missing "
                f"(a results folder holds {', '.join(REQUIRED_FILES)})"
            )
    episodes = _read_table(folder / EPISODES_FILE, EPISODE_COLUMNS)
    if episodes.empty:
        raise ConfigError(f"{folder / EPISODES_FILE}: holds no episodes")
    copilots = _read_table(folder / COPILOTS_FILE, COPILOT_COLUMNS)
    sweep = _read_sweep(folder / SWEEP_FILE)
    results = Results(
        folder=folder,
        episodes=episodes,
        copilots=copilots,
        sweep=sweep,
        positions=_read_optional(folder / POSITIONS_FILE, POSITION_COLUMNS),
        training=_read_optional(folder / TRAINING_FILE, TRAINING_COLUMNS),
        actions=_actions(copilots, sweep, folder / COPILOTS_FILE),
    )
    for name, table in ((POSITIONS_FILE, results.positions), (TRAINING_FILE, results.training)):
        if table is None:
            results.notes.append(f"{name}: not in these results")
    if copilots[OFF_PAD].isna().all():  # what an old table's off_pad reads as
        results.notes.append(NO_OFF_PAD_NOTE)
    return results
