"""Greedy evaluation of saved copilots (many at once) and of pilots alone.

One row per episode (:data:`~iasa.schema.EPISODE_COLUMNS`: return, the task's;
penalised return; steps, interventions, intervention rate, outcome) plus the
run's config columns. Episode ``k`` is seeded
``EVAL_SEED + k`` for every model, so all copilots face the same episodes.
Lambda is frozen at the value saved with the model. A continuous (SAC) copilot
flies the continuous lander (:class:`~iasa.continuous_env.ContinuousCopilotBatch`)
with its deterministic action; the table is the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from iasa.continuous_env import ContinuousCopilotBatch
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError, check_choice
from iasa.interventions import InterventionConfig
from iasa.learning.config import ACTION_KINDS
from iasa.learning.continuous_policy import copilot_policy
from iasa.models import Model, observation_layout
from iasa.pilots import canonical_pilot
from iasa.rollout import gate_closed, outcome_shares, pilot_alone, run_episodes
from iasa.schema import CONDITIONED, GROUP_COLUMNS, PENALISED_RETURN, SUMMARY_METRICS
from iasa.seeding import EVAL_SEED
from iasa.stats import bootstrap_ci, interquartile_mean

#: Metrics whose interquartile mean over seeds is summarised beside the mean.
IQM_METRICS = ("return", "intervention_rate")


@dataclass
class Evaluation:
    """Per-episode rows (and per-step rows when recorded)."""

    episodes: pd.DataFrame
    steps: pd.DataFrame | None = None


def _config_columns(model: Model | None, pilot: str, pad: str) -> dict[str, Any]:
    if model is None:
        return {
            "pilot": pilot,
            "trained_pilot": "none",
            "pad": pad,
            "method": "none",
            "parameter": "none",
            "value": np.nan,
            "seed": -1,
            "train_steps": 0,
            "penalty": 0.0,
            "model": "none",
        }
    run = model.run
    method, parameter, value = run.method, run.intervention.parameter_name, None
    if model.conditioned:  # one row label per deployment: at a lambda, or calibrated to a rate
        target = model.meta.get("calibrated_target_rate")
        method = CONDITIONED
        parameter, value = ("penalty", model.penalty) if target is None else ("target_rate", target)
    return {
        "pilot": pilot,
        "trained_pilot": run.pilot,
        "pad": run.pad,
        "method": method,
        "parameter": parameter,
        "value": run.intervention.parameter if value is None else value,
        "seed": run.seed,
        "train_steps": run.steps,
        "penalty": model.penalty,
        "model": str(model.path),
    }


def _concat(parts: list[pd.DataFrame | None]) -> pd.DataFrame | None:
    parts = [p for p in parts if p is not None]
    return pd.concat(parts, ignore_index=True) if parts else None


def evaluate_models(
    models: list[Model],
    episodes: int = 100,
    seed: int = EVAL_SEED,
    pilot: str | None = None,
    pilot_params: dict[str, Any] | None = None,
    envs_per_model: int = 4,
    record_steps: bool = False,
) -> Evaluation:
    """Evaluate copilots with their own pilot, or all with ``pilot`` (cross-evaluation).

    A conditioned copilot must have been given its lambda
    (:func:`iasa.calibration.at_penalty` or :func:`~iasa.calibration.calibrate`).
    ``pilot`` may carry parameters (``"noisy:p=0.25"``); tables name it so.
    """
    if pilot is not None:
        pilot, pilot_params = canonical_pilot(pilot, pilot_params), None
    groups: dict[tuple, list[Model]] = {}
    for model in models:
        run = model.run
        if run.intervention is None:
            raise ConfigError(f"model {model.path}: a pilot, not a copilot; evaluate copilots")
        if model.conditioned and "deployed" not in model.meta:
            raise ConfigError(
                f"model {model.path}: conditioned on the penalty; say where to fly it "
                "with --penalty LAMBDA or --target-rate RATE"
            )
        flown_by = pilot or run.pilot
        params = pilot_params if pilot is not None else dict(run.pilot_params)
        layout = observation_layout(run.pad, run.method, run.conditioned, run.actions)
        model.check_fits(layout, run.actions)
        key = (
            flown_by,
            tuple(sorted((params or {}).items())),
            run.pad,
            run.method,
            tuple(model.meta["network"]["sizes"]),
            run.actions,
        )
        groups.setdefault(key, []).append(model)
    k = max(1, min(envs_per_model, episodes))
    tables, step_tables = [], []
    for (flown_by, params, pad, _, _, actions), members in groups.items():
        batch = evaluation_batch(members, flown_by, dict(params), pad, actions, k)
        result = run_episodes(
            batch,
            copilot_policy(members, batch, k),
            episodes,
            seed,
            record_steps,
            groups=len(members),
        )
        columns = pd.DataFrame([_config_columns(m, flown_by, pad) for m in members])
        tables.append(result.episodes.merge(columns, left_on="member", right_index=True))
        if result.steps is not None:
            step_tables.append(result.steps.merge(columns, left_on="member", right_index=True))
    steps = _concat(step_tables)
    steps = None if steps is None else steps.drop(columns="member")
    return Evaluation(_concat(tables).drop(columns="member"), steps)


def evaluation_batch(
    members: list[Model],
    pilot: str,
    pilot_params: dict[str, Any],
    pad: str,
    actions: str,
    envs_per_model: int,
) -> CopilotBatch:
    """The landers :func:`evaluate_models` flies copilots of one method and network on:
    ``envs_per_model`` consecutive ones per model, each model's lambda frozen."""
    configs = [m.run.intervention for m in members for _ in range(envs_per_model)]
    batch_class = ContinuousCopilotBatch if actions == "continuous" else CopilotBatch
    batch = batch_class(
        len(configs),
        pilot,
        configs,
        pad=pad,
        pilot_params=pilot_params or None,
        adapt_penalty=False,
    )
    batch.rule.set_penalty(np.repeat([m.penalty for m in members], envs_per_model))
    return batch


