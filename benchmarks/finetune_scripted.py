"""Does learning during play help a person the copilot was not trained with? (issue 13)

Headless: the online learner of ``iasa play --learn``
(:class:`iasa.learning.online.OnlineLearner`, driven by
:func:`~iasa.learning.online.fly_episode`) assists a scripted "person" who is
none of the built-in pilots: Gymnasium's heuristic with a strong left bias
(each step, with probability ``--bias``, the side engine pushes toward -x).
Each copilot (pretrained with another pilot, e.g. ``noop``) flies
``--learn-episodes`` learning episodes with this person, then is evaluated
greedily, learning frozen, on ``--eval-episodes`` held-out episodes
(:data:`iasa.seeding.EVAL_SEED` + k), against the same copilot without
fine-tuning on the same episodes, and the person alone. Means over copilots
(seeds) with 95% bootstrap intervals over seeds (:func:`iasa.stats.bootstrap_ci`).

    iasa train --pilot noop --method penalty --penalty 0.5 --seeds 0-2 --steps 100000 \
        --out runs/noop
    python benchmarks/finetune_scripted.py --copilots runs/noop/*
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

from iasa.actions import compose, main_engine
from iasa.copilot_env import CopilotBatch
from iasa.interventions import InterventionConfig
from iasa.learning.online import OnlineConfig, OnlineLearner, fly_episode
from iasa.learning.policy import PopulationPolicy
from iasa.models import Model, load_model
from iasa.pilots import Pilot, heuristic_policy
from iasa.rollout import pilot_alone, run_episodes
from iasa.seeding import EVAL_SEED
from iasa.stats import bootstrap_ci

LEARN_SEED = 5_000_000  # learning episodes: disjoint from the evaluation's


class LeftBiasedPilot(Pilot):
    """The heuristic pilot whose side engine, with probability ``bias``, pushes toward -x."""

    name = "left-biased"

    def __init__(self, bias: float, num_envs: int = 1) -> None:
        super().__init__(num_envs)
        self.bias = bias

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        actions = heuristic_policy(observations)
        for row, index in enumerate(self._indices(indices)):
            if self.rngs[index].random() < self.bias:
                actions[row] = compose(int(main_engine(actions[row])), 0)
        return actions


def person_batch(model: Model | None, bias: float) -> CopilotBatch:
    intervention = InterventionConfig.pilot_alone() if model is None else model.run.intervention
    batch = CopilotBatch(1, LeftBiasedPilot(bias), intervention, adapt_penalty=False)
    if model is not None:
        batch.rule.set_penalty(model.penalty)  # frozen, as in play
    return batch


def evaluate(batch: CopilotBatch, policy, episodes: int) -> pd.DataFrame:
    return run_episodes(batch, policy, episodes, EVAL_SEED).episodes


def summary(table: pd.DataFrame) -> dict[str, float]:
    return {
        "return": float(table["return"].mean()),
        "success": float((table["outcome"] == "success").mean()),
        "intervention_rate": float(table["intervention_rate"].mean()),
    }


def fine_tune(model: Model, bias: float, episodes: int, ratio: float | None) -> OnlineLearner:
    batch = person_batch(model, bias)
    config = OnlineConfig(updates_per_step=ratio)
    learner = OnlineLearner(model, batch.rule, config, seed=model.run.seed)
    for k in range(episodes):
        fly_episode(batch, learner, LEARN_SEED + k, k)
    return learner


def interval(values: list[float]) -> str:
    low, high = bootstrap_ci(np.asarray(values))
    return f"{np.mean(values):7.1f} [{low:7.1f}, {high:7.1f}]"


def share_interval(values: list[float]) -> str:
    low, high = bootstrap_ci(np.asarray(values))
    return f"{np.mean(values):5.0%} [{low:4.0%}, {high:4.0%}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copilots", nargs="+", required=True, help="saved copilots (seeds)")
    parser.add_argument("--bias", type=float, default=0.5)
    parser.add_argument("--learn-episodes", type=int, default=30)
    parser.add_argument("--eval-episodes", type=int, default=30)
    parser.add_argument("--updates-per-step", type=float, default=None)
    args = parser.parse_args()

    alone = summary(evaluate(person_batch(None, args.bias), pilot_alone, args.eval_episodes))
    print(
        f"person alone (heuristic, left bias {args.bias}): return {alone['return']:.1f}, "
        f"success {alone['success']:.0%}, {args.eval_episodes} episodes"
    )
    rows = []
    for path in args.copilots:
        model = load_model(path)
        started = time.perf_counter()
        before = summary(
            evaluate(person_batch(model, args.bias), PopulationPolicy.from_models([model]),
                     args.eval_episodes)
        )  # fmt: skip
        learner = fine_tune(model, args.bias, args.learn_episodes, args.updates_per_step)
        after = summary(
            evaluate(person_batch(model, args.bias), learner.policy, args.eval_episodes)
        )
        seconds = time.perf_counter() - started
        rows.append({"copilot": model.name, "before": before, "after": after})
        print(
            f"{model.name}: return {before['return']:.1f} -> {after['return']:.1f}, success "
            f"{before['success']:.0%} -> {after['success']:.0%}, interventions "
            f"{before['intervention_rate']:.0%} -> {after['intervention_rate']:.0%} "
            f"({learner.updates} updates on {learner.transitions} transitions, {seconds:.0f} s)"
        )
    print(f"\nmean over {len(rows)} copilots [95% bootstrap CI over seeds]:")
    for name in ("before", "after"):
        returns = [r[name]["return"] for r in rows]
        success = [r[name]["success"] for r in rows]
        label = "without fine-tuning" if name == "before" else "fine-tuned, frozen"
        print(f"  {label:20s} return {interval(returns)}  success {share_interval(success)}")
    gains = [r["after"]["return"] - r["before"]["return"] for r in rows]
    success_gains = [r["after"]["success"] - r["before"]["success"] for r in rows]
    print(f"  {'paired difference':20s} return {interval(gains)}  success "
          f"{np.mean(success_gains):+.0%}")  # fmt: skip


if __name__ == "__main__":
    main()
