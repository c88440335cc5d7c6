"""Which dual rule makes an adaptive copilot meet its target when deployed?

For each dual rule (``paper``, ``greedy``, ``window``, ``pid``; see
:mod:`iasa.dual`) trains one population of adaptive copilots (pilots x
targets x seeds), records every training episode (task return, executed and
greedy intervention rate, epsilon, lambda), and evaluates greedily the
weights each checkpoint rule would keep (``within``, ``band``, ``final``, and
``evaluation`` when it is the run's own rule; see
:mod:`iasa.learning.checkpoint`) on the usual evaluation episodes. One
process per rule, two at a time; a rule whose tables exist is not re-run.

    python benchmarks/adaptive_duals.py --out results/adaptive-duals
    python benchmarks/adaptive_duals.py --steps 20000 --seeds 0 --out /tmp/d   # a smoke run

Writes ``curves.parquet`` and ``evaluations.parquet`` per rule under
``OUT/{rule}/`` and prints target against achieved rate, return and success
per rule and checkpoint (mean over seeds, 95% bootstrap CI).
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from iasa.dual import DUAL_RULES
from iasa.interventions import InterventionConfig
from iasa.io import write_atomic
from iasa.learning.checkpoint import ADAPTIVE_CHECKPOINTS
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.learning.population import evaluate_members, train_population
from iasa.seeding import EVAL_SEED
from iasa.stats import bootstrap_ci


def _runs(args: argparse.Namespace, dual: str) -> list[RunConfig]:
    return [
        RunConfig(
            pilot=pilot,
            intervention=InterventionConfig("adaptive", target_rate=target, dual=dual),
            seed=seed,
            steps=args.steps,
            ddqn=DDQNConfig(adaptive_checkpoint=args.checkpoint),
        )
        for pilot in args.pilots
        for target in args.targets
        for seed in args.seeds
    ]


def _write_parquet(path: Path, table: pd.DataFrame) -> None:
    write_atomic(path, lambda tmp: table.to_parquet(tmp, index=False))


def run_rule(args: argparse.Namespace, dual: str) -> str:
    """Train one rule's population, evaluate its checkpoints, write its two tables."""
    torch.set_num_threads(1)
    folder = Path(args.out) / dual
    runs = _runs(args, dual)
    started = time.perf_counter()

    def progress(info: dict) -> None:
        rate = info["step"] * info["members"] / (time.perf_counter() - started)
        print(
            f"{dual}: step {info['step']:,}/{info['steps']:,} x {info['members']} members, "
            f"{rate:,.0f} steps/s, lambda {info['penalty']:.3g}",
            flush=True,
        )

    results = train_population(
        runs, progress=progress, progress_every=10_000, alternative_checkpoints=True
    )
    curves, evaluations = [], []
    for result in results:
        run = result.run
        keys = {"dual": dual, "pilot": run.pilot, "target": run.intervention.target_rate}
        curves.append(result.curve.assign(**keys, seed=run.seed))
    for checkpoint in next(iter(results)).alternatives:
        kept = [r.alternatives[checkpoint] for r in results]
        network = StackedMLP.from_states([k.state for k in kept])
        penalty = np.array([k.penalty for k in kept])
        table = evaluate_members(network, runs, penalty, args.episodes, EVAL_SEED)
        for member, group in table.groupby("member"):
            run = runs[member]
            evaluations.append(
                {
                    "dual": dual,
                    "checkpoint": checkpoint,
                    "pilot": run.pilot,
                    "target": run.intervention.target_rate,
                    "seed": run.seed,
                    "kept_step": kept[member].step,
                    "saved_penalty": penalty[member],
                    "return": group["return"].mean(),
                    "intervention_rate": group["intervention_rate"].mean(),
                    "success": (group["outcome"] == "success").mean(),
                    "off_pad": (group["outcome"] == "off_pad").mean(),
                    "crash": (group["outcome"] == "crash").mean(),
                }
            )
    _write_parquet(folder / "curves.parquet", pd.concat(curves, ignore_index=True))
    _write_parquet(folder / "evaluations.parquet", pd.DataFrame(evaluations))
    return dual


def summary(out: Path) -> pd.DataFrame:
    """Per rule, checkpoint, pilot and target: means over seeds with 95% bootstrap CIs."""
    tables = [pd.read_parquet(p) for p in sorted(out.glob("*/evaluations.parquet"))]
    table = pd.concat(tables, ignore_index=True)
    rows = []
    keys = ["dual", "checkpoint", "pilot", "target"]
    for key, group in table.groupby(keys, sort=True):
        row = dict(zip(keys, key, strict=True))
        row["seeds"] = len(group)
        for metric in ("intervention_rate", "return", "success", "saved_penalty"):
            values = group[metric].to_numpy(dtype=float)
            row[metric] = values.mean()
            row[f"{metric}_low"], row[f"{metric}_high"] = bootstrap_ci(values)
        row["miss"] = row["intervention_rate"] - row["target"]
        rows.append(row)
    return pd.DataFrame(rows)


