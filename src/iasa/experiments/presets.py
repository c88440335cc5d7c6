"""Named sweeps: ``paper`` (the seed's Table 1 grid), ``quick`` (the main job; its goal
is 45 min on 2 cores, measured 45 min 7 s) and ``tiny`` (for tests)."""

from __future__ import annotations

from iasa.errors import check_choice
from iasa.experiments.sweep_config import ConditionedConfig, CrossEvalConfig, SweepConfig
from iasa.learning.config import DDQNConfig

SIMULATED_PILOTS = ("noop", "laggy", "noisy", "sensor")


def _tenths() -> tuple[float, ...]:
    return tuple(round(0.1 * i, 1) for i in range(11))


def paper() -> SweepConfig:
    """Table 1 of the seed: 11 + 22 + 13 + 11 settings x 4 pilots x 10 seeds, 500k steps each."""
    penalties = (0, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)
    return SweepConfig(
        name="paper",
        pilots=SIMULATED_PILOTS,
        settings={
            "tolerance": _tenths(),
            "budget": (*range(0, 501, 25), 1000),
            "penalty": tuple(p * 1e-2 for p in penalties),
            "adaptive": _tenths(),
        },
        seeds=tuple(range(10)),
        steps=500_000,
        eval_episodes=100,
        cross_eval=CrossEvalConfig(
            pilots=("noop", "sensor", "laggy", "noisy"),
            method="penalty",
            value=0.5,
            seeds=tuple(range(10)),
        ),
    )


def quick() -> SweepConfig:
    """The main job: every pilot and method at 300k steps, 2 seeds (45 min on 2 cores).

    300k steps is the least the "main job" issue allows (the README says what the
    copilots reach by then, and what longer runs add). The penalty curve
    comes from one penalty-conditioned copilot per pilot and seed (lambda 0.01-100, flown
    at seven lambdas) instead of a separately trained copilot per lambda; the adaptive
    copilots use the default dual rule. Settings include Figure 3's (alpha 0.7, budget
    50, lambda 5, target 0.7); tolerance alpha 1 and budget 0, which are the pilot alone,
    are not trained. The cross-evaluation trains on the random pad with Reddy et al.'s
    three pilots, to compare with their diagonal.
    """
    seeds = (0, 1)
    return SweepConfig(
        name="quick",
        pilots=SIMULATED_PILOTS,
        settings={
            "tolerance": (0.3, 0.7),
            "budget": (50, 200),
            "adaptive": (0.05, 0.7),
        },
        seeds=seeds,
        steps=300_000,
        eval_episodes=50,
        ddqn=DDQNConfig(),
        cross_eval=CrossEvalConfig(
            pilots=("sensor", "laggy", "noisy"), method="penalty", value=0.5, seeds=seeds
        ),
        conditioned=ConditionedConfig(
            penalty_range=(0.01, 100.0), penalties=(0.01, 0.1, 0.5, 2.0, 5.0, 30.0, 100.0)
        ),
    )


def tiny() -> SweepConfig:
    """Seconds: for tests and for trying the pipeline (learns nothing)."""
    return SweepConfig(
        name="tiny",
        pilots=("sensor",),
        settings={"penalty": (0.1, 1.0)},
        seeds=(0, 1),
        steps=300,
        eval_episodes=2,
        ddqn=DDQNConfig(learning_starts=100, buffer_size=1000),
    )


PRESETS = {"paper": paper, "quick": quick, "tiny": tiny}


def preset(name: str) -> SweepConfig:
    check_choice("preset", name, PRESETS)
    return PRESETS[name]()
