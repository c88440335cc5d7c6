"""Training that notices it has gone wrong: a NaN or infinity stops it, naming the run and
the step, before anything of it is saved; a model with non-finite weights is refused."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from cli_helpers import run_iasa
from fake_lander import FakeLander

import iasa.copilot_env as copilot_env
import iasa.learning.population as population
from iasa.actions import NUM_ACTIONS
from iasa.errors import ConfigError, TrainingDivergedError
from iasa.interventions import InterventionConfig, InterventionRule
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.ddqn import PopulationLearner, first_non_finite
from iasa.learning.network import StackedMLP
from iasa.learning.population import WEIGHTS_CHECK_EVERY, train_population
from iasa.learning.runner import train_runs
from iasa.models import WEIGHTS_FILE, load_model, observation_layout, save_model

STEPS = 300
LEARNING_STARTS = 50
HUGE_RATE = 1e30  # finite, so the config accepts it; the first updates overflow the weights


def ddqn(learning_rate: float = 1e-3, learning_starts: int = LEARNING_STARTS) -> DDQNConfig:
    return DDQNConfig(
        hidden=(16, 16),
        learning_rate=learning_rate,
        learning_starts=learning_starts,
        buffer_size=STEPS,
        target_update=100,
        checkpoint_window=0,
    )


def copilot(seed: int, config: DDQNConfig, method: str = "penalty", **params: Any) -> RunConfig:
    params = params or {"penalty": 0.5}
    intervention = InterventionConfig(method, **params)
    return RunConfig(pilot="noop", intervention=intervention, seed=seed, steps=STEPS, ddqn=config)


@pytest.fixture(autouse=True)
def fake_landers(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every lander built in these tests is the fast fake (20-step episodes)."""
    monkeypatch.setattr(copilot_env, "make_lander", lambda *_, **__: FakeLander(20))


def diverged(runs: list[RunConfig]) -> str:
    with pytest.raises(TrainingDivergedError) as error:
        train_population(runs)
    assert isinstance(error.value, ConfigError)  # the CLI prints it in one line, exit 2
    return str(error.value)


def poison_update(monkeypatch: pytest.MonkeyPatch, at_update: int, member: int, what: str) -> None:
    """From update ``at_update`` (counting from 1), ``member``'s loss or gradient norm is NaN."""
    update, count = PopulationLearner.update, [0]

    def poisoned(self: PopulationLearner, batch: Any, penalty: Any) -> torch.Tensor:
        losses = update(self, batch, penalty)
        count[0] += 1
        if count[0] >= at_update:
            (losses if what == "loss" else self.grad_norms)[member] = float("nan")
        return losses

    monkeypatch.setattr(PopulationLearner, "update", poisoned)


def test_a_huge_learning_rate_stops_training_naming_the_run_and_the_step() -> None:
    runs = [copilot(seed, ddqn(HUGE_RATE)) for seed in range(2)]
    message = diverged(runs)
    # the second update is the first to see the overflowed weights
    assert message.startswith(f"run {runs[0].name}: its loss is not finite")
    assert f"at step {LEARNING_STARTS + 2} of {STEPS}" in message
    assert "lower the learning rate (--learning-rate or ddqn.learning_rate, now 1e+30)" in message


@pytest.mark.parametrize("what", ["loss", "gradient"])
def test_a_non_finite_loss_or_gradient_names_the_member_it_happened_to(
    monkeypatch: pytest.MonkeyPatch, what: str
) -> None:
    poison_update(monkeypatch, at_update=7, member=1, what=what)
    runs = [copilot(seed, ddqn()) for seed in range(3)]
    message = diverged(runs)
    assert message.startswith(f"run {runs[1].name}: its {what} is not finite")
    assert f"at step {LEARNING_STARTS + 7} of {STEPS}" in message


def test_non_finite_weights_are_found_without_any_update(monkeypatch: pytest.MonkeyPatch) -> None:
    init = PopulationLearner.__init__

    def poisoned(self: PopulationLearner, *args: Any) -> None:
        init(self, *args)
        with torch.no_grad():
            self.online.weights[1][2, 3, 4] = float("inf")

    monkeypatch.setattr(PopulationLearner, "__init__", poisoned)
    runs = [copilot(seed, ddqn(learning_starts=STEPS)) for seed in range(3)]  # never learns
    message = diverged(runs)
    assert message.startswith(f"run {runs[2].name}: its weights are not finite")
    assert f"at step {WEIGHTS_CHECK_EVERY} of {STEPS}" in message


