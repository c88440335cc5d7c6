"""Which of its periodic evaluations should an adaptive copilot keep?

The default adaptive copilot (``pid`` dual rule, weights kept by ``evaluation``)
flies 20 held-out greedy episodes every 10k steps, a new set each time, and gives
its best candidates a second look (below). This benchmark trains one population
of them (pilots x targets x seeds), keeps the weights of *every* evaluation, flies
the same weights on the one fixed set too, and then deploys (100 greedy episodes
on the evaluation seeds) the evaluation each selection picks:

- ``penalised``: the best return after penalties (lambda then) within the band
  (the rule before this benchmark);
- ``return``: the best task return within the band;
- ``closest``: the evaluation whose rate is closest to the target;
- ``rotated-*``: the same three on the rotating sets (a new set of 20 held-out
  episodes each time) instead of the fixed one;
- ``two-stage``: the best 4 returns within 0.05 of the target on the fixed set
  are flown again on 50 fresh episodes, and the best return within the band there
  is kept (the library's rule from 2026-12-16 to 2026-12-22);
- ``rotated-two-stage``: the same with the candidates chosen on the rotating sets
  (the library's rule since 2026-12-22, checked against what training kept): a
  fixed set of 20 reads the rate of every weight high or low alike (sensor
  copilots 0.01-0.07 above 100-400 other episodes);
- ``rotated-two-stage/20k`` and ``/after50k``: the same on the evaluations every
  20k steps, or after the first 50k steps only (half or two thirds of the
  periodic evaluations' cost).

Outside the band (none inside), each keeps the closest. Prints, per selection,
the deployed rate against the target (mean over seeds), the mean and worst miss,
the cells within 0.03, and the return.

    python benchmarks/adaptive_selection.py --out results/adaptive-selection
    python benchmarks/adaptive_selection.py --steps 20000 --seeds 0 --pilots laggy --out /tmp/s
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from iasa.interventions import InterventionConfig
from iasa.io import write_atomic
from iasa.learning.callbacks import Callback, Kept
from iasa.learning.checkpoint import (
    BAND,
    CANDIDATE_BAND,
    CANDIDATES,
    CHECKPOINT_EVAL_EPISODES,
    CHECKPOINT_EVAL_EVERY,
    RECHECK_EPISODES,
)
from iasa.learning.config import RunConfig
from iasa.learning.network import StackedMLP
from iasa.learning.population import evaluate_members, train_population
from iasa.seeding import EVAL_SEED, RECHECK_SEED, TRAINING_EVAL_SEED
from iasa.stats import bootstrap_ci

#: selection -> (which evaluations, score column, band)
SELECTIONS = {
    "penalised": ("fixed", "penalised_return", BAND),
    "return": ("fixed", "return", BAND),
    "closest": ("fixed", "return", 0.0),
    "rotated-penalised": ("rotated", "penalised_return", BAND),
    "rotated-return": ("rotated", "return", BAND),
    "rotated-closest": ("rotated", "return", 0.0),
}
#: the second look on fewer evaluations (name, every, only after step): what they would cost
CADENCES = (
    ("rotated-two-stage", CHECKPOINT_EVAL_EVERY, 0),
    ("rotated-two-stage/20k", 20_000, 0),
    ("rotated-two-stage/after50k", 10_000, 50_000),
)


class Snapshots(Callback):
    """Every member's weights and lambda at every periodic evaluation step."""

    def __init__(self, every: int) -> None:
        self.every = every
        self.kept: dict[int, list[Kept]] = {}

    def on_step(self, loop: Any) -> None:
        if loop.step % self.every:
            return
        penalty = loop.batch.rule.penalty
        self.kept[loop.step] = [
            Kept(loop.learner.online.member_state(m), float(penalty[m]), loop.step)
            for m in range(loop.members)
        ]


