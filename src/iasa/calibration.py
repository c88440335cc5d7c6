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

A pieced copilot (:func:`iasa.models.save_pieced`) is calibrated piece by piece: each
piece to the target over its own range, then each flown at its lambda on the same
held-out episodes; of the pieces whose held-out rate is within ``PIECE_TOLERANCE`` of the
target, the one with the highest return flies it, else the one whose rate is nearest
(``by_piece=False``: over the whole range as one copilot, the piece holding each lambda).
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
#: A piece whose held-out rate at its calibrated lambda is this near the target hits it.
PIECE_TOLERANCE = 0.02


def check_conditioned(model: Model, what: str) -> tuple[float, float]:
    """The model's penalty range; a plain model is refused, naming ``what`` was asked."""
    if not model.conditioned:
        raise ConfigError(
            f"{what}: model {model.path} is not conditioned on the penalty (it was trained "
            f"with {model.run.intervention.label}); train one with --penalty-range LOW,HIGH"
        )
    low, high = model.run.intervention.penalty_range
    return float(low), float(high)


def at_penalty(
    model: Model, penalty: float, target_rate: float | None = None, piece: int | None = None
) -> Model:
    """A copy of a conditioned model that flies at ``penalty`` (inside its training range);
    ``target_rate``: the rate it was calibrated for (tables then say so). A pieced copilot
    flies as its piece ``piece``, by default the one :meth:`~iasa.models.Model.piece_at`
    gives (``meta["piece"]`` says which), named as the whole."""
    low, high = check_conditioned(model, "--penalty")
    if isinstance(penalty, bool) or not isinstance(penalty, (int, float, np.number)):
        raise ConfigError(f"penalty: {penalty!r} is not allowed; it must be a number")
    if piece is not None:  # the piece's own range
        low, high = model.pieces[piece].run.intervention.penalty_range
    if not (math.isfinite(penalty) and low <= penalty <= high):
        raise ConfigError(
            f"penalty: {penalty!r} is not allowed; model {model.path} was trained for "
            f"lambda in [{low:g}, {high:g}]" + ("" if piece is None else f" by piece {piece}")
        )
    deployed, marks = copy.copy(model), {}
    if model.pieces:  # the piece that flies it, under the pieced copilot's name
        if piece is None:
            piece = model.piece_at(float(penalty))[0]
        marks["piece"] = piece
        deployed = Model(model.path, model.pieces[piece].meta, model.pieces[piece].state)
    deployed.meta = {**deployed.meta, "penalty": float(penalty), "deployed": True, **marks}
    if target_rate is not None:
        deployed.meta["calibrated_target_rate"] = float(target_rate)
    return deployed


@dataclass
class Calibration:
    """The lambda found for a target rate, and every lambda tried (``tried``: one row each;
    a pieced copilot's also say which piece, and its last rows are each piece flown at its
    own calibrated lambda, ``round`` -1)."""

    target_rate: float
    penalty: float
    rate: float  # interpolated at ``penalty`` (the target unless out of reach); pieced: flown
    tried: pd.DataFrame  # round, penalty, intervention_rate, return (+ piece)
    piece: int | None = None  # a pieced copilot's piece that flies it (its held-out rate)


Measured = dict[tuple[Any, ...], np.ndarray]  # (model path, *lambdas) -> rates; returns


def _flown(
    models: list[Model], episodes: int, seed: int, pilot: str | None, **kw: Any
) -> np.ndarray:
    """Held-out mean intervention rate (row 0) and return (row 1) of each deployed model
    (each at its own lambda; no two alike in path and lambda)."""
    table = evaluate_models(models, episodes, seed, pilot, **kw).episodes
    means = table.groupby(["model", "penalty"], sort=False)[["intervention_rate", "return"]]
    by_copy = means.mean()
    return np.array([by_copy.loc[(str(m.path), m.penalty)].to_numpy() for m in models]).T


