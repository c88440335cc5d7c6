"""The names results are written and read by: outcomes, columns, methods, files.

Writers (:mod:`iasa.rollout`, :mod:`iasa.evaluation`, training and sweeps) and
readers (:mod:`iasa.reporting`, play summaries) import them from here, so a
column, an outcome or a file has one name. Two returns are measured of every
episode:

- ``return``: the task's return, the sum of the lander's own rewards (what the
  paper plots; comparable across methods and with the pilot alone);
- ``penalised_return``: ``return`` minus lambda per charged intervention (what
  a copilot is trained to maximise).

Tables written before these names (``return`` after penalties, ``raw_return``
the task's, coming to rest off the pad counted as ``crash``) are read through
:func:`read_table` / :func:`current_layout`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from iasa.errors import ConfigError
from iasa.interventions import METHODS as METHODS  # the methods, in display order

if TYPE_CHECKING:
    import pandas as pd

# -- how an episode ends ----------------------------------------------------------
SUCCESS = "success"  # at rest between the flags
OFF_PAD = "off_pad"  # at rest elsewhere (the stock centre-pad reward still pays +100)
CRASH = "crash"  # body contact or leaving the screen
TIMEOUT = "timeout"  # the step limit reached
OUTCOMES = (SUCCESS, OFF_PAD, CRASH, TIMEOUT)

# -- columns ------------------------------------------------------------------------
RETURN = "return"
PENALISED_RETURN = "penalised_return"
#: What is measured of every finished episode (training curves and evaluations alike).
EPISODE_METRICS = (
    RETURN,
    PENALISED_RETURN,
    "steps",
    "interventions",
    "intervention_rate",
    "outcome",
)
EPISODE_COLUMNS = ("episode", "episode_seed", *EPISODE_METRICS)
STEP_COLUMNS = (
    "episode",
    "step",
    "x",
    "y",
    "pilot_action",
    "copilot_action",
    "executed_action",
    "intervened",
    "raw_reward",
)
#: What identifies a setting: who flew, with which copilot, where.
GROUP_COLUMNS = ("pilot", "trained_pilot", "pad", "method", "parameter", "value")
SETTING_COLUMNS = ("method", "parameter", "value")
#: The per-copilot means summarised over seeds (each outcome's rate among them).
SUMMARY_METRICS = (RETURN, "intervention_rate", *OUTCOMES)

# -- methods and settings -------------------------------------------------------------
#: The method label of a penalty-conditioned copilot in result tables (its own curve).
CONDITIONED = "conditioned"
#: Figure 3's settings in the paper (method -> value of its main parameter): evaluation
#: positions are recorded for these and the figure draws them. A conditioned copilot is
#: the penalty method with lambda as an input: it is drawn at the penalty's lambda.
FIGURE3_SETTINGS = {
    "tolerance": 0.7,
    "budget": 50.0,
    "penalty": 5.0,
    "adaptive": 0.7,
    CONDITIONED: 5.0,
}

# -- files ------------------------------------------------------------------------------
#: The version of these names a sweep folder is written in (recorded in its ``sweep.json``);
#: 1, before it was recorded: ``return`` after penalties, ``raw_return``, off-pad as crash.
RESULTS_LAYOUT = 2
SWEEP_FILE = "sweep.json"  # a sweep folder's config and timings
EPISODES_FILE = "episodes.parquet"  # one row per evaluation episode
COPILOTS_FILE = "copilots.parquet"  # one row per copilot (per_seed) and pilot alone
POSITIONS_FILE = "positions.parquet"  # per-step positions at Figure 3's settings
TRAINING_FILE = "training.parquet"  # one row per training episode of every run
SNAPSHOT_FOLDER = ".snapshots"  # trainings in progress, beside the run folders
SNAPSHOT_EVERY = 600.0  # seconds of training between snapshots, by default
#: The tidy tables of a sweep folder, by name.
SWEEP_TABLES = {
    "episodes": EPISODES_FILE,
    "copilots": COPILOTS_FILE,
    "positions": POSITIONS_FILE,
    "training": TRAINING_FILE,
}
# in a run's folder (next to the model files)
EVALUATION_FILE = "evaluation.parquet"  # its evaluation episodes; marks the run finished
CALIBRATION_FILE = "calibration.parquet"  # a conditioned copilot's lambdas tried per target
CURVE_FILE = "training.csv"  # one row per training episode
CHECKPOINT_EVALUATIONS_FILE = "evaluations.csv"  # periodic evaluations during training

# -- reading tables of either layout ------------------------------------------------------
_OLD_TASK_RETURN = "raw_return"


def is_old_layout(table: pd.DataFrame) -> bool:
    """Whether ``table`` was written before ``penalised_return`` and ``off_pad``.

    Old per-episode tables have ``raw_return``; old per-copilot tables have
    outcome rates without ``off_pad``.
    """
    columns = set(table.columns)
    return _OLD_TASK_RETURN in columns or (CRASH in columns and OFF_PAD not in columns)


def current_layout(table: pd.DataFrame, source: str = "table") -> pd.DataFrame:
    """``table`` with the current column names, whichever layout it was written in.

    Old per-episode tables (evaluations, training curves) named the return after
    penalties ``return`` and the task's ``raw_return``: they become
    ``penalised_return`` and ``return``. Old per-copilot tables already used
    these names but had no ``off_pad`` rate; their ``crash`` also counts coming
    to rest off the pad, which cannot be told apart afterwards, so ``off_pad``
    is added as NaN (unknown). A table with both ``raw_return`` and
    ``penalised_return`` fits neither layout and is refused, naming ``source``.
    """
    columns = set(table.columns)
    if _OLD_TASK_RETURN in columns:
        if PENALISED_RETURN in columns:
            raise ConfigError(
                f"{source}: has both {_OLD_TASK_RETURN} and {PENALISED_RETURN}; it is in "
                f"neither the old layout ({RETURN} after penalties, {_OLD_TASK_RETURN} the "
                f"task's) nor the current one ({RETURN} the task's, {PENALISED_RETURN})"
            )
        table = table.rename(columns={RETURN: PENALISED_RETURN, _OLD_TASK_RETURN: RETURN})
    if CRASH in columns and OFF_PAD not in columns:
        table = table.assign(**{OFF_PAD: float("nan")})
    return table


def read_table(path: str | Path, refuse_old: bool = False) -> pd.DataFrame:
    """A results table (``.csv`` or Parquet) in the current layout (:func:`current_layout`).

    With ``refuse_old`` a table in the old layout is refused: its off-pad
    landings are among its crashes and cannot be recounted, so it must not be
    mixed with new tables. Unreadable files raise :class:`ConfigError`.
    """
    import pandas as pd

    path = Path(path)
    kind = "CSV" if path.suffix == ".csv" else "Parquet"
    try:
        table = pd.read_csv(path) if kind == "CSV" else pd.read_parquet(path)
    except Exception as error:  # pandas and pyarrow raise several types for a bad file
        raise ConfigError(f"{path}: not a readable {kind} table ({error})") from None
    if refuse_old and is_old_layout(table):
        raise ConfigError(
            f"{path}: written by an older iasa ({RETURN} after penalties, "
            f"{_OLD_TASK_RETURN} the task's; coming to rest off the pad counted as a crash), "
            "which cannot be recounted; write these results into a new folder"
        )
    return current_layout(table, str(path))
