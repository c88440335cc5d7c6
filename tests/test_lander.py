"""The six-action Box2D lander: directions, the random pad, rewards and outcomes."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from gymnasium.envs.box2d.lunar_lander import SCALE, VIEWPORT_W, LunarLander

from iasa.actions import CONTINUOUS_COMMANDS
from iasa.errors import ConfigError
from iasa.lander import OUTCOMES, PadLunarLander, landing_outcome, make_lander, pad_x_of
from iasa.pilots import heuristic_policy

PAD_VALUES = np.round(np.arange(-0.8, 0.81, 0.2), 6)  # chunks 1..9 of 11


def hover(obs: np.ndarray) -> int:
    """Main engine whenever falling: keeps the lander in the air for a while."""
    return 4 if obs[3] < 0 else 1


def run_episode(
    policy: Callable[[np.ndarray], int], seed: int, pad: str = "center", max_steps: int = 1000
) -> tuple[list[dict], bool, bool]:
    env = make_lander(pad, max_episode_steps=max_steps)
    obs, _ = env.reset(seed=seed)
    infos = []
    while True:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        infos.append(info)
        if terminated or truncated:
            return infos, terminated, truncated


def velocity_after(action: int, seed: int, steps: int = 20) -> np.ndarray:
    env = make_lander()
    env.reset(seed=seed)
    for _ in range(steps):
        obs, *_ = env.step(action)
    return obs[2:4]


# -- the six actions in Box2D -----------------------------------------------------
@pytest.mark.parametrize("seed", [0, 7])
def test_main_engine_raises_vertical_velocity_over_noop(seed: int) -> None:
    assert velocity_after(4, seed)[1] > velocity_after(1, seed)[1] + 0.3


@pytest.mark.parametrize("seed", [0, 7])
def test_lateral_actions_push_toward_minus_and_plus_x(seed: int) -> None:
    noop_vx = velocity_after(1, seed)[0]
    assert velocity_after(0, seed)[0] < noop_vx - 0.05
    assert velocity_after(2, seed)[0] > noop_vx + 0.05
    # Same with the main engine on (actions 3 and 5 against 4).
    main_vx = velocity_after(4, seed)[0]
    assert velocity_after(3, seed)[0] < main_vx - 0.05
    assert velocity_after(5, seed)[0] > main_vx + 0.05


def test_action_space_is_six_discrete_actions() -> None:
    env = make_lander()
    assert env.action_space.n == 6
    assert env.observation_space.shape == (8,)
    assert make_lander("random").observation_space.shape == (9,)


# -- the pad ---------------------------------------------------------------------
def test_center_pad_is_the_stock_pad() -> None:
    env = make_lander("center")
    obs, _ = env.reset(seed=3)
    assert obs.shape == (8,)
    assert env.unwrapped.pad_x == 0.0
    assert pad_x_of(obs)[0] == 0.0


def test_random_pad_follows_the_seed_and_covers_several_chunks() -> None:
    env = make_lander("random")
    pads = []
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        assert obs.shape == (9,)
        assert obs[8] == pytest.approx(env.unwrapped.pad_x)
        assert np.isclose(PAD_VALUES, obs[8], atol=1e-5).any(), obs[8]
        pads.append(float(obs[8]))
    assert len(set(np.round(pads, 4))) >= 6
    again = [float(env.reset(seed=seed)[0][8]) for seed in range(30)]
    assert again == pads
    fresh = make_lander("random")
    assert [float(fresh.reset(seed=seed)[0][8]) for seed in range(30)] == pads


def test_random_pad_terrain_is_flat_between_the_flags() -> None:
    env = make_lander("random")
    for seed in range(6):
        env.reset(seed=seed)
        lander = env.unwrapped
        half_width = VIEWPORT_W / SCALE / 2
        centre = (lander.helipad_x1 + lander.helipad_x2) / 2
        assert (centre - half_width) / half_width == pytest.approx(lander.pad_x, abs=1e-6)
        assert lander.helipad_x2 - lander.helipad_x1 == pytest.approx(half_width / 2.5)
        flat = 0
        for fixture in lander.moon.fixtures:
            (x1, y1), (x2, y2) = fixture.shape.vertices
            if lander.helipad_x1 - 1e-6 <= min(x1, x2) and max(x1, x2) <= lander.helipad_x2 + 1e-6:
                assert y1 == pytest.approx(lander.helipad_y)
                assert y2 == pytest.approx(lander.helipad_y)
                flat += 1
        assert flat == 2  # the two edges under the pad


def pad_shaping(s: np.ndarray, pad_x: float) -> float:
    """Gymnasium's shaping potential with the distance measured from the pad."""
    return (
        -100 * np.hypot(s[0] - pad_x, s[1])
        - 100 * np.hypot(s[2], s[3])
        - 100 * abs(s[4])
        + 10 * s[6]
        + 10 * s[7]
    )


