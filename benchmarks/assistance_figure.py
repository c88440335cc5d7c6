"""The README's assistance figure and tables, from the runs of docs/adaptive.md.

Top row, per pilot: achieved greedy intervention rate against the target for
the paper's rule (with its previous checkpoint rule), the default adaptive
copilot and the conditioned copilot calibrated to each target. The inputs
default to the tables kept in ``docs/results/assistance-dial`` (copied from
``results/adaptive-duals/*/evaluations.parquet``,
``results/adaptive-final/pid/evaluations.parquet`` and
``results/conditioned-vs-penalty/copilots.parquet``).
Bottom row: return against intervention rate of the conditioned copilot (one
curve per pilot: every lambda and every calibrated target), the fixed-penalty
copilots and the default adaptive copilots. Means over seeds, 95% bootstrap
CIs over seeds. Prints the quality table (target, achieved rate, return,
success, with CIs) and each setting's return beside the fixed-penalty curve
interpolated at the same rate.

    python benchmarks/assistance_figure.py --out docs/images/assistance.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from iasa.io import write_atomic
from iasa.reporting.figures import ci_error
from iasa.stats import bootstrap_ci

PILOTS = ("noop", "laggy", "noisy", "sensor")
STYLES = {
    "paper rule": {"color": "tab:gray", "marker": "s", "linestyle": "--"},
    "adaptive (default)": {"color": "tab:red", "marker": "D"},
    "conditioned": {"color": "tab:olive", "marker": "v"},
    "conditioned, lambda to 100": {"color": "tab:purple", "marker": "v", "linestyle": "-."},
    "conditioned, relabelled": {"color": "tab:blue", "marker": "o", "linestyle": "-."},
    "penalty": {"color": "tab:green", "marker": "^", "linestyle": "none"},
}
#: what names one copilot's row in the tables read (the first of duplicates is kept)
KEYS = ["pilot", "trained_pilot", "method", "parameter", "value", "seed"]
#: styles of the conditioned variants named with --variant, in order
VARIANT_STYLES = (
    {"color": "tab:purple", "marker": "v", "linestyle": "-."},
    {"color": "tab:brown", "marker": "P", "linestyle": ":"},
    {"color": "tab:cyan", "marker": "X", "linestyle": "--"},
)


def _mean_ci(group: pd.DataFrame, column: str) -> tuple[float, float, float]:
    values = group[column].to_numpy(dtype=float)
    low, high = bootstrap_ci(values)
    return float(values.mean()), low, high


def settings(per_seed: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    """Mean and CI over seeds of rate, return and success per ``keys``."""
    rows = []
    for key, group in per_seed.groupby(keys, sort=True):
        row = dict(zip(keys, key if isinstance(key, tuple) else (key,), strict=True))
        row["seeds"] = len(group)
        for column in ("intervention_rate", "return", "success"):
            mean, low, high = _mean_ci(group, column)
            row[column], row[f"{column}_low"], row[f"{column}_high"] = mean, low, high
        rows.append(row)
    return pd.DataFrame(rows)


def load(
    paper: Path, default: Path, copilots: Path, wide: Path | None = None
) -> dict[str, pd.DataFrame]:
    """Per-seed tables (pilot, target or value, seed, rate, return, success) per copilot.

    ``paper`` and ``default``: ``evaluations.parquet`` of ``adaptive_duals.py`` runs;
    ``copilots`` (and ``wide``): a sweep's ``copilots.parquet``. Missing files are skipped.
    """
    tables = {}
    if paper.is_file():
        table = pd.read_parquet(paper)
        tables["paper rule"] = table[table["checkpoint"] == "within"]
    if default.is_file():
        table = pd.read_parquet(default)
        tables["adaptive (default)"] = table[table["checkpoint"] == "evaluation"]
        tables["adaptive checkpoints"] = table
    if copilots.is_file():
        table = pd.read_parquet(copilots)
        tables["alone"] = table[table["method"] == "none"]
        table = table[table["pilot"] == table["trained_pilot"]]
        conditioned = table[table["method"] == "conditioned"]
        tables["conditioned"] = conditioned.rename(columns={"value": "target"})
        tables["penalty"] = table[table["method"] == "penalty"]
    if wide is not None and wide.is_file():
        table = pd.read_parquet(wide)
        mine = (table["method"] == "conditioned") & (table["pilot"] == table["trained_pilot"])
        tables["conditioned, lambda to 100"] = table[mine].rename(columns={"value": "target"})
    return tables


def load_sweeps(
    sweeps: list[Path],
    relabel: Path | None,
    paper: Path | None,
    variants: dict[str, list[Path]] | None = None,
) -> dict[str, pd.DataFrame]:
    """The same tables from sweeps' ``copilots.parquet`` holding adaptive, fixed-penalty
    and conditioned copilots (``experiments/assistance-500k.toml`` and
    ``penalty-500k.toml``), the relabelled conditioned copilots of another sweep, the
    conditioned copilots of other sweeps by name (``variants``), and optionally the
    paper rule's evaluations."""
    tables = {}
    if paper is not None and paper.is_file():
        table = pd.read_parquet(paper)
        tables["paper rule"] = table[table["checkpoint"] == "within"]
    # (a recalibration's table has a column ``target`` of its own: value says the same)
    read = [pd.read_parquet(sweep).drop(columns="target", errors="ignore") for sweep in sweeps]
    table = pd.concat(read, ignore_index=True)
    table = table.drop_duplicates(KEYS)  # a row of the first table wins
    tables["alone"] = table[table["method"] == "none"]
    table = table[table["pilot"] == table["trained_pilot"]].rename(columns={"value": "target"})
    tables["adaptive (default)"] = table[table["method"] == "adaptive"]
    tables["conditioned"] = table[table["method"] == "conditioned"]
    tables["penalty"] = table[table["method"] == "penalty"].rename(columns={"target": "value"})
    if relabel is not None and relabel.is_file():
        other = pd.read_parquet(relabel)
        mine = (other["method"] == "conditioned") & (other["pilot"] == other["trained_pilot"])
        tables["conditioned, relabelled"] = other[mine].rename(columns={"value": "target"})
    for name, paths in (variants or {}).items():
        read = [pd.read_parquet(p).drop(columns="target", errors="ignore") for p in paths]
        other = pd.concat(read, ignore_index=True).drop_duplicates(KEYS)
        mine = (other["method"] == "conditioned") & (other["pilot"] == other["trained_pilot"])
        tables[name] = other[mine].rename(columns={"value": "target"})
    return {name: table for name, table in tables.items() if len(table)}


