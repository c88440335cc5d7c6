"""Recorded play sessions as Minari datasets (Farama's standard for offline RL data).

One Minari episode per recorded episode, in order. Observations are the full
state the person saw (8 numbers, 9 on the random pad); actions are the
executed actions (``Discrete(6)``); rewards are the task's (``raw_reward``).
Per-step infos hold the pilot's (the person's), the copilot's and the executed
action, the intervention flag, the charge, the penalised reward, lambda, the
budget left, the condition (0 solo, 1 assisted), the session's episode
number and seed, and on the last step how the episode ended (``outcome``: an
index into :data:`ENDINGS`; -1 on the other steps). A session records the
state before each step; the state after the last step is rebuilt by replaying
the executed actions from the episode's seed (the lander is deterministic;
every recorded state is checked on the way).

An episode ended by the lander is a termination (or a truncation on a
timeout); one abandoned (restarted, quit, or the program died) is a truncation.
The session's ``session.json`` is kept in the dataset's description.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from iasa.actions import NUM_ACTIONS
from iasa.errors import ConfigError
from iasa.lander import OUTCOMES, make_lander
from iasa.play.session import (
    CONDITIONS,
    load_session,
    read_meta,
    require_discrete,
    state_fields,
)

FORMATS = ("minari",)
INFO_COLUMNS = (
    "pilot_action",
    "copilot_action",
    "executed_action",
    "intervened",
    "charged",
    "reward",
    "penalty",
    "budget_left",
)
#: how an episode ended, as the ``outcome`` info of its last step (-1 on the others)
ENDINGS = (*OUTCOMES, "restarted", "quit", "unfinished")
REPLAY_TOLERANCE = 1e-4  # recorded states are written as text; the replay must agree


def dataset_id(session: str | Path) -> str:
    """``iasa/{session folder}-v0``, with characters Minari refuses made dashes."""
    name = "".join(c if c.isalnum() else "-" for c in Path(session).resolve().name).strip("-")
    return f"iasa/{name or 'session'}-v0"


def final_observation(steps: pd.DataFrame, pad: str, columns: tuple[str, ...]) -> np.ndarray:
    """The state after the episode's last step, from replaying it (checked on the way)."""
    lander = make_lander(pad)
    obs, _ = lander.reset(seed=int(steps["episode_seed"].iloc[0]))
    for recorded, action in zip(
        steps[list(columns)].to_numpy(), steps["executed_action"].to_numpy(), strict=True
    ):
        if not np.allclose(obs[: len(columns)], recorded, atol=REPLAY_TOLERANCE):
            episode = int(steps["episode"].iloc[0])
            raise ConfigError(
                f"session episode {episode}: replaying its actions does not give its recorded "
                "states (was it recorded by another version of the lander?)"
            )
        obs, *_ = lander.step(int(action))
    return np.asarray(obs[: len(columns)], dtype=np.float32)


def episode_buffers(folder: str | Path) -> tuple[list[Any], dict[str, Any]]:
    """The session's episodes as Minari episode buffers, and the session's metadata."""
    from minari.data_collector import EpisodeBuffer

    meta = read_meta(folder)
    require_discrete(meta, folder, "export")
    episodes, steps = load_session(folder)
    if episodes.empty:
        raise ConfigError(f"session {folder}: no recorded episode to export")
    columns = state_fields(meta["pad"])
    buffers = []
    for (episode, seed), group in steps.groupby(["episode", "episode_seed"], sort=True):
        row = episodes[episodes["episode"] == episode].iloc[0]
        observations = group[list(columns)].to_numpy(dtype=np.float32)
        last = final_observation(group, meta["pad"], columns)
        count = len(group)
        ended = not bool(row["partial"])
        terminated = np.zeros(count, dtype=bool)
        truncated = np.zeros(count, dtype=bool)
        terminated[-1] = ended and row["outcome"] != "timeout"
        truncated[-1] = not terminated[-1]
        infos = {name: group[name].to_numpy() for name in INFO_COLUMNS}
        infos["intervened"] = infos["intervened"].astype(bool)
        infos["charged"] = infos["charged"].astype(bool)
        infos["condition"] = group["condition"].map(CONDITIONS.index).to_numpy(np.int64)
        infos["session_episode"] = np.full(count, int(episode), dtype=np.int64)
        infos["episode_seed"] = np.full(count, int(seed), dtype=np.int64)
        infos["outcome"] = np.full(count, -1, dtype=np.int64)
        infos["outcome"][-1] = ENDINGS.index(str(row["outcome"]))
        buffers.append(
            EpisodeBuffer(
                id=len(buffers),
                seed=int(seed),
                observations=np.vstack([observations, last[None]]),
                actions=group["executed_action"].to_numpy(np.int64),
                rewards=group["raw_reward"].to_numpy(np.float64).tolist(),
                terminations=terminated.tolist(),
                truncations=truncated.tolist(),
                infos=_with_first_info(infos),
            )
        )
    return buffers, meta


