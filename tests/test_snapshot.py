"""Snapshots of trainings in progress: a killed training resumes where it was saved and ends
with the numbers of a training never stopped; snapshots of other runs or broken ones are
ignored; a finished unit's snapshot is deleted; a sweep killed with SIGKILL mid-training
resumes from its snapshot; Ctrl-C and SIGTERM take a snapshot at the end of the step before
stopping (a second Ctrl-C stops at once), in the main process and in a sweep's workers."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from cli_helpers import IASA, run_iasa

import iasa.learning.runner as runner_module
import iasa.learning.snapshot as snapshot_module
from iasa.console import Interrupted
from iasa.interventions import InterventionConfig
from iasa.lander import make_lander
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.population import train_population
from iasa.learning.runner import train_runs
from iasa.learning.sac_config import SACConfig
from iasa.learning.sac_training import train_sac_population
from iasa.learning.snapshot import CHECK_EVERY, Snapshots, SnapshotStore
from iasa.schema import SNAPSHOT_FOLDER

DDQN = DDQNConfig(hidden=(16,), learning_starts=200, buffer_size=2000, batch_size=16)
SAC = SACConfig(hidden=(16, 16), batch_size=32, buffer_size=2000, learning_starts=300)
OFTEN = 1e-9  # seconds: a snapshot at every look at the clock
CHECK = 250  # steps between looks at the clock in these tests (1000 in training)


@pytest.fixture(autouse=True)
def _quick_looks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(snapshot_module, "CHECK_EVERY", CHECK)
    # Python's own handlers, whatever the run started with (a shell's background job
    # ignores Ctrl-C); conftest puts the run's back after the test
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class KilledError(Exception):
    """Stands for a kill after some training."""


def kill_after(step: int) -> Any:
    """An ``on_episode`` hook that stops training at its first episode past ``step``."""

    def hook(member: int, row: dict[str, Any]) -> None:
        if row["step"] > step:
            raise KilledError

    return hook


def recorder(rows: list[tuple[int, int]]) -> Any:
    return lambda member, row: rows.append((member, row["step"]))


def same_state(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


# -- the lander ------------------------------------------------------------------------------


def fly(env: Any, actions: np.ndarray) -> list[tuple]:
    """Step ``actions``, resetting after each episode; what each step gave."""
    out = []
    for action in actions:
        state, reward, terminated, truncated, info = env.step(int(action))
        out.append((state.tobytes(), reward, terminated, truncated, info.get("outcome")))
        if terminated or truncated:
            out.append((env.reset()[0].tobytes(),))
    return out


@pytest.mark.parametrize("pad", ["center", "random"])
def test_a_lander_unpickled_mid_episode_flies_on_as_the_original(pad: str) -> None:
    env = make_lander(pad)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for length in (1, 90, 400):  # mid-episode, after some steps and across resets
        fly(env, rng.integers(6, size=length))
        copy = pickle.loads(pickle.dumps(env))
        actions = rng.integers(6, size=1200)  # on through at least one more reset
        assert fly(copy, actions) == fly(env, actions)


def test_a_lander_never_reset_pickles_too() -> None:
    copy = pickle.loads(pickle.dumps(make_lander("center")))
    assert copy.reset(seed=1)[0].tobytes() == make_lander("center").reset(seed=1)[0].tobytes()


# -- populations killed and resumed --------------------------------------------------------------


def dqn_runs() -> list[RunConfig]:
    """Members whose state is everything a snapshot must hold: a network pilot with its own
    stream (laggy), lambda moved by the dual rule (adaptive), the second look at the end."""
    return [
        RunConfig(
            "laggy",
            InterventionConfig("adaptive", target_rate=0.3),
            seed=seed,
            steps=3 * CHECK,
            ddqn=DDQN,
            eval_every=CHECK,
            eval_episodes=2,
        )
        for seed in (0, 1)
    ]


def test_a_killed_double_dqn_population_resumes_from_its_snapshot_as_if_never_stopped(
    tmp_path: Path,
) -> None:
    runs = dqn_runs()
    straight = train_population(runs)
    store = Snapshots(str(tmp_path), OFTEN).store(runs)
    with pytest.raises(KilledError):  # snapshots at 250 and 500, killed after 500
        train_population(runs, on_episode=kill_after(2 * CHECK + 20), snapshot=store)
    assert store.path.is_file()
    logged: list[tuple[int, int]] = []
    resumed = train_population(runs, on_episode=recorder(logged), snapshot=store)
    for a, b in zip(straight, resumed, strict=True):
        assert same_state(a.state, b.state) and a.penalty == b.penalty
        assert (a.checkpoint, a.checkpoint_step) == (b.checkpoint, b.checkpoint_step)
        pd.testing.assert_frame_equal(a.curve, b.curve)
        pd.testing.assert_frame_equal(a.evaluations, b.evaluations)  # recheck rows too
        assert b.resumed_at == (2 * CHECK,) and a.resumed_at == ()
    # the logger (TensorBoard) hears of every episode, those before the snapshot again
    expected = sorted((m, s) for m, r in enumerate(straight) for s in r.curve["step"])
    assert sorted(logged) == expected


def test_a_killed_sac_population_resumes_from_its_snapshot_as_if_never_stopped(
    tmp_path: Path,
) -> None:
    """Tolerance members judge with the learner's critic: after resuming it must be the
    learner's own, not a copy that stopped learning."""
    interventions = [
        InterventionConfig("tolerance", alpha=0.3),
        InterventionConfig("penalty", penalty=0.5),
    ]
    pilots, seeds, steps = ["sensor", "laggy"], [0, 1], 3 * CHECK
    kwargs = {"pilot": pilots, "eval_every": CHECK, "eval_episodes": 1}
    straight = train_sac_population(SAC, interventions, seeds, steps, **kwargs)
    runs = [
        RunConfig(pilot, intervention, seed=seed, steps=steps, actions="continuous", sac=SAC)
        for pilot, intervention, seed in zip(pilots, interventions, seeds, strict=True)
    ]
    store = Snapshots(str(tmp_path), OFTEN).store(runs)
    with pytest.raises(KilledError):
        train_sac_population(
            SAC, interventions, seeds, steps, on_episode=kill_after(520), snapshot=store, **kwargs
        )
    resumed = train_sac_population(SAC, interventions, seeds, steps, snapshot=store, **kwargs)
    for a, b in zip(straight, resumed, strict=True):
        assert same_state(a.state, b.state)
        pd.testing.assert_frame_equal(a.curve, b.curve)
        pd.testing.assert_frame_equal(a.evaluations, b.evaluations)
        assert b.resumed_at == (2 * CHECK,)  # after SAC's first updates (from step 300)


