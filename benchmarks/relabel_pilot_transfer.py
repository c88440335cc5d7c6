"""Copilots trained with one pilot, flown with others: does ``--relabel-pilot`` carry them?

A copilot trained with a noop pilot only ever sees the noop action in its
pilot-action input; the weights of the other five inputs keep their initial
values (:class:`iasa.learning.learning_terms.PilotRelabel`). This flies two sets
of copilots, trained alike but for ``--relabel-pilot``, with each built-in pilot
given and with the scripted person of ``finetune_scripted.py`` (the heuristic
with a strong left bias), on the same held-out episodes, and prints per pilot
the mean over copilots with its 95% bootstrap interval over seeds, and the
difference between the two sets, paired by seed.

    iasa train --pilot noop --method penalty --penalty 0.5 --seeds 0-11 --steps 100000 \\
        --out runs/plain
    iasa train --pilot noop --method penalty --penalty 0.5 --seeds 0-11 --steps 100000 \\
        --relabel-pilot --out runs/relabelled
    python benchmarks/relabel_pilot_transfer.py --plain runs/plain/* \\
        --relabelled runs/relabelled/* --pilots noop laggy noisy sensor --out t.csv
"""

from __future__ import annotations

import argparse

import pandas as pd
from finetune_scripted import evaluate, interval, person_batch, share_interval, summary

from iasa.evaluation import evaluate_models
from iasa.io import write_atomic
from iasa.learning.policy import PopulationPolicy
from iasa.models import Model, load_model

PERSON = "left-biased person"


def flown(models: list[Model], pilot: str, episodes: int, bias: float) -> list[dict]:
    """One summary per copilot, with ``pilot`` (or the scripted person)."""
    if pilot == PERSON:
        return [
            summary(evaluate(person_batch(m, bias), PopulationPolicy.from_models([m]), episodes))
            for m in models
        ]
    table = evaluate_models(models, episodes, pilot=pilot).episodes
    return [summary(table[table["model"] == str(m.path)]) for m in models]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plain", nargs="+", required=True, help="copilots without relabelling")
    parser.add_argument("--relabelled", nargs="+", required=True, help="the same, relabelled")
    parser.add_argument("--pilots", nargs="+", default=["noop", "laggy", "noisy", "sensor"])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--bias", type=float, default=0.5, help="the person's left bias")
    parser.add_argument("--out", help="CSV: one row per set, copilot and pilot")
    args = parser.parse_args()
    sets = {
        name: sorted((load_model(p) for p in paths), key=lambda m: m.run.seed)
        for name, paths in (("plain", args.plain), ("relabelled", args.relabelled))
    }
    seeds = {name: [m.run.seed for m in models] for name, models in sets.items()}
    if seeds["plain"] != seeds["relabelled"]:
        parser.error(f"the two sets must have the same seeds to be paired, not {seeds}")
    rows = []
    for pilot in [*args.pilots, PERSON]:
        for name, models in sets.items():
            results = flown(models, pilot, args.episodes, args.bias)
            for model, result in zip(models, results, strict=True):
                rows.append({"set": name, "copilot": model.name, "seed": model.run.seed,
                             "pilot": pilot, **result})  # fmt: skip
        table = pd.DataFrame(rows)
        if args.out:
            write_atomic(args.out, lambda path, t=table: t.to_csv(path, index=False))
        mine = table[table["pilot"] == pilot]
        print(f"\nwith {pilot} ({len(seeds['plain'])} copilots, {args.episodes} episodes each):")
        columns = {}
        for name in sets:
            part = mine[mine["set"] == name].sort_values("seed")
            columns[name] = part
            print(f"  {name:10s} return {interval(part['return'].to_numpy())}  success "
                  f"{share_interval(part['success'].to_numpy())}  interventions "
                  f"{part['intervention_rate'].mean():4.0%}")  # fmt: skip
        gain = columns["relabelled"]["return"].to_numpy() - columns["plain"]["return"].to_numpy()
        landed = (
            columns["relabelled"]["success"].to_numpy() - columns["plain"]["success"].to_numpy()
        )
        print(f"  {'paired':10s} return {interval(gain)}  success {share_interval(landed)}")


if __name__ == "__main__":
    main()
