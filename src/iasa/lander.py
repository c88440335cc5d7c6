"""Lunar Lander with six discrete actions, an optional random landing pad and outcomes.

:class:`PadLunarLander` subclasses Gymnasium's continuous ``LunarLander``: with
``pad="center"`` it is the stock environment (its step is Gymnasium's, re-expressed
for speed in :func:`lean_stock_step` and tested bit for bit against it); with
``pad="random"`` the terrain is rebuilt after the stock reset with the pad on a
chunk drawn from the env's own seeded generator (chunks 1..9 of 11, as Reddy et
al. 2018), the pad's x is appended to the observation, and the distance shaping
and the landing bonus are measured from the pad. Every episode's last ``info``
carries ``outcome`` (:func:`landing_outcome`): ``"success"`` (at rest between the
flags), ``"off_pad"`` (at rest elsewhere: a landing, which the stock centre-pad
reward pays +100 for, but not on the pad), ``"crash"`` (body contact or leaving
the screen) or ``"timeout"`` (``max_episode_steps`` reached).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.box2d import lunar_lander as stock
from gymnasium.envs.box2d.lunar_lander import SCALE, VIEWPORT_H, VIEWPORT_W, LunarLander

from iasa.actions import CONTINUOUS_COMMANDS, NUM_ACTIONS
from iasa.errors import ConfigError, check_choice
from iasa.schema import CRASH, OFF_PAD, SUCCESS, TIMEOUT
from iasa.schema import OUTCOMES as OUTCOMES  # what ``outcome`` can be

PAD_MODES = ("center", "random")
MAX_EPISODE_STEPS = 1000
CHUNKS = 11
FIRST_PAD_CHUNK, LAST_PAD_CHUNK = 1, CHUNKS - 2

_W = VIEWPORT_W / SCALE
_H = VIEWPORT_H / SCALE


def observation_size(pad: str) -> int:
    """Length of the full (pilot's) observation for a pad mode."""
    return 9 if pad == "random" else 8


def landing_outcome(at_rest: bool, crashed: bool, on_pad: bool) -> str:
    """How a terminated episode ended: a crash (body contact or leaving the screen),
    else, the lander being at rest, success between the flags and off_pad elsewhere."""
    if crashed or not at_rest:
        return CRASH
    return SUCCESS if on_pad else OFF_PAD


def pad_x_of(observations: np.ndarray) -> np.ndarray:
    """Normalised pad x of full observations (0 when the pad is at the centre)."""
    observations = np.atleast_2d(observations)
    if observations.shape[1] > 8:
        return observations[:, 8]
    return np.zeros(len(observations), dtype=observations.dtype)


class PadLunarLander(LunarLander):
    """Continuous Lunar Lander with ``pad`` = "center" | "random", outcomes and a time limit."""

    def __init__(
        self,
        pad: str = "center",
        max_episode_steps: int = MAX_EPISODE_STEPS,
        render_mode: str | None = None,
    ) -> None:
        check_choice("pad", pad, PAD_MODES)
        if max_episode_steps < 1:
            raise ConfigError(
                f"max_episode_steps: {max_episode_steps!r} is not allowed; it must be >= 1"
            )
        super().__init__(render_mode=render_mode, continuous=True)
        self.pad = pad
        self.max_episode_steps = max_episode_steps
        self.pad_chunk = CHUNKS // 2
        self.pad_x = 0.0
        self._steps = 0
        self._prev_pad_shaping: float | None = None
        self._in_stock_reset = False
        # what the episode so far is made of, to rebuild it when unpickled (see __getstate__)
        self._episode_start: dict[str, Any] | None = None
        self._episode_options: dict[str, Any] | None = None
        self._episode_actions = np.zeros((max_episode_steps, 2))
        if pad == "random":
            low = np.append(self.observation_space.low, -1.0).astype(np.float32)
            high = np.append(self.observation_space.high, 1.0).astype(np.float32)
            self.observation_space = spaces.Box(low, high)

    # -- pickling: an episode is rebuilt from its start and actions ---------------
    def __getstate__(self) -> dict[str, Any]:
        """What rebuilds this lander: its settings, its generator's state when the episode
        began and the commands stepped since (a Box2D world cannot be pickled).

        Gymnasium builds a new world at every reset and steps it deterministically, so
        replaying the episode gives the same world, state and generator, bit for bit (a
        training run snapshotted mid-way continues as it would have: tested)."""
        steps = min(self._steps, len(self._episode_actions))
        return {
            "pad": self.pad,
            "max_episode_steps": self.max_episode_steps,
            "render_mode": self.render_mode,
            "start": self._episode_start,
            "seed": getattr(self, "_np_random_seed", None),
            "options": self._episode_options,
            "actions": self._episode_actions[:steps].copy(),
            "steps": self._steps,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["pad"], state["max_episode_steps"], state["render_mode"])
        if state["start"] is None:  # never reset
            return
        generator = np.random.Generator(np.random.PCG64())
        generator.bit_generator.state = state["start"]
        self._np_random, self._np_random_seed = generator, state["seed"]
        self.reset(options=state["options"])  # no seed: the restored generator goes on
        for action in state["actions"]:
            self.step(action)
        self._steps = state["steps"]

    # -- reset -------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        gym.Env.reset(self, seed=seed)
        self._episode_start = copy.deepcopy(self.np_random.bit_generator.state)
        self._episode_options = options
        if self.pad == "random":
            self.pad_chunk = int(self.np_random.integers(FIRST_PAD_CHUNK, LAST_PAD_CHUNK + 1))
        # The stock reset builds the centre-pad world (seeding was done above)
        # and ends with one stock step, which must not count as ours.
        self._in_stock_reset = True
        try:
            state, info = super().reset(seed=None, options=options)
        finally:
            self._in_stock_reset = False
        self._steps = 0
        if self.pad == "random":
            self._rebuild_terrain(self.pad_chunk)
            self._prev_pad_shaping = self._pad_shaping(state)
            state = np.append(state, np.float32(self.pad_x))
        return state, info

    def _rebuild_terrain(self, chunk: int) -> None:
        """Replace the stock terrain by one whose flat pad is centred on ``chunk``."""
        chunk_x = [_W / (CHUNKS - 1) * i for i in range(CHUNKS)]
        height = self.np_random.uniform(0, _H / 2, size=(CHUNKS + 1,))
        for i in range(chunk - 2, chunk + 3):
            if 0 <= i < len(height):
                height[i] = self.helipad_y
        smooth_y = [
            (height[i - 1] + height[i] + height[i + 1]) / 3 if 0 < i < CHUNKS else height[i]
            for i in range(CHUNKS)
        ]
        for i in range(chunk - 1, chunk + 2):  # the pad itself is exactly flat
            if 0 <= i < CHUNKS:
                smooth_y[i] = self.helipad_y
        self.helipad_x1 = chunk_x[max(chunk - 1, 0)]
        self.helipad_x2 = chunk_x[min(chunk + 1, CHUNKS - 1)]
        self.pad_x = float((chunk_x[chunk] - _W / 2) / (_W / 2))

        self.world.DestroyBody(self.moon)
        from Box2D.b2 import edgeShape  # Box2D is imported by Gymnasium's module already

        self.moon = self.world.CreateStaticBody(shapes=edgeShape(vertices=[(0, 0), (_W, 0)]))
        self.sky_polys = []
        for i in range(CHUNKS - 1):
            p1 = (chunk_x[i], smooth_y[i])
            p2 = (chunk_x[i + 1], smooth_y[i + 1])
            self.moon.CreateEdgeFixture(vertices=[p1, p2], density=0, friction=0.1)
            self.sky_polys.append([p1, p2, (p2[0], _H), (p1[0], _H)])
        self.moon.color1 = (0.0, 0.0, 0.0)
        self.moon.color2 = (0.0, 0.0, 0.0)

    # -- step --------------------------------------------------------------
    def _pad_shaping(self, s: np.ndarray) -> float:
        """Gymnasium's potential, with the distance measured from the pad."""
        return float(
            -100 * np.hypot(s[0] - self.pad_x, s[1])
            - 100 * np.hypot(s[2], s[3])
            - 100 * abs(s[4])
            + 10 * s[6]
            + 10 * s[7]
        )

    def on_pad(self) -> bool:
        """Whether the lander's centre is between the flags."""
        return bool(self.helipad_x1 <= self.lander.position.x <= self.helipad_x2)

    def _stock_step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Gymnasium's ``LunarLander.step``: its own code with wind or rendering, else
        :func:`lean_stock_step`, the same physics, draws and numbers with less Python."""
        if self.enable_wind or self.render_mode is not None:  # (it is always continuous)
            return super().step(action)
        return lean_stock_step(self, action)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._in_stock_reset:
            return super().step(action)
        prev_stock_shaping = self.prev_shaping
        state, reward, terminated, _, info = self._stock_step(action)
        if self._steps < len(self._episode_actions):  # stepping on past the limit: not kept
            self._episode_actions[self._steps] = action
        self._steps += 1
        at_rest = not self.lander.awake
        crashed = self.game_over or abs(state[0]) >= 1.0
        if self.pad == "random":
            shaping = self._pad_shaping(state)
            if terminated:
                reward = 100.0 if (at_rest and not crashed and self.on_pad()) else -100.0
            else:
                fuel = reward - (self.prev_shaping - prev_stock_shaping)
                reward = shaping - self._prev_pad_shaping + fuel
            self._prev_pad_shaping = shaping
            state = np.append(state, np.float32(self.pad_x))
        truncated = not terminated and self._steps >= self.max_episode_steps
        if terminated:
            info["outcome"] = landing_outcome(at_rest, crashed, self.on_pad())
        elif truncated:
            info["outcome"] = TIMEOUT
        return state, float(reward), terminated, truncated, info


# Gymnasium's constants, folded where its expressions fold them (the same roundings)
_MAIN_OFFSET = stock.MAIN_ENGINE_Y_LOCATION / SCALE
_HALF_W, _HALF_H = VIEWPORT_W / SCALE / 2, VIEWPORT_H / SCALE / 2
_LEG_DOWN = stock.LEG_DOWN / SCALE


def lean_stock_step(
    env: LunarLander, action: np.ndarray
) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
    """What Gymnasium's continuous ``LunarLander.step`` does without wind or rendering, with
    the same calls in the same order and the same floating-point operations on scalars
    (Python floats are the same IEEE doubles as NumPy's, ``math.sqrt`` rounds as
    ``np.sqrt``), so the same world, generator draws, state, reward and termination, bit
    for bit (tested against Gymnasium's over thousands of steps of both landers). It
    exists for speed: NumPy's calls on two-number arrays and on scalars were most of a
    step (65 us here, 23 us of them Box2D's); the environment was the largest part of a
    training step for big populations."""
    lander = env.lander
    a0 = min(max(float(action[0]), -1.0), 1.0)  # np.clip(action, -1, 1), a float32 exactly
    a1 = min(max(float(action[1]), -1.0), 1.0)
    angle = lander.angle
    tip0, tip1 = math.sin(angle), math.cos(angle)
    side0, side1 = -tip1, tip0
    # Gymnasium's two draws, in one call (the same doubles: a Generator's uniform of size
    # 2 takes the two it would take one by one)
    dispersion0, dispersion1 = env.np_random.uniform(-1.0, +1.0, 2).tolist()
    dispersion0, dispersion1 = dispersion0 / SCALE, dispersion1 / SCALE
    m_power = 0.0
    if a0 > 0.0:
        m_power = (min(max(a0, 0.0), 1.0) + 1.0) * 0.5
        ox = tip0 * (_MAIN_OFFSET + 2 * dispersion0) + side0 * dispersion1
        oy = -tip1 * (_MAIN_OFFSET + 2 * dispersion0) - side1 * dispersion1
        position = lander.position
        impulse_pos = (position[0] + ox, position[1] + oy)
        power = stock.MAIN_ENGINE_POWER
        impulse = (-ox * power * m_power, -oy * power * m_power)
        lander.ApplyLinearImpulse(impulse, impulse_pos, True)
    s_power = 0.0
    if abs(a1) > 0.5:
        direction = 1.0 if a1 > 0 else -1.0
        s_power = min(max(abs(a1), 0.5), 1.0)
        away = 3 * dispersion1 + direction * stock.SIDE_ENGINE_AWAY / SCALE
        ox = tip0 * dispersion0 + side0 * away
        oy = -tip1 * dispersion0 - side1 * away
        position = lander.position
        impulse_pos = (
            position[0] + ox - tip0 * 17 / SCALE,  # Gymnasium's 17, not SIDE_ENGINE_HEIGHT
            position[1] + oy + tip1 * stock.SIDE_ENGINE_HEIGHT / SCALE,
        )
        power = stock.SIDE_ENGINE_POWER
        impulse = (-ox * power * s_power, -oy * power * s_power)
        lander.ApplyLinearImpulse(impulse, impulse_pos, True)
    env.world.Step(1.0 / stock.FPS, 6 * 30, 2 * 30)
    pos, vel = lander.position, lander.linearVelocity
    state = [
        (pos.x - _HALF_W) / _HALF_W,
        (pos.y - (env.helipad_y + _LEG_DOWN)) / _HALF_H,
        vel.x * _HALF_W / stock.FPS,
        vel.y * _HALF_H / stock.FPS,
        lander.angle,
        20.0 * lander.angularVelocity / stock.FPS,
        1.0 if env.legs[0].ground_contact else 0.0,
        1.0 if env.legs[1].ground_contact else 0.0,
    ]
    shaping = (
        -100 * math.sqrt(state[0] * state[0] + state[1] * state[1])
        - 100 * math.sqrt(state[2] * state[2] + state[3] * state[3])
        - 100 * abs(state[4])
        + 10 * state[6]
        + 10 * state[7]
    )
    reward = 0.0 if env.prev_shaping is None else shaping - env.prev_shaping
    env.prev_shaping = shaping
    reward -= m_power * 0.30
    reward -= s_power * 0.03
    terminated = False
    if env.game_over or abs(state[0]) >= 1.0:
        terminated, reward = True, -100
    if not lander.awake:
        terminated, reward = True, +100
    return np.array(state, dtype=np.float32), reward, terminated, False, {}


class SixActions(gym.ActionWrapper):
    """Discrete(6) actions mapped onto the continuous command with a 0.75 throttle.

    >>> env = SixActions(PadLunarLander())
    >>> _ = env.reset(seed=0)
    >>> _ = env.step(4)  # main engine only
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.action_space = spaces.Discrete(NUM_ACTIONS)

    def action(self, action: int) -> np.ndarray:
        return CONTINUOUS_COMMANDS[int(action)]


def make_lander(
    pad: str = "center",
    max_episode_steps: int = MAX_EPISODE_STEPS,
    render_mode: str | None = None,
) -> SixActions:
    """The six-action lander (the env registered as ``iasa/LunarLander-v0``)."""
    return SixActions(PadLunarLander(pad, max_episode_steps, render_mode))
