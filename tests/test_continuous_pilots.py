"""Continuous pilots on constructed states: behaviour, noise statistics, seeding and batching."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from gymnasium.envs.box2d.lunar_lander import heuristic as gym_heuristic
from pilot_states import noisy_samples, seeded, states

from iasa import continuous_pilots
from iasa.continuous_pilots import ContinuousLaggyPilot, ContinuousNoisyPilot
from iasa.errors import ConfigError
from iasa.pilot_factory import make_continuous_pilot, make_continuous_pilots
from iasa.pilots import Pilot, PilotGroup, heuristic_commands, heuristic_policy


class FreshCommands:
    """A policy whose every row of every call is a new command (so a repeat is a repeat)."""

    def __init__(self) -> None:
        self.calls = 0
        self.last = np.zeros((0, 2))

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        n = len(observations)
        base = (self.calls * 97 + np.arange(n)) % 1000 / 1000
        self.last = np.column_stack([base, -base]).astype(np.float32)
        self.calls += 1
        return self.last


# -- noop, sensor, heuristic -------------------------------------------------------
def test_noop_pilot_gives_zero_commands() -> None:
    commands = make_continuous_pilot("noop", 5).act(states(5))
    np.testing.assert_array_equal(commands, np.zeros((5, 2)))
    assert commands.dtype == np.float32


@pytest.mark.parametrize(
    ("x", "pad_x", "lateral"),
    [
        (0.5, None, -0.75),
        (-0.5, None, 0.75),
        (0.05, None, 0.0),
        (0.3, 0.6, 0.75),
        (0.0, -0.6, -0.75),
    ],
)
def test_sensor_pilot_thrusts_toward_the_pad_beyond_its_deadband(
    x: float, pad_x: float | None, lateral: float
) -> None:
    obs = np.zeros((1, 8 if pad_x is None else 9), dtype=np.float32)
    obs[0, 0] = x
    if pad_x is not None:
        obs[0, 8] = pad_x
    main, side = make_continuous_pilot("sensor").act(obs)[0]
    assert side == lateral
    assert main <= 0  # the main engine fires only for main > 0
    assert make_continuous_pilot("sensor", deadband=0.6).act(obs)[0, 1] in (0.0, lateral)


def test_sensor_pilot_never_fires_the_main_engine() -> None:
    rng = np.random.default_rng(3)
    obs = states(1000, rng.choice(np.arange(-0.8, 0.81, 0.2), size=1000))
    obs[:, 0] = rng.uniform(-1, 1, size=1000)
    commands = make_continuous_pilot("sensor", 1000).act(obs)
    assert (commands[:, 0] <= 0).all()
    assert set(np.unique(commands[:, 1])) == {-0.75, 0.0, 0.75}


def test_heuristic_pilot_flies_gymnasiums_continuous_heuristic_relative_to_the_pad() -> None:
    pad_x = np.random.default_rng(5).choice(np.arange(-0.8, 0.81, 0.2), size=200)
    obs = states(200, pad_x)
    commands = make_continuous_pilot("heuristic", 200).act(obs)
    continuous = SimpleNamespace(unwrapped=SimpleNamespace(continuous=True))
    for row, command in zip(obs, commands, strict=True):
        shifted = row[:8].astype(np.float64)
        shifted[0] -= row[8]
        np.testing.assert_array_equal(
            command, gym_heuristic(continuous, shifted).astype(np.float32)
        )
    assert commands.dtype == np.float32 and (np.abs(commands) <= 1).all()


def test_the_discrete_heuristic_is_the_continuous_one_discretised() -> None:
    commands = heuristic_commands(states(500, seed=4))
    actions = heuristic_policy(states(500, seed=4))
    np.testing.assert_array_equal(actions // 3, commands[:, 0] > 0)
    np.testing.assert_array_equal(
        actions % 3, np.where(commands[:, 1] < -0.5, 0, np.where(commands[:, 1] > 0.5, 2, 1))
    )


@pytest.mark.parametrize("spec", ["optimal", "laggy:base=optimal", "noisy:base=optimal"])
def test_without_a_shipped_sac_pilot_optimal_is_refused_in_one_line(
    spec: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(continuous_pilots, "PILOT_MODELS", tmp_path)  # nothing shipped
    with pytest.raises(ConfigError) as error:
        make_continuous_pilot(spec)
    message = str(error.value)
    assert message.startswith("pilot 'optimal': no continuous optimal pilot is shipped for the")
    assert "iasa train-pilot --actions continuous" in message and "\n" not in message


def test_laggy_and_noisy_still_fly_the_heuristic_unless_base_is_optimal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(continuous_pilots, "PILOT_MODELS", tmp_path)  # optimal would fail to load
    obs = states(50, seed=9)
    heuristic = heuristic_commands(obs).astype(np.float32)
    for spec in ("laggy:p=0", "noisy:p=0"):
        np.testing.assert_array_equal(make_continuous_pilot(spec, 50).act(obs), heuristic)


def test_unknown_pilots_and_parameters_are_refused() -> None:
    with pytest.raises(ConfigError, match="drunk"):
        make_continuous_pilot("drunk")
    with pytest.raises(ConfigError, match="lag"):
        make_continuous_pilot("laggy", lag=0.5)
    with pytest.raises(ConfigError, match="p"):
        make_continuous_pilot("noisy", p=1.5)


# -- laggy -----------------------------------------------------------------------
def test_laggy_pilot_repeats_its_previous_command_with_probability_p() -> None:
    policy = FreshCommands()
    pilot = seeded(ContinuousLaggyPilot(policy, num_envs=20), list(range(20)))
    obs = states(20)
    previous = pilot.act(obs)
    repeats = []
    for _ in range(500):
        acted = pilot.act(obs)
        repeats.append((acted == previous).all(axis=1))
        previous = acted
    assert np.mean(repeats) == pytest.approx(0.8, abs=0.015)


def test_laggy_pilot_takes_the_policy_command_on_the_first_step_after_reset() -> None:
    policy = FreshCommands()
    pilot = seeded(ContinuousLaggyPilot(policy, num_envs=3, p=1.0), [0, 1, 2])
    obs = states(3)
    first = pilot.act(obs)
    np.testing.assert_array_equal(pilot.act(obs), first)  # p = 1: always repeats ...
    pilot.reset(1)
    again = pilot.act(obs)
    np.testing.assert_array_equal(again[[0, 2]], first[[0, 2]])
    np.testing.assert_array_equal(again[1], policy.last[0])  # ... but not across a reset


def test_the_default_laggy_pilot_flies_the_heuristic_when_it_does_not_repeat() -> None:
    pilot = seeded(make_continuous_pilot("laggy", 100), list(range(100)))
    previous = None
    fresh_seen = 0
    for t in range(30):
        obs = states(100, seed=t)
        acted = pilot.act(obs)
        fresh = np.ones(100, dtype=bool) if previous is None else ~(acted == previous).all(axis=1)
        np.testing.assert_array_equal(
            acted[fresh], heuristic_commands(obs[fresh]).astype(np.float32)
        )
        fresh_seen += int(fresh.sum())
        previous = acted
    assert fresh_seen > 100 + 0.1 * 100 * 29  # clipped heuristic commands repeat too


# -- noisy -----------------------------------------------------------------------
def fly_noisy(pilot: ContinuousNoisyPilot, steps: int) -> tuple[np.ndarray, ...]:
    """(fresh, acted, in_burst): [steps, envs, 2], [steps, envs, 2], [steps, envs]."""
    pilot.policy = policy = FreshCommands()
    return noisy_samples(pilot, policy, steps)


def test_noisy_pilot_replaces_each_engine_command_with_probability_p() -> None:
    pilot = seeded(make_continuous_pilot("noisy", 50), list(range(50)))
    fresh, acted, _ = fly_noisy(pilot, 400)  # 20,000 steps
    replaced = acted != fresh
    assert replaced[..., 0].mean() == pytest.approx(0.15, abs=0.012)
    assert replaced[..., 1].mean() == pytest.approx(0.15, abs=0.012)
    assert (replaced[..., 0] & replaced[..., 1]).mean() == pytest.approx(0.15**2, abs=0.006)
    random = acted[replaced]
    assert random.min() >= -1 and random.max() <= 1
    assert np.histogram(random, bins=4, range=(-1, 1))[0] / len(random) == pytest.approx(
        [0.25] * 4, abs=0.03
    )


def test_noisy_burst_mode_gives_uniform_commands_in_bursts_only() -> None:
    pilot = seeded(make_continuous_pilot("noisy", 20, mode="burst"), list(range(20)))
    fresh, acted, in_burst = fly_noisy(pilot, 2000)
    assert in_burst.mean() == pytest.approx(0.5, abs=0.05)
    np.testing.assert_array_equal(acted[~in_burst], fresh[~in_burst])
    burst = acted[in_burst]
    assert (burst != fresh[in_burst]).all()
    assert burst.mean(axis=0) == pytest.approx([0.0, 0.0], abs=0.02)
    assert burst.var(axis=0) == pytest.approx([1 / 3, 1 / 3], abs=0.02)  # uniform on [-1, 1]
    pilot.in_burst[:] = True
    pilot.reset(3)
    assert not pilot.in_burst[3] and pilot.in_burst[2]
    assert make_continuous_pilot("noisy", mode="burst").params()["mode"] == "burst"


# -- seeding and batching ----------------------------------------------------------
SPECS = [("laggy", {}), ("noisy", {}), ("noisy", {"mode": "burst"})]


def act_sequence(pilot: Pilot, obs: np.ndarray) -> np.ndarray:
    return np.array([pilot.act(o) for o in obs])


@pytest.mark.parametrize(("name", "params"), SPECS)
def test_same_seed_gives_the_same_commands_and_global_randomness_does_not_matter(
    name: str, params: dict
) -> None:
    obs = np.array([states(3, seed=t) for t in range(150)])
    np.random.seed(0)
    first = act_sequence(seeded(make_continuous_pilot(name, 3, **params), [1, 2, 3]), obs)
    np.random.seed(1)
    same = act_sequence(seeded(make_continuous_pilot(name, 3, **params), [1, 2, 3]), obs)
    other = act_sequence(seeded(make_continuous_pilot(name, 3, **params), [4, 5, 6]), obs)
    np.testing.assert_array_equal(first, same)
    assert (first != other).any()


@pytest.mark.parametrize(("name", "params"), SPECS)
def test_environments_are_independent_batched_or_one_by_one(name: str, params: dict) -> None:
    seeds = [11, 12, 13, 14]
    batch = seeded(make_continuous_pilot(name, 4, **params), seeds)
    singles = [seeded(make_continuous_pilot(name, 1, **params), [seed]) for seed in seeds]
    schedule = np.random.default_rng(0)  # which envs act or reset at each step
    for t in range(200):
        obs = states(4, seed=t)
        acting = np.arange(4) if t % 3 == 0 else np.flatnonzero(schedule.random(4) < 0.5)
        commands = batch.act(obs[acting], None if t % 3 == 0 else acting)
        for row, index in enumerate(acting):
            np.testing.assert_array_equal(
                commands[row], singles[index].act(obs[index : index + 1])[0]
            )
        for index in np.flatnonzero(schedule.random(4) < 0.05):
            batch.reset(index)
            singles[index].reset(0)


def test_pilots_by_name_per_environment_are_grouped() -> None:
    group = make_continuous_pilots(["sensor", "sensor", "noop"])
    assert isinstance(group, PilotGroup) and group.name == "sensor+noop"
    obs = np.zeros((3, 8), dtype=np.float32)
    obs[:, 0] = 0.5
    commands = group.act(obs)
    assert commands.dtype == np.float32
    np.testing.assert_array_equal(commands, [[-0.75, -0.75], [-0.75, -0.75], [0.0, 0.0]])
