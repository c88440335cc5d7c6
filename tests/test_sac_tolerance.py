"""Tolerance SAC copilots: the critic's rule sets the gate, in training and deployed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from cli_helpers import run_iasa

from iasa.continuous_interventions import GATE, command_grid, tolerance_gate_among
from iasa.interventions import InterventionConfig
from iasa.learning.config import RunConfig
from iasa.learning.continuous_policy import (
    EVALUATION_CANDIDATES,
    DeterministicActorPolicy,
    OpenGateCritic,
    with_tolerance_gates,
)
from iasa.learning.sac import PopulationSAC, SACConfig
from iasa.learning.sac_training import SAC_CURVE_COLUMNS, SACTrainingLoop, train_sac_population
from iasa.models import load_model, save_model

TINY = SACConfig(hidden=(16, 16), batch_size=16, learning_starts=150, buffer_size=1000)
OBS = 10  # the centre-pad state (8) and the pilot's command (2)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def tolerance(alpha: float) -> InterventionConfig:
    return InterventionConfig("tolerance", alpha=alpha)


def main_engine_critic(observations: np.ndarray, commands: np.ndarray) -> np.ndarray:
    """A hand-made critic: the more main engine, the better."""
    return commands[:, 0].astype(np.float64)


# -- the rule with given candidates ------------------------------------------------------
def test_alpha_zero_intervenes_unless_the_pilots_command_is_the_best_of_the_set() -> None:
    observations = np.zeros((3, OBS), dtype=np.float32)
    pilot = np.array([[0.9, 0.0], [0.2, 0.0], [1.0, 0.5]], dtype=np.float32)
    actions = np.array([[0.5, 0.1, -1.0]] * 3, dtype=np.float32)  # the actor's gate: closed
    others = np.array([[-1.0, 0.0], [0.6, 0.0]], dtype=np.float32)
    gated = with_tolerance_gates(
        actions, np.zeros(3), main_engine_critic, observations, pilot, others
    )
    # 0.9 and 1.0 are the best of {pilot, 0.5, -1, 0.6}; 0.2 is not
    np.testing.assert_array_equal(gated[:, GATE], [-1.0, 1.0, -1.0])
    np.testing.assert_array_equal(gated[:, :2], actions[:, :2])  # the actor's command stays


def test_alpha_one_never_intervenes_and_nan_rows_keep_the_actors_gate() -> None:
    observations = np.zeros((3, OBS), dtype=np.float32)
    pilot = np.array([[-1.0, 0.0]] * 3, dtype=np.float32)  # the worst command there is
    actions = np.array([[1.0, 0.0, 0.7]] * 3, dtype=np.float32)
    alpha = np.array([1.0, np.nan, 0.5])  # the middle row: another method's member
    gated = with_tolerance_gates(
        actions, alpha, main_engine_critic, observations, pilot, command_grid(3)
    )
    np.testing.assert_array_equal(gated[:, GATE], np.float32([-1.0, 0.7, 1.0]))


def test_a_shared_candidate_set_is_judged_as_the_same_set_given_per_state() -> None:
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(4, OBS)).astype(np.float32)
    pilot, copilot = rng.uniform(-1, 1, (2, 4, 2)).astype(np.float32)
    grid = command_grid(4)
    assert grid.shape == (16, 2) and grid.min() == -1.0 and grid.max() == 1.0

    def critic(obs: np.ndarray, commands: np.ndarray) -> np.ndarray:
        return np.sin(3 * commands[:, 0]) + obs[:, 0] * commands[:, 1]

    for alpha in (0.0, 0.3, 0.9):
        shared = tolerance_gate_among(critic, observations, pilot, copilot, grid, alpha)
        per_state = tolerance_gate_among(
            critic, observations, pilot, copilot, np.broadcast_to(grid, (4, 16, 2)), alpha
        )
        np.testing.assert_array_equal(shared, per_state)


# -- the copilot's own critic --------------------------------------------------------------
def test_the_critic_judges_commands_with_the_gate_open_by_the_min_of_its_twins() -> None:
    learner = PopulationSAC(OBS, 3, [3, 5], TINY)
    rng = np.random.default_rng(1)
    observations = rng.normal(size=(6, OBS)).astype(np.float32)  # 3 rows per member
    commands = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
    values = OpenGateCritic(learner.critic)(observations, commands)
    opened = np.concatenate([commands, np.ones((6, 1), np.float32)], axis=1)
    twins = learner.twin_values(
        learner.critic,
        torch.from_numpy(observations).view(2, 3, OBS),
        torch.from_numpy(opened).view(2, 3, 3),
    )
    expected = torch.minimum(twins[:, 0], twins[:, 1]).reshape(-1).detach().numpy()
    np.testing.assert_allclose(values, expected, rtol=1e-5, atol=1e-6)


def test_a_deployed_tolerance_copilot_gates_by_its_critic_against_the_grid(
    tmp_path: Path,
) -> None:
    run = RunConfig("laggy", tolerance(0.0), steps=300, sac=TINY, actions="continuous")
    state = PopulationSAC(OBS, 3, [2], TINY).member_state(0)
    model = load_model(save_model(tmp_path / "m", run, state, 0.0))
    policy = DeterministicActorPolicy.from_models([model])
    rng = np.random.default_rng(2)
    observations = rng.normal(size=(200, OBS)).astype(np.float32)
    pilot = rng.uniform(-1, 1, (200, 2)).astype(np.float32)
    actions = policy(observations, pilot)
    actor = DeterministicActorPolicy.from_models([model]).actions(observations)
    np.testing.assert_array_equal(actions[:, :2], actor[:, :2])  # the actor's command
    # alpha 0: open unless the pilot's command is valued highest of the set
    critic = OpenGateCritic(policy.critic.critic)
    candidates = [
        pilot,
        actor[:, :2],
        *np.broadcast_to(EVALUATION_CANDIDATES[:, None], (16, 200, 2)),
    ]
    values = np.stack([critic(observations, c) for c in candidates], axis=1)
    best = values[:, 0] >= values.max(axis=1)
    np.testing.assert_array_equal(actions[:, GATE], np.where(best, -1.0, 1.0))
    assert 0 < best.sum() < 200  # both happen, so the test can fail either way
    assert np.array_equal(policy(observations, pilot), actions)  # deterministic


# -- training --------------------------------------------------------------------------------
def stored_gates(loop: SACTrainingLoop, member: int) -> np.ndarray:
    actions = loop.replay._table[member, : loop.replay.size, loop.replay.columns["actions"]]
    return actions[:, GATE]


def test_training_executes_the_rules_gate_and_stores_it() -> None:
    penalty = InterventionConfig("penalty", penalty=0.5)
    members = [tolerance(0.0), penalty, tolerance(1.0)]
    loop = SACTrainingLoop(TINY, members, [0, 1, 2], 300, pilot="noop")  # short episodes
    loop.run([])
    strict, lenient = stored_gates(loop, 0), stored_gates(loop, 2)
    assert set(np.unique(strict)) == {-1.0, 1.0} and set(np.unique(lenient)) == {-1.0}
    assert len(np.unique(stored_gates(loop, 1))) > 2  # the penalty copilot's own gate
    curves = [pd.DataFrame(curve, columns=list(SAC_CURVE_COLUMNS)) for curve in loop.curves]
    assert all(len(curve) for curve in curves), [len(curve) for curve in curves]
    assert curves[2]["interventions"].sum() == 0 and curves[2]["greedy_rate"].max() == 0
    finished = loop.replay.size - int(loop.batch.episode_steps[0])  # steps of ended episodes
    assert curves[0]["interventions"].sum() == (strict[:finished] > 0).sum()
    assert (curves[0]["penalised_return"] == curves[0]["return"]).all()  # nothing is charged


def test_alpha_one_never_intervenes_in_training_or_evaluation() -> None:
    result = train_sac_population(
        TINY, [tolerance(1.0)], [4], 300, pilot="laggy", eval_every=150, eval_episodes=2
    )[0]
    assert result.curve["interventions"].sum() == 0
    assert (result.evaluations["intervention_rate"] == 0).all()


def test_a_tolerance_member_trains_as_alone_beside_a_penalty_copilot() -> None:
    members = [InterventionConfig("penalty", penalty=0.5), tolerance(0.3)]
    together = train_sac_population(
        TINY, members, [0, 1], 400, pilot="laggy", eval_every=200, eval_episodes=2
    )
    for index, (intervention, seed) in enumerate(zip(members, [0, 1], strict=True)):
        alone = train_sac_population(
            TINY, [intervention], [seed], 400, pilot="laggy", eval_every=200, eval_episodes=2
        )[0]
        for name, value in alone.state.items():
            np.testing.assert_array_equal(together[index].state[name], value, err_msg=name)
        pd.testing.assert_frame_equal(alone.curve, together[index].curve)
        pd.testing.assert_frame_equal(alone.evaluations, together[index].evaluations)
    assert together[1].curve["interventions"].sum() > 0


def test_a_continuous_tolerance_run_is_accepted() -> None:
    run = RunConfig("sensor", tolerance(0.3), sac=TINY, actions="continuous", eval_every=100)
    assert run.label == "sensor__tolerance-0.3__center__continuous__s0"
    assert RunConfig.from_dict(run.to_dict()) == run


def test_train_and_evaluate_a_tolerance_copilot_from_the_command_line(tmp_path: Path) -> None:
    trained = run_iasa(
        *("train", "--actions", "continuous", "--pilot", "laggy", "--method", "tolerance"),
        *("--alpha", "0.3", "--seeds", "0", "--steps", "300", "--learning-starts", "100"),
        *("--hidden", "16,16", "--batch-size", "32", "--buffer-size", "1000", "--workers", "1"),
        *("--no-tensorboard", "--score-episodes", "1", "--out", "runs"),
        cwd=tmp_path,
    )
    assert trained.returncode == 0, trained.stderr
    (folder,) = (tmp_path / "runs").iterdir()
    model = load_model(folder)
    assert model.run.method == "tolerance" and model.actions == "continuous"
    evaluated = run_iasa(
        "evaluate", str(folder), "--episodes", "2", "--out", "table.csv", cwd=tmp_path
    )
    assert evaluated.returncode == 0, evaluated.stderr
    table = pd.read_csv(tmp_path / "table.csv")
    assert len(table) == 2 and set(table["method"]) == {"tolerance"}
