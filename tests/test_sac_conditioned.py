"""Penalty-conditioned SAC copilots: lambda drawn per episode and observed, each transition
learned at its own lambda, mixed populations, saving, and deployment from the command line."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch
from cli_helpers import run_iasa
from fake_continuous_lander import FakeContinuousLander
from play_helpers import save_sac_copilot
from run_names import folder_of

import iasa.learning.sac_training as sac_training
from iasa.calibration import at_penalty
from iasa.continuous_env import ContinuousCopilotBatch
from iasa.copilot_env import penalty_feature
from iasa.errors import ConfigError
from iasa.evaluation import CONDITIONED, evaluate_models
from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.continuous_policy import DeterministicActorPolicy
from iasa.learning.network import StackedMLP
from iasa.learning.population import TrainingLoop, check_population
from iasa.learning.sac import SACConfig, state_part
from iasa.learning.sac_training import (
    SACTrainingLoop,
    train_continuous_population,
    train_sac_population,
)
from iasa.models import load_model

RANGE = (0.01, 10.0)
CONDITIONED_PENALTY = InterventionConfig("penalty", penalty_range=RANGE)
TINY = SACConfig(
    hidden=(16, 16), batch_size=16, learning_starts=100, buffer_size=1000, checkpoint="final"
)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


class PaysForMain(FakeContinuousLander):
    """Raw reward 1 on a step whose executed main command is > 0, else 0 (the noop pilot's
    is 0: only an intervention pays)."""

    def step(self, action: Any) -> Any:
        obs, _, terminated, truncated, info = super().step(action)
        return obs, float(np.asarray(action)[0] > 0.0), terminated, truncated, info


def on_fake_landers(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every batch the SAC trainer builds runs on :class:`PaysForMain` landers."""

    def batch(num_envs: int, *args: Any, **kwargs: Any) -> ContinuousCopilotBatch:
        kwargs["landers"] = [PaysForMain(20, outcome="success") for _ in range(num_envs)]
        return ContinuousCopilotBatch(num_envs, *args, **kwargs)

    monkeypatch.setattr(sac_training, "ContinuousCopilotBatch", batch)


def deterministic_actions(state: dict[str, np.ndarray], penalties: list[float]) -> np.ndarray:
    """The actor's deterministic actions on the fake lander's first state, the noop pilot's
    command and each lambda."""
    obs = np.zeros((len(penalties), 11), dtype=np.float32)
    obs[:, -1] = penalty_feature(np.array(penalties))
    actor = StackedMLP.from_states([state_part(state, "actor")])
    return DeterministicActorPolicy(actor).actions(obs)


