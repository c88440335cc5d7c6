"""Model files: save/load round trip, the sidecar, clear errors for bad files, fitting checks."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
import torch

import iasa
from iasa.actions import NUM_ACTIONS, one_hot
from iasa.errors import ConfigError
from iasa.interventions import DEFAULT_DUAL, InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.learning.policy import NetworkPolicy, PopulationPolicy
from iasa.models import load_model, observation_layout, save_model

HIDDEN = (16, 16)


def copilot_run(method: str = "penalty", pad: str = "center", seed: int = 0, **params) -> RunConfig:
    params = params or {"penalty": {"penalty": 0.5}, "budget": {"budget": 5}}.get(method, {})
    return RunConfig(
        pilot="sensor",
        intervention=InterventionConfig(method, **params),
        seed=seed,
        steps=100,
        pad=pad,
        ddqn=DDQNConfig(hidden=HIDDEN),
    )


def network_for(run: RunConfig, seed: int = 0) -> StackedMLP:
    inputs = len(observation_layout(run.pad, run.method))
    return StackedMLP([inputs, *HIDDEN, NUM_ACTIONS], [seed])


def save(folder: Path, run: RunConfig, penalty: float = 0.5, seed: int = 0) -> StackedMLP:
    net = network_for(run, seed)
    save_model(folder, run, net.member_state(0), penalty, score={"best_eval_return": 12.5})
    return net


def random_observations(count: int, state_size: int = 8) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    pilot_actions = rng.integers(0, NUM_ACTIONS, count)
    states = rng.normal(size=(count, state_size)).astype(np.float32)
    return np.concatenate([states, one_hot(pilot_actions)], axis=1), pilot_actions


# -- round trip -------------------------------------------------------------------
def test_save_then_load_gives_identical_greedy_actions(tmp_path: Path) -> None:
    run = copilot_run()
    net = save(tmp_path / "m", run)
    loaded = StackedMLP.from_states([load_model(tmp_path / "m").state])
    obs, pilot_actions = random_observations(256)
    before, after = PopulationPolicy(net, 256), PopulationPolicy(loaded, 256)
    np.testing.assert_array_equal(after.q_values(obs), before.q_values(obs))
    actions = after(obs, pilot_actions)
    np.testing.assert_array_equal(actions, before(obs, pilot_actions))
    assert len(set(actions)) > 1  # a real test: the network's choices vary with the input
    for alpha in (0.3, 0.9):  # and through the tolerance cascade
        np.testing.assert_array_equal(
            PopulationPolicy(loaded, 256, [alpha])(obs, pilot_actions),
            PopulationPolicy(net, 256, [alpha])(obs, pilot_actions),
        )


def test_saved_pilot_acts_identically_after_loading(tmp_path: Path) -> None:
    run = RunConfig(pilot=None, intervention=None, seed=3, steps=10, ddqn=DDQNConfig(hidden=HIDDEN))
    net = StackedMLP([8, *HIDDEN, NUM_ACTIONS], [3])
    save_model(tmp_path / "p", run, net.member_state(0), 0.0)
    model = load_model(tmp_path / "p")
    assert model.meta["kind"] == "pilot" and model.layout == observation_layout("center", "pilot")
    states = np.random.default_rng(1).normal(size=(64, 8)).astype(np.float32)
    expected = net(torch.from_numpy(states)[None])[0].argmax(dim=1).numpy()
    np.testing.assert_array_equal(NetworkPolicy(model.state)(states), expected)


def test_sidecar_records_config_layout_method_lambda_and_version(tmp_path: Path) -> None:
    run = copilot_run("adaptive", pad="random", target_rate=0.3, dual_lr=0.05)
    save(tmp_path / "m", run, penalty=0.731)
    model = load_model(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta == model.meta
    assert model.run == run and model.name == run.name
    assert model.penalty == 0.731
    assert meta["method"] == "adaptive" and meta["pilot"] == "sensor" and meta["pad"] == "random"
    assert meta["parameters"] == {
        "method": "adaptive",
        "target_rate": 0.3,
        "dual_lr": 0.05,
        "initial_penalty": 1.0,
        "dual": DEFAULT_DUAL,
    }
    assert model.layout == observation_layout("random", "adaptive")
    assert model.layout[8] == "pad_x" and len(model.layout) == 15
    assert meta["network"]["sizes"] == [15, 16, 16, 6]
    assert meta["package_version"] == iasa.__version__
    assert meta["training_steps"] == 100 and meta["score"] == {"best_eval_return": 12.5}


@pytest.mark.parametrize("name", ["", "model.json", "model.safetensors"])
def test_model_loads_from_its_folder_or_either_file(tmp_path: Path, name: str) -> None:
    save(tmp_path / "m", copilot_run())
    assert load_model(tmp_path / "m" / name).path == tmp_path / "m"


@pytest.mark.parametrize("pad", ["center", "random"])
def test_shipped_optimal_pilots_load_and_fit_their_pad(pad: str) -> None:
    model = load_model(str(files("iasa") / "pilot_models" / pad))
    assert model.meta["kind"] == "pilot" and model.meta["pad"] == pad
    model.check_fits(observation_layout(pad, "pilot"))


# -- bad files ----------------------------------------------------------------------
def edit_sidecar(folder: Path, change: Callable[[dict], None]) -> None:
    meta = json.loads((folder / "model.json").read_text())
    change(meta)
    (folder / "model.json").write_text(json.dumps(meta))


def truncate_weights(folder: Path) -> None:
    data = (folder / "model.safetensors").read_bytes()
    (folder / "model.safetensors").write_bytes(data[: len(data) // 2])


def set_sizes(sizes: list[int]) -> Callable[[dict], None]:
    return lambda meta: meta["network"].update(sizes=sizes)


BREAKERS: dict[str, tuple[Callable[[Path], None], str]] = {
    # case: (how the model is broken, what the message says besides the path)
    "missing folder": (lambda f: None, "no such file or folder"),
    "missing sidecar": (lambda f: (f / "model.json").unlink(), "model.json is missing"),
    "missing weights": (lambda f: (f / "model.safetensors").unlink(), "safetensors is missing"),
    "truncated weights": (truncate_weights, "cannot read the weights"),
    "empty weights": (lambda f: (f / "model.safetensors").write_bytes(b""), "cannot read"),
    "invalid json": (lambda f: (f / "model.json").write_text('{"format": '), "not valid JSON"),
    "not a model": (lambda f: (f / "model.json").write_text("[1, 2]"), "not an iasa model"),
    "format version": (
        lambda f: edit_sidecar(f, lambda m: m.update(format_version=2)),
        "format version 2",
    ),
    "sizes differ from weights": (
        lambda f: edit_sidecar(f, set_sizes([14, 32, 16, 6])),
        "do not match the network",
    ),
    "sidecar lacks network": (
        lambda f: edit_sidecar(f, lambda m: m.pop("network")),
        "sidecar lacks",
    ),
}


@pytest.mark.parametrize("case", list(BREAKERS))
def test_bad_model_files_give_a_config_error_naming_the_file(tmp_path: Path, case: str) -> None:
    folder = tmp_path / "runs" / "model"
    breaker, says = BREAKERS[case]
    if case == "missing folder":
        folder = tmp_path / "runs" / "nothing-here"
    else:
        save(folder, copilot_run())
    breaker(folder)
    with pytest.raises(ConfigError, match=re.escape(says)) as error:
        load_model(folder)
    assert str(folder) in str(error.value)


def test_weights_that_do_not_fit_the_layout_are_refused(tmp_path: Path) -> None:
    # consistent sidecar and weights, but 15 inputs where a penalty copilot reads 14
    run = copilot_run()
    net = StackedMLP([15, *HIDDEN, NUM_ACTIONS], [0])
    save_model(tmp_path / "m", run, net.member_state(0), 0.5)
    with pytest.raises(ConfigError, match="does not fit 14 inputs") as error:
        load_model(tmp_path / "m")
    assert str(tmp_path / "m") in str(error.value)


@pytest.mark.parametrize("key", ["pad", "method"])
def test_sidecar_missing_a_top_level_field_gives_a_config_error(tmp_path: Path, key: str) -> None:
    save(tmp_path / "m", copilot_run())
    edit_sidecar(tmp_path / "m", lambda meta: meta.pop(key))
    with pytest.raises(ConfigError) as error:  # not a KeyError traceback
        load_model(tmp_path / "m")
    assert str(tmp_path / "m") in str(error.value)


def test_invalid_run_config_in_sidecar_is_reported_with_the_file(tmp_path: Path) -> None:
    save(tmp_path / "m", copilot_run())
    edit_sidecar(tmp_path / "m", lambda meta: meta["run"].update(seed=-1))
    with pytest.raises(ConfigError, match="seed") as error:
        load_model(tmp_path / "m")
    assert str(tmp_path / "m") in str(error.value)


# -- fitting the environment ------------------------------------------------------------
def test_model_refuses_an_environment_with_another_observation_layout(tmp_path: Path) -> None:
    save(tmp_path / "budget", copilot_run("budget"))
    model = load_model(tmp_path / "budget")
    model.check_fits(observation_layout("center", "budget"))
    with pytest.raises(ConfigError, match="budget_fraction") as error:
        model.check_fits(observation_layout("center", "penalty"))
    assert str(tmp_path / "budget") in str(error.value)
    with pytest.raises(ConfigError):
        model.check_fits(observation_layout("random", "budget"))


def test_observation_layouts_match_the_copilot_environment() -> None:
    from iasa.copilot_env import copilot_observation_size

    for pad in ("center", "random"):
        for method in ("tolerance", "budget", "penalty", "adaptive"):
            assert len(observation_layout(pad, method)) == copilot_observation_size(pad, method)
