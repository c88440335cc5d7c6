"""Hindsight pilot actions (``relabel_pilot``): what a sampled batch is learned with, and
what a copilot trained with a noop pilot then knows about other pilots."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_helpers import run_iasa
from fake_lander import FakeLander
from play_helpers import fake_learner, save_random_copilot
from test_conditioned import on_landers

import iasa.learning.population as population
from iasa.actions import NUM_ACTIONS
from iasa.errors import ConfigError
from iasa.experiments.sweep_config import SweepConfig
from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.learning_terms import LearningTerms, PilotRelabel
from iasa.learning.network import StackedMLP
from iasa.learning.online import fly_episode
from iasa.learning.replay import Batch
from iasa.models import load_model

WIDTH, SIZE = 15, 400  # observation width (state, pilot action, one more), batch size
NOOP = 1  # the noop action's index


def hand_made_batch(members: int) -> Batch:
    """Every member's pilot played action 4 (main engine) at every step; the copilot
    executed action ``k % 6`` at step ``k``, so it intervened on 5 of every 6."""
    obs = torch.arange(members * SIZE * WIDTH, dtype=torch.float32).reshape(members, SIZE, -1)
    for member, first in enumerate((8, 8, 8, 9)[:members]):
        obs[member, :, first : first + NUM_ACTIONS] = 0.0
        obs[member, :, first + 4] = 1.0
    actions = (torch.arange(SIZE) % NUM_ACTIONS).repeat(members, 1)
    charged = (actions != 4).float()
    raw = torch.ones(members, SIZE)
    return Batch(obs, actions, raw, charged, obs + 1.0, torch.zeros(members, SIZE))


RELABELLED = [
    InterventionConfig("penalty", penalty=0.5, relabel_pilot=True),
    InterventionConfig("tolerance", alpha=0.3, relabel_pilot=True),
    InterventionConfig("penalty", penalty=0.5),  # not relabelled
    InterventionConfig("adaptive", target_rate=0.2, relabel_pilot=True),
]
PADS = ["center", "center", "center", "random"]  # the last one's pilot action is one later


def test_a_relabelled_transition_is_learned_with_a_random_pilot_action_and_its_charge() -> None:
    sample = hand_made_batch(4)
    original = [t.clone() for t in sample]
    learned = PilotRelabel(RELABELLED, [3, 4, 5, 6], PADS)(sample)
    for member, first in [(0, 8), (1, 8), (3, 9)]:
        pilot = learned.obs[member, :, first : first + NUM_ACTIONS]
        assert (pilot.sum(dim=1) == 1).all() and ((pilot == 0) | (pilot == 1)).all()
        drawn = pilot.argmax(dim=1)
        assert set(drawn.tolist()) == set(range(NUM_ACTIONS))  # uniform over the six
        others = [c for c in range(WIDTH) if not first <= c < first + NUM_ACTIONS]
        torch.testing.assert_close(learned.obs[member, :, others], sample.obs[member, :, others])
        executed = sample.actions[member]
        if member == 1:  # tolerance charges nothing: its charge is left as it was
            torch.testing.assert_close(learned.charged[member], sample.charged[member])
        else:  # charged exactly when the executed action differs from the drawn one
            torch.testing.assert_close(learned.charged[member], (executed != drawn).float())
    for name in ("obs", "charged"):  # the member that does not relabel learns as flown
        torch.testing.assert_close(getattr(learned, name)[2], getattr(sample, name)[2])
    for name in ("actions", "raw_rewards", "next_obs", "terminated"):
        torch.testing.assert_close(getattr(learned, name), getattr(sample, name))
    for before, after in zip(original, sample, strict=True):  # the replay's copy is untouched
        torch.testing.assert_close(before, after)


def test_a_member_draws_its_pilot_actions_as_it_would_alone() -> None:
    together = PilotRelabel(RELABELLED, [3, 4, 5, 6], PADS)(hand_made_batch(4))
    one = Batch(*(t[3:4] for t in hand_made_batch(4)))  # the last member alone
    solo = PilotRelabel(RELABELLED[3:], [6], PADS[3:])(one)
    torch.testing.assert_close(together.obs[3], solo.obs[0])
    torch.testing.assert_close(together.charged[3], solo.charged[0])


def test_learning_terms_relabel_pilot_actions_only_when_asked_and_need_the_pads() -> None:
    assert LearningTerms(RELABELLED[2:3], [0]).relabel_pilot is None
    with pytest.raises(ValueError, match="pad"):
        LearningTerms(RELABELLED, [0, 1, 2, 3])
    terms = LearningTerms(RELABELLED, [3, 4, 5, 6], pads=PADS)
    learned, _ = terms(hand_made_batch(4), np.full(4, 0.5))
    assert not torch.equal(learned.charged[0], hand_made_batch(4).charged[0])


def test_off_is_the_old_run_and_budget_and_sac_copilots_are_refused() -> None:
    plain = InterventionConfig("penalty", penalty=0.5)
    assert InterventionConfig("penalty", penalty=0.5, relabel_pilot=False) == plain
    on = InterventionConfig("penalty", penalty=0.5, relabel_pilot=True)
    assert on.label == "penalty-0.5-relabel-pilot"
    assert InterventionConfig.from_dict(on.to_dict()) == on
    with pytest.raises(ConfigError, match="relabel_pilot: 'yes' is not allowed"):
        InterventionConfig("penalty", penalty=0.5, relabel_pilot="yes")
    with pytest.raises(ConfigError, match="relabel_pilot: true does not belong to method"):
        InterventionConfig("budget", budget=5, relabel_pilot=True)
    with pytest.raises(ConfigError, match="relabel_pilot: true is for Double DQN"):
        RunConfig(pilot="laggy", intervention=on, actions="continuous")


def test_a_sweep_relabels_every_copilot_and_without_it_names_are_unchanged() -> None:
    table = {"pilots": ["noop"], "seeds": [0], "steps": 100, "settings": {"penalty": [0.5]}}
    plain = SweepConfig.from_dict(table)
    assert "relabel_pilot" not in plain.to_dict()  # older sweeps resume
    relabelled = SweepConfig.from_dict({**table, "relabel_pilot": True})
    (run,) = relabelled.runs()
    assert run.intervention.relabel_pilot and run.name != plain.runs()[0].name
    assert SweepConfig.from_dict(relabelled.to_dict()) == relabelled
    with pytest.raises(ConfigError, match="relabel_pilot: true does not belong to method"):
        SweepConfig.from_dict({**table, "relabel_pilot": True, "settings": {"budget": [3]}})


def noop_copilot(steps: int, relabel: bool) -> RunConfig:
    return RunConfig(
        pilot="noop",
        intervention=InterventionConfig("penalty", penalty=1.0, relabel_pilot=relabel or None),
        seed=0,
        steps=steps,
        ddqn=DDQNConfig(learning_starts=100, buffer_size=2000, target_update=200),
    )


def greedy_for_each_pilot_action(state: dict[str, np.ndarray]) -> list[int]:
    """The greedy action on the fake lander's zero state when the pilot proposes 0..5."""
    net = StackedMLP.from_states([state])
    obs = np.zeros((NUM_ACTIONS, 14), dtype=np.float32)
    obs[np.arange(NUM_ACTIONS), 8 + np.arange(NUM_ACTIONS)] = 1.0
    with torch.no_grad():
        return net(torch.from_numpy(obs)[None])[0].argmax(dim=1).tolist()


