"""Named sweeps: ``paper`` (the seed's Table 1 grid) and ``quick`` (2 cores, <= 30 min)."""

from __future__ import annotations

from iasa.errors import check_choice
from iasa.experiments.sweep_config import CrossEvalConfig, SweepConfig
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
    """All four pilots and methods, three settings each, three seeds, on 2 cores in <= 30 min."""
    return SweepConfig(
        name="quick",
        pilots=SIMULATED_PILOTS,
        settings={
            "tolerance": (0.3, 0.7, 1.0),
            "budget": (0, 50, 300),
            "penalty": (0.05, 0.5, 5.0),
            "adaptive": (0.1, 0.3, 0.7),
        },
        seeds=(0, 1, 2),
        steps=60_000,
        eval_episodes=30,
        ddqn=DDQNConfig(),
        cross_eval=CrossEvalConfig(
            pilots=("noop", "sensor", "laggy", "noisy"),
            method="penalty",
            value=0.5,
            seeds=(0, 1, 2),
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
