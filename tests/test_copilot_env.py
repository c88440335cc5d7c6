"""The copilot's environment: API checks, seeding, the rules on a fake lander, batching."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from env_checks import run_checkers
from fake_lander import RAW_REWARD, FakeLander, cycling_pilot, pilot_action_in, step_index_policy
from gymnasium.envs.box2d.lunar_lander import SCALE, VIEWPORT_W

import iasa
from iasa.copilot_env import CopilotBatch, CopilotLunarLander, CopilotVectorEnv
from iasa.errors import ConfigError
from iasa.interventions import InterventionConfig
from iasa.lander import OUTCOMES
from iasa.pilot_factory import make_pilot
from iasa.pilots import NoopPilot, PolicyPilot, pilot_rng
from iasa.rollout import pilot_alone, run_episodes

METHODS = {
    "tolerance": {"alpha": 0.5},
    "budget": {"budget": 5},
    "penalty": {"penalty": 0.1},
    "adaptive": {"target_rate": 0.3},
}
HALF_WIDTH = VIEWPORT_W / SCALE / 2


def other_action(action: int) -> int:
    """An action that differs from ``action``."""
    return (action + 1) % 6


# -- API checkers ----------------------------------------------------------------
@pytest.mark.parametrize("pad", ["center", "random"])
@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("pilot", ["laggy", "noisy"])
def test_env_checkers_pass_for_every_method_and_pad(pilot: str, method: str, pad: str) -> None:
    kwargs = {"pilot": pilot, "method": method, "pad": pad, **METHODS[method]}
    run_checkers(CopilotLunarLander(**kwargs))
    made = gym.make("iasa/CopilotLunarLander-v0", **kwargs)
    assert isinstance(made.unwrapped, CopilotLunarLander)
    run_checkers(made)  # with a spec: also seeding determinism and the render modes


def test_registered_envs_build_with_defaults() -> None:
    assert iasa.__version__
    env = gym.make("iasa/CopilotLunarLander-v0", penalty=0.1)  # only the method's parameter
    obs, info = env.reset(seed=0)
    assert obs.shape == (14,)
    assert "pilot_action" in info
    lander = gym.make("iasa/LunarLander-v0", pad="random")
    assert lander.reset(seed=0)[0].shape == (9,)


@pytest.mark.parametrize("method", list(METHODS))
def test_missing_method_parameter_is_refused_by_the_single_and_the_vector_env(
    method: str,
) -> None:
    (parameter,) = METHODS[method]
    builders = {
        "single": lambda: CopilotLunarLander(pilot="noop", method=method),
        "registered": lambda: gym.make("iasa/CopilotLunarLander-v0", method=method),
        "vector": lambda: CopilotVectorEnv(2, pilot="noop", method=method),
    }
    for name, build in builders.items():
        with pytest.raises(iasa.errors.ConfigError) as raised:
            build()
        message = str(raised.value)
        assert parameter in message and "missing" in message, name
        assert repr(method) in message, name


# -- observation -----------------------------------------------------------------
@pytest.mark.parametrize(
    ("pad", "method", "size"),
    [
        ("center", "penalty", 14),
        ("center", "budget", 15),
        ("random", "adaptive", 15),
        ("random", "budget", 16),
    ],
)
def test_observation_is_state_then_one_hot_pilot_action_then_budget(
    pad: str, method: str, size: int
) -> None:
    env = CopilotLunarLander(pilot="noisy", method=method, pad=pad, **METHODS[method])
    state_size = 9 if pad == "random" else 8
    assert env.observation_space.shape == (size,)
    obs, info = env.reset(seed=1)
    for _ in range(10):
        assert obs.shape == (size,)
        assert obs.dtype == np.float32
        assert obs in env.observation_space
        state = env.batch.states[0]
        np.testing.assert_array_equal(obs[:8], state[:8])
        body = env.batch.landers[0].unwrapped.lander  # the state is the real lander's
        assert obs[0] == pytest.approx((body.position.x - HALF_WIDTH) / HALF_WIDTH, abs=1e-5)
        if pad == "random":
            assert obs[8] == 0.0
            assert state[8] == pytest.approx(env.batch.landers[0].unwrapped.pad_x)
        assert pilot_action_in(obs, state_size) == info["pilot_action"]
        if method == "budget":
            assert obs[-1] == pytest.approx(env.rule.budget_left[0] / 5)
        obs, _, _, _, info = env.step(other_action(pilot_action_in(obs, state_size)))
        info["pilot_action"] = info["next_pilot_action"]


def test_random_pad_is_hidden_from_the_copilot_but_seen_by_the_pilot() -> None:
    env = CopilotLunarLander(pilot="sensor", method="penalty", penalty=0.0, pad="random")
    pads = set()
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        pad_x = env.batch.landers[0].unwrapped.pad_x
        pads.add(round(pad_x, 4))
        assert obs[8] == 0.0
        assert env.batch.states[0, 8] == pytest.approx(pad_x)
        # The sensor pilot steers toward the pad it sees (it starts near x = 0).
        x = env.batch.states[0, 0]
        expected = 2 if pad_x - x > 0.1 else 0 if pad_x - x < -0.1 else 1
        assert info["pilot_action"] == expected
        obs, *_ = env.step(1)
        assert obs[8] == 0.0
    assert len(pads) >= 5
    assert {0, 2} <= {2 if p > 0.1 else 0 if p < -0.1 else 1 for p in pads}


def test_a_batch_of_both_pads_steps_each_lander_as_a_batch_of_its_own_pad() -> None:
    pads = ["random", "center", "random"]
    pilots = ["laggy", "laggy", "sensor"]  # a network pilot on each pad, and a scripted one
    configs = [
        InterventionConfig("penalty", penalty=0.5),
        InterventionConfig("budget", budget=3),
        InterventionConfig("tolerance", alpha=0.3),
    ]
    mixed = CopilotBatch(3, pilots, configs, pad=pads, adapt_penalty=False)
    alone = [
        CopilotBatch(1, [p], [c], pad=m, adapt_penalty=False)
        for p, c, m in zip(pilots, configs, pads, strict=True)
    ]
    assert mixed.pad == "mixed" and mixed.observation_space.shape == (15,)
    seeds = [11, 12, 13]
    obs = mixed.reset(seeds)
    singles = [batch.reset([seed]) for batch, seed in zip(alone, seeds, strict=True)]
    rng = np.random.default_rng(0)
    for _ in range(60):
        np.testing.assert_array_equal(obs, np.concatenate(singles))
        actions = rng.integers(0, 6, 3)
        reward, terminated, truncated, info = mixed.step(actions)
        for i, batch in enumerate(alone):
            r, te, tr, inf = batch.step(actions[i : i + 1])
            assert (reward[i], terminated[i], truncated[i]) == (r[0], te[0], tr[0])
            for key in ("pilot_action", "executed_action", "intervened", "charged"):
                assert inf[key][0] == info[key][i], key
        obs = mixed.observations()
        singles = [batch.observations() for batch in alone]
    assert obs[0, 8] == 0.0 and obs[2, 8] == 0.0  # the random pads stay hidden


def test_a_batch_refuses_copilots_whose_inputs_differ_in_length() -> None:
    configs = [InterventionConfig("penalty", penalty=0.5), InterventionConfig("penalty", penalty=1)]
    with pytest.raises(ConfigError, match="inputs of one size"):
        CopilotBatch(2, "noop", configs, pad=["random", "center"])
    with pytest.raises(ConfigError, match="2 pads for 3 environments"):
        CopilotBatch(3, "noop", InterventionConfig("penalty", penalty=1), pad=["random"] * 2)
    with pytest.raises(ConfigError, match="pad"):
        CopilotBatch(2, "noop", InterventionConfig("penalty", penalty=1), pad=["random", "moon"])


# -- seeding ---------------------------------------------------------------------
Step = tuple[np.ndarray, float, bool, bool, dict[str, Any]]


def trajectory(env: CopilotLunarLander, seed: int, steps: int = 80) -> list[Step]:
    """Reset with ``seed``, then step; the copilot copies the pilot except every fifth step."""
    obs, info = env.reset(seed=seed)
    record: list[Step] = [(obs.copy(), 0.0, False, False, info)]
    for t in range(steps):
        pilot = pilot_action_in(obs, env.batch.state_size)
        obs, reward, terminated, truncated, info = env.step(
            other_action(pilot) if t % 5 == 4 else pilot
        )
        record.append((obs.copy(), reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return record


def assert_same(a: list[Step], b: list[Step]) -> None:
    assert len(a) == len(b)
    for (obs_a, *rest_a), (obs_b, *rest_b) in zip(a, b, strict=True):
        np.testing.assert_array_equal(obs_a, obs_b)
        assert rest_a == rest_b  # rewards, flags and whole infos


SEEDED_SETTINGS = [
    ("laggy", {}, "center", "penalty"),
    ("laggy", {}, "random", "budget"),
    ("noisy", {}, "random", "adaptive"),
    ("noisy", {"mode": "burst"}, "center", "tolerance"),
]


def seeded_env(pilot: str, pilot_params: dict, pad: str, method: str) -> CopilotLunarLander:
    return CopilotLunarLander(
        pilot=pilot, pilot_params=pilot_params, pad=pad, method=method, **METHODS[method]
    )


@pytest.mark.parametrize("setting", SEEDED_SETTINGS)
def test_same_seed_gives_the_same_trajectory(setting: tuple) -> None:
    env = seeded_env(*setting)
    first = trajectory(env, seed=3)
    assert len(first) > 20
    assert_same(first, trajectory(seeded_env(*setting), seed=3))  # a fresh env
    trajectory(env, seed=4)
    env.reset()
    env.step(0)
    assert_same(first, trajectory(env, seed=3))  # the same env after other episodes


@pytest.mark.parametrize("setting", SEEDED_SETTINGS)
def test_different_seeds_give_different_trajectories(setting: tuple) -> None:
    env = seeded_env(*setting)
    a, b = trajectory(env, seed=3), trajectory(env, seed=4)
    assert not np.array_equal(a[0][0], b[0][0])  # the start differs
    pilot_a = [info["pilot_action"] for *_, info in a[1:]]
    pilot_b = [info["pilot_action"] for *_, info in b[1:]]
    assert pilot_a != pilot_b


@pytest.mark.parametrize("pilot", ["laggy", "noisy"])
def test_pilot_noise_is_drawn_from_the_stream_of_the_reset_seed(pilot: str) -> None:
    env = CopilotLunarLander(pilot=pilot, method="penalty", penalty=0.1)
    for seed in (0, 5):
        obs, info = env.reset(seed=seed)
        twin = make_pilot(pilot)  # the same pilot, seeded as the docs say
        twin.reset(0, pilot_rng(seed))
        for _ in range(40):
            assert twin.act(env.batch.states.copy())[0] == info["pilot_action"]
            obs, _, terminated, truncated, info = env.step(pilot_action_in(obs))
            info["pilot_action"] = info["next_pilot_action"]
            if terminated or truncated:
                break


def test_pad_follows_the_seed() -> None:
    env = CopilotLunarLander(pilot="laggy", method="penalty", penalty=0.1, pad="random")
    pads = {}
    for seed in range(12):
        env.reset(seed=seed)
        pads[seed] = env.batch.landers[0].unwrapped.pad_x
    again = CopilotLunarLander(pilot="noisy", method="budget", budget=3, pad="random")
    for seed in range(12):
        again.reset(seed=seed)
        assert again.batch.landers[0].unwrapped.pad_x == pads[seed]
    assert len(set(pads.values())) >= 4


# -- infos and outcomes (real lander) ----------------------------------------------
STEP_KEYS = {
    "pilot_action",
    "copilot_action",
    "executed_action",
    "intervened",
    "raw_reward",
    "penalty",
}
END_KEYS = {"outcome", "interventions", "intervention_rate"}


def copy_pilot_episode(env: CopilotLunarLander, seed: int) -> tuple[list[dict], bool, bool]:
    obs, _ = env.reset(seed=seed)
    infos = []
    while True:
        obs, _, terminated, truncated, info = env.step(pilot_action_in(obs, env.batch.state_size))
        infos.append(info)
        if terminated or truncated:
            return infos, terminated, truncated


@pytest.mark.parametrize(
    ("pilot", "expected"),
    [("heuristic", "success"), ("noop", "crash"), ("laggy", None)],
)
def test_only_the_episode_end_carries_outcome_and_intervention_counts(
    pilot: str, expected: str | None
) -> None:
    env = CopilotLunarLander(pilot=pilot, method="budget", budget=3)
    outcomes = []
    for seed in range(3):
        infos, _, _ = copy_pilot_episode(env, seed)
        for info in infos[:-1]:
            assert STEP_KEYS | {"budget_left"} <= set(info)
            assert not END_KEYS & set(info)
            assert isinstance(info["intervened"], bool)
        last = infos[-1]
        assert set(last) >= END_KEYS
        assert last["outcome"] in OUTCOMES
        assert last["interventions"] == 0
        outcomes.append(last["outcome"])
    if expected is not None:
        assert outcomes.count(expected) >= 2, outcomes


def test_hovering_until_the_step_limit_is_a_truncated_timeout() -> None:
    env = CopilotLunarLander(pilot="noop", method="penalty", penalty=0.5, max_episode_steps=40)
    obs, _ = env.reset(seed=0)
    for t in range(40):
        action = 4 if obs[3] < 0 else 1  # main engine whenever falling
        obs, _, terminated, truncated, info = env.step(action)
        if t < 39:
            assert not (terminated or truncated)
    assert truncated and not terminated
    assert info["outcome"] == "timeout"
    assert 0 < info["interventions"] <= 40
    assert info["intervention_rate"] == pytest.approx(info["interventions"] / 40)


# -- the rules on the fake lander --------------------------------------------------
@pytest.mark.parametrize("method", list(METHODS))
def test_copilot_that_copies_the_pilot_never_intervenes(fake_copilot_env, method: str) -> None:
    env, lander = fake_copilot_env(method, **METHODS[method])
    obs, info = env.reset(seed=0)
    pilot_actions = []
    for _ in range(10):
        pilot = pilot_action_in(obs)
        pilot_actions.append(pilot)
        obs, reward, _, truncated, info = env.step(pilot)
        assert info["pilot_action"] == pilot
        assert info["executed_action"] == pilot
        assert info["intervened"] is False
        assert reward == RAW_REWARD
        assert info["raw_reward"] == RAW_REWARD
    assert truncated
    assert lander.executed == pilot_actions
    assert len(set(pilot_actions)) == 6  # the pilot really changes its mind
    assert info["interventions"] == 0
    assert info["intervention_rate"] == 0.0
    assert info["outcome"] == "timeout"


def test_differing_copilot_under_penalty_intervenes_every_step(fake_copilot_env) -> None:
    env, lander = fake_copilot_env("penalty", penalty=0.3)
    obs, _ = env.reset(seed=0)
    copilot_actions = []
    for _ in range(10):
        action = other_action(pilot_action_in(obs))
        copilot_actions.append(action)
        obs, reward, _, _, info = env.step(action)
        assert info["intervened"] is True
        assert info["executed_action"] == action
        assert info["copilot_action"] == action
        assert info["penalty"] == 0.3
        assert reward == pytest.approx(info["raw_reward"] - 0.3)
        assert reward == pytest.approx(RAW_REWARD - 0.3)
    assert lander.executed == copilot_actions
    assert info["interventions"] == 10
    assert info["intervention_rate"] == 1.0


def test_tolerance_executes_the_copilot_without_cost(fake_copilot_env) -> None:
    env, lander = fake_copilot_env("tolerance", alpha=0.5)
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        action = other_action(pilot_action_in(obs))
        obs, reward, _, _, info = env.step(action)
        assert info["intervened"] is True
        assert lander.executed[-1] == action
        assert reward == RAW_REWARD
    assert info["interventions"] == 10


@pytest.mark.parametrize("budget", [0, 1, 3, 10, 12])
def test_budget_allows_exactly_b_interventions_then_charges_each_attempt(
    fake_copilot_env, budget: int
) -> None:
    env, lander = fake_copilot_env("budget", budget=budget, exhausted_penalty=0.7)
    for _episode in range(2):  # the budget refills at each (unseeded) reset
        obs, info = env.reset()
        assert info["budget_left"] == budget
        assert obs[-1] == (1.0 if budget else 0.0)
        executed_before = len(lander.executed)
        for k in range(1, 11):
            pilot = pilot_action_in(obs)
            copilot = other_action(pilot)
            obs, reward, _, _, info = env.step(copilot)
            assert info["penalty"] == 0.7
            if k <= budget:
                assert info["intervened"] is True
                assert lander.executed[-1] == copilot
                # Spending the last unit (k == budget) costs nothing extra.
                assert reward == RAW_REWARD
                assert info["budget_left"] == budget - k
                assert obs[-1] == pytest.approx((budget - k) / budget)
            else:
                assert info["intervened"] is False
                assert info["executed_action"] == pilot
                assert lander.executed[-1] == pilot
                assert reward == pytest.approx(RAW_REWARD - 0.7)
                assert info["budget_left"] == 0
                assert obs[-1] == 0.0
        assert len(lander.executed) - executed_before == 10
        assert info["interventions"] == min(budget, 10)
        assert info["intervention_rate"] == pytest.approx(min(budget, 10) / 10)


def test_budget_charges_only_attempts_after_it_is_spent(fake_copilot_env) -> None:
    # D = differ, C = copy; budget 3 is spent by steps 1, 3 and 4.
    pattern = "DCDDCDCD"
    expected_intervened = [True, False, True, True, False, False, False, False]
    expected_charged = [False, False, False, False, False, True, False, True]
    env, lander = fake_copilot_env("budget", budget=3, exhausted_penalty=0.25)
    obs, _ = env.reset(seed=0)
    for step, kind in enumerate(pattern):
        pilot = pilot_action_in(obs)
        obs, reward, _, _, info = env.step(other_action(pilot) if kind == "D" else pilot)
        assert info["intervened"] is expected_intervened[step], step
        assert info["charged"] is expected_charged[step], step
        assert reward == pytest.approx(RAW_REWARD - 0.25 * expected_charged[step])
        assert lander.executed[-1] == (info["copilot_action"] if info["intervened"] else pilot)
    assert info["budget_left"] == 0


def expected_lambdas(initial: float, lr: float, target: float, intervened: list[bool]) -> list:
    lambdas = [initial]
    for flag in intervened:
        lambdas.append(max(0.0, lambdas[-1] - lr * (target - float(flag))))
    return lambdas


def test_adaptive_lambda_follows_dual_ascent_step_by_step(fake_copilot_env) -> None:
    # Two interventions raise lambda, a long run without lowers it to the floor
    # at 0 (and it stays there), then interventions raise it again.
    pattern = [True, True] + [False] * 22 + [True, False, True, True]
    env, _ = fake_copilot_env(
        "adaptive",
        episode_length=40,
        target_rate=0.25,
        dual_lr=0.1,
        initial_penalty=0.3,
        dual="paper",
    )
    lambdas = expected_lambdas(0.3, 0.1, 0.25, pattern)
    assert min(lambdas) == 0.0 and lambdas.count(0.0) > 2  # the floor is exercised
    obs, _ = env.reset(seed=0)
    assert env.penalty == pytest.approx(0.3)
    for step, differ in enumerate(pattern):
        pilot = pilot_action_in(obs)
        obs, reward, _, _, info = env.step(other_action(pilot) if differ else pilot)
        assert info["intervened"] is differ
        assert info["penalty"] == pytest.approx(lambdas[step], abs=1e-12)
        assert reward == pytest.approx(RAW_REWARD - lambdas[step] * differ)
        assert env.penalty == pytest.approx(lambdas[step + 1], abs=1e-12)
        assert env.penalty >= 0.0


def test_adaptive_lambda_persists_across_unseeded_resets(fake_copilot_env) -> None:
    env, _ = fake_copilot_env(
        "adaptive",
        episode_length=5,
        target_rate=0.0,
        dual_lr=0.1,
        initial_penalty=1.0,
        dual="paper",
    )
    obs, _ = env.reset(seed=0)
    lam = 1.0
    for _episode in range(3):
        for _ in range(5):  # always intervene: lambda grows by 0.1 per step
            obs, _, _, truncated, info = env.step(other_action(pilot_action_in(obs)))
            assert info["penalty"] == pytest.approx(lam)
            lam += 0.1
        assert truncated
        obs, _ = env.reset()
        assert env.penalty == pytest.approx(lam)  # carried into the next episode
    # A seeded reset restarts from the value last set (the copilot's saved lambda).
    env.reset(seed=1)
    assert env.penalty == pytest.approx(1.0)
    env.penalty = 2.5
    env.step(other_action(pilot_action_in(env.batch.observations()[0])))
    assert env.penalty == pytest.approx(2.6)
    env.reset(seed=2)
    assert env.penalty == pytest.approx(2.5)


def test_adaptive_lambda_is_frozen_when_the_batch_does_not_adapt(fake_copilot_env) -> None:
    env, _ = fake_copilot_env("adaptive", adapt_penalty=False, target_rate=0.0, dual_lr=0.1)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, reward, _, _, info = env.step(other_action(pilot_action_in(obs)))
        assert info["penalty"] == 1.0
        assert reward == pytest.approx(RAW_REWARD - 1.0)
    assert env.penalty == 1.0


def test_batch_keeps_budgets_per_environment() -> None:
    landers = [FakeLander(10), FakeLander(10)]
    batch = CopilotBatch(
        2, cycling_pilot(2), InterventionConfig("budget", budget=2), landers=landers
    )
    obs = batch.reset([0, 1])
    for _ in range(4):
        pilot = np.array([pilot_action_in(o) for o in obs])
        copilot = np.array([pilot[0], other_action(pilot[1])])  # env 0 copies, env 1 differs
        reward, _, _, infos = batch.step(copilot)
        obs = batch.observations()
    np.testing.assert_array_equal(infos["budget_left"], [2, 0])
    np.testing.assert_array_equal(infos["interventions"], [0, 2])
    np.testing.assert_allclose(reward, [RAW_REWARD, RAW_REWARD - 1.0])
    np.testing.assert_allclose(obs[:, -1], [1.0, 0.0])
    assert landers[0].executed == [0, 1, 2, 3]  # the copied cycling pilot
    assert landers[1].executed == [1, 2, 2, 3]  # two interventions, then the pilot


def test_inactive_environments_are_not_stepped() -> None:
    landers = [FakeLander(10), FakeLander(10)]
    batch = CopilotBatch(
        2, cycling_pilot(2), InterventionConfig("tolerance", alpha=0.0), landers=landers
    )
    batch.reset([0, 1])
    before = batch.states[1].copy()
    reward, terminated, truncated, _ = batch.step(np.array([0, 0]), active=np.array([True, False]))
    assert landers[0].executed == [0] and landers[1].executed == []
    np.testing.assert_array_equal(batch.states[1], before)
    assert reward[1] == 0.0 and not terminated[1] and not truncated[1]


class AskedPilot(PolicyPilot):
    """The cycling pilot, noting which environments it is asked to act for."""

    def __init__(self, num_envs: int) -> None:
        super().__init__(step_index_policy, num_envs, name="asked")
        self.asked: list[list[int]] = []

    def act(self, observations: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        self.asked.append(list(range(self.num_envs)) if indices is None else list(indices))
        return super().act(observations, indices)


def test_an_idle_environments_pilot_does_not_act_until_its_next_episode() -> None:
    pilot = AskedPilot(3)
    batch = CopilotBatch(
        3,
        pilot,
        InterventionConfig("penalty", penalty=0.5),
        landers=[FakeLander(10) for _ in range(3)],
    )
    batch.reset([0, 1, 2])
    before = batch.pilot_actions.copy()
    pilot.asked.clear()
    batch.step(np.array([0, 0, 0]), active=np.array([True, False, True]))
    assert pilot.asked == [[0, 2]]
    assert batch.pilot_actions[1] == before[1]  # the idle one keeps its last action
    batch.step(np.array([0, 0, 0]))
    assert pilot.asked[-1] == [0, 1, 2]


def test_idle_environments_spend_no_budget_and_are_neither_charged_nor_counted() -> None:
    # budget 1 and budget 0 (every attempt charged), each once active and once idle
    budgets = [1, 1, 0, 0]
    active = np.array([True, False, True, False])
    landers = [FakeLander(10) for _ in budgets]
    configs = [InterventionConfig("budget", budget=b) for b in budgets]
    batch = CopilotBatch(4, cycling_pilot(4), configs, landers=landers)
    obs = batch.reset([0, 1, 2, 3])
    for _ in range(3):
        differing = np.array([other_action(pilot_action_in(o)) for o in obs])
        reward, _, _, infos = batch.step(differing, active)
        obs = batch.observations()
    np.testing.assert_array_equal(infos["budget_left"], [0, 1, 0, 0])
    np.testing.assert_array_equal(infos["intervened"], [False] * 4)  # budgets spent
    np.testing.assert_array_equal(infos["charged"], active)
    np.testing.assert_allclose(reward, [RAW_REWARD - 1.0, 0.0, RAW_REWARD - 1.0, 0.0])
    np.testing.assert_array_equal(infos["interventions"], [1, 0, 0, 0])
    np.testing.assert_array_equal(batch.episode_steps, [3, 0, 3, 0])
    np.testing.assert_allclose(infos["intervention_rate"], [1 / 3, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(obs[:, -1], [0.0, 1.0, 0.0, 0.0])  # budget fraction seen
    assert landers[1].executed == [] and landers[3].executed == []


def test_idle_environments_are_not_charged_the_penalty() -> None:
    batch = CopilotBatch(
        2,
        cycling_pilot(2),
        InterventionConfig("penalty", penalty=0.5),
        landers=[FakeLander(10), FakeLander(10)],
    )
    obs = batch.reset([0, 1])
    differing = np.array([other_action(pilot_action_in(o)) for o in obs])
    reward, _, _, infos = batch.step(differing, np.array([True, False]))
    np.testing.assert_allclose(reward, [RAW_REWARD - 0.5, 0.0])
    np.testing.assert_array_equal(infos["intervened"], [True, False])
    np.testing.assert_array_equal(infos["charged"], [True, False])
    np.testing.assert_array_equal(infos["interventions"], [1, 0])


def test_the_lambda_of_idle_environments_takes_no_dual_step() -> None:
    config = InterventionConfig("adaptive", target_rate=0.5, dual_lr=0.1, dual="paper")
    batch = CopilotBatch(2, cycling_pilot(2), config, landers=[FakeLander(10), FakeLander(10)])
    obs = batch.reset([0, 1])
    for _ in range(3):
        differing = np.array([other_action(pilot_action_in(o)) for o in obs])
        _, _, _, infos = batch.step(differing, np.array([True, False]))
        obs = batch.observations()
    # env 0: lambda - 0.1 * (0.5 - 1) per step; env 1 idle: untouched
    np.testing.assert_allclose(batch.rule.penalty, [1.15, 1.0])
    np.testing.assert_allclose(infos["penalty"], [1.1, 1.0])


def test_idle_steps_do_not_count_in_the_episode_level_dual_step() -> None:
    # window rule: after the episode, lambda += dual_lr * (interventions - target * steps)
    config = InterventionConfig("adaptive", target_rate=0.5, dual_lr=0.1, dual="window")
    batch = CopilotBatch(1, cycling_pilot(1), config, landers=[FakeLander(4)])
    batch.reset([0])
    for active in (True, False, False, True, True, True):  # 4 steps taken, 2 idle
        _, terminated, truncated, _ = batch.step(batch.pilot_actions.copy(), np.array([active]))
    assert truncated[0] and not terminated[0]
    assert batch.episode_steps[0] == 4
    assert batch.rule.penalty[0] == pytest.approx(1.0 + 0.1 * (0 - 0.5 * 4))


@pytest.mark.parametrize(
    "config",
    [
        InterventionConfig("budget", budget=3),
        InterventionConfig("adaptive", target_rate=0.3, dual_lr=0.05, dual="paper"),
        InterventionConfig("adaptive", target_rate=0.3),
    ],
    ids=["budget", "adaptive-paper", "adaptive-pid"],
)
def test_an_all_active_mask_steps_exactly_as_no_mask(config: InterventionConfig) -> None:
    batches = [CopilotBatch(3, "noisy", config, max_episode_steps=25) for _ in range(2)]
    for batch in batches:
        batch.reset([5, 6, 7])
    actions = np.random.default_rng(1).integers(0, 6, size=(70, 3))
    for t, step_actions in enumerate(actions):
        masked = batches[0].step(step_actions, np.ones(3, dtype=bool))
        unmasked = batches[1].step(step_actions)
        np.testing.assert_array_equal(masked[0], unmasked[0])
        for key, value in unmasked[3].items():
            np.testing.assert_array_equal(masked[3][key], value, err_msg=f"step {t} {key}")
        for batch in batches:
            finished = np.flatnonzero(masked[1] | masked[2])
            for index in finished:
                batch.reset_one(int(index), seed=100 + t)
            batch.observe_pilot(finished)
    np.testing.assert_array_equal(batches[0].rule.penalty, batches[1].rule.penalty)
    np.testing.assert_array_equal(batches[0].rule.budget_left, batches[1].rule.budget_left)
    np.testing.assert_array_equal(batches[0].episode_steps, batches[1].episode_steps)


def test_episodes_run_without_stepping_idle_environments() -> None:
    landers = [FakeLander(3), FakeLander(20)]  # env 0 finishes its only episode first
    batch = CopilotBatch(
        2, cycling_pilot(2), InterventionConfig("tolerance", alpha=0.0), landers=landers
    )
    table = run_episodes(batch, pilot_alone, episodes=2).episodes
    assert table["steps"].tolist() == [3, 20]
    assert len(landers[0].executed) == 3 and len(landers[1].executed) == 20


@pytest.mark.parametrize(
    ("episodes", "groups", "named"), [(0, 1, "episodes: 0"), (1, 3, "groups: 3")]
)
def test_bad_episode_counts_and_groups_are_config_errors(
    episodes: int, groups: int, named: str
) -> None:
    batch = CopilotBatch(
        2,
        cycling_pilot(2),
        InterventionConfig("tolerance", alpha=0.0),
        landers=[FakeLander(), FakeLander()],
    )
    with pytest.raises(iasa.errors.ConfigError, match=named):
        run_episodes(batch, pilot_alone, episodes, groups=groups)


def test_batch_rejects_a_pilot_built_for_another_batch_size() -> None:
    with pytest.raises(iasa.errors.ConfigError, match="pilot"):
        CopilotBatch(
            3,
            NoopPilot(2),
            InterventionConfig("penalty", penalty=0.1),
            landers=[FakeLander() for _ in range(3)],
        )


# -- the vector env ----------------------------------------------------------------
@pytest.mark.parametrize(
    ("pilot", "pad", "method"),
    [("laggy", "center", "budget"), ("noisy", "random", "adaptive")],
)
def test_vector_env_matches_single_envs_across_autoresets(
    pilot: str, pad: str, method: str
) -> None:
    num_envs, seed, steps = 4, 20, 130
    kwargs = {
        "pilot": pilot,
        "pad": pad,
        "method": method,
        "max_episode_steps": 60,
        # a budget that lasts, so the copilots' own actions (not the pilot's) are executed
        **({"budget": 1000} if method == "budget" else METHODS[method]),
    }
    vector = CopilotVectorEnv(num_envs, **kwargs)
    singles = [CopilotLunarLander(**kwargs) for _ in range(num_envs)]
    vector_obs, _ = vector.reset(seed=seed)
    single_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    np.testing.assert_array_equal(vector_obs, np.array(single_obs))
    random_actions = np.random.default_rng(0).integers(0, 6, size=steps)
    ends: list[tuple[int, int]] = []
    for t in range(steps):
        # Copilots that end their episodes at different times: one falls and
        # crashes, one hovers into the time limit, one acts at random, one drifts.
        hover = 4 if vector_obs[1, 3] < 0 else 1
        actions = np.array([1, hover, random_actions[t], 0])
        vector_obs, rewards, terminated, truncated, infos = vector.step(actions)
        for i, env in enumerate(singles):
            obs, reward, term, trunc, info = env.step(int(actions[i]))
            assert rewards[i] == reward
            assert (terminated[i], truncated[i]) == (term, trunc)
            for key in ("pilot_action", "executed_action", "intervened", "penalty", "raw_reward"):
                assert infos[key][i] == info[key], (t, i, key)
            if term or trunc:
                ends.append((t, i))
                np.testing.assert_array_equal(infos["final_obs"][i], obs)
                assert infos["outcome"][i] == info["outcome"]
                obs, _ = env.reset()
            np.testing.assert_array_equal(vector_obs[i], obs, err_msg=f"step {t} env {i}")
    assert len(ends) >= 2 * num_envs
    assert len({t for t, _ in ends}) > 2  # some episodes end while others go on


def test_vector_env_spaces_are_batched() -> None:
    vector = CopilotVectorEnv(3, pilot="noisy", method="budget", budget=4)
    assert vector.single_observation_space.shape == (15,)
    assert vector.observation_space.shape == (3, 15)
    obs, _ = vector.reset(seed=0)
    assert obs in vector.observation_space
    obs, *_ = vector.step(vector.action_space.sample())
    assert obs in vector.observation_space
