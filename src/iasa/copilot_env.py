"""The copilot's environment: the lander, a simulated pilot and an intervention rule.

The copilot observes the state (pad x zeroed when the pad is random), the
one-hot pilot action, and for the budget method the remaining budget fraction.
Its action is what it proposes; the step executes what the rule decides.

:class:`CopilotBatch` holds ``num_envs`` landers stepped side by side with one
batched pilot and one :class:`~iasa.interventions.InterventionRule`;
:class:`CopilotLunarLander` (registered as ``iasa/CopilotLunarLander-v0``) is
that batch with one environment, and :class:`CopilotVectorEnv` the Gymnasium
vector env (same-step autoreset) used for training many copilots at once.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from iasa.actions import NUM_ACTIONS, one_hot
from iasa.errors import ConfigError, check_choice
from iasa.interventions import (
    PARAMETERS,
    Decision,
    InterventionConfig,
    InterventionRule,
    penalised_reward,
)
from iasa.lander import MAX_EPISODE_STEPS, PAD_MODES, make_lander, observation_size
from iasa.pilot_factory import make_pilot, make_pilots
from iasa.pilots import Pilot, pilot_rng

_INTERVENTION_KEYS = (*PARAMETERS, "dual", "penalty_range")  # the env's method keywords


MIXED_PADS = "mixed"  # CopilotBatch.pad of a batch with landers of both pads

#: Bounds of the one-hot pilot action in the copilot's observation.
ONE_HOT_SPACE = spaces.Box(0.0, 1.0, shape=(NUM_ACTIONS,), dtype=np.float32)


def copilot_observation_size(pad: str, method: str, conditioned: bool = False) -> int:
    """Length of the copilot's observation."""
    extra = (1 if method == "budget" else 0) + (1 if conditioned else 0)
    return observation_size(pad) + NUM_ACTIONS + extra


def copilot_observation_space(
    method: str,
    base: spaces.Box,
    penalty_range: tuple[float, float] | None = None,
    pilot_space: spaces.Box = ONE_HOT_SPACE,
) -> spaces.Box:
    """Bounds: the state's, then the pilot's action's (``pilot_space``: [0, 1] for the
    one-hot action), [0, 1] for the budget fraction, and ``log10`` of the penalty range
    for a conditioned copilot."""
    budget = 1 if method == "budget" else 0
    low = [base.low, pilot_space.low, np.zeros(budget, dtype=np.float32)]
    high = [base.high, pilot_space.high, np.ones(budget, dtype=np.float32)]
    if penalty_range is not None:
        low.append(np.log10([penalty_range[0]]).astype(np.float32))
        high.append(np.log10([penalty_range[1]]).astype(np.float32))
    return spaces.Box(np.concatenate(low), np.concatenate(high), dtype=np.float32)


def extra_input(rule: InterventionRule) -> np.ndarray:
    """Each copilot's input after the pilot's action: the budget left as a fraction for a
    budget copilot, ``log10 lambda`` for a conditioned one (the others' entries are not
    observed)."""
    extra = rule.budget_fraction()
    conditioned = rule.is_conditioned
    extra[conditioned] = penalty_feature(rule.penalty[conditioned])
    return extra


def penalty_feature(penalty: np.ndarray) -> np.ndarray:
    """What a conditioned copilot observes of lambda: ``log10 lambda`` (float32)."""
    return np.log10(np.asarray(penalty, dtype=np.float64)).astype(np.float32)


