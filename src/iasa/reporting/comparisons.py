"""Comparison tables over the per-copilot table: pure functions, CIs over seeds.

Input everywhere is a *copilots* table: one row per copilot with the group
columns (pilot, trained_pilot, pad, method, parameter, value), ``seed`` and
the per-copilot means of return (the task's), intervention_rate and each outcome's
share, success, off_pad, crash, timeout (``iasa.evaluation.per_seed``). The pilot
alone has method "none".

The *main* copilots are those flown by the pilot they were trained with, on one
pad (the centre by default); cross-evaluations (random pad) are the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from iasa.evaluation import summarize_settings
from iasa.reporting.results import order_methods, order_pilots
from iasa.schema import CONDITIONED, SETTING_COLUMNS

#: Slack for comparing means of floats with a target (0.1 averaged twice is not 0.1).
_TOLERANCE = 1e-9


def main_copilots(copilots: pd.DataFrame, pad: str = "center") -> pd.DataFrame:
    """Copilots flown by the pilot they were trained with, and the pilot alone, on ``pad``."""
    own_pilot = copilots["pilot"] == copilots["trained_pilot"]
    alone = copilots["method"] == "none"
    return copilots[(copilots["pad"] == pad) & (own_pilot | alone)].reset_index(drop=True)


def pilot_alone_summary(summary: pd.DataFrame) -> pd.DataFrame:
    """The pilot-alone rows of a settings summary, indexed by pilot (first pad wins)."""
    alone = summary[summary["method"] == "none"]
    return alone.drop_duplicates("pilot").set_index("pilot")


_CHOICE_COLUMNS = (
    "pilot",
    "method",
    "reached",
    "parameter",
    "value",
    "seeds",
    "return",
    "return_low",
    "return_high",
    "intervention_rate",
    "intervention_rate_low",
    "intervention_rate_high",
)


def _choose(
    summary: pd.DataFrame,
    eligible: pd.Series,
    sort_by: list[str],
    ascending: list[bool],
) -> pd.DataFrame:
    """Per (pilot, method): the first eligible setting in ``sort_by`` order, or an unreached row."""
    rows = []
    methods = summary[summary["method"] != "none"]
    for pilot in order_pilots(methods["pilot"]):
        for method in order_methods(methods.loc[methods["pilot"] == pilot, "method"]):
            mine = (summary["pilot"] == pilot) & (summary["method"] == method)
            candidates = summary[mine & eligible]
            if candidates.empty:
                rows.append({"pilot": pilot, "method": method, "reached": False})
                continue
            best = candidates.sort_values(
                [*sort_by, "value"], ascending=[*ascending, True], kind="stable"
            ).iloc[0]
            row = {c: best[c] for c in _CHOICE_COLUMNS if c in best.index}
            rows.append({**row, "reached": True})
    return pd.DataFrame(rows, columns=list(_CHOICE_COLUMNS))


def lowest_rate_for_return(
    copilots: pd.DataFrame, target_return: float, pad: str = "center", confidence: float = 0.95
) -> pd.DataFrame:
    """Per pilot and method, the setting with the lowest mean intervention rate among those
    whose mean return (over seeds) is at least ``target_return``.

    Returns one row per (pilot, method) with the chosen setting (parameter, value),
    its mean return and intervention rate with CIs over seeds; ``reached`` is
    False (and the numbers NaN) when no setting reaches the target. Ties on the
    rate go to the higher return, then to the smaller parameter value.
    """
    summary = summarize_settings(main_copilots(copilots, pad), confidence)
    eligible = summary["return"] >= target_return - _TOLERANCE
    table = _choose(summary, eligible, ["intervention_rate", "return"], [True, False])
    return table.assign(target_return=float(target_return))


def best_return_at_rate(
    copilots: pd.DataFrame, target_rate: float, pad: str = "center", confidence: float = 0.95
) -> pd.DataFrame:
    """Per pilot and method, the setting with the highest mean return among those whose
    mean intervention rate (over seeds) is at most ``target_rate``.

    Same columns as :func:`lowest_rate_for_return`. Ties on the return go to the
    lower rate, then to the smaller parameter value.
    """
    summary = summarize_settings(main_copilots(copilots, pad), confidence)
    eligible = summary["intervention_rate"] <= target_rate + _TOLERANCE
    table = _choose(summary, eligible, ["return", "intervention_rate"], [False, True])
    return table.assign(target_rate=float(target_rate))


# -- cross-evaluation ---------------------------------------------------------------------------

#: Reddy, Dragan & Levine 2018, Lunar Lander cross-evaluation on the random pad: mean return,
#: rows = pilot the copilot was trained with, columns = pilot it was tested with.
REDDY_2018_ORDER = ("none", "sensor", "laggy", "noisy")
REDDY_2018_RETURN = pd.DataFrame(
    [[-98, -199, 33, -79], [11, 92, 52, -16], [-114, -72, 75, 33], [-32, -40, 62, 5]],
    index=pd.Index(REDDY_2018_ORDER, name="trained with"),
    columns=pd.Index(REDDY_2018_ORDER, name="tested with"),
    dtype=float,
)
#: Their (success, crash) rates on the diagonal.
REDDY_2018_DIAGONAL = {
    "none": (0.02, 0.03),
    "sensor": (0.46, 0.31),
    "laggy": (0.31, 0.12),
    "noisy": (0.21, 0.21),
}
#: How their labels map onto ours. Row "none" (no copilot) is our pilot-alone baseline
#: (trained_pilot "none"); column "none" (no pilot input) is our ``noop`` pilot, which
#: always sends "do nothing". So their (none, none) cell is our noop pilot flying alone.
REDDY_ROW_TO_OURS = {"none": "none", "sensor": "sensor", "laggy": "laggy", "noisy": "noisy"}
REDDY_COLUMN_TO_OURS = {"none": "noop", "sensor": "sensor", "laggy": "laggy", "noisy": "noisy"}
_CROSS_PILOT_ORDER = ("noop", "sensor", "laggy", "noisy")


def _cross_order(names: object) -> list[str]:
    names = {str(n) for n in names}
    first = [p for p in _CROSS_PILOT_ORDER if p in names]
    return first + [p for p in order_pilots(names) if p not in first]


@dataclass
class CrossMatrix:
    """One copilot setting's cross-evaluation: rows trained_pilot ("none" = pilot alone),
    columns the pilot flown with; mean over seeds of return, success, off_pad and crash."""

    method: str
    parameter: str
    value: float
    returns: pd.DataFrame
    success: pd.DataFrame
    off_pad: pd.DataFrame
    crash: pd.DataFrame
    seeds: pd.DataFrame


def cross_evaluation(copilots: pd.DataFrame, pad: str = "random") -> list[CrossMatrix]:
    """One :class:`CrossMatrix` per copilot setting evaluated on ``pad`` (the pilot alone
    on that pad is the "none" row of each). Empty when there are no copilots on ``pad``."""
    table = copilots[copilots["pad"] == pad]
    alone = table[table["method"] == "none"]
    trained = table[table["method"] != "none"]
    matrices = []
    for (method, parameter, value), group in trained.groupby(list(SETTING_COLUMNS), sort=False):
        rows = pd.concat([alone, group], ignore_index=True)
        means = rows.groupby(["trained_pilot", "pilot"]).agg(
            returns=("return", "mean"),
            success=("success", "mean"),
            off_pad=("off_pad", "mean"),
            crash=("crash", "mean"),
            seeds=("seed", "size"),
        )
        row_order = ["none"] * bool(len(alone)) + _cross_order(group["trained_pilot"])
        column_order = _cross_order(rows["pilot"])

        def pivot(metric: str, means=means, rows=row_order, columns=column_order) -> pd.DataFrame:
            matrix = means[metric].unstack("pilot").reindex(index=rows, columns=columns)
            matrix.index.name, matrix.columns.name = "trained with", "tested with"
            return matrix

        matrices.append(
            CrossMatrix(
                str(method),
                str(parameter),
                float(value),
                pivot("returns"),
                pivot("success"),
                pivot("off_pad"),
                pivot("crash"),
                pivot("seeds"),
            )
        )
    method_rank = {m: i for i, m in enumerate(order_methods([m.method for m in matrices]))}
    return sorted(matrices, key=lambda m: (method_rank[m.method], m.value))


# -- the paper's qualitative findings, measured -------------------------------------------------


def _finding(finding: str, rule: str, measure: str, holds: bool | None) -> dict:
    return {"finding": finding, "rule": rule, "measure": measure, "holds": holds}


def _improves_most_pilots(best: pd.Series, alone: pd.DataFrame, pilots: list[str]) -> dict:
    judged = [p for p in pilots if p in alone.index]
    methods = order_methods(best.index.get_level_values("method"))
    improved = {
        m: sum(best.get((p, m), -np.inf) > alone.at[p, "return"] for p in judged) for m in methods
    }
    return _finding(
        "every method improves most pilots",
        "per method, the best setting's mean return beats the pilot alone for more than half "
        "of the pilots",
        "; ".join(f"{m} {n}/{len(judged)}" for m, n in improved.items()),
        all(2 * n > len(judged) for n in improved.values()) if judged else None,
    )


def _penalty_cheapest(lowest: pd.DataFrame, target_return: float) -> dict:
    winners, verdicts = [], []
    reached = lowest[lowest["reached"]]
    for pilot in order_pilots(reached["pilot"]):
        group = reached[reached["pilot"] == pilot]
        rate = group["intervention_rate"].astype(float)
        cheapest = group.loc[rate <= rate.min() + _TOLERANCE, "method"].tolist()
        winners.append(f"{pilot}: {'/'.join(cheapest)} ({rate.min():.1%})")
        verdicts.append(bool({"penalty", CONDITIONED} & set(cheapest)))
    return _finding(
        f"the penalty method reaches a return of {target_return:g} at the lowest intervention rate",
        f"per pilot, among settings with mean return >= {target_return:g}, penalty (trained "
        "per lambda or conditioned on it) has the lowest intervention rate",
        "; ".join(winners) or f"no method reaches {target_return:g}",
        all(verdicts) if verdicts else None,
    )


def _budget_spread(methods: pd.DataFrame, pilots: list[str]) -> dict:
    budget = methods[methods["method"] == "budget"]
    spans = []
    for pilot in pilots:
        rates = budget.loc[budget["pilot"] == pilot, "intervention_rate"]
        if len(rates):
            spans.append(f"{pilot}: {rates.min():.0%}-{rates.max():.0%}")
    return _finding(
        "the budget method spreads evenly over intervention rates",
        "judge from Figure 2: range of the budget settings' intervention rates",
        "; ".join(spans) or "no budget copilots",
        None,
    )


def _budget_poor_with_laggy(best: pd.Series, pilots: list[str]) -> dict:
    laggy = best.xs("laggy", level="pilot") if "laggy" in pilots else pd.Series(dtype=float)
    laggy = laggy.reindex(order_methods(laggy.index))
    return _finding(
        "the budget method does poorly with the laggy pilot",
        "with the laggy pilot, budget's best mean return is the lowest of the methods",
        "; ".join(f"{m} {v:.1f}" for m, v in laggy.items()) or "no laggy copilots",
        bool(laggy.idxmin() == "budget") if "budget" in laggy.index else None,
    )


def _adaptive_floor(methods: pd.DataFrame, alone: pd.DataFrame, pilots: list[str]) -> dict:
    adaptive = methods[methods["method"] == "adaptive"]
    parts, verdicts = [], []
    for pilot in pilots:
        mine = adaptive[adaptive["pilot"] == pilot].sort_values("value")
        if mine.empty:
            continue
        lowest = mine.iloc[0]
        parts.append(f"{pilot}: target {lowest['value']:g} -> {lowest['intervention_rate']:.1%}")
        kept = pilot not in alone.index or mine["return"].mean() >= alone.at[pilot, "return"]
        verdicts.append(kept and lowest["intervention_rate"] - lowest["value"] > 0.05)
    return _finding(
        "the adaptive method keeps high returns but cannot reach very low intervention rates",
        "for every pilot, its mean return over targets is at least the pilot alone's, and at "
        "the lowest target its rate overshoots the target by more than 5 points",
        "; ".join(parts) or "no adaptive copilots",
        bool(all(verdicts)) if verdicts else None,
    )


def _sensor_both_sides(shares: tuple[float, float] | None) -> dict:
    if shares is None:
        measure, holds = "no sensor-pilot interventions in these results", None
    else:
        left, right = shares
        measure = f"{left:.0%} left of the pad, {right:.0%} right"
        holds = left >= 0.2 and right >= 0.2
    return _finding(
        "with the sensor pilot, interventions concentrate on both sides of the pad",
        "at Figure 3's settings, at least 20% of interventions lie left of x = -0.1 and at "
        "least 20% right of x = 0.1 (pooled over methods)",
        measure,
        holds,
    )


def qualitative_findings(
    copilots: pd.DataFrame,
    target_return: float = 200.0,
    pad: str = "center",
    interventions_left_right: tuple[float, float] | None = None,
) -> pd.DataFrame:
    """The seed's qualitative findings, each with the measure behind it and a verdict.

    Columns: finding, rule (how the verdict is decided), measure, holds (True,
    False, or None when these results cannot tell). ``interventions_left_right``
    is the share of the sensor pilot's interventions left and right of the pad
    (from Figure 3's positions), when known.
    """
    summary = summarize_settings(main_copilots(copilots, pad))
    alone = pilot_alone_summary(summary)
    methods = summary[summary["method"] != "none"]
    pilots = order_pilots(methods["pilot"])
    best = methods.groupby(["pilot", "method"])["return"].max()
    rows = [
        _improves_most_pilots(best, alone, pilots),
        _penalty_cheapest(lowest_rate_for_return(copilots, target_return, pad), target_return),
        _budget_spread(methods, pilots),
        _budget_poor_with_laggy(best, pilots),
        _adaptive_floor(methods, alone, pilots),
        _sensor_both_sides(interventions_left_right),
    ]
    return pd.DataFrame(rows, columns=["finding", "rule", "measure", "holds"])