def binned(curves: pd.DataFrame, bins: int = 30) -> pd.DataFrame:
    """Mean over seeds and episodes of rates and lambda in ``bins`` intervals of steps."""
    edges = np.linspace(0, curves["step"].max(), bins + 1)
    mid = (edges[:-1] + edges[1:]) / 2
    table = curves.assign(bin=np.clip(np.digitize(curves["step"], edges) - 1, 0, bins - 1))
    keys = ["dual", "pilot", "target", "bin"]
    columns = ["intervention_rate", "greedy_rate", "penalty", "return"]
    means = table.groupby(keys)[columns].mean().reset_index()
    return means.assign(step=mid[means["bin"]])


def plot_training(curves: pd.DataFrame, rules: list[str], path: Path) -> None:
    """Per pilot (rows) and target (columns): executed and greedy intervention rate
    (left axis) and lambda (right axis, log scale) over training, one style per rule."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    means = binned(curves[curves["dual"].isin(rules)])
    pilots, targets = sorted(means["pilot"].unique()), sorted(means["target"].unique())
    figure, axes = plt.subplots(
        len(pilots), len(targets), figsize=(4.2 * len(targets), 2.4 * len(pilots)), sharex=True
    )
    axes = np.atleast_2d(axes).reshape(len(pilots), len(targets))
    colours = dict(zip(DUAL_RULES, ("tab:red", "tab:blue", "tab:green", "tab:purple"), strict=True))
    for row, pilot in enumerate(pilots):
        for column, target in enumerate(targets):
            ax = axes[row, column]
            right = ax.twinx()
            for rule in rules:
                mine = means[
                    (means["dual"] == rule)
                    & (means["pilot"] == pilot)
                    & (means["target"] == target)
                ]
                colour = colours[rule]
                ax.plot(mine["step"], mine["greedy_rate"], color=colour, lw=1.4)
                if len(rules) == 1:
                    ax.plot(mine["step"], mine["intervention_rate"], color=colour, lw=1, ls=":")
                right.plot(mine["step"], mine["penalty"], color=colour, lw=0.8, ls="--")
            ax.axhline(target, color="black", lw=0.8)
            ax.set_ylim(0, 1)
            right.set_yscale("log")
            ax.set_title(f"{pilot}, target {target:g}", fontsize=9)
            if column == 0:
                ax.set_ylabel("intervention rate")
            if column == len(targets) - 1:
                right.set_ylabel("lambda (dashed)")
            if row == len(pilots) - 1:
                ax.set_xlabel("training step")
    handles = [plt.Line2D([], [], color=colours[r], label=r) for r in rules]
    handles += [
        plt.Line2D([], [], color="gray", lw=1.4, label="greedy rate"),
        plt.Line2D([], [], color="gray", ls="--", label="lambda"),
    ]
    if len(rules) == 1:
        handles.append(plt.Line2D([], [], color="gray", ls=":", label="executed rate"))
    figure.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=8)
    figure.tight_layout(rect=(0, 0, 1, 0.96))
    write_atomic(path, lambda tmp: figure.savefig(tmp, format=path.suffix[1:] or "png", dpi=110))
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=150_000)
    parser.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[0, 1])
    parser.add_argument(
        "--targets", type=lambda s: [float(x) for x in s.split(",")], default=[0.1, 0.3]
    )
    parser.add_argument(
        "--pilots", type=lambda s: s.split(","), default=["noop", "laggy", "noisy", "sensor"]
    )
    parser.add_argument("--duals", type=lambda s: s.split(","), default=list(DUAL_RULES))
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument(
        "--checkpoint",
        choices=ADAPTIVE_CHECKPOINTS,
        default="evaluation",
        help="the rule the runs keep by (all four are evaluated; 'evaluation' costs "
        "greedy episodes during training, the others do not)",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="results/adaptive-duals")
    parser.add_argument("--figures", default=None, help="Folder for the training-curve figures.")
    args = parser.parse_args()
    out = Path(args.out)
    todo = [d for d in args.duals if not (out / d / "evaluations.parquet").exists()]
    with ProcessPoolExecutor(args.workers) as pool:
        for dual in pool.map(run_rule, [args] * len(todo), todo):
            print(f"{dual}: done", flush=True)
    table = summary(out)
    with pd.option_context("display.width", 200, "display.max_rows", 500):
        columns = ["dual", "checkpoint", "pilot", "target", "seeds", "intervention_rate", "miss"]
        print(table[[*columns, "return", "success", "saved_penalty"]].round(3).to_string())
        means = table.assign(abs_miss=table["miss"].abs()).groupby(["dual", "checkpoint"])
        print(means[["abs_miss", "return", "success"]].mean().round(3).to_string())
    if args.figures:
        curves = pd.concat(
            [pd.read_parquet(p) for p in sorted(out.glob("*/curves.parquet"))], ignore_index=True
        )
        plot_training(curves, ["paper"], Path(args.figures) / "adaptive_paper_training.png")
        rules = [r for r in DUAL_RULES if r in set(curves["dual"])]
        plot_training(curves, rules, Path(args.figures) / "adaptive_rules_training.png")


if __name__ == "__main__":
    main()
