"""Recorded play sessions: written so that nothing recorded is lost, read back as tidy tables.

A session is a folder:

- ``session.json``: what was flown (the lander's ``actions``, pad, seeds, the
  copilot and its config columns, the episode plan), written atomically when the
  session starts.
- ``episode-0000.csv``, ``episode-0001.csv``, ...: one file per episode, one
  row per step (:func:`step_fields`; on the continuous lander the actions are
  commands, one column per number: :func:`action_fields`). The episode being flown is
  ``episode-NNNN.partial.csv``, appended one line-buffered row per step, so a
  closed window or a killed process (even ``kill -9``) loses nothing already
  recorded. When the lander's episode ends the file is flushed, synced and
  renamed to ``episode-NNNN.csv``; an episode abandoned with the restart key
  or by quitting is renamed ``episode-NNNN.restarted.csv`` / ``.quit.csv``.
  A ``.partial.csv`` left behind is the episode the program died in.
- ``episodes.csv``: the episode table, rebuilt (atomically) after every
  episode for convenience; :func:`load_session` always rebuilds it from the
  step files, which are the record.
- with ``--learn``, ``models/model-NNNN``: the copilot after each learning
  episode (:mod:`iasa.learning.online`).

A session is resumed by writing into the same folder again
(``SessionWriter(..., resume=True)``): new episodes are numbered after the
recorded ones.

:func:`load_session` returns the same columns as the evaluation tables
(:mod:`iasa.evaluation`, :mod:`iasa.rollout`), with ``pilot="human"``, so the
figure code takes sessions as it takes evaluations (continuous sessions, like
continuous evaluations, hold each step's actions as vectors); episodes that did not end
by the lander are ``partial=True`` with ``outcome`` saying why
(``"restarted"``, ``"quit"`` or ``"unfinished"``).
"""

from __future__ import annotations

import csv
import json
import os
import re
from io import StringIO
from pathlib import Path
from typing import IO, Any

import numpy as np
import pandas as pd

from iasa.errors import ConfigError
from iasa.evaluation import _config_columns
from iasa.io import write_atomic, write_json_atomic
from iasa.lander import OUTCOMES
from iasa.models import COMMAND_NAMES, GATED_ACTION_NAMES, STATE_NAMES
from iasa.rollout import EPISODE_COLUMNS, STEP_COLUMNS, summarize

SESSION_FORMAT = "iasa-session"
SESSION_FORMAT_VERSION = 1
SESSION_FILE = "session.json"
EPISODES_FILE = "episodes.csv"
CONDITIONS = ("solo", "assisted")
#: How an episode's file is named by how it ended (``finished``: by the lander).
END_STATUSES = ("finished", "partial", "restarted", "quit")
#: The evaluation's config columns, in its order (``pilot`` is ``"human"`` here).
CONFIG_COLUMNS = tuple(_config_columns(None, "human", "center"))
#: The recorded actions' names (``{who}_action``; continuous: ``{who}_{number}``).
ACTION_COLUMNS = ("pilot_action", "copilot_action", "executed_action")
#: Per continuous action column: the numbers it is recorded as.
COMMAND_PARTS = {
    "pilot_action": COMMAND_NAMES,  # the person's command: main, lateral
    "copilot_action": GATED_ACTION_NAMES,  # the copilot's: main, lateral, gate
    "executed_action": COMMAND_NAMES,
}
_EPISODE_FILE = re.compile(r"^episode-(\d+)(?:\.(partial|restarted|quit))?\.csv$")


def state_fields(pad: str) -> tuple[str, ...]:
    """The state columns of a step row (the state the person saw before acting)."""
    return (*STATE_NAMES, "pad_x") if pad == "random" else STATE_NAMES


def command_columns(column: str) -> tuple[str, ...]:
    """The columns a continuous action is recorded in: ``pilot_action`` ->
    ``pilot_main, pilot_lateral``; ``copilot_action`` -> ``copilot_main, copilot_lateral,
    copilot_gate``; ``executed_action`` -> ``executed_main, executed_lateral``."""
    who = column.removesuffix("_action")
    return tuple(f"{who}_{part}" for part in COMMAND_PARTS[column])


