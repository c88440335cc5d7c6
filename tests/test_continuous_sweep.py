"""Continuous-action sweeps (SAC copilots): presets, the config, resuming, the report."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest
from cli_helpers import run_iasa

from iasa.errors import ConfigError
from iasa.evaluation import evaluate_pilot_alone
from iasa.experiments.presets import (
    CONTINUOUS_QUICK_SETTINGS,
    SIMULATED_PILOTS,
    continuous_quick,
    continuous_tiny,
    preset,
    quick,
)
from iasa.experiments.sweep import pilot_baselines, run_folder, run_sweep
from iasa.experiments.sweep_config import CrossEvalConfig, SweepConfig
from iasa.learning.config import DDQNConfig
from iasa.learning.runner import STEP_COST, balance_units, plan_units, unit_cost
from iasa.learning.sac_config import SACConfig
from iasa.models import load_model
from iasa.reporting.report import build_report
from iasa.reporting.results import ACTION_LABELS, TRAINING_COLUMNS, load_results
from iasa.schema import SWEEP_FILE, SWEEP_TABLES
from iasa.seeding import EVAL_SEED

TINY_DDQN = DDQNConfig(learning_starts=100, buffer_size=1000)

CONTINUOUS_FILE = """
pilots = ["sensor", "laggy"]
seeds = [0, 1]
steps = 300
eval_episodes = 2
actions = "continuous"

[settings]
penalty = [0.5, 5.0]
adaptive = [0.3]

[sac]
hidden = [16, 16]
batch_size = 32
buffer_size = 1000
learning_starts = 100
"""


def quiet(_: str) -> None:
    """Swallow the sweep's log lines."""


def discrete_twin(config: SweepConfig) -> SweepConfig:
    """The same sweep with Double DQN copilots on the six discrete actions."""
    return replace(config, actions="discrete", sac=SACConfig(), ddqn=TINY_DDQN)


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """continuous-tiny run by ``iasa sweep --preset`` and its discrete twin, each reported."""
    root = tmp_path_factory.mktemp("sweeps")
    continuous = root / "continuous"
    done = run_iasa(
        *("sweep", "--preset", "continuous-tiny", "--out", str(continuous), "--workers", "1")
    )
    assert done.returncode == 0, done.stderr
    discrete = root / "discrete"
    run_sweep(discrete_twin(continuous_tiny()), discrete, workers=1, log=quiet)
    for folder in (continuous, discrete):
        build_report(folder)
    return {"continuous": continuous, "discrete": discrete}


def read_tables(folder: Path) -> dict[str, pd.DataFrame]:
    return {name: pd.read_parquet(folder / file) for name, file in SWEEP_TABLES.items()}


def timings_of(folder: Path) -> dict:
    return json.loads((folder / SWEEP_FILE).read_text())["timings"]


# -- running -----------------------------------------------------------------------------


def test_continuous_tiny_trains_sac_copilots_and_writes_the_discrete_sweeps_tables(
    swept: dict[str, Path],
) -> None:
    config = continuous_tiny()
    ours, theirs = read_tables(swept["continuous"]), read_tables(swept["discrete"])
    for name in ("episodes", "copilots", "positions"):
        assert set(ours[name].columns) == set(theirs[name].columns), name
        assert set(ours[name]["actions"]) == {"continuous"}
        assert set(theirs[name]["actions"]) == {"discrete"}
    assert set(TRAINING_COLUMNS) | {"actions"} <= set(ours["training"].columns)
    assert set(ours["training"]["actions"]) == {"continuous"}
    episodes = ours["episodes"]
    trained = episodes[episodes["method"] != "none"]
    assert len(trained) == len(config.runs()) * config.eval_episodes
    assert len(ours["copilots"]) == len(config.runs()) + 1  # + the pilot alone
    for run in config.runs():
        model = load_model(run_folder(swept["continuous"], run))
        assert model.run.actions == "continuous" and model.run.sac == config.sac


