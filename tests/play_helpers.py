"""Helpers for the play tests: quick copilot models (Double DQN and SAC), scripted sessions,
an Xvfb screen reader.

Run as a script (``python tests/play_helpers.py fly OUT``) it flies a scripted
solo session that slows down in its second episode, so a test can kill it
mid-episode; ``learn OUT COPILOT EPISODES SLOW_FROM`` flies a scripted
``--learn`` session in a real window the same way.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def save_random_copilot(
    folder: str | Path,
    method: str = "budget",
    seed: int = 0,
    pad: str = "center",
    saved_penalty: float | None = None,
    **params,
) -> Path:
    """A copilot with untrained (seeded random) weights, saved as a real model folder.

    Untrained, it still proposes actions that differ from the pilot's, which is
    all the intervention tests need.
    """
    from iasa.copilot_env import copilot_observation_size
    from iasa.interventions import InterventionConfig
    from iasa.learning.config import RunConfig
    from iasa.learning.network import StackedMLP
    from iasa.models import save_model

    defaults = {
        "budget": {"budget": 5},
        "penalty": {"penalty": 0.5},
        "tolerance": {"alpha": 0.3},
        "adaptive": {"target_rate": 0.3},
    }
    config = InterventionConfig(method, **(params or defaults.get(method, {})))
    run = RunConfig(pilot="sensor", intervention=config, seed=seed, steps=1, pad=pad)
    inputs = copilot_observation_size(pad, method, config.conditioned)
    network = StackedMLP([inputs, 64, 64, 6 * config.value_heads], [seed], config.decompose)
    if saved_penalty is None:  # the lambda a fresh copilot of this method starts with
        from iasa.interventions import InterventionRule

        saved_penalty = InterventionRule.initial_penalty(config)
    return save_model(folder, run, network.member_state(0), saved_penalty)


def save_sac_copilot(folder: str | Path, method: str = "penalty", seed: int = 0, **params) -> Path:
    """A SAC copilot with untrained (seeded random) weights and tiny settings (two hidden
    layers of 16, batches of 32, a replay of 1000), saved as a real model folder
    (``penalty_range=(LOW, HIGH)``: conditioned on the penalty)."""
    from iasa.interventions import InterventionConfig, InterventionRule
    from iasa.learning.config import RunConfig
    from iasa.learning.sac import PopulationSAC, SACConfig
    from iasa.models import observation_layout, save_model

    tiny = SACConfig(hidden=(16, 16), batch_size=32, buffer_size=1000, learning_starts=100)
    params = params or {"penalty": {"penalty": 0.1}, "budget": {"budget": 5}}[method]
    run = RunConfig(
        "laggy", InterventionConfig(method, **params), seed=seed, steps=300,
        actions="continuous", sac=tiny,
    )  # fmt: skip
    inputs = len(observation_layout("center", method, run.conditioned, "continuous"))
    state = PopulationSAC(inputs, 3, [seed], tiny).member_state(0)
    return save_model(folder, run, state, InterventionRule.initial_penalty(run.intervention))


def app_episode(app, flight):
    """The first planned episode of a play app, flown by ``flight`` (to ask for its HUD)."""
    from iasa.play.app import _Episode

    return _Episode(0, app.plan[0], flight)


def weights_equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    """Whether two models' (or learners') named arrays are identical."""
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


#: steps of an episode of the fake landers the learner tests fly
FAKE_EPISODE_LENGTH = 10


def fake_learner(copilot: str | Path, outcome: str = "crash", seed: int = 0, **config):
    """An online learner (``OnlineConfig(**config)``) with ``copilot``, flying one fake
    lander of 10-step episodes: for a Double DQN copilot the fake lander (ending in
    ``outcome``) with the cycling pilot under penalty 0.5, for a SAC one the fake
    continuous lander with the stepping pilot under the model's own rule."""
    from fake_continuous_lander import FakeContinuousLander, stepping_pilot
    from fake_lander import FakeLander, cycling_pilot

    from iasa.continuous_env import ContinuousCopilotBatch
    from iasa.copilot_env import CopilotBatch
    from iasa.interventions import InterventionConfig
    from iasa.learning.online import OnlineConfig, OnlineLearner
    from iasa.models import load_model

    model = load_model(copilot)
    if model.run.actions == "continuous":
        batch = ContinuousCopilotBatch(
            1,
            stepping_pilot(),
            model.run.intervention,
            adapt_penalty=False,
            landers=[FakeContinuousLander(FAKE_EPISODE_LENGTH)],
        )
    else:
        batch = CopilotBatch(
            1,
            cycling_pilot(),
            InterventionConfig("penalty", penalty=0.5),
            adapt_penalty=False,
            landers=[FakeLander(FAKE_EPISODE_LENGTH, outcome=outcome)],
        )
    return OnlineLearner(model, batch.rule, OnlineConfig(**config), seed), batch