def action_fields(actions: str, pilot: Any, copilot: Any, executed: Any) -> dict[str, Any]:
    """A step's recorded actions: discrete, ``pilot_action``, ``copilot_action`` and
    ``executed_action`` (0..5); continuous, their numbers (see :func:`command_columns`)."""
    if actions == "discrete":
        return dict(zip(ACTION_COLUMNS, (int(pilot), int(copilot), int(executed)), strict=True))
    row: dict[str, Any] = {}
    for column, values in zip(ACTION_COLUMNS, (pilot, copilot, executed), strict=True):
        numbers = np.asarray(values, dtype=np.float32).tolist()
        row.update(zip(command_columns(column), numbers, strict=True))
    return row


def session_actions(meta: dict[str, Any]) -> str:
    """The lander a session was flown on: ``discrete`` (also sessions recorded before the
    continuous lander) or ``continuous``."""
    return str(meta.get("actions", "discrete"))


def require_discrete(meta: dict[str, Any], folder: str | Path, use: str) -> None:
    """Refuse a session flown on the continuous lander for ``use``, which takes the six
    discrete actions only."""
    if session_actions(meta) != "discrete":
        raise ConfigError(
            f"{use}: {folder} was flown on the continuous lander; this takes sessions "
            "of the six discrete actions"
        )


def step_fields(pad: str, actions: str = "discrete") -> tuple[str, ...]:
    """Columns of the per-step files, in order."""
    # the person's keys, what the copilot proposed (the person's own when solo), what was
    # executed; on the continuous lander as numbers (solo: the person's command, gate -1)
    recorded = ACTION_COLUMNS
    if actions != "discrete":
        recorded = tuple(name for column in ACTION_COLUMNS for name in command_columns(column))
    return (
        "time",  # seconds since the session started
        "episode",
        "episode_seed",
        "condition",
        "step",
        *state_fields(pad),
        *recorded,
        "intervened",
        "charged",
        "reward",  # raw_reward minus the copilot's intervention penalty
        "raw_reward",
        "penalty",  # lambda in force
        "budget_left",  # after the step; -1 without a budget
        "outcome",  # on the episode's last step only
        "learning",  # 1 in an episode the copilot learned from (--learn), else 0
    )


def episode_path(folder: Path, episode: int, status: str = "finished") -> Path:
    suffix = "" if status == "finished" else f".{status}"
    return folder / f"episode-{episode:04d}{suffix}.csv"


class SessionWriter:
    """Appends steps to the current episode's file; renames it when the episode ends.

    ``resume=True`` continues the session already in ``folder`` (its
    ``session.json`` is kept, with this start added to ``resumed``).
    """

    def __init__(self, folder: str | Path, meta: dict[str, Any], resume: bool = False) -> None:
        self.folder = Path(folder)
        if (self.folder / SESSION_FILE).exists() and not resume:
            raise ConfigError(
                f"out: {str(self.folder)!r} already holds a session; choose another folder"
            )
        self.folder.mkdir(parents=True, exist_ok=True)
        if resume:
            previous = read_meta(self.folder)
            resumed = [*previous.get("resumed", []), meta["started"]]
            self.meta = {**previous, "plan": meta["plan"], "resumed": resumed, "closed": False}
        else:
            self.meta = {"format": SESSION_FORMAT, "format_version": SESSION_FORMAT_VERSION}
            self.meta.update(meta)
        self.fields = step_fields(self.meta["pad"], session_actions(self.meta))
        write_json_atomic(self.folder / SESSION_FILE, self.meta)
        self._file: IO[str] | None = None
        self._writer: Any = None
        self._episode = -1

    def start_episode(self, episode: int) -> None:
        """Open ``episode-NNNN.partial.csv`` (line-buffered: each row reaches the OS at once)."""
        if self._file is not None:
            raise RuntimeError("start_episode: the previous episode is still open")
        self._episode = episode
        path = episode_path(self.folder, episode, "partial")
        self._file = open(path, "w", newline="", buffering=1)  # noqa: SIM115 - kept open
        self._writer = csv.DictWriter(self._file, self.fields, lineterminator="\n")
        self._writer.writeheader()

    def record(self, row: dict[str, Any]) -> None:
        """Append one step (keys: :func:`step_fields`)."""
        assert self._writer is not None, "record: no episode started"
        self._writer.writerow(row)

    def end_episode(self, status: str = "finished") -> Path:
        """Close the episode's file and rename it by how the episode ended."""
        if status not in ("finished", "restarted", "quit"):
            raise ValueError(f"status: {status!r}")
        assert self._file is not None, "end_episode: no episode started"
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._file = self._writer = None
        final = episode_path(self.folder, self._episode, status)
        os.replace(episode_path(self.folder, self._episode, "partial"), final)
        self.write_episode_table()
        return final

    def write_episode_table(self) -> None:
        episodes, _ = load_session(self.folder)
        write_atomic(self.folder / EPISODES_FILE, lambda tmp: episodes.to_csv(tmp, index=False))

    def close(self, status: str = "quit") -> None:
        """End an episode still open (as ``status``) and record when the session ended."""
        if self._file is not None:
            self.end_episode(status)
        self.meta["closed"] = True
        write_json_atomic(self.folder / SESSION_FILE, self.meta)


