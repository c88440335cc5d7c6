"""Sweeps: tiny end to end, resume after a kill, refusing a different config, Ray."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest
from run_names import folder_of

from iasa.errors import ConfigError
from iasa.experiments.presets import PRESETS, paper, preset, quick, tiny
from iasa.experiments.sweep import EVALUATION_FILE, run_sweep
from iasa.experiments.sweep_config import SweepConfig
from iasa.learning.config import DDQNConfig
from iasa.schema import CONDITIONED, FIGURE3_SETTINGS

TWO_METHODS = """
name = "two-methods"
pilots = ["sensor"]
seeds = [0, 1]
steps = 300
eval_episodes = 2

[settings]
penalty = [0.1, 1.0]
budget = [5]

[ddqn]
learning_starts = 100
buffer_size = 1000
"""


def quiet(_: str) -> None:
    """Swallow the sweep's log lines."""


def sorted_table(table: pd.DataFrame) -> pd.DataFrame:
    keys = [c for c in ("pilot", "method", "value", "seed", "episode") if c in table]
    return table.sort_values(keys, kind="stable").reset_index(drop=True)


def test_tiny_sweep_writes_tidy_tables_with_baselines(tmp_path: Path) -> None:
    config = tiny()
    tables = run_sweep(config, tmp_path / "s", workers=1, log=quiet)
    episodes = pd.read_parquet(tmp_path / "s" / "episodes.parquet")
    trained = episodes[episodes["method"] != "none"]
    assert len(trained) == len(config.runs()) * config.eval_episodes
    assert set(trained["value"]) == {0.1, 1.0} and set(trained["seed"]) == {0, 1}
    alone = episodes[episodes["method"] == "none"]
    assert set(alone["pilot"]) == {"sensor"} and len(alone) == config.eval_episodes
    copilots = pd.read_parquet(tmp_path / "s" / "copilots.parquet")
    assert len(copilots) == len(config.runs()) + 1  # + the pilot alone
    assert {"return", "intervention_rate", "success", "saved_penalty"} <= set(copilots)
    training = pd.read_parquet(tmp_path / "s" / "training.parquet")
    assert set(training["seed"]) == {0, 1} and (training["step"] <= config.steps).all()
    assert tables["episodes"].shape == episodes.shape
    for run in config.runs():
        assert (tmp_path / "s" / "runs" / run.name / EVALUATION_FILE).is_file()


def test_sweep_with_a_different_config_is_refused(tmp_path: Path) -> None:
    run_sweep(tiny(), tmp_path, workers=1, log=quiet)
    other = replace(tiny(), steps=400)
    with pytest.raises(ConfigError, match=r"different sweep.*steps"):
        run_sweep(other, tmp_path, workers=1, log=quiet)


def test_sweep_into_a_foreign_folder_is_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty"):
        run_sweep(tiny(), tmp_path, workers=1, log=quiet)


def test_finished_sweep_run_again_repeats_nothing_and_gives_the_same_tables(
    tmp_path: Path,
) -> None:
    first = run_sweep(tiny(), tmp_path, workers=1, log=quiet)
    lines: list[str] = []
    second = run_sweep(tiny(), tmp_path, workers=1, log=lines.append)
    assert "4 already done" in lines[0] and len(lines) == 1
    pd.testing.assert_frame_equal(first["episodes"], second["episodes"])


def _sweep_command(config: Path, out: Path) -> list[str]:
    code = "from iasa.cli import main; main()"
    return [
        sys.executable,
        "-c",
        code,
        "sweep",
        "--config",
        str(config),
        "--out",
        str(out),
        "--workers",
        "1",
    ]