class CopilotBatch:
    """``num_envs`` assisted landers stepped together (no autoreset).

    ``pilot`` is a name, one name per environment, a built pilot, or ``None``;
    ``intervention`` is one config, or one per environment (methods may differ);
    ``pad`` one mode, or one per environment. The copilots of one batch take
    inputs of one size: a random-pad copilot (9 numbers of state, the pad's x
    zeroed) fits beside centre-pad budget or conditioned ones (8 and one more).
    ``adapt_penalty``: whether :meth:`step` itself takes the adaptive method's
    dual step (standalone use); a trainer that steps lambda after its update
    turns it off and calls ``rule.adapt``; evaluation and play freeze lambda.
    ``pilot=None`` means no pilot at all: the agent flies alone and observes
    the full state (how the optimal pilot is trained).

    What depends on the kind of action (the landers, pilots by name, the action
    space, the pilot's action in the observation, the decision) sits in the
    methods marked "action kind", which the continuous batch
    (:class:`iasa.continuous_env.ContinuousCopilotBatch`) overrides.
    """

    pilot_space = ONE_HOT_SPACE  # action kind: bounds of the pilot's action as observed

    def __init__(
        self,
        num_envs: int,
        pilot: str | list[str] | Pilot | None,
        intervention: InterventionConfig | list[InterventionConfig],
        pad: str | list[str] = "center",
        pilot_params: dict[str, Any] | None = None,
        adapt_penalty: bool = True,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        render_mode: str | None = None,
        landers: list[gym.Env] | None = None,
    ) -> None:
        pads = [pad] * num_envs if isinstance(pad, str) else list(pad)
        if len(pads) != num_envs:
            raise ConfigError(f"pad: {len(pads)} pads for {num_envs} environments")
        for mode in dict.fromkeys(pads):
            check_choice("pad", mode, PAD_MODES)
        mixed = len(set(pads)) > 1
        if mixed and pilot is None:
            raise ConfigError("pad: a pilot flying alone trains on one pad, not on both")
        if mixed and isinstance(pilot, str):
            pilot = [pilot] * num_envs  # built per pad
        if pilot is None:
            self.pilot: Pilot | None = None
        elif isinstance(pilot, Pilot):
            if pilot_params:
                raise ConfigError("pilot_params: only allowed when pilot is given by name")
            if pilot.num_envs != num_envs:
                raise ConfigError(
                    f"pilot: built for {pilot.num_envs} environments, the batch has {num_envs}"
                )
            self.pilot = pilot
        else:
            if isinstance(pilot, list) and len(pilot) != num_envs:
                raise ConfigError(f"pilot: {len(pilot)} names for {num_envs} environments")
            self.pilot = self._named_pilot(
                pilot, num_envs, pads if mixed else pads[0], pilot_params or {}
            )
        self.num_envs = num_envs
        self.pads = pads
        #: the pad mode, or "mixed" when the environments differ (see :meth:`observations`)
        self.pad = MIXED_PADS if mixed else pads[0]
        self.adapt_penalty = adapt_penalty
        self.landers = landers or [
            self._make_lander(mode, max_episode_steps, render_mode) for mode in pads
        ]
        self.rule = InterventionRule(intervention, num_envs)
        self.state_size = max(observation_size(mode) for mode in pads)
        self._layouts = self._observation_layouts() if self.pilot is not None else []
        state_space = self.landers[0].observation_space
        if self.pilot is None:
            self.observation_space = state_space
        elif mixed:  # the layouts differ (see _observation_layouts); only the length is shared
            width = self._layouts[0][3]
            self.observation_space = spaces.Box(-np.inf, np.inf, (width,), dtype=np.float32)
        else:  # a mixed batch's methods share its shape
            self.observation_space = copilot_observation_space(
                self.rule.config.method,
                state_space,
                self.rule.config.penalty_range,
                self.pilot_space,
            )
        self.action_space = self._copilot_action_space()
        self.states = np.zeros((num_envs, self.state_size), dtype=np.float32)
        self.pilot_actions = self._initial_pilot_actions(num_envs)
        self.episode_steps = np.zeros(num_envs, dtype=np.int64)
        self.episode_interventions = np.zeros(num_envs, dtype=np.int64)
        self._no_outcomes = np.full(num_envs, "", dtype=object)  # copied at each step

    def _observation_layouts(self) -> list[tuple[np.ndarray, int, bool, int]]:
        """Environments observed alike: (rows, state length, extra input, width), one
        entry per kind; the copilots of one batch must all take inputs of one width."""
        pilot_width = self.pilot_space.shape[0]
        kinds: dict[tuple[int, bool], list[int]] = {}
        for i, mode in enumerate(self.pads):
            kinds.setdefault((observation_size(mode), bool(self.rule.has_extra[i])), []).append(i)
        layouts = [
            (np.array(rows), size, extra, size + pilot_width + int(extra))
            for (size, extra), rows in kinds.items()
        ]
        if len({width for *_, width in layouts}) > 1:
            raise ConfigError(
                "intervention: the copilots of one batch must take inputs of one size; budget "
                "and conditioned copilots observe one number more than the others, and so "
                "do random-pad copilots (the pad's x, zeroed)"
            )
        return layouts

    # -- action kind -----------------------------------------------------------
    def _named_pilot(
        self, pilot: str | list[str], num_envs: int, pad: str | list[str], params: dict[str, Any]
    ) -> Pilot:
        """Pilots by name (one name, or one per environment; one pad, or one per env)."""
        if isinstance(pilot, list):
            return make_pilots(pilot, pad=pad, **params)
        return make_pilot(pilot, num_envs, pad=pad, **params)

    def _make_lander(self, pad: str, max_episode_steps: int, render_mode: str | None) -> gym.Env:
        return make_lander(pad, max_episode_steps, render_mode)

    def _copilot_action_space(self) -> spaces.Space:
        return spaces.Discrete(NUM_ACTIONS)

    def _initial_pilot_actions(self, num_envs: int) -> np.ndarray:
        return np.ones(num_envs, dtype=np.int64)

    def _pilot_features(self) -> np.ndarray:
        """The pilot's current actions as the copilot observes them."""
        return one_hot(self.pilot_actions)

    def pilot_action_of(self, index: int) -> Any:
        """Environment ``index``'s current pilot action, as an ``info`` value."""
        return int(self.pilot_actions[index])

    def _decide(
        self, copilot_actions: Any, active: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, Decision]:
        """The copilot's actions as an array, the pilot's, and the rule's decision."""
        copilot_actions = np.asarray(copilot_actions, dtype=np.int64)
        pilot_actions = copilot_actions if self.pilot is None else self.pilot_actions
        return (
            copilot_actions,
            pilot_actions,
            self.rule.apply(copilot_actions, pilot_actions, active),
        )

    # -- observations --------------------------------------------------------
    def observations(self) -> np.ndarray:
        """The copilot's observations for the current states and pilot actions."""
        if self.pilot is None:
            return self.states.copy()
        if self.pad == MIXED_PADS:
            return self._mixed_observations()
        parts = [self.states, self._pilot_features()]
        if self.rule.has_extra.any():
            parts.append(extra_input(self.rule)[:, None])
        obs = np.concatenate(parts, axis=1)
        if self.pad == "random":
            obs[:, self.state_size - 1] = 0.0  # the copilot must infer the goal
        return obs

    def _mixed_observations(self) -> np.ndarray:
        """Each environment observed as it would be in a batch of its own pad."""
        features = self._pilot_features()
        extra = extra_input(self.rule)[:, None] if self.rule.has_extra.any() else None
        obs = np.empty((self.num_envs, self._layouts[0][3]), dtype=np.float32)
        for rows, size, has_extra, _ in self._layouts:
            parts = [self.states[rows, :size], features[rows]]
            if has_extra:
                parts.append(extra[rows])
            block = np.concatenate(parts, axis=1)
            if size == observation_size("random"):
                block[:, size - 1] = 0.0  # the copilot must infer the goal
            obs[rows] = block
        return obs

    def observe_pilot(self, indices: np.ndarray | None = None) -> None:
        """Let the pilot act on the current states (only environments ``indices``, if given)."""
        if self.pilot is None:
            return
        if indices is None:
            self.pilot_actions = self.pilot.act(self.states)
        elif len(indices):
            self.pilot_actions[indices] = self.pilot.act(self.states[indices], indices)

    # -- reset -----------------------------------------------------------------
    def reset_one(self, index: int, seed: int | None = None) -> None:
        """Reset environment ``index``; a seed fixes its terrain, start, pilot noise and lambda."""
        state, _ = self.landers[index].reset(seed=seed)
        self.states[index, : len(state)] = state  # a centre pad's state is one shorter
        if self.pilot is not None:
            self.pilot.reset(index, None if seed is None else pilot_rng(seed))
        self.rule.reset(index, restart_penalty=seed is not None)
        self.episode_steps[index] = 0
        self.episode_interventions[index] = 0

    def reset(self, seeds: list[int | None]) -> np.ndarray:
        """Reset every environment (one seed each) and return the copilot's observations."""
        for index, seed in enumerate(seeds):
            self.reset_one(index, seed)
        self.observe_pilot()
        return self.observations()

    # -- step --------------------------------------------------------------
    def step(
        self, copilot_actions: np.ndarray, active: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every environment; returns reward, terminated, truncated and infos.

        The pilot then acts on the new states, so :meth:`observations` gives the
        copilot's next observations (for finished episodes: their last one).
        ``infos`` holds one array per key. With an ``active`` mask, the other
        environments are idle, for envs whose results are no longer wanted: their
        physics is not stepped (reward 0, not done, state kept) and nothing of
        theirs is counted (no intervention, charge, budget spent, step, or dual step), and
        their pilot does not act (its action stays the last one).
        """
        if active is not None:
            active = np.asarray(active, dtype=bool)
        positions = self.states[:, :2].copy()
        penalty_in_force = self.rule.penalty.copy()
        copilot_actions, pilot_actions, decision = self._decide(copilot_actions, active)
        raw = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        outcomes = self._no_outcomes.copy()
        stepped = range(self.num_envs) if active is None else np.flatnonzero(active)
        for i in stepped:
            state, raw[i], terminated[i], truncated[i], info = self.landers[i].step(
                decision.executed[i]
            )
            self.states[i, : len(state)] = state
            outcomes[i] = info.get("outcome", "")
        if active is None:
            self.observe_pilot()
        else:  # an idle environment's pilot does not act (it is reset, and acts afresh,
            # when its environment starts an episode); a new array, as the unmasked path
            # makes, so that ``infos["pilot_action"]`` keeps the actions of this step
            self.pilot_actions = self.pilot_actions.copy()
            self.observe_pilot(np.flatnonzero(active))
        reward = penalised_reward(raw, decision.charged, penalty_in_force)
        if self.adapt_penalty:
            self.rule.adapt(decision.intervened, active=active)
        self.episode_steps += 1 if active is None else active
        self.episode_interventions += decision.intervened
        if self.adapt_penalty:
            for i in np.flatnonzero(terminated | truncated):
                self.rule.end_episode(
                    int(i), int(self.episode_interventions[i]), int(self.episode_steps[i])
                )
        infos: dict[str, Any] = {
            "pilot_action": pilot_actions,
            "copilot_action": copilot_actions,
            "executed_action": decision.executed,
            "intervened": decision.intervened,
            "charged": decision.charged,
            "raw_reward": raw,
            "penalty": penalty_in_force,
            "x": positions[:, 0],
            "y": positions[:, 1],
            "outcome": outcomes,
            "next_pilot_action": self.pilot_actions,
            "interventions": self.episode_interventions.copy(),
            # an idle env not yet stepped this episode: 0 / 1 (it has no interventions)
            "intervention_rate": self.episode_interventions / np.maximum(self.episode_steps, 1),
        }
        if self.rule.uses_budget:
            infos["budget_left"] = self.rule.budget_left.copy()
        return reward, terminated, truncated, infos


def _intervention_from_kwargs(method: str, kwargs: dict[str, Any]) -> InterventionConfig:
    unknown = set(kwargs) - set(_INTERVENTION_KEYS)
    if unknown:
        raise ConfigError(
            f"unknown argument(s) {', '.join(sorted(unknown))}; "
            f"allowed: pilot, method, pad, pilot_params, {', '.join(_INTERVENTION_KEYS)}"
        )
    return InterventionConfig(method=method, **kwargs)


class CopilotLunarLander(gym.Env):
    """The copilot's view of one assisted lander (``iasa/CopilotLunarLander-v0``).

    The keyword arguments are the method's parameters (see
    :class:`~iasa.interventions.InterventionConfig`); its main one has no default.

    >>> env = CopilotLunarLander(pilot="sensor", method="penalty", penalty=0.1)
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(info["pilot_action"])
    >>> bool(info["intervened"])
    False
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}
    batch_class: type[CopilotBatch] = CopilotBatch

    def __init__(
        self,
        pilot: str | Pilot = "heuristic",
        method: str = "penalty",
        pad: str = "center",
        pilot_params: dict[str, Any] | None = None,
        adapt_penalty: bool = True,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        render_mode: str | None = None,
        **intervention: Any,
    ) -> None:
        config = _intervention_from_kwargs(method, intervention)
        self.batch = self.batch_class(
            1, pilot, config, pad, pilot_params, adapt_penalty, max_episode_steps, render_mode
        )
        self.observation_space = self.batch.observation_space
        self.action_space = self.batch.action_space
        self.render_mode = render_mode

    @property
    def rule(self) -> InterventionRule:
        return self.batch.rule

    @property
    def penalty(self) -> float:
        """The lambda in force (adaptive: moves by dual ascent; settable)."""
        return float(self.batch.rule.penalty[0])

    @penalty.setter
    def penalty(self, value: float) -> None:
        self.batch.rule.set_penalty(value)

    def _scalar_info(self, infos: dict[str, Any]) -> dict[str, Any]:
        return {
            k: (v[0].item() if isinstance(v[0], np.generic) else v[0]) for k, v in infos.items()
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        obs = self.batch.reset([seed])
        info = {"pilot_action": self.batch.pilot_action_of(0)}
        if self.batch.rule.uses_budget:
            info["budget_left"] = int(self.batch.rule.budget_left[0])
        return obs[0], info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        reward, terminated, truncated, infos = self.batch.step(np.array([action]))
        info = self._scalar_info(infos)
        if not (terminated[0] or truncated[0]):
            del info["outcome"], info["interventions"], info["intervention_rate"]
        return (
            self.batch.observations()[0],
            float(reward[0]),
            bool(terminated[0]),
            bool(truncated[0]),
            info,
        )

    def render(self) -> Any:
        return self.batch.landers[0].render()

    def close(self) -> None:
        for lander in self.batch.landers:
            lander.close()


class CopilotVectorEnv(gym.vector.VectorEnv):
    """Many assisted landers with same-step autoreset, for batched training.

    On a finished episode the returned observation is the next episode's first
    and ``infos["final_obs"]`` holds the finished one's last (rows of finished
    environments only are meaningful). ``reset(seed=s)`` seeds environment
    ``i`` with ``s + i``, so it matches single envs seeded that way. It takes
    the single env's arguments, or a built config as ``intervention=``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}
    batch_class: type[CopilotBatch] = CopilotBatch

    def __init__(self, num_envs: int, **kwargs: Any) -> None:
        pilot = kwargs.pop("pilot", "heuristic")
        method = kwargs.pop("method", "penalty")
        pad = kwargs.pop("pad", "center")
        pilot_params = kwargs.pop("pilot_params", None)
        adapt_penalty = kwargs.pop("adapt_penalty", True)
        max_episode_steps = kwargs.pop("max_episode_steps", MAX_EPISODE_STEPS)
        config = kwargs.pop("intervention", None) or _intervention_from_kwargs(method, kwargs)
        self.batch = self.batch_class(
            num_envs, pilot, config, pad, pilot_params, adapt_penalty, max_episode_steps
        )
        self.num_envs = num_envs
        self.single_observation_space = self.batch.observation_space
        self.single_action_space = self.batch.action_space
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if isinstance(seed, (int, np.integer)):
            seeds: list[int | None] = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed) if seed is not None else [None] * self.num_envs
        return self.batch.reset(seeds), {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        reward, terminated, truncated, infos = self.batch.step(actions)
        done = terminated | truncated
        if done.any():
            infos["final_obs"] = self.batch.observations()
            finished = np.flatnonzero(done)
            for index in finished:
                self.batch.reset_one(int(index))
            self.batch.observe_pilot(finished)
        return self.batch.observations(), reward, terminated, truncated, infos
