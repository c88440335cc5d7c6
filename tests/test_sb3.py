"""Stable-Baselines3 learns on the registered copilot env (its lander swapped for a fake)."""

from __future__ import annotations

import gymnasium as gym
import pytest
from fake_lander import PaysForOneAction
from stable_baselines3 import DQN

import iasa.copilot_env as copilot_env  # importing iasa registers its envs

EPISODE_LENGTH = 20
PENALTY = 0.1
BEST_RETURN = EPISODE_LENGTH * (1.0 - PENALTY)  # take over with the paying action every step
REWARDED = (0, 4)  # two settings: a preference that follows the reward, not the initialisation


def copilot_env_paying_for(rewarded: int, monkeypatch: pytest.MonkeyPatch) -> gym.Env:
    """``iasa/CopilotLunarLander-v0`` with the noop pilot, on a fake lander paying ``rewarded``."""
    monkeypatch.setattr(
        copilot_env, "make_lander", lambda *_, **__: PaysForOneAction(rewarded, EPISODE_LENGTH)
    )
    return gym.make("iasa/CopilotLunarLander-v0", pilot="noop", method="penalty", penalty=PENALTY)


def greedy_episode(model: DQN, env: gym.Env) -> tuple[float, list[int]]:
    """Return and executed actions of one deterministic episode."""
    obs, _ = env.reset(seed=0)
    total, executed, done = 0.0, [], False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(int(action))
        total += reward
        executed.append(info["executed_action"])
        done = terminated or truncated
    return total, executed


def test_sb3_dqn_learns_to_take_over_with_the_action_that_pays(
    monkeypatch: pytest.MonkeyPatch, one_thread: None
) -> None:
    untrained, trained = {}, {}
    for rewarded in REWARDED:
        env = copilot_env_paying_for(rewarded, monkeypatch)
        model = DQN(
            "MlpPolicy",
            env,
            learning_starts=100,
            buffer_size=2000,
            target_update_interval=200,
            exploration_fraction=0.2,
            policy_kwargs={"net_arch": [32]},
            seed=0,
        )
        untrained[rewarded] = greedy_episode(model, env)
        model.learn(total_timesteps=2000)
        trained[rewarded] = greedy_episode(model, env)

    for rewarded in REWARDED:
        total, executed = trained[rewarded]
        assert executed == [rewarded] * EPISODE_LENGTH
        assert total == pytest.approx(BEST_RETURN)
    # same seed, same start: the untrained agent cannot prefer both actions
    assert sum(total for total, _ in untrained.values()) < len(REWARDED) * BEST_RETURN - 1.0
