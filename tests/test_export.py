"""A recorded session round-trips through a Minari dataset: every step, flag and outcome."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_iasa
from play_helpers import save_random_copilot

from iasa.errors import ConfigError
from iasa.export import dataset_steps, export_session, load_dataset
from iasa.play.session import load_session, read_meta


def fly(out: Path, copilot: str = "none", episodes: int = 3) -> Path:
    """A scripted person: main engine 8 frames in 20; short episodes (timeouts)."""
    from iasa.play.app import PlayApp, PlayConfig

    def script(frame):
        return {"main", "left"} if frame.step % 20 < 8 else set()

    config = PlayConfig(
        copilot=copilot, episodes=episodes, fps=0, out=str(out), end_pause=0, max_episode_steps=60
    )
    PlayApp(config, script).run()
    return out


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("export")
    model = save_random_copilot(root / "copilot", method="budget", budget=5)
    return {"solo": fly(root / "solo"), "assisted": fly(root / "assisted", str(model), 2)}


@pytest.mark.parametrize("kind", ["solo", "assisted"])
def test_a_session_round_trips_through_a_minari_dataset(
    sessions: dict[str, Path], tmp_path: Path, kind: str
) -> None:
    session = sessions[kind]
    episodes, steps = load_session(session)
    dataset = load_dataset(export_session(session, tmp_path / "ds"))
    assert dataset.total_episodes == len(episodes) and dataset.total_steps == len(steps)
    description = json.loads(dataset.storage.metadata["description"])
    assert description["iasa_session"] == read_meta(session)
    states = ["x", "y", "vx", "vy", "angle", "angular_velocity", "left_leg", "right_leg"]
    for episode, (_, recorded) in zip(
        dataset.iterate_episodes(), steps.groupby("episode"), strict=True
    ):
        count = len(recorded)
        assert episode.observations.shape == (count + 1, 8)
        np.testing.assert_allclose(episode.observations[:-1], recorded[states], atol=1e-6)
        np.testing.assert_array_equal(episode.actions, recorded["executed_action"])
        np.testing.assert_allclose(episode.rewards, recorded["raw_reward"])
        infos = {name: np.asarray(values)[1:, 0] for name, values in episode.infos.items()}
        for name in ("pilot_action", "copilot_action", "intervened", "charged", "budget_left"):
            np.testing.assert_array_equal(infos[name], recorded[name])
        np.testing.assert_allclose(infos["reward"], recorded["reward"])
        assert episode.truncations[-1] and not episode.terminations.any()  # 60-step timeouts
        assert not episode.truncations[:-1].any()
    if kind == "assisted":
        assert any(np.asarray(e.infos["intervened"]).any() for e in dataset.iterate_episodes())
    table = dataset_steps(tmp_path / "ds")
    assert len(table) == len(steps) and set(table["condition"]) == set(steps["condition"])
    np.testing.assert_array_equal(table["pilot_action"], steps["pilot_action"])


def test_the_final_state_is_rebuilt_and_a_session_that_does_not_replay_is_refused(
    sessions: dict[str, Path], tmp_path: Path
) -> None:
    from iasa.lander import make_lander

    _, steps = load_session(sessions["solo"])
    first = steps[steps["episode"] == 0]
    lander = make_lander()
    lander.reset(seed=int(first["episode_seed"].iloc[0]))
    for action in first["executed_action"]:
        final, *_ = lander.step(int(action))
    dataset = load_dataset(export_session(sessions["solo"], tmp_path / "ds"))
    episode = next(dataset.iterate_episodes())
    np.testing.assert_allclose(episode.observations[-1], final, atol=1e-6)
    edited = tmp_path / "edited"
    import shutil

    shutil.copytree(sessions["solo"], edited)
    path = edited / "episode-0000.csv"
    lines = path.read_text().splitlines()
    fields = lines[1].split(",")
    fields[5] = str(float(fields[5]) + 0.5)  # move the recorded x of the first step
    path.write_text("\n".join([lines[0], ",".join(fields), *lines[2:]]) + "\n")
    with pytest.raises(ConfigError, match="replaying its actions does not give"):
        export_session(edited, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()


def test_iasa_export_writes_a_dataset_and_refuses_to_overwrite(
    sessions: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    command = ["export", str(sessions["solo"]), "--out", str(out)]
    done = run_iasa(*command)
    assert done.returncode == 0, done.stderr
    assert load_dataset(out).total_episodes == 3
    again = run_iasa(*command)
    assert again.returncode == 2 and "exists" in again.stderr and "Traceback" not in again.stderr


def test_a_clone_learns_from_a_dataset_what_it_learns_from_the_session(
    sessions: dict[str, Path], tmp_path: Path
) -> None:
    from iasa.cloning import session_demonstrations

    dataset = export_session(sessions["solo"], tmp_path / "ds")
    from_session = session_demonstrations([sessions["solo"]])
    from_dataset = session_demonstrations([dataset])
    np.testing.assert_allclose(from_dataset.observations, from_session.observations, atol=1e-6)
    np.testing.assert_array_equal(from_dataset.actions, from_session.actions)
    np.testing.assert_array_equal(from_dataset.episode, from_session.episode)
    assert (from_dataset.pad, from_dataset.max_episode_steps) == (
        from_session.pad,
        from_session.max_episode_steps,
    )
    columns = ["episode", "episode_seed", "return", "steps", "outcome"]
    np.testing.assert_array_equal(
        from_dataset.episodes[columns].to_numpy(), from_session.episodes[columns].to_numpy()
    )
