"""Run whole episodes of a copilot with its pilot, many environments side by side.

A *copilot policy* is a batched callable ``(observations, pilot_actions) ->
actions`` (discrete: ``[N]`` action indices; continuous: ``[N, 3]`` main, lateral,
gate). Episode ``k`` of a run with seed ``s`` is always reset with seed
``s + k``, whatever the number of environments stepped together, so results
do not depend on the batch size.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from iasa.continuous_interventions import GATE, tolerance_gate
from iasa.copilot_env import CopilotBatch
from iasa.errors import ConfigError
from iasa.interventions import tolerance_action
from iasa.schema import EPISODE_COLUMNS, OUTCOMES, PENALISED_RETURN, RETURN, STEP_COLUMNS

CopilotPolicy = Callable[[np.ndarray, np.ndarray], np.ndarray]


def pilot_alone(observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
    """The copilot that always agrees: the pilot flies alone."""
    return pilot_actions


def gate_closed(observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
    """The continuous copilot that always agrees: the pilot's command, gate closed (-1)."""
    closed = -np.ones((len(pilot_actions), 1), dtype=np.float32)
    return np.concatenate([np.asarray(pilot_actions, dtype=np.float32), closed], axis=1)


def scripted_continuous_copilot(
    policy: Callable[[np.ndarray], np.ndarray],
    state_size: int,
    alpha: float | None = None,
    seed: int = 0,
) -> CopilotPolicy:
    """A continuous copilot proposing a scripted policy's ``[main, lateral]`` command with
    its gate open (the pad x it sees is zeroed).

    With ``alpha`` (tolerance method) the gate is set by the continuous tolerance rule
    (:func:`~iasa.continuous_interventions.tolerance_gate`) on a critic that values a
    command by its closeness to the policy's; its sampled commands come from ``seed``.
    """
    rng = np.random.default_rng(seed)

    def closeness(observations: np.ndarray, commands: np.ndarray) -> np.ndarray:
        target = np.asarray(policy(observations[:, :state_size]), dtype=np.float64)
        return -np.linalg.norm(commands - target, axis=1)

    def act(observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        proposed = np.asarray(policy(observations[:, :state_size]), dtype=np.float32)
        if alpha is not None:
            return tolerance_gate(closeness, observations, pilot_actions, proposed, alpha, rng)
        return np.concatenate([proposed, np.ones((len(proposed), 1), np.float32)], axis=1)

    return act


def scripted_copilot(
    policy: Callable[[np.ndarray], np.ndarray], state_size: int, alpha: float | None = None
) -> CopilotPolicy:
    """A copilot proposing a scripted policy's action (the pad x it sees is zeroed).

    With ``alpha`` (tolerance method) it goes through the same cascade as a
    learned copilot, on Q-values that are 1 for the policy's action and 0 elsewhere.
    """

    def act(observations: np.ndarray, pilot_actions: np.ndarray) -> np.ndarray:
        proposed = np.asarray(policy(observations[:, :state_size]), dtype=np.int64)
        if alpha is None:
            return proposed
        q = np.zeros((len(proposed), 6))
        q[np.arange(len(proposed)), proposed] = 1.0
        return tolerance_action(q, pilot_actions, alpha)

    return act


def episode_metrics(
    batch: CopilotBatch,
    info: dict[str, np.ndarray],
    index: int,
    penalised_returns: np.ndarray,
    returns: np.ndarray,
) -> dict[str, float | int | str]:
    """The :data:`~iasa.schema.EPISODE_METRICS` of environment ``index``'s episode that just
    ended, from the sums of the rewards it was given (after intervention penalties) and of
    the task's rewards (``info["raw_reward"]``)."""
    return {
        RETURN: float(returns[index]),
        PENALISED_RETURN: float(penalised_returns[index]),
        "steps": int(batch.episode_steps[index]),
        "interventions": int(info["interventions"][index]),
        "intervention_rate": float(info["intervention_rate"][index]),
        "outcome": str(info["outcome"][index]),
    }


@dataclass
class RolloutResult:
    """Per-episode rows, and per-step rows when asked for."""

    episodes: pd.DataFrame
    steps: pd.DataFrame | None = field(default=None)


def run_episodes(
    batch: CopilotBatch,
    copilot: CopilotPolicy,
    episodes: int,
    seed: int | np.ndarray = 0,
    record_steps: bool = False,
    groups: int = 1,
) -> RolloutResult:
    """Run ``episodes`` episodes per group on ``batch`` (its envs side by side) and tabulate them.

    With ``groups = G`` the batch's envs are split into ``G`` consecutive
    blocks (for example one per copilot of a population); each block runs its
    own ``episodes`` episodes, numbered alike, and rows carry a ``member``
    column with the block's index. Episode ``k`` of a block is seeded ``seed + k``;
    ``seed`` may also give each block its own first seed (``[G]``).
    """
    if episodes < 1:
        raise ConfigError(f"episodes: {episodes!r} must be >= 1")
    n = batch.num_envs
    if groups < 1 or n % groups:
        raise ConfigError(f"groups: {groups!r} must divide the number of environments {n}")
    per_group = n // groups
    first_seeds = np.broadcast_to(np.asarray(seed, dtype=np.int64), (groups,))
    member = np.arange(n) // per_group
    running = np.full(n, -1, dtype=np.int64)  # episode index per env, -1 idle
    next_episode = np.zeros(groups, dtype=np.int64)

    def start(index: int) -> bool:
        group = member[index]
        if next_episode[group] >= episodes:
            running[index] = -1
            return False
        batch.reset_one(index, int(first_seeds[group] + next_episode[group]))
        running[index] = next_episode[group]
        next_episode[group] += 1
        return True

    for index in range(n):
        start(index)
    batch.observe_pilot()
    returns = np.zeros(n)  # the task's
    penalised_returns = np.zeros(n)
    rows: list[dict] = []
    step_rows: list[dict[str, np.ndarray]] = []
    while (running >= 0).any():
        active = running >= 0
        obs = batch.observations()
        proposed = copilot(obs, batch.pilot_actions)
        if np.ndim(proposed) > 1:  # continuous [N, 3]: an idle environment's gate stays closed
            actions = np.array(proposed, dtype=np.float32)
            if actions.shape[1] > GATE:  # (a pilot flying alone has no gate)
                actions[~active, GATE] = -1.0
        else:
            actions = np.where(active, proposed, batch.pilot_actions)
        reward, terminated, truncated, info = batch.step(actions, active)
        returns += info["raw_reward"]
        penalised_returns += reward
        if record_steps:
            step_rows.append(
                {
                    "member": member[active],
                    "episode": running[active].copy(),
                    "step": batch.episode_steps[active] - 1,
                    **{k: np.asarray(info[k])[active] for k in STEP_COLUMNS[2:]},
                }
            )
        done = np.flatnonzero(active & (terminated | truncated))
        for index in done:
            episode = int(running[index])
            rows.append(
                {
                    "member": int(member[index]),
                    "episode": episode,
                    "episode_seed": int(first_seeds[member[index]]) + episode,
                    **episode_metrics(batch, info, index, penalised_returns, returns),
                }
            )
            returns[index] = penalised_returns[index] = 0.0
        restarted = [int(i) for i in done if start(int(i))]
        if restarted:
            batch.observe_pilot(np.array(restarted))
    columns = ["member", *EPISODE_COLUMNS]
    table = pd.DataFrame(rows, columns=columns).sort_values(["member", "episode"])
    steps = None
    if record_steps:
        keys = ["member", *STEP_COLUMNS]
        stacked = {k: np.concatenate([r[k] for r in step_rows]) for k in keys}
        # continuous actions are vectors: one array per row
        steps = pd.DataFrame({k: list(v) if v.ndim > 1 else v for k, v in stacked.items()})
        steps = steps.sort_values(["member", "episode", "step"], kind="stable")
        steps = steps.reset_index(drop=True)
    return RolloutResult(table.reset_index(drop=True), steps)


def outcome_shares(outcomes: pd.Series) -> dict[str, pd.Series]:
    """One boolean column per :data:`~iasa.schema.OUTCOMES`: whether each episode ended so."""
    return {outcome: outcomes == outcome for outcome in OUTCOMES}


def summarize(episodes: pd.DataFrame) -> dict[str, float]:
    """Means of an episode table: return, penalised return, intervention rate, each
    outcome's rate (success, off_pad, crash, timeout) and steps; and its ``episodes``."""
    rates = {k: float(v.mean()) for k, v in outcome_shares(episodes["outcome"]).items()}
    return {
        "episodes": float(len(episodes)),
        RETURN: float(episodes[RETURN].mean()),
        PENALISED_RETURN: float(episodes[PENALISED_RETURN].mean()),
        "intervention_rate": float(episodes["intervention_rate"].mean()),
        **rates,
        "steps": float(episodes["steps"].mean()),
    }
