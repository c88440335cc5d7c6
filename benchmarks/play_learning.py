"""Frame rate of ``iasa play`` with and without ``--learn``, in a real window (Xvfb).

The same scripted person flies the same episodes twice in one run, once with
the copilot frozen and once learning (one Double DQN update per step, the
model's own ratio), at the environment's 50 frames per second and uncapped.
Frame times come from the session's own step times. Printed: frames per
second both ways and their ratio, and the longest time one frame spent on
updates as a share of the frame's time (issue 13: no frame may wait on an
update for more than one frame's time), and the longest pause at an
episode's end paying the updates the frames had no time for. Ratios, not a
timed test: the machine may be shared.

    python benchmarks/play_learning.py                       # a random copilot
    python benchmarks/play_learning.py --copilot runs/X --episodes 5
    python benchmarks/play_learning.py --actions continuous  # a random SAC copilot (SAC's
                                                             # default sizes), one update a step

Without ``DISPLAY`` it starts its own Xvfb server.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

STATE = ("x", "y", "vx", "vy", "angle", "angular_velocity", "left_leg", "right_leg")


@contextmanager
def display():
    """``DISPLAY`` if set, else a fresh Xvfb server for the duration."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    read_end, write_end = os.pipe()
    server = subprocess.Popen(
        ["Xvfb", "-displayfd", str(write_end), "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
        pass_fds=(write_end,),
        stderr=subprocess.DEVNULL,
    )
    os.close(write_end)
    try:
        with os.fdopen(read_end) as pipe:
            os.environ["DISPLAY"] = f":{pipe.readline().strip()}"
        yield os.environ["DISPLAY"]
    finally:
        del os.environ["DISPLAY"]
        server.terminate()
        server.wait(10)


def heuristic_person(app):
    """A scripted person who flies Gymnasium's heuristic on the state shown (held keys)."""
    from iasa.pilots import heuristic_policy
    from iasa.play.keyboard import controls_of_action

    def script(frame) -> frozenset[str]:
        flight = app.flights[frame.condition]
        return controls_of_action(int(heuristic_policy(flight.batch.states[:1])[0]))

    return script


def random_copilot(folder: Path) -> Path:
    from iasa.copilot_env import copilot_observation_size
    from iasa.interventions import InterventionConfig
    from iasa.learning.config import RunConfig
    from iasa.learning.network import StackedMLP
    from iasa.models import save_model

    run = RunConfig(pilot="noop", intervention=InterventionConfig("penalty", penalty=0.5), steps=1)
    network = StackedMLP([copilot_observation_size("center", "penalty"), 64, 64, 6], [0])
    return save_model(folder, run, network.member_state(0), 0.5)


def random_sac_copilot(folder: Path) -> Path:
    """An untrained SAC copilot of SAC's default sizes (what an update costs in play)."""
    from iasa.interventions import InterventionConfig
    from iasa.learning.config import RunConfig
    from iasa.learning.sac import PopulationSAC, SACConfig
    from iasa.models import observation_layout, save_model

    run = RunConfig(
        pilot="noop", intervention=InterventionConfig("penalty", penalty=0.5), steps=1,
        actions="continuous", sac=SACConfig(),
    )  # fmt: skip
    inputs = len(observation_layout("center", "penalty", False, "continuous"))
    return save_model(folder, run, PopulationSAC(inputs, 3, [0], SACConfig()).member_state(0), 0.5)


def fly(copilot: Path, out: Path, learn: bool, fps: float, episodes: int) -> dict[str, float]:
    """One session; frame statistics from its step times."""
    from iasa.play.app import PlayApp, PlayConfig
    from iasa.play.session import load_session

    config = PlayConfig(
        copilot=str(copilot), out=str(out), fps=fps, episodes=episodes, end_pause=0,
        scale=1.0, learn=learn,
    )  # fmt: skip
    app = PlayApp(config)
    app.script = heuristic_person(app)
    app.run()
    _, steps = load_session(out)
    intervals = np.concatenate([np.diff(g["time"].to_numpy()) for _, g in steps.groupby("episode")])
    learner = app.learner
    return {
        "frames": len(intervals),
        "fps": 1.0 / intervals.mean(),
        "slowest_frame": float(intervals.max()),
        "p99_frame": float(np.quantile(intervals, 0.99)),
        "updates": 0 if learner is None else learner.updates,
        "transitions": 0 if learner is None else learner.transitions,
        "worst_update_wait": 0.0 if learner is None else learner.worst_frame_seconds,
        "worst_catch_up": 0.0 if learner is None else learner.worst_catch_up_seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copilot", help="a saved copilot (default: a random one)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument(
        "--actions", default="discrete", choices=("discrete", "continuous"),
        help="the random copilot's kind: Double DQN, or SAC on the continuous lander",
    )  # fmt: skip
    args = parser.parse_args()
    os.environ.pop("SDL_VIDEODRIVER", None)
    with tempfile.TemporaryDirectory() as tmp, display() as shown:
        root = Path(tmp)
        make = random_sac_copilot if args.actions == "continuous" else random_copilot
        copilot = Path(args.copilot) if args.copilot else make(root / "copilot")
        print(f"display {shown}, copilot {copilot}, {args.episodes} episodes per run")
        for fps in (50.0, 0.0):
            results = {
                learn: fly(copilot, root / f"fps{fps:g}-{learn}", learn, fps, args.episodes)
                for learn in (False, True)
            }
            frozen, learning = results[False], results[True]
            target = f"--fps {fps:g}" if fps else "--fps 0 (uncapped)"
            print(f"\n{target}:")
            for name, r in (("frozen", frozen), ("learning", learning)):
                print(
                    f"  {name:9s} {r['fps']:7.1f} frames/s over {r['frames']} frames; slowest "
                    f"frame {1e3 * r['slowest_frame']:.1f} ms, 99th percentile "
                    f"{1e3 * r['p99_frame']:.1f} ms; {r['updates']} updates for "
                    f"{r['transitions']} transitions"
                )
            print(f"  frame rate learning / frozen: {learning['fps'] / frozen['fps']:.3f}")
            if fps:
                wait = learning["worst_update_wait"] * fps
                print(f"  worst time one frame spent on updates: {wait:.3f} of a frame")
            catch_up = learning["worst_catch_up"] * 1e3
            what = "an episode's end paying updates still owed" if fps else "a frame on updates"
            print(f"  longest time {what} (no deadline): {catch_up:.1f} ms")


if __name__ == "__main__":
    main()
