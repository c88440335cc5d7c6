""" "The pilot flies alone" is one config, used by rollouts, evaluation, play and pilot training."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from cli_helpers import run_iasa

import iasa.evaluation as evaluation
from iasa.interventions import InterventionConfig
from iasa.learning.config import RunConfig
from iasa.learning.population import make_batch
from iasa.play.app import solo_flight
from iasa.play.keyboard import HumanPilot

PILOT_ALONE = InterventionConfig.pilot_alone()


def test_training_a_pilot_flies_it_alone() -> None:
    batch = make_batch([RunConfig(None, None, seed=0), RunConfig(None, None, seed=1)])
    assert batch.rule.configs == [PILOT_ALONE, PILOT_ALONE]


def test_evaluating_the_pilot_alone_uses_the_pilot_alone_rule(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    seen: list[InterventionConfig] = []
    real = evaluation.CopilotBatch

    def spy(*args: Any, **kwargs: Any) -> Any:
        batch = real(*args, **kwargs)
        seen.append(batch.rule.config)
        return batch

    monkeypatch.setattr(evaluation, "CopilotBatch", spy)
    table = evaluation.evaluate_pilot_alone("noop", episodes=1, envs=1).episodes
    assert seen == [PILOT_ALONE]
    assert table["interventions"].tolist() == [0]


def test_the_solo_flight_uses_the_pilot_alone_rule() -> None:
    flight = solo_flight(HumanPilot(), "center", max_episode_steps=50)
    assert flight.batch.rule.config == PILOT_ALONE


def test_rollout_needs_the_penalty_of_a_scripted_copilot(tmp_path: Path) -> None:
    base = ["rollout", "--pilot", "noop", "--episodes", "1"]
    alone = run_iasa(*base, cwd=tmp_path)
    assert alone.returncode == 0, alone.stderr
    refused = run_iasa(*base, "--copilot", "heuristic", cwd=tmp_path)
    assert refused.returncode == 2
    assert "penalty: missing; method 'penalty' needs it" in refused.stderr
    assert "Traceback" not in refused.stderr
    given = run_iasa(*base, "--copilot", "heuristic", "--penalty", "0", cwd=tmp_path)
    assert given.returncode == 0, given.stderr