def test_a_continuous_sweeps_pilots_fly_alone_on_the_continuous_lander(tmp_path: Path) -> None:
    # continuous noisy corrupts Gymnasium's heuristic, discrete noisy the trained pilot
    config = replace(continuous_tiny(), pilots=("noisy",))
    alone = pilot_baselines(config, tmp_path).reset_index(drop=True)
    columns = ["episode", "return", "steps", "outcome"]
    flown = {
        kind: evaluate_pilot_alone("noisy", "center", 2, EVAL_SEED, actions=kind).episodes
        for kind in ("continuous", "discrete")
    }
    pd.testing.assert_frame_equal(alone[columns], flown["continuous"][columns])
    assert not alone["return"].equals(flown["discrete"]["return"])
    assert [p.name for p in (tmp_path / "baselines").iterdir()] == [
        "noisy-center-continuous.parquet"
    ]


def test_a_finished_continuous_sweep_run_again_trains_nothing(swept: dict[str, Path]) -> None:
    before = read_tables(swept["continuous"])
    invocations = timings_of(swept["continuous"])["invocations"]
    lines: list[str] = []
    again = run_sweep(continuous_tiny(), swept["continuous"], workers=1, log=lines.append)
    assert lines == ["sweep continuous-tiny: 6 copilots, 6 already done"]
    timings = timings_of(swept["continuous"])
    assert timings["trained_last_invocation"] == 0 and timings["invocations"] == invocations + 1
    for name in ("episodes", "copilots", "training"):
        pd.testing.assert_frame_equal(again[name], before[name])


def test_resuming_a_continuous_sweep_with_discrete_actions_is_refused(
    swept: dict[str, Path],
) -> None:
    with pytest.raises(ConfigError, match=r"holds a different sweep \(differs in: actions"):
        run_sweep(discrete_twin(continuous_tiny()), swept["continuous"], workers=1, log=quiet)


def test_a_continuous_cross_evaluation_flies_every_copilot_with_every_pilot(
    tmp_path: Path,
) -> None:
    cross = CrossEvalConfig(pilots=("noop", "sensor"), method="penalty", value=1.0, seeds=(0,))
    config = replace(continuous_tiny(), settings={"penalty": (5.0,)}, seeds=(0,), cross_eval=cross)
    episodes = run_sweep(config, tmp_path, workers=1, log=quiet)["episodes"]
    random = episodes[episodes["pad"] == "random"]
    trained = random[random["method"] != "none"]
    pairs = trained.groupby(["trained_pilot", "pilot"]).size()
    assert set(pairs.index) == {(a, b) for a in ("noop", "sensor") for b in ("noop", "sensor")}
    assert (pairs == config.eval_episodes).all()
    assert sorted(random.loc[random["method"] == "none", "pilot"].unique()) == ["noop", "sensor"]
    assert sorted(p.name for p in (tmp_path / "baselines").iterdir()) == [
        "noop-random-continuous.parquet",
        "sensor-center-continuous.parquet",
        "sensor-random-continuous.parquet",
    ]


def test_balance_units_cuts_lopsided_populations_and_keeps_even_ones() -> None:
    runs = continuous_quick().runs()
    populations: dict[tuple, list] = {}
    for run in runs:
        populations.setdefault(run.population_key(), []).append(run)
    for members in populations.values():  # each pilot's members together, as plan_units does
        members.sort(key=lambda run: (run.pilot, run.pad))
    whole = sorted(populations.values(), key=len, reverse=True)  # kept whole: 72 and 16
    assert [len(u) for u in whole] == [72, 16]
    cut = balance_units(whole, workers=2)
    # 46 (49.6 members' shares a step, SAC's overhead 3.6) against 26 + 16 (29.6 + 19.6)
    assert [len(u) for u in cut] == [46, 26, 16]
    assert plan_units(runs, workers=2) == cut  # the units a sweep or iasa train runs
    assert sorted(run.name for unit in cut for run in unit) == sorted(run.name for run in runs)
    assert all(len({run.population_key() for run in unit}) == 1 for unit in cut)
    even = [whole[0][:32], whole[0][32:62]]
    assert balance_units(even, workers=2) is even  # any cut would leave one worker longer
    # the quick preset's 40 and 22: 34 (40 with the overhead of 6) against 22 + 6 (28 + 12)
    assert [len(u) for u in plan_units(quick().runs(), workers=2)] == [34, 22, 6]
    overhead, member = STEP_COST["continuous"]
    assert unit_cost(cut[0]) == pytest.approx(350_000 * member * (overhead + 46))
    assert balance_units(whole, workers=1) is whole


