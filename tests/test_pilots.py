"""Simulated pilots on constructed states: behaviour, noise statistics and batching."""

from __future__ import annotations

import numpy as np
import pytest
from pilot_states import noisy_samples, seeded, states

from iasa.actions import NOOP, lateral_engine, main_engine
from iasa.errors import ConfigError
from iasa.pilot_factory import make_pilot
from iasa.pilots import (
    LaggyPilot,
    NoisyPilot,
    NoopPilot,
    Pilot,
    SensorPilot,
    heuristic_policy,
    pilot_rng,
)


class CountingPolicy:
    """Returns a new, never repeated value for every row of every call.

    The values are not valid lander actions, which is the point: a pilot's
    output equal to its previous output can only be a repeat.
    """

    def __init__(self) -> None:
        self.calls = 0
        self.last = np.array([], dtype=np.int64)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        n = len(observations)
        self.last = 1000 + self.calls * 1000 + np.arange(n)
        self.calls += 1
        return self.last


class CyclingPolicy:
    """Valid actions that change every call (row ``i`` of call ``t`` plays ``(t + i) % 6``)."""

    def __init__(self) -> None:
        self.calls = 0
        self.last = np.array([], dtype=np.int64)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        self.last = (self.calls + np.arange(len(observations))) % 6
        self.calls += 1
        return self.last


# -- noop and sensor -------------------------------------------------------------
def test_noop_pilot_always_does_nothing() -> None:
    pilot = NoopPilot(num_envs=50)
    np.testing.assert_array_equal(pilot.act(states(50)), np.full(50, NOOP))
    np.testing.assert_array_equal(pilot.act(states(3, np.zeros(3)), np.array([4, 9, 2])), [1, 1, 1])
    assert make_pilot("noop").act(states(1))[0] == NOOP


def sensor_obs(x: float, pad_x: float | None) -> np.ndarray:
    obs = np.zeros(8 if pad_x is None else 9, dtype=np.float32)
    obs[0] = x
    obs[1] = 0.8
    if pad_x is not None:
        obs[8] = pad_x
    return obs


@pytest.mark.parametrize(
    ("x", "pad_x", "expected"),
    [
        (0.5, None, 0),  # pad (centre) is to the left: push toward -x
        (0.15, None, 0),
        (-0.5, None, 2),
        (-0.15, None, 2),
        (0.05, None, 1),  # inside the deadband
        (-0.05, None, 1),
        (0.0, 0.6, 2),
        (0.3, 0.6, 2),  # right of the centre, still left of the pad
        (0.0, -0.6, 0),
        (-0.3, -0.6, 0),
        (0.55, 0.6, 1),
        (-0.45, -0.4, 1),
        (0.8, 0.4, 0),
    ],
)
def test_sensor_pilot_steers_toward_the_pad(x: float, pad_x: float | None, expected: int) -> None:
    assert SensorPilot().act(sensor_obs(x, pad_x)[None])[0] == expected
    assert make_pilot("sensor").act(sensor_obs(x, pad_x)[None])[0] == expected


@pytest.mark.parametrize("pad", ["center", "random"])
def test_sensor_pilot_never_fires_the_main_engine(pad: str) -> None:
    rng = np.random.default_rng(3)
    pad_x = rng.choice(np.arange(-0.8, 0.81, 0.2), size=2000) if pad == "random" else None
    obs = states(2000, pad_x)
    obs[:, 0] = rng.uniform(-1, 1, size=2000)
    actions = make_pilot("sensor", num_envs=2000, pad=pad).act(obs)
    assert (actions < 3).all()
    assert set(actions.tolist()) == {0, 1, 2}


def test_sensor_deadband_is_configurable() -> None:
    pilot = make_pilot("sensor", deadband=0.3)
    assert pilot.act(sensor_obs(0.2, None)[None])[0] == 1
    assert pilot.act(sensor_obs(0.4, None)[None])[0] == 0


