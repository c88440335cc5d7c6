"""The continuous optimal pilot: flying alone, ``train-pilot --actions continuous``, its
model file, and flying it as ``optimal``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from cli_helpers import run_iasa
from fake_continuous_lander import FakeContinuousLander
from pilot_states import states

from iasa import continuous_pilots
from iasa.continuous_env import ContinuousCopilotBatch
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.learning.continuous_policy import DeterministicActorPolicy
from iasa.learning.network import StackedMLP
from iasa.learning.pilot_training import (
    actor_weights,
    continuous_pilot_meta,
    save_continuous_pilot,
    train_continuous_pilots,
)
from iasa.learning.sac import PopulationSAC
from iasa.learning.sac_config import SACConfig
from iasa.learning.sac_training import train_sac_population
from iasa.models import SIDECAR_FILE
from iasa.pilot_factory import load_continuous_pilot, make_continuous_pilot

ALONE = InterventionConfig.pilot_alone()
TINY_SAC = SACConfig(hidden=(16, 16), batch_size=32, buffer_size=1000, learning_starts=100)


def saved_pilot(folder: Path, seed: int = 0, pad: str = "center") -> dict[str, np.ndarray]:
    """An untrained SAC pilot (random weights of ``seed``) saved as train-pilot saves one."""
    inputs = 8 if pad == "center" else 9
    state = PopulationSAC(inputs, 2, [seed], TINY_SAC).member_state(0)
    meta = continuous_pilot_meta(pad, seed, 300, TINY_SAC, state, {"mean_return": 0.0})
    save_continuous_pilot(folder, meta, state)
    return state


@pytest.fixture
def pilot_models(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty folder of shipped pilots, in place of the package's."""
    monkeypatch.setattr(continuous_pilots, "PILOT_MODELS", tmp_path)
    return tmp_path


# -- the batch with no pilot -------------------------------------------------------
def test_with_no_pilot_the_agents_command_is_executed_and_never_an_intervention() -> None:
    lander = FakeContinuousLander(episode_length=3)
    batch = ContinuousCopilotBatch(1, None, ALONE, landers=[lander])
    assert batch.action_space.shape == (2,)
    obs = batch.reset([0])
    assert obs.shape == (1, 8)  # the state alone: no pilot command, no extra input
    commands = [[0.5, -0.25], [2.0, -3.0], [-1.0, 0.75]]
    for command in commands:
        reward, _, _, info = batch.step(np.array([command]))
        assert not info["intervened"].any() and not info["charged"].any()
        np.testing.assert_array_equal(reward, info["raw_reward"])
    np.testing.assert_array_equal(lander.executed, np.clip(commands, -1, 1))
    assert batch.episode_interventions[0] == 0
    with pytest.raises(ConfigError, match="3 values per environment; give 2"):
        batch.step(np.zeros((1, 3)))


def test_sac_trains_a_pilot_flying_alone_and_the_same_seed_trains_the_same_weights() -> None:
    first, again = (
        train_sac_population(TINY_SAC, [ALONE], [0], 300, pilot=None)[0] for _ in range(2)
    )
    assert first.state["actor.layers.2.weight"].shape == (16, 4)  # mean, log-std of 2 commands
    assert len(first.curve) > 0 and (first.curve["intervention_rate"] == 0).all()
    untrained = PopulationSAC(8, 2, [0], TINY_SAC).member_state(0)
    assert not np.array_equal(
        first.state["actor.layers.0.weight"], untrained["actor.layers.0.weight"]
    )
    for name, value in first.state.items():
        np.testing.assert_array_equal(value, again.state[name])


