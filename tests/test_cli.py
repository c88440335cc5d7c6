"""The ``iasa`` command in a subprocess: every command once on a tiny budget, clear user errors.

``rollout`` runs in a subprocess in ``test_no_copilot.py``; the others run here.
"""

from __future__ import annotations

import importlib.metadata
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from cli_helpers import IASA, TIMEOUT, run_iasa
from run_names import folder_of, labels_in

import iasa
from iasa.experiments.presets import tiny
from iasa.models import load_model
from iasa.schema import (
    CHECKPOINT_EVALUATIONS_FILE,
    CURVE_FILE,
    EVALUATION_FILE,
    SWEEP_FILE,
    SWEEP_TABLES,
)


def squeeze(text: str) -> str:
    """``text`` without whitespace, so a check does not depend on line wrapping."""
    return "".join(text.split())


def listed_commands(help_text: str) -> list[str]:
    """The command names of ``--help``'s command list, in order (Rich panel or plain Click).

    A name starts its row (after the panel's border); wrapped descriptions do not.
    """
    lines = help_text.splitlines()
    start = next(i for i, line in enumerate(lines) if "Commands" in line)
    names = []
    for line in lines[start + 1 :]:
        if not line.strip() or line.startswith(("╰", "+")):  # the end of the list
            break
        if match := re.match(r"^[│|]? {1,2}([a-z][\w-]*)(\s|$)", line):
            names.append(match.group(1))
    return names


def test_listed_commands_reads_whole_names_not_descriptions() -> None:
    panel = "\n".join(
        [
            "╭─ Commands ─────╮",
            "│ train-pilot   Train the optimal pilot and   │",
            "│               train it again.               │",
            "│ version       Print the version.            │",
            "╰────────────────╯",
        ]
    )
    assert listed_commands(panel) == ["train-pilot", "version"]  # not "train"
    plain = (
        "Commands:\n  sweep      Train and evaluate\n             every seed.\n  report  Write\n"
    )
    assert listed_commands(plain) == ["sweep", "report"]