# -- laggy -----------------------------------------------------------------------
def test_laggy_pilot_repeats_its_previous_action_with_probability_p() -> None:
    policy = CountingPolicy()
    pilot = seeded(LaggyPilot(policy, num_envs=1, p=0.8), [0])
    obs = states(1)
    repeats = steps = 0
    for _ in range(200):
        pilot.reset(0)
        previous = None
        for _ in range(100):
            action = pilot.act(obs)[0]
            if previous is not None:
                steps += 1
                repeats += action == previous
            previous = action
    assert steps == 200 * 99
    assert repeats / steps == pytest.approx(0.8, abs=0.015)


def test_laggy_pilot_never_repeats_on_the_first_step_after_reset() -> None:
    policy = CountingPolicy()
    pilot = seeded(LaggyPilot(policy, num_envs=4, p=0.99), [0, 1, 2, 3])
    obs = states(4)
    for _ in range(100):
        for index in range(4):
            pilot.reset(index)
        first = pilot.act(obs)
        np.testing.assert_array_equal(first, policy.last)  # the policy's fresh action
        pilot.act(obs)
        pilot.act(obs)


def test_laggy_pilot_extremes() -> None:
    policy = CountingPolicy()
    never = seeded(LaggyPilot(policy, p=0.0), [0])
    actions = [never.act(states(1))[0] for _ in range(50)]
    assert len(set(actions)) == 50
    always = seeded(LaggyPilot(CountingPolicy(), p=1.0), [0])
    actions = [always.act(states(1))[0] for _ in range(50)]
    assert set(actions) == {actions[0]}


def test_the_default_laggy_pilot_repeats_80_percent_and_otherwise_flies_the_optimal_pilot() -> None:
    n, steps = 400, 50
    pilot = seeded(make_pilot("laggy", num_envs=n), list(range(n)))
    optimal = make_pilot("optimal", num_envs=n)
    repeated = fresh_is_optimal = fresh = 0
    previous = None
    for t in range(steps):
        obs = states(n, seed=t)
        acted = pilot.act(obs)
        if previous is not None:
            repeat = acted == previous
            repeated += int(repeat.sum())
            own = ~repeat  # a non-repeat is the optimal pilot's choice now
            fresh += int(own.sum())
            fresh_is_optimal += int((acted[own] == optimal.act(obs)[own]).sum())
        previous = acted
    # repeats also happen when the optimal choice equals the previous action
    assert 0.8 <= repeated / (n * (steps - 1)) <= 0.86
    assert fresh_is_optimal == fresh > 0


# -- noisy -----------------------------------------------------------------------
def test_noisy_pilot_corrupts_about_28_percent_of_steps_at_p_015() -> None:
    policy = CyclingPolicy()
    pilot = seeded(NoisyPilot(policy, num_envs=50), list(range(50)))
    fresh, acted, _ = noisy_samples(pilot, policy, 400)  # 20,000 steps
    assert ((acted >= 0) & (acted < 6)).all()
    corrupted = acted != fresh
    assert corrupted.mean() == pytest.approx(1 - 0.85**2, abs=0.015)
    main_flipped = main_engine(acted) != main_engine(fresh)
    lateral_switched = lateral_engine(acted) != lateral_engine(fresh)
    assert main_flipped.mean() == pytest.approx(0.15, abs=0.012)
    assert lateral_switched.mean() == pytest.approx(0.15, abs=0.012)
    assert (main_flipped & lateral_switched).mean() == pytest.approx(0.15**2, abs=0.006)
    # A switched lateral engine takes each of its two other values about equally.
    shift = (lateral_engine(acted) - lateral_engine(fresh)) % 3
    assert (shift[lateral_switched] == 1).mean() == pytest.approx(0.5, abs=0.05)


def test_noisy_pilot_corrupts_each_row_by_its_own_draws_as_the_rule_says() -> None:
    # the rule, one row at a time: two uniforms (main, lateral), then the lateral shift
    policy = CyclingPolicy()
    pilot = seeded(NoisyPilot(policy, num_envs=6, p=0.5), list(range(6)))
    twins = [pilot_rng(seed) for seed in range(6)]
    for t in range(50):
        obs = states(6, seed=t)
        acted = pilot.act(obs)
        fresh = policy.last  # what the policy chose before the corruption
        for row, rng in enumerate(twins):
            flip_main, switch_lateral = rng.random(2) < 0.5
            shift = rng.integers(1, 3)
            main = main_engine(fresh[row]) ^ int(flip_main)
            lateral = (lateral_engine(fresh[row]) + shift * int(switch_lateral)) % 3
            assert acted[row] == 3 * main + lateral, (t, row)


