"""Population training on short runs: determinism, member independence, the four methods, runner."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

import iasa.interventions as interventions
import iasa.learning.callbacks as callbacks
import iasa.learning.policy as policy_module
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.learning.checkpoint import CANDIDATES, RECHECK_EPISODES, pick_near_target
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.ddqn import PopulationLearner
from iasa.learning.network import StackedMLP
from iasa.learning.population import (
    CURVE_COLUMNS,
    TrainResult,
    evaluate_members,
    train,
    train_population,
)
from iasa.learning.runner import balance_units, plan_units, train_runs
from iasa.models import load_model
from iasa.seeding import RECHECK_SEED, TRAINING_EVAL_SEED

DDQN = DDQNConfig(learning_starts=200, buffer_size=2000, target_update=300)
SHORT = DDQNConfig(learning_starts=100, buffer_size=2000, target_update=300)
# A member's weights equal its solo run's bit for bit (single-tensor Adam is
# elementwise in the same order whatever the stacked tensor's size).
WEIGHT_ATOL = 0.0


def copilot(
    method: str,
    seed: int = 0,
    steps: int = 800,
    ddqn: DDQNConfig = SHORT,
    pilot: str = "sensor",
    **params: Any,
) -> RunConfig:
    return RunConfig(
        pilot=pilot,
        intervention=InterventionConfig(method, **params),
        seed=seed,
        steps=steps,
        ddqn=ddqn,
    )


def assert_same_training(a: TrainResult, b: TrainResult, weight_atol: float = 0.0) -> None:
    pd.testing.assert_frame_equal(a.curve, b.curve)
    assert a.penalty == b.penalty
    assert a.state.keys() == b.state.keys()
    for name in a.state:
        if weight_atol:
            np.testing.assert_allclose(a.state[name], b.state[name], rtol=0, atol=weight_atol)
        else:
            np.testing.assert_array_equal(a.state[name], b.state[name])


@pytest.fixture(scope="module")
def penalty_runs() -> list[RunConfig]:
    """Three members: different seeds and different penalties."""
    return [
        copilot("penalty", seed=3, steps=1500, ddqn=DDQN, penalty=0.0),
        copilot("penalty", seed=1, steps=1500, ddqn=DDQN, penalty=0.5),
        copilot("penalty", seed=2, steps=1500, ddqn=DDQN, penalty=2.0),
    ]


@pytest.fixture(scope="module")
def penalty_population(penalty_runs: list[RunConfig]) -> list[TrainResult]:
    return train_population(penalty_runs)


# -- determinism and member independence -----------------------------------------
def test_same_runs_train_identically_twice(
    penalty_runs: list[RunConfig], penalty_population: list[TrainResult]
) -> None:
    again = train_population(penalty_runs)
    for first, second in zip(penalty_population, again, strict=True):
        assert_same_training(first, second)


def test_population_member_trains_like_its_solo_run(
    penalty_runs: list[RunConfig], penalty_population: list[TrainResult]
) -> None:
    solo = train(penalty_runs[1])
    assert_same_training(penalty_population[1], solo, weight_atol=WEIGHT_ATOL)
    # the neighbours really trained differently (other seed, other penalty)
    for other in (penalty_population[0], penalty_population[2]):
        assert not np.allclose(other.state["layers.0.weight"], solo.state["layers.0.weight"])
        assert not other.curve["return"].equals(solo.curve["return"])


def test_members_with_network_pilots_train_like_their_solo_runs() -> None:
    # two laggy members share one batched pilot (its forward sees two rows, a solo one)
    pilots = ("laggy", "optimal", "laggy", "noisy")
    runs = [copilot("penalty", s, 600, pilot=p, penalty=0.3) for s, p in enumerate(pilots)]
    population = train_population(runs)
    for run, result in zip(runs, population, strict=True):
        assert_same_training(result, train(run))


def test_training_curve_has_one_row_per_episode_with_the_penalised_return(
    penalty_runs: list[RunConfig], penalty_population: list[TrainResult]
) -> None:
    for run, result in zip(penalty_runs, penalty_population, strict=True):
        curve = result.curve
        assert list(curve.columns) == list(CURVE_COLUMNS)
        assert len(curve) >= 3
        assert list(curve["episode"]) == list(range(len(curve)))
        assert curve["step"].is_monotonic_increasing and curve["step"].iloc[-1] <= run.steps
        # consecutive episodes tile the training steps
        assert curve["step"].iloc[0] == curve["steps"].iloc[0]
        np.testing.assert_array_equal(np.diff(curve["step"]), curve["steps"].iloc[1:])
        assert set(curve["outcome"]) <= {"success", "off_pad", "crash", "timeout"}
        penalty = run.intervention.penalty
        assert (curve["penalty"] == penalty).all() and result.penalty == penalty
        np.testing.assert_allclose(
            curve["penalised_return"],
            curve["return"] - penalty * curve["interventions"],
            atol=1e-9,
        )
        np.testing.assert_allclose(
            curve["intervention_rate"], curve["interventions"] / curve["steps"], atol=1e-12
        )


def test_runs_that_cannot_share_a_population_are_refused() -> None:
    with pytest.raises(ConfigError, match="empty population"):
        train_population([])
    with pytest.raises(ConfigError, match="input size"):
        train_population([copilot("penalty", penalty=0.1), copilot("budget", budget=3)])
    with pytest.raises(ConfigError, match="same steps"):
        train_population([copilot("penalty", penalty=0.1), copilot("penalty", 1, 900, penalty=0.1)])


def test_periodic_evaluation_keeps_the_best_checkpoint() -> None:
    run = RunConfig(
        pilot="sensor",
        intervention=InterventionConfig("penalty", penalty=0.5),
        steps=600,
        ddqn=SHORT,
        eval_every=200,
        eval_episodes=2,
    )
    result = train(run)
    evaluations = result.evaluations
    assert list(evaluations["step"]) == [200, 400, 600]
    best = int(evaluations["penalised_return"].idxmax())
    assert best != len(evaluations) - 1  # here the best weights are not the final ones
    assert result.checkpoint == "evaluation"
    assert result.checkpoint_step == evaluations["step"][best]
    assert result.best_eval_penalised_return == evaluations["penalised_return"].max()
    # the kept weights score exactly the best evaluation on the same episodes
    network = StackedMLP.from_states([result.state])
    again = evaluate_members(network, [run], np.array([0.5]), 2, TRAINING_EVAL_SEED)
    kept = evaluations["penalised_return"][best]
    assert again["penalised_return"].mean() == pytest.approx(kept, abs=1e-9)


def test_adaptive_copilots_keep_the_best_second_look_and_train_like_solo(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(callbacks, "CANDIDATE_BAND", 1.0)  # every evaluation is a candidate
    runs = [
        RunConfig(
            pilot=pilot,
            intervention=InterventionConfig("adaptive", target_rate=0.3, dual="pid"),
            seed=seed,
            steps=1000,
            ddqn=SHORT,
            eval_every=200,
            eval_episodes=2,
        )
        for seed, pilot in ((0, "sensor"), (1, "noop"))
    ]
    population = train_population(runs)
    for run, result in zip(runs, population, strict=True):
        table = result.evaluations
        first, second = table[~table["recheck"]], table[table["recheck"]]
        assert list(first["step"]) == [200, 400, 600, 800, 1000]
        assert list(second["step"]) == list(first.nlargest(CANDIDATES, "return")["step"])
        chosen = pick_near_target(second["return"].to_numpy(), second["intervention_rate"], 0.3)
        assert result.checkpoint_step == second["step"].iloc[chosen]
        assert result.best_eval_penalised_return == second["penalised_return"].iloc[chosen]
        # the kept weights score as their second look on the same episodes
        network = StackedMLP.from_states([result.state])
        again = evaluate_members(
            network, [run], np.array([result.penalty]), RECHECK_EPISODES, RECHECK_SEED
        )
        assert again["return"].mean() == pytest.approx(second["return"].iloc[chosen], abs=1e-9)
        assert_same_training(result, train(run))  # the second look is per member too


def test_training_mean_keeps_the_weights_that_flew_the_best_window() -> None:
    # No epsilon decay horizon, so a shorter run of the same config is a prefix of this one.
    ddqn = replace(SHORT, exploration_fraction=0.0, checkpoint="training-mean", checkpoint_window=5)
    run = copilot("penalty", seed=3, steps=1500, ddqn=ddqn, penalty=0.5)
    result = train(run)
    means = result.curve["penalised_return"].rolling(5).mean()
    best = int(means.idxmax())
    assert best != len(means) - 1  # here the best window is not the last one
    kept_step = int(result.curve["step"][best])
    assert (result.checkpoint, result.checkpoint_step) == ("training-mean", kept_step)
    # the weights that acted on the window's last step: a run stopped just before it
    prefix = train(replace(run, steps=kept_step - 1, ddqn=replace(ddqn, checkpoint_window=0)))
    assert prefix.checkpoint == "final"
    for name in result.state:
        np.testing.assert_array_equal(result.state[name], prefix.state[name])


def test_a_run_with_too_few_episodes_keeps_its_final_weights() -> None:
    run = copilot("penalty", steps=300, ddqn=replace(SHORT, checkpoint_window=1000), penalty=0.5)
    result = train(run)
    assert (result.checkpoint, result.checkpoint_step) == ("final", 300)


# -- the adaptive method: lambda's dual step ----------------------------------------
def expected_lambdas(
    initial: float, target_rate: float, dual_lr: float, intervened: np.ndarray
) -> np.ndarray:
    """Lambda in force before each step's dual step (and, last, after the final one)."""
    lambdas = [initial]
    for flag in intervened:
        lambdas.append(max(0.0, lambdas[-1] - dual_lr * (target_rate - float(flag))))
    return np.array(lambdas)


