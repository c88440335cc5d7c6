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

Each ``--setting`` is one :class:`~iasa.learning.online.OnlineConfig`, given as
``field=value,...`` (``default``: the defaults); every setting fine-tunes the
same copilots on the same episodes, so settings compare paired. ``--out``
writes the tidy table (one row per setting, copilot and phase).

    iasa train --pilot noop --method penalty --penalty 0.5 --seeds 0-2 --steps 100000 \
        --out runs/noop
    python benchmarks/finetune_scripted.py --copilots runs/noop/*
    python benchmarks/finetune_scripted.py --copilots runs/noop/* \
        --setting default --setting learning_rate=0.0001,epsilon=0.05
"""

from __future__ import annotations

import argparse
import time
from dataclasses import fields

import numpy as np
import pandas as pd

from iasa.actions import compose, main_engine
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.io import write_atomic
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
        "penalised_return": float(table["penalised_return"].mean()),
        "intervention_rate": float(table["intervention_rate"].mean()),
        "steps": float(table["steps"].mean()),
    }


def parse_setting(text: str) -> OnlineConfig:
    """``field=value,...`` (or ``default``) as an :class:`OnlineConfig`."""
    if text == "default":
        return OnlineConfig()
    known = {f.name for f in fields(OnlineConfig)}
    values: dict[str, float | int] = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        if name not in known or not value:
            raise ConfigError(
                f"setting: {item!r} is not field=value with a field of {sorted(known)}"
            )
        number = float(value)
        values[name] = int(number) if number.is_integer() and "." not in value else number
    return OnlineConfig(**values)


def fine_tune(model: Model, bias: float, episodes: int, config: OnlineConfig) -> OnlineLearner:
    batch = person_batch(model, bias)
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


def show(label: str, rows: list[dict]) -> None:
    returns = [r["return"] for r in rows]
    success = [r["success"] for r in rows]
    penalised = np.mean([r["penalised_return"] for r in rows])
    rate = np.mean([r["intervention_rate"] for r in rows])
    print(
        f"  {label:28s} return {interval(returns)}  success {share_interval(success)}  "
        f"penalised {penalised:7.1f}  interventions {rate:4.0%}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copilots", nargs="+", required=True, help="saved copilots (seeds)")
    parser.add_argument("--bias", type=float, default=0.5)
    parser.add_argument("--learn-episodes", type=int, default=30)
    parser.add_argument("--eval-episodes", type=int, default=30)
    parser.add_argument("--setting", action="append", help="OnlineConfig fields: a=1,b=2")
    parser.add_argument("--out", help="CSV of every setting, copilot and phase")
    args = parser.parse_args()
    settings = {text: parse_setting(text) for text in args.setting or ["default"]}

    alone = summary(evaluate(person_batch(None, args.bias), pilot_alone, args.eval_episodes))
    print(
        f"person alone (heuristic, left bias {args.bias}): return {alone['return']:.1f}, "
        f"success {alone['success']:.0%}, {args.eval_episodes} episodes"
    )
    models = [load_model(path) for path in args.copilots]
    rows = [{"setting": "", "copilot": "", "phase": "person alone", **alone}]
    for model in models:
        policy = PopulationPolicy.from_models([model])
        before = summary(evaluate(person_batch(model, args.bias), policy, args.eval_episodes))
        rows.append({"setting": "", "copilot": model.name, "phase": "without fine-tuning",
                     **before})  # fmt: skip
    for text, config in settings.items():
        print(f"\nsetting {text}:")
        for model in models:
            started = time.perf_counter()
            learner = fine_tune(model, args.bias, args.learn_episodes, config)
            after = summary(
                evaluate(person_batch(model, args.bias), learner.policy, args.eval_episodes)
            )
            rows.append({"setting": text, "copilot": model.name, "phase": "fine-tuned", **after})
            before = next(r for r in rows if r["copilot"] == model.name)
            print(
                f"  {model.name}: return {before['return']:.1f} -> {after['return']:.1f}, "
                f"success {before['success']:.0%} -> {after['success']:.0%}, interventions "
                f"{before['intervention_rate']:.0%} -> {after['intervention_rate']:.0%} "
                f"({learner.updates} updates on {learner.transitions} transitions, "
                f"{time.perf_counter() - started:.0f} s)"
            )
        if args.out:
            write_atomic(args.out, lambda path: pd.DataFrame(rows).to_csv(path, index=False))

    print(f"\nmean over {len(models)} copilots [95% bootstrap CI over seeds]:")
    show("person alone", [alone])
    unchanged = [r for r in rows if r["phase"] == "without fine-tuning"]
    show("without fine-tuning", unchanged)
    for text in settings:
        tuned = [r for r in rows if r["setting"] == text]
        show(f"fine-tuned: {text}", tuned)
        gains = [a["return"] - b["return"] for a, b in zip(tuned, unchanged, strict=True)]
        success = [a["success"] - b["success"] for a, b in zip(tuned, unchanged, strict=True)]
        print(f"  {'  paired difference':28s} return {interval(gains)}  "
              f"success {share_interval(success)}")  # fmt: skip


if __name__ == "__main__":
    main()