def test_the_network_uses_its_lambda_input(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where intervening pays 1 a step, it intervenes at lambda 0.01 and leaves the pilot
    alone at lambda 10, on one state."""
    on_fake_landers(monkeypatch)
    config = replace(TINY, learning_rate=3e-3, batch_size=32)
    result = train_sac_population(config, [CONDITIONED_PENALTY], [0], 600, pilot="noop")[0]
    low, high = deterministic_actions(result.state, [0.01, 10.0])
    assert low[2] > 0.5 and low[0] > 0.0  # gate open, main engine on: it pays 0.99
    assert high[2] < -0.5  # gate closed: 1 - 10 would not pay
    curve = result.curve
    assert curve["penalty"].between(*RANGE).all() and curve["penalty"].nunique() == len(curve)


def test_each_episode_draws_its_lambda_and_each_transition_is_learned_at_its_own() -> None:
    budget = InterventionConfig("budget", budget=5)  # one number more too: a mixed population
    loop = SACTrainingLoop(TINY, [CONDITIONED_PENALTY, budget], [0, 1], 400, pilot="noop")
    paid, learned = [], []
    step, update = loop.batch.step, loop.learner.update

    def spy_step(actions: np.ndarray) -> Any:
        obs = loop.obs.copy()
        reward, terminated, truncated, info = step(actions)
        paid.append((obs, reward, info["raw_reward"], info["charged"], info["penalty"]))
        return reward, terminated, truncated, info

    def spy_update(sample: Any, penalty: torch.Tensor) -> Any:
        learned.append((sample, penalty))
        return update(sample, penalty)

    loop.batch.step, loop.learner.update = spy_step, spy_update
    loop.run([])
    curve = pd.DataFrame(loop.curves[0])
    assert len(curve) >= 3 and curve["penalty"].between(*RANGE).all()
    assert curve["penalty"].nunique() == len(curve)  # drawn afresh every episode
    obs, reward, raw, charged, in_force = (np.stack(column) for column in zip(*paid, strict=True))
    assert charged[:, 0].any()  # interventions were paid for
    # the conditioned copilot observes the lambda in force, and is paid by it
    np.testing.assert_allclose(10.0 ** obs[:, 0, -1], in_force[:, 0], rtol=1e-6)
    np.testing.assert_allclose(reward[:, 0], raw[:, 0] - in_force[:, 0] * charged[:, 0])
    assert (in_force[:, 1] == 1.0).all()  # the budget copilot's exhausted penalty
    assert len(learned) == 400 - TINY.learning_starts
    for sample, penalty in learned:  # each sampled transition at the lambda it was flown at
        assert penalty.shape == (2, TINY.batch_size)
        torch.testing.assert_close(penalty[0], torch.pow(10.0, sample.obs[0, :, -1]))
        assert (penalty[1] == 1.0).all()
        flown = np.isin(sample.obs[0, :, -1].numpy(), obs[:, 0, -1])
        assert flown.all()


def test_lambda_is_drawn_from_the_stream_a_double_dqn_copilot_draws_from() -> None:
    ddqn = RunConfig("noop", CONDITIONED_PENALTY, seed=5, steps=10, ddqn=DDQNConfig())
    discrete = TrainingLoop([ddqn]).batch.rule
    continuous = SACTrainingLoop(TINY, [CONDITIONED_PENALTY], [5], 10, pilot="noop").batch.rule
    for _ in range(3):
        assert continuous.penalty[0] == discrete.penalty[0]
        discrete.reset(0)
        continuous.reset(0)


def continuous_run(intervention: InterventionConfig, seed: int, pad: str = "center") -> RunConfig:
    return RunConfig(
        "noop", intervention, seed=seed, steps=300, pad=pad, actions="continuous", sac=TINY
    )


def test_a_conditioned_member_of_a_mixed_population_trains_as_alone() -> None:
    runs = [
        continuous_run(CONDITIONED_PENALTY, 0),
        continuous_run(InterventionConfig("budget", budget=5), 1),
        continuous_run(InterventionConfig("penalty", penalty=0.5), 2, pad="random"),
    ]
    together = train_continuous_population(runs)
    for index in (0, 2):
        alone = train_continuous_population([runs[index]])[0]
        for name, value in alone.state.items():
            np.testing.assert_array_equal(together[index].state[name], value, err_msg=name)
        pd.testing.assert_frame_equal(together[index].curve, alone.curve)
    plain = continuous_run(InterventionConfig("penalty", penalty=0.5), 3)  # one input fewer
    with pytest.raises(ConfigError, match="input size"):
        check_population([runs[0], plain])


def test_a_saved_conditioned_sac_model_says_so_and_is_flown_at_a_lambda(tmp_path: Path) -> None:
    folder = save_sac_copilot(tmp_path / "m", "penalty", penalty_range=RANGE)
    model = load_model(folder)
    assert model.actions == "continuous" and model.conditioned
    assert model.meta["conditioned"] is True and model.meta["penalty_range"] == list(RANGE)
    assert model.layout[-1] == "log10_penalty"
    with pytest.raises(ConfigError, match="--penalty LAMBDA or --target-rate"):
        evaluate_models([model], episodes=1)
    with pytest.raises(ConfigError, match=r"trained for lambda in \[0.01, 10\]"):
        at_penalty(model, 20.0)
    table = evaluate_models([at_penalty(model, 0.5)], episodes=1).episodes
    assert (table["penalty"] == 0.5).all() and (table["method"] == CONDITIONED).all()


def test_relabelled_and_normalised_sac_copilots_train_beside_a_plain_one_as_alone() -> None:
    """Both ways of learning a conditioned copilot work for SAC as for Double DQN
    (:mod:`iasa.learning.learning_terms`): each member trains as it would alone, and
    each learns differently from the plain conditioned copilot of the same seed."""
    flags = ({"relabel": True}, {"normalise": True}, {})
    runs = [
        continuous_run(InterventionConfig("penalty", penalty_range=RANGE, **flag), 0)
        for flag in flags
    ]
    together = train_continuous_population(runs)
    for index in (0, 1):
        alone = train_continuous_population([runs[index]])[0]
        for name, value in alone.state.items():
            np.testing.assert_array_equal(together[index].state[name], value, err_msg=name)
        plain = together[2].state
        assert any(not np.array_equal(v, plain[n]) for n, v in together[index].state.items())


# -- the command line ----------------------------------------------------------------------
TRAIN = [
    *("train", "--actions", "continuous", "--pilot", "noop", "--penalty-range", "0.1,10"),
    *("--seeds", "0", "--steps", "300", "--learning-starts", "100", "--hidden", "16,16"),
    *("--batch-size", "16", "--buffer-size", "1000", "--workers", "1", "--no-tensorboard"),
    *("--score-episodes", "0", "--out", "runs"),
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``iasa train --actions continuous --penalty-range 0.1,10``: its folder (cwd)."""
    folder = tmp_path_factory.mktemp("conditioned-sac")
    done = run_iasa(*TRAIN, cwd=folder)
    assert done.returncode == 0, (done.stdout, done.stderr)
    return folder


def test_train_saves_a_conditioned_sac_model_with_its_range(trained: Path) -> None:
    folder = folder_of(trained / "runs", "noop__penalty-0.1to10__center__continuous__s0")
    model = load_model(folder)
    assert model.actions == "continuous" and model.conditioned
    assert model.meta["penalty_range"] == [0.1, 10.0]
    assert model.run.intervention.penalty_range == (0.1, 10.0)


def test_evaluate_flies_a_conditioned_sac_model_at_a_lambda_and_a_rate(trained: Path) -> None:
    (folder,) = (trained / "runs").iterdir()
    args = ["evaluate", str(folder), "--episodes", "2"]
    at = run_iasa(*args, "--penalty", "0.5", "--out", "at.csv", cwd=trained)
    assert at.returncode == 0, at.stderr
    table = pd.read_csv(trained / "at.csv")
    assert (table["penalty"] == 0.5).all() and (table["parameter"] == "penalty").all()
    rate = run_iasa(
        *args, "--target-rate", "0.2", "--calibration-episodes", "1", "--out", "c.csv", cwd=trained
    )
    assert rate.returncode == 0, rate.stderr
    assert "for target rate 0.2" in rate.stdout
    table = pd.read_csv(trained / "c.csv")
    assert (table["parameter"] == "target_rate").all() and (table["value"] == 0.2).all()
    assert table["penalty"].nunique() == 1 and table["penalty"].between(0.1, 10).all()
    lambda_used = table["penalty"].iloc[0]
    assert f"lambda {lambda_used:.4g} for target rate 0.2" in rate.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["{plain}", "--target-rate", "0.2"], "{plain} is not conditioned on the penalty"),
        (["{plain}", "--penalty", "0.5"], "{plain} is not conditioned on the penalty"),
        (["{conditioned}", "--penalty", "20"], "penalty: 20.0 is not allowed"),
        (["{conditioned}"], "--penalty LAMBDA or --target-rate RATE"),
    ],
    ids=["plain-rate", "plain-penalty", "outside-range", "no-lambda"],
)
def test_evaluate_refuses_what_it_refuses_for_double_dqn_models(
    tmp_path: Path,
    args: list[str],
    message: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture,
) -> None:
    from iasa import cli

    paths = {
        "{plain}": str(save_sac_copilot(tmp_path / "plain")),
        "{conditioned}": str(save_sac_copilot(tmp_path / "c", penalty_range=RANGE)),
    }
    for key, path in paths.items():
        args = [a.replace(key, path) for a in args]
        message = message.replace(key, path)
    monkeypatch.setattr(sys, "argv", ["iasa", "evaluate", *args, "--episodes", "1"])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    error = capsys.readouterr().err
    assert exit_info.value.code != 0 and "Traceback" not in error
    assert error.startswith("error: ") and "".join(message.split()) in "".join(error.split())


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--penalty-range", "5,1"], "penalty_range: '5,1' is not allowed"),
        (["--penalty-range", "0,1"], "0 < LOW < HIGH"),
        (["--relabel"], "relabel: True belongs to a conditioned copilot"),
        (["--penalty-range", "0.1,1", "--decompose"], "decompose: True is for Double DQN"),
    ],
    ids=["backwards", "zero", "relabel-alone", "decompose"],
)
def test_bad_ranges_are_refused_for_sac_copilots_in_one_line(
    tmp_path: Path,
    extra: list[str],
    message: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture,
) -> None:
    from iasa import cli

    monkeypatch.chdir(tmp_path)
    train = ["train", "--actions", "continuous", "--method", "penalty", "--steps", "10"]
    monkeypatch.setattr(sys, "argv", ["iasa", *train, *extra])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    error = capsys.readouterr().err
    assert exit_info.value.code != 0 and "Traceback" not in error
    assert error.startswith("error: ") and len(error.strip().splitlines()) == 1
    assert message in error and not list(tmp_path.iterdir())