def select(evaluations: pd.DataFrame, target: float, score: str, band: float) -> int:
    """The step of the evaluation a selection keeps (the first among equals)."""
    distance = (evaluations["intervention_rate"] - target).abs().to_numpy()
    inside = distance <= band + 1e-12
    if inside.any():
        scores = np.where(inside, evaluations[score].to_numpy(), -np.inf)
        return int(evaluations["step"].iloc[int(np.argmax(scores))])
    return int(evaluations["step"].iloc[int(np.argmin(distance))])


def evaluate_pairs(
    runs: list[RunConfig],
    snapshots: Snapshots,
    pairs: list[tuple[int, int]],
    episodes: int,
    seed: int,
) -> pd.DataFrame:
    """Greedy episodes of the weights of each (member, step); one row per pair."""
    kept = [snapshots.kept[step][member] for member, step in pairs]
    network = StackedMLP.from_states([k.state for k in kept])
    penalty = np.array([k.penalty for k in kept])
    table = evaluate_members(network, [runs[m] for m, _ in pairs], penalty, episodes, seed)
    means = table.groupby("member")[["return", "penalised_return", "intervention_rate"]].mean()
    success = table.assign(s=table["outcome"] == "success").groupby("member")["s"].mean()
    return means.assign(
        success=success,
        member=[m for m, _ in pairs],
        step=[s for _, s in pairs],
        penalty=penalty,
    ).reset_index(drop=True)


def two_stage(runs: list[RunConfig], snapshots: Snapshots, fixed: list[pd.DataFrame]) -> list[int]:
    """Candidates: the best ``CANDIDATES`` returns within 0.05 on the given evaluations
    (``fixed``: one table per adaptive member; the closest if none); re-evaluated on fresh
    episodes, the best return within the band there (else the closest) is kept."""
    pairs = []
    for member, table in enumerate(fixed):
        target = runs[member].intervention.target_rate
        distance = (table["intervention_rate"] - target).abs()
        inside = table[distance <= CANDIDATE_BAND + 1e-12]
        chosen = (
            inside.nlargest(CANDIDATES, "return") if len(inside) else table.loc[[distance.idxmin()]]
        )
        pairs += [(member, int(step)) for step in chosen["step"]]
    second = evaluate_pairs(runs, snapshots, pairs, RECHECK_EPISODES, RECHECK_SEED)
    return [
        select(group, runs[member].intervention.target_rate, "return", BAND)
        for member, group in second.groupby("member", sort=True)
    ]


def subset(evaluations: pd.DataFrame, every: int, after: int) -> pd.DataFrame:
    """The evaluations at multiples of ``every`` after step ``after`` (the last if none)."""
    steps = evaluations["step"]
    chosen = evaluations[(steps % every == 0) & (steps > after)]
    return chosen if len(chosen) else evaluations.tail(1)


def member_runs(
    args: argparse.Namespace, pilots: list[str], interventions: list[InterventionConfig]
) -> list[RunConfig]:
    """One run per pilot, intervention and seed."""
    return [
        RunConfig(pilot=pilot, intervention=intervention, seed=seed, steps=args.steps)
        for pilot in pilots
        for intervention in interventions
        for seed in args.seeds
    ]


