"""The continuous copilot env: API checkers, the gate on a fake lander, infos, seeding, batching."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from env_checks import run_checkers
from fake_continuous_lander import (
    FakeContinuousLander,
    fake_continuous_env,
    step_command,
    stepping_pilot,
)
from fake_lander import RAW_REWARD

import iasa
from iasa.continuous_env import (
    ContinuousCopilotBatch,
    CopilotLunarLanderContinuous,
    CopilotVectorEnvContinuous,
)
from iasa.copilot_env import CopilotLunarLander
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.lander import OUTCOMES
from iasa.pilot_factory import make_continuous_pilot
from iasa.pilots import pilot_rng

METHODS = {
    "tolerance": {"alpha": 0.5},
    "budget": {"budget": 5},
    "penalty": {"penalty": 0.1},
    "adaptive": {"target_rate": 0.3},
}
OPEN, CLOSED = 1.0, -1.0


def copilot(command: list[float] | np.ndarray, gate: float) -> np.ndarray:
    return np.array([*command, gate], dtype=np.float32)


# -- API ---------------------------------------------------------------------------
@pytest.mark.parametrize("pad", ["center", "random"])
@pytest.mark.parametrize("method", list(METHODS))
def test_env_checkers_pass_for_every_method_and_pad(method: str, pad: str) -> None:
    pilot = "laggy" if pad == "center" else "noisy"
    kwargs = {"pilot": pilot, "method": method, "pad": pad, **METHODS[method]}
    run_checkers(CopilotLunarLanderContinuous(**kwargs))
    made = gym.make("iasa/CopilotLunarLanderContinuous-v0", **kwargs)  # the passive checker
    assert isinstance(made.unwrapped, CopilotLunarLanderContinuous)
    run_checkers(made)  # with a spec: also seeding determinism and the render modes


def test_registered_env_builds_with_only_the_methods_parameter() -> None:
    env = gym.make("iasa/CopilotLunarLanderContinuous-v0", penalty=0.1)
    assert env.action_space == gym.spaces.Box(-1, 1, (3,), np.float32)
    obs, info = env.reset(seed=0)
    assert obs.shape == (10,)
    assert info["pilot_action"].shape == (2,)
    with pytest.raises(ConfigError, match="budget"):
        CopilotLunarLanderContinuous(pilot="noop", method="budget")


@pytest.mark.parametrize(
    ("pad", "method", "size"),
    [("center", "penalty", 10), ("center", "budget", 11), ("random", "adaptive", 11)],
)
def test_observation_is_state_then_pilot_command_then_budget(
    pad: str, method: str, size: int
) -> None:
    env = CopilotLunarLanderContinuous(pilot="noisy", method=method, pad=pad, **METHODS[method])
    state_size = 9 if pad == "random" else 8
    obs, info = env.reset(seed=1)
    assert env.observation_space.shape == (size,)
    for _ in range(10):
        assert obs in env.observation_space
        np.testing.assert_array_equal(obs[:8], env.batch.states[0, :8])
        np.testing.assert_array_equal(obs[state_size : state_size + 2], info["pilot_action"])
        if pad == "random":
            assert obs[8] == 0.0  # the copilot must infer the goal
        if method == "budget":
            assert obs[-1] == pytest.approx(env.rule.budget_left[0] / 5)
        obs, _, _, _, info = env.step(copilot([0.5, 0.0], OPEN))
        info["pilot_action"] = info["next_pilot_action"]


def info_keys(env: gym.Env, action: object, steps: int) -> tuple[set, set, set]:
    """Keys of the reset info, of a step's, and of the last step's (an episode that times out)."""
    _, first = env.reset(seed=0)
    infos = [env.step(action)[4] for _ in range(steps)]
    return set(first), set(infos[0]), set(infos[-1])


@pytest.mark.parametrize("method", list(METHODS))
def test_info_keys_equal_the_discrete_envs(method: str) -> None:
    kwargs = {"pilot": "heuristic", "method": method, "max_episode_steps": 15, **METHODS[method]}
    discrete = info_keys(CopilotLunarLander(**kwargs), 4, 15)
    continuous = info_keys(CopilotLunarLanderContinuous(**kwargs), copilot([1, 0], OPEN), 15)
    assert continuous == discrete
    assert {"executed_action", "intervened", "raw_reward", "penalty"} <= continuous[1]
    assert {"outcome", "intervention_rate", "interventions"} <= continuous[2] - continuous[1]


def test_random_pad_is_hidden_from_the_copilot_but_seen_by_the_sensor_pilot() -> None:
    env = CopilotLunarLanderContinuous(pilot="sensor", method="penalty", penalty=0.0, pad="random")
    sides = set()
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        pad_x = env.batch.landers[0].unwrapped.pad_x
        assert obs[8] == 0.0
        offset = pad_x - env.batch.states[0, 0]
        lateral = 0.75 if offset > 0.1 else -0.75 if offset < -0.1 else 0.0
        assert info["pilot_action"][1] == lateral
        sides.add(lateral)
    assert {-0.75, 0.75} <= sides


def test_episodes_end_with_an_outcome_on_the_real_lander() -> None:
    env = CopilotLunarLanderContinuous(pilot="noop", method="penalty", penalty=0.5)
    env.reset(seed=0)
    for _ in range(1000):
        _, _, terminated, truncated, info = env.step(copilot([0, 0], CLOSED))
        if terminated or truncated:
            break
    assert terminated and info["outcome"] in OUTCOMES and info["outcome"] == "crash"
    assert info["interventions"] == 0 and info["intervention_rate"] == 0.0


# -- the gate on the fake lander -------------------------------------------------------
@pytest.mark.parametrize("method", list(METHODS))
def test_a_closed_gate_executes_the_pilot_and_an_open_one_the_copilot(method: str) -> None:
    env, lander = fake_continuous_env(method, **METHODS[method])
    _, info = env.reset(seed=0)
    for t in range(10):
        pilot = info["pilot_action"]
        np.testing.assert_array_equal(pilot, step_command(np.array([[t / 100]]))[0])
        gate = OPEN if t % 3 == 0 else (0.0 if t % 3 == 1 else CLOSED)  # 0 is closed
        command = [0.9, -0.1 * t]
        _, reward, _, _, info = env.step(copilot(command, gate))
        opened = gate > 0 and (method != "budget" or t // 3 < 5)
        expected = np.float32(command) if opened else pilot
        np.testing.assert_array_equal(lander.executed[-1], expected)
        np.testing.assert_array_equal(info["executed_action"], expected)
        np.testing.assert_array_equal(info["copilot_action"], copilot(command, gate))
        assert info["intervened"] is opened
        assert info["charged"] is (opened and method in ("penalty", "adaptive"))
        assert info["raw_reward"] == RAW_REWARD
        assert reward == pytest.approx(RAW_REWARD - info["penalty"] * info["charged"])
        info["pilot_action"] = info["next_pilot_action"]
    assert info["interventions"] == 4
    assert info["intervention_rate"] == pytest.approx(0.4)


def test_budget_charges_only_attempts_after_it_is_spent() -> None:
    # O = open gate, C = closed; budget 3 is spent by steps 1, 3 and 4 (as the discrete test).
    pattern = "OCOOCOCO"
    expected_intervened = [True, False, True, True, False, False, False, False]
    expected_charged = [False, False, False, False, False, True, False, True]
    env, lander = fake_continuous_env("budget", budget=3, exhausted_penalty=0.25)
    obs, info = env.reset(seed=0)
    assert info["budget_left"] == 3
    for step, kind in enumerate(pattern):
        pilot = info["pilot_action"]
        obs, reward, _, _, info = env.step(copilot([1.0, 1.0], OPEN if kind == "O" else CLOSED))
        assert info["intervened"] is expected_intervened[step], step
        assert info["charged"] is expected_charged[step], step
        assert reward == pytest.approx(RAW_REWARD - 0.25 * expected_charged[step])
        executed = [1.0, 1.0] if expected_intervened[step] else pilot
        np.testing.assert_array_equal(lander.executed[-1], executed)
        assert info["budget_left"] == 3 - sum(expected_intervened[: step + 1])
        assert obs[-1] == pytest.approx(info["budget_left"] / 3)
        info["pilot_action"] = info["next_pilot_action"]


@pytest.mark.parametrize("budget", [0, 2, 7])
def test_the_budget_is_never_exceeded(budget: int) -> None:
    env, lander = fake_continuous_env("budget", episode_length=25, budget=budget)
    gates = np.random.default_rng(budget).uniform(-1, 1, size=(4, 25))
    for episode in range(4):
        env.reset(seed=episode)
        for gate in gates[episode]:
            *_, truncated, info = env.step(copilot([0.3, 0.3], gate))
        assert truncated
        expected = min(budget, int((gates[episode] > 0).sum()))
        assert info["interventions"] == expected
        copilots_executed = (np.array(lander.executed[-25:]) == 0.3).all(axis=1)
        assert copilots_executed.sum() == expected  # the pilot's command (lateral -0.875) else
        assert info["intervention_rate"] <= budget / 25
        assert info["budget_left"] >= 0


def test_adaptive_lambda_moves_by_dual_ascent_on_open_gates() -> None:
    env, _ = fake_continuous_env(
        "adaptive", episode_length=40, target_rate=0.25, dual_lr=0.1, initial_penalty=0.3,
        dual="paper",
    )  # fmt: skip
    env.reset(seed=0)
    lam = 0.3
    for opened in [True, True, False, False, False, True]:
        _, reward, _, _, info = env.step(copilot([0, 0], OPEN if opened else CLOSED))
        assert info["penalty"] == pytest.approx(lam)
        assert reward == pytest.approx(RAW_REWARD - lam * opened)
        lam = max(0.0, lam - 0.1 * (0.25 - opened))
        assert env.penalty == pytest.approx(lam)


def test_copilot_commands_are_clipped_and_must_have_three_values() -> None:
    env, lander = fake_continuous_env("penalty", penalty=0.1)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([2.0, -3.0, 5.0]))
    np.testing.assert_array_equal(lander.executed[-1], [1.0, -1.0])
    np.testing.assert_array_equal(info["copilot_action"], [1.0, -1.0, 1.0])
    with pytest.raises(ConfigError, match="3"):
        env.step(np.array([0.5, 0.5]))


def test_batch_keeps_budgets_per_environment_and_leaves_idle_ones_alone() -> None:
    landers = [FakeContinuousLander(10) for _ in range(3)]
    batch = ContinuousCopilotBatch(
        3, stepping_pilot(3), InterventionConfig("budget", budget=2), landers=landers
    )
    batch.reset([0, 1, 2])
    actions = np.array([copilot([0.5, 0.5], CLOSED), copilot([0.5, 0.5], OPEN)] * 2)[:3]
    active = np.array([True, True, False])
    for _ in range(3):
        reward, _, _, infos = batch.step(actions, active)
    np.testing.assert_array_equal(infos["budget_left"], [2, 0, 2])
    np.testing.assert_array_equal(infos["interventions"], [0, 2, 0])
    np.testing.assert_allclose(reward, [RAW_REWARD, RAW_REWARD - 1.0, 0.0])
    assert len(landers[2].executed) == 0
    np.testing.assert_array_equal(landers[1].executed, [[0.5, 0.5], [0.5, 0.5], [-0.25, -0.875]])


# -- seeding -----------------------------------------------------------------------
def trajectory(env: CopilotLunarLanderContinuous, seed: int, steps: int = 60) -> list:
    obs, info = env.reset(seed=seed)
    record = [(obs.copy(), info["pilot_action"].copy())]
    for t in range(steps):
        obs, reward, terminated, truncated, info = env.step(copilot([0.6, -0.2], (t % 4) - 2.5))
        record.append((obs.copy(), reward, info["executed_action"].copy(), info["intervened"]))
        if terminated or truncated:
            break
    return record


def assert_same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for row_a, row_b in zip(a, b, strict=True):
        for x, y in zip(row_a, row_b, strict=True):
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    ("pilot", "pad", "method"),
    [("laggy", "center", "penalty"), ("noisy:mode=burst", "random", "budget")],
)
def test_same_seed_gives_the_same_trajectory(pilot: str, pad: str, method: str) -> None:
    kwargs = {"pilot": pilot, "pad": pad, "method": method, **METHODS[method]}
    env = CopilotLunarLanderContinuous(**kwargs)
    first = trajectory(env, 3)
    assert_same(first, trajectory(CopilotLunarLanderContinuous(**kwargs), 3))
    trajectory(env, 4)
    assert_same(first, trajectory(env, 3))  # the same env after another episode
    other = trajectory(env, 4)
    assert not np.array_equal(first[0][0], other[0][0])


@pytest.mark.parametrize("pilot", ["laggy", "noisy"])
def test_pilot_noise_is_drawn_from_the_stream_of_the_reset_seed(pilot: str) -> None:
    env = CopilotLunarLanderContinuous(pilot=pilot, method="penalty", penalty=0.1)
    for seed in (0, 5):
        _, info = env.reset(seed=seed)
        twin = make_continuous_pilot(pilot)
        twin.reset(0, pilot_rng(seed))
        for _ in range(40):
            np.testing.assert_array_equal(
                twin.act(env.batch.states.copy())[0], info["pilot_action"]
            )
            _, _, terminated, truncated, info = env.step(copilot([0, 0], CLOSED))
            info["pilot_action"] = info["next_pilot_action"]
            if terminated or truncated:
                break


def test_vector_env_matches_single_envs_across_autoresets() -> None:
    kwargs = {"pilot": "noisy", "method": "adaptive", "target_rate": 0.3, "max_episode_steps": 30}
    vector = CopilotVectorEnvContinuous(3, **kwargs)
    singles = [CopilotLunarLanderContinuous(**kwargs) for _ in range(3)]
    vector_obs, _ = vector.reset(seed=10)
    single_obs = [env.reset(seed=10 + i)[0] for i, env in enumerate(singles)]
    np.testing.assert_array_equal(vector_obs, np.array(single_obs))
    actions = np.random.default_rng(0).uniform(-1, 1, size=(75, 3, 3)).astype(np.float32)
    ends = 0
    for t in range(75):
        vector_obs, rewards, terminated, truncated, infos = vector.step(actions[t])
        for i, env in enumerate(singles):
            obs, reward, term, trunc, info = env.step(actions[t, i])
            assert rewards[i] == reward and (terminated[i], truncated[i]) == (term, trunc)
            np.testing.assert_array_equal(infos["executed_action"][i], info["executed_action"])
            if term or trunc:
                ends += 1
                np.testing.assert_array_equal(infos["final_obs"][i], obs)
                obs, _ = env.reset()
            np.testing.assert_array_equal(vector_obs[i], obs, err_msg=f"step {t} env {i}")
    assert ends >= 3
    assert iasa.__version__
