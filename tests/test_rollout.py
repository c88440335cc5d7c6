"""Episode tables at the source: the two returns by name, and outcomes counted apart."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from fake_lander import RAW_REWARD, FakeLander, cycling_pilot

from iasa.copilot_env import CopilotBatch
from iasa.interventions import InterventionConfig
from iasa.rollout import run_episodes, summarize
from iasa.schema import EPISODE_COLUMNS, OUTCOMES

LENGTH = 10
PENALTY = 0.3


def always_differs(observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
    """A copilot that overrides every pilot action (each step is charged lambda)."""
    return (pilot_actions + 1) % 6


def fake_batch(envs: int, outcome: str = "timeout") -> CopilotBatch:
    return CopilotBatch(
        envs,
        cycling_pilot(envs),
        InterventionConfig(method="penalty", penalty=PENALTY),
        adapt_penalty=False,
        landers=[FakeLander(LENGTH, outcome=outcome) for _ in range(envs)],
    )


def test_return_is_the_task_return_and_penalised_return_subtracts_lambda() -> None:
    table = run_episodes(fake_batch(2), always_differs, episodes=3, record_steps=True)
    episodes = table.episodes
    assert list(episodes.columns) == ["member", *EPISODE_COLUMNS]
    assert "raw_return" not in episodes
    assert (episodes["interventions"] == LENGTH).all()
    np.testing.assert_allclose(episodes["return"], LENGTH * RAW_REWARD)
    np.testing.assert_allclose(episodes["penalised_return"], LENGTH * (RAW_REWARD - PENALTY))
    task = table.steps.groupby("episode")["raw_reward"].sum()
    np.testing.assert_allclose(episodes["return"], task)


def test_the_pilot_alone_has_equal_returns() -> None:
    episodes = run_episodes(fake_batch(1), lambda obs, pilot: pilot, episodes=2).episodes
    assert (episodes["interventions"] == 0).all()
    np.testing.assert_array_equal(episodes["return"], episodes["penalised_return"])


def test_an_off_pad_landing_is_counted_apart_from_crashes() -> None:
    episodes = run_episodes(fake_batch(1, "off_pad"), always_differs, episodes=2).episodes
    assert set(episodes["outcome"]) == {"off_pad"}
    summary = summarize(episodes)
    assert summary["off_pad"] == 1.0 and summary["crash"] == 0.0 and summary["success"] == 0.0


def test_summarize_means_both_returns_and_rates_every_outcome() -> None:
    episodes = pd.DataFrame(
        {
            "return": [100.0, 120.0, -100.0, 20.0],
            "penalised_return": [90.0, 110.0, -100.0, 20.0],
            "intervention_rate": [0.1, 0.1, 0.0, 0.0],
            "outcome": ["success", "off_pad", "crash", "timeout"],
            "steps": [200, 300, 100, 1000],
        }
    )
    summary = summarize(episodes)
    assert summary["return"] == pytest.approx(35.0)
    assert summary["penalised_return"] == pytest.approx(30.0)
    assert {outcome: summary[outcome] for outcome in OUTCOMES} == dict.fromkeys(OUTCOMES, 0.25)
    assert summary["episodes"] == 4.0 and summary["steps"] == pytest.approx(400.0)


def test_each_group_can_start_from_its_own_seed() -> None:
    batch = fake_batch(4)  # two groups of two envs
    seeds: list[tuple[int, int]] = []
    for index, lander in enumerate(batch.landers):
        reset = lander.reset

        def recording(*, seed=None, options=None, index=index, reset=reset):
            seeds.append((index // 2, seed))
            return reset(seed=seed, options=options)

        lander.reset = recording
    episodes = run_episodes(batch, always_differs, 3, seed=np.array([100, 500]), groups=2).episodes
    by_group = episodes.groupby("member")["episode_seed"].apply(sorted).to_dict()
    assert by_group == {0: [100, 101, 102], 1: [500, 501, 502]}
    assert sorted(seeds) == [(0, 100), (0, 101), (0, 102), (1, 500), (1, 501), (1, 502)]
