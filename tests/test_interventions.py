"""The intervention rules as pure functions over arrays, and their config validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iasa.actions import compose, lateral_engine, main_engine
from iasa.copilot_env import CopilotLunarLander
from iasa.dual import dual_step
from iasa.errors import ConfigError
from iasa.interventions import (
    InterventionConfig,
    InterventionRule,
    decide,
    penalised_reward,
    settle_attempts,
    tolerance_action,
)

# Action index = 3 * main + lateral; main 0 off / 1 on, lateral 0 left / 1 off / 2 right.
# In the rows below the copilot's best action is 5 (main on, right) and the
# pilot plays 0 (main off, left), so the mixed candidates are
# (pilot main, best lateral) = 2 and (best main, pilot lateral) = 3.
PILOT, MIX_PILOT_MAIN, MIX_BEST_MAIN, BEST = 0, 2, 3, 5
ROW_PILOT_OK = [7.5, 0.0, 8.0, 9.0, 2.0, 10.0]
ROW_FIRST_MIX_OK = [0.0, 1.0, 8.0, 9.0, 2.0, 10.0]  # both mixes acceptable at alpha 0.3
ROW_SECOND_MIX_OK = [0.0, 1.0, 3.0, 9.0, 2.0, 10.0]
ROW_NONE_OK = [0.0, 1.0, 3.0, 4.0, 2.0, 10.0]


def tolerance_one(q: np.ndarray, pilot: int, alpha: float) -> int:
    """The cascade written out plainly for one row, as the reference states it."""
    shifted = [v - min(q) for v in q]
    best = int(np.argmax(shifted))
    candidates = [
        pilot,
        3 * (pilot // 3) + best % 3,
        3 * (best // 3) + pilot % 3,
    ]
    for a in candidates:
        if shifted[a] >= (1 - alpha) * max(shifted):
            return a
    return best


# -- tolerance cascade ---------------------------------------------------------
def test_tolerance_alpha_zero_always_returns_the_best_action() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 6))
    pilot = rng.integers(0, 6, size=200)
    np.testing.assert_array_equal(tolerance_action(q, pilot, 0.0), q.argmax(axis=1))


def test_tolerance_alpha_one_always_returns_the_pilot_action() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 6))
    pilot = q.argmin(axis=1)  # even the worst action is kept
    np.testing.assert_array_equal(tolerance_action(q, pilot, 1.0), pilot)


@pytest.mark.parametrize(
    ("row", "expected"),
    [
        (ROW_PILOT_OK, PILOT),
        (ROW_FIRST_MIX_OK, MIX_PILOT_MAIN),
        (ROW_SECOND_MIX_OK, MIX_BEST_MAIN),
        (ROW_NONE_OK, BEST),
    ],
    ids=["pilot-acceptable", "pilot-main-best-lateral", "best-main-pilot-lateral", "best"],
)
def test_tolerance_picks_the_first_acceptable_candidate(row: list[float], expected: int) -> None:
    # alpha = 0.3: acceptable means Q' >= 0.7 * 10 = 7.
    assert tolerance_action(np.array([row]), np.array([PILOT]), 0.3)[0] == expected


def test_tolerance_mixes_engines_when_the_pilot_fires_the_main_engine() -> None:
    # Pilot 3 (main on, left); best 2 (main off, right).
    # (pilot main, best lateral) = 5, (best main, pilot lateral) = 0.
    first_mix_ok = np.array([[0.0, 1.0, 10.0, 0.5, 2.0, 8.0]])
    second_mix_ok = np.array([[8.0, 1.0, 10.0, 0.5, 2.0, 3.0]])
    assert tolerance_action(first_mix_ok, np.array([3]), 0.3)[0] == 5
    assert tolerance_action(second_mix_ok, np.array([3]), 0.3)[0] == 0


def test_tolerance_shifts_q_values_by_their_minimum() -> None:
    # Unshifted, 100 >= 0.7 * 110 would accept the pilot; shifted, 0 < 7 does not.
    row = np.array([ROW_FIRST_MIX_OK]) + 100.0
    assert tolerance_action(row, np.array([PILOT]), 0.3)[0] == MIX_PILOT_MAIN
    negative = np.array([ROW_SECOND_MIX_OK]) - 50.0
    assert tolerance_action(negative, np.array([PILOT]), 0.3)[0] == MIX_BEST_MAIN


def test_tolerance_threshold_is_inclusive() -> None:
    row = np.array([[5.0, 0.0, 1.0, 1.0, 1.0, 10.0]])  # Q'(pilot) = 5 = (1 - 0.5) * 10
    assert tolerance_action(row, np.array([PILOT]), 0.5)[0] == PILOT
    assert tolerance_action(row, np.array([PILOT]), 0.49)[0] == BEST


def test_tolerance_on_a_batch_with_one_alpha_per_row() -> None:
    q = np.array([ROW_NONE_OK, ROW_NONE_OK, ROW_FIRST_MIX_OK, ROW_SECOND_MIX_OK, ROW_PILOT_OK])
    pilot = np.full(5, PILOT)
    alphas = np.array([0.0, 1.0, 0.3, 0.3, 0.3])
    expected = [BEST, PILOT, MIX_PILOT_MAIN, MIX_BEST_MAIN, PILOT]
    np.testing.assert_array_equal(tolerance_action(q, pilot, alphas), expected)


def test_tolerance_matches_the_plain_cascade_on_random_rows() -> None:
    rng = np.random.default_rng(2)
    q = rng.normal(size=(500, 6))
    pilot = rng.integers(0, 6, size=500)
    alphas = rng.uniform(0, 1, size=500)
    expected = [tolerance_one(q[i], int(pilot[i]), alphas[i]) for i in range(500)]
    chosen = tolerance_action(q, pilot, alphas)
    np.testing.assert_array_equal(chosen, expected)
    # Every choice that is neither the pilot's nor the best action mixes their engines.
    best = q.argmax(axis=1)
    mixed = np.flatnonzero((chosen != pilot) & (chosen != best))
    assert len(mixed) > 10
    for i in mixed:
        assert chosen[i] in (
            compose(main_engine(pilot[i]), lateral_engine(best[i])),
            compose(main_engine(best[i]), lateral_engine(pilot[i])),
        )


# -- decide, cost and dual step ------------------------------------------------
def test_decide_penalty_executes_the_copilot_and_charges_every_intervention() -> None:
    copilot, pilot = np.array([0, 1, 4]), np.array([0, 2, 1])
    for method in ("penalty", "adaptive"):
        decision = decide(copilot, pilot, method=method)
        np.testing.assert_array_equal(decision.executed, copilot)
        np.testing.assert_array_equal(decision.intervened, [False, True, True])
        np.testing.assert_array_equal(decision.charged, [False, True, True])


def test_decide_tolerance_executes_the_copilot_for_free() -> None:
    decision = decide(np.array([0, 1]), np.array([0, 2]), method="tolerance")
    np.testing.assert_array_equal(decision.executed, [0, 1])
    np.testing.assert_array_equal(decision.intervened, [False, True])
    np.testing.assert_array_equal(decision.charged, [False, False])


def test_decide_budget_executes_the_pilot_once_the_budget_is_spent() -> None:
    copilot = np.array([0, 0, 0, 2])
    pilot = np.array([1, 1, 1, 2])
    budget_left = np.array([2, 1, 0, 0])
    decision = decide(copilot, pilot, budget_left, method="budget")
    np.testing.assert_array_equal(decision.executed, [0, 0, 1, 2])
    np.testing.assert_array_equal(decision.intervened, [True, True, False, False])
    # Spending the last unit (budget_left 1) is free; an attempt at 0 is charged;
    # agreeing with the pilot at 0 is not.
    np.testing.assert_array_equal(decision.charged, [False, False, True, False])


@pytest.mark.parametrize("method", ["tolerance", "budget", "penalty", "adaptive"])
def test_one_method_name_settles_as_one_name_per_environment(method: str) -> None:
    rng = np.random.default_rng(0)
    attempted = rng.random(200) < 0.5
    budget_left = rng.integers(-1, 3, 200)
    intervened, charged = settle_attempts(attempted, budget_left, method)
    each_intervened, each_charged = settle_attempts(attempted, budget_left, np.full(200, method))
    np.testing.assert_array_equal(intervened, each_intervened)
    np.testing.assert_array_equal(charged, each_charged)
    charged[:] = ~charged  # two arrays, not one seen twice
    np.testing.assert_array_equal(intervened, each_intervened)


def test_penalised_reward_subtracts_the_penalty_where_charged() -> None:
    reward = penalised_reward(np.array([0.5, 0.5, -1.0]), np.array([True, False, True]), 0.2)
    np.testing.assert_allclose(reward, [0.3, 0.5, -1.2])


def test_dual_step_moves_lambda_toward_the_target_rate_and_stops_at_zero() -> None:
    # lambda <- max(0, lambda - lr * (c - I)) with lr = 0.1, c = 0.25.
    assert dual_step(0.3, 0.25, 0.1, np.array(True)) == pytest.approx(0.375)
    assert dual_step(0.3, 0.25, 0.1, np.array(False)) == pytest.approx(0.275)
    assert dual_step(0.01, 0.25, 0.1, np.array(False)) == 0.0
    np.testing.assert_allclose(
        dual_step(np.array([0.3, 0.0]), 0.25, 0.1, np.array([True, False])), [0.375, 0.0]
    )


# -- the per-environment rule --------------------------------------------------
def test_rule_spends_budget_per_environment_and_refills_at_reset() -> None:
    rule = InterventionRule(InterventionConfig("budget", budget=2), num_envs=2)
    np.testing.assert_allclose(rule.budget_fraction(), [1.0, 1.0])
    rule.apply(np.array([0, 1]), np.array([1, 1]))
    np.testing.assert_array_equal(rule.budget_left, [1, 2])
    np.testing.assert_allclose(rule.budget_fraction(), [0.5, 1.0])
    rule.apply(np.array([0, 0]), np.array([1, 1]))
    rule.apply(np.array([0, 0]), np.array([1, 1]))
    np.testing.assert_array_equal(rule.budget_left, [0, 0])  # never below zero
    rule.reset(0)
    np.testing.assert_array_equal(rule.budget_left, [2, 0])


def test_rule_budget_fraction_is_zero_for_a_zero_budget() -> None:
    rule = InterventionRule(InterventionConfig("budget", budget=0))
    np.testing.assert_array_equal(rule.budget_fraction(), [0.0])


def test_rule_initial_lambda_per_method() -> None:
    assert InterventionRule(InterventionConfig("penalty", penalty=0.4)).penalty[0] == 0.4
    adaptive = InterventionConfig("adaptive", target_rate=0.2, initial_penalty=0.7)
    assert InterventionRule(adaptive).penalty[0] == 0.7
    budget = InterventionConfig("budget", budget=3, exhausted_penalty=2.0)
    assert InterventionRule(budget).penalty[0] == 2.0
    assert InterventionRule(InterventionConfig("tolerance", alpha=0.5)).penalty[0] == 0.0


def test_rule_lambda_is_settable_and_a_seeded_reset_restarts_from_the_set_value() -> None:
    config = InterventionConfig("adaptive", target_rate=0.0, dual_lr=0.5, dual="paper")
    rule = InterventionRule(config, 2)
    rule.set_penalty([2.0, 3.0])
    rule.adapt(np.array([False, False]))  # target 0, no intervention: no change
    np.testing.assert_allclose(rule.penalty, [2.0, 3.0])
    rule.adapt(np.array([True, False]))
    np.testing.assert_allclose(rule.penalty, [2.5, 3.0])
    rule.reset(0)  # unseeded: lambda persists
    np.testing.assert_allclose(rule.penalty, [2.5, 3.0])
    rule.reset(0, restart_penalty=True)
    np.testing.assert_allclose(rule.penalty, [2.0, 3.0])


def test_rule_adapt_leaves_lambda_alone_for_other_methods() -> None:
    rule = InterventionRule(InterventionConfig("penalty", penalty=0.4))
    rule.adapt(np.array([True]))
    assert rule.penalty[0] == 0.4


def test_rule_apply_leaves_idle_environments_budget_and_flags_alone() -> None:
    configs = [InterventionConfig("budget", budget=b) for b in (1, 1, 0, 0)]
    rule = InterventionRule(configs, num_envs=4)
    active = np.array([True, False, True, False])
    decision = rule.apply(np.zeros(4, dtype=np.int64), np.ones(4, dtype=np.int64), active)
    np.testing.assert_array_equal(decision.intervened, [True, False, False, False])
    np.testing.assert_array_equal(decision.charged, [False, False, True, False])
    np.testing.assert_array_equal(rule.budget_left, [0, 1, 0, 0])


def test_rule_adapt_does_not_move_the_lambda_of_idle_environments() -> None:
    config = InterventionConfig("adaptive", target_rate=0.0, dual_lr=0.5, dual="paper")
    rule = InterventionRule(config, 2)
    rule.adapt(np.array([True, True]), active=np.array([True, False]))
    np.testing.assert_allclose(rule.penalty, [1.5, 1.0])
    rule.adapt(np.array([True, True]))  # no mask: both move, from where they are
    np.testing.assert_allclose(rule.penalty, [2.0, 1.5])


def test_the_pilot_alone_is_one_config_that_never_charges() -> None:
    config = InterventionConfig.pilot_alone()
    assert config == InterventionConfig.pilot_alone()
    rule = InterventionRule(config, 2)
    decision = rule.apply(np.array([0, 3]), np.array([0, 3]))  # the copilot agrees
    np.testing.assert_array_equal(decision.intervened, [False, False])
    np.testing.assert_array_equal(decision.charged, [False, False])
    np.testing.assert_array_equal(rule.penalty, [0.0, 0.0])
    rule.adapt(np.array([True, True]))
    np.testing.assert_array_equal(rule.penalty, [0.0, 0.0])  # and lambda never moves


# -- config validation ---------------------------------------------------------
BAD_CONFIGS = [
    ({"method": "shouting"}, ["method", "shouting", "tolerance", "budget"]),
    ({"method": "budget", "budget": -1}, ["budget", "-1"]),
    ({"method": "budget", "budget": 2.5}, ["budget", "2.5", "whole number"]),
    ({"method": "budget", "budget": "5"}, ["budget", "'5'", "number"]),
    ({"method": "budget", "budget": 5, "exhausted_penalty": -1.0}, ["exhausted_penalty", "-1.0"]),
    ({"method": "penalty", "penalty": -0.5}, ["penalty", "-0.5"]),
    ({"method": "penalty", "penalty": math.nan}, ["penalty", "nan"]),
    ({"method": "adaptive", "target_rate": 1.5}, ["target_rate", "1.5", "[0.0, 1.0]"]),
    ({"method": "adaptive", "target_rate": -0.1}, ["target_rate", "-0.1"]),
    ({"method": "adaptive", "target_rate": 0.5, "dual_lr": -1.0}, ["dual_lr", "-1.0"]),
    ({"method": "adaptive", "target_rate": 0.5, "initial_penalty": -2.0}, ["initial_penalty"]),
    ({"method": "tolerance", "alpha": 1.2}, ["alpha", "1.2", "[0.0, 1.0]"]),
    ({"method": "tolerance", "alpha": -0.2}, ["alpha", "-0.2"]),
    ({"method": "tolerance", "alpha": True}, ["alpha", "True"]),
    ({"method": "tolerance"}, ["alpha", "missing", "tolerance"]),
    ({"method": "budget"}, ["budget", "missing", "'budget'"]),
    ({"method": "penalty"}, ["penalty", "missing", "'penalty'"]),
    ({"method": "adaptive"}, ["target_rate", "missing", "'adaptive'"]),
    ({"method": "penalty", "penalty": 0.1, "budget": 5}, ["budget", "5", "penalty"]),
    ({"method": "tolerance", "alpha": 0.5, "dual_lr": 0.1}, ["dual_lr", "0.1", "tolerance"]),
    ({"method": "budget", "budget": 5, "target_rate": 0.5}, ["target_rate", "0.5", "budget"]),
]


@pytest.mark.parametrize(("kwargs", "words"), BAD_CONFIGS)
def test_intervention_config_rejects_bad_arguments_naming_them(
    kwargs: dict[str, object], words: list[str]
) -> None:
    with pytest.raises(ConfigError) as raised:
        InterventionConfig(**kwargs)
    for word in words:
        assert word in str(raised.value)


@pytest.mark.parametrize(("kwargs", "words"), BAD_CONFIGS)
def test_copilot_env_rejects_bad_intervention_arguments_naming_them(
    kwargs: dict[str, object], words: list[str]
) -> None:
    with pytest.raises(ConfigError) as raised:
        CopilotLunarLander(pilot="noop", **kwargs)
    for word in words:
        assert word in str(raised.value)


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"pilot": "drunk"}, ["pilot", "drunk", "laggy"]),
        ({"pad": "left"}, ["pad", "left", "center", "random"]),
        ({"pilot": "noop", "gravity": 3}, ["gravity"]),
        ({"pilot": "laggy", "pilot_params": {"lag": 0.5}}, ["lag", "laggy"]),
    ],
)
def test_copilot_env_rejects_unknown_pilot_pad_and_arguments(
    kwargs: dict[str, object], words: list[str]
) -> None:
    with pytest.raises(ConfigError) as raised:
        CopilotLunarLander(method="penalty", penalty=0.1, **kwargs)
    for word in words:
        assert word in str(raised.value)


def test_config_errors_are_value_errors() -> None:
    assert issubclass(ConfigError, ValueError)


def test_config_fills_defaults_and_round_trips_through_a_dict() -> None:
    config = InterventionConfig("adaptive", target_rate=0.3)
    assert config.dual_lr == 0.01
    assert config.initial_penalty == 1.0
    assert config.parameter_name == "target_rate"
    assert config.parameter == 0.3
    assert InterventionConfig.from_dict(config.to_dict()) == config
    budget = InterventionConfig("budget", budget=5.0)
    assert budget.budget == 5
    assert isinstance(budget.budget, int)
    assert budget.exhausted_penalty == 1.0


def test_config_from_dict_rejects_unknown_keys() -> None:
    with pytest.raises(ConfigError, match="lambda"):
        InterventionConfig.from_dict({"method": "penalty", "penalty": 0.1, "lambda": 1})


@pytest.mark.parametrize(
    "configs",
    [
        [
            InterventionConfig("penalty", penalty=0.5),
            InterventionConfig("adaptive", target_rate=0.2),
            InterventionConfig("tolerance", alpha=0.3),
        ],
        [
            InterventionConfig("budget", budget=2),
            InterventionConfig("penalty", penalty_range=(0.1, 10.0)),
        ],
    ],
)
def test_a_rule_over_several_methods_treats_each_environment_by_its_own(
    configs: list[InterventionConfig],
) -> None:
    mixed = InterventionRule(configs, len(configs))
    alone = [InterventionRule(config, 1) for config in configs]
    assert mixed.method == "mixed" and not mixed.conditioned
    rng = np.random.default_rng(0)
    for _ in range(6):  # a budget runs out on the way
        copilot = rng.integers(0, 6, len(configs))
        pilot = rng.integers(0, 6, len(configs))
        decision = mixed.apply(copilot, pilot)
        mixed.adapt(decision.intervened)
        for i, rule in enumerate(alone):
            own = rule.apply(copilot[i : i + 1], pilot[i : i + 1])
            rule.adapt(own.intervened)
            for field in ("executed", "intervened", "charged"):
                assert getattr(decision, field)[i] == getattr(own, field)[0]
            assert mixed.budget_left[i] == rule.budget_left[0]
            assert mixed.penalty[i] == rule.penalty[0]  # only an adaptive one moves
        for i in range(len(configs)):
            mixed.end_episode(i, 3, 10)
            alone[i].end_episode(0, 3, 10)
            assert mixed.penalty[i] == alone[i].penalty[0]
    for i, config in enumerate(configs):  # lambda moved only where the method is adaptive
        moved = mixed.penalty[i] != InterventionRule.initial_penalty(config)
        assert moved == (config.method == "adaptive")


def test_a_rule_says_whose_copilot_observes_one_number_more() -> None:
    configs = [
        InterventionConfig("budget", budget=2),
        InterventionConfig("penalty", penalty=1),
        InterventionConfig("penalty", penalty_range=(0.1, 10.0)),
    ]
    assert InterventionRule(configs, 3).has_extra.tolist() == [True, False, True]
