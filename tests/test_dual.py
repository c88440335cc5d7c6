"""The adaptive method's dual rules on hand-made intervention sequences, and in training."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import iasa.learning.checkpoint as checkpoint
import iasa.learning.population as population
from iasa.dual import PENALTY_CAP, PID_DELAY, PID_EMA, PID_KD, PID_KP, WINDOW, DualState
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig, InterventionRule
from iasa.learning.checkpoint import BAND
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.policy import greedy_actions
from iasa.learning.population import train_population


class Owner:
    """Lambda and its dual rule, as InterventionRule holds them (lambda is the owner's)."""

    def __init__(self, dual: DualState, start: float) -> None:
        self.dual, self.penalty = dual, np.array([start])

    def on_step(self, executed: np.ndarray, greedy: np.ndarray, settled: bool) -> None:
        self.penalty = self.dual.on_step(self.penalty, executed, greedy, settled)

    def on_episode(self, index: int, greedy_interventions: int, steps: int, settled: bool) -> None:
        moved = self.dual.on_episode(self.penalty, index, greedy_interventions, steps, settled)
        self.penalty[index] = moved


def state(rule: str, target: float = 0.2, lr: float = 0.1, start: float = 1.0) -> Owner:
    return Owner(DualState(rule, np.array([target]), np.array([lr]), np.array([start])), start)


def test_paper_rule_steps_on_every_executed_intervention_exploration_included() -> None:
    dual = state("paper")
    dual.on_step(np.array([True]), np.array([False]), settled=False)
    assert dual.penalty[0] == pytest.approx(1.0 + 0.1 * 0.8)
    dual.on_step(np.array([False]), np.array([True]), settled=True)
    assert dual.penalty[0] == pytest.approx(1.0 + 0.08 - 0.02)
    dual.on_episode(0, greedy_interventions=100, steps=100, settled=True)  # no episode step
    assert dual.penalty[0] == pytest.approx(1.06)


def test_greedy_rule_ignores_exploration_and_steps_only_once_settled() -> None:
    dual = state("greedy")
    for _ in range(50):  # exploring: random actions intervene, epsilon not at its floor
        dual.on_step(np.array([True]), np.array([True]), settled=False)
    assert dual.penalty[0] == 1.0
    dual.on_step(np.array([True]), np.array([False]), settled=True)  # a random intervention
    assert dual.penalty[0] == pytest.approx(1.0 - 0.1 * 0.2)
    dual.on_step(np.array([False]), np.array([True]), settled=True)  # greedy would intervene
    assert dual.penalty[0] == pytest.approx(1.0 - 0.02 + 0.08)


def test_window_rule_steps_on_the_mean_excess_of_recent_episodes() -> None:
    dual = state("window", target=0.2, lr=0.01)
    dual.on_episode(0, greedy_interventions=50, steps=100, settled=True)  # excess 30
    assert dual.penalty[0] == pytest.approx(1.0 + 0.01 * 30)
    dual.on_episode(0, greedy_interventions=0, steps=50, settled=True)  # excess -10, mean 10
    assert dual.penalty[0] == pytest.approx(1.3 + 0.01 * 10)
    dual.on_episode(0, greedy_interventions=90, steps=100, settled=False)  # not settled
    assert dual.penalty[0] == pytest.approx(1.4)
    dual.on_step(np.array([True]), np.array([True]), settled=True)  # steps do nothing
    assert dual.penalty[0] == pytest.approx(1.4)
    window, expected = [30.0, -10.0], 1.4
    for excess in [0.0] * WINDOW + [-20.0]:  # only the last WINDOW episodes count
        dual.on_episode(0, greedy_interventions=int(20 + excess), steps=100, settled=True)
        window = [*window, excess][-WINDOW:]
        expected += 0.01 * np.mean(window)
        assert dual.penalty[0] == pytest.approx(expected, rel=1e-12)
    assert list(dual.dual.excess[0]) == [0.0] * (WINDOW - 1) + [-20.0]
    for _ in range(1000):  # never below zero
        dual.on_episode(0, greedy_interventions=0, steps=100, settled=True)
    assert dual.penalty[0] == 0.0


def test_pid_rule_follows_omnisafe_on_episode_costs_and_is_capped() -> None:
    dual = state("pid", target=0.1, lr=0.01, start=0.5)
    episodes = [(30, 100), (5, 100), (40, 200), (0, 80)]
    integral, delta_p, cost_d, history = 0.5, 0.0, 0.0, []
    for interventions, steps in episodes:
        dual.on_episode(0, interventions, steps, settled=True)
        excess = interventions - 0.1 * steps
        integral = max(0.0, integral + 0.01 * excess)
        delta_p = PID_EMA * delta_p + (1 - PID_EMA) * excess
        cost_d = PID_EMA * cost_d + (1 - PID_EMA) * interventions
        derivative = max(0.0, cost_d - history[-PID_DELAY:][0]) if history else 0.0
        history.append(cost_d)
        expected = min(max(0.0, PID_KP * delta_p + integral + PID_KD * derivative), PENALTY_CAP)
        assert dual.penalty[0] == pytest.approx(expected, rel=1e-12)
    for _ in range(10_000):
        dual.on_episode(0, greedy_interventions=1000, steps=1000, settled=True)
    assert dual.penalty[0] == PENALTY_CAP


def test_a_seeded_reset_restarts_the_rule_state() -> None:
    rule = InterventionRule(InterventionConfig("adaptive", target_rate=0.1, dual="pid"))
    rule.end_episode(0, 90, 100)
    assert rule.penalty[0] > 1.0
    rule.reset(0, restart_penalty=True)
    assert rule.penalty[0] == 1.0 and rule.dual.integral[0] == 1.0
    assert len(rule.dual.cost_history[0]) == 0


def test_dual_rule_is_validated_and_belongs_to_adaptive_only() -> None:
    with pytest.raises(ConfigError, match="dual: 'fast' is not allowed"):
        InterventionConfig("adaptive", target_rate=0.1, dual="fast")
    with pytest.raises(ConfigError, match="only adaptive"):
        InterventionConfig("penalty", penalty=0.1, dual="pid")
    recorded = {"method": "adaptive", "target_rate": 0.1}  # a sidecar from before the choice
    assert InterventionConfig.from_dict(recorded).dual == "paper"


@pytest.mark.parametrize("dual", ["greedy", "window", "pid"])
def test_exploration_does_not_move_lambda_in_training(dual: str) -> None:
    """Epsilon never reaches its floor: the new rules leave lambda alone, the paper's does not."""
    ddqn = DDQNConfig(learning_starts=50, buffer_size=500, exploration_fraction=1.0)
    results = [
        train_population(
            [
                RunConfig(
                    pilot="noop",
                    intervention=InterventionConfig("adaptive", target_rate=0.05, dual=rule),
                    steps=400,
                    ddqn=ddqn,
                )
            ]
        )[0]
        for rule in (dual, "paper")
    ]
    assert (results[0].curve["penalty"] == 1.0).all()
    assert results[1].curve["penalty"].iloc[-1] > 1.5  # random actions intervene on most steps


def test_greedy_rate_counts_what_the_greedy_choice_would_do(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Epsilon 1 throughout: executed actions are random, the greedy choice is logged apart."""
    chosen: list[int] = []

    def spy(q: np.ndarray, pilot_actions: np.ndarray, alpha: np.ndarray | None = None) -> Any:
        actions = greedy_actions(q, pilot_actions, alpha)
        chosen.append(int(actions[0]))
        return actions

    monkeypatch.setattr(population, "greedy_actions", spy)
    ddqn = DDQNConfig(learning_starts=10_000, epsilon_start=1.0, epsilon_end=1.0)
    run = RunConfig(
        pilot="noop",  # always action 1
        intervention=InterventionConfig("penalty", penalty=0.1),
        steps=600,
        ddqn=ddqn,
    )
    curve = train_population([run])[0].curve
    assert curve["intervention_rate"].mean() == pytest.approx(5 / 6, abs=0.06)
    ends = curve["step"].to_numpy()
    starts = np.concatenate([[0], ends[:-1]])
    would = np.array(chosen) != 1
    expected = [would[a:b].mean() for a, b in zip(starts, ends, strict=True)]
    np.testing.assert_allclose(curve["greedy_rate"], expected)


def test_adaptive_kept_by_evaluation_has_the_best_return_among_evaluations_near_the_target(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(checkpoint, "CHECKPOINT_EVAL_EVERY", 500)
    monkeypatch.setattr(checkpoint, "CHECKPOINT_EVAL_EPISODES", 2)
    ddqn = DDQNConfig(learning_starts=100, buffer_size=1000, adaptive_checkpoint="evaluation")
    runs = [
        RunConfig(
            pilot="noop",
            intervention=InterventionConfig("adaptive", target_rate=target, dual="greedy"),
            seed=seed,
            steps=3000,
            ddqn=ddqn,
        )
        for seed, target in ((0, 0.1), (1, 0.5))
    ]
    results = train_population(runs, alternative_checkpoints=True)
    for result in results:
        evaluations = result.evaluations
        assert evaluations["step"].tolist() == [500, 1000, 1500, 2000, 2500, 3000]
        target = result.run.intervention.target_rate
        near = evaluations[(evaluations["intervention_rate"] - target).abs() <= BAND]
        if len(near):
            expected = near.loc[near["penalised_return"].idxmax(), "step"]
        else:
            distance = (evaluations["intervention_rate"] - target).abs()
            expected = evaluations.loc[distance.idxmin(), "step"]
        assert result.checkpoint == "evaluation"
        assert result.checkpoint_step == expected
        assert result.alternatives["evaluation"].step == expected
        assert set(result.alternatives) == {"within", "band", "final", "evaluation"}
