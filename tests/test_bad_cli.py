"""Bad command lines, as a user types them: each is refused with one line naming what is
wrong, exit code 2, no traceback, and nothing written (``test_bad_inputs.py`` holds the
sweep-file and config table; this one goes through ``iasa`` in a subprocess)."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import run_iasa

from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.models import observation_layout, save_model

TRAIN = ["train", "--steps", "50", "--out", "runs"]
ADAPTIVE = [*TRAIN, "--method", "adaptive", "--target-rate", "0.3"]

ROWS: list[tuple[list[str], str]] = [
    ([*TRAIN, "--penalty", "0.5", "--seeds", "0.7"], "--seeds: '0.7' is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--seeds", "3-1"], "--seeds: '3-1' is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--seeds", "0,0"], "0 is repeated"),
    ([*TRAIN, "--penalty", "abc"], "--penalty: 'abc' is not allowed"),
    ([*TRAIN, "--penalty", "nan"], "--penalty: 'nan' is not allowed"),
    ([*TRAIN, "--method", "budget", "--budget", "2.5"], "whole numbers"),
    ([*TRAIN, "--penalty", "0.5", "--learning-rate", "nan"], "learning_rate: nan is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--learning-rate", "-1"], "learning_rate: -1.0 is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--batch-size", "0"], "batch_size: 0 is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--pilot", "bogus"], "pilot: 'bogus' is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--pilot", "noisy:p=2"], "p: 2.0 is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--pad", "moon"], "pad: 'moon' is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--executor", "spark"], "--executor: 'spark' is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--address", "x:1"], "--address: 'x:1' is not allowed"),
    ([*TRAIN, "--method", "adaptive", "--target-rate", "1.5"], "target_rate: 1.5 is not allowed"),
    ([*TRAIN, "--method", "magic"], "method: 'magic' is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--alpha", "0.3"], "alpha: '0.3' does not belong"),
    ([*TRAIN, "--method", "penalty"], "penalty: missing"),
    (
        [*TRAIN, "--penalty", "0.5", "--eval-every", "100", "--checkpoint", "final"],
        "--eval-every: 100 sets when the evaluation rule evaluates, but --checkpoint is 'final'",
    ),
    (
        [*ADAPTIVE, "--eval-every", "100", "--adaptive-checkpoint", "within"],
        "--adaptive-checkpoint is 'within'",
    ),
    (["evaluate", "no-such-model"], "model no-such-model: no such file or folder"),
    (["evaluate", "none"], "pilot: missing; 'none' (the pilot alone) needs --pilot"),
    (["evaluate", "model", "--pad", "bogus"], "pad: 'bogus' is not allowed"),
    (["evaluate", "model", "--pad", "random"], "does not fit model model, trained on the center"),
    (["evaluate", "model", "--seed", "-5"], "--seed: -5 is not allowed"),
    (["evaluate", "model", "--out", "table.txt"], "end it in .csv or .parquet"),
    (["evaluate", "model", "--penalty", "0.5"], "not conditioned"),
    (["evaluate", "model", "./model"], "models: model is given twice"),
    (["rollout", "--seed", "-5"], "--seed: -5 is not allowed"),
    (["rollout", "--copilot", "magic"], "copilot: 'magic' is not allowed"),
    ([*TRAIN, "--penalty", "0.5", "--snapshot-every", "nan"], "--snapshot-every: nan is not"),
    (["sweep", "--preset", "tiny", "--snapshot-every", "inf"], "--snapshot-every: inf is not"),
    (["sweep", "--preset", "tiny", "--snapshot-every", "-1"], "--snapshot-every"),
    (["sweep", "--preset", "huge"], "preset: 'huge' is not allowed"),
    (["sweep"], "give exactly one of --preset NAME or --config FILE.toml"),
    (["sweep", "--config", "missing.toml"], "missing.toml: no such file"),
    (["sweep", "--preset", "tiny", "--executor", "spark"], "--executor: 'spark' is not allowed"),
    (["report", "no-results"], "results: no-results is not a folder"),
    (["train-pilot", "--from-sessions", "s", "--pad", "random"], "--pad: not used with"),
    (["train-pilot", "--max-epochs", "5"], "--max-epochs: only used with --from-sessions"),
    # what the command-line parser refuses before any of ours runs, in one line too
    (["train", "--steps", "1e3"], "--steps: '1e3' is not allowed: Input should be a valid integer"),
    (["train", "--steps=abc"], "--steps: 'abc' is not allowed"),
    (["sweep", "--preset", "tiny", "--workers", "1.5"], "--workers: '1.5' is not allowed"),
    (["play", "--fps", "fast"], "--fps: 'fast' is not allowed"),
    (["train", "--nope"], "No such option: --nope (see 'iasa train --help')"),
    (["train", "--pilot"], "Option '--pilot' requires an argument (see 'iasa train --help')"),
    (["evaluate"], "Missing argument 'models' (see 'iasa evaluate --help')"),
    (["fly"], "No such command 'fly' (see 'iasa --help')"),
]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding one small centre-pad penalty copilot, ``model``."""
    folder = tmp_path_factory.mktemp("cli-bad")
    run = RunConfig(
        "sensor", InterventionConfig("penalty", penalty=0.5), ddqn=DDQNConfig(hidden=(8,))
    )
    net = StackedMLP([len(observation_layout("center", "penalty")), 8, 6], [0])
    save_model(folder / "model", run, net.member_state(0), 0.5)
    return folder


@pytest.mark.parametrize(("args", "fragment"), ROWS, ids=[" ".join(a) for a, _ in ROWS])
def test_a_bad_command_line_is_refused_in_one_line_and_writes_nothing(
    workdir: Path, args: list[str], fragment: str
) -> None:
    before = sorted(p.relative_to(workdir) for p in workdir.rglob("*"))
    done = run_iasa(*args, cwd=workdir)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert fragment in done.stderr, done.stderr
    assert "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert sorted(p.relative_to(workdir) for p in workdir.rglob("*")) == before