# -- train-pilot --actions continuous ----------------------------------------------
def test_train_pilot_continuous_saves_each_seed_and_the_best_as_a_continuous_pilot(
    tmp_path: Path,
) -> None:
    args = ["train-pilot", "--actions", "continuous", "--seeds", "0,1", "--steps", "300"]
    args += ["--eval-every", "100", "--eval-episodes", "2"]
    done = run_iasa(*args, "--out", "pilots", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    best = load_continuous_pilot(tmp_path / "pilots" / "best", "center")
    meta = best.meta
    assert (meta["kind"], meta["actions"], meta["pad"], meta["method"]) == (
        "pilot",
        "continuous",
        "center",
        "pilot",
    )
    assert meta["action_names"] == ["main", "lateral"]
    assert meta["training"]["steps"] == 300 and meta["training_steps"] == 300
    assert meta["command"].startswith("iasa train-pilot --actions continuous")
    score = meta["score"]
    assert score["episodes"] == 100 and score["first_episode_seed"] == 1_000_000
    assert score["selected_from_seeds"] == [0, 1]
    selected = score["selected_seed"]
    assert meta["training"]["seed"] == selected
    assert score["selection_mean_returns"][selected] == max(score["selection_mean_returns"])
    kept = load_continuous_pilot(tmp_path / "pilots" / f"s{selected}")
    for name, value in best.state.items():
        np.testing.assert_array_equal(value, kept.state[name])
    for seed in (0, 1):
        assert (tmp_path / "pilots" / f"s{seed}" / "curve.csv").is_file()
        # each seed kept its best periodic evaluation, as the discrete pilots do
        evaluations = pd.read_csv(tmp_path / "pilots" / f"s{seed}" / "evaluations.csv")
        assert evaluations["step"].tolist() == [100, 200, 300]
        seed_score = load_continuous_pilot(tmp_path / "pilots" / f"s{seed}").meta["score"]
        best_row = evaluations.loc[evaluations["penalised_return"].idxmax()]
        assert seed_score["checkpoint"] == "evaluation"
        assert seed_score["checkpoint_step"] == best_row["step"]
    assert (score["checkpoint"], score["checkpoint_step"]) == (
        "evaluation",
        load_continuous_pilot(tmp_path / "pilots" / f"s{selected}").meta["score"][
            "checkpoint_step"
        ],
    )
    assert f"best pilot: seed {selected}" in done.stdout


def test_each_continuous_pilot_keeps_the_weights_of_its_best_evaluation(tmp_path: Path) -> None:
    """With learning between evaluations (tiny SAC), the evaluations differ; each seed's
    saved weights are those of its best one: re-scored on the same held-out episodes they
    return exactly that evaluation's mean, and the recorded step is its step."""
    sac = SACConfig(hidden=(16, 16), batch_size=32, buffer_size=1000, learning_starts=100)
    train_continuous_pilots("center", [0, 1], 600, tmp_path, 2, sac=sac, eval_every=200)
    informative = False
    for seed in (0, 1):
        evaluations = pd.read_csv(tmp_path / f"s{seed}" / "evaluations.csv")
        assert evaluations["step"].tolist() == [200, 400, 600]
        informative |= evaluations["return"].nunique() > 1
        best_row = evaluations.loc[evaluations["penalised_return"].idxmax()]
        score = load_continuous_pilot(tmp_path / f"s{seed}").meta["score"]
        assert score["checkpoint_step"] == best_row["step"]
        assert score["mean_return"] == pytest.approx(best_row["return"], abs=1e-9)
    assert informative  # the weights changed between evaluations


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--pad", "moon"], "pad: 'moon' is not allowed"),
        (["--eval-every", "-5"], "--eval-every: -5 is not allowed"),
        (["--workers", "1"], "--workers: not used with --actions continuous"),
        (["--from-sessions", "s"], "--from-sessions: not used with --actions continuous"),
        (["--seeds", "0,0"], "0 is repeated"),
    ],
)
def test_bad_continuous_train_pilot_options_are_refused_in_one_line(
    tmp_path: Path, args: list[str], fragment: str
) -> None:
    done = run_iasa("train-pilot", "--actions", "continuous", *args, "--out", "p", cwd=tmp_path)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert fragment in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (tmp_path / "p").exists()


def test_train_pilot_refuses_an_unknown_action_kind(tmp_path: Path) -> None:
    done = run_iasa("train-pilot", "--actions", "vector", cwd=tmp_path)
    assert done.returncode == 2 and "--actions: 'vector' is not allowed" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr


