"""A conditioned copilot flown at fixed lambdas and calibrated to targets, beside others.

For each pilot of ``--sweep`` (a sweep's ``copilots.parquet`` holding conditioned
copilots) it prints, mean over seeds [95% bootstrap CI]: at each ``--lambdas``,
the achieved rate and return (per seed) of its conditioned copilots, of the
conditioned copilots of ``--other`` and of the fixed-penalty copilots of
``--fixed`` trained at that lambda; then, per target rate, the calibrated
copilots' rate and return beside ``--other``'s and the fixed-penalty curve's
return at the achieved rate (docs/adaptive.md, section 12):

    python benchmarks/conditioned_at_lambda.py \
        --sweep docs/results/assistance-dial/conditioned-decompose-1m-copilots.parquet
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd
from assistance_figure import interpolate_return

from iasa.stats import bootstrap_ci

TABLES = "docs/results/assistance-dial"


def own(path: str) -> pd.DataFrame:
    """The copilots of a ``copilots.parquet`` flown with the pilot they were trained with."""
    table = pd.read_parquet(path)
    return table[(table["pilot"] == table["trained_pilot"]) & (table["method"] != "none")]


def cell(rows: pd.DataFrame, per_seed: bool = False) -> str:
    """``rate, return [CI]`` (and each seed's return) of per-seed rows; ``-`` for none."""
    if not len(rows):
        return "-"
    returns = rows.sort_values("seed")["return"].to_numpy(dtype=float)
    low, high = bootstrap_ci(returns)
    text = f"{rows['intervention_rate'].mean():.3f}, {returns.mean():.1f} [{low:.0f}, {high:.0f}]"
    if per_seed:
        text += " (" + " / ".join(f"{value:.0f}" for value in returns) + ")"
    return text


def select(table: pd.DataFrame, pilot: str, parameter: str, value: float) -> pd.DataFrame:
    mine = (table["pilot"] == pilot) & (table["parameter"] == parameter)
    return table[mine & np.isclose(table["value"], value)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sweep", required=True, help="copilots.parquet of conditioned copilots")
    parser.add_argument("--other", default=f"{TABLES}/conditioned-decompose-500k-copilots.parquet")
    parser.add_argument("--fixed", default=f"{TABLES}/penalty-500k-copilots.parquet")
    parser.add_argument("--lambdas", default="0.05,0.5")
    args = parser.parse_args()
    new, other, fixed = own(args.sweep), own(args.other), own(args.fixed)
    curve = fixed.groupby(["pilot", "value"])[["intervention_rate", "return"]].mean()
    curve = curve.reset_index()
    pilots = sorted(new["pilot"].unique())
    print("| pilot | lambda | this sweep (per seed) | other | fixed penalty |")
    print("|---|---|---|---|---|")
    for pilot in pilots:
        for lam in (float(v) for v in args.lambdas.split(",")):
            trained = fixed[(fixed["pilot"] == pilot) & np.isclose(fixed["value"], lam)]
            print(
                f"| {pilot} | {lam:g} | {cell(select(new, pilot, 'penalty', lam), True)} | "
                f"{cell(select(other, pilot, 'penalty', lam))} | {cell(trained)} |"
            )
    print()
    print("| pilot | target | this sweep | other | fixed-penalty curve at this rate |")
    print("|---|---|---|---|---|")
    targets = sorted(new.loc[new["parameter"] == "target_rate", "value"].unique())
    for pilot in pilots:
        for target in targets:
            rows = select(new, pilot, "target_rate", target)
            rate = rows["intervention_rate"].mean()
            at = interpolate_return(curve[curve["pilot"] == pilot], rate)
            print(
                f"| {pilot} | {target:g} | {cell(rows)} | "
                f"{cell(select(other, pilot, 'target_rate', target))} | {at:.1f} |"
            )


if __name__ == "__main__":
    main()