def test_sweep_killed_midway_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    config_file = tmp_path / "two.toml"
    config_file.write_text(TWO_METHODS)
    config = SweepConfig.from_toml(config_file)
    reference = run_sweep(config, tmp_path / "reference", workers=1, log=quiet)

    out = tmp_path / "killed"
    process = subprocess.Popen(
        _sweep_command(config_file, out),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    deadline = time.monotonic() + 240
    finished: list[Path] = []
    while time.monotonic() < deadline and process.poll() is None:
        finished = list(out.glob(f"runs/*/{EVALUATION_FILE}"))
        if finished:
            break
        time.sleep(0.05)
    assert process.poll() is None, "the sweep ended before it could be killed"
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    done_before = {p.parent.name for p in out.glob(f"runs/*/{EVALUATION_FILE}")}
    assert 0 < len(done_before) < len(config.runs())
    assert not (out / "episodes.parquet").exists()

    lines: list[str] = []
    resumed = run_sweep(config, out, workers=1, log=lines.append)
    assert f"{len(done_before)} already done" in lines[0]
    for name in ("episodes", "copilots", "training"):
        ours = sorted_table(resumed[name]).drop(columns="model", errors="ignore")
        theirs = sorted_table(reference[name]).drop(columns="model", errors="ignore")
        pd.testing.assert_frame_equal(ours, theirs)


def test_ray_executor_gives_the_local_result(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="the Ray executor is an optional extra (.ci/run installs it)")
    config = replace(tiny(), seeds=(0,))
    local = run_sweep(config, tmp_path / "local", workers=1, log=quiet)
    remote = run_sweep(config, tmp_path / "ray", executor="ray", log=quiet)
    pd.testing.assert_frame_equal(sorted_table(local["episodes"]), sorted_table(remote["episodes"]))


def test_presets_hold_the_grids_they_promise() -> None:
    grid = paper()
    assert grid.settings["tolerance"] == tuple(round(0.1 * i, 1) for i in range(11))
    assert grid.settings["budget"][-2:] == (500.0, 1000.0) and len(grid.settings["budget"]) == 22
    assert grid.settings["penalty"][:4] == (0.0, 0.01, 0.02, 0.05)
    assert grid.settings["penalty"][-1] == pytest.approx(50.0)
    assert len(grid.seeds) == 10 and grid.eval_episodes == 100
    main = quick()
    assert set(main.pilots) == {"noop", "laggy", "noisy", "sensor"}
    assert main.steps >= 300_000 and len(main.seeds) >= 2
    # the paper's four methods; the penalty per lambda, at the one that reaches 200 for
    # every pilot at 300k, the others at two settings each
    assert set(main.settings) == {"tolerance", "budget", "penalty", "adaptive"}
    assert main.conditioned is None and main.settings["penalty"] == (0.5,)
    assert all(len(v) >= 2 for m, v in main.settings.items() if m != "penalty")
    figure3 = {m: v for m, v in FIGURE3_SETTINGS.items() if m not in ("penalty", CONDITIONED)}
    assert all(value in main.settings[m] for m, value in figure3.items())
    assert main.cross_eval is not None and main.cross_eval.seeds == main.seeds
    assert set(PRESETS) == {"paper", "quick", "tiny", "continuous-quick", "continuous-tiny"}
    assert {preset(name).actions for name in PRESETS} == {"discrete", "continuous"}
    with pytest.raises(ConfigError, match="preset: 'huge'"):
        preset("huge")


def test_sweep_file_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('pilots = ["sensor"]\nseeds = [0]\nsteps = 10\n[settings]\npenalty = [-1]\n')
    with pytest.raises(ConfigError, match="penalty: -1"):
        SweepConfig.from_toml(bad)
    bad.write_text('pilots = ["pilot-x"]\nseeds = [0]\nsteps = 10\n[settings]\npenalty = [1]\n')
    with pytest.raises(ConfigError, match="pilot-x"):
        SweepConfig.from_toml(bad)
    bad.write_text("pilots = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        SweepConfig.from_toml(bad)
    bad.write_text('pilots = ["sensor"]\nseeds = [0]\nsteps = 10\ncolour = 1\n[settings]\n')
    with pytest.raises(ConfigError, match="colour"):
        SweepConfig.from_toml(bad)
    with pytest.raises(ConfigError, match="no such file"):
        SweepConfig.from_toml(tmp_path / "missing.toml")


def test_sweep_config_round_trips_through_its_dict() -> None:
    config = replace(quick(), ddqn=DDQNConfig(batch_size=64))
    assert SweepConfig.from_dict(config.to_dict()) == config


def test_a_sweep_sets_how_often_its_copilots_are_evaluated_for_their_weights() -> None:
    default = tiny()
    assert "eval_every" not in default.to_dict()  # older sweep folders still resume
    assert {run.eval_every for run in default.runs()} == {0}  # the default schedule
    config = replace(default, eval_every=150)
    assert config.to_dict()["eval_every"] == 150
    assert SweepConfig.from_dict(config.to_dict()) == config
    assert {run.eval_every for run in config.runs()} == {150}
    for bad in (-1, 2.5, "often", True):
        with pytest.raises(ConfigError, match="eval_every"):
            replace(default, eval_every=bad)
    with pytest.raises(ConfigError, match=r"eval_every: 150 .* ddqn\.checkpoint is 'final'"):
        replace(config, ddqn=DDQNConfig(checkpoint="final"))
    adaptive = replace(config, settings={"adaptive": (0.3,)})
    with pytest.raises(ConfigError, match=r"ddqn\.adaptive_checkpoint is 'within'"):
        replace(adaptive, ddqn=DDQNConfig(adaptive_checkpoint="within"))
    replace(adaptive, ddqn=DDQNConfig(checkpoint="final"))  # no copilot keeps by it


def test_positions_are_recorded_for_figure3_settings_even_in_mixed_pilot_populations(
    tmp_path: Path,
) -> None:
    config = replace(
        tiny(), pilots=("noop", "sensor"), settings={"penalty": (1.0, 5.0)}, seeds=(0,)
    )
    tables = run_sweep(config, tmp_path, workers=1, log=quiet)
    positions = tables["positions"]
    assert len(positions) > 0
    assert set(positions["pilot"]) == {"sensor"} and set(positions["value"]) == {5.0}
    episodes = tables["episodes"]
    sensor_five = episodes[(episodes["pilot"] == "sensor") & (episodes["value"] == 5.0)]
    assert len(positions) == sensor_five["steps"].sum()  # every step of those episodes
    assert {"x", "y", "intervened"} <= set(positions)


def test_without_figure3s_own_setting_positions_are_recorded_at_the_nearest_trained(
    tmp_path: Path,
) -> None:
    # quick trains lambda 0.5, not Figure 3's 5: its figure draws 0.5 (and says so)
    config = replace(tiny(), settings={"penalty": (0.1, 0.5), "budget": (20, 50)}, seeds=(0,))
    assert config.figure3_settings() == {"penalty": 0.5, "budget": 50.0}
    assert quick().figure3_settings() == {
        "tolerance": 0.7,
        "budget": 50.0,
        "penalty": 0.5,
        "adaptive": 0.7,
    }
    positions = run_sweep(config, tmp_path, workers=1, log=quiet)["positions"]
    assert set(zip(positions["method"], positions["value"], strict=True)) == {
        ("penalty", 0.5),
        ("budget", 50.0),
    }


def test_cross_evaluation_tests_every_copilot_with_every_other_pilot(tmp_path: Path) -> None:
    from iasa.experiments.sweep_config import CrossEvalConfig

    config = replace(
        tiny(),
        seeds=(0,),
        settings={"penalty": (1.0,)},
        cross_eval=CrossEvalConfig(
            pilots=("noop", "sensor"), method="penalty", value=1.0, seeds=(0,)
        ),
    )
    episodes = run_sweep(config, tmp_path, workers=1, log=quiet)["episodes"]
    random = episodes[(episodes["pad"] == "random") & (episodes["method"] != "none")]
    pairs = random.groupby(["trained_pilot", "pilot"]).size()
    assert set(pairs.index) == {(a, b) for a in ("noop", "sensor") for b in ("noop", "sensor")}
    assert (pairs == config.eval_episodes).all()  # each pair once, no duplicates


def test_random_pad_copilots_sharing_a_unit_with_centre_ones_are_cross_evaluated(
    tmp_path: Path,
) -> None:
    from iasa.experiments.sweep_config import CrossEvalConfig
    from iasa.learning.runner import plan_units

    config = replace(
        tiny(),
        pilots=("sensor",),
        seeds=(0,),
        settings={"budget": (50,)},  # budget copilots observe as many numbers as random-pad ones
        cross_eval=CrossEvalConfig(
            pilots=("noop", "sensor"), method="penalty", value=1.0, seeds=(0,)
        ),
    )
    assert len(plan_units(config.runs(), workers=1)) == 1  # one population, both pads
    tables = run_sweep(config, tmp_path, workers=1, log=quiet)
    episodes = tables["episodes"]
    random = episodes[(episodes["pad"] == "random") & (episodes["method"] != "none")]
    pairs = random.groupby(["trained_pilot", "pilot"]).size()
    assert set(pairs.index) == {(a, b) for a in ("noop", "sensor") for b in ("noop", "sensor")}
    assert (pairs == config.eval_episodes).all()
    positions = tables["positions"]  # Figure 3's: the centre pad's budget-50 copilot only
    assert len(positions) > 0 and set(positions["pad"]) == {"center"}
    assert set(positions["method"]) == {"budget"}


DIAL = """
name = "dial"
pilots = ["sensor"]
seeds = [0, 1]
steps = 300
eval_episodes = 2
dual = "pid"

[settings]
adaptive = [0.2]

[conditioned]
penalty_range = [0.1, 10.0]
penalties = [0.1, 1.0]
target_rates = [0.3]
calibration_episodes = 1

[ddqn]
learning_starts = 100
buffer_size = 1000
"""


def dial_sweep(tmp_path: Path) -> SweepConfig:
    """The sweep of :data:`DIAL`, read from a TOML file."""
    path = tmp_path / "dial.toml"
    path.write_text(DIAL)
    return SweepConfig.from_toml(path)


def test_a_sweep_trains_conditioned_copilots_and_flies_each_at_every_lambda_and_rate(
    tmp_path: Path,
) -> None:
    config = dial_sweep(tmp_path)
    assert SweepConfig.from_dict(config.to_dict()) == config
    names = {run.label for run in config.runs()}
    assert names == {
        f"sensor__{label}__center__s{s}"
        for label in ("adaptive-0.2-pid", "penalty-0.1to10")
        for s in (0, 1)
    }
    tables = run_sweep(config, tmp_path / "s", workers=1, log=quiet)
    copilots = tables["copilots"]
    conditioned = copilots[copilots["method"] == "conditioned"]
    settings = set(zip(conditioned["parameter"], conditioned["value"], strict=True))
    assert settings == {("penalty", 0.1), ("penalty", 1.0), ("target_rate", 0.3)}
    assert (conditioned.groupby(["parameter", "value"]).size() == 2).all()  # two seeds each
    calibrated = conditioned[conditioned["parameter"] == "target_rate"]
    assert calibrated["saved_penalty"].between(0.1, 10).all()  # the lambda calibrated to
    for seed in (0, 1):
        folder = folder_of(tmp_path / "s" / "runs", f"sensor__penalty-0.1to10__center__s{seed}")
        calibration = pd.read_parquet(folder / "calibration.parquet")
        assert set(calibration["target_rate"]) == {0.3} and len(calibration) >= 9
    training = tables["training"]
    assert set(training["method"]) == {"adaptive", "conditioned"}


def test_a_conditioned_copilots_positions_are_at_a_lambda_not_a_calibrated_target(
    tmp_path: Path,
) -> None:
    config = dial_sweep(tmp_path)
    dial = replace(config.conditioned, penalties=(0.3,), target_rates=(0.3,))
    config = replace(config, seeds=(0,), settings={}, dual=None, conditioned=dial)
    assert config.figure3_settings() == {"conditioned": 0.3}
    positions = run_sweep(config, tmp_path / "s", workers=1, log=quiet)["positions"]
    assert len(positions) > 0
    assert set(zip(positions["method"], positions["parameter"], strict=True)) == {
        ("conditioned", "penalty")
    }


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('dual = "fast"\n', "dual: 'fast'"),
        ("[conditioned]\npenalty_range = [1, 0.5]\npenalties = [1]\n", "0 < LOW < HIGH"),
        ("[conditioned]\npenalties = [50]\n", "conditioned.penalties: 50 is not allowed"),
        ("[conditioned]\ntarget_rates = [2]\n", "conditioned.target_rates: 2 is not allowed"),
        ("[conditioned]\npenalty_range = [0.1, 1]\n", "give penalties, target_rates"),
        ('[conditioned]\npenalties = ["a"]\n', "conditioned.penalties: 'a'"),
        ("[conditioned]\ntarget_rates = [0.1]\ncalibration_episodes = 0\n", "calibration_episodes"),
        ("[conditioned]\ntarget_rates = [0.1]\nshade = 1\n", "shade"),
    ],
)
def test_dial_settings_in_a_sweep_file_are_checked(
    tmp_path: Path, extra: str, message: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(
        'pilots = ["sensor"]\nseeds = [0]\nsteps = 10\n' + extra + "[settings]\npenalty = [1]\n"
    )
    with pytest.raises(ConfigError, match=message):
        SweepConfig.from_toml(path)


def test_a_sweep_of_conditioned_copilots_alone_needs_no_settings(tmp_path: Path) -> None:
    path = tmp_path / "only.toml"
    path.write_text(
        'pilots = ["sensor"]\nseeds = [0]\nsteps = 10\n'
        "[conditioned]\npenalty_range = [0.1, 100]\ntarget_rates = [0.2]\n"
    )
    config = SweepConfig.from_toml(path)
    assert [run.label for run in config.runs()] == ["sensor__penalty-0.1to100__center__s0"]
    path.write_text('pilots = ["sensor"]\nseeds = [0]\nsteps = 10\n')
    with pytest.raises(ConfigError, match="missing sweep setting"):
        SweepConfig.from_toml(path)


@pytest.mark.parametrize("flag", ["normalise", "decompose"])
def test_a_sweeps_conditioned_copilots_may_be_normalised_and_off_keeps_the_old_sweep(
    tmp_path: Path, flag: str
) -> None:
    path = tmp_path / "flagged.toml"
    base = 'pilots = ["sensor"]\nseeds = [0]\nsteps = 10\n[conditioned]\ntarget_rates = [0.2]\n'
    path.write_text(base + f"{flag} = true\n")
    config = SweepConfig.from_toml(path)
    assert [run.label for run in config.runs()] == [f"sensor__penalty-0.01to10-{flag}__center__s0"]
    assert SweepConfig.from_dict(config.to_dict()) == config
    path.write_text(base + f"{flag} = false\n")
    off = SweepConfig.from_toml(path)
    assert flag not in off.to_dict()["conditioned"]  # an older sweep's folder resumes
    path.write_text(base + f'{flag} = "yes"\n')
    with pytest.raises(ConfigError, match=f"{flag}: 'yes' is not allowed"):
        SweepConfig.from_toml(path)