def evaluate_pilot_alone(
    pilot: str,
    pad: str = "center",
    episodes: int = 100,
    seed: int = EVAL_SEED,
    pilot_params: dict[str, Any] | None = None,
    envs: int = 8,
    record_steps: bool = False,
    actions: str = "discrete",
) -> Evaluation:
    """The ``none`` copilot: the pilot flies alone, through the same episode code, on the
    lander of ``actions`` (``discrete`` or ``continuous``)."""
    check_choice("actions", actions, ACTION_KINDS)
    pilot = canonical_pilot(pilot, pilot_params)  # tables name the pilot with its parameters
    continuous = actions == "continuous"
    batch = (ContinuousCopilotBatch if continuous else CopilotBatch)(
        max(1, min(envs, episodes)),
        pilot,
        InterventionConfig.pilot_alone(),
        pad=pad,
        adapt_penalty=False,
    )
    agree = gate_closed if continuous else pilot_alone
    result = run_episodes(batch, agree, episodes, seed, record_steps)
    columns = _config_columns(None, pilot, pad)
    episodes_table = result.episodes.drop(columns="member").assign(**columns)
    steps = None if result.steps is None else result.steps.drop(columns="member").assign(**columns)
    return Evaluation(episodes_table, steps)


def per_seed(episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per copilot (group columns + seed): the means over its episodes of
    :data:`~iasa.schema.SUMMARY_METRICS` (return, the task's; intervention rate; the
    share of each outcome) and, when the episodes have it, ``penalised_return``.
    """
    table = episodes.assign(**outcome_shares(episodes["outcome"]))
    keys = [*GROUP_COLUMNS, "seed"]
    metrics = [m for m in (*SUMMARY_METRICS, PENALISED_RETURN) if m in table.columns]
    return table.groupby(keys, dropna=False)[metrics].mean().reset_index()


def summarize_settings(copilots: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """One row per setting (group columns): ``seeds``, and per metric its mean over seeds
    with a percentile-bootstrap CI over seeds (``{metric}_low``, ``{metric}_high``); for
    :data:`IQM_METRICS` also the interquartile mean over seeds with its own CI
    (``{metric}_iqm``, ``{metric}_iqm_low``, ``{metric}_iqm_high``), as rliable reports
    them (:mod:`iasa.stats`). CIs are seeded: the same table gives the same numbers.

    ``saved_penalty`` (the lambda saved with the model), when present, is averaged too.
    """
    metrics = [m for m in SUMMARY_METRICS if m in copilots.columns]
    rows = []
    for key, group in copilots.groupby(list(GROUP_COLUMNS), dropna=False, sort=True):
        row = dict(zip(GROUP_COLUMNS, key, strict=True))
        row["seeds"] = len(group)
        for metric in metrics:
            values = group[metric].to_numpy(dtype=float)
            row[metric] = float(values.mean())
            row[f"{metric}_low"], row[f"{metric}_high"] = bootstrap_ci(values, confidence)
            if metric in IQM_METRICS:
                iqm = f"{metric}_iqm"
                row[iqm] = float(interquartile_mean(values))
                row[f"{iqm}_low"], row[f"{iqm}_high"] = bootstrap_ci(
                    values, confidence, statistic=interquartile_mean
                )
        if "saved_penalty" in group:
            row["saved_penalty"] = float(group["saved_penalty"].astype(float).mean())
        rows.append(row)
    columns = [*GROUP_COLUMNS, "seeds"]
    for metric in metrics:
        columns += [metric, f"{metric}_low", f"{metric}_high"]
        if metric in IQM_METRICS:
            columns += [f"{metric}_iqm", f"{metric}_iqm_low", f"{metric}_iqm_high"]
    if "saved_penalty" in copilots.columns:
        columns.append("saved_penalty")
    return pd.DataFrame(rows, columns=columns)


def summarize_over_seeds(episodes: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Per setting: mean (and IQM) over seeds of each metric, with bootstrap CIs over seeds."""
    return summarize_settings(per_seed(episodes), confidence)