def test_adaptive_lambda_takes_one_dual_step_per_step_after_the_update(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    intervened: list[np.ndarray] = []
    learned_with: list[tuple[int, np.ndarray]] = []
    step, update = CopilotBatch.step, PopulationLearner.update

    def spy_step(self: CopilotBatch, actions: np.ndarray) -> Any:
        out = step(self, actions)
        intervened.append(out[3]["intervened"].copy())
        return out

    def spy_update(self: PopulationLearner, batch: Any, penalty: Any) -> Any:
        learned_with.append((len(intervened) - 1, penalty.numpy().copy()))
        return update(self, batch, penalty)

    monkeypatch.setattr(CopilotBatch, "step", spy_step)
    monkeypatch.setattr(PopulationLearner, "update", spy_update)
    paper = "paper"  # the per-step rule (see test_dual.py for the others)
    growing = dict(target_rate=0.0, dual_lr=0.002, initial_penalty=0.5, dual=paper)  # grows
    shrinking = dict(target_rate=1.0, dual_lr=0.05, initial_penalty=1.0, dual=paper)  # shrinks
    runs = [copilot("adaptive", seed=0, **growing), copilot("adaptive", seed=1, **shrinking)]
    results = train_population(runs)

    flags = np.array(intervened, dtype=float)
    assert flags.shape == (800, 2)
    for member, params in enumerate((growing, shrinking)):
        lambdas = expected_lambdas(
            params["initial_penalty"], params["target_rate"], params["dual_lr"], flags[:, member]
        )
        result = results[member]
        assert result.penalty == pytest.approx(lambdas[-1], rel=1e-12, abs=1e-12)
        # each finished episode logs the lambda in force at its last step
        np.testing.assert_allclose(
            result.curve["penalty"], lambdas[result.curve["step"].to_numpy() - 1]
        )
        # each update learns with the lambda in force, before that step's dual step
        for index, penalty in learned_with:
            assert penalty[member] == np.float32(lambdas[index])
        # the curve's intervention counts agree with what the environment reported
        last = result.curve["step"].iloc[-1]
        assert result.curve["interventions"].sum() == flags[:last, member].sum()

    total = flags[:, 0].sum()  # finished episodes and the unfinished one
    assert total > 0
    assert results[0].penalty == pytest.approx(0.5 + 0.002 * total, rel=1e-12)
    assert results[0].curve["penalty"].is_monotonic_increasing
    assert results[0].curve["penalty"].iloc[-1] > 0.5
    # target rate 1: every step without an intervention lowers lambda, down to 0 and no further
    assert (flags[:, 1] == 0).sum() >= 1.0 / 0.05
    assert results[1].penalty == 0.0
    assert results[1].curve["penalty"].is_monotonic_decreasing
    assert results[1].curve["penalty"].min() >= 0.0


# -- the tolerance method: the shared cascade -----------------------------------------
def test_tolerance_copilot_acts_through_the_shared_cascade(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    assert policy_module.tolerance_action is interventions.tolerance_action
    alphas_seen: list[np.ndarray] = []

    def spy(q_values: np.ndarray, pilot_actions: np.ndarray, alpha: Any) -> np.ndarray:
        alphas_seen.append(np.asarray(alpha))
        return interventions.tolerance_action(q_values, pilot_actions, alpha)

    monkeypatch.setattr(policy_module, "tolerance_action", spy)
    runs = [copilot("tolerance", seed=0, alpha=1.0), copilot("tolerance", seed=1, alpha=0.0)]
    deferring, greedy = train_population(runs)

    assert len(alphas_seen) == 800  # one cascade call per step for all members
    assert all(np.array_equal(a, [1.0, 0.0]) for a in alphas_seen)
    # alpha = 1 accepts the pilot's action every time and does not explore: no intervention
    assert len(deferring.curve) > 0 and (deferring.curve["intervention_rate"] == 0).all()
    assert greedy.curve["intervention_rate"].mean() > 0.1
    assert deferring.penalty == greedy.penalty == 0.0


def test_tolerance_exploration_option_makes_alpha_one_explore() -> None:
    ddqn = DDQNConfig(learning_starts=100, buffer_size=2000, tolerance_exploration=True)
    result = train(copilot("tolerance", steps=400, ddqn=ddqn, alpha=1.0))
    assert result.curve["interventions"].sum() > 0  # epsilon-greedy: random actions


# -- the budget method ----------------------------------------------------------------
def test_budget_copilot_never_exceeds_its_budget_in_training() -> None:
    result = train(copilot("budget", budget=5))
    curve = result.curve
    assert len(curve) >= 3
    assert curve["interventions"].max() == 5  # it spends the budget ...
    assert (curve["interventions"] <= 5).all()  # ... and never more
    assert (curve["intervention_rate"] <= 5 / curve["steps"] + 1e-12).all()
    assert result.penalty == 1.0  # the default exhausted_penalty


# -- runner -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "runs",
    [
        [
            copilot("tolerance", 0, alpha=0.3),
            copilot("adaptive", 1, target_rate=0.2),
            copilot("penalty", 2, pilot="laggy", penalty=0.5),
        ],
        [
            copilot("budget", 3, budget=20),
            copilot("penalty", 4, penalty_range=(0.01, 10.0), relabel=True),
            copilot("penalty", 5, pilot="noisy", penalty_range=(0.1, 1.0)),
        ],
        [  # the random pad's state is one number longer: it fits beside them
            replace(copilot("penalty", 6, pilot="laggy", penalty=0.5), pad="random"),
            copilot("budget", 7, pilot="laggy", budget=20),
            replace(copilot("tolerance", 8, pilot="noisy", alpha=0.3), pad="random"),
            copilot("penalty", 9, pilot="noisy", penalty_range=(0.1, 1.0)),
        ],
    ],
    ids=["state-inputs", "one-more-input", "both-pads"],
)
def test_copilots_of_several_methods_share_a_population_and_train_like_solo(
    runs: list[RunConfig],
) -> None:
    runs = [replace(run, eval_every=400, eval_episodes=2) for run in runs]
    assert len({run.population_key() for run in runs}) == 1
    (unit,) = plan_units(runs, workers=1)
    assert sorted(r.name for r in unit) == sorted(r.name for r in runs)
    for run, member in zip(runs, train_population(runs), strict=True):
        solo = train(run)
        assert_same_training(member, solo)
        pd.testing.assert_frame_equal(member.evaluations, solo.evaluations)
        assert (member.checkpoint, member.checkpoint_step) == (
            solo.checkpoint,
            solo.checkpoint_step,
        )


def test_copilots_that_observe_different_inputs_are_not_mixed() -> None:
    budget, tolerance = copilot("budget", budget=3), copilot("tolerance", 1, alpha=0.3)
    assert len(plan_units([budget, tolerance], workers=1)) == 2
    with pytest.raises(ConfigError, match="inputs of one size"):
        CopilotBatch(2, "noop", [budget.intervention, tolerance.intervention])


def test_plan_units_puts_the_members_of_one_pilot_next_to_each_other() -> None:
    pilots = ["sensor", "laggy", "noop"]
    runs = [copilot("penalty", s, pilot=p, penalty=0.1) for s in range(3) for p in pilots]
    (unit,) = plan_units(runs, workers=1)  # seed by seed -> pilot by pilot, seeds in order
    assert [(r.pilot, r.seed) for r in unit] == [(p, s) for p in sorted(pilots) for s in range(3)]


def test_balance_units_cuts_where_the_busiest_worker_gains_counting_each_pieces_cost() -> None:
    big = [copilot("penalty", seed=s, penalty=0.1) for s in range(40)]
    small = [copilot("budget", seed=s, budget=3) for s in range(22)]
    units = balance_units([big, small], workers=2)
    # costs (overhead 6 + members): 46 and 28 whole; 34 (40) against 22 + 6 (28 + 12)
    assert [len(u) for u in units] == [34, 22, 6]
    assert units[2] + units[0] == big and units[1] == small  # the first of two equal cuts
    nine = big[:9]
    assert [len(u) for u in balance_units([nine], workers=2)] == [5, 4]  # 11 and 10, not 15
    assert balance_units([nine], workers=2, least_members=5) == [nine]  # no two pieces of 5
    assert balance_units([nine], workers=2, least_gain=0.3) == [nine]  # 15 -> 11 is 27%
    assert balance_units([nine], workers=1) == [nine]


def test_plan_units_splits_a_population_only_to_feed_every_worker() -> None:
    same = [copilot("penalty", seed=s, penalty=0.1) for s in range(5)]
    other = copilot("budget", budget=3)
    units = plan_units([other, *same], workers=2)
    assert units == [same, [other]]  # two units already: nothing is split, largest first
    units = plan_units(same, workers=2)
    assert units == [same[:3], same[3:]]
    assert plan_units(same, workers=8) == [[run] for run in same]  # cannot split further
    assert [len(u) for u in plan_units(same, workers=1, max_members=2)] == [2, 2, 1]
    assert plan_units([], workers=2) == []


def test_runner_gives_the_same_models_with_one_or_two_workers(tmp_path: Path) -> None:
    runs = [copilot("penalty", seed=s, steps=500, penalty=0.5) for s in (0, 1)]
    reports: list[tuple[int, dict[str, Any]]] = []
    two = train_runs(
        runs,
        tmp_path / "two",
        workers=2,
        tensorboard=False,
        progress=lambda u, i: reports.append((u, i)),
    )
    one = train_runs(runs, tmp_path / "one", workers=1, tensorboard=False)

    assert [r.run for r in two] == [r.run for r in one] == runs
    for a, b in zip(two, one, strict=True):
        # two workers: each member alone in its process; one worker: both together
        assert_same_training(a, b, weight_atol=WEIGHT_ATOL)
    assert {u for u, _ in reports} == {0, 1}  # both processes reported progress
    assert all(i["step"] <= 500 for _, i in reports) and max(i["step"] for _, i in reports) == 500

    for out, results in ((tmp_path / "two", two), (tmp_path / "one", one)):
        assert sorted(p.name for p in out.iterdir()) == sorted(r.name for r in runs)
        for result in results:
            folder = out / result.run.name
            for name in ("model.safetensors", "model.json", "training.csv", "evaluations.csv"):
                assert (folder / name).is_file()
            model = load_model(folder)
            assert model.run == result.run and model.penalty == result.penalty
            for name, value in result.state.items():
                np.testing.assert_array_equal(model.state[name], value)
            logged = pd.read_csv(folder / "training.csv")
            np.testing.assert_array_equal(logged["return"], result.curve["return"])
            np.testing.assert_array_equal(logged["step"], result.curve["step"])


def test_runner_refuses_the_same_run_twice(tmp_path: Path) -> None:
    run = copilot("penalty", penalty=0.5)
    with pytest.raises(ConfigError, match="listed twice: " + run.name):
        train_runs([run, copilot("penalty", penalty=0.1), run], tmp_path, workers=1)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("imports", "warned"),
    [
        ("import torch; torch.ones(8, 8) @ torch.ones(8, 8); import iasa", True),
        ("import torch, iasa; torch.ones(8, 8) @ torch.ones(8, 8)", False),
        ("import iasa, torch", False),
    ],
)
def test_iasa_warns_when_mkl_ran_before_it_could_make_it_reproducible(
    imports: str, warned: bool
) -> None:
    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    done = subprocess.run(
        [sys.executable, "-W", "always", "-c", imports],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert ("cannot take effect" in done.stderr) == warned