@pytest.mark.parametrize("pad", ["center", "random"])
@pytest.mark.parametrize(
    ("action", "fuel"), [(1, 0.0), (4, 0.875 * 0.30), (5, 0.875 * 0.30 + 0.75 * 0.03)]
)
def test_step_reward_is_shaping_relative_to_the_pad_minus_fuel(
    pad: str, action: int, fuel: float
) -> None:
    env = make_lander(pad)
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        pad_x = env.unwrapped.pad_x
        for _ in range(5):
            previous = pad_shaping(obs, pad_x)
            obs, reward, terminated, _, _ = env.step(action)
            assert not terminated
            assert reward == pytest.approx(pad_shaping(obs, pad_x) - previous - fuel, abs=2e-3)


def test_unknown_pad_is_rejected_naming_it() -> None:
    with pytest.raises(ConfigError, match=r"pad.*'left'"):
        make_lander("left")


# -- outcomes --------------------------------------------------------------------
def heuristic(obs: np.ndarray) -> int:
    return int(heuristic_policy(obs[None])[0])


@pytest.mark.parametrize("pad", ["center", "random"])
def test_heuristic_pilot_mostly_lands(pad: str) -> None:
    outcomes = [run_episode(heuristic, seed, pad)[0][-1]["outcome"] for seed in range(5)]
    assert outcomes.count("success") >= 4, outcomes


def test_noop_crashes() -> None:
    for seed in range(3):
        infos, terminated, truncated = run_episode(lambda obs: 1, seed)
        assert terminated and not truncated
        assert infos[-1]["outcome"] == "crash"


def test_landing_outcome_keeps_resting_off_the_pad_apart_from_crashes() -> None:
    assert landing_outcome(at_rest=True, crashed=False, on_pad=True) == "success"
    assert landing_outcome(at_rest=True, crashed=False, on_pad=False) == "off_pad"
    assert landing_outcome(at_rest=True, crashed=True, on_pad=True) == "crash"
    assert landing_outcome(at_rest=False, crashed=True, on_pad=False) == "crash"
    assert OUTCOMES == ("success", "off_pad", "crash", "timeout")


def test_coming_to_rest_off_the_pad_is_off_pad_not_a_crash() -> None:
    def aim_beside_the_pad(obs: np.ndarray) -> int:
        shifted = obs.copy()
        shifted[0] -= 0.5  # the heuristic then aims at x = 0.5, right of the flags
        return heuristic(shifted)

    rested_off_pad = 0
    for seed in range(3):
        env = make_lander("center")
        obs, _ = env.reset(seed=seed)
        while True:
            obs, reward, terminated, truncated, info = env.step(aim_beside_the_pad(obs))
            if terminated or truncated:
                break
        lander = env.unwrapped
        if terminated and not lander.lander.awake and not lander.game_over:
            on_pad = lander.helipad_x1 <= lander.lander.position.x <= lander.helipad_x2
            assert info["outcome"] == ("success" if on_pad else "off_pad")
            rested_off_pad += not on_pad
            # the stock centre-pad reward pays the +100 landing bonus for it
            assert on_pad or reward == pytest.approx(100.0)
    assert rested_off_pad >= 1