def test_a_non_finite_lambda_is_caught_after_the_dual_step(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    adapt, count = InterventionRule.adapt, [0]

    def poisoned(self: InterventionRule, *args: Any, **kwargs: Any) -> None:
        adapt(self, *args, **kwargs)
        count[0] += 1
        if count[0] == 40:
            self.penalty[0] = float("nan")

    monkeypatch.setattr(InterventionRule, "adapt", poisoned)
    runs = [copilot(seed, ddqn(), "adaptive", target_rate=0.2, dual_lr=0.05) for seed in (3, 4)]
    message = diverged(runs)
    assert message.startswith(f"run {runs[0].name}: its lambda is not finite")
    assert f"at step 40 of {STEPS}" in message
    assert "lower the dual step size (--dual-lr or dual_lr, now 0.05)" in message


def test_the_checks_change_nothing_a_finite_run_computes(monkeypatch: pytest.MonkeyPatch) -> None:
    runs = [copilot(seed, ddqn(), "adaptive", target_rate=0.2) for seed in range(2)]
    checked = train_population(runs)
    for name in ("non_finite", "non_finite_weights"):  # no check at all
        monkeypatch.setattr(PopulationLearner, name, lambda *_: None)
    monkeypatch.setattr(population, "non_finite_lambda", lambda *_: None)
    unchecked = train_population(runs)
    for a, b in zip(checked, unchecked, strict=True):
        assert a.penalty == b.penalty and a.curve.equals(b.curve)
        for name, tensor in a.state.items():
            assert np.array_equal(tensor, b.state[name]) and np.isfinite(tensor).all()


def test_first_non_finite_finds_the_member_and_ignores_an_overflowing_sum() -> None:
    values = torch.zeros(4, 3)
    assert first_non_finite(values) is None
    values[2, 1], values[3, 0] = float("nan"), float("-inf")
    assert first_non_finite(values) == 2
    assert first_non_finite(torch.full((3,), 3e38)) is None  # finite, though the sum is not


def test_train_runs_writes_nothing_for_a_diverged_unit_and_keeps_finished_ones(
    tmp_path: Path,
) -> None:
    good = [copilot(seed, ddqn()) for seed in (0, 1)]  # the larger unit: trained first
    bad = [copilot(seed, ddqn(HUGE_RATE)) for seed in (2,)]  # another population: its own unit
    with pytest.raises(TrainingDivergedError, match=bad[0].name):
        train_runs([*bad, *good], out=tmp_path, workers=1, tensorboard=False)
    for run in good:
        assert load_model(tmp_path / run.name).run == run
    folder = tmp_path / bad[0].name
    assert not (folder / WEIGHTS_FILE).exists() and not (folder / "model.json").exists()
    assert len(list(tmp_path.rglob("model.*"))) == 2 * len(good)


# -- models with non-finite weights ---------------------------------------------------------
def save_nan_model(folder: Path) -> RunConfig:
    """A real-lander penalty copilot whose ``layers.1.bias`` holds one NaN."""
    run = RunConfig(
        pilot="sensor",
        intervention=InterventionConfig("penalty", penalty=0.5),
        seed=0,
        steps=100,
        ddqn=DDQNConfig(hidden=(16, 16)),
    )
    sizes = [len(observation_layout(run.pad, run.method)), 16, 16, NUM_ACTIONS]
    state = StackedMLP(sizes, [0]).member_state(0)
    state["layers.1.bias"][5] = np.nan
    save_model(folder, run, state, 0.5)
    return run


def test_load_model_refuses_weights_that_are_not_finite(tmp_path: Path) -> None:
    save_nan_model(tmp_path / "m")
    with pytest.raises(ConfigError) as error:
        load_model(tmp_path / "m")
    message = str(error.value)
    assert str(tmp_path / "m" / WEIGHTS_FILE) in message
    assert "tensor layers.1.bias holds 1 NaN or infinite value(s)" in message


def assert_one_line_error(result: subprocess.CompletedProcess[str], *says: str) -> None:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for text in says:
        assert text in lines[0]


def test_evaluate_refuses_a_model_with_a_nan_weight(tmp_path: Path) -> None:
    save_nan_model(tmp_path / "m")
    result = run_iasa("evaluate", str(tmp_path / "m"), "--episodes", "1", cwd=tmp_path)
    assert_one_line_error(result, str(tmp_path / "m" / WEIGHTS_FILE), "layers.1.bias")


def test_train_with_a_huge_learning_rate_exits_with_one_line_and_no_model(
    tmp_path: Path,
) -> None:
    # the real lander, two workers (the error crosses the process pool)
    args = ["train", "--pilot", "sensor", "--method", "penalty", "--penalty", "0.5"]
    args += ["--seeds", "0-1", "--steps", "200", "--learning-starts", "50", "--workers", "2"]
    args += ["--learning-rate", "1e30", "--no-tensorboard", "--out", "runs"]
    result = run_iasa(*args, cwd=tmp_path)
    assert_one_line_error(result, "its loss is not finite", "at step 52 of 200", "learning-rate")
    assert not list((tmp_path / "runs").rglob("model.*"))


def test_a_diverged_unit_does_not_stop_the_units_after_it(tmp_path: Path) -> None:
    bad = [copilot(seed, ddqn(HUGE_RATE)) for seed in (0, 1)]  # the larger unit: trained first
    good = [copilot(seed, ddqn()) for seed in (2,)]
    messages: list[str] = []
    with pytest.raises(TrainingDivergedError, match=r"the other 1 run\(s\) are saved"):
        train_runs([*bad, *good], out=tmp_path, workers=1, tensorboard=False, log=messages.append)
    assert load_model(tmp_path / good[0].name).run == good[0]  # trained after the divergence
    assert any(m.startswith("  diverged: run ") for m in messages)
    assert not any((tmp_path / run.name / "model.json").exists() for run in bad)


def test_a_diverged_unit_on_ray_arrives_as_one_line_and_the_others_are_saved(
    tmp_path: Path,
) -> None:
    pytest.importorskip("ray", reason="the Ray executor is an optional extra (.ci/run installs it)")
    bad = [copilot(0, ddqn(HUGE_RATE))]  # Ray's workers fly the real lander: it diverges too
    good = [copilot(1, ddqn())]
    with pytest.raises(TrainingDivergedError) as error:
        train_runs([*bad, *good], out=tmp_path, executor="ray", tensorboard=False)
    message = str(error.value)
    assert bad[0].name in message and "\n" not in message and "Traceback" not in message
    assert load_model(tmp_path / good[0].name).run == good[0]
