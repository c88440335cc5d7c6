"""TensorBoard scalars: one value per training episode, equal to the run's ``training.csv``."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from iasa.experiments.presets import tiny
from iasa.experiments.sweep import RUNS_FOLDER, run_sweep
from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.runner import TENSORBOARD_FOLDER, train_runs
from iasa.schema import CURVE_FILE

#: each scalar tag and the training-curve column it plots
SCALARS = {
    "charts/episodic_return": "return",
    "charts/episodic_penalised_return": "penalised_return",
    "charts/intervention_rate": "intervention_rate",
    "charts/episodic_length": "steps",
    "charts/penalty": "penalty",
}
SUCCESS = "charts/success"  # 1 for an episode whose outcome is success, else 0


def scalars(folder: Path) -> dict[str, pd.DataFrame]:
    """Every scalar tag under ``folder``: its (step, value) events in order."""
    events = EventAccumulator(str(folder), size_guidance={"scalars": 0})  # 0: keep all
    events.Reload()
    return {
        tag: pd.DataFrame(
            [(e.step, e.value) for e in events.Scalars(tag)], columns=["step", "value"]
        )
        for tag in events.Tags()["scalars"]
    }


def assert_scalars_match_the_training_curve(run_folder: Path) -> pd.DataFrame:
    """The run's TensorBoard scalars equal its ``training.csv``, episode by episode."""
    curve = pd.read_csv(run_folder / CURVE_FILE)
    assert len(curve) >= 3
    logged = scalars(run_folder / TENSORBOARD_FOLDER)
    assert set(logged) == {*SCALARS, SUCCESS}
    for tag, column in {**SCALARS, SUCCESS: None}.items():
        values = logged[tag]
        assert values["step"].tolist() == curve["step"].tolist(), tag  # one per episode
        expected = (curve["outcome"] == "success") if column is None else curve[column]
        np.testing.assert_allclose(values["value"], expected.astype(float), rtol=1e-6, err_msg=tag)
    return curve


def test_training_writes_each_runs_episode_scalars_into_its_own_folder(tmp_path: Path) -> None:
    ddqn = DDQNConfig(learning_starts=100, buffer_size=1000)
    runs = [
        RunConfig(
            pilot="sensor",
            intervention=InterventionConfig("penalty", penalty=penalty),
            steps=800,
            ddqn=ddqn,
        )
        for penalty in (0.1, 1.0)
    ]
    # one worker: both runs are members of one population, each logging to its own folder
    train_runs(runs, tmp_path, workers=1, tensorboard=True)
    for run in runs:
        curve = assert_scalars_match_the_training_curve(tmp_path / run.name)
        assert (curve["penalty"] == run.intervention.penalty).all()  # not the other run's


def test_a_sweep_writes_scalars_for_every_run(tmp_path: Path) -> None:
    config = replace(tiny(), seeds=(0,))
    run_sweep(config, tmp_path, workers=1, log=lambda _: None)
    for run in config.runs():
        assert_scalars_match_the_training_curve(tmp_path / RUNS_FOLDER / run.name)
