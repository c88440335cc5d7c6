"""The continuous Figure 2 (issue 12) from SAC copilots trained in several runs.

``iasa sweep --preset continuous-quick`` (88 copilots, about 9 hours on 2 cores)
draws it in one go (``iasa report``); where that does not fit, its parts run as
sweeps of their own (``experiments/continuous-*.toml``) and this script draws
Figure 2 (return and success against intervention rate, one curve per method,
the pilot alone dashed) over their ``copilots.parquet`` tables together, and
prints each setting's mean over seeds with 95% bootstrap CIs and the issue's
bars: every method's most assisting setting beside the pilot alone, and each
adaptive copilot's greedy rate against its target (within 0.05).

Also reads ``benchmarks/sac_quality.py``'s ``copilots.csv`` (pilot, value, seed
and the metrics of one method's copilots on the centre pad; ``--csv-method``
names the method, penalty by default). A row of an earlier table wins over a
later one for the same copilot.

    python benchmarks/continuous_figure2.py \\
        docs/results/continuous-adaptive-laggy/copilots.parquet \\
        docs/results/continuous-adaptive-others/copilots.parquet \\
        docs/results/sac-350k/copilots.csv --out docs/images
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import pandas as pd

from iasa.evaluation import summarize_settings
from iasa.interventions import MAIN_PARAMETER
from iasa.reporting.comparisons import main_copilots
from iasa.reporting.figures import save_figure, tradeoff_figure
from iasa.reporting.results import order_methods, order_pilots
from iasa.schema import GROUP_COLUMNS

#: within this of its target, an adaptive copilot meets the issue's bar
RATE_TOLERANCE = 0.05


def read_copilots(path: Path, csv_method: str = "penalty") -> pd.DataFrame:
    """A sweep's ``copilots.parquet``, or a ``sac_quality.py`` ``copilots.csv`` in its layout."""
    if not path.is_file():
        raise SystemExit(f"{path}: no such file (give copilots.parquet or copilots.csv tables)")
    if path.suffix == ".csv":
        table = pd.read_csv(path)
        table = table.assign(
            trained_pilot=table["pilot"],
            pad="center",
            method=csv_method,
            parameter=MAIN_PARAMETER[csv_method],
            actions="continuous",
        )
    else:
        table = pd.read_parquet(path)
    kinds = set(table.get("actions", pd.Series(["discrete"])).dropna())
    if kinds != {"continuous"}:
        raise SystemExit(f"{path}: actions {sorted(kinds)}; this figure is of SAC copilots only")
    return table


def combined(paths: list[Path], csv_method: str = "penalty") -> pd.DataFrame:
    """The tables' copilots on the centre pad flown by their own pilot, and each pilot
    alone; the first table's row of a copilot wins (and the first pilot-alone row)."""
    tables = pd.concat([read_copilots(p, csv_method) for p in paths], ignore_index=True)
    return main_copilots(tables).drop_duplicates([*GROUP_COLUMNS, "seed"]).reset_index(drop=True)


def bars(summary: pd.DataFrame) -> list[str]:
    """The issue's bars, one line per pilot and method: the most assisting setting (the
    highest mean rate) beside the pilot alone; each adaptive target beside its rate."""
    alone = summary[summary["method"] == "none"].set_index("pilot")
    trained = summary[summary["method"] != "none"]
    lines = []
    for pilot in order_pilots(trained["pilot"]):
        base = alone.at[pilot, "return"] if pilot in alone.index else float("nan")
        for method in order_methods(trained["method"]):
            rows = trained[(trained["pilot"] == pilot) & (trained["method"] == method)]
            if rows.empty:
                continue
            top = rows.loc[rows["intervention_rate"].idxmax()]
            if base != base:  # NaN: no pilot-alone row in the tables
                verdict = "(the pilot alone is in none of the tables)"
            elif top["return_low"] > base:
                verdict = f"beats the pilot alone's {base:.1f} (CI above it)"
            else:
                verdict = f"does NOT beat the pilot alone's {base:.1f} (CI reaches it)"
            lines.append(
                f"{pilot:7s} {method:9s} most assisting {top['value']:g} (rate "
                f"{top['intervention_rate']:.3f}): return {top['return']:.1f} "
                f"[{top['return_low']:.1f}, {top['return_high']:.1f}] {verdict}"
            )
            if method == "adaptive":
                for _, row in rows.sort_values("value").iterrows():
                    miss = row["intervention_rate"] - row["value"]
                    ok = "within" if abs(miss) <= RATE_TOLERANCE else "NOT within"
                    lines.append(
                        f"{'':17s} target {row['value']:g}: rate {row['intervention_rate']:.3f}"
                        f" [{row['intervention_rate_low']:.3f}, "
                        f"{row['intervention_rate_high']:.3f}], miss {miss:+.3f} ({ok} "
                        f"{RATE_TOLERANCE}), {row['seeds']} seeds"
                    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("tables", type=Path, nargs="+", help="copilots.parquet / .csv tables")
    parser.add_argument("--csv-method", default="penalty", choices=sorted(MAIN_PARAMETER))
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--name", default="continuous-figure2")
    args = parser.parse_args()

    copilots = combined(args.tables, args.csv_method)
    summary = summarize_settings(copilots)
    columns = ["pilot", "method", "value", "seeds", "intervention_rate", "return", "success"]
    with pd.option_context("display.width", 160, "display.max_rows", 200):
        print(summary[columns].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print()
    print("\n".join(bars(summary)))
    for metric in ("return", "success"):
        figure = tradeoff_figure(copilots, metric, actions="continuous")
        if figure is not None:
            for path in save_figure(figure, args.out, f"{args.name}-{metric}"):
                print(f"wrote {path}")


if __name__ == "__main__":
    main()