def test_noisy_pilot_p_is_configurable() -> None:
    policy = CyclingPolicy()
    pilot = seeded(make_pilot("noisy", num_envs=50, p=0.4), list(range(50)))
    pilot.policy = policy
    fresh, acted, _ = noisy_samples(pilot, policy, 200)
    assert (acted != fresh).mean() == pytest.approx(1 - 0.6**2, abs=0.02)
    assert make_pilot("noisy").params() == {"mode": "independent", "p": 0.15}


def runs(flags: np.ndarray) -> list[int]:
    """Lengths of the runs of True in each column of ``flags`` [steps, envs]."""
    lengths = []
    for column in flags.T:
        length = 0
        for flag in column:
            if flag:
                length += 1
            elif length:
                lengths.append(length)
                length = 0
    return lengths


def test_noisy_burst_mode_is_in_burst_half_the_time_in_long_runs() -> None:
    policy = CyclingPolicy()
    pilot = seeded(NoisyPilot(policy, num_envs=20, mode="burst"), list(range(20)))
    fresh, acted, in_burst = noisy_samples(pilot, policy, 2000)  # 40,000 steps
    # Switching on and off with probability 0.1 each: half the time in a burst.
    assert in_burst.mean() == pytest.approx(0.5, abs=0.05)
    assert np.mean(runs(in_burst)) == pytest.approx(10, rel=0.2)  # 1 / burst_off
    assert np.mean(runs(~in_burst)) == pytest.approx(10, rel=0.2)  # 1 / burst_on
    corrupted = acted != fresh
    assert not corrupted[~in_burst].any()  # outside bursts the action is the policy's
    # Inside bursts the action is uniform over the six (equal to fresh 1/6 of the time).
    assert corrupted[in_burst].mean() == pytest.approx(5 / 6, abs=0.03)
    counts = np.bincount(acted[in_burst], minlength=6) / in_burst.sum()
    np.testing.assert_allclose(counts, 1 / 6, atol=0.02)
    assert max(runs(corrupted)) > 10
    assert np.mean(runs(corrupted)) > 2  # independent noise gives about 1.4


def test_noisy_burst_rates_are_configurable_and_cleared_at_reset() -> None:
    policy = CyclingPolicy()
    pilot = seeded(
        make_pilot("noisy", num_envs=20, mode="burst", burst_on=0.05, burst_off=0.2),
        list(range(20)),
    )
    pilot.policy = policy
    _, _, in_burst = noisy_samples(pilot, policy, 2000)
    assert in_burst.mean() == pytest.approx(0.05 / 0.25, abs=0.04)
    pilot.in_burst[:] = True
    pilot.reset(3)
    assert not pilot.in_burst[3]
    assert pilot.in_burst[2]


def test_noisy_independent_mode_has_no_runs_of_corruption() -> None:
    policy = CyclingPolicy()
    pilot = seeded(NoisyPilot(policy, num_envs=50), list(range(50)))
    fresh, acted, _ = noisy_samples(pilot, policy, 400)
    assert np.mean(runs(acted != fresh)) == pytest.approx(1 / 0.7225, abs=0.1)


# -- randomness and batching -----------------------------------------------------
def act_sequence(pilot: Pilot, obs: np.ndarray) -> np.ndarray:
    return np.array([pilot.act(o) for o in obs])


PILOT_SPECS = [
    ("laggy", {}),
    ("noisy", {}),
    ("noisy", {"mode": "burst"}),
]