def test_hovering_past_the_step_limit_is_a_timeout() -> None:
    for seed in range(3):
        infos, terminated, truncated = run_episode(hover, seed, max_steps=60)
        assert len(infos) == 60
        assert truncated and not terminated
        assert infos[-1]["outcome"] == "timeout"


def test_flying_off_the_screen_is_a_crash() -> None:
    infos, terminated, _ = run_episode(lambda obs: 5 if obs[3] < 0 else 2, 0)
    assert terminated
    assert infos[-1]["outcome"] == "crash"


@pytest.mark.parametrize("pad", ["center", "random"])
def test_only_the_last_info_of_an_episode_has_an_outcome(pad: str) -> None:
    policies = [heuristic, lambda obs: 1, hover]
    for seed, policy in enumerate(policies):
        infos, _, _ = run_episode(policy, seed, pad, max_steps=300)
        assert infos[-1]["outcome"] in OUTCOMES
        assert all("outcome" not in info for info in infos[:-1])


def test_max_episode_steps_must_be_positive() -> None:
    with pytest.raises(ConfigError, match="max_episode_steps"):
        make_lander(max_episode_steps=0)


def _stock_flight(lean: bool, pad: str, commands: np.ndarray, seed: int) -> list[tuple]:
    """Every step's (state, reward, terminated) of one lander flying ``commands``,
    through :func:`lean_stock_step` or through Gymnasium's own ``LunarLander.step``."""
    lander = PadLunarLander(pad=pad)
    if not lean:  # the stock code, as with wind or rendering
        lander._stock_step = lambda action: LunarLander.step(lander, action)
    lander.reset(seed=seed)
    steps = []
    for command in commands:
        state, reward, terminated, truncated, _ = lander.step(command)
        steps.append((state.tobytes(), reward, terminated))
        if terminated or truncated:
            lander.reset()
    steps.append(lander.np_random.bit_generator.state["state"]["state"])  # draws alike
    return steps


@pytest.mark.parametrize("pad", ["center", "random"])
def test_the_lean_step_is_gymnasiums_bit_for_bit(pad: str) -> None:
    """Over episodes of the six commands and of arbitrary continuous ones (float32, both
    engines at every power, out of range too), crashes and landings included."""
    rng = np.random.default_rng(7)
    six = CONTINUOUS_COMMANDS[rng.integers(0, 6, 3000)]
    free = rng.uniform(-1.3, 1.3, (3000, 2)).astype(np.float32)
    free[::7] = [0.0, 0.5]  # the edges of each engine's dead zone
    free[::11] = [1e-8, -0.5]
    for commands in (six, free):
        lean, gymnasium = (_stock_flight(x, pad, commands, seed=3) for x in (True, False))
        assert lean == gymnasium
    outcomes = {terminated for _, _, terminated in _stock_flight(True, pad, six, 3)[:-1]}
    assert outcomes == {True, False}


@pytest.mark.parametrize("setting", ["wind", "render"])
def test_wind_and_rendering_take_gymnasiums_own_step(
    setting: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    lander = PadLunarLander(render_mode="rgb_array" if setting == "render" else None)
    lander.enable_wind = setting == "wind"
    lander.reset(seed=0)
    calls = []
    stock_step = LunarLander.step
    monkeypatch.setattr(
        LunarLander, "step", lambda self, action: calls.append(action) or stock_step(self, action)
    )
    lander.step(CONTINUOUS_COMMANDS[0])
    assert len(calls) == 1
    lander.enable_wind, lander.render_mode = False, None
    lander.step(CONTINUOUS_COMMANDS[0])
    assert len(calls) == 1  # the lean step
