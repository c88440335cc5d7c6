"""Periodic evaluation and checkpoints of SAC copilots, as the Double DQN trainer's."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import iasa.learning.callbacks as callbacks
from iasa.errors import ConfigError
from iasa.evaluation import evaluate_models
from iasa.interventions import InterventionConfig
from iasa.learning.callbacks import EvaluationCheckpoint
from iasa.learning.checkpoint import CANDIDATES, pick_near_target
from iasa.learning.config import RunConfig
from iasa.learning.runner import train_runs
from iasa.learning.sac import SACConfig
from iasa.learning.sac_training import SACTrainingLoop, train_sac_population
from iasa.models import load_model
from iasa.seeding import TRAINING_EVAL_SEED

TINY = SACConfig(hidden=(16, 16), batch_size=16, learning_starts=100, buffer_size=1000)
PENALTY = InterventionConfig("penalty", penalty=0.5)
ADAPTIVE = InterventionConfig("adaptive", target_rate=0.3, dual="paper", dual_lr=0.05)
EVAL = {"eval_every": 100, "eval_episodes": 2}


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def continuous_run(intervention: InterventionConfig, seed: int = 0) -> RunConfig:
    return RunConfig(
        "noop", intervention, seed=seed, steps=400, sac=TINY, actions="continuous", **EVAL
    )


def test_the_saved_weights_are_those_of_the_best_evaluation(tmp_path: Path) -> None:
    runs = [continuous_run(PENALTY), continuous_run(InterventionConfig("tolerance", alpha=0.3))]
    results = train_runs(runs, out=tmp_path, workers=1)
    for result in results:
        table = result.evaluations
        assert list(table["step"]) == [100, 200, 300, 400]
        best = table.loc[table["penalised_return"].idxmax()]  # the first of equals
        assert (result.checkpoint, result.checkpoint_step) == ("evaluation", best["step"])
        assert result.best_eval_penalised_return == best["penalised_return"]
        # the saved model, flown again on the same held-out episodes, scores as then
        model = load_model(tmp_path / result.run.name)
        again = evaluate_models([model], episodes=2, seed=TRAINING_EVAL_SEED).episodes
        assert again["penalised_return"].mean() == pytest.approx(best["penalised_return"])
        assert again["intervention_rate"].mean() == pytest.approx(best["intervention_rate"])
    assert len(set(results[0].evaluations["penalised_return"])) > 1  # a choice was made


@pytest.mark.parametrize("candidate_band", [0.05, 1.0])  # 1.0: every evaluation a candidate
def test_an_adaptive_copilot_keeps_its_best_evaluation_near_the_target(
    candidate_band: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(callbacks, "CANDIDATE_BAND", candidate_band)
    result = train_sac_population(TINY, [ADAPTIVE], [3], 400, pilot="noop", **EVAL)[0]
    table, target = result.evaluations, ADAPTIVE.target_rate
    first, second = table[~table["recheck"]], table[table["recheck"]]
    distance = (first["intervention_rate"] - target).abs()
    near = first[distance <= candidate_band]
    assert bool(len(second)) == (candidate_band == 1.0)  # here only the wide band has several
    if len(second):  # the candidates' second look decides
        assert list(second["step"]) == list(near.nlargest(CANDIDATES, "return")["step"])
        chosen = second["step"].iloc[
            pick_near_target(second["return"].to_numpy(), second["intervention_rate"], target)
        ]
    elif len(near):
        chosen = near["step"].iloc[0]
    else:
        chosen = first["step"].iloc[int(distance.to_numpy().argmin())]
    assert (result.checkpoint, result.checkpoint_step) == ("evaluation", chosen)


def test_evaluation_does_not_change_what_is_trained() -> None:
    members = [PENALTY, ADAPTIVE]
    plain = SACTrainingLoop(TINY, members, [0, 1], 300, pilot="noop")
    plain.run([])
    evaluated = SACTrainingLoop(TINY, members, [0, 1], 300, pilot="noop")
    checkpoint = EvaluationCheckpoint(100, 2, 2, np.array([np.nan, ADAPTIVE.target_rate]))
    evaluated.run([checkpoint])
    assert len(checkpoint.rows[0]) == 3
    assert plain.curves == evaluated.curves
    np.testing.assert_array_equal(plain.batch.rule.penalty, evaluated.batch.rule.penalty)
    for member in range(2):
        ours, theirs = plain.learner.member_state(member), evaluated.learner.member_state(member)
        for name, value in ours.items():
            np.testing.assert_array_equal(theirs[name], value, err_msg=name)


def test_a_member_with_evaluation_trains_and_is_evaluated_as_alone() -> None:
    members, seeds = [PENALTY, ADAPTIVE], [0, 1]
    together = train_sac_population(TINY, members, seeds, 300, pilot="noop", **EVAL)
    for index, (intervention, seed) in enumerate(zip(members, seeds, strict=True)):
        alone = train_sac_population(TINY, [intervention], [seed], 300, pilot="noop", **EVAL)[0]
        pd.testing.assert_frame_equal(alone.evaluations, together[index].evaluations)
        pd.testing.assert_frame_equal(alone.curve, together[index].curve)
        assert alone.checkpoint_step == together[index].checkpoint_step
        for name, value in alone.state.items():
            np.testing.assert_array_equal(together[index].state[name], value, err_msg=name)


def test_without_evaluation_or_before_the_first_the_final_weights_are_kept() -> None:
    late = train_sac_population(TINY, [PENALTY], [0], 150, pilot="noop", eval_every=200)[0]
    assert (late.checkpoint, late.checkpoint_step) == ("final", 150) and late.evaluations.empty
    run = RunConfig("noop", PENALTY, steps=150, sac=TINY, actions="continuous")
    (result,) = train_runs([run], out=None, workers=1)
    assert (result.checkpoint, result.checkpoint_step) == ("final", 150)
    assert result.evaluations.empty
    for name, value in late.state.items():  # the same final weights either way
        np.testing.assert_array_equal(result.state[name], value, err_msg=name)


def test_by_default_a_run_is_evaluated_as_a_double_dqn_one_and_final_keeps_the_last(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import iasa.learning.checkpoint as checkpoint

    monkeypatch.setattr(checkpoint, "CHECKPOINT_EVAL_EVERY", 100)
    monkeypatch.setattr(checkpoint, "CHECKPOINT_EVAL_EPISODES", 2)
    default = RunConfig("noop", ADAPTIVE, steps=300, sac=TINY, actions="continuous")
    final = RunConfig(
        "noop", ADAPTIVE, steps=300, sac=replace(TINY, checkpoint="final"), actions="continuous"
    )
    evaluated, last = train_runs([default, final], out=None, workers=1)
    assert evaluated.checkpoint == "evaluation"
    first = evaluated.evaluations[~evaluated.evaluations["recheck"]]
    assert list(first["step"]) == [100, 200, 300]
    assert (last.checkpoint, last.checkpoint_step) == ("final", 300) and last.evaluations.empty
    assert default.name != final.name  # the rule is part of the run's name
    with pytest.raises(ConfigError, match="checkpoint: 'best' is not allowed"):
        SACConfig(checkpoint="best")
