"""Does a copilot trained against a clone of a person help that person more? (issue 13)

The "person" is the scripted one of ``finetune_scripted.py``: Gymnasium's
heuristic with a strong left bias, none of the built-in pilots. This script

1. flies the person alone for ``--demo-episodes`` episodes and clones it
   (:func:`iasa.cloning.best_clone`: the classifier ``iasa train-pilot
   --from-sessions`` trains; the episodes are flown here, not recorded through
   ``iasa play``, which the play tests cover);
2. trains adaptive copilots (``--targets``, the default dual rule, ``--steps``
   steps, ``--seeds``) against the clone ``bc:PATH`` and against each built-in
   pilot of ``--pilots``, so that all of them aim at the same intervention rates;
3. flies every copilot with the person on ``--eval-episodes`` held-out
   episodes (:data:`iasa.seeding.EVAL_SEED` + k) and prints the means over
   seeds with 95% bootstrap intervals; with several targets, also each
   built-in pilot's copilots against the clone's at the same rate *with the
   person* (the clone-trained curve of return against rate, interpolated at
   the other copilots' mean rates), since copilots aiming at one target
   intervene at different rates with a person they were not trained with.

    python benchmarks/clone_copilot.py --out results/clone-copilot   # ~25 min on one core
    python benchmarks/clone_copilot.py --out results/clone-copilot --seeds 0 1 2 3 4 5  # ~1 h
    python benchmarks/clone_copilot.py --out results/clone-curves --targets 0.1 0.3 0.5 \
        --pilots laggy noisy --workers 2      # 27 copilots, 48 min on 2 cores (README)
    python benchmarks/clone_copilot.py --out results/clone-curves --targets 0.1 0.3 0.5 \
        --pilots laggy noisy --assisted-episodes 5   # + one round of DAgger: 9 more copilots

Training is resumable: finished copilots in ``--out`` are read back.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from assistance_figure import interpolate_return
from finetune_scripted import evaluate, interval, person_batch, share_interval

from iasa.cloning import CloneConfig, Demonstrations, best_clone, fidelity, save_clone
from iasa.interventions import InterventionConfig
from iasa.io import write_atomic
from iasa.lander import MAX_EPISODE_STEPS
from iasa.learning.config import RunConfig
from iasa.learning.policy import PopulationPolicy
from iasa.learning.runner import train_runs
from iasa.models import Model, load_model
from iasa.rollout import run_episodes

DEMO_SEED = 7_000_000  # the person's solo episodes: disjoint from training and evaluation seeds
ASSISTED_SEED = 7_100_000  # its episodes with the clone-trained copilots, disjoint too
BUILT_IN = ("noop", "laggy", "noisy", "sensor")


def demonstrations(
    bias: float, episodes: int, copilot: Model | None = None, seed: int = DEMO_SEED
) -> Demonstrations:
    """The person's episodes, step by step (the state it saw and its own action): flown
    alone, or with ``copilot`` assisting (its action executed where it intervenes; the
    person's is recorded at every step, as ``iasa play`` records it)."""
    batch = person_batch(copilot, bias)
    policy = None if copilot is None else PopulationPolicy.from_models([copilot])
    states, actions = [], []

    def record(obs: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        states.append(batch.states[0].copy())
        actions.append(int(pilot_actions[0]))
        return pilot_actions if policy is None else policy(obs, pilot_actions)

    table = run_episodes(batch, record, episodes, seed).episodes.reset_index(drop=True)
    how = "alone" if copilot is None else f"assisted by {copilot.path}"
    return Demonstrations(
        observations=np.asarray(states, dtype=np.float32),
        actions=np.asarray(actions, dtype=np.int64),
        episode=np.repeat(np.arange(len(table)), table["steps"].to_numpy()),
        episodes=table,
        pad="center",
        max_episode_steps=MAX_EPISODE_STEPS,
        sessions=[
            {
                "session": f"scripted left-biased heuristic, bias {bias}, {how}",
                "episodes": episodes,
            }
        ],
        assisted=np.full(len(table), copilot is not None),
    )


def pooled(parts: list[Demonstrations]) -> Demonstrations:
    """Several sets of demonstrations as one (episodes renumbered in order)."""
    offsets = np.cumsum([0, *(part.episode_count for part in parts[:-1])])
    return Demonstrations(
        observations=np.concatenate([part.observations for part in parts]),
        actions=np.concatenate([part.actions for part in parts]),
        episode=np.concatenate([part.episode + o for part, o in zip(parts, offsets, strict=True)]),
        episodes=pd.concat([part.episodes for part in parts], ignore_index=True),
        pad=parts[0].pad,
        max_episode_steps=parts[0].max_episode_steps,
        sessions=[entry for part in parts for entry in part.sessions],
        assisted=np.concatenate([part.assisted for part in parts]),
    )


def cloned(path: Path, demos: Demonstrations) -> str:
    """``bc:PATH`` of the clone of ``demos`` at ``path`` (trained unless already there)."""
    if not (path / "model.json").exists():
        best, _ = best_clone(demos, CloneConfig(), seeds=[0, 1, 2])
        save_clone(path, demos, best, "benchmarks/clone_copilot.py")
    metrics = load_model(path).meta["clone"]["metrics"]
    print(
        f"clone {path.name} of {demos.episode_count} episodes ({len(demos.actions)} steps): "
        f"held-out accuracy {metrics['validation_accuracy']:.1%} (majority "
        f"{metrics['majority_accuracy']:.1%}), log-likelihood "
        f"{metrics['validation_log_likelihood']:.3f} "
        f"(uniform {metrics['uniform_log_likelihood']:.3f})"
    )
    return f"bc:{path.resolve()}"  # as a run names it (RunConfig resolves the path)


def label(run: RunConfig, clones: dict[str, str]) -> str:
    return clones.get(run.pilot, run.pilot)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--bias", type=float, default=0.5)
    parser.add_argument("--demo-episodes", type=int, default=40)
    parser.add_argument("--targets", type=float, nargs="+", default=[0.3])
    parser.add_argument("--pilots", nargs="+", default=list(BUILT_IN), choices=BUILT_IN)
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument(
        "--assisted-episodes",
        type=int,
        default=0,
        help="then fly the person this many episodes with each clone-trained copilot, clone "
        "its solo and assisted episodes together, and train and compare copilots against "
        "that clone too (one round of DAgger: the states a copilot leads the person into)",
    )
    args = parser.parse_args()
    started = time.perf_counter()

    demos = demonstrations(args.bias, args.demo_episodes)
    spec = cloned(args.out / "clone", demos)
    print(fidelity(demos, spec).to_string(index=False))
    clones = {spec: "clone"}
    runs = plan(args, [spec, *args.pilots])
    train_runs(runs, args.out / "copilots", workers=args.workers, log=print)
    if args.assisted_episodes:
        parts = [demos]
        for k, run in enumerate(r for r in runs if r.pilot == spec):
            copilot = load_model(args.out / "copilots" / run.name)
            seed = ASSISTED_SEED + k * args.assisted_episodes
            parts.append(demonstrations(args.bias, args.assisted_episodes, copilot, seed))
        assisted = cloned(args.out / "clone-assisted", pooled(parts))
        clones[assisted] = "clone+assisted"
        more = plan(args, [assisted])
        train_runs(more, args.out / "copilots", workers=args.workers, log=print)
        runs += more

    alone = evaluate(person_batch(None, args.bias), lambda o, p: p, args.eval_episodes)
    print(
        f"\nperson alone: return {alone['return'].mean():.1f}, success "
        f"{(alone['outcome'] == 'success').mean():.0%} ({args.eval_episodes} episodes)"
    )
    results = with_person(runs, clones, args)
    print(
        f"\nwith the person, {args.eval_episodes} held-out episodes each; mean over seeds [95% CI]"
    )
    for (name, target), group in results.groupby(["trained with", "target"], sort=False):
        print(
            f"  {name:14s} target {target:g}  return {interval(group['return'].tolist())}  "
            f"success {share_interval(group['success'].tolist())}  interventions "
            f"{share_interval(group['intervention_rate'].tolist())}"
        )
    if len(args.targets) > 1:
        for name in clones.values():
            print(f"\nat the same rate with the person (the {name}-trained curve interpolated):")
            for line in same_rate(results, name):
                print(f"  {line}")
    print(f"({time.perf_counter() - started:.0f} s)")


def plan(args: argparse.Namespace, pilots: list[str]) -> list[RunConfig]:
    """Adaptive copilots at every target and seed, against each of ``pilots``."""
    return [
        RunConfig(
            pilot=pilot,
            intervention=InterventionConfig("adaptive", target_rate=target),
            seed=seed,
            steps=args.steps,
        )
        for pilot in pilots
        for target in args.targets
        for seed in args.seeds
    ]


def with_person(runs: list[RunConfig], clones: dict[str, str], args) -> pd.DataFrame:
    """Every copilot flown with the person on held-out episodes, one row each; the rows of
    ``with-person.csv`` in ``--out`` are read back rather than flown again."""
    path = args.out / "with-person.csv"
    records = pd.read_csv(path).to_dict("records") if path.exists() else []
    done = {(r["trained with"], float(r["target"]), int(r["seed"])): r for r in records}
    rows = []
    for run in runs:
        key = (label(run, clones), run.intervention.target_rate, run.seed)
        if key in done:
            rows.append(done[key])
            continue
        model = load_model(args.out / "copilots" / run.name)
        table = evaluate(
            person_batch(model, args.bias),
            PopulationPolicy.from_models([model]),
            args.eval_episodes,
        )
        rows.append(
            {
                "trained with": key[0],
                "target": key[1],
                "seed": key[2],
                "return": table["return"].mean(),
                "success": (table["outcome"] == "success").mean(),
                "crash": (table["outcome"] == "crash").mean(),
                "intervention_rate": table["intervention_rate"].mean(),
            }
        )
    results = pd.DataFrame(rows)
    write_atomic(path, lambda tmp: results.to_csv(tmp, index=False))
    return results


def same_rate(results: pd.DataFrame, clone_name: str = "clone") -> list[str]:
    """Each built-in pilot's copilots (per target, mean over seeds) beside the clone-trained
    curve of mean return against mean rate with the person, at the same rate (linear
    between its targets' points; outside its range, nothing)."""
    means = results.groupby(["trained with", "target"], sort=False)[
        ["return", "success", "intervention_rate"]
    ].mean()
    clone = means.loc[clone_name]
    low, high = clone["intervention_rate"].min(), clone["intervention_rate"].max()
    lines = []
    for (name, target), row in means.iterrows():
        if name.startswith("clone"):
            continue
        rate = row["intervention_rate"]
        at = interpolate_return(clone, rate)
        if np.isnan(at):
            verdict = f"outside the clone curve's rates ({low:.2f}-{high:.2f})"
        else:
            better = "above" if at > row["return"] else "not above"
            verdict = f"clone-trained at this rate {at:.1f} ({better})"
        lines.append(
            f"{name:8s} target {target:g}: rate {rate:.2f}, return {row['return']:.1f}; {verdict}"
        )
    return lines


if __name__ == "__main__":
    main()