def _with_first_info(infos: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Minari stores one info per observation (the reset's first): the first step's again.

    Each value is stored with shape ``(1,)``: Minari's arrow storage cannot read back
    scalar infos (shape ``()``) it wrote (0.5.4).
    """
    return {name: np.concatenate([values[:1], values])[:, None] for name, values in infos.items()}


def export_session(folder: str | Path, out: str | Path, format: str = "minari") -> Path:
    """Write session ``folder`` as a dataset folder ``out`` (refused if ``out`` exists)."""
    import gymnasium as gym
    import minari

    if format not in FORMATS:
        raise ConfigError(f"format: {format!r} is not allowed; choose one of {FORMATS}")
    out = Path(out).resolve()
    if out.exists():
        raise ConfigError(f"out: {out} exists; give a new folder for the dataset")
    buffers, meta = episode_buffers(folder)
    size = len(state_fields(meta["pad"]))
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".export-", dir=out.parent) as scratch:
        name = dataset_id(folder)
        previous = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = scratch
        try:
            with warnings.catch_warnings():
                # Minari asks for an author, a code link and an env spec: a session has none
                warnings.simplefilter("ignore", UserWarning)
                minari.create_dataset_from_buffers(
                    name,
                    buffers,
                    observation_space=gym.spaces.Box(-np.inf, np.inf, (size,), np.float32),
                    action_space=gym.spaces.Discrete(NUM_ACTIONS),
                    algorithm_name="iasa play (a person, with or without a copilot)",
                    description=json.dumps({"iasa_session": meta}, sort_keys=True),
                    data_format="arrow",
                )
        finally:
            if previous is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = previous
        os.replace(Path(scratch) / name, out)  # the whole dataset appears at once
    return out


def load_dataset(path: str | Path) -> Any:
    """A Minari dataset written by :func:`export_session` (or any one), from its folder."""
    from minari import MinariDataset

    path = Path(path)
    if not (path / "data").is_dir():
        raise ConfigError(f"dataset {path}: not a Minari dataset folder (no data/)")
    return MinariDataset(path / "data")


def is_dataset(path: str | Path) -> bool:
    """Whether ``path`` is a Minari dataset folder (rather than a session folder)."""
    return (Path(path) / "data" / "metadata.json").is_file()


def dataset_session(path: str | Path) -> tuple[dict[str, Any], pd.DataFrame, pd.DataFrame]:
    """A dataset written by :func:`export_session`, read back as its session: the
    session's metadata, an episode table and a step table with the columns of
    :func:`iasa.play.session.load_session` that the data holds (states, actions,
    rewards, flags, condition, episode, episode seed, outcome, partial)."""
    dataset = load_dataset(path)
    description = dataset.storage.metadata.get("description") or "{}"
    try:
        meta = json.loads(description)["iasa_session"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise ConfigError(f"dataset {path}: not exported from an iasa session") from None
    columns = state_fields(meta["pad"])
    step_tables, episode_rows = [], []
    for episode in dataset.iterate_episodes():
        infos = {name: np.asarray(values)[1:, 0] for name, values in episode.infos.items()}
        table = pd.DataFrame(np.asarray(episode.observations)[:-1], columns=list(columns))
        for name in INFO_COLUMNS:
            table[name] = infos[name]
        table["raw_reward"] = np.asarray(episode.rewards)
        table["condition"] = [CONDITIONS[int(c)] for c in infos["condition"]]
        table["episode"] = infos["session_episode"]
        table["episode_seed"] = infos["episode_seed"]
        outcome = ENDINGS[int(infos["outcome"][-1])]
        partial = outcome not in OUTCOMES
        table["partial"] = partial
        step_tables.append(table)
        episode_rows.append(
            {
                "episode": int(table["episode"].iloc[0]),
                "episode_seed": int(table["episode_seed"].iloc[0]),
                "return": float(table["raw_reward"].sum()),
                "penalised_return": float(table["reward"].sum()),
                "steps": len(table),
                "interventions": int(table["intervened"].sum()),
                "intervention_rate": float(table["intervened"].mean()),
                "outcome": outcome,
                "condition": str(table["condition"].iloc[0]),
                "partial": partial,
            }
        )
    return meta, pd.DataFrame(episode_rows), pd.concat(step_tables, ignore_index=True)


def dataset_steps(path: str | Path) -> pd.DataFrame:
    """A dataset's steps as a table (see :func:`dataset_session`)."""
    return dataset_session(path)[2]
