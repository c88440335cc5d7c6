"""A small, fixed, synthetic results folder (no training): the tables a sweep writes.

Three pilots (laggy, sensor, noop), all four methods at three settings each, two
seeds, six episodes per copilot, the pilot alone for each pilot, a tolerance
cross-evaluation on the random pad, sensor-pilot positions on the centre pad and
training curves. Every number comes from one seeded generator, so the folder is
the same on every run. The penalty settings deliberately miss Figure 3's
reference value 5 (the nearest, 2, must be used and said). With
``old_layout=True`` the same results are written as iasa wrote them before
``penalised_return`` and ``off_pad`` (``return`` after penalties, ``raw_return``
the task's, off-pad landings counted as crashes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from iasa.evaluation import per_seed
from iasa.io import write_atomic, write_json_atomic

PILOTS = ("laggy", "sensor", "noop")
ALONE_RETURN = {"laggy": 30.0, "sensor": -150.0, "noop": -110.0}
SETTINGS = {
    "tolerance": ("alpha", (0.3, 0.7, 1.0)),
    "budget": ("budget", (0.0, 50.0, 200.0)),
    "penalty": ("penalty", (0.5, 2.0, 20.0)),
    "adaptive": ("target_rate", (0.1, 0.4, 0.7)),
}
SEEDS = (0, 1)
EPISODES = 6
CROSS_TRAINED = ("laggy", "sensor")
CROSS_SETTING = ("tolerance", "alpha", 0.7)


def intended_rate(method: str, value: float) -> float:
    """The intervention rate a synthetic copilot of this setting aims at."""
    if method == "tolerance":
        return 0.9 * (1.0 - value)
    if method == "budget":
        return min(value / 300.0, 0.9)
    if method == "penalty":
        return 0.8 * float(np.exp(-value / 3.0))
    return max(value, 0.25) + 0.05  # adaptive overshoots low targets, as in the paper


def _episodes(rng, config: dict, rate: float, skill: float) -> list[dict]:
    rows = []
    alone = ALONE_RETURN[config["pilot"]]
    for episode in range(EPISODES):
        steps = int(rng.integers(200, 600))
        r = float(np.clip(rate + rng.normal(0, 0.03), 0, 1)) if config["method"] != "none" else 0.0
        interventions = round(r * steps)
        gain = (220.0 - alone) * (1 - np.exp(-5 * interventions / steps)) * skill
        value = float(alone + gain + rng.normal(0, 20))
        outcome = "success" if value > 150 else ("off_pad" if value > 100 else "timeout")
        outcome = "crash" if value < 0 else outcome
        rows.append(
            {
                "episode": episode,
                "episode_seed": 1_000_000 + episode,
                "return": value,
                "penalised_return": value - 0.01 * interventions,
                "steps": steps,
                "interventions": interventions,
                "intervention_rate": interventions / steps,
                "outcome": outcome,
                **config,
            }
        )
    return rows


def _config(pilot, trained, pad, method="none", parameter="none", value=np.nan, seed=-1) -> dict:
    return {
        "pilot": pilot,
        "trained_pilot": trained,
        "pad": pad,
        "method": method,
        "parameter": parameter,
        "value": float(value),
        "seed": seed,
        "train_steps": 0 if method == "none" else 20_000,
        "penalty": float(value) if method == "penalty" else 0.0,
        "model": "none" if method == "none" else f"runs/{trained}-{method}-{value:g}-{seed}",
    }


def build_episodes(rng, cross: bool = True) -> pd.DataFrame:
    rows = []
    pads = ("center", "random") if cross else ("center",)
    for pad in pads:
        for pilot in PILOTS:
            rows += _episodes(rng, _config(pilot, "none", pad), 0.0, 0.0)
    for pilot in PILOTS:
        for method, (parameter, values) in SETTINGS.items():
            for value in values:
                for seed in SEEDS:
                    config = _config(pilot, pilot, "center", method, parameter, value, seed)
                    rows += _episodes(rng, config, intended_rate(method, value), 1.0)
    if cross:
        method, parameter, value = CROSS_SETTING
        for trained in CROSS_TRAINED:
            for pilot in PILOTS:
                skill = 0.8 if pilot == trained else 0.4
                for seed in SEEDS:
                    config = _config(pilot, trained, "random", method, parameter, value, seed)
                    rows += _episodes(rng, config, intended_rate(method, value), skill)
    return pd.DataFrame(rows)


def build_copilots(episodes: pd.DataFrame) -> pd.DataFrame:
    copilots = per_seed(episodes)
    final = np.where(
        copilots["method"] == "penalty",
        copilots["value"],
        np.where(copilots["method"] == "adaptive", 2.0 * (1 - copilots["value"]), 0.0),
    )
    return copilots.assign(saved_penalty=final.astype(float))


def build_positions(rng) -> pd.DataFrame:
    """Sensor pilot, centre pad, seed 0, two episodes per setting: a descent from
    x0 towards the pad, with interventions mostly where |x| > 0.1."""
    rows = []
    for method, (parameter, values) in SETTINGS.items():
        for value in values:
            for episode in range(2):
                length = 120
                x0 = float(rng.choice([-0.6, 0.6]) + rng.normal(0, 0.05))
                x = x0 * np.linspace(1, 0, length) + rng.normal(0, 0.02, length)
                y = np.linspace(1.4, 0.0, length)
                near = np.abs(x) <= 0.1
                intervened = rng.random(length) < np.where(near, 0.05, 0.7)
                pilot_action = np.where(x < -0.1, 2, np.where(x > 0.1, 0, 1))
                copilot_action = np.where(intervened, 4, pilot_action)
                rows.append(
                    pd.DataFrame(
                        {
                            "episode": episode,
                            "step": np.arange(length),
                            "x": x,
                            "y": y,
                            "pilot_action": pilot_action,
                            "copilot_action": copilot_action,
                            "executed_action": copilot_action,
                            "intervened": intervened,
                            "raw_reward": rng.normal(0, 1, length),
                            "pilot": "sensor",
                            "trained_pilot": "sensor",
                            "pad": "center",
                            "method": method,
                            "parameter": parameter,
                            "value": float(value),
                            "seed": 0,
                        }
                    )
                )
    return pd.concat(rows, ignore_index=True)


def build_training(rng) -> pd.DataFrame:
    rows = []
    for pilot in PILOTS:
        for method, (parameter, values) in SETTINGS.items():
            for value in values:
                rate = intended_rate(method, value)
                for seed in SEEDS:
                    step, penalty = 0, 1.0
                    for episode in range(30):
                        length = int(rng.integers(100, 900))
                        step += length
                        progress = episode / 29
                        if method == "adaptive":
                            penalty = max(0.0, penalty - 0.5 * (value - rate * progress))
                        ep_rate = float(np.clip(1 - progress * (1 - rate), 0, 1))
                        episode_return = float(-200 + 380 * progress + rng.normal(0, 30))
                        rows.append(
                            {
                                "step": step,
                                "episode": episode,
                                "return": episode_return,
                                "penalised_return": episode_return,
                                "steps": length,
                                "interventions": round(ep_rate * length),
                                "intervention_rate": ep_rate,
                                "outcome": "success" if episode_return > 150 else "crash",
                                "penalty": value if method == "penalty" else penalty,
                                "pilot": pilot,
                                "pad": "center",
                                "method": method,
                                "parameter": parameter,
                                "value": float(value),
                                "seed": seed,
                            }
                        )
    return pd.DataFrame(rows)


SWEEP = {
    "preset": "fixture",
    "config": {
        "pilots": list(PILOTS),
        "methods": {m: list(v) for m, (_, v) in SETTINGS.items()},
        "seeds": list(SEEDS),
        "episodes": EPISODES,
        "steps": 20_000,
    },
    "timings": {"wall_seconds": 3723.5, "train_seconds": 3600.0, "evaluate_seconds": 123.5},
    "package_version": "0.1.0",
}


def write_table(path: Path, table: pd.DataFrame) -> None:
    write_atomic(path, lambda tmp: table.to_parquet(tmp, index=False))


def old_episode_layout(table: pd.DataFrame) -> pd.DataFrame:
    """Per-episode rows (evaluations, training) as written before ``penalised_return``."""
    old = table.rename(columns={"return": "raw_return", "penalised_return": "return"})
    return old.assign(outcome=old["outcome"].replace("off_pad", "crash"))


def old_copilot_layout(table: pd.DataFrame) -> pd.DataFrame:
    """Per-copilot rows as written before ``off_pad`` (the returns were named as now)."""
    return table.assign(crash=table["crash"] + table["off_pad"]).drop(columns="off_pad")


def write_results_folder(
    folder: str | Path,
    positions: bool = True,
    training: bool = True,
    cross: bool = True,
    old_layout: bool = False,
) -> Path:
    """Write the fixed synthetic results into ``folder`` (optional tables can be left out)."""
    folder = Path(folder)
    rng = np.random.default_rng(2021)
    episodes = build_episodes(rng, cross)
    copilots = build_copilots(episodes)
    position_rows = build_positions(rng)
    training_rows = build_training(rng)
    if old_layout:
        episodes, copilots = old_episode_layout(episodes), old_copilot_layout(copilots)
        training_rows = old_episode_layout(training_rows)
    write_table(folder / "episodes.parquet", episodes)
    write_table(folder / "copilots.parquet", copilots)
    if positions:
        write_table(folder / "positions.parquet", position_rows)
    if training:
        write_table(folder / "training.parquet", training_rows)
    write_json_atomic(folder / "sweep.json", SWEEP)
    return folder