def fly_steps(learner, batch, steps: int, learning: bool = True, work: bool = True, after=None):
    """Start an episode (``learning`` or frozen) and fly ``steps`` steps of it with the
    learner's policy, recording each (reward 0.5, with the step's charge and
    termination) and, with ``work``, making the updates owed after each; ``after(made)``
    is called with the number made. Returns the updates made after each step."""
    learner.start_episode(0, learning=learning)
    batch.reset_one(0, 0)
    batch.observe_pilot()
    made = []
    for _ in range(steps):
        obs = batch.observations()
        action = learner.policy(obs, batch.pilot_actions)
        _, terminated, _, info = batch.step(action)
        chosen = action[0] if action.ndim > 1 else int(action[0])
        learner.record(obs, chosen, 0.5, bool(info["charged"][0]), bool(terminated[0]))
        made.append(learner.work(None) if work else 0)
        if after is not None:
            after(made[-1])
    return made


def read_xvfb_screen(path: str | Path) -> np.ndarray:
    """The ``[height, width, 3]`` RGB picture of an Xvfb screen written with ``-fbdir``.

    The file is an XWD dump: a big-endian header (its size first), the window
    name, the colour map (12 bytes per entry), then the pixels.
    """
    data = Path(path).read_bytes()
    header = struct.unpack(">25I", data[:100])
    header_size, width, height = header[0], header[4], header[5]
    byte_order, bits_per_pixel, bytes_per_line = header[7], header[11], header[12]
    red_mask, green_mask, blue_mask = header[14], header[15], header[16]
    colours = header[19]
    if bits_per_pixel != 32:
        raise ValueError(f"{path}: {bits_per_pixel} bits per pixel, expected 32")
    start = header_size + 12 * colours
    dtype = "<u4" if byte_order == 0 else ">u4"
    rows = np.frombuffer(data, dtype=dtype, count=height * bytes_per_line // 4, offset=start)
    pixels = rows.reshape(height, bytes_per_line // 4)[:, :width]

    def channel(mask: int) -> np.ndarray:
        shift = (mask & -mask).bit_length() - 1
        return ((pixels & mask) >> shift).astype(np.uint8)

    return np.stack([channel(red_mask), channel(green_mask), channel(blue_mask)], axis=-1)


def count_colour(picture: np.ndarray, colour: tuple[int, int, int], tolerance: int = 8) -> int:
    """Pixels within ``tolerance`` of ``colour`` on every channel."""
    difference = np.abs(picture.astype(np.int16) - np.array(colour, dtype=np.int16))
    return int((difference.max(axis=-1) <= tolerance).sum())


def fly_slowing_session(out: str) -> None:
    """A solo session: episode 0 at full speed, then ~100 steps per second (to be killed)."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    from iasa.play.app import PlayApp, PlayConfig

    def script(frame):
        if frame.episode >= 1:
            time.sleep(0.03)
        return {"main"} if frame.step % 20 < 8 else set()

    config = PlayConfig(
        copilot="none", episodes=3, fps=0, out=out, end_pause=0, max_episode_steps=60, scale=0.5
    )
    PlayApp(config, script).run()


def learning_person(frame) -> set[str]:
    """A scripted person: main engine in bursts, a left pulse now and then."""
    held = {"main"} if frame.step % 12 < 5 else set()
    return held | ({"left"} if frame.step % 17 < 3 else set())


def fly_learning_session(out: str, copilot: str, episodes: int, slow_from: int) -> None:
    """A ``--learn`` session in a real window (``DISPLAY``), scripted; from episode
    ``slow_from`` on it slows to ~30 steps per second (to be killed)."""
    from iasa.play.app import PlayApp, PlayConfig

    def script(frame):
        if frame.episode >= slow_from:
            time.sleep(0.03)
        return learning_person(frame)

    config = PlayConfig(
        copilot=copilot, episodes=episodes, fps=0, out=out, end_pause=0,
        max_episode_steps=60, scale=0.5, learn=True,
    )  # fmt: skip
    PlayApp(config, script).run()


@contextmanager
def xvfb_server(folder: Path) -> Iterator[tuple[str, Path]]:
    """A fresh Xvfb server (its screen mirrored to a file in ``folder``):
    yields (display, screen file)."""
    read_end, write_end = os.pipe()
    server = subprocess.Popen(
        ["Xvfb", "-displayfd", str(write_end), "-screen", "0", "1024x768x24", "-nolisten",
         "tcp", "-fbdir", str(folder)],
        pass_fds=(write_end,), stderr=subprocess.DEVNULL,
    )  # fmt: skip
    os.close(write_end)
    try:
        with os.fdopen(read_end) as pipe:
            number = pipe.readline().strip()  # written once the server accepts clients
        assert number, "Xvfb did not start"
        yield f":{number}", Path(folder) / "Xvfb_screen0"
    finally:
        server.terminate()
        server.wait(10)


def kill_mid_episode(process: subprocess.Popen, partial: Path, timeout: float) -> None:
    """SIGKILL a flying session once its partial episode file holds more than 10 steps
    (within ``timeout`` seconds: the subprocess starts slowly on a busy machine)."""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and process.poll() is None:
            if partial.exists() and len(partial.read_text().splitlines()) > 10:
                break
            time.sleep(0.02)
        assert process.poll() is None, "the session ended before it could be killed"
        os.kill(process.pid, signal.SIGKILL)
        process.wait(60)  # a loaded machine reaps it slowly (10 s was seen to pass)
    finally:
        if process.poll() is None:
            process.kill()


def save_constant_piece(
    folder: str | Path, penalty_range: tuple[float, float], takes_over: bool, **run
) -> Path:
    """A penalty-conditioned copilot (noop pilot, centre pad) whose greedy action is always
    0 (``takes_over``: from the noop pilot's 1, an intervention) or always the noop
    pilot's 1, on ``penalty_range``: a piece of a pieced copilot (``iasa combine``)."""
    from iasa.actions import NOOP
    from iasa.interventions import InterventionConfig
    from iasa.learning.config import RunConfig
    from iasa.models import observation_layout, save_model

    config = InterventionConfig("penalty", penalty_range=penalty_range)
    run = RunConfig(**{"pilot": "noop", "intervention": config, "steps": 100, **run})
    inputs = len(observation_layout("center", "penalty", conditioned=True))
    bias = np.zeros(6, dtype=np.float32)
    bias[0 if takes_over else NOOP] = 1.0
    state = {
        "layers.0.weight": np.zeros((inputs, 4), dtype=np.float32),
        "layers.0.bias": np.zeros(4, dtype=np.float32),
        "layers.1.weight": np.zeros((4, 6), dtype=np.float32),
        "layers.1.bias": bias,
    }
    return save_model(folder, run, state, config.parameter)


if __name__ == "__main__":
    if sys.argv[1:2] == ["fly"]:
        fly_slowing_session(sys.argv[2])
    elif sys.argv[1:2] == ["learn"]:
        out, copilot, episodes, slow_from = sys.argv[2:6]
        fly_learning_session(out, copilot, int(episodes), int(slow_from))
    else:
        raise SystemExit("usage: play_helpers.py fly OUT | learn OUT COPILOT EPISODES SLOW_FROM")
