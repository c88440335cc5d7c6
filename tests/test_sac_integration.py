"""SAC copilots through the run config, the trainer, saved models, evaluation and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from cli_helpers import run_iasa

from iasa.actions import NUM_ACTIONS
from iasa.continuous_env import ContinuousCopilotBatch
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError
from iasa.evaluation import evaluate_models
from iasa.interventions import InterventionConfig
from iasa.io import write_files
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.continuous_policy import DeterministicActorPolicy, copilot_policy
from iasa.learning.network import StackedMLP
from iasa.learning.runner import plan_units, train_runs
from iasa.learning.sac import PopulationSAC, SACConfig
from iasa.learning.sac_training import SAC_CURVE_COLUMNS, train_sac_population
from iasa.models import SIDECAR_FILE, load_model, model_files, observation_layout, save_model
from iasa.schema import CURVE_FILE, EPISODE_COLUMNS

PENALTY = InterventionConfig("penalty", penalty=0.1)
TINY_SAC = SACConfig(hidden=(16, 16), batch_size=32, buffer_size=1000, learning_starts=100)
TINY_TRAIN = [
    *("train", "--actions", "continuous", "--pilot", "laggy", "--penalty", "0.1"),
    *("--seeds", "0", "--steps", "300", "--learning-starts", "100", "--hidden", "16,16"),
    *("--batch-size", "32", "--buffer-size", "1000", "--workers", "1", "--no-tensorboard"),
    *("--score-episodes", "1", "--out", "runs"),
]


def continuous_run(**changes) -> RunConfig:
    settings = {"pilot": "laggy", "intervention": PENALTY, "steps": 300, "sac": TINY_SAC}
    return RunConfig(**{**settings, "actions": "continuous", **changes})


# -- the run config ------------------------------------------------------------------
def test_discrete_runs_keep_their_names_and_dicts() -> None:
    # names from before continuous runs existed: results folders are found by them
    assert RunConfig("laggy", InterventionConfig("penalty", penalty=0.5)).name == (
        "laggy__penalty-0.5__center__s0__4edee3d0"
    )
    budget = RunConfig(
        "noisy:p=0.25",
        InterventionConfig("budget", budget=20),
        seed=3,
        steps=1000,
        pad="random",
        ddqn=DDQNConfig(hidden=(8,)),
    )
    assert budget.name == "noisy-p=0.25__budget-20__random__s3__d00a8ab8"
    assert RunConfig(None, None, seed=2).name == "pilot__center__s2__f87d17d2"
    assert not {"actions", "sac"} & set(budget.to_dict())
    assert RunConfig.from_dict(budget.to_dict()) == budget


def test_a_continuous_run_round_trips_and_has_its_own_name_and_population() -> None:
    run = continuous_run()
    data = run.to_dict()
    assert data["actions"] == "continuous" and data["sac"]["hidden"] == [16, 16]
    assert "ddqn" not in data  # a SAC copilot has no Double DQN settings
    assert RunConfig.from_dict(json.loads(json.dumps(data))) == run
    discrete = RunConfig("laggy", PENALTY, steps=300)
    assert run.label == "laggy__penalty-0.1__center__continuous__s0"
    assert run.name != discrete.name
    assert run.population_key() != discrete.population_key()
    assert plan_units([run, discrete, run.with_seed(1)], workers=1) == [
        [run, run.with_seed(1)],
        [discrete],
    ]


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"actions": "vector"}, "actions: 'vector' is not allowed; choose one of 'discrete'"),
        ({"pilot": "optimal", "pad": "random"}, "no continuous optimal pilot"),
        ({"pilot": "noisy:base=optimal", "pad": "random"}, "no continuous optimal pilot"),
        ({"ddqn": DDQNConfig(hidden=(8,))}, "ddqn: not used with actions 'continuous'"),
        ({"eval_every": -1}, "eval_every: -1 is not allowed"),
        ({"pilot": None, "intervention": None}, "trains copilots only"),
    ],
)
def test_a_continuous_run_that_sac_cannot_train_is_refused_by_name(
    changes: dict, fragment: str
) -> None:
    with pytest.raises(ConfigError) as error:
        continuous_run(**changes)
    assert fragment in str(error.value)


def test_a_discrete_run_refuses_sac_settings() -> None:
    with pytest.raises(ConfigError, match=r"^sac: only used with actions 'continuous'"):
        RunConfig("laggy", PENALTY, sac=TINY_SAC)
    with pytest.raises(ConfigError, match=r"^unknown sac setting"):
        RunConfig.from_dict({**continuous_run().to_dict(), "sac": {"width": 3}})


# -- training through the runner -----------------------------------------------------
def test_the_runner_trains_continuous_runs_with_sac_as_trainresults() -> None:
    runs = [continuous_run(), continuous_run(intervention=InterventionConfig("penalty", penalty=1))]
    results = train_runs(runs, out=None, workers=1)
    alone = train_sac_population(TINY_SAC, [PENALTY], [0], 300, pilot="laggy")[0]
    first = results[0]
    assert [r.run for r in results] == runs
    assert (first.checkpoint, first.checkpoint_step) == ("final", 300)
    assert first.evaluations.empty and first.penalty == 0.1 and results[1].penalty == 1.0
    assert list(first.curve.columns) == list(SAC_CURVE_COLUMNS)
    assert first.curve.equals(alone.curve)  # the same training as the SAC trainer's alone
    for name, value in alone.state.items():
        np.testing.assert_array_equal(first.state[name], value, err_msg=name)


# -- saved models ----------------------------------------------------------------------
def sac_state(run: RunConfig, seed: int = 0) -> dict[str, np.ndarray]:
    inputs = len(observation_layout(run.pad, run.method, actions="continuous"))
    return PopulationSAC(inputs, 3, [seed], run.sac).member_state(0)


def discrete_model(folder: Path) -> Path:
    run = RunConfig("sensor", PENALTY, ddqn=DDQNConfig(hidden=(8,)))
    net = StackedMLP([len(observation_layout("center", "penalty")), 8, NUM_ACTIONS], [0])
    return save_model(folder, run, net.member_state(0), 0.1)


def test_a_saved_continuous_model_records_its_actions_and_acts_as_tanh_of_the_mean(
    tmp_path: Path,
) -> None:
    run = continuous_run(pad="random", intervention=InterventionConfig("budget", budget=5))
    state = sac_state(run)
    model = load_model(save_model(tmp_path / "m", run, state, 1.0))
    assert model.actions == "continuous" and model.run == run
    assert model.meta["action_names"] == ["main", "lateral", "gate"]
    assert model.layout[-3:] == ["pilot_main", "pilot_lateral", "budget_fraction"]
    assert model.meta["network"]["sizes"] == [12, 16, 16, 6]
    assert model.meta["critic"]["sizes"] == [15, 16, 16, 1]
    obs = np.random.default_rng(0).normal(size=(5, 12)).astype(np.float32)
    policy = DeterministicActorPolicy.from_models([model])
    actions = policy(obs, np.zeros((5, 2)))
    np.testing.assert_array_equal(policy(obs[:1], np.zeros((1, 2))), actions[:1])  # any batch
    learner = PopulationSAC(12, 3, [0], run.sac)
    with torch.no_grad():
        expected = torch.tanh(learner.actor(torch.from_numpy(obs)[None])[0, :, :3]).numpy()
    np.testing.assert_allclose(actions, expected, rtol=1e-6, atol=1e-7)
    assert actions.shape == (5, 3) and np.abs(actions).max() <= 1.0


def test_a_continuous_model_missing_a_critic_is_refused(tmp_path: Path) -> None:
    run = continuous_run()
    state = sac_state(run)
    folder = save_model(tmp_path / "m", run, state, 0.1)
    meta = json.loads((folder / SIDECAR_FILE).read_text())
    del state["q2_target.layers.1.bias"]
    write_files(folder, model_files(meta, state))
    with pytest.raises(ConfigError, match=r"weights q2_target\.layers\.1\.bias do not match"):
        load_model(folder)


def test_a_model_is_refused_by_an_environment_of_the_other_kind(tmp_path: Path) -> None:
    run = continuous_run()
    continuous = load_model(save_model(tmp_path / "sac", run, sac_state(run), 0.1))
    discrete = load_model(discrete_model(tmp_path / "dqn"))
    discrete_batch = CopilotBatch(1, "laggy", PENALTY)
    continuous_batch = ContinuousCopilotBatch(1, "laggy", PENALTY)
    with pytest.raises(ConfigError, match="continuous-action copilot cannot fly the discrete"):
        copilot_policy([continuous], discrete_batch)
    with pytest.raises(ConfigError, match="discrete-action copilot cannot fly the continuous"):
        copilot_policy([discrete], continuous_batch)
    with pytest.raises(ConfigError, match="--actions continuous"):  # as play checks a model
        continuous.check_fits(observation_layout("center", "penalty"))
    assert isinstance(copilot_policy([continuous], continuous_batch), DeterministicActorPolicy)


def test_evaluating_a_continuous_model_is_deterministic_with_the_usual_columns(
    tmp_path: Path,
) -> None:
    run = continuous_run()
    model = load_model(save_model(tmp_path / "m", run, sac_state(run), 0.1))
    first = evaluate_models([model], episodes=2, record_steps=True)
    again = evaluate_models([model], episodes=2, envs_per_model=1)
    assert list(first.episodes.columns[: len(EPISODE_COLUMNS)]) == list(EPISODE_COLUMNS)
    assert first.episodes.equals(again.episodes)
    assert set(first.episodes["method"]) == {"penalty"}
    assert first.steps is not None and len(first.steps) == first.episodes["steps"].sum()
    assert first.steps["copilot_action"].iloc[0].shape == (3,)


# -- the command line --------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder where ``iasa train --actions continuous`` trained one tiny copilot."""
    folder = tmp_path_factory.mktemp("sac-cli")
    done = run_iasa(*TINY_TRAIN, cwd=folder)
    assert done.returncode == 0, (done.stdout, done.stderr)
    assert "saved weights" in done.stdout
    return folder