# -- the report ----------------------------------------------------------------------------


def headings(markdown: str, label: str) -> list[str]:
    return [line.replace(label, "KIND") for line in markdown.splitlines() if line.startswith("#")]


def test_the_report_of_a_continuous_sweep_has_the_discrete_ones_tables_and_says_sac(
    swept: dict[str, Path],
) -> None:
    texts = {k: (f / "report" / "summary.md").read_text() for k, f in swept.items()}
    continuous_label = ACTION_LABELS["continuous"]
    assert headings(texts["continuous"], continuous_label) == headings(
        texts["discrete"], ACTION_LABELS["discrete"]
    )
    assert texts["continuous"].startswith(f"# iasa results: continuous-tiny ({continuous_label})")
    assert continuous_label in texts["continuous"] and "SAC" not in texts["discrete"]
    assert f"| actions | {continuous_label} |" in texts["continuous"]
    assert "gate was open" in texts["continuous"] and "gate was" not in texts["discrete"]
    for figure in ("figure2_return", "figure2_success", "figure3_positions", "training_return"):
        assert f"({figure}.png)" in texts["continuous"]
        assert (swept["continuous"] / "report" / f"{figure}.svg").is_file()
    assert "tested on continuous actions with SAC copilots" in texts["continuous"]
    assert "Not in these results: tolerance, adaptive" in texts["continuous"]
    assert load_results(swept["continuous"]).actions == "continuous"


def test_results_written_before_the_actions_column_are_read_as_the_sweep_config_says(
    swept: dict[str, Path], tmp_path: Path
) -> None:
    for kind, folder in swept.items():
        for file in (*SWEEP_TABLES.values(), SWEEP_FILE):
            table = folder / file
            if file.endswith(".parquet"):
                pd.read_parquet(table).drop(columns="actions").to_parquet(tmp_path / file)
            else:
                (tmp_path / file).write_bytes(table.read_bytes())
        assert load_results(tmp_path).actions == kind
    copilots = pd.read_parquet(swept["continuous"] / "copilots.parquet")
    mixed = copilots.assign(actions=["discrete"] + ["continuous"] * (len(copilots) - 1))
    mixed.to_parquet(tmp_path / "copilots.parquet")
    with pytest.raises(ConfigError, match=r"actions 'continuous', 'discrete'; a results folder"):
        load_results(tmp_path)


# -- presets and the config ----------------------------------------------------------------


def test_continuous_quick_holds_every_method_at_350k_steps() -> None:
    config = preset("continuous-quick")
    assert config == continuous_quick() and config.actions == "continuous"
    assert config.pilots == SIMULATED_PILOTS and len(config.seeds) == 2
    assert (config.steps, config.eval_episodes, config.sac) == (350_000, 50, SACConfig())
    expected = {m: tuple(map(float, v)) for m, v in CONTINUOUS_QUICK_SETTINGS.items()}
    assert config.settings == expected and set(expected) == {
        "tolerance",
        "penalty",
        "budget",
        "adaptive",
    }
    assert all(run.actions == "continuous" for run in config.runs())


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"ddqn": DDQNConfig(batch_size=64)}, "ddqn: not used with actions 'continuous'"),
        ({"actions": "vector"}, "actions: 'vector' is not allowed; choose one of 'discrete'"),
        ({"actions": "discrete"}, "sac: only used with actions 'continuous'; leave it out"),
    ],
)
def test_bad_continuous_sweeps_are_refused_in_one_line(changes: dict, message: str) -> None:
    with pytest.raises(ConfigError) as error:
        replace(continuous_tiny(), **changes)
    assert str(error.value).startswith(message) and "\n" not in str(error.value)


