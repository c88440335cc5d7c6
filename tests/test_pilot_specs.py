"""Pilots with parameters, named by a spec (``noisy:p=0.25``) wherever a pilot is named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from cli_helpers import run_iasa

from iasa.errors import ConfigError
from iasa.evaluation import evaluate_pilot_alone, summarize_over_seeds
from iasa.experiments.sweep_config import SweepConfig
from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.models import load_model, observation_layout, save_model
from iasa.pilot_factory import make_pilot
from iasa.pilots import canonical_pilot, parse_pilot, pilot_rng


def test_a_spec_names_the_pilot_and_its_parameters_once() -> None:
    assert parse_pilot("noisy:p=0.25,mode=burst") == ("noisy", {"p": 0.25, "mode": "burst"})
    assert canonical_pilot("noisy: mode=burst , p=0.25") == "noisy:mode=burst,p=0.25"
    assert canonical_pilot("noisy:p=0.15") == "noisy"  # the default is no parameter
    assert canonical_pilot("laggy", {"p": 0.5}) == "laggy:p=0.5"
    run = RunConfig("laggy", InterventionConfig("penalty", penalty=0.1), pilot_params={"p": 0.5})
    assert run.pilot == "laggy:p=0.5" and run.pilot_params == {}
    assert run.label == "laggy-p=0.5__penalty-0.1__center__s0"
    default = RunConfig("laggy:p=0.8", InterventionConfig("penalty", penalty=0.1))
    assert default.name == RunConfig("laggy", InterventionConfig("penalty", penalty=0.1)).name


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("noisy:p=2", "p: 2.0 is not allowed; it must be a number in [0.0, 1.0]"),
        ("noisy:q=1", "'q' does not belong to pilot 'noisy'"),
        ("noisy:p=nan", "p: 'nan' is not allowed"),
        ("noisy:p", "give parameters as NAME:KEY=VALUE"),
        ("noisy:p=0.1,p=0.2", "'p' is given twice"),
        ("noisy:mode=loud", "mode: 'loud' is not allowed"),
        ("sensor:deadband=-1", "deadband: -1.0 is not allowed"),
        ("laggy:base=expert", "base: 'expert' is not allowed"),
        ("nobody:p=1", "pilot: 'nobody' is not allowed"),
    ],
)
def test_a_bad_spec_is_refused_naming_what_is_wrong(spec: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as raised:
        canonical_pilot(spec)
    assert fragment in str(raised.value)


def test_the_parameters_of_a_spec_change_how_the_pilot_flies() -> None:
    obs = np.zeros((200, 8), dtype=np.float32)
    calm = make_pilot("noisy:p=0", num_envs=200)
    wild = make_pilot("noisy:p=1", num_envs=200)
    for index in range(200):
        calm.reset(index, pilot_rng(index))
        wild.reset(index, pilot_rng(index))
    assert (calm.act(obs) != wild.act(obs)).all()  # p = 1 corrupts both engines every step


def test_tables_sidecars_and_summaries_tell_pilots_apart_by_their_parameters(
    tmp_path: Path,
) -> None:
    noisy = evaluate_pilot_alone("noisy", episodes=3).episodes
    noisier = evaluate_pilot_alone("noisy:p=0.6", episodes=3).episodes
    assert set(noisier["pilot"]) == {"noisy:p=0.6"} and set(noisy["pilot"]) == {"noisy"}
    summary = summarize_over_seeds(pd.concat([noisy, noisier], ignore_index=True))
    assert set(summary["pilot"]) == {"noisy", "noisy:p=0.6"}
    run = RunConfig(
        "noisy:p=0.6", InterventionConfig("penalty", penalty=0.1), ddqn=DDQNConfig(hidden=(16,))
    )
    net = StackedMLP([len(observation_layout("center", "penalty")), 16, 6], [0])
    save_model(tmp_path / run.name, run, net.member_state(0), 0.1)
    model = load_model(tmp_path / run.name)
    assert model.meta["pilot"] == "noisy:p=0.6" and model.run == run


def test_a_sweep_file_names_pilots_with_parameters(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(
        'pilots = ["noisy:p=0.3", "noisy"]\nseeds = [0]\nsteps = 10\n[settings]\npenalty = [1]\n'
    )
    runs = SweepConfig.from_toml(path).runs()
    assert [run.pilot for run in runs] == ["noisy:p=0.3", "noisy"]
    path.write_text('pilots = ["noisy:p=3"]\nseeds = [0]\nsteps = 10\n[settings]\npenalty = [1]\n')
    with pytest.raises(ConfigError, match=r"s.toml: pilots 'noisy:p=3'\.p: 3.0 is not allowed"):
        SweepConfig.from_toml(path)


def test_the_command_line_takes_a_spec_wherever_a_pilot_is_named(tmp_path: Path) -> None:
    args = ["rollout", "--pilot", "noisy:p=0.6", "--episodes", "2"]
    done = run_iasa(*args, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "noisy:p=0.6 alone" in done.stdout
    bad = run_iasa("rollout", "--pilot", "noisy:p=7", cwd=tmp_path)
    assert bad.returncode == 2 and "p: 7.0 is not allowed" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_a_continuous_runs_pilot_is_canonical_against_the_continuous_defaults() -> None:
    from iasa.learning.config import RunConfig

    penalty = InterventionConfig("penalty", penalty=0.1)
    # continuous laggy and noisy fly the heuristic by default, the discrete ones the optimal
    assert canonical_pilot("noisy:base=optimal", defaults={"base": "heuristic"}) == (
        "noisy:base=optimal"
    )
    assert canonical_pilot("noisy:base=optimal") == "noisy"
    continuous = RunConfig(pilot="noisy:base=heuristic", intervention=penalty, actions="continuous")
    assert continuous.pilot == "noisy"
    discrete = RunConfig(pilot="noisy:base=heuristic", intervention=penalty)
    assert discrete.pilot == "noisy:base=heuristic"