def interpolate_return(curve: pd.DataFrame, rate: float) -> float:
    """The fixed-penalty curve's return at ``rate`` (linear between its settings; NaN outside)."""
    curve = curve.sort_values("intervention_rate")
    x, y = curve["intervention_rate"].to_numpy(), curve["return"].to_numpy()
    if len(x) == 0 or rate < x[0] or rate > x[-1]:
        return float("nan")
    return float(np.interp(rate, x, y))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    tables_dir = "docs/results/assistance-dial"
    parser.add_argument("--paper", default=f"{tables_dir}/duals-paper-evaluations.parquet")
    parser.add_argument("--default", default=f"{tables_dir}/adaptive-default-evaluations.parquet")
    parser.add_argument(
        "--copilots", default=f"{tables_dir}/conditioned-vs-penalty-copilots.parquet"
    )
    parser.add_argument(
        "--wide",
        default=f"{tables_dir}/conditioned-wide-copilots.parquet",
        help="copilots.parquet of the conditioned-wide sweep",
    )
    parser.add_argument(
        "--sweep",
        default=None,
        help="copilots.parquet of sweeps (comma-separated) with adaptive, penalty and "
        "conditioned copilots (experiments/assistance-500k.toml, penalty-500k.toml); "
        "replaces --default, --copilots and --wide",
    )
    parser.add_argument(
        "--relabel", default=None, help="with --sweep: copilots.parquet of relabelled ones"
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        help="with --sweep: NAME=copilots.parquet of other conditioned copilots, drawn as NAME "
        "(comma-separated tables: a row of the first wins, e.g. a recalibration's)",
    )
    parser.add_argument(
        "--conditioned-label",
        default="conditioned",
        help="the legend's name for the conditioned copilots of --sweep (e.g. with their range)",
    )
    parser.add_argument("--out", default="docs/images/assistance.png")
    args = parser.parse_args()
    legend = {"conditioned": args.conditioned_label}
    variants = {}
    for item in args.variant:
        name, _, path = item.partition("=")
        variants[name] = [Path(p) for p in path.split(",")]
        STYLES[name] = VARIANT_STYLES[(len(variants) - 1) % len(VARIANT_STYLES)]
    if args.sweep is not None:
        relabel = None if args.relabel is None else Path(args.relabel)
        sweeps = [Path(p) for p in args.sweep.split(",")]
        tables = load_sweeps(sweeps, relabel, Path(args.paper), variants)
    else:
        wide = None if args.wide is None else Path(args.wide)
        tables = load(Path(args.paper), Path(args.default), Path(args.copilots), wide)

    dialled = {}
    for name in ("paper rule", "adaptive (default)"):
        if name in tables:
            dialled[name] = settings(tables[name], ["pilot", "target"])
    curves = {}
    for name in ("conditioned", "conditioned, lambda to 100", "conditioned, relabelled", *variants):
        if name in tables:
            calibrated = tables[name][tables[name]["parameter"] == "target_rate"]
            if len(calibrated):
                dialled[name] = settings(calibrated, ["pilot", "target"])
            curves[name] = settings(tables[name], ["pilot", "parameter", "target"])
    if "penalty" in tables:
        penalty = settings(tables["penalty"], ["pilot", "value"])

    figure, axes = plt.subplots(2, len(PILOTS), figsize=(4 * len(PILOTS), 7.2))
    for column, pilot in enumerate(PILOTS):
        ax = axes[0, column]
        ax.plot([0, 0.6], [0, 0.6], color="black", lw=0.8, ls=":")
        for name, table in dialled.items():
            mine = table[table["pilot"] == pilot].sort_values("target")
            rate = mine["intervention_rate"].to_numpy()
            yerr = ci_error(mine, "intervention_rate")
            ax.errorbar(
                mine["target"],
                rate,
                yerr=yerr,
                capsize=2,
                ms=4,
                label=legend.get(name, name),
                **STYLES[name],
            )
        ax.set(xlim=(0, 0.6), ylim=(0, 0.6), title=f"{pilot}: rate asked for and got")
        ax.set_xlabel("target intervention rate")
        if column == 0:
            ax.set_ylabel("achieved rate (greedy evaluation)")
        ax.grid(alpha=0.3)
        ax = axes[1, column]
        for name, table in curves.items():
            curve = table[table["pilot"] == pilot].sort_values("intervention_rate")
            ax.plot(
                curve["intervention_rate"],
                curve["return"],
                label=legend.get(name, name),
                **STYLES[name],
            )
        if "penalty" in tables:
            fixed = penalty[penalty["pilot"] == pilot]
            ax.errorbar(
                fixed["intervention_rate"],
                fixed["return"],
                xerr=ci_error(fixed, "intervention_rate"),
                yerr=ci_error(fixed, "return"),
                capsize=2,
                label="penalty (separate copilots)",
                **STYLES["penalty"],
            )
            alone = tables["alone"]
            alone = alone[alone["pilot"] == pilot]
            if len(alone):
                ax.axhline(
                    float(alone["return"].iloc[0]),
                    color="black",
                    ls="--",
                    lw=0.8,
                    label="pilot alone",
                )
        if "adaptive (default)" in dialled:
            mine = dialled["adaptive (default)"]
            mine = mine[mine["pilot"] == pilot]
            ax.plot(
                mine["intervention_rate"],
                mine["return"],
                linestyle="none",
                label="adaptive (default)",
                ms=5,
                color="tab:red",
                marker="D",
            )
        ax.set_xlabel("intervention rate")
        ax.set_title(f"{pilot}: return against rate")
        if column == 0:
            ax.set_ylabel("return (before penalties)")
        ax.grid(alpha=0.3)
    handles, labels = [], []
    for ax in axes[:, 0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    figure.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=9)
    figure.tight_layout(rect=(0, 0, 1, 0.95))
    out = Path(args.out)
    write_atomic(out, lambda tmp: figure.savefig(tmp, format=out.suffix[1:] or "png", dpi=100))
    print(f"wrote {args.out}")

    for name, table in dialled.items():
        shown = legend.get(name, name)
        print(f"\n{shown}: target -> achieved rate, return, success (mean [95% CI] over seeds)")
        misses = (table["intervention_rate"] - table["target"]).abs()
        print(
            f"mean |miss| {misses.mean():.3f}, worst {misses.max():.3f}, within 0.03: "
            f"{int((misses <= 0.03).sum())}/{len(table)}"
        )
        compared = at_least = 0
        for _, row in table.sort_values(["pilot", "target"]).iterrows():
            versus = ""
            if "penalty" in tables and name != "paper rule":
                fixed = penalty[penalty["pilot"] == row["pilot"]]
                at_rate = interpolate_return(fixed, row["intervention_rate"])
                versus = f"; fixed penalty at this rate {at_rate:.1f}"
                if not np.isnan(at_rate):
                    compared += 1
                    at_least += bool(row["return_high"] >= at_rate)
            print(
                f"| {row['pilot']} | {row['target']:g} | {row['intervention_rate']:.3f} "
                f"[{row['intervention_rate_low']:.3f}, {row['intervention_rate_high']:.3f}] | "
                f"{row['return']:.1f} [{row['return_low']:.1f}, {row['return_high']:.1f}] | "
                f"{row['success']:.0%} | n={row['seeds']}{versus}"
            )
        if compared:
            print(f"return at least the fixed penalty's within its CI: {at_least}/{compared}")
    if "adaptive checkpoints" in tables:
        table = tables["adaptive checkpoints"]
        means = (
            table.groupby(["checkpoint", "pilot", "target"])[["intervention_rate", "return"]]
            .mean()
            .reset_index()
        )
        means["miss"] = (means["intervention_rate"] - means["target"]).abs()
        print(
            "\nadaptive (pid) by checkpoint rule: mean |miss|, worst |miss|, "
            "cells within 0.03, return"
        )
        for checkpoint, group in means.groupby("checkpoint"):
            print(
                f"| {checkpoint} | {group['miss'].mean():.3f} | {group['miss'].max():.3f} | "
                f"{(group['miss'] <= 0.03).sum()}/{len(group)} | {group['return'].mean():.1f} |"
            )


if __name__ == "__main__":
    main()