# -- reading ---------------------------------------------------------------------
def read_meta(folder: str | Path) -> dict[str, Any]:
    path = Path(folder) / SESSION_FILE
    if not path.is_file():
        raise ConfigError(f"session {folder}: no {SESSION_FILE} (not a play session folder)")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"session {path}: not valid JSON ({error})") from None
    if not isinstance(meta, dict) or meta.get("format") != SESSION_FORMAT:
        raise ConfigError(f"session {path}: not an iasa play session")
    if meta.get("format_version") != SESSION_FORMAT_VERSION:
        raise ConfigError(
            f"session {path}: format version {meta.get('format_version')!r}, "
            f"this iasa reads {SESSION_FORMAT_VERSION}"
        )
    return meta


def _read_steps(path: Path, status: str) -> pd.DataFrame:
    text = path.read_text()
    if status == "partial" and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # the process died inside a row: drop that row
    if not text.strip():
        return pd.DataFrame()
    return pd.read_csv(
        StringIO(text), keep_default_na=False, dtype={"outcome": str, "condition": str}
    )


def _episode_row(steps: pd.DataFrame, status: str) -> dict[str, Any]:
    last = steps.iloc[-1]
    interventions = int(steps["intervened"].sum())
    outcome = str(last["outcome"]) if status == "finished" else status
    if outcome == "partial":
        outcome = "unfinished"
    return {
        "episode": int(last["episode"]),
        "episode_seed": int(last["episode_seed"]),
        "return": float(steps["raw_reward"].sum()),
        "penalised_return": float(steps["reward"].sum()),
        "steps": len(steps),
        "interventions": interventions,
        "intervention_rate": interventions / len(steps),
        "outcome": outcome,
        "condition": str(last["condition"]),
        "learning": bool(last.get("learning", 0)),  # sessions before --learn have no column
        "partial": status != "finished",
    }


def recorded_episodes(folder: str | Path) -> list[tuple[int, str]]:
    """``(episode, status)`` of every episode file in ``folder``, in order
    (status: ``finished``, ``partial``, ``restarted`` or ``quit``)."""
    return sorted(
        (int(m.group(1)), m.group(2) or "finished")
        for path in Path(folder).iterdir()
        if (m := _EPISODE_FILE.match(path.name))
    )