def test_train_with_continuous_actions_writes_a_sac_model(trained: Path) -> None:
    (folder,) = (trained / "runs").iterdir()
    assert folder.name.startswith("laggy__penalty-0.1__center__continuous__s0__")
    model = load_model(folder)
    assert model.actions == "continuous" and model.run.sac == TINY_SAC
    assert list(pd.read_csv(folder / CURVE_FILE).columns) == list(SAC_CURVE_COLUMNS)
    again = run_iasa(*TINY_TRAIN, "--score-episodes", "0", cwd=trained)
    assert again.returncode == 0 and "1 of 1 runs already trained" in again.stdout


def test_evaluate_flies_a_continuous_model_and_writes_the_episode_table(trained: Path) -> None:
    (folder,) = (trained / "runs").iterdir()
    done = run_iasa("evaluate", str(folder), "none", "--pilot", "laggy", "--episodes", "2",
                    "--out", "table.csv", cwd=trained, columns=200)  # fmt: skip
    assert done.returncode == 0, done.stderr
    table = pd.read_csv(trained / "table.csv")
    assert len(table) == 4 and set(table["method"]) == {"penalty", "none"}
    assert {"return", "intervention_rate", "outcome"} <= set(table.columns)
    assert "laggy/penalty" in done.stdout


def test_rollout_flies_a_scripted_continuous_copilot(tmp_path: Path) -> None:
    done = run_iasa("rollout", "--actions", "continuous", "--copilot", "heuristic",
                    "--penalty", "0.5", "--episodes", "2", cwd=tmp_path, columns=200)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "continuous actions" in done.stdout and "heuristic (penalty)" in done.stdout


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["train", "--actions", "vector", "--penalty", "0.1"], "--actions: 'vector' is not"),
        (["rollout", "--actions", "vector"], "--actions: 'vector' is not allowed"),
        (
            ["train", "--actions", "continuous", "--penalty", "0.1", "--target-update", "5"],
            "--target-update: Double DQN settings, not used with --actions continuous",
        ),
    ],
    ids=["train", "rollout", "ddqn-only-option"],
)
def test_a_bad_actions_command_is_refused_in_one_line(
    tmp_path: Path, args: list[str], fragment: str
) -> None:
    done = run_iasa(*args, cwd=tmp_path)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert fragment in done.stderr
    assert not list(tmp_path.iterdir())  # nothing written