def test_help_lists_every_command_by_its_whole_name(tmp_path: Path) -> None:
    import typer

    from iasa.cli import app

    result = run_iasa("--help", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    listed = listed_commands(result.stdout)
    assert {"rollout", "train", "evaluate", "train-pilot", "sweep", "reproduce", "version"} <= set(
        listed
    )
    registered = typer.main.get_command(app).commands
    assert sorted(listed) == sorted(registered)  # each once, none missing, none made up


# -- smoke runs ----------------------------------------------------------------------------
TRAIN = [
    *("train", "--pilot", "sensor", "--method", "penalty", "--penalty", "0.1,1"),
    *("--seeds", "0-1", "--steps", "600", "--learning-starts", "100"),
    *("--checkpoint", "training-mean", "--checkpoint-window", "3"),
    *("--workers", "1", "--no-tensorboard"),
]
RUN_LABELS = {f"sensor__penalty-{v}__center__s{s}" for v in ("0.1", "1") for s in (0, 1)}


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
    assert labels_in(out) == RUN_LABELS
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


def test_train_evaluates_for_the_kept_weights_as_often_as_asked(tmp_path: Path) -> None:
    args = ["train", "--pilot", "sensor", "--penalty", "0.5", "--seeds", "0", "--steps", "600"]
    args += ["--learning-starts", "100", "--eval-every", "200", "--no-tensorboard"]
    result = run_iasa(*args, "--score-episodes", "0", "--out", str(tmp_path / "runs"), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    (folder,) = (tmp_path / "runs").iterdir()
    model = load_model(folder)
    assert model.run.eval_every == 200 and model.meta["score"]["checkpoint"] == "evaluation"
    assert pd.read_csv(folder / "evaluations.csv")["step"].tolist() == [200, 400, 600]
    assert model.meta["score"]["checkpoint_step"] in (200, 400, 600)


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
    assert {"return", "penalised_return", "intervention_rate", "outcome"} <= set(table.columns)
    assert "raw_return" not in table
    assert "evaluation: mean over seeds" in result.stdout


def test_version_prints_the_installed_package_version(tmp_path: Path) -> None:
    result = run_iasa("version", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == iasa.__version__ == importlib.metadata.version("iasa")


PILOT_SEEDS = (0, 1)


@pytest.fixture(scope="module")
def trained_pilots(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, subprocess.CompletedProcess]:
    root = tmp_path_factory.mktemp("pilot")
    args = ["train-pilot", "--seeds", "0,1", "--steps", "400", "--eval-every", "200"]
    args += ["--eval-episodes", "2", "--workers", "1", "--out", "pilots"]
    return root / "pilots", run_iasa(*args, cwd=root)


def test_train_pilot_writes_a_run_per_seed_and_the_best(
    trained_pilots: tuple[Path, subprocess.CompletedProcess],
) -> None:
    out, result = trained_pilots
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert (out / "best").is_dir()
    assert labels_in(out) == {f"pilot__center__s{s}" for s in PILOT_SEEDS}
    for seed in PILOT_SEEDS:
        folder = folder_of(out, f"pilot__center__s{seed}")
        run = load_model(folder).run
        assert run.pilot is None and run.intervention is None and run.seed == seed
        assert run.steps == 400 and run.eval_every == 200 and run.eval_episodes == 2
        assert len(pd.read_csv(folder / CURVE_FILE)) > 0
        evaluations = pd.read_csv(folder / CHECKPOINT_EVALUATIONS_FILE)
        assert evaluations["step"].tolist() == [200, 400]  # every --eval-every steps
        assert any((folder / "tensorboard").iterdir())
    best = load_model(out / "best")
    assert best.meta["kind"] == "pilot"
    assert best.meta["command"].startswith("iasa train-pilot --seeds 0,1")
    assert best.meta["score"]["selected_from_seeds"] == list(PILOT_SEEDS)


def test_train_pilot_keeps_the_seed_with_the_best_checkpoint_evaluation(
    trained_pilots: tuple[Path, subprocess.CompletedProcess],
) -> None:
    out, result = trained_pilots
    assert result.returncode == 0, result.stderr
    best = load_model(out / "best")
    scores = {
        seed: load_model(folder_of(out, f"pilot__center__s{seed}")).meta["score"]
        for seed in PILOT_SEEDS
    }
    chosen = best.meta["score"]["selected_seed"]
    assert scores[chosen]["best_eval_penalised_return"] == max(
        score["best_eval_penalised_return"] for score in scores.values()
    )
    kept = load_model(folder_of(out, f"pilot__center__s{chosen}"))
    assert best.state.keys() == kept.state.keys()
    for name, weights in best.state.items():
        np.testing.assert_array_equal(weights, kept.state[name])
    assert f"bestpilot:seed{chosen}," in squeeze(result.stdout)


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """``iasa sweep --preset tiny``, then ``iasa reproduce --preset tiny`` on its folder."""
    root = tmp_path_factory.mktemp("sweep")
    out = root / "results"
    common = ["--preset", "tiny", "--out", str(out), "--workers", "1"]
    sweep = run_iasa("sweep", *common, cwd=root)
    weights = {p.parent.name: p.read_bytes() for p in out.glob("runs/*/model.safetensors")}
    reproduce = run_iasa("reproduce", *common, cwd=root)
    return {"out": out, "sweep": sweep, "weights": weights, "reproduce": reproduce}


def test_sweep_trains_and_evaluates_every_run_and_writes_the_tables(swept: dict) -> None:
    out, result = swept["out"], swept["sweep"]
    assert result.returncode == 0, result.stderr
    config = tiny()
    runs = config.runs()
    assert {p.name for p in (out / "runs").iterdir()} == {run.name for run in runs}
    for run in runs:
        folder = out / "runs" / run.name
        assert load_model(folder).run == run
        for name in (EVALUATION_FILE, CURVE_FILE):
            assert (folder / name).is_file()
    assert (out / SWEEP_FILE).is_file()
    tables = {name: pd.read_parquet(out / file) for name, file in SWEEP_TABLES.items()}
    episodes = tables["episodes"]
    trained = episodes[episodes["method"] != "none"]
    assert len(trained) == len(runs) * config.eval_episodes
    assert len(episodes) == len(trained) + config.eval_episodes  # and the pilot alone
    assert len(tables["copilots"]) == len(runs) + 1
    assert set(tables["training"]["seed"]) == set(config.seeds)
    assert f"{len(runs) + 1}copilot/baselinerows" in squeeze(result.stdout)


def test_reproduce_resumes_the_finished_sweep_and_writes_the_report(swept: dict) -> None:
    out, result = swept["out"], swept["reproduce"]
    assert swept["sweep"].returncode == 0, swept["sweep"].stderr
    assert result.returncode == 0, result.stderr
    runs = tiny().runs()
    assert f"{len(runs)} already done" in result.stdout  # nothing trained again
    after = {p.parent.name: p.read_bytes() for p in out.glob("runs/*/model.safetensors")}
    assert after == swept["weights"] and len(after) == len(runs)
    report = out / "report"
    html = (report / "report.html").read_text()
    assert "<img" in html and "data:image/png;base64," in html  # self-contained figures
    markdown = (report / "summary.md").read_text()
    figures = re.findall(r"\]\(([\w-]+\.png)\)", markdown)
    assert figures and all((report / name).is_file() for name in figures)
    assert "wrote" in result.stdout and "report.html" in squeeze(result.stdout)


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
    "pieces without a range": (
        [*TRAIN_SMALL, "--penalty", "1", "--pieces", "3"],
        "pieces: 3 needs --penalty-range LOW,HIGH",
    ),
    "one piece": (
        [*TRAIN_SMALL, "--penalty-range", "0.1,30", "--pieces", "1"],
        "pieces: 1 is not allowed; it must be a whole number from 2 to 10",
    ),
    "one piece range": (
        [*TRAIN_SMALL, "--piece-range", "0.1,1"],
        "piece_range: '0.1,1' is not allowed; it must be two or more ranges",
    ),
    "piece ranges with a gap": (
        [*TRAIN_SMALL, "--piece-range", "2,30", "--piece-range", "0.1,1"],
        "piece_range: 0.1,1 and 2,30 leave a gap",
    ),
    "piece ranges one inside the other": (
        [*TRAIN_SMALL, "--piece-range", "0.1,30", "--piece-range", "1,2"],
        "piece_range: 0.1,30 and 1,2 lie one inside the other",
    ),
    "piece ranges and a penalty range": (
        [
            *TRAIN_SMALL,
            "--penalty-range",
            "0.1,30",
            *("--piece-range", "0.1,1"),
            "--piece-range",
            "1,30",
        ],
        "piece_range: cannot be given with --penalty-range or --pieces",
    ),
    "piece ranges on tolerance": (
        [*TRAIN_SMALL, "--method", "tolerance", "--piece-range", "0.1,1", "--piece-range", "1,3"],
        "piece-range: '0.1,1 1,3' does not belong to method 'tolerance'",
    ),
    "piece range backwards": (
        [*TRAIN_SMALL, "--piece-range", "1,0.1", "--piece-range", "1,3"],
        "'1,0.1'",
    ),
    "normalise and decompose": (
        [*TRAIN_SMALL, "--penalty-range", "0.1,1", "--normalise", "--decompose"],
        "normalise and decompose: choose one",
    ),
    "normalise without a range": (
        [*TRAIN_SMALL, "--penalty", "1", "--normalise"],
        "normalise: True belongs to a conditioned copilot",
    ),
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


@pytest.mark.parametrize("flags", [(), ("--decompose",)])
def test_a_conditioned_copilot_trains_and_is_evaluated_at_a_lambda_and_a_rate(
    tmp_path: Path, flags: tuple[str, ...]
) -> None:
    train = [
        *("train", "--pilot", "sensor", "--method", "penalty", "--penalty-range", "0.1,10"),
        *("--seeds", "0", "--steps", "400", "--learning-starts", "100", "--workers", "1"),
        *("--no-tensorboard", "--out", "runs", *flags),
    ]
    assert run_iasa(*train, cwd=tmp_path).returncode == 0
    label = "penalty-0.1to10-decompose" if flags else "penalty-0.1to10"
    folder = folder_of(tmp_path / "runs", f"sensor__{label}__center__s0")
    model = load_model(folder)
    assert model.conditioned and model.meta["penalty_range"] == [0.1, 10.0]
    assert model.meta["network"]["sizes"][-1] == (12 if flags else 6)
    args = ["evaluate", str(folder), "--episodes", "2"]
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


def test_pieces_train_one_copilot_per_piece_and_join_them(tmp_path: Path) -> None:
    train = [
        *("train", "--pilot", "sensor", "--method", "penalty", "--penalty-range", "0.1,30"),
        *("--pieces", "2", "--seeds", "0", "--steps", "300", "--learning-starts", "100"),
        *("--workers", "1", "--no-tensorboard", "--score-episodes", "0", "--out", "runs"),
    ]
    done = run_iasa(*train, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    for label in ("penalty-0.1to1.7", "penalty-1.7to30"):
        assert load_model(folder_of(tmp_path / "runs", f"sensor__{label}__center__s0")).conditioned
    joined = [folder_of(tmp_path / "runs", "sensor__penalty-0.1to30-2pieces__center__s0")]
    pieced = load_model(joined[0])
    assert [p.run.intervention.penalty_range for p in pieced.pieces] == [(0.1, 1.7), (1.7, 30.0)]
    assert f"joined 2 pieces of seed 0: runs/{joined[0].name}" in done.stdout
    flown = run_iasa(
        "evaluate", str(joined[0]), "--penalty", "5", "--episodes", "1", "--out", "e.csv",
        cwd=tmp_path,
    )  # fmt: skip
    assert flown.returncode == 0, flown.stderr
    assert (pd.read_csv(tmp_path / "e.csv")["penalty"] == 5.0).all()


def test_piece_ranges_train_overlapping_pieces_and_join_them(tmp_path: Path) -> None:
    train = [
        *("train", "--pilot", "sensor", "--method", "penalty", "--piece-range", "1,30"),
        *("--piece-range", "0.1,2", "--seeds", "0", "--steps", "300", "--learning-starts", "100"),
        *("--workers", "1", "--no-tensorboard", "--score-episodes", "0", "--out", "runs"),
    ]
    done = run_iasa(*train, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    name = "sensor__penalty-0.1to30-pieces-0.1to2-1to30__center__s0"
    pieced = load_model(folder_of(tmp_path / "runs", name))
    assert [p.run.intervention.penalty_range for p in pieced.pieces] == [(0.1, 2.0), (1.0, 30.0)]
    assert pieced.run.intervention.penalty_range == (0.1, 30.0)
    assert [pieced.piece_at(x)[0] for x in (1.41, 1.42)] == [0, 1]  # sqrt(2): the overlap's middle


def test_a_long_error_message_stays_on_one_line(bad_processes: dict[str, tuple[int, str]]) -> None:
    # the message names a long temporary path; users and log parsers expect one line
    _, stderr = bad_processes["truncated model"]
    assert len(stderr.strip().splitlines()) == 1, stderr