def calibrate(
    model: Model,
    target_rate: float,
    episodes: int = CALIBRATION_EPISODES,
    seed: int = CALIBRATION_SEED,
    pilot: str | None = None,
    pilot_params: dict[str, Any] | None = None,
    grid: int = GRID,
    rounds: int = ROUNDS,
    measured: Measured | None = None,
    by_piece: bool = True,
) -> Calibration:
    """The lambda at which ``model``'s greedy intervention rate is ``target_rate``.

    Each round flies a log-spaced grid; where the measured rate first falls to the
    target (from above, as lambda grows) the next round refines that bracket, and
    the last one is interpolated in ``log lambda``. A target no lambda of the grid
    reaches (every rate above it, or every rate below it) gets the lambda whose
    rate is nearest (the smallest such lambda): the range's end for a rate that
    falls with lambda, the lowest point of a curve that rises again at the top of
    the range (seen at 500k steps). A nearest lambda inside the range is refined
    like a bracket, between its two neighbours. ``measured``: rates and returns of
    grids already flown with these settings, by model and grid, and where the grids
    flown here are added (:func:`calibrate_all`). A pieced copilot: piece by piece
    (the module's docstring), or with ``by_piece=False`` over its whole range.
    """
    check_range("target_rate", target_rate, 0.0, 1.0)
    check_conditioned(model, "--target-rate")
    flights = {"seed": seed, "pilot": pilot, "pilot_params": pilot_params}
    settings = {**flights, "grid": grid, "rounds": rounds, "measured": measured}
    if not (model.pieces and by_piece):
        return _calibrate_range(model, target_rate, episodes, **settings)
    found = [_calibrate_range(p, target_rate, episodes, **settings) for p in model.pieces]
    flown = [at_penalty(p, f.penalty) for p, f in zip(model.pieces, found, strict=True)]
    rates, returns = _flown(flown, episodes, **flights)
    hits = np.flatnonzero(np.abs(rates - target_rate) <= PIECE_TOLERANCE + 1e-12)
    best = (
        int(hits[np.argmax(returns[hits])])
        if len(hits)
        else int(np.argmin(np.abs(rates - target_rate)))
    )
    tried = [f.tried.assign(piece=k) for k, f in enumerate(found)]
    checks = pd.DataFrame(
        {
            "round": -1,
            "penalty": [f.penalty for f in found],
            "intervention_rate": rates,
            "return": returns,
            "piece": range(len(found)),
        }
    )
    table = pd.concat([*tried, checks], ignore_index=True)
    chosen = found[best]
    return Calibration(chosen.target_rate, chosen.penalty, float(rates[best]), table, best)


def _calibrate_range(
    model: Model,
    target_rate: float,
    episodes: int,
    seed: int,
    pilot: str | None,
    pilot_params: dict[str, Any] | None,
    grid: int,
    rounds: int,
    measured: Measured | None,
) -> Calibration:
    """:func:`calibrate` over the model's whole range (a pieced copilot's as one)."""
    low, high = model.run.intervention.penalty_range
    lo, hi = math.log(low), math.log(high)
    tried: list[dict[str, float]] = []
    for round_ in range(rounds):
        logs = np.linspace(lo, hi, grid)
        penalties = np.clip(np.exp(logs), low, high)  # exp(log(x)) may round past x
        if round_ == 0:  # the range's ends exactly, as given
            penalties[0], penalties[-1] = low, high
        key = (str(model.path), *penalties.tolist())
        if measured is None or key not in measured:
            copies = [at_penalty(model, float(p)) for p in penalties]
            flown = _flown(copies, episodes, seed, pilot, pilot_params=pilot_params)
            if measured is not None:
                measured[key] = flown
        flown = flown if measured is None else measured[key]
        rates = flown[0]
        tried += [
            {
                "round": round_,
                "penalty": float(p),
                "intervention_rate": float(r),
                "return": float(g),
            }
            for p, r, g in zip(penalties, rates, flown[1], strict=True)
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
    measured: Measured = {}
    return [calibrate(model, t, episodes, measured=measured, **kwargs) for t in target_rates]


def calibrated(
    model: Model, target_rates: list[float], episodes: int = CALIBRATION_EPISODES, **kwargs: Any
) -> list[tuple[Calibration, Model]]:
    """The model calibrated to each target rate (:func:`calibrate_all`), each calibration
    with the model to fly at its lambda (:func:`at_penalty`, recording the target; a
    pieced copilot as the piece calibration chose)."""
    found = calibrate_all(model, target_rates, episodes, **kwargs)
    return [(f, deploy_calibrated(model, f)) for f in found]


def deploy_calibrated(model: Model, found: Calibration) -> Model:
    """``model`` flown as ``found`` says: at its lambda (by its piece), for its target."""
    return at_penalty(model, found.penalty, found.target_rate, found.piece)
