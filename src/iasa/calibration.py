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
from iasa.seeding import CALIBRATION_EPISODES, CALIBRATION_SEED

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
    ``target_rate``: the rate it was calibrated for (tables then say so). A pieced copilot
    flies as its piece whose range holds ``penalty`` (``meta["piece"]`` says which), named
    as the whole."""
    low, high = check_conditioned(model, "--penalty")
    if isinstance(penalty, bool) or not isinstance(penalty, (int, float, np.number)):
        raise ConfigError(f"penalty: {penalty!r} is not allowed; it must be a number")
    if not (math.isfinite(penalty) and low <= penalty <= high):
        raise ConfigError(
            f"penalty: {penalty!r} is not allowed; model {model.path} was trained for "
            f"lambda in [{low:g}, {high:g}]"
        )
    deployed, marks = copy.copy(model), {}
    if model.pieces:  # the piece whose range holds it, under the pieced copilot's name
        marks["piece"], piece = model.piece_at(float(penalty))
        deployed = Model(model.path, piece.meta, piece.state)
    deployed.meta = {**deployed.meta, "penalty": float(penalty), "deployed": True, **marks}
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
    episodes: int = CALIBRATION_EPISODES,
    seed: int = CALIBRATION_SEED,
    pilot: str | None = None,
    pilot_params: dict[str, Any] | None = None,
    grid: int = GRID,
    rounds: int = ROUNDS,
    measured: dict[tuple[float, ...], np.ndarray] | None = None,
) -> Calibration:
    """The lambda at which ``model``'s greedy intervention rate is ``target_rate``.

    Each round flies a log-spaced grid; where the measured rate first falls to the
    target (from above, as lambda grows) the next round refines that bracket, and
    the last one is interpolated in ``log lambda``. A target no lambda of the grid
    reaches (every rate above it, or every rate below it) gets the lambda whose
    rate is nearest (the smallest such lambda): the range's end for a rate that
    falls with lambda, the lowest point of a curve that rises again at the top of
    the range (seen at 500k steps). A nearest lambda inside the range is refined
    like a bracket, between its two neighbours. ``measured``: rates of grids already
    flown with these settings, by grid, and where the grids flown here are added
    (:func:`calibrate_all`).
    """
    check_range("target_rate", target_rate, 0.0, 1.0)
    low, high = check_conditioned(model, "--target-rate")
    lo, hi = math.log(low), math.log(high)
    tried: list[dict[str, float]] = []
    for round_ in range(rounds):
        logs = np.linspace(lo, hi, grid)
        penalties = np.clip(np.exp(logs), low, high)  # exp(log(x)) may round past x
        if round_ == 0:  # the range's ends exactly, as given
            penalties[0], penalties[-1] = low, high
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
        crossed = np.flatnonzero(rates <= target_rate)
        if len(crossed) and crossed[0] > 0:  # rates[i - 1] > target >= rates[i]
            i = int(crossed[0])
            lo, hi, r0, r1 = logs[i - 1], logs[i], rates[i - 1], rates[i]
            continue
        # out of this grid's reach: the nearest rate (the first lambda of the ties)
        i = int(np.argmin(np.abs(rates - target_rate)))
        if round_ == rounds - 1 or i in (0, grid - 1):
            return _found(target_rate, penalties[i], rates[i], low, high, tried)
        lo, hi = logs[i - 1], logs[i + 1]  # the next round brackets or returns
    share = min(1.0, max(0.0, (r0 - target_rate) / (r0 - r1)))  # r0 > target >= r1
    rate = r0 + share * (r1 - r0)
    return _found(target_rate, math.exp(lo + share * (hi - lo)), rate, low, high, tried)


def _found(
    target: float, penalty: float, rate: float, low: float, high: float, tried: list[dict]
) -> Calibration:
    penalty = float(min(high, max(low, penalty)))
    return Calibration(float(target), penalty, float(rate), pd.DataFrame(tried))


def calibrate_all(
    model: Model, target_rates: list[float], episodes: int = CALIBRATION_EPISODES, **kwargs: Any
) -> list[Calibration]:
    """:func:`calibrate` for each target, each grid flown once: every target's first
    round is the same grid over the whole range, and targets in one bracket share the
    second (five targets: at most 6 grids flown instead of 10). The same result as
    calibrating each target alone."""
    measured: dict[tuple[float, ...], np.ndarray] = {}
    return [calibrate(model, t, episodes, measured=measured, **kwargs) for t in target_rates]


def calibrated(
    model: Model, target_rates: list[float], episodes: int = CALIBRATION_EPISODES
) -> list[tuple[Calibration, Model]]:
    """The model calibrated to each target rate (:func:`calibrate_all`), each calibration
    with the model to fly at its lambda (:func:`at_penalty`, recording the target)."""
    found = calibrate_all(model, target_rates, episodes)
    return [(f, at_penalty(model, f.penalty, f.target_rate)) for f in found]
