"""Named sweeps: ``paper`` (the seed's Table 1 grid), ``quick`` (the main job; its goal
is 45 min on 2 cores) and ``tiny``
(for tests); with continuous actions (SAC copilots), ``continuous-quick`` and
``continuous-tiny``."""

from __future__ import annotations

from iasa.errors import check_choice
from iasa.experiments.sweep_config import (
    CrossEvalConfig,
    SweepConfig,
)
from iasa.learning.config import DDQNConfig
from iasa.learning.sac_config import SACConfig

SIMULATED_PILOTS = ("noop", "laggy", "noisy", "sensor")
#: quick's copilots keep their weights by evaluations every 20k steps, not every 10k (the
#: default): measured on 16 copilots at 300k (README, "Which weights to keep"), half the
#: cost for 4.2 less return on average, inside the noise (paired CI -18.6 to 5.7)
QUICK_EVAL_EVERY = 20_000
#: quick's separately trained fixed-penalty copilots, the paper's method: at 300k steps
#: lambda 0.5 returned 224-237 at 20-55% of steps for the laggy, noisy and noop pilots and
#: 205 at 57% for sensor (the 2026-12-24 run with lambda 0.5 and 1: README, "The quick
#: sweep"), below the rate at which any other method reaches 200 for each; lambda 1 added
#: only noisy's 237 at 14%, for 2.4M more steps (that run took 53 min, not the 45 asked)
QUICK_PENALTIES = (0.5,)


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
    """The main job: every pilot and method at 300k steps, 2 seeds (38-44 min on 2 cores).

    44 min 10 s and, later, 38 min 13 s on 2026-12-24: the first on a slow machine,
    the second with the work cut by cost (:func:`~iasa.learning.runner.balance_units`)
    on a faster one (36-48 min before evaluations skipped their idle pilots). 300k
    steps is the least the "main job" issue allows (the README says what the
    copilots reach by then, and what longer runs add). The penalty method is the
    paper's, a copilot trained per lambda (:data:`QUICK_PENALTIES`). The conditioned
    copilot (one network for every lambda) is not in it: at 300k it returned less than
    the fixed-penalty copilots at every rate and 200 nowhere (docs/adaptive.md,
    sections 5 and 10; the 2026-12-22 quick run), so it could not show the paper's
    finding that the penalty reaches 200 at the lowest rate, and its evaluation at
    eight lambdas cost more than a lambda's copilots. The adaptive copilots use the
    default dual rule. Settings include Figure 3's (alpha 0.7, budget 50, target 0.7;
    lambda 5 is not trained: its panel is lambda 0.5's, the nearest trained, and says
    so); tolerance alpha 1 and budget 0, which are the pilot
    alone, are not trained. The cross-evaluation trains on the random pad with Reddy
    et al.'s three pilots, to compare with their diagonal.
    """
    seeds = (0, 1)
    return SweepConfig(
        name="quick",
        pilots=SIMULATED_PILOTS,
        settings={
            "tolerance": (0.3, 0.7),
            "budget": (50, 200),
            "penalty": QUICK_PENALTIES,
            "adaptive": (0.05, 0.7),
        },
        seeds=seeds,
        steps=300_000,
        eval_episodes=50,
        ddqn=DDQNConfig(),
        cross_eval=CrossEvalConfig(
            pilots=("sensor", "laggy", "noisy"), method="penalty", value=0.5, seeds=seeds
        ),
        eval_every=QUICK_EVAL_EVERY,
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


#: continuous-quick's settings per method, spread over the intervention-rate range; they
#: hold Figure 3's reference settings (tolerance 0.7, budget 50, penalty 5, target 0.7),
#: at which a sweep records positions (:meth:`SweepConfig.figure3_settings`), and the
#: targets the continuous-control
#: issue asks the adaptive copilot to meet (0.1, 0.3 and 0.5).
CONTINUOUS_QUICK_SETTINGS = {
    "tolerance": (0.3, 0.7),
    "penalty": (0.05, 0.5, 5.0),
    "budget": (50, 300),
    "adaptive": (0.1, 0.3, 0.5, 0.7),
}


def continuous_quick() -> SweepConfig:
    """Continuous actions: SAC copilots for the four simulated pilots, 350k steps (as the
    authors trained SAC), 2 seeds, 50 evaluation episodes, on the centre pad.

    Each method SAC trains (asked when the preset is built, so a method joins when
    the SAC trainer supports it) at the settings of :data:`CONTINUOUS_QUICK_SETTINGS`:
    with penalty, budget, adaptive and tolerance, 4 pilots x 11 settings x 2 seeds =
    88 copilots, 31M copilot-steps.

    Cost on 2 cores: about 9 hours of training, more than a working session, which is
    why trainings are snapshotted (a killed sweep resumes mid-way:
    :mod:`iasa.learning.snapshot`). Measured on 2026-12-22: about 480 copilot-steps/s
    per process (960 on the two), so 46 x 350k / 480 = 33,500 s for the busier process;
    evaluation (4,400 episodes) comes on top. The penalty, adaptive and tolerance
    copilots make one population of 72, the budget copilots (one input more) one of
    16; the sweep cuts them into units of 46, 26 and 16
    (:func:`~iasa.learning.runner.balance_units`), so one process trains 46 copilots
    and the other 26 and then 16 in about as long (kept whole, the population of 72
    would keep one core busy for about half as long again, the other idle for most of it).
    """
    settings = dict(CONTINUOUS_QUICK_SETTINGS)
    return SweepConfig(
        name="continuous-quick",
        pilots=SIMULATED_PILOTS,
        settings=settings,
        seeds=(0, 1),
        steps=350_000,
        eval_episodes=50,
        actions="continuous",
        sac=SACConfig(),
    )


def continuous_tiny() -> SweepConfig:
    """Seconds, continuous actions: for tests and for trying the pipeline (learns nothing).

    The sensor pilot at Figure 3's penalty and budget settings (so positions are
    recorded) and one more penalty, two seeds, 300 steps of SAC's tiny networks.
    """
    return SweepConfig(
        name="continuous-tiny",
        pilots=("sensor",),
        settings={"penalty": (0.5, 5.0), "budget": (50,)},
        seeds=(0, 1),
        steps=300,
        eval_episodes=2,
        actions="continuous",
        sac=SACConfig(hidden=(16, 16), batch_size=32, buffer_size=1000, learning_starts=100),
    )


PRESETS = {
    "paper": paper,
    "quick": quick,
    "tiny": tiny,
    "continuous-quick": continuous_quick,
    "continuous-tiny": continuous_tiny,
}


def preset(name: str) -> SweepConfig:
    check_choice("preset", name, PRESETS)
    return PRESETS[name]()