@pytest.mark.parametrize(("name", "params"), PILOT_SPECS)
def test_pilot_noise_follows_the_seed_only(name: str, params: dict) -> None:
    obs = np.array([states(3, seed=t) for t in range(150)])
    np.random.seed(0)
    first = act_sequence(seeded(make_pilot(name, 3, **params), [1, 2, 3]), obs)
    np.random.seed(1)  # global randomness must not matter
    same = act_sequence(seeded(make_pilot(name, 3, **params), [1, 2, 3]), obs)
    other = act_sequence(seeded(make_pilot(name, 3, **params), [4, 5, 6]), obs)
    np.testing.assert_array_equal(first, same)
    assert (first != other).any()


def test_pilot_stream_differs_from_the_environment_stream() -> None:
    assert pilot_rng(7).random() != np.random.default_rng(7).random()
    assert pilot_rng(7).random() == pilot_rng(7).random()


@pytest.mark.parametrize(("name", "params"), PILOT_SPECS)
def test_batched_pilot_matches_pilots_called_one_by_one(name: str, params: dict) -> None:
    num_envs, seeds = 5, [11, 12, 13, 14, 15]
    batch = seeded(make_pilot(name, num_envs, **params), seeds)
    singles = [seeded(make_pilot(name, 1, **params), [seed]) for seed in seeds]
    schedule = np.random.default_rng(0)  # which envs act or reset at each step
    noise_seen = False
    for t in range(300):
        obs = states(num_envs, seed=t)
        if t % 3 == 0:
            acting = np.arange(num_envs)
            actions = batch.act(obs)
        else:  # the partial path: only some environments act
            acting = np.flatnonzero(schedule.random(num_envs) < 0.5)
            actions = batch.act(obs[acting], acting)
        assert len(actions) == len(acting)
        for row, index in enumerate(acting):
            single = singles[index].act(obs[index : index + 1])[0]
            assert actions[row] == single, (t, index)
        noise_seen |= bool((actions != batch.policy(obs[acting])).any())
        for index in np.flatnonzero(schedule.random(num_envs) < 0.05):  # some episodes end
            batch.reset(index)
            singles[index].reset(0)
    assert noise_seen


# -- the optimal stand-in ----------------------------------------------------------
def test_heuristic_policy_aims_at_the_pad() -> None:
    pad_x = np.random.default_rng(5).choice(np.arange(-0.8, 0.81, 0.2), size=300)
    random_pad = states(300, pad_x)
    centred = random_pad[:, :8].copy()
    centred[:, 0] -= pad_x
    actions = heuristic_policy(random_pad)
    assert actions.dtype == np.int64
    assert set(actions.tolist()) <= set(range(6))
    np.testing.assert_array_equal(actions, heuristic_policy(centred))


@pytest.mark.parametrize("name", ["optimal", "heuristic"])
def test_scripted_pilots_give_valid_actions(name: str) -> None:
    actions = make_pilot(name, num_envs=200).act(states(200))
    assert set(actions.tolist()) <= set(range(6))
    assert len(set(actions.tolist())) > 1


# -- make_pilot validation -----------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "params", "words"),
    [
        ("drunk", {}, ["pilot", "'drunk'", "laggy", "noisy"]),
        ("laggy", {"lag": 0.5}, ["'lag'", "'laggy'", "p"]),
        ("noop", {"p": 0.5}, ["'p'", "'noop'"]),
        ("sensor", {"mode": "burst"}, ["'mode'", "'sensor'", "deadband"]),
        ("laggy", {"p": 1.5}, ["p", "1.5"]),
        ("noisy", {"p": -0.1}, ["p", "-0.1"]),
        ("noisy", {"mode": "chaos"}, ["mode", "'chaos'", "burst"]),
        ("noisy", {"mode": "burst", "burst_on": 2.0}, ["burst_on", "2.0"]),
        ("laggy", {"base": "expert"}, ["base", "'expert'"]),
        ("sensor", {"deadband": -0.1}, ["deadband", "-0.1"]),
    ],
)
def test_make_pilot_rejects_unknown_pilots_and_parameters(
    name: str, params: dict, words: list[str]
) -> None:
    with pytest.raises(ConfigError) as raised:
        make_pilot(name, **params)
    for word in words:
        assert word in str(raised.value)


def test_pilot_needs_at_least_one_environment() -> None:
    with pytest.raises(ConfigError, match="num_envs"):
        make_pilot("noop", num_envs=0)