def run_pilots(args: argparse.Namespace, pilots: list[str]) -> pd.DataFrame:
    """Train one population, deploy every selection's weights; one row per member and selection."""
    torch.set_num_threads(1)
    runs = member_runs(
        args, pilots, [InterventionConfig("adaptive", target_rate=t) for t in args.targets]
    )
    adaptive = len(runs)  # then fixed-penalty members: their best evaluation on fewer of them
    runs += member_runs(
        args, pilots, [InterventionConfig("penalty", penalty=p) for p in args.penalties]
    )
    started = time.perf_counter()

    def progress(info: dict) -> None:
        rate = info["step"] * info["members"] / (time.perf_counter() - started)
        print(f"{','.join(pilots)}: step {info['step']:,}, {rate:,.0f} steps/s", flush=True)

    snapshots = Snapshots(CHECKPOINT_EVAL_EVERY)
    results = train_population(
        runs, progress=progress, progress_every=50_000, callbacks=[snapshots]
    )
    members = range(adaptive)
    own = [r.evaluations[~r.evaluations["recheck"]].reset_index(drop=True) for r in results]
    own = [t if len(t) else r.evaluations for t, r in zip(own, results, strict=True)]
    # the adaptive members' own periodic evaluations fly a new set each time (the library's
    # rule since 2026-12-22); the same weights on the one fixed set, from the snapshots
    rotated = own[:adaptive]
    fixed_rows = [
        evaluate_pairs(
            runs,
            snapshots,
            [(m, step) for m in members],
            CHECKPOINT_EVAL_EPISODES,
            TRAINING_EVAL_SEED,
        )
        for step in sorted(snapshots.kept)
    ]
    fixed_all = pd.concat(fixed_rows, ignore_index=True)
    fixed = [
        fixed_all[fixed_all["member"] == m].sort_values("step").reset_index(drop=True)
        for m in members
    ] + own[adaptive:]
    picks: dict[str, list[int]] = {}
    for name, (which, score, band) in SELECTIONS.items():
        tables = fixed if which == "fixed" else rotated
        picks[name] = [
            select(tables[m], runs[m].intervention.target_rate, score, band) for m in members
        ]
    picks["two-stage"] = two_stage(runs, snapshots, fixed[:adaptive])
    for name, every, after in CADENCES:  # the second look on fewer periodic evaluations
        picks[name] = two_stage(runs, snapshots, [subset(t, every, after) for t in rotated])
    kept = [r.checkpoint_step for r in results[:adaptive]]
    if picks["rotated-two-stage"] != kept:  # reported, not raised: the hours of training
        print(f"rotated-two-stage picked {picks['rotated-two-stage']}, kept {kept}", flush=True)
    others = range(adaptive, len(runs))
    penalty_picks = {}
    for name, every, after in CADENCES:
        penalty_picks[name.replace("rotated-two-stage", "best")] = {
            m: int(t.loc[t["penalised_return"].idxmax(), "step"])  # the first among equals
            for m in others
            for t in [subset(fixed[m], every, after)]
        }
    if penalty_picks["best"] != {m: results[m].checkpoint_step for m in others}:
        print("the best evaluation differs from what training kept", flush=True)
    pairs = sorted(
        {(m, steps[m]) for steps in picks.values() for m in members}
        | {(m, step) for steps in penalty_picks.values() for m, step in steps.items()}
    )
    deployed = evaluate_pairs(runs, snapshots, pairs, args.episodes, EVAL_SEED)
    deployed = deployed.set_index(["member", "step"])
    rows = []
    for name, steps in picks.items():
        which = "rotated" if name.startswith("rotated") else "fixed"
        for m in members:
            run, tables = runs[m], fixed if which == "fixed" else rotated
            during = tables[m][tables[m]["step"] == steps[m]].iloc[0]
            got = deployed.loc[(m, steps[m])]
            rows.append(
                {
                    "selection": name,
                    "pilot": run.pilot,
                    "target": run.intervention.target_rate,
                    "seed": run.seed,
                    "kept_step": steps[m],
                    "training_rate": during["intervention_rate"],
                    "saved_penalty": got["penalty"],
                    "return": got["return"],
                    "intervention_rate": got["intervention_rate"],
                    "success": got["success"],
                }
            )
    for name, steps in penalty_picks.items():
        for m, step in steps.items():
            run, got = runs[m], deployed.loc[(m, step)]
            rows.append(
                {
                    "selection": name,
                    "pilot": run.pilot,
                    "target": np.nan,
                    "penalty": run.intervention.penalty,
                    "seed": run.seed,
                    "kept_step": step,
                    "return": got["return"],
                    "intervention_rate": got["intervention_rate"],
                    "success": got["success"],
                }
            )
    return pd.DataFrame(rows)


