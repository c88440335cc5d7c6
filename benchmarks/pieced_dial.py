"""Combine the conditioned copilots of sweeps over adjoining or overlapping lambda ranges
into pieced copilots (one per pilot and seed, :func:`iasa.models.save_pieced`, as ``iasa
combine`` does), then calibrate and evaluate each as :mod:`recalibrate` does: piece by
piece (:func:`iasa.calibration.calibrate`), or with ``--whole-range`` over the whole range
as one copilot (how docs/adaptive.md section 18 calibrated them).

Each ``--sweeps`` folder holds one conditioned copilot per pilot and seed, trained alike
on its own range (``experiments/conditioned-piece-{low,mid,high}-500k.toml``,
``experiments/conditioned-overlap-{low,mid,high}-500k.toml``). The
pieced copilots are written to ``--models`` (``{pilot}_s{seed}``); the table (``--out``,
parquet) has one row per copilot and target in :mod:`recalibrate`'s form, plus the piece
each target was flown with. ``--workers`` processes share the copilots.

    python benchmarks/pieced_dial.py --sweeps results/conditioned-piece-low-500k,\\
results/conditioned-piece-mid-500k,results/conditioned-piece-high-500k \\
        --models results/conditioned-pieced-500k \\
        --out docs/results/assistance-dial/conditioned-pieced-500k-copilots.parquet --whole-range
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

import pandas as pd
from recalibrate import calibration_options, conditioned_models, recalibrate

from iasa.io import write_atomic
from iasa.models import load_model, save_pieced


def pieced_copilots(sweeps: list[Path], folder: Path) -> list[Path]:
    """One pieced copilot per pilot and seed found in every sweep, saved under ``folder``."""
    by_copilot: dict[tuple[str, int], list] = {}
    for sweep in sweeps:
        for model in conditioned_models(sweep):
            by_copilot.setdefault((model.run.pilot, model.run.seed), []).append(model)
    saved = []
    for (pilot, seed), pieces in sorted(by_copilot.items()):
        if len(pieces) != len(sweeps):
            raise SystemExit(f"{pilot} seed {seed}: {len(pieces)} pieces, not {len(sweeps)}")
        saved.append(save_pieced(folder / f"{pilot}_s{seed}", pieces))
    return saved


def _calibrate(
    paths: list[Path], targets: list[float], episodes: int, eval_episodes: int, by_piece: bool
):
    import torch

    torch.set_num_threads(1)  # small products: more threads only contend with other jobs
    models = [load_model(path) for path in paths]
    return recalibrate(models, targets, episodes, eval_episodes, by_piece)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sweeps", required=True, help="finished sweeps, comma-separated")
    parser.add_argument("--models", required=True, help="folder for the pieced copilots")
    calibration_options(parser, episodes=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--whole-range", action="store_true", help="calibrate over the whole range as one"
    )
    args = parser.parse_args()
    sweeps = [Path(s) for s in args.sweeps.split(",")]
    targets = sorted(float(t) for t in args.targets.split(","))
    paths = pieced_copilots(sweeps, Path(args.models))
    print(f"{len(paths)} pieced copilots of {len(sweeps)} pieces in {args.models}", flush=True)
    started = time.perf_counter()
    shares = [paths[k :: args.workers] for k in range(args.workers)]
    by_piece = not args.whole_range
    jobs = [(s, targets, args.episodes, args.eval_episodes, by_piece) for s in shares if s]
    with mp.get_context("spawn").Pool(len(jobs)) as pool:
        table = pd.concat(pool.starmap(_calibrate, jobs), ignore_index=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, lambda tmp: table.to_parquet(tmp, index=False))
    print(f"{(time.perf_counter() - started) / 60:.1f} min; wrote {out}")
    cells = table.groupby(["pilot", "target"])
    summary = cells[["intervention_rate", "return", "chosen_penalty"]].mean()
    summary["pieces"] = cells["piece"].agg(lambda p: "/".join(map(str, p)))
    print(summary.round(3).to_string())


if __name__ == "__main__":
    main()
