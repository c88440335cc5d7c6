"""Deploying a penalty-conditioned copilot at a lambda, or at the lambda that gives a rate.

A conditioned copilot observes lambda, so one model flies at any penalty in
its training range (:func:`at_penalty`). :func:`calibrate` finds the lambda at
which its greedy intervention rate is a target: it evaluates a log-spaced grid
of lambdas at once (one batched population of copies of the model) on
held-out episodes seeded ``CALIBRATION_SEED + k``, disjoint from the
evaluation episodes, keeps the bracket where the rate crosses the target,
refines the grid inside it, and interpolates in ``log lambda``. A conditioned SAC
copilot is calibrated alike on the continuous lander (each model flies its own kind
of lander: :func:`~iasa.evaluation.evaluate_models`).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from iasa.errors import ConfigError, check_range
from iasa.evaluation import evaluate_models
from iasa.models import Model
from iasa.seeding import CALIBRATION_SEED

GRID = 9  # lambdas per round
ROUNDS = 2


def check_conditioned(model: Model, what: str) -> tuple[float, float]:
    """The model's penalty range; a plain model is refused, naming ``what`` was asked."""
    if not model.conditioned:
        raise ConfigError(
            f"{what}: model {model.path} is not conditioned on the penalty (it was trained "
            f"with {model.run.intervention.label}); train one with --penalty-range LOW,HIGH"
        )
    low, high = model.run.intervention.penalty_range
    return float(low), float(high)


def at_penalty(model: Model, penalty: float, target_rate: float | None = None) -> Model:
    """A copy of a conditioned model that flies at ``penalty`` (inside its training range);
    ``target_rate``: the rate it was calibrated for (tables then say so)."""
    low, high = check_conditioned(model, "--penalty")
    if isinstance(penalty, bool) or not isinstance(penalty, (int, float, np.number)):
        raise ConfigError(f"penalty: {penalty!r} is not allowed; it must be a number")
    if not (math.isfinite(penalty) and low <= penalty <= high):
        raise ConfigError(
            f"penalty: {penalty!r} is not allowed; model {model.path} was trained for "
            f"lambda in [{low:g}, {high:g}]"
        )
    deployed = copy.copy(model)
    deployed.meta = {**model.meta, "penalty": float(penalty), "deployed": True}
    if target_rate is not None:
        deployed.meta["calibrated_target_rate"] = float(target_rate)
    return deployed


@dataclass
class Calibration:
    """The lambda found for a target rate, and every lambda tried (``tried``: one row each)."""

    target_rate: float
    penalty: float
    rate: float  # the interpolated rate at ``penalty`` (the target unless out of reach)
    tried: pd.DataFrame  # round, penalty, intervention_rate, return


def _rates(
    model: Model, penalties: np.ndarray, episodes: int, seed: int, pilot: str | None, **kw: Any
) -> np.ndarray:
    copies = [at_penalty(model, float(p)) for p in penalties]
    table = evaluate_models(copies, episodes, seed, pilot, **kw).episodes
    by_penalty = table.groupby("penalty", sort=False)["intervention_rate"].mean()
    return np.array([by_penalty[float(p)] for p in penalties])


def calibrate(
    model: Model,
    target_rate: float,
    episodes: int = 30,
    seed: int = CALIBRATION_SEED,
    pilot: str | None = None,
    pilot_params: dict[str, Any] | None = None,
    grid: int = GRID,
    rounds: int = ROUNDS,
    measured: dict[tuple[float, ...], np.ndarray] | None = None,
) -> Calibration:
    """The lambda at which ``model``'s greedy intervention rate is ``target_rate``.

    The rate is taken to fall as lambda grows (a running minimum makes the
    measured grid so). A target above the rate at the range's low end gets
    the low end, one below the rate at its high end the high end.
    ``measured``: rates of grids already flown with these settings, by grid, and
    where the grids flown here are added (:func:`calibrate_all`).
    """
    check_range("target_rate", target_rate, 0.0, 1.0)
    low, high = check_conditioned(model, "--target-rate")
    lo, hi = math.log(low), math.log(high)
    tried = []
    for round_ in range(rounds):
        logs = np.linspace(lo, hi, grid)
        penalties = np.clip(np.exp(logs), low, high)  # exp(log(x)) may round past x
        key = tuple(penalties.tolist())
        if measured is None or key not in measured:
            rates = _rates(model, penalties, episodes, seed, pilot, pilot_params=pilot_params)
            if measured is not None:
                measured[key] = rates
        rates = rates if measured is None else measured[key]
        tried += [
            {"round": round_, "penalty": float(p), "intervention_rate": float(r)}
            for p, r in zip(penalties, rates, strict=True)
        ]
        falling = np.minimum.accumulate(rates)
        if round_ == 0 and target_rate >= falling[0]:  # out of reach: the low end
            return Calibration(float(target_rate), low, float(falling[0]), pd.DataFrame(tried))
        if round_ == 0 and target_rate <= falling[-1]:  # the high end
            return Calibration(float(target_rate), high, float(falling[-1]), pd.DataFrame(tried))
        if not falling[0] > target_rate >= falling[-1]:  # re-measured ends disagree: stop
            break
        i = int(np.flatnonzero(falling <= target_rate)[0])  # falling[i - 1] > target >= falling[i]
        lo, hi, r0, r1 = logs[i - 1], logs[i], falling[i - 1], falling[i]
    share = min(1.0, max(0.0, (r0 - target_rate) / (r0 - r1)))  # r0 > target >= r1
    rate = r0 + share * (r1 - r0)
    penalty = float(min(high, max(low, math.exp(lo + share * (hi - lo)))))
    return Calibration(float(target_rate), penalty, float(rate), pd.DataFrame(tried))


def calibrate_all(
    model: Model, target_rates: list[float], episodes: int = 30, **kwargs: Any
) -> list[Calibration]:
    """:func:`calibrate` for each target, each grid flown once: every target's first
    round is the same grid over the whole range, and targets in one bracket share the
    second (five targets: at most 6 grids flown instead of 10). The same result as
    calibrating each target alone."""
    measured: dict[tuple[float, ...], np.ndarray] = {}
    return [calibrate(model, t, episodes, measured=measured, **kwargs) for t in target_rates]