def summarise(table: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per selection, pilot and target (means over seeds, CIs); and per selection overall."""
    table = table[table["target"].notna()]
    cells = []
    for (name, pilot, target), group in table.groupby(["selection", "pilot", "target"]):
        rate = group["intervention_rate"].to_numpy(dtype=float)
        low, high = bootstrap_ci(rate)
        cells.append(
            {
                "selection": name,
                "pilot": pilot,
                "target": target,
                "achieved": rate.mean(),
                "low": low,
                "high": high,
                "training_rate": group["training_rate"].mean(),
                "return": group["return"].mean(),
                "success": group["success"].mean(),
            }
        )
    per_cell = pd.DataFrame(cells)
    per_cell["miss"] = per_cell["achieved"] - per_cell["target"]
    overall = per_cell.groupby("selection").agg(
        mean_miss=("miss", lambda m: m.abs().mean()),
        worst_miss=("miss", lambda m: m.abs().max()),
        signed_miss=("miss", "mean"),
        within=("miss", lambda m: int((m.abs() <= 0.03).sum())),
        cells=("miss", "size"),
        ret=("return", "mean"),
        success=("success", "mean"),
    )
    return per_cell, overall


def export(table: pd.DataFrame, selection: str, path: Path) -> None:
    """One selection's adaptive copilots in the columns of a sweep's ``copilots.parquet``."""
    mine = table[(table["selection"] == selection) & table["target"].notna()]
    if mine.empty:
        raise SystemExit(f"--export: no selection {selection!r} in {sorted(set(table.selection))}")
    copilots = pd.DataFrame(
        {
            "pilot": mine["pilot"],
            "trained_pilot": mine["pilot"],
            "pad": "center",
            "method": "adaptive",
            "parameter": "target_rate",
            "value": mine["target"],
            "seed": mine["seed"],
            "return": mine["return"],
            "intervention_rate": mine["intervention_rate"],
            "success": mine["success"],
            "saved_penalty": mine["saved_penalty"],
        }
    ).reset_index(drop=True)
    write_atomic(path, lambda tmp: copilots.to_parquet(tmp, index=False))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=150_000)
    parser.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[0, 1, 2])
    parser.add_argument(
        "--targets",
        type=lambda s: [float(x) for x in s.split(",")],
        default=[0.05, 0.1, 0.2, 0.3, 0.5],
    )
    parser.add_argument(
        "--pilots", type=lambda s: s.split(","), default=["noop", "laggy", "noisy", "sensor"]
    )
    parser.add_argument(
        "--penalties",
        type=lambda s: [float(x) for x in s.split(",") if x],
        default=[],
        help="also fixed-penalty members at these lambdas (their best evaluation on fewer)",
    )
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="results/adaptive-selection")
    parser.add_argument(
        "--export",
        default=None,
        metavar="SELECTION=PATH",
        help="also write one selection's copilots as a sweep's copilots table (parquet), "
        "for benchmarks/assistance_figure.py --sweep",
    )
    args = parser.parse_args()
    path = Path(args.out) / "selections.parquet"
    if not path.exists():
        groups = [list(g) for g in np.array_split(args.pilots, min(args.workers, len(args.pilots)))]
        with ProcessPoolExecutor(len(groups)) as pool:
            tables = list(pool.map(run_pilots, [args] * len(groups), groups))
        table = pd.concat(tables, ignore_index=True)
        write_atomic(path, lambda tmp: table.to_parquet(tmp, index=False))
    table = pd.read_parquet(path)
    if args.export:
        name, _, target = args.export.partition("=")
        export(table, name, Path(target))
    per_cell, overall = summarise(table)
    with pd.option_context("display.width", 200, "display.max_rows", 500):
        print(per_cell.round(3).to_string(index=False))
        print(overall.round(3).to_string())
        if "penalty" in table and table["penalty"].notna().any():
            fixed = table[table["penalty"].notna()]
            print("fixed penalty, deployed weights of the best evaluation:")
            print(fixed.groupby("selection")[["return", "success"]].mean().round(3).to_string())


if __name__ == "__main__":
    main()
