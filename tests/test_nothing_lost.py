"""Nothing lost: finished runs kept, folders of other runs refused, outputs checked before
work (as a non-root user), interrupts that stop at once and say how to resume."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import IASA

import iasa.io as iasa_io
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.io import write_atomic
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.runner import recorded_run, result_files, train_runs
from iasa.models import load_model, save_model

TINY = DDQNConfig(hidden=(16,), learning_starts=50, buffer_size=500, checkpoint_window=0)
NOBODY = 65534


def run(seed: int = 0, steps: int = 200, penalty: float = 0.5) -> RunConfig:
    intervention = InterventionConfig("penalty", penalty=penalty)
    return RunConfig("sensor", intervention, seed=seed, steps=steps, ddqn=TINY)


def weights(folder: Path) -> bytes:
    return (folder / "model.safetensors").read_bytes()


# -- run identity and overwrite protection ---------------------------------------------


def test_a_finished_run_is_kept_and_a_changed_one_gets_its_own_folder(tmp_path: Path) -> None:
    runs = [run(0), run(1)]
    first = train_runs(runs, tmp_path, workers=1, tensorboard=False)
    before = {r.run.name: weights(tmp_path / r.run.name) for r in first}
    messages: list[str] = []
    again = train_runs(runs, tmp_path, workers=1, tensorboard=False, log=messages.append)
    assert all(r.reloaded for r in again) and "2 of 2 runs already trained" in messages[0]
    for old, new in zip(first, again, strict=True):
        assert new.run == old.run and new.checkpoint_step == old.checkpoint_step
        for name, value in old.state.items():
            np.testing.assert_array_equal(new.state[name], value)
        assert weights(tmp_path / new.run.name) == before[new.run.name]  # not rewritten
    longer = replace(runs[0], steps=300)  # the "--steps 1000 over a 2,000-step run"
    assert longer.label == runs[0].label and longer.name != runs[0].name
    (trained,) = train_runs([longer], tmp_path, workers=1, tensorboard=False)
    assert not trained.reloaded
    assert weights(tmp_path / runs[0].name) == before[runs[0].name]  # the shorter run is intact
    assert load_model(tmp_path / longer.name).run.steps == 300


def test_a_folder_holding_another_run_is_refused_unless_overwrite(tmp_path: Path) -> None:
    (kept,) = train_runs([run(0)], tmp_path, workers=1, tensorboard=False)
    other = run(0, penalty=2.0)
    shutil.copytree(tmp_path / kept.run.name, tmp_path / other.name)  # e.g. a renamed folder
    original = weights(tmp_path / other.name)
    with pytest.raises(ConfigError, match=r"holds a different run .*--overwrite"):
        train_runs([other], tmp_path, workers=1, tensorboard=False)
    assert weights(tmp_path / other.name) == original  # refused before any training
    (replaced,) = train_runs([other], tmp_path, workers=1, tensorboard=False, overwrite=True)
    assert not replaced.reloaded and load_model(tmp_path / other.name).run == other


class KilledError(Exception):
    """Stands for a kill between two writes."""


def test_a_rewrite_killed_part_way_leaves_an_unfinished_folder_not_old_beside_new(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (kept,) = train_runs([run(0)], tmp_path, workers=1, tensorboard=False)
    folder = tmp_path / kept.run.name
    calls = []

    def dies_on_the_second_file(path: Path, write) -> None:
        calls.append(path.name)
        if len(calls) == 2:
            raise KilledError  # killed between two files of the rewrite
        write_atomic(path, write)

    monkeypatch.setattr(iasa_io, "write_atomic", dies_on_the_second_file)
    with pytest.raises(KilledError):
        iasa_io.write_files(folder, result_files(kept))
    assert recorded_run(folder) is None  # unfinished: the next run trains it again
    calls.clear()
    with pytest.raises(KilledError):
        save_model(folder, kept.run, kept.state, kept.penalty)  # weights, then sidecar
    assert calls == ["model.safetensors", "model.json"] and recorded_run(folder) is None


def test_a_killed_run_restarts_cleanly_without_stale_files(tmp_path: Path) -> None:
    spec = run(0)
    folder = tmp_path / spec.name
    (folder / "tensorboard").mkdir(parents=True)
    stale = folder / "tensorboard" / "events.out.tfevents.0.killed"
    stale.write_bytes(b"old")
    leftover = folder / ".training.csv.x1y2.tmp"  # a write killed by SIGKILL
    leftover.touch()
    (result,) = train_runs([spec], tmp_path, workers=1, tensorboard=True)
    assert not result.reloaded and load_model(folder).run == spec
    assert not stale.exists() and not leftover.exists()
    assert list((folder / "tensorboard").iterdir())  # this run's own scalars


# -- outputs checked before any work, as a user without root's powers ----------------------


@pytest.fixture
def shared_dir() -> Iterator[Path]:
    """A folder that another user may read (pytest's tmp_path is private to root)."""
    folder = Path(tempfile.mkdtemp(prefix="iasa-test-"))
    folder.chmod(0o755)
    yield folder
    for path in folder.rglob("*"):
        if path.is_dir():
            path.chmod(0o755)
    shutil.rmtree(folder)


def run_unprivileged(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """``iasa ARGS`` as a non-root user: as is when not root, else dropping to ``nobody``.

    Root ignores file modes, so a root test would prove nothing. The child imports
    what the commands need first (the interpreter may live where ``nobody`` cannot read).
    """
    if os.geteuid() != 0:
        command = [*IASA, *args]
    else:
        code = (
            "import os, sys\n"
            "import iasa.cli, iasa.learning.runner, iasa.experiments.sweep, iasa.evaluation\n"
            "import iasa.progress, rich.progress, iasa.io\n"
            f"os.setgid({NOBODY}); os.setuid({NOBODY})\n"
            f"sys.argv = ['iasa', *{args!r}]\n"
            "iasa.cli.main()\n"
        )
        command = [sys.executable, "-c", code]
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    ("command", "message"),
    [
        (["train", "--steps", "100", "--penalty", "0.5", "--out", "ro/runs"], "cannot write"),
        (["sweep", "--preset", "tiny", "--out", "ro/sweep"], "cannot write"),
        (["evaluate", "model", "--episodes", "1", "--out", "ro/e.csv"], "cannot write"),
        (["evaluate", "model", "--episodes", "1", "--out", "table.csv"], "is a folder"),
        (["train", "--steps", "100", "--penalty", "0.5", "--out", "model/model.json"], "is a file"),
    ],
)
def test_an_output_that_cannot_be_written_is_refused_before_any_work(
    shared_dir: Path, command: list[str], message: str
) -> None:
    spec = run(0)
    from iasa.learning.network import StackedMLP
    from iasa.models import observation_layout

    net = StackedMLP([len(observation_layout("center", "penalty")), 16, 6], [0])
    save_model(shared_dir / "model", spec, net.member_state(0), 0.5)
    for path in (shared_dir / "model").iterdir():
        path.chmod(0o644)
    (shared_dir / "model").chmod(0o755)
    (shared_dir / "table.csv").mkdir()  # a folder where a file is asked for
    (shared_dir / "ro").mkdir(mode=0o555)
    (shared_dir / "ro").chmod(0o555)
    started = time.perf_counter()
    result = run_unprivileged(command, shared_dir)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert list((shared_dir / "ro").iterdir()) == []
    assert time.perf_counter() - started < 60  # refused up front, not after training


def test_a_refused_evaluation_leaves_no_folder_made_for_its_table(tmp_path: Path) -> None:
    """``--out new/folders/t.csv`` is checked up front by making its folders; a command
    refused afterwards (here: a plain copilot asked for ``--target-rate``) removes them."""
    spec = run(0)
    from iasa.learning.network import StackedMLP
    from iasa.models import observation_layout

    net = StackedMLP([len(observation_layout("center", "penalty")), 16, 6], [0])
    save_model(tmp_path / "model", spec, net.member_state(0), 0.5)
    out = tmp_path / "new" / "folders" / "t.csv"
    result = subprocess.run(
        [*IASA, "evaluate", str(tmp_path / "model"), "--target-rate", "0.2", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 2 and "not conditioned on the penalty" in result.stderr
    assert not (tmp_path / "new").exists()
    (tmp_path / "kept").mkdir()  # a folder that was there stays
    assert iasa_io.check_writable_file(tmp_path / "kept" / "a" / "t.csv") == (
        tmp_path / "kept" / "a" / "t.csv"
    )
    assert [p.name for p in tmp_path.joinpath("kept").iterdir()] == []


# -- one command per folder -----------------------------------------------------------------


HOLD = """
import sys, time
from iasa.io import FolderLock
FolderLock(sys.argv[1]).__enter__()
print("held", flush=True)
time.sleep(120)
"""


def test_a_folder_in_use_is_refused_untouched_and_freed_when_its_holder_is_killed(
    tmp_path: Path,
) -> None:
    from iasa.experiments.presets import tiny
    from iasa.experiments.sweep import run_sweep
    from iasa.io import LOCK_FILE, FolderLock

    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        leftover = tmp_path / ".episodes.parquet.x.tmp"  # the holder's write in progress
        leftover.write_bytes(b"half")
        said = f"{tmp_path} is in use by another iasa command (process {holder.pid})"
        with pytest.raises(ConfigError, match=re.escape(said)):
            run_sweep(tiny(), tmp_path, workers=1, log=lambda _: None)
        with pytest.raises(ConfigError, match="in use"):
            train_runs([run(0)], tmp_path, workers=1, tensorboard=False)
        assert leftover.read_bytes() == b"half"  # not removed as a killed write's
        assert not (tmp_path / "sweep.json").exists()  # nothing written
    finally:
        holder.kill()  # SIGKILL: the holder cannot release anything itself
        holder.wait()
    # the system released it; a second holder is refused, even in one process
    with FolderLock(tmp_path), pytest.raises(ConfigError, match=f"process {os.getpid()}"):
        FolderLock(tmp_path).__enter__()
    with FolderLock(tmp_path):  # and released again on leaving, its file removed
        assert (tmp_path / LOCK_FILE).read_text() == f"{os.getpid()}\n"
    assert not (tmp_path / LOCK_FILE).exists()


def test_a_sweep_starts_in_a_folder_holding_only_a_dead_holders_lock(tmp_path: Path) -> None:
    from iasa.experiments.presets import tiny
    from iasa.experiments.sweep import run_sweep
    from iasa.io import LOCK_FILE

    (tmp_path / "s").mkdir()
    (tmp_path / "s" / LOCK_FILE).write_text("12345\n")  # left by a holder killed with -9
    tables = run_sweep(tiny(), tmp_path / "s", workers=1, log=lambda _: None)
    assert len(tables["copilots"]) > 0 and (tmp_path / "s" / "sweep.json").is_file()
    (trained,) = train_runs([run(0)], tmp_path / "t", workers=1, tensorboard=False)
    assert (tmp_path / "t" / trained.run.name / "model.json").is_file()
    assert not (tmp_path / "s" / LOCK_FILE).exists() and not (tmp_path / "t" / LOCK_FILE).exists()


# -- interrupts -----------------------------------------------------------------------------


def interrupted(tmp_path: Path, signum: int, to_group: bool) -> tuple[int, str, float]:
    """Start a long two-worker training, signal it once training runs; (code, stderr, secs)."""
    args = ["train", "--pilot", "sensor", "--penalty", "0.5", "--seeds", "0-3"]
    args += ["--steps", "1000000", "--workers", "2", "--out", "runs", "--no-tensorboard"]
    child = subprocess.Popen(
        [*IASA, *args],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    time.sleep(8)  # the workers have started and are training
    assert child.poll() is None
    signalled = time.perf_counter()
    if to_group:  # Ctrl-C in a terminal signals the whole foreground group
        os.killpg(child.pid, signum)
    else:
        child.send_signal(signum)
    try:
        _, stderr = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    seconds = time.perf_counter() - signalled
    assert group_ends(child.pid), "a worker outlived the command"
    return child.returncode, stderr, seconds


def group_ends(pgid: int, within: float = 5.0) -> bool:
    """Whether every process of the group is gone within ``within`` seconds (zombies are
    reaped by init: the resource tracker may take a moment)."""
    deadline = time.perf_counter() + within
    while time.perf_counter() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.2)
    return False


@pytest.mark.parametrize(
    ("signum", "to_group", "code"),
    [(signal.SIGINT, True, 130), (signal.SIGTERM, False, 143)],
    ids=["ctrl-c", "sigterm"],
)
def test_an_interrupted_training_stops_at_once_and_says_how_to_resume(
    tmp_path: Path, signum: int, to_group: bool, code: int
) -> None:
    returncode, stderr, seconds = interrupted(tmp_path, signum, to_group)
    assert returncode == code, stderr
    assert "interrupted" in stderr and "run the same command again" in stderr
    assert "Traceback" not in stderr
    assert seconds < 10
    assert not list((tmp_path / "runs").rglob(".*.tmp"))  # no half-written file left


def test_play_refuses_a_session_folder_it_cannot_write_before_any_window(tmp_path: Path) -> None:
    from iasa.play.app import PlayApp, PlayConfig

    (tmp_path / "afile").write_text("")
    with pytest.raises(ConfigError, match="cannot write into"):
        PlayApp(PlayConfig(out=str(tmp_path / "afile" / "session")))


def test_play_refuses_a_session_folder_held_by_another_session(tmp_path: Path) -> None:
    from iasa.io import LOCK_FILE
    from iasa.play.app import PlayApp, PlayConfig
    from iasa.play.session import SESSION_FILE

    out = tmp_path / "session"
    settings = dict(out=str(out), episodes=1, fps=0, end_pause=0, scale=0.5, max_episode_steps=5)
    first = PlayApp(PlayConfig(**settings))  # set up, window not yet open: it holds the folder
    with pytest.raises(ConfigError, match=f"{out} is in use by another iasa command"):
        PlayApp(PlayConfig(**settings))
    assert (out / LOCK_FILE).read_text() == f"{os.getpid()}\n"
    assert not (out / SESSION_FILE).exists()  # the refused one wrote nothing
    first.run()  # flies its episode and releases the folder
    assert not (out / LOCK_FILE).exists()
    assert (out / SESSION_FILE).exists()
    with pytest.raises(ConfigError, match="holds a finished session"):  # free again: read
        PlayApp(PlayConfig(**settings))
    assert not (out / LOCK_FILE).exists()  # released when setting up failed


def _sigint_disposition(answers) -> None:
    """In a spawned process, before anything of ours runs: how SIGINT is handled."""
    answers.put(signal.getsignal(signal.SIGINT) == signal.SIG_IGN)


def test_workers_are_started_with_ctrl_c_ignored_from_their_first_instruction() -> None:
    """A worker's initializer runs only after its start-up (imports, unpickling); a Ctrl-C
    to the process group in that window printed the worker's traceback. Started inside
    ``_spawning_without_interrupts`` a process ignores it from the start, and the main
    process gets its own handler back."""
    import multiprocessing as mp

    from iasa.learning.runner import _spawning_without_interrupts

    context = mp.get_context("spawn")
    answers = context.Queue()
    # as in a terminal (a shell's background job, as CI may run us, starts with it ignored)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    before = signal.getsignal(signal.SIGINT)
    try:
        _spawn_both(context, answers, _spawning_without_interrupts)
    finally:
        after = signal.getsignal(signal.SIGINT)
        signal.signal(signal.SIGINT, outer)
    assert after is before


def _spawn_both(context, answers, guard) -> None:
    """One process started inside ``guard``, one outside: the first ignores Ctrl-C."""
    with guard():
        guarded = context.Process(target=_sigint_disposition, args=(answers,))
        guarded.start()
    plain = context.Process(target=_sigint_disposition, args=(answers,))
    plain.start()
    results = {answers.get(timeout=60), answers.get(timeout=60)}
    guarded.join(10)
    plain.join(10)
    assert results == {True, False}  # the guarded one ignores it, the plain one does not
