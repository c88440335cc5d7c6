"""The ``iasa`` command in a subprocess: tiny train/evaluate smoke runs and clear user errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from iasa.models import load_model

IASA = [sys.executable, "-m", "iasa.cli"]
TIMEOUT = 300


def run_iasa(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*IASA, *args], cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT, check=False
    )


def squeeze(text: str) -> str:
    """``text`` without whitespace, so a check does not depend on line wrapping."""
    return "".join(text.split())


def test_help_lists_the_commands(tmp_path: Path) -> None:
    result = run_iasa("--help", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    for command in ("rollout", "train", "evaluate", "train-pilot"):
        assert command in result.stdout


# -- smoke runs ----------------------------------------------------------------------------
TRAIN = [
    *("train", "--pilot", "sensor", "--method", "penalty", "--penalty", "0.1,1"),
    *("--seeds", "0-1", "--steps", "600", "--learning-starts", "100"),
    *("--checkpoint-window", "3", "--workers", "1", "--no-tensorboard"),
]
RUN_NAMES = {f"sensor__penalty-{v}__center__s{s}" for v in ("0.1", "1") for s in (0, 1)}


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    root = tmp_path_factory.mktemp("cli")
    out = root / "runs"
    return out, run_iasa(*TRAIN, "--out", str(out), cwd=root)


def test_train_writes_one_model_per_seed_and_value(
    trained: tuple[Path, subprocess.CompletedProcess],
) -> None:
    out, result = trained
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert {p.name for p in out.iterdir()} == RUN_NAMES
    for folder in out.iterdir():
        for name in ("model.safetensors", "model.json", "training.csv", "evaluations.csv"):
            assert (folder / name).is_file()
        model = load_model(folder)
        run = model.run
        assert run.steps == 600 and run.ddqn.learning_starts == 100 and run.pilot == "sensor"
        assert run.ddqn.checkpoint_window == 3
        assert model.meta["score"]["checkpoint"] == "training-mean"
        assert 0 < model.meta["score"]["checkpoint_step"] <= 600
        assert run.intervention.penalty in (0.1, 1.0) and run.seed in (0, 1)
        assert not (folder / "tensorboard").exists()


def test_evaluate_writes_a_parquet_episode_table(
    trained: tuple[Path, subprocess.CompletedProcess],
) -> None:
    out, _ = trained
    table_path = out.parent / "e.parquet"
    models = sorted(str(p) for p in out.iterdir())
    result = run_iasa(
        "evaluate",
        *models,
        "none",
        "--pilot",
        "sensor",
        "--episodes",
        "3",
        "--out",
        str(table_path),
        cwd=out.parent,
    )
    assert result.returncode == 0, result.stderr
    table = pd.read_parquet(table_path)
    assert len(table) == 15  # 4 copilots x 3 episodes + the pilot alone x 3
    assert table.groupby("model").size().to_dict() == {**dict.fromkeys(models, 3), "none": 3}
    assert set(table["method"]) == {"penalty", "none"}
    assert {"return", "raw_return", "intervention_rate", "outcome", "seed"} <= set(table.columns)
    assert "evaluation: mean over seeds" in result.stdout


# -- user errors ------------------------------------------------------------------------------
TRAIN_SMALL = ["train", "--pilot", "sensor", "--steps", "10", "--out", "never"]
EVALUATE_SMALL = ["evaluate", "--episodes", "1"]
BAD_INPUTS: dict[str, tuple[list[str], str]] = {
    # case: (arguments, the bad value the message must name); {tmp} is a scratch folder
    "unknown method": ([*TRAIN_SMALL, "--method", "flying"], "'flying'"),
    "unknown pilot": ([*TRAIN_SMALL, "--pilot", "nobody", "--penalty", "0.1"], "'nobody'"),
    "budget given to penalty": (
        [*TRAIN_SMALL, "--method", "penalty", "--budget", "5"],
        "budget: '5' does not belong to method 'penalty'",
    ),
    "seeds backwards": ([*TRAIN_SMALL, "--penalty", "0.1", "--seeds", "5-2"], "'5-2'"),
    "target rate above 1": (
        [*TRAIN_SMALL, "--method", "adaptive", "--target-rate", "1.5"],
        "target_rate: 1.5",
    ),
    "missing model": ([*EVALUATE_SMALL, "{tmp}/no/such/model"], "{tmp}/no/such/model"),
    "truncated model": ([*EVALUATE_SMALL, "{tmp}/truncated"], "{tmp}/truncated"),
    "out not csv or parquet": (
        [*EVALUATE_SMALL, "none", "--pilot", "sensor", "--out", "{tmp}/x.txt"],
        "x.txt",
    ),
    "out refused before any model is read": (
        [*EVALUATE_SMALL, "{tmp}/no/such/model", "--out", "{tmp}/y.txt"],
        "y.txt",
    ),
    "none without pilot": ([*EVALUATE_SMALL, "none"], "--pilot"),
    # paths are user text, not Rich markup
    "path with brackets": ([*EVALUATE_SMALL, "{tmp}/[old]/model"], "{tmp}/[old]/model"),
    "path with closing tag": ([*EVALUATE_SMALL, "{tmp}/a[/]b"], "{tmp}/a[/]b"),
    "penalty range on adaptive": (
        [*TRAIN_SMALL, "--method", "adaptive", "--target-rate", "0.1", "--penalty-range", "1,2"],
        "penalty-range: '1,2' does not belong to method 'adaptive'",
    ),
    "penalty range and a penalty": (
        [*TRAIN_SMALL, "--penalty-range", "0.1,1", "--penalty", "0.5"],
        "penalty: '0.5' cannot be given with --penalty-range",
    ),
    "penalty range backwards": ([*TRAIN_SMALL, "--penalty-range", "5,1"], "'5,1'"),
    "penalty range with zero": ([*TRAIN_SMALL, "--penalty-range", "0,1"], "0 < LOW < HIGH"),
    "penalty range not numbers": ([*TRAIN_SMALL, "--penalty-range", "a,b"], "'a,b'"),
    "unknown dual rule": (
        [*TRAIN_SMALL, "--method", "adaptive", "--target-rate", "0.1", "--dual", "fast"],
        "dual: 'fast'",
    ),
    "dual rule on penalty": ([*TRAIN_SMALL, "--penalty", "1", "--dual", "pid"], "dual: 'pid'"),
    "conditioned without a lambda": ([*EVALUATE_SMALL, "{tmp}/conditioned"], "--penalty LAMBDA"),
    "conditioned outside its range": (
        [*EVALUATE_SMALL, "{tmp}/conditioned", "--penalty", "20"],
        "penalty: 20.0 is not allowed",
    ),
    "calibrating a plain model": (
        [*EVALUATE_SMALL, "{tmp}/plain", "--target-rate", "0.2"],
        "{tmp}/plain is not conditioned on the penalty",
    ),
    "calibrating to an impossible rate": (
        [*EVALUATE_SMALL, "{tmp}/conditioned", "--target-rate", "1.5"],
        "target_rate: 1.5",
    ),
    "penalty and target rate": (
        [*EVALUATE_SMALL, "{tmp}/conditioned", "--target-rate", "0.2", "--penalty", "1"],
        "give one of them",
    ),
}
# Each subprocess pays PyTorch's import (seconds on a busy machine), so these run
# as real processes, all at once; every case also runs through ``main`` in-process.
IN_SUBPROCESS = ("unknown method", "target rate above 1", "truncated model")


def make_model(folder: Path, conditioned: bool = False) -> None:
    from iasa.interventions import InterventionConfig
    from iasa.learning.config import RunConfig
    from iasa.learning.network import StackedMLP
    from iasa.models import save_model

    method = {"penalty_range": (0.1, 10)} if conditioned else {"penalty": 0.1}
    run = RunConfig(pilot="sensor", intervention=InterventionConfig("penalty", **method))
    inputs = 15 if conditioned else 14
    save_model(folder, run, StackedMLP([inputs, 64, 64, 6], [0]).member_state(0), 0.1)


def make_truncated_model(folder: Path) -> None:
    make_model(folder)
    weights = folder / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("bad")
    make_truncated_model(tmp / "truncated")
    make_model(tmp / "plain")
    make_model(tmp / "conditioned", conditioned=True)
    return tmp


def case_arguments(case: str, tmp: Path) -> tuple[list[str], str]:
    args, bad = BAD_INPUTS[case]
    return [a.replace("{tmp}", str(tmp)) for a in args], bad.replace("{tmp}", str(tmp))


def assert_clear_error(returncode: int, stderr: str, bad: str) -> None:
    assert "Traceback" not in stderr
    assert returncode != 0
    assert stderr.startswith("error: ")
    assert squeeze(bad) in squeeze(stderr)


@pytest.fixture(scope="module")
def bad_processes(scratch: Path) -> dict[str, tuple[int, str]]:
    """The subprocess cases, started at once; case -> (exit code, stderr)."""
    started = {
        case: subprocess.Popen(
            [*IASA, *case_arguments(case, scratch)[0]],
            cwd=scratch,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for case in IN_SUBPROCESS
    }
    finished = {}
    for case, process in started.items():
        _, stderr = process.communicate(timeout=TIMEOUT)
        finished[case] = (process.returncode, stderr)
    return finished


@pytest.mark.parametrize("case", IN_SUBPROCESS)
def test_bad_input_process_exits_with_an_error_line_naming_the_value(
    bad_processes: dict[str, tuple[int, str]], scratch: Path, case: str
) -> None:
    returncode, stderr = bad_processes[case]
    assert_clear_error(returncode, stderr, case_arguments(case, scratch)[1])


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_makes_main_exit_with_an_error_line_naming_the_value(
    scratch: Path, case: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from iasa import cli

    args, bad = case_arguments(case, scratch)
    monkeypatch.chdir(scratch)
    monkeypatch.setattr(sys, "argv", ["iasa", *args])
    with pytest.raises(SystemExit) as exit_info:  # any other exception is a traceback
        cli.main()
    assert_clear_error(exit_info.value.code, capsys.readouterr().err, bad)


def test_a_conditioned_copilot_trains_and_is_evaluated_at_a_lambda_and_a_rate(
    tmp_path: Path,
) -> None:
    train = [
        *("train", "--pilot", "sensor", "--method", "penalty", "--penalty-range", "0.1,10"),
        *("--seeds", "0", "--steps", "400", "--learning-starts", "100", "--workers", "1"),
        *("--no-tensorboard", "--out", "runs"),
    ]
    assert run_iasa(*train, cwd=tmp_path).returncode == 0
    model = load_model(tmp_path / "runs" / "sensor__penalty-0.1to10__center__s0")
    assert model.conditioned and model.meta["penalty_range"] == [0.1, 10.0]
    args = ["evaluate", "runs/sensor__penalty-0.1to10__center__s0", "--episodes", "2"]
    at = run_iasa(*args, "--penalty", "0.5", "--out", "at.csv", cwd=tmp_path)
    assert at.returncode == 0, at.stderr
    assert (pd.read_csv(tmp_path / "at.csv")["penalty"] == 0.5).all()
    rate = run_iasa(
        *args, "--target-rate", "0.2", "--calibration-episodes", "1", "--out", "c.csv", cwd=tmp_path
    )
    assert rate.returncode == 0, rate.stderr
    assert "for target rate 0.2" in rate.stdout
    table = pd.read_csv(tmp_path / "c.csv")
    assert (table["parameter"] == "target_rate").all() and table["penalty"].between(0.1, 10).all()


def test_a_long_error_message_stays_on_one_line(bad_processes: dict[str, tuple[int, str]]) -> None:
    # the message names a long temporary path; users and log parsers expect one line
    _, stderr = bad_processes["truncated model"]
    assert len(stderr.strip().splitlines()) == 1, stderr
