"""Conditioned copilots of several sweeps side by side: calibrated rate and return.

Each ``--sweep NAME=PATH`` is a sweep's ``copilots.parquet`` holding conditioned
copilots (``[conditioned]``); for every pilot and target rate it prints the
achieved greedy rate and the return of each, mean over seeds [95% bootstrap CI],
then each variant's mean return over all its cells and the cells where it
returns more than the first variant beyond both CIs.

    python benchmarks/conditioned_variants.py \\
        --sweep plain=results/conditioned-wide-fixed-eval/copilots.parquet \\
        --sweep normalised=results/conditioned-normalise/copilots.parquet
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd
from assistance_figure import settings


def calibrated(path: Path) -> pd.DataFrame:
    """Per-seed rows of the conditioned copilots calibrated to a target rate, on their
    own pilot."""
    table = pd.read_parquet(path)
    mine = (table["method"] == "conditioned") & (table["pilot"] == table["trained_pilot"])
    table = table[mine & (table["parameter"] == "target_rate")]
    return table.rename(columns={"value": "target"})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sweep", action="append", required=True, help="NAME=copilots.parquet")
    args = parser.parse_args()
    variants = {}
    for item in args.sweep:
        name, _, path = item.partition("=")
        variants[name] = settings(calibrated(Path(path)), ["pilot", "target"])
    names = list(variants)
    header = " | ".join(f"{n} rate | {n} return" for n in names)
    print(f"| pilot | target | {header} |")
    print("|---|---|" + "---|---|" * len(names))
    keys = variants[names[0]][["pilot", "target"]].itertuples(index=False)
    for pilot, target in keys:
        cells = []
        for name in names:
            table = variants[name]
            row = table[(table["pilot"] == pilot) & (table["target"] == target)].iloc[0]
            cells.append(
                f"{row['intervention_rate']:.3f} | {row['return']:.1f} "
                f"[{row['return_low']:.1f}, {row['return_high']:.1f}]"
            )
        print(f"| {pilot} | {target:g} | " + " | ".join(cells) + " |")
    first = variants[names[0]].set_index(["pilot", "target"])
    for name in names:
        table = variants[name].set_index(["pilot", "target"])
        misses = (table["intervention_rate"] - table.index.get_level_values("target")).abs()
        better = (table["return_low"] > first["return_high"]).sum()
        worse = (table["return_high"] < first["return_low"]).sum()
        print(
            f"{name}: mean return {table['return'].mean():.1f}, mean |miss| {misses.mean():.3f}, "
            f"within 0.03 {int((misses <= 0.03).sum())}/{len(table)}; beyond both CIs against "
            f"{names[0]}: {better} above, {worse} below"
        )


if __name__ == "__main__":
    main()