def load_session(folder: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The session's episode table and step table (evaluation columns, ``pilot="human"``).

    Episode columns: :data:`iasa.rollout.EPISODE_COLUMNS`, the evaluation's
    config columns (pilot, trained_pilot, pad, method, parameter, value, seed,
    train_steps, penalty, model), ``condition`` (solo/assisted), ``partial``
    and ``session``. Step columns: :data:`iasa.rollout.STEP_COLUMNS` first,
    then the rest of the recorded fields and the same config columns.
    Episodes with no recorded step are left out.
    """
    folder = Path(folder)
    meta = read_meta(folder)
    episode_rows, step_tables = [], []
    files = sorted(
        (int(m.group(1)), m.group(2) or "finished", path)
        for path in folder.iterdir()
        if (m := _EPISODE_FILE.match(path.name))
    )
    for _, status, path in files:
        steps = _read_steps(path, status)
        if steps.empty:
            continue
        row = _episode_row(steps, status)
        episode_rows.append(row)
        step_tables.append(steps.assign(partial=row["partial"]))
    columns = meta["columns"]  # per condition: the evaluation's config columns
    config_names = [name for name in CONFIG_COLUMNS if name in next(iter(columns.values()))]
    extra = ["condition", "learning", "partial", "session"]
    names = [*EPISODE_COLUMNS, "condition", "learning", "partial"]
    episodes = pd.DataFrame(episode_rows, columns=names)
    episodes = _with_config(episodes, columns, folder.name)
    episodes = episodes[[*EPISODE_COLUMNS, *config_names, *extra]]
    actions = session_actions(meta)
    if step_tables:
        steps = pd.concat(step_tables, ignore_index=True)
    else:
        steps = pd.DataFrame(columns=[*step_fields(meta["pad"], actions), "partial"])
    if "learning" not in steps.columns:  # recorded before --learn existed
        steps["learning"] = 0
    steps = _with_config(steps, columns, folder.name)
    steps["outcome"] = steps["outcome"].astype(object).where(steps["outcome"].notna(), "")
    integers = ("episode", "step")
    if actions == "discrete":
        integers += ACTION_COLUMNS
    else:
        steps = _with_command_vectors(steps)
    for name in integers:
        steps[name] = steps[name].astype(np.int64)
    for name in ("intervened", "charged", "partial", "learning"):
        steps[name] = steps[name].astype(bool)
    for name in ("partial", "learning"):
        episodes[name] = episodes[name].astype(bool)
    rest = [c for c in steps.columns if c not in STEP_COLUMNS and c not in config_names]
    steps = steps[[*STEP_COLUMNS, *[c for c in rest if c not in extra], *config_names, *extra]]
    return episodes.reset_index(drop=True), steps.reset_index(drop=True)


def _with_command_vectors(steps: pd.DataFrame) -> pd.DataFrame:
    """A continuous session's steps with ``pilot_action``, ``copilot_action`` and
    ``executed_action`` as one float32 vector per row, as in a continuous evaluation's."""
    steps = steps.copy()
    for column in ACTION_COLUMNS:
        numbers = steps[list(command_columns(column))].to_numpy(np.float32)
        steps[column] = pd.Series(list(numbers), index=steps.index, dtype=object)
    return steps


def _with_config(table: pd.DataFrame, columns: dict[str, dict], session: str) -> pd.DataFrame:
    """Add each row's config columns, by its condition; a column recorded per step (the
    lambda in force, which the assistance dial moves) is kept as recorded."""
    table = table.copy()
    for name in next(iter(columns.values())):
        if name in table.columns:
            continue
        values = {condition: cols[name] for condition, cols in columns.items()}
        table[name] = table["condition"].map(values)
    table["session"] = session
    return table


# -- summary ---------------------------------------------------------------------
def session_phases(episodes: pd.DataFrame) -> pd.Series:
    """Each episode's phase: its condition, except that in a session where the copilot
    learned the assisted episodes are ``assisted, learning`` or ``assisted, frozen``."""
    phases = episodes["condition"].astype(object).copy()
    learning = episodes["learning"] if "learning" in episodes else pd.Series(False, episodes.index)
    if learning.any():
        assisted = episodes["condition"] == "assisted"
        phases[assisted & learning] = "assisted, learning"
        phases[assisted & ~learning] = "assisted, frozen"
    return phases


def summarize_session(episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per condition (solo, assisted) of finished episodes: means and outcome rates;
    with learning, one row per phase (solo, assisted learning, assisted frozen).

    Columns: condition, the metrics of :func:`iasa.rollout.summarize`
    (episodes, return, penalised_return, intervention_rate, success, off_pad, crash,
    timeout, steps) and ``partial`` (episodes that did not end by the lander, left out).
    """
    rows = []
    phases = session_phases(episodes)
    for condition in ("solo", "assisted", "assisted, learning", "assisted, frozen"):
        group = episodes[phases == condition]
        if group.empty:
            continue
        finished = group[~group["partial"] & group["outcome"].isin(OUTCOMES)]
        metrics = {"episodes": 0.0} if finished.empty else summarize(finished)
        rows.append({"condition": condition, **metrics, "partial": int(group["partial"].sum())})
    return pd.DataFrame(rows)
