"""Long runs that people can watch: plain progress lines in a log, even while nothing reports."""

from __future__ import annotations

import time

import pytest

from iasa import progress
from iasa.progress import TrainingProgress


def info(step: int, steps: int = 1000, members: int = 2) -> dict:
    return {
        "step": step,
        "steps": steps,
        "members": members,
        "return": 10.0,
        "intervention_rate": 0.25,
        "penalty": 0.5,
        "epsilon": 0.1,
    }


def test_a_log_gets_a_plain_line_every_period_even_while_no_unit_reports(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(progress, "LOG_EVERY", 0.05)
    assert not progress.console.is_terminal  # captured output is a log, not a terminal
    with TrainingProgress(total=4000, description="test", copilots=4) as bar:
        bar.update(0, info(500))
        bar.update(1, info(1000))  # unit 1's two copilots are done
        time.sleep(0.4)  # nothing reports meanwhile (a sweep evaluating)
    lines = [line for line in capsys.readouterr().out.splitlines() if "steps/s" in line]
    assert len(lines) >= 3
    assert all(line.startswith("3,000/4,000 steps") for line in lines)
    assert all("2/4 copilots trained" in line and " left " in line for line in lines)
    assert "interventions 25.0%" in lines[-1] and "lambda 0.5" in lines[-1]


def test_no_line_is_printed_after_the_run_ends(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(progress, "LOG_EVERY", 0.05)
    with TrainingProgress(total=2000, description="test") as bar:
        bar.update(0, info(1000))
    capsys.readouterr()
    time.sleep(0.2)
    assert capsys.readouterr().out == ""
    assert "training done" in bar.line()  # all steps done: evaluating and saving


def test_steps_resumed_from_a_snapshot_count_as_done_but_not_in_the_rate(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A unit resumed at step 800 of 1000 has done 800 steps before this command: they are
    done (the bar and the time left start there) but this command did not make them."""
    bar = TrainingProgress(total=4000, description="test", copilots=4)
    bar.started -= 10.0  # as if this command had run for 10 s
    resumed = {**info(900), "resumed_from": 800}  # 100 new steps x 2 members
    bar.update(0, resumed)
    bar.update(0, {**resumed, "step": 950})
    bar.update(1, {**info(100), "resumed_from": 0})  # 100 new steps x 2 members
    bar.update(0, resumed)
    assert bar.line().startswith("2,000/4,000 steps")
    assert 39 < bar.rate() < 40.1  # (200 + 200) new steps in about 10 s, not 2,000
    said = [line for line in capsys.readouterr().out.splitlines() if "resumed" in line]
    assert said == ["  a unit of 2 copilots resumed from its snapshot at step 800 of 1,000"]


def test_steps_per_second_and_time_left_follow_the_recent_rate() -> None:
    """Training that slows (SAC's fast random warm-up, then updates): the time left is
    measured over the last few minutes, not since the start."""
    now = [0.0]
    bar = TrainingProgress(total=1_000_000, description="test", clock=lambda: now[0])
    now[0] = 100.0
    bar.update(0, info(50_000, steps=500_000))  # 100k steps in the first 100 s
    for t in range(130, 401, 30):  # then 100 steps/s for 300 s
        now[0] = float(t)
        bar.update(0, info(50_000 + (t - 100) * 50, steps=500_000))
    assert bar.line().startswith("130,000/1,000,000 steps  100 steps/s")
    assert "2h25m left" in bar.line()  # 870k steps at 100/s, not at the 325/s since start
    assert bar.rate() == 325.0
    fresh = TrainingProgress(total=1000, description="test", clock=lambda: now[0])
    now[0] += 20.0  # under a minute of history: since the start
    fresh.update(0, info(100))
    assert fresh.recent_rate() == fresh.rate() == 10.0
