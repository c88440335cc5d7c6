"""A copilot learns: trained on the fake lander, its greedy choice follows the reward."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from fake_lander import PaysForOneAction

import iasa.copilot_env as copilot_env
from iasa.actions import NOOP, NUM_ACTIONS
from iasa.copilot_env import CopilotBatch
from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.learning.population import train

EPISODE_LENGTH = 20
STEPS = 1500  # 75 episodes; epsilon reaches its floor after 150 steps
SEED = 0


@pytest.fixture
def landers_paying_for(monkeypatch: pytest.MonkeyPatch) -> Any:
    """``pay(action)``: every lander built from now on is a fake paying for ``action``."""

    def pay(rewarded: int) -> None:
        monkeypatch.setattr(
            copilot_env, "make_lander", lambda *_, **__: PaysForOneAction(rewarded, EPISODE_LENGTH)
        )

    return pay


def noop_copilot_run(penalty: float) -> RunConfig:
    """A penalty copilot assisting the noop pilot (which always plays action 1)."""
    return RunConfig(
        pilot="noop",
        intervention=InterventionConfig("penalty", penalty=penalty),
        seed=SEED,
        steps=STEPS,
        ddqn=DDQNConfig(
            learning_starts=100, buffer_size=STEPS, target_update=200, checkpoint_window=0
        ),
    )


def fly_greedily(state: dict[str, np.ndarray], run: RunConfig, rewarded: int) -> list[int]:
    """The actions executed in one greedy episode of the network ``state``."""
    lander = PaysForOneAction(rewarded, EPISODE_LENGTH)
    batch = CopilotBatch(1, run.pilot, run.intervention, landers=[lander])
    network = StackedMLP.from_states([state])
    obs = batch.reset([SEED])
    for _ in range(EPISODE_LENGTH):
        with torch.no_grad():
            q_values = network(torch.from_numpy(obs)[None])[0]
        batch.step(q_values.argmax(dim=1).numpy())
        obs = batch.observations()
    return lander.executed


def untrained_state(run: RunConfig, obs_size: int) -> dict[str, np.ndarray]:
    """The weights the run's copilot starts from (same seed, same layers)."""
    return StackedMLP([obs_size, *run.ddqn.hidden, NUM_ACTIONS], [run.seed]).member_state(0)


@pytest.mark.parametrize(
    ("rewarded", "penalty", "preferred"),
    [
        (0, 0.1, 0),  # worth 1 a step, charged 0.1: take over with action 0
        (3, 0.1, 3),  # another action pays: the copilot follows the reward, not its init
        (3, 2.0, NOOP),  # charged more than it pays: leave the pilot's action
    ],
    ids=["action-0-pays", "action-3-pays", "too-costly-to-take"],
)
def test_a_copilot_learns_to_prefer_the_action_that_pays_after_penalties(
    landers_paying_for: Any, rewarded: int, penalty: float, preferred: int
) -> None:
    landers_paying_for(rewarded)
    run = noop_copilot_run(penalty)
    result = train(run)

    assert fly_greedily(result.state, run, rewarded) == [preferred] * EPISODE_LENGTH
    obs_size = result.state["layers.0.weight"].shape[0]
    before = fly_greedily(untrained_state(run, obs_size), run, rewarded)
    assert before != [preferred] * EPISODE_LENGTH  # the preference was learned
    # training episodes: from near-random at epsilon 1 to the preferred action at the end
    curve = result.curve
    assert len(curve) == STEPS // EPISODE_LENGTH
    best_penalised = EPISODE_LENGTH * max(1.0 - penalty, 0.0)
    assert curve["penalised_return"].iloc[0] < 0.5 * EPISODE_LENGTH
    assert curve["penalised_return"].tail(10).mean() >= best_penalised - 0.1 * EPISODE_LENGTH
    expected_rate = 0.0 if preferred == NOOP else 1.0
    assert abs(curve["intervention_rate"].tail(10).mean() - expected_rate) <= 0.1


def test_runs_that_end_before_their_first_update_are_warned_of() -> None:
    from iasa.learning.runner import never_updated

    config = InterventionConfig("penalty", penalty=0.5)
    idle = RunConfig("noop", config, steps=200, ddqn=DDQNConfig(learning_starts=200))
    busy = RunConfig("noop", config, seed=1, steps=201, ddqn=DDQNConfig(learning_starts=200))
    warning = never_updated([idle, busy])
    assert warning is not None and "learning_starts (200)" in warning and "1 of 2 runs" in warning
    assert never_updated([busy]) is None
