"""Pilots cloned from recorded sessions: training, the ``bc:PATH`` pilot, fidelity, the command.

The "person" is Gymnasium's heuristic flown through the copilot environment and
recorded with the play session writer, so the sessions are exactly what
``iasa play`` writes, without a window or a person.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from cli_helpers import run_iasa
from play_helpers import save_random_copilot

from iasa.clone_pilot import log_probabilities
from iasa.cloning import (
    FIDELITY_FILE,
    CloneConfig,
    fidelity,
    fold_standardisation,
    save_clone,
    session_demonstrations,
    train_clone,
    validation_episodes,
)
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError
from iasa.evaluation import _config_columns, evaluate_pilot_alone
from iasa.experiments.sweep_config import SweepConfig
from iasa.interventions import InterventionConfig
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.network import StackedMLP
from iasa.learning.population import train_population
from iasa.models import load_clone, load_model
from iasa.pilot_factory import make_pilot, make_pilots
from iasa.pilots import PilotGroup, canonical_pilot, pilot_label, pilot_rng
from iasa.play.session import SessionWriter, load_session, state_fields

PERSON_EPISODES = 20


def record_solo_session(
    folder: Path,
    pilot: str,
    episodes: int,
    seed: int = 0,
    max_episode_steps: int = 1000,
    restarted: tuple[int, ...] = (),
    assisted: tuple[int, ...] = (),
) -> Path:
    """A solo session of a scripted pilot, written by the play session writer; episodes in
    ``restarted`` are abandoned after 20 steps, as with the restart key; episodes in
    ``assisted`` are flown with a "copilot" that always executes noop (the pilot's action
    is recorded at every step, as ``iasa play`` records the person's keys)."""
    pad = "center"
    pilot_alone = InterventionConfig.pilot_alone()
    batch = CopilotBatch(
        1, pilot, pilot_alone, adapt_penalty=False, max_episode_steps=max_episode_steps
    )
    conditions = ["assisted" if k in assisted else "solo" for k in range(episodes)]
    plan = [{"condition": c, "seed": seed + k, "block": 0} for k, c in enumerate(conditions)]
    meta = {
        "pilot": "human",
        "pad": pad,
        "seed": seed,
        "max_episode_steps": max_episode_steps,
        "plan": plan,
        "columns": {"solo": _config_columns(None, "human", pad)},
    }
    writer = SessionWriter(folder, meta)
    for episode in range(episodes):
        batch.reset_one(0, seed + episode)
        writer.start_episode(episode)
        for step in range(max_episode_steps):
            batch.observe_pilot()
            state = batch.states[0].tolist()
            proposed = np.zeros(1, np.int64) if episode in assisted else batch.pilot_actions
            reward, terminated, truncated, info = batch.step(proposed.copy())
            action = int(info["pilot_action"][0])
            executed = int(info["executed_action"][0])
            writer.record(
                {
                    "time": 0.0,
                    "episode": episode,
                    "episode_seed": seed + episode,
                    "condition": conditions[episode],
                    "step": step,
                    **dict(zip(state_fields(pad), state, strict=True)),
                    "pilot_action": action,
                    "copilot_action": int(proposed[0]),
                    "executed_action": executed,
                    "intervened": int(executed != action),
                    "charged": 0,
                    "reward": float(reward[0]),
                    "raw_reward": float(info["raw_reward"][0]),
                    "penalty": 0.0,
                    "budget_left": -1,
                    "outcome": str(info["outcome"][0]),
                }
            )
            if episode in restarted and step == 19:
                writer.end_episode("restarted")
                break
            if terminated[0] or truncated[0]:
                writer.end_episode("finished")
                break
    writer.close()
    return folder


@pytest.fixture(scope="module")
def person(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Twenty solo episodes of the scripted person (the heuristic), as a session folder."""
    folder = tmp_path_factory.mktemp("sessions") / "p01"
    return record_solo_session(folder, "heuristic", PERSON_EPISODES)


@pytest.fixture(scope="module")
def clone(person: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    demos = session_demonstrations([person])
    folder = tmp_path_factory.mktemp("models") / "clone-p01"
    return save_clone(folder, demos, train_clone(demos), command="test")


# -- training -----------------------------------------------------------------------------
def test_the_clone_agrees_with_the_person_on_held_out_episodes(clone: Path) -> None:
    provenance = load_clone(clone).meta["clone"]
    metrics = provenance["metrics"]
    assert provenance["episodes"] == PERSON_EPISODES
    assert provenance["validation_episodes"] == 4  # a fifth of the episodes
    assert metrics["validation_accuracy"] > 0.75  # chance is 1/6
    assert metrics["validation_accuracy"] > metrics["majority_accuracy"] + 0.25
    assert metrics["validation_log_likelihood"] > metrics["uniform_log_likelihood"] + 1.0
    assert metrics["best_epoch"] <= metrics["epochs"] < CloneConfig().max_epochs  # it stopped


def test_the_same_seed_trains_the_same_clone(person: Path) -> None:
    demos = session_demonstrations([person])
    config = CloneConfig(max_epochs=3, seed=5)
    first, second = train_clone(demos, config), train_clone(demos, config)
    other = train_clone(demos, CloneConfig(max_epochs=3, seed=6))
    for name, weights in first.state.items():
        np.testing.assert_array_equal(weights, second.state[name])
    assert first.metrics == second.metrics
    assert not np.array_equal(first.state["layers.0.weight"], other.state["layers.0.weight"])
    assert first.validation_episodes == other.validation_episodes  # the split has its own seed


def test_episodes_not_steps_are_held_out() -> None:
    held_out = validation_episodes(20, 0.2, seed=0)
    assert len(held_out) == 4 and len(set(held_out.tolist())) == 4
    assert list(validation_episodes(2, 0.0, seed=0)) in ([0], [1])  # at least one
    assert len(validation_episodes(3, 0.9, seed=0)) == 2  # at most all but one


def test_folding_the_standardisation_keeps_the_predictions() -> None:
    rng = np.random.default_rng(0)
    observations = rng.normal(3.0, 2.0, (50, 8)).astype(np.float32)
    mean, scale = observations.mean(axis=0), observations.std(axis=0)
    network = StackedMLP([8, 16, 6], [0])
    state = network.member_state(0)
    standardised = log_probabilities(network, (observations - mean) / scale)
    folded = StackedMLP.from_states([fold_standardisation(state, mean, scale)])
    raw = log_probabilities(folded, observations)
    torch.testing.assert_close(raw, standardised, atol=1e-4, rtol=1e-4)


def test_only_finished_solo_episodes_are_learned_from(tmp_path: Path) -> None:
    session = record_solo_session(tmp_path / "s", "heuristic", 3, restarted=(1,))
    demos = session_demonstrations([session])
    assert demos.episode_count == 2
    assert demos.sessions[0]["left_out"] == {"assisted": 0, "partial": 1}
    assert set(demos.episodes["episode"]) == {0, 2}
    assert len(demos.actions) == len(demos.observations) == demos.episodes["steps"].sum()
    with pytest.raises(ConfigError, match="needs at least 2"):
        session_demonstrations([record_solo_session(tmp_path / "one", "heuristic", 1)])


# -- the bc:PATH pilot ----------------------------------------------------------------------
def test_a_clone_is_a_model_that_records_its_provenance(clone: Path, person: Path) -> None:
    model = load_model(clone)
    assert model.meta["kind"] == "clone" and model.run.intervention is None
    provenance = model.meta["clone"]
    assert provenance["sessions"][0]["session"] == str(person.resolve())
    assert provenance["sessions"][0]["solo_episodes"] == PERSON_EPISODES
    assert provenance["episodes"] == PERSON_EPISODES and provenance["validation_episodes"] == 4
    assert (
        provenance["metrics"]["validation_accuracy"] == model.meta["score"]["validation_accuracy"]
    )
    assert load_clone(clone / "model.json").path == clone


def test_bc_names_the_clone_by_its_absolute_folder(
    clone: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(clone.parent)
    spec = canonical_pilot(f"bc:{clone.name}")
    assert spec == f"bc:{clone.resolve()}" == canonical_pilot(f"bc:{clone}/model.json")
    run = RunConfig(
        spec.replace(str(clone.parent) + "/", ""), InterventionConfig("penalty", penalty=0.1)
    )
    assert run.pilot == spec
    assert RunConfig.from_dict(run.to_dict()) == run
    assert pilot_label(spec) == "bc-clone-p01"


def test_a_bad_bc_spec_is_refused_in_one_line(clone: Path, tmp_path: Path) -> None:
    copilot = save_random_copilot(tmp_path / "copilot")
    cases = {
        "bc:": "give the clone's model folder",
        f"bc:{tmp_path / 'missing'}": "no such file or folder",
        f"bc:{copilot}": "a copilot model, not a pilot cloned from sessions",
    }
    for spec, fragment in cases.items():
        with pytest.raises(ConfigError) as raised:
            canonical_pilot(spec)
        assert fragment in str(raised.value) and "\n" not in str(raised.value)
    with pytest.raises(ConfigError, match="takes no parameters"):
        canonical_pilot(f"bc:{clone}", {"p": 0.5})


def test_the_clone_pilot_acts_alike_in_a_batch_and_alone(clone: Path) -> None:
    rng = np.random.default_rng(1)
    observations = rng.normal(0, 0.5, (4, 8)).astype(np.float32)
    batch = make_pilot(f"bc:{clone}", num_envs=4)
    alone = [make_pilot(f"bc:{clone}") for _ in range(4)]
    for index in range(4):
        batch.reset(index, pilot_rng(index))
        alone[index].reset(0, pilot_rng(index))
    for _ in range(20):
        together = batch.act(observations)
        separately = [int(alone[i].act(observations[i : i + 1])[0]) for i in range(4)]
        assert together.tolist() == separately


def test_a_mixed_population_can_hold_a_clone(clone: Path) -> None:
    spec = canonical_pilot(f"bc:{clone}")
    group = make_pilots([spec, spec, "heuristic"])
    assert isinstance(group, PilotGroup) and group.name == "bc+heuristic"
    batch = CopilotBatch(3, [spec, spec, "heuristic"], InterventionConfig("penalty", penalty=0.1))
    batch.reset([0, 1, 2])
    assert batch.pilot_actions.shape == (3,)


def test_a_population_trains_copilots_against_a_clone_and_a_builtin(clone: Path) -> None:
    ddqn = DDQNConfig(learning_starts=100, buffer_size=1000, target_update=200)
    runs = [
        RunConfig(pilot, InterventionConfig("penalty", penalty=0.1), steps=300, ddqn=ddqn)
        for pilot in (f"bc:{clone}", "heuristic")
    ]
    assert runs[0].population_key() == runs[1].population_key()  # one population
    results = train_population(runs)
    assert [result.run.pilot for result in results] == [f"bc:{clone}", "heuristic"]


def test_a_clone_trained_again_is_another_pilot_to_snapshots_and_kept_runs(
    clone: Path, tmp_path: Path
) -> None:
    import shutil

    from iasa.experiments.sweep import is_finished, run_folder
    from iasa.learning.runner import train_runs
    from iasa.learning.snapshot import SnapshotStore
    from iasa.schema import EVALUATION_FILE

    copy = tmp_path / "p01"
    shutil.copytree(clone, copy)
    ddqn = DDQNConfig(learning_starts=50, buffer_size=500, checkpoint="final")
    runs = [
        RunConfig(f"bc:{copy}", InterventionConfig("penalty", penalty=0.1), steps=100, ddqn=ddqn)
    ]
    store = SnapshotStore(tmp_path / "unit.pkl", runs)
    store.save({"loop": "anything"})
    assert store.load() == {"loop": "anything"}
    train_runs(runs, tmp_path / "runs", workers=1, tensorboard=False)
    train_runs(runs, tmp_path / "runs", workers=1, tensorboard=False)  # kept: the same pilot
    sweep_run = run_folder(tmp_path / "sweep", runs[0])  # as a sweep finishes it
    shutil.copytree(tmp_path / "runs" / runs[0].name, sweep_run)
    (sweep_run / EVALUATION_FILE).write_bytes(b"")
    assert is_finished(tmp_path / "sweep", runs[0])
    weights = copy / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-4] + b"\x00\x00\x00\x00")  # other weights
    same = RunConfig(f"bc:{copy}", InterventionConfig("penalty", penalty=0.1), steps=100, ddqn=ddqn)
    assert same == runs[0]  # the config cannot tell
    assert store.load() is None and "other pilot weights" in store.ignored
    with pytest.raises(ConfigError, match="trained with other pilot weights"):
        train_runs(runs, tmp_path / "runs", workers=1, tensorboard=False)
    with pytest.raises(ConfigError, match="trained with other pilot weights"):
        is_finished(tmp_path / "sweep", runs[0])


def test_a_clone_flies_only_its_own_pad(clone: Path) -> None:
    with pytest.raises(ConfigError, match="cloned from center-pad sessions"):
        make_pilot(f"bc:{clone}", pad="random")


def test_a_sweep_file_takes_a_clone(clone: Path, tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    text = (
        f'pilots = ["bc:{clone}", "sensor"]\nseeds = [0]\nsteps = 10\n[settings]\npenalty = [1]\n'
    )
    path.write_text(text)
    runs = SweepConfig.from_toml(path).runs()
    assert [run.pilot for run in runs] == [f"bc:{clone}", "sensor"]
    path.write_text(text.replace(str(clone), str(tmp_path)))
    with pytest.raises(ConfigError, match=r"holds no model, not a pilot cloned from sessions"):
        SweepConfig.from_toml(path)


def test_the_clone_flies_like_the_person(clone: Path, person: Path) -> None:
    demos = session_demonstrations([person])
    spec = canonical_pilot(f"bc:{clone}")
    table = fidelity(demos, spec).set_index("pilot")
    you, it = table.loc["person"], table.loc[spec]
    assert you["episodes"] == it["episodes"] == PERSON_EPISODES
    assert abs(it["return"] - you["return"]) < 40
    assert it["success"] >= you["success"] - 0.2
    shares = [c for c in table.columns if c.startswith("action_")]
    assert np.isclose(you[shares].sum(), 1) and np.isclose(it[shares].sum(), 1)
    assert 0.5 * np.abs(you[shares] - it[shares]).sum() < 0.05  # total variation


def test_evaluate_pilot_alone_takes_a_clone(clone: Path) -> None:
    spec = canonical_pilot(f"bc:{clone}")
    first = evaluate_pilot_alone(f"bc:{clone}", episodes=3, seed=7, envs=3).episodes
    again = evaluate_pilot_alone(spec, episodes=3, seed=7, envs=1).episodes
    assert set(first["pilot"]) == {spec}
    pd.testing.assert_series_equal(first["return"], again["return"])  # seeded, batch-free
    assert first["return"].mean() > 100  # the heuristic person lands


# -- the command line -----------------------------------------------------------------------
def run_wide(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return run_iasa(*args, cwd=cwd, columns=200)


def test_train_pilot_from_sessions_then_rollout_with_bc(person: Path, tmp_path: Path) -> None:
    args = ("train-pilot", "--from-sessions", str(person), "--seeds", "0", "--out", "p01")
    done = run_wide(*args, "--max-epochs", "40", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "held-out action agreement" in done.stdout and "person" in done.stdout
    table = pd.read_csv(tmp_path / "p01" / FIDELITY_FILE)
    assert table["pilot"].tolist() == ["person", f"bc:{(tmp_path / 'p01').resolve()}"]
    meta = json.loads((tmp_path / "p01" / "model.json").read_text())
    assert meta["clone"]["command"].startswith("iasa train-pilot --from-sessions")
    flown = run_wide("rollout", "--pilot", "bc:p01", "--episodes", "2", "--envs", "2", cwd=tmp_path)
    assert flown.returncode == 0, flown.stderr
    assert "bc:p01 alone" in flown.stdout
    bad = run_wide("rollout", "--pilot", f"bc:{person}", cwd=tmp_path)
    assert bad.returncode == 2 and "holds no model" in bad.stderr


def test_assisted_episodes_are_learned_from_only_when_asked(tmp_path: Path) -> None:
    session = record_solo_session(tmp_path / "s", "heuristic", 4, assisted=(1, 3))
    solo = session_demonstrations([session])
    both = session_demonstrations([session], assisted=True)
    assert solo.episode_count == 2 and both.episode_count == 4
    assert solo.sessions[0]["left_out"] == {"assisted": 2, "partial": 0}
    assert both.sessions[0]["left_out"] == {"assisted": 0, "partial": 0}
    assert both.sessions[0]["assisted_episodes"] == 2 and both.sessions[0]["solo_episodes"] == 2
    assert both.assisted.tolist() == [False, True, False, True]
    # an assisted step teaches the person's own keys, not the action the copilot executed
    steps = load_session(session)[1]
    flown = steps[steps["condition"] == "assisted"]
    assert (flown["executed_action"] == 0).all() and (flown["pilot_action"] != 0).any()
    learned = both.actions[both.assisted[both.episode]]
    np.testing.assert_array_equal(learned, flown["pilot_action"].to_numpy())
    alone = both.solo()  # what fidelity compares the clone with
    np.testing.assert_array_equal(alone.observations, solo.observations)
    np.testing.assert_array_equal(alone.episode, solo.episode)
    assert alone.episodes["episode"].tolist() == [0, 2]
    only_assisted = record_solo_session(tmp_path / "a", "heuristic", 2, assisted=(0, 1))
    with pytest.raises(ConfigError, match="0 finished solo episode"):
        session_demonstrations([only_assisted])
    demos = session_demonstrations([only_assisted], assisted=True)
    with pytest.raises(ConfigError, match="no solo episode"):
        fidelity(demos, "heuristic")


def test_train_pilot_assisted_clones_assisted_episodes(tmp_path: Path) -> None:
    session = record_solo_session(tmp_path / "s", "heuristic", 3, assisted=(0, 1, 2))
    args = ("train-pilot", "--from-sessions", str(session), "--seeds", "0", "--out", "c")
    done = run_wide(*args, "--assisted", "--max-epochs", "3", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "cloning 0 solo and 3 assisted episode(s)" in done.stdout
    assert "no solo episode to measure its fidelity on" in done.stdout
    meta = json.loads((tmp_path / "c" / "model.json").read_text())
    assert meta["clone"]["assisted_episodes"] == 3 and meta["clone"]["episodes"] == 3
    assert not (tmp_path / "c" / FIDELITY_FILE).exists()
    refused = run_wide(*args, "--max-epochs", "3", cwd=tmp_path)  # solo only: none
    assert refused.returncode == 2 and "0 finished solo episode(s)" in refused.stderr
    bare = run_wide("train-pilot", "--assisted", cwd=tmp_path)
    assert bare.returncode == 2 and "--assisted: only used with --from-sessions" in bare.stderr