def test_a_noop_trained_copilot_knows_other_pilots_only_when_relabelled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Every action pays the same, so only the penalty tells them apart: the best action
    is the pilot's own, whatever it is. A copilot trained with a noop pilot learns so only
    for the noop action, and its inputs for the other five keep their initial weights
    (zero gradient); relabelled, it defers to every pilot action."""
    on_landers(monkeypatch, population, lambda: FakeLander(episode_length=20))
    initial = population.train(noop_copilot(steps=50, relabel=False)).state  # no update yet
    plain = population.train(noop_copilot(steps=3000, relabel=False)).state
    relabelled = population.train(noop_copilot(steps=3000, relabel=True)).state
    others = [8 + a for a in range(NUM_ACTIONS) if a != NOOP]
    first = "layers.0.weight"
    np.testing.assert_array_equal(plain[first][others], initial[first][others])
    assert not np.array_equal(plain[first][8 + NOOP], initial[first][8 + NOOP])
    assert not np.allclose(relabelled[first][others], initial[first][others])
    assert greedy_for_each_pilot_action(relabelled) == list(range(NUM_ACTIONS))
    plain_actions = greedy_for_each_pilot_action(plain)  # here: noop, whatever it proposes
    assert plain_actions[NOOP] == NOOP and plain_actions != list(range(NUM_ACTIONS))


def test_iasa_train_relabel_pilot_names_and_saves_the_copilot(tmp_path: Path) -> None:
    out = tmp_path / "runs"
    args = ["--pilot", "noop", "--method", "penalty", "--penalty", "0.5", "--relabel-pilot"]
    result = run_iasa("train", *args, "--steps", "300", "--out", str(out))
    assert result.returncode == 0, result.stderr
    (folder,) = out.iterdir()
    assert folder.name.startswith("noop__penalty-0.5-relabel-pilot__center__s0__")
    assert load_model(folder).run.intervention.relabel_pilot is True
    result = run_iasa("train", "--method", "budget", "--budget", "5", "--relabel-pilot",
                     "--steps", "300", "--out", str(tmp_path / "b"))  # fmt: skip
    assert result.returncode == 2 and "relabel_pilot: true does not belong" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "b").exists()


def test_a_relabelled_member_trains_like_its_solo_run() -> None:
    runs = [replace(noop_copilot(600, relabel=True), seed=s, pilot="sensor") for s in (1, 2)]
    runs.append(replace(noop_copilot(600, relabel=False), seed=3))
    members = population.train_population(runs)
    solo = population.train(runs[0])
    for name in solo.state:
        np.testing.assert_array_equal(members[0].state[name], solo.state[name])
    plain = replace(runs[0], intervention=replace(runs[0].intervention, relabel_pilot=None))
    unrelabelled = population.train(plain).state["layers.0.weight"]  # relabelling did act
    assert not np.array_equal(solo.state["layers.0.weight"], unrelabelled)


def test_a_relabelled_copilot_learning_during_play_relabels_as_in_training(
    tmp_path: Path,
) -> None:
    """The person's transitions are stored as flown and learned with drawn pilot actions."""
    copilot = save_random_copilot(tmp_path / "c", "penalty", penalty=0.5, relabel_pilot=True)
    learner, batch = fake_learner(copilot)
    fly_episode(batch, learner, seed=0, episode=0)
    assert learner.terms.relabel_pilot is not None
    stored = learner.replay.sample()
    learned, _ = learner.terms(stored, batch.rule.penalty)
    flown, drawn = stored.obs[0, :, 8:14].argmax(dim=1), learned.obs[0, :, 8:14].argmax(dim=1)
    assert (flown != drawn).any()
    torch.testing.assert_close(learned.charged[0], (stored.actions[0] != drawn).float())
    plain, _ = fake_learner(save_random_copilot(tmp_path / "p", "penalty", penalty=0.5))
    assert plain.terms.relabel_pilot is None