def test_a_snapshot_of_other_runs_or_code_or_a_broken_one_is_ignored(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    runs = dqn_runs()
    store = SnapshotStore(tmp_path / "unit.pkl", runs)
    assert store.load() is None and store.ignored is None  # none yet
    store.save({"loop": "anything"})
    assert store.load() == {"loop": "anything"}
    other = SnapshotStore(tmp_path / "unit.pkl", [runs[0]])  # same file, other runs
    assert other.load() is None and "other runs" in other.ignored
    with monkeypatch.context() as patch:  # the same version's sources, edited since
        patch.setattr(snapshot_module, "source_digest", lambda: "an edited checkout")
        assert store.load() is None and "other code" in store.ignored
    assert store.load() == {"loop": "anything"}
    store.path.write_bytes(store.path.read_bytes()[:-20])  # cut short
    assert store.load() is None and "unreadable" in store.ignored
    store.path.write_bytes(b"not a pickle")
    assert store.load() is None and "unreadable" in store.ignored
    # a training given a broken snapshot starts over, says so, and gives the numbers of a
    # straight one
    (result,) = train_population(runs[:1], snapshot=SnapshotStore(store.path, runs[:1], OFTEN))
    assert result.resumed_at == ()
    said = capsys.readouterr().out
    assert f"snapshot {store.path} not used (unreadable" in said and "from the start" in said
    assert same_state(result.state, train_population(runs[:1])[0].state)


def test_train_runs_snapshots_a_unit_and_deletes_the_snapshot_once_saved(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    saved: list[int] = []
    original = SnapshotStore.save

    def counting(self: SnapshotStore, payload: dict[str, Any]) -> None:
        saved.append(payload["loop"].step)
        original(self, payload)

    monkeypatch.setattr(SnapshotStore, "save", counting)
    runs = dqn_runs()
    train_runs(runs, tmp_path, workers=1, tensorboard=False, snapshot_every=OFTEN)
    assert saved == [CHECK, 2 * CHECK]  # none at the end: the results are saved
    assert list((tmp_path / SNAPSHOT_FOLDER).iterdir()) == []
    # a killed training's snapshot is resumed, unless asked to retrain (--overwrite)
    store = Snapshots(str(tmp_path / SNAPSHOT_FOLDER), OFTEN).store(runs)
    original(store, {"loop": "from a killed training"})
    (result, _) = train_runs(runs, tmp_path, workers=1, tensorboard=False, overwrite=True)
    assert result.resumed_at == () and not store.path.exists()
    saved.clear()
    again = [RunConfig(**{**r.__dict__, "seed": r.seed + 10}) for r in runs]
    train_runs(again, tmp_path, workers=1, tensorboard=False, snapshot_every=None)
    assert saved == [] and not list((tmp_path / SNAPSHOT_FOLDER).iterdir())


# -- stopped on purpose: Ctrl-C and SIGTERM -------------------------------------------------

NEVER = 1e9  # seconds: no periodic snapshot, only the one an interrupt asks for


def interrupt_after(step: int, signals: int = 1, signum: int = signal.SIGINT) -> Any:
    """An ``on_episode`` hook that sends this process ``signals`` signals, once, at its
    first episode past ``step``; ``sent`` holds the step it sent them at."""

    def hook(member: int, row: dict[str, Any]) -> None:
        if row["step"] > step and not hook.sent:
            hook.sent.append(row["step"])
            for _ in range(signals):
                os.kill(os.getpid(), signum)

    hook.sent = []
    return hook


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_takes_a_snapshot_at_the_end_of_its_step_and_resumes_from_it(
    tmp_path: Path, signum: int, capfd: pytest.CaptureFixture[str]
) -> None:
    runs = dqn_runs()
    straight = train_population(runs)
    store = Snapshots(str(tmp_path), NEVER).store(runs)
    hook = interrupt_after(CHECK + 30, signum=signum)
    with pytest.raises(Interrupted) as stopped:
        train_population(runs, on_episode=hook, snapshot=store)
    assert stopped.value.signum == signum
    assert "saving a snapshot at the end of this step" in capfd.readouterr().err
    (step,) = hook.sent
    assert unit_steps(tmp_path) == [step]  # the episode ended in this step; saved after it
    assert signal.getsignal(signum) is not snapshot_module._ask_for_snapshot  # put back
    resumed = train_population(runs, snapshot=store)
    for a, b in zip(straight, resumed, strict=True):
        assert same_state(a.state, b.state) and a.penalty == b.penalty
        pd.testing.assert_frame_equal(a.curve, b.curve)
        pd.testing.assert_frame_equal(a.evaluations, b.evaluations)
        assert b.resumed_at == (step,)


def test_a_second_ctrl_c_stops_at_once_and_no_store_changes_nothing(tmp_path: Path) -> None:
    runs = dqn_runs()[:1]
    store = Snapshots(str(tmp_path), NEVER).store(runs)
    with pytest.raises(Interrupted):  # the second Ctrl-C, raised in the hook
        train_population(runs, on_episode=interrupt_after(CHECK, signals=2), snapshot=store)
    assert not store.path.exists()
    with pytest.raises(KeyboardInterrupt):  # without a store nothing is deferred
        train_population(runs, on_episode=interrupt_after(CHECK))


def test_a_sac_population_interrupted_resumes_from_the_snapshot_of_that_step(
    tmp_path: Path,
) -> None:
    interventions = [InterventionConfig("penalty", penalty=0.5)]
    seeds, steps = [0], 2 * CHECK
    straight = train_sac_population(SAC, interventions, seeds, steps, pilot="laggy")
    runs = [RunConfig("laggy", interventions[0], steps=steps, actions="continuous", sac=SAC)]
    store = Snapshots(str(tmp_path), NEVER).store(runs)
    hook = interrupt_after(CHECK + 30)
    with pytest.raises(Interrupted):
        train_sac_population(
            SAC, interventions, seeds, steps, pilot="laggy", on_episode=hook, snapshot=store
        )
    (step,) = hook.sent
    (resumed,) = train_sac_population(
        SAC, interventions, seeds, steps, pilot="laggy", snapshot=store
    )
    assert same_state(straight[0].state, resumed.state) and resumed.resumed_at == (step,)


# -- a sweep killed with SIGKILL --------------------------------------------------------------

SWEEP = """
name = "snap"
pilots = ["laggy"]
seeds = [0, 1]
steps = 3000
eval_episodes = 2

[settings]
penalty = [0.5]
adaptive = [0.3]

[ddqn]
hidden = [16]
learning_starts = 300
buffer_size = 2000
batch_size = 16
"""


def unit_steps(folder: Path) -> list[int]:
    """The steps of the snapshots in ``folder``, smallest first (0: one being written)."""
    steps = []
    for path in folder.glob("unit-*.pkl"):
        try:
            with open(path, "rb") as file:
                pickle.load(file)
                steps.append(int(pickle.load(file)["loop"].step))
        except (EOFError, pickle.UnpicklingError, FileNotFoundError):
            steps.append(0)
    return sorted(steps)


def start_sweep(tmp_path: Path, common: list[str], out: str, **popen: Any) -> subprocess.Popen:
    """``iasa sweep COMMON --out OUT`` started in ``tmp_path``, returned once as many units
    as it has workers hold a snapshot of at least :data:`CHECK_EVERY` steps (a new
    process: 1000 steps)."""
    units = int(common[common.index("--workers") + 1])
    child = subprocess.Popen([*IASA, "sweep", *common, "--out", out], cwd=tmp_path, **popen)
    folder, deadline = tmp_path / out / SNAPSHOT_FOLDER, time.monotonic() + 240
    while time.monotonic() < deadline:
        steps = unit_steps(folder)
        if len(steps) == units and steps[0] >= CHECK_EVERY:
            break
        time.sleep(0.2)
    return child


def test_a_sweep_killed_mid_training_resumes_from_its_snapshot_with_the_same_tables(
    tmp_path: Path,
) -> None:
    (tmp_path / "snap.toml").write_text(SWEEP)
    common = ["--config", "snap.toml", "--workers", "1", "--snapshot-every", "1e-9"]
    done = run_iasa("sweep", *common, "--out", "straight", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    child = start_sweep(tmp_path, common, "killed", start_new_session=True, **quiet)
    folder = tmp_path / "killed" / SNAPSHOT_FOLDER
    os.killpg(child.pid, signal.SIGKILL)  # as a machine that goes down
    child.wait()
    assert unit_steps(folder)[0] >= CHECK_EVERY
    assert not (tmp_path / "killed" / "copilots.parquet").exists()
    again = run_iasa("sweep", *common, "--out", "killed", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    for table in ("episodes.parquet", "training.parquet"):
        a = pd.read_parquet(tmp_path / "straight" / table)
        b = pd.read_parquet(tmp_path / "killed" / table)
        pd.testing.assert_frame_equal(a, b)
    assert list(folder.iterdir()) == []  # deleted once the unit was saved


def test_a_sweep_stopped_with_sigterm_waits_for_its_workers_snapshots(tmp_path: Path) -> None:
    """SIGTERM to the sweep alone (a batch system's time limit): its two workers are asked
    to stop, each saves a snapshot at the end of its step, and the sweep resumes from them."""
    (tmp_path / "snap.toml").write_text(SWEEP.replace("steps = 3000", "steps = 8000"))
    common = ["--config", "snap.toml", "--workers", "2", "--snapshot-every", "1e-9"]
    scratch = tmp_path / "tmp"  # the processes' temporary folder
    scratch.mkdir()
    child = start_sweep(
        tmp_path,
        common,
        "stopped",
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "TMPDIR": str(scratch)},
    )
    folder = tmp_path / "stopped" / SNAPSHOT_FOLDER
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=240)
    assert child.returncode == 143, err
    assert "interrupted (SIGTERM)" in err and "Traceback" not in err
    # the workers left by os._exit: nothing of theirs stays behind in the temporary folder
    assert [p.name for p in scratch.iterdir() if p.name.startswith("iasa-")] == []
    steps = unit_steps(folder)
    assert len(steps) == 2 and min(steps) >= CHECK_EVERY
    # saved when asked, not only every 1,000 steps (both on a multiple: one in a million)
    assert any(step % CHECK_EVERY for step in steps) and max(steps) < 8000
    again = run_iasa("sweep", *common, "--out", "stopped", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert again.stdout.count("resumed from its snapshot at step") == 2
    assert list(folder.iterdir()) == []


def _stop_here(worker: bool, answers: Any) -> None:
    """In a child process: stop as a SIGTERM would, as a pool worker (started by the
    pool's initializer) or not."""
    if worker:
        runner_module._start_worker()
    try:
        snapshot_module._stop(signal.SIGTERM)
    except Interrupted:
        answers.put("raised")


@pytest.mark.parametrize("worker", [False, True])
def test_only_a_pools_worker_leaves_at_once_a_users_child_process_stops_as_a_main_one(
    worker: bool,
) -> None:
    """A sweep's worker exits (its parent reports the stop); any other child process, as a
    user's script run by multiprocessing, gets the main process's ``Interrupted``."""
    import multiprocessing as mp

    context = mp.get_context("spawn")
    answers = context.Queue()
    child = context.Process(target=_stop_here, args=(worker, answers))
    child.start()
    child.join(timeout=60)
    if worker:
        assert child.exitcode == 128 + signal.SIGTERM and answers.empty()
    else:
        assert child.exitcode == 0 and answers.get(timeout=5) == "raised"