CONDITIONED_FILE = """
pilots = ["sensor"]
seeds = [0]
steps = 300
eval_episodes = 2
actions = "continuous"

[settings]
budget = [5]

[conditioned]
penalty_range = [0.1, 10.0]
penalties = [0.5]
target_rates = [0.2]
calibration_episodes = 1

[sac]
hidden = [16, 16]
batch_size = 16
buffer_size = 1000
learning_starts = 100
"""


def test_a_continuous_sweep_trains_conditioned_sac_copilots_and_flies_them_at_lambdas_and_rates(
    tmp_path: Path,
) -> None:
    path = tmp_path / "dial.toml"
    path.write_text(CONDITIONED_FILE)
    config = SweepConfig.from_toml(path)
    assert SweepConfig.from_dict(config.to_dict()) == config
    labels = {run.label for run in config.runs()}
    assert labels == {"sensor__budget-5__center__continuous__s0",
                      "sensor__penalty-0.1to10__center__continuous__s0"}  # fmt: skip
    assert len(plan_units(config.runs(), workers=1)) == 1  # one number more each: one population
    tables = run_sweep(config, tmp_path / "s", workers=1, log=quiet)
    copilots = tables["copilots"]
    conditioned = copilots[copilots["method"] == "conditioned"]
    settings = set(zip(conditioned["parameter"], conditioned["value"], strict=True))
    assert settings == {("penalty", 0.5), ("target_rate", 0.2)}
    assert set(conditioned["actions"]) == {"continuous"}
    calibrated = conditioned[conditioned["parameter"] == "target_rate"]
    assert calibrated["saved_penalty"].between(0.1, 10).all()  # the lambda calibrated to
    (run,) = [run for run in config.runs() if run.conditioned]
    model = load_model(run_folder(tmp_path / "s", run))
    assert model.actions == "continuous" and model.meta["penalty_range"] == [0.1, 10.0]
    calibration = pd.read_parquet(run_folder(tmp_path / "s", run) / "calibration.parquet")
    assert set(calibration["target_rate"]) == {0.2} and len(calibration) >= 9


def test_a_continuous_sweep_file_round_trips_and_names_itself_in_errors(tmp_path: Path) -> None:
    path = tmp_path / "sac.toml"
    path.write_text(CONTINUOUS_FILE)
    config = SweepConfig.from_toml(path)
    sac = SACConfig(hidden=(16, 16), batch_size=32, buffer_size=1000, learning_starts=100)
    assert (config.name, config.actions, config.sac) == ("sac", "continuous", sac)
    data = config.to_dict()
    assert data["actions"] == "continuous" and data["sac"]["hidden"] == [16, 16]
    assert "ddqn" not in data  # SAC copilots have no Double DQN settings
    assert SweepConfig.from_dict(json.loads(json.dumps(data))) == config
    assert {(r.actions, r.sac) for r in config.runs()} == {("continuous", sac)}
    assert not {"actions", "sac"} & set(discrete_twin(config).to_dict())  # older sweeps resume
    path.write_text(CONTINUOUS_FILE + "\n[ddqn]\nbatch_size = 64\n")
    with pytest.raises(ConfigError, match=r"^.*sac\.toml: ddqn: not used with actions"):
        SweepConfig.from_toml(path)
    path.write_text(CONTINUOUS_FILE.replace("batch_size = 32", "batch = 32"))
    with pytest.raises(ConfigError, match="batch"):
        SweepConfig.from_toml(path)
