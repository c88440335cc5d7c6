"""Greedy evaluation of saved copilots and of pilots alone; summaries over seeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from iasa.actions import NUM_ACTIONS
from iasa.errors import ConfigError
from iasa.evaluation import (
    EVAL_SEED,
    GROUP_COLUMNS,
    SUMMARY_METRICS,
    evaluate_models,
    evaluate_pilot_alone,
    per_seed,
    summarize_over_seeds,
)
from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.models import Model, load_model, observation_layout, save_model
from iasa.rollout import EPISODE_COLUMNS
from iasa.schema import OUTCOMES
from iasa.stats import bootstrap_ci, interquartile_mean

CONFIG_COLUMNS = ("pilot", "trained_pilot", "method", "parameter", "value", "seed", "pad", "model")
HIDDEN = (16,)
SAME_EPISODE = ["episode", "episode_seed", "return", "steps", "outcome"]


def make_model(folder: Path, method: str, seed: int, lam: float, **params: float) -> Model:
    """An untrained copilot of the sensor pilot, saved and loaded back."""
    run = RunConfig(
        pilot="sensor",
        intervention=InterventionConfig(method, **params),
        seed=seed,
        steps=50,
        ddqn=DDQNConfig(hidden=HIDDEN),
    )
    inputs = len(observation_layout(run.pad, run.method))
    net = StackedMLP([inputs, *HIDDEN, NUM_ACTIONS], [seed])
    save_model(folder / run.name, run, net.member_state(0), lam)
    return load_model(folder / run.name)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Model]:
    folder = tmp_path_factory.mktemp("models")
    return {
        "penalty0": make_model(folder, "penalty", 0, 0.5, penalty=0.5),
        "penalty1": make_model(folder, "penalty", 1, 0.5, penalty=0.5),
        # lambda saved at 0.7; were it not frozen it would jump by 0.5 per intervention
        "adaptive": make_model(folder, "adaptive", 2, 0.7, target_rate=0.0, dual_lr=0.5),
        "deferring": make_model(folder, "tolerance", 3, 0.0, alpha=1.0),
    }


# -- evaluate_models ------------------------------------------------------------------
def test_one_row_per_episode_per_model_with_its_config_columns(models: dict[str, Model]) -> None:
    chosen = [models["penalty0"], models["penalty1"], models["adaptive"]]
    table = evaluate_models(chosen, episodes=3).episodes
    assert len(table) == 9
    assert set(EPISODE_COLUMNS) | set(CONFIG_COLUMNS) <= set(table.columns)
    for model in chosen:
        rows = table[table["model"] == str(model.path)]
        run = model.run
        assert list(rows["episode"]) == [0, 1, 2]
        assert list(rows["episode_seed"]) == [EVAL_SEED, EVAL_SEED + 1, EVAL_SEED + 2]
        assert (rows["pilot"] == "sensor").all() and (rows["trained_pilot"] == "sensor").all()
        assert (rows["method"] == run.method).all() and (rows["pad"] == "center").all()
        assert (rows["parameter"] == run.intervention.parameter_name).all()
        assert (rows["value"] == run.intervention.parameter).all()
        assert (rows["seed"] == run.seed).all()
        assert set(rows["outcome"]) <= set(OUTCOMES)


def test_episode_seeds_follow_the_given_first_seed(models: dict[str, Model]) -> None:
    table = evaluate_models([models["penalty0"]], episodes=2, seed=42).episodes
    assert list(table["episode_seed"]) == [42, 43]
    default = evaluate_models([models["penalty0"]], episodes=2).episodes
    assert not np.array_equal(table["return"], default["return"])


def test_results_do_not_depend_on_envs_per_model(models: dict[str, Model]) -> None:
    chosen = [models["penalty0"], models["penalty1"], models["adaptive"]]
    one = evaluate_models(chosen, episodes=5, envs_per_model=1).episodes
    four = evaluate_models(chosen, episodes=5, envs_per_model=4).episodes
    pd.testing.assert_frame_equal(one, four)


def test_a_model_scores_the_same_whatever_is_evaluated_beside_it(
    models: dict[str, Model],
) -> None:
    alone = evaluate_models([models["penalty1"]], episodes=3).episodes
    together = evaluate_models([models["penalty0"], models["penalty1"]], episodes=3).episodes
    beside = together[together["model"] == str(models["penalty1"].path)].reset_index(drop=True)
    pd.testing.assert_frame_equal(alone, beside)


def test_penalised_returns_use_the_saved_lambda_frozen(models: dict[str, Model]) -> None:
    table = evaluate_models([models["adaptive"], models["penalty0"]], episodes=4).episodes
    for key, lam in (("adaptive", 0.7), ("penalty0", 0.5)):
        rows = table[table["model"] == str(models[key].path)]
        assert (rows["penalty"] == lam).all()
        assert rows["interventions"].sum() > 0  # otherwise lambda would not matter
        np.testing.assert_allclose(
            rows["penalised_return"], rows["return"] - lam * rows["interventions"], atol=1e-9
        )


def test_return_is_the_task_return_summed_from_the_step_rewards(
    models: dict[str, Model],
) -> None:
    result = evaluate_models([models["penalty0"]], episodes=2, record_steps=True)
    task = result.steps.groupby("episode")["raw_reward"].sum()
    np.testing.assert_allclose(result.episodes["return"], task)
    assert "raw_return" not in result.episodes
    assert (result.episodes["penalised_return"] < result.episodes["return"]).all()


def test_a_deferring_tolerance_copilot_flies_the_same_episodes_as_its_pilot_alone(
    models: dict[str, Model],
) -> None:
    # alpha = 1: the cascade always accepts the pilot's action
    copilot = evaluate_models([models["deferring"]], episodes=4).episodes
    alone = evaluate_pilot_alone("sensor", episodes=4).episodes
    assert (copilot["interventions"] == 0).all()
    pd.testing.assert_frame_equal(copilot[SAME_EPISODE], alone[SAME_EPISODE])


def test_cross_evaluation_flies_with_the_given_pilot(models: dict[str, Model]) -> None:
    table = evaluate_models([models["deferring"]], episodes=4, pilot="noop").episodes
    assert (table["pilot"] == "noop").all() and (table["trained_pilot"] == "sensor").all()
    noop = evaluate_pilot_alone("noop", episodes=4).episodes
    sensor = evaluate_pilot_alone("sensor", episodes=4).episodes
    pd.testing.assert_frame_equal(table[SAME_EPISODE], noop[SAME_EPISODE])
    assert not table["return"].equals(sensor["return"])


def test_step_rows_add_up_to_the_episode_rows(models: dict[str, Model]) -> None:
    result = evaluate_models([models["penalty0"]], episodes=2, record_steps=True)
    steps, episodes = result.steps, result.episodes
    assert len(steps) == episodes["steps"].sum()
    per_episode = steps.groupby("episode").agg(
        intervened=("intervened", "sum"), raw=("raw_reward", "sum")
    )
    np.testing.assert_array_equal(per_episode["intervened"], episodes["interventions"])
    np.testing.assert_allclose(per_episode["raw"], episodes["return"])


def test_evaluating_a_pilot_model_as_a_copilot_is_refused(tmp_path: Path) -> None:
    run = RunConfig(pilot=None, intervention=None, steps=10, ddqn=DDQNConfig(hidden=HIDDEN))
    save_model(tmp_path / "p", run, StackedMLP([8, 16, 6], [0]).member_state(0), 0.0)
    with pytest.raises(ConfigError, match="a pilot, not a copilot"):
        evaluate_models([load_model(tmp_path / "p")], episodes=1)


# -- the pilot alone -----------------------------------------------------------------------
def test_pilot_alone_rows_have_method_none() -> None:
    table = evaluate_pilot_alone("sensor", episodes=3).episodes
    assert len(table) == 3
    assert list(table["episode_seed"]) == [EVAL_SEED + k for k in range(3)]
    assert (table["method"] == "none").all() and (table["trained_pilot"] == "none").all()
    assert (table["model"] == "none").all() and (table["seed"] == -1).all()
    assert (table["interventions"] == 0).all()
    np.testing.assert_array_equal(table["penalised_return"], table["return"])


def test_pilot_alone_does_not_depend_on_the_number_of_envs() -> None:
    one = evaluate_pilot_alone("sensor", episodes=5, envs=1).episodes
    eight = evaluate_pilot_alone("sensor", episodes=5, envs=8).episodes
    pd.testing.assert_frame_equal(one, eight)


# -- summaries -------------------------------------------------------------------------------
def episode_rows(method: str, value: float, seed: int, returns: list[float], outcomes: list[str]):
    return [
        {
            "pilot": "sensor",
            "trained_pilot": "sensor" if method != "none" else "none",
            "pad": "center",
            "method": method,
            "parameter": "penalty" if method != "none" else "none",
            "value": value,
            "seed": seed,
            "return": r,
            "intervention_rate": 0.1 * (seed + 1),
            "outcome": o,
        }
        for r, o in zip(returns, outcomes, strict=True)
    ]


def hand_made_table() -> pd.DataFrame:
    rows = (
        episode_rows("penalty", 0.5, 0, [10.0, 20.0], ["success", "crash"])  # 15, 0.5
        + episode_rows("penalty", 0.5, 1, [30.0, 50.0], ["success", "success"])  # 40, 1.0
        + episode_rows("penalty", 0.5, 2, [-5.0, 5.0], ["timeout", "off_pad"])  # 0, 0.0
        + episode_rows("none", np.nan, -1, [1.0, 2.0, 6.0], ["crash"] * 3)
    )
    return pd.DataFrame(rows)


def test_per_seed_means_each_copilots_episodes() -> None:
    seeds = per_seed(hand_made_table())
    penalty = seeds[seeds["method"] == "penalty"].set_index("seed")
    np.testing.assert_allclose(penalty["return"], [15.0, 40.0, 0.0])
    np.testing.assert_allclose(penalty["success"], [0.5, 1.0, 0.0])
    np.testing.assert_allclose(penalty["crash"], [0.5, 0.0, 0.0])
    np.testing.assert_allclose(penalty["off_pad"], [0.0, 0.0, 0.5])  # apart from crashes
    np.testing.assert_allclose(penalty["timeout"], [0.0, 0.0, 0.5])


def test_summary_over_seeds_gives_means_and_cis_around_them() -> None:
    summary = summarize_over_seeds(hand_made_table())
    assert len(summary) == 2  # the "none" setting (value NaN) is kept
    row = summary[summary["method"] == "penalty"].iloc[0]
    assert row["seeds"] == 3
    assert row["return"] == pytest.approx((15 + 40 + 0) / 3)
    assert row["success"] == pytest.approx(0.5)
    assert row["intervention_rate"] == pytest.approx(0.2)
    for metric in SUMMARY_METRICS:
        assert row[f"{metric}_low"] <= row[metric] <= row[f"{metric}_high"]
    assert row["return_low"] >= 0.0 and row["return_high"] <= 40.0  # within the seed means
    assert row["return_high"] - row["return_low"] > 0
    assert row["return_iqm"] == pytest.approx(interquartile_mean([15.0, 40.0, 0.0]))
    assert row["return_iqm_low"] <= row["return_iqm"] <= row["return_iqm_high"]
    none = summary[summary["method"] == "none"].iloc[0]
    assert none["seeds"] == 1 and none["return"] == pytest.approx(3.0)
    assert none["return_low"] == none["return_high"] == pytest.approx(3.0)  # one seed: no spread
    assert set(GROUP_COLUMNS) <= set(summary.columns)


def test_bootstrap_ci_on_tiny_arrays() -> None:
    assert bootstrap_ci(np.array([3.0, 3.0, 3.0])) == (3.0, 3.0)
    assert bootstrap_ci(np.array([4.2])) == (4.2, 4.2)
    low, high = bootstrap_ci(np.array([]))
    assert np.isnan(low) and np.isnan(high)
    # two values: resampled means are 0, 0.5 or 1, so the 95% interval spans [0, 1]
    assert bootstrap_ci(np.array([0.0, 1.0])) == (0.0, 1.0)


def test_interquartile_mean_drops_a_quarter_from_each_end() -> None:
    assert interquartile_mean(np.array([1.0, 2.0, 3.0, 100.0])) == pytest.approx(2.5)
    assert interquartile_mean(np.array([0.0, 10.0, 20.0])) == pytest.approx(10.0)  # n < 4: mean
    values = np.array([-500.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 900.0])
    assert interquartile_mean(values) == pytest.approx(3.5)


def test_bootstrap_ci_of_the_iqm_ignores_an_outlying_seed() -> None:
    values = np.append(np.arange(10.0, 29.0), 1000.0)  # 19 seeds near 20, one far off
    low, high = bootstrap_ci(values, statistic=interquartile_mean)
    assert 10.0 <= low < high <= 28.0
    assert bootstrap_ci(values)[1] > 100.0  # the mean's interval is pulled by the outlier
    assert np.isnan(bootstrap_ci(np.array([1.0, np.nan]))).all()  # unknown stays unknown


def test_bootstrap_ci_is_reproducible_and_widens_with_confidence() -> None:
    values = np.array([1.0, 4.0, 2.0, 8.0, 5.0, 7.0])
    assert bootstrap_ci(values) == bootstrap_ci(values)
    low80, high80 = bootstrap_ci(values, 0.8)
    low99, high99 = bootstrap_ci(values, 0.99)
    assert low99 <= low80 < values.mean() < high80 <= high99
    assert values.min() <= low99 and high99 <= values.max()