# -- the model file ----------------------------------------------------------------
def test_a_continuous_pilot_model_is_refused_when_it_is_not_one(tmp_path: Path) -> None:
    saved_pilot(tmp_path / "pilot")
    with pytest.raises(ConfigError, match=r"a center-pad pilot, not a random-pad one$"):
        load_continuous_pilot(tmp_path / "pilot", "random")
    with pytest.raises(ConfigError, match=r"no model\.json and model\.safetensors there"):
        load_continuous_pilot(tmp_path / "missing")
    sidecar = tmp_path / "pilot" / SIDECAR_FILE
    meta = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**meta, "kind": "copilot"}))
    with pytest.raises(ConfigError, match="not a continuous pilot"):
        load_continuous_pilot(tmp_path / "pilot")
    sidecar.write_text(json.dumps({**meta, "network": {"sizes": [8, 16, 4]}}))
    with pytest.raises(ConfigError, match=r"its actor \[8, 16, 16, 4\] does not fit"):
        load_continuous_pilot(tmp_path / "pilot")


# -- flying it as optimal ----------------------------------------------------------
def test_a_saved_continuous_pilot_flies_as_optimal_deterministically(pilot_models: Path) -> None:
    state = saved_pilot(pilot_models / "center-continuous", seed=3)
    actor = StackedMLP.from_states([actor_weights(state)])
    obs = states(40, seed=2)
    with torch.no_grad():
        mean = actor(torch.from_numpy(obs)[None])[0, :, :2]
    expected = torch.tanh(mean).numpy()
    pilot = make_continuous_pilot("optimal", 40)
    commands = pilot.act(obs)
    assert commands.dtype == np.float32 and commands.shape == (40, 2)
    np.testing.assert_allclose(commands, expected, atol=1e-6)
    np.testing.assert_array_equal(commands, DeterministicActorPolicy(actor).actions(obs))
    # each row's command is the one it gets alone, whatever the batch
    for row in (0, 17, 39):
        np.testing.assert_array_equal(pilot.act(obs[row : row + 1])[0], commands[row])
    # laggy/noisy on base=optimal act through it (p = 0: never repeat, never corrupt)
    for spec in ("laggy:base=optimal,p=0", "noisy:base=optimal,p=0"):
        np.testing.assert_array_equal(make_continuous_pilot(spec, 40).act(obs), commands)


def test_the_optimal_pilot_flies_a_batch_and_is_never_an_intervention(pilot_models: Path) -> None:
    saved_pilot(pilot_models / "center-continuous")
    batch = ContinuousCopilotBatch(2, "optimal", ALONE)
    batch.reset([0, 1])
    expected = make_continuous_pilot("optimal", 2).act(batch.states)
    _, _, _, info = batch.step(np.array([[0.0, 0.0, -1.0]] * 2))  # gate closed
    np.testing.assert_array_equal(info["executed_action"], expected)


def test_a_missing_continuous_optimal_pilot_is_a_one_line_error(pilot_models: Path) -> None:
    saved_pilot(pilot_models / "center-continuous")
    for spec in ("optimal", "laggy:base=optimal", "noisy:base=optimal"):
        with pytest.raises(ConfigError) as error:
            make_continuous_pilot(spec, pad="random")
        message = str(error.value)
        assert "no continuous optimal pilot is shipped for the random pad" in message
        assert "\n" not in message


# -- the shipped pilot -------------------------------------------------------------
def test_the_shipped_continuous_optimal_pilot_reproduces_its_recorded_score() -> None:
    """The package's centre-pad SAC pilot flies as ``optimal`` and scores, over the
    100 evaluation episodes, exactly what its sidecar (and PROVENANCE.md) records, which
    meets the bar of the continuous-control issue (mean return 200, 90% success)."""
    from iasa.evaluation import evaluate_pilot_alone

    shipped = load_continuous_pilot(continuous_pilots.shipped_continuous_pilot("center"))
    score = shipped.meta["score"]
    assert score["episodes"] == 100 and score["first_episode_seed"] == 1_000_000
    assert score["mean_return"] >= 200 and score["success_rate"] >= 0.9
    table = evaluate_pilot_alone("optimal", "center", 100, actions="continuous").episodes
    assert table["return"].mean() == pytest.approx(score["mean_return"], abs=1e-9)
    assert (table["outcome"] == "success").mean() == score["success_rate"]
