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

Training is resumable: finished copilots in ``--out`` are read back.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from assistance_figure import interpolate_return
from finetune_scripted import LeftBiasedPilot, evaluate, interval, person_batch, share_interval

from iasa.cloning import CloneConfig, Demonstrations, best_clone, fidelity, save_clone
from iasa.copilot_env import CopilotBatch
from iasa.interventions import InterventionConfig
from iasa.lander import MAX_EPISODE_STEPS
from iasa.learning.config import RunConfig
from iasa.learning.policy import PopulationPolicy
from iasa.learning.runner import train_runs
from iasa.models import load_model
from iasa.rollout import run_episodes

DEMO_SEED = 7_000_000  # the person's solo episodes: disjoint from training and evaluation seeds
BUILT_IN = ("noop", "laggy", "noisy", "sensor")


def demonstrations(bias: float, episodes: int) -> Demonstrations:
    """The person's solo episodes, step by step (the state it saw and its action)."""
    batch = CopilotBatch(
        1, LeftBiasedPilot(bias), InterventionConfig.pilot_alone(), adapt_penalty=False
    )
    states, actions = [], []

    def alone(obs: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        states.append(batch.states[0].copy())
        actions.append(int(pilot_actions[0]))
        return pilot_actions

    table = run_episodes(batch, alone, episodes, DEMO_SEED).episodes.reset_index(drop=True)
    return Demonstrations(
        observations=np.asarray(states, dtype=np.float32),
        actions=np.asarray(actions, dtype=np.int64),
        episode=np.repeat(np.arange(len(table)), table["steps"].to_numpy()),
        episodes=table,
        pad="center",
        max_episode_steps=MAX_EPISODE_STEPS,
        sessions=[
            {"session": f"scripted left-biased heuristic, bias {bias}", "solo_episodes": episodes}
        ],
    )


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
    args = parser.parse_args()
    started = time.perf_counter()

    clone_path = args.out / "clone"
    demos = demonstrations(args.bias, args.demo_episodes)
    if not (clone_path / "model.json").exists():
        best, _ = best_clone(demos, CloneConfig(), seeds=[0, 1, 2])
        save_clone(clone_path, demos, best, "benchmarks/clone_copilot.py")
    clone = load_model(clone_path)
    spec = f"bc:{clone_path}"
    metrics = clone.meta["clone"]["metrics"]
    print(
        f"clone of {demos.episode_count} episodes ({len(demos.actions)} steps): held-out "
        f"accuracy {metrics['validation_accuracy']:.1%} (majority "
        f"{metrics['majority_accuracy']:.1%}), log-likelihood "
        f"{metrics['validation_log_likelihood']:.3f} "
        f"(uniform {metrics['uniform_log_likelihood']:.3f})"
    )
    print(fidelity(demos, spec).to_string(index=False))

    pilots = [spec, *args.pilots]
    runs = [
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
    train_runs(runs, args.out / "copilots", workers=args.workers, log=print)

    alone = evaluate(person_batch(None, args.bias), lambda o, p: p, args.eval_episodes)
    print(
        f"\nperson alone: return {alone['return'].mean():.1f}, success "
        f"{(alone['outcome'] == 'success').mean():.0%} ({args.eval_episodes} episodes)"
    )
    rows = []
    for run in runs:
        model = load_model(args.out / "copilots" / run.name)
        table = evaluate(
            person_batch(model, args.bias),
            PopulationPolicy.from_models([model]),
            args.eval_episodes,
        )
        rows.append(
            {
                "trained with": "clone" if run.pilot.startswith("bc:") else run.pilot,
                "target": run.intervention.target_rate,
                "seed": run.seed,
                "return": table["return"].mean(),
                "success": (table["outcome"] == "success").mean(),
                "crash": (table["outcome"] == "crash").mean(),
                "intervention_rate": table["intervention_rate"].mean(),
            }
        )
    results = pd.DataFrame(rows)
    results.to_csv(args.out / "with-person.csv", index=False)
    print(
        f"\nwith the person, {args.eval_episodes} held-out episodes each; mean over seeds [95% CI]"
    )
    for (name, target), group in results.groupby(["trained with", "target"], sort=False):
        print(
            f"  {name:8s} target {target:g}  return {interval(group['return'].tolist())}  "
            f"success {share_interval(group['success'].tolist())}  interventions "
            f"{share_interval(group['intervention_rate'].tolist())}"
        )
    if len(args.targets) > 1:
        print("\nat the same rate with the person (the clone-trained curve interpolated):")
        for line in same_rate(results):
            print(f"  {line}")
    print(f"({time.perf_counter() - started:.0f} s)")


def same_rate(results: pd.DataFrame) -> list[str]:
    """Each built-in pilot's copilots (per target, mean over seeds) beside the clone-trained
    curve of mean return against mean rate with the person, at the same rate (linear
    between its targets' points; outside its range, nothing)."""
    means = results.groupby(["trained with", "target"], sort=False)[
        ["return", "success", "intervention_rate"]
    ].mean()
    clone = means.loc["clone"]
    low, high = clone["intervention_rate"].min(), clone["intervention_rate"].max()
    lines = []
    for (name, target), row in means.iterrows():
        if name == "clone":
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
