"""Bad configs are refused in one line naming the file, the field, the value and what is allowed.

Each row is a sweep TOML snippet (or a dict, or command-line text) and a fragment of
the expected :class:`ConfigError`. Sweep files are checked in ``SweepConfig.from_toml``,
before ``run_sweep`` writes anything; a few rows go through ``iasa sweep`` to show that
the command exits with status 2, prints no traceback and leaves no folder behind.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import run_iasa

from iasa.errors import ConfigError
from iasa.experiments.presets import PRESETS
from iasa.experiments.sweep_config import ConditionedConfig, CrossEvalConfig, SweepConfig
from iasa.interventions import InterventionConfig, parse_penalty_range
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.options import check_count, check_executor, check_seed, parse_numbers, parse_seeds

BASE = {"pilots": '["sensor"]', "seeds": "[0]", "steps": "10"}
SETTINGS = "[settings]\npenalty = [1]"


def sweep_toml(snippet: str) -> str:
    """A small valid sweep with ``snippet``'s top-level keys replacing the base's and its
    tables added (``[settings]`` replacing the base's)."""
    top: list[str] = []
    tables: list[str] = []
    for line in snippet.strip().splitlines():
        (tables if tables or line.startswith("[") else top).append(line)
    given = {line.split("=")[0].strip() for line in top}
    base = [f"{key} = {value}" for key, value in BASE.items() if key not in given]
    settings = [] if "[settings]" in tables or "settings" in given else [SETTINGS]
    return "\n".join([*base, *top, *settings, *tables]) + "\n"


# (snippet, fragment of the message after "FILE: ")
BAD_SWEEP_FILES = [
    # the cases
    (
        "[ddqn]\nlearning_rate = inf",
        "ddqn.learning_rate: inf is not allowed; it must be a finite number > 0",
    ),
    ('[ddqn]\nhidden = "64"', "ddqn.hidden: '64' is not allowed; it must be a list"),
    ("seeds = [0.7]", "seeds: 0.7 is not allowed; it must be a whole number >= 0"),
    ("steps = true", "steps: True is not allowed; it must be a whole number >= 1"),
    (
        '[settings]\npenalty = ["abc"]',
        "settings.penalty: 'abc' is not allowed; it must be a finite",
    ),
    (
        '[ddqn]\nbatch_size = "big"',
        "ddqn.batch_size: 'big' is not allowed; it must be a whole number",
    ),
    (
        "[settings]\nbudget = [nan]",
        "settings.budget: nan is not allowed; it must be a finite number",
    ),
    ("steps = 300.5", "steps: 300.5 is not allowed; it must be a whole number >= 1"),
    # top level
    ("steps = 0", "steps: 0 is not allowed"),
    ("steps = -10", "steps: -10 is not allowed"),
    ("steps = 300.0", "steps: 300.0 is not allowed; it must be a whole number"),
    ('steps = "10"', "steps: '10' is not allowed"),
    ("eval_episodes = 0", "eval_episodes: 0 is not allowed"),
    ("eval_episodes = 2.5", "eval_episodes: 2.5 is not allowed"),
    ("eval_episodes = false", "eval_episodes: False is not allowed"),
    ('pad = "left"', "pad: 'left' is not allowed; choose one of 'center', 'random'"),
    ("pad = 1", "pad: 1 is not allowed"),
    ("name = 5", "name: 5 is not allowed; it must be a non-empty string"),
    ('name = ""', "name: '' is not allowed"),
    ('pilots = "sensor"', "pilots: 'sensor' is not allowed; it must be a list"),
    ("pilots = []", "pilots: [] is not allowed; it must be a list of at least one"),
    (
        'pilots = ["sensor", "sensor"]',
        "pilots: ['sensor', 'sensor'] is not allowed; it must be a list without repeats",
    ),
    ('pilots = ["pilot-x"]', "pilots: 'pilot-x' is not allowed; choose one of"),
    ("pilots = [1]", "pilots: 1 is not allowed"),
    ('pilots = [["sensor"]]', "pilots: ['sensor'] is not allowed"),
    ("seeds = []", "seeds: [] is not allowed"),
    ("seeds = [0, 0]", "(0 is repeated)"),
    ("seeds = [-1]", "seeds: -1 is not allowed"),
    ("seeds = [true]", "seeds: True is not allowed"),
    ("seeds = 3", "seeds: 3 is not allowed; it must be a list"),
    ('seeds = "0-3"', "seeds: '0-3' is not allowed; it must be a list"),
    ("seeds = [inf]", "seeds: inf is not allowed"),
    ('positions_for = "sensor"', "positions_for: 'sensor' is not allowed; it must be a list"),
    ('positions_for = ["pilot-x"]', "positions_for: 'pilot-x' is not allowed"),
    ("dual = 3", "dual: 3 is not allowed; choose one of"),
    ('dual = "pid"', "dual: 'pid' is not allowed without settings.adaptive"),
    ("colour = 1", "unknown sweep setting(s): colour; allowed: name, pilots"),
    # [settings]
    ("[settings]\nshouting = [1]", "settings: 'shouting' is not allowed; choose one of"),
    ("[settings]\npenalty = []", "settings.penalty: [] is not allowed"),
    ("[settings]\npenalty = 1", "settings.penalty: 1 is not allowed; it must be a list"),
    (
        "[settings]\npenalty = [1, 1.0]",
        "settings.penalty: [1, 1.0] is not allowed; it must be a list without repeats",
    ),
    ("[settings]\npenalty = [inf]", "settings.penalty: inf is not allowed"),
    (
        "[settings]\npenalty = [-1]",
        "settings.penalty: -1 is not allowed; it must be a finite number >= 0.0",
    ),
    ("[settings]\npenalty = [true]", "settings.penalty: True is not allowed"),
    ("[settings]\npenalty = [[1]]", "settings.penalty: [1] is not allowed"),
    (
        "[settings]\npenalty = {low = 1}",
        "settings.penalty: {'low': 1} is not allowed; it must be a list",
    ),
    (
        "[settings]\nbudget = [2.5]",
        "settings.budget: 2.5 is not allowed; it must be a whole number >= 0",
    ),
    ("[settings]\nbudget = [-25]", "settings.budget: -25 is not allowed"),
    (
        "[settings]\ntolerance = [1.5]",
        "settings.tolerance: 1.5 is not allowed; it must be a finite number in [0.0, 1.0]",
    ),
    ("[settings]\nadaptive = [-0.1]", "settings.adaptive: -0.1 is not allowed"),
    ("[settings]\nadaptive = [nan]", "settings.adaptive: nan is not allowed"),
    ("settings = [1]", "settings: [1] is not allowed; it must be a table"),
    ("settings = {}", "settings: {} is not allowed; it must be a table of one method or more"),
    # [ddqn]
    ("ddqn = 5", "ddqn: 5 is not allowed; it must be a table of settings"),
    ("[ddqn]\ncolour = 1", "unknown ddqn setting(s): colour"),
    (
        "[ddqn]\nlearning_rate = 0",
        "ddqn.learning_rate: 0 is not allowed; it must be a finite number > 0",
    ),
    ("[ddqn]\nlearning_rate = -1e-3", "ddqn.learning_rate: -0.001 is not allowed"),
    ("[ddqn]\nlearning_rate = nan", "ddqn.learning_rate: nan is not allowed"),
    ('[ddqn]\nlearning_rate = "1e-3"', "ddqn.learning_rate: '1e-3' is not allowed"),
    ("[ddqn]\nlearning_rate = true", "ddqn.learning_rate: True is not allowed"),
    (
        "[ddqn]\ngamma = nan",
        "ddqn.gamma: nan is not allowed; it must be a finite number in [0.0, 1.0]",
    ),
    ("[ddqn]\ngamma = 1.5", "ddqn.gamma: 1.5 is not allowed"),
    ("[ddqn]\ngamma = -inf", "ddqn.gamma: -inf is not allowed"),
    (
        "[ddqn]\nbuffer_size = 0",
        "ddqn.buffer_size: 0 is not allowed; it must be a whole number >= 1",
    ),
    (
        "[ddqn]\nbuffer_size = 5e4",
        "ddqn.buffer_size: 50000.0 is not allowed; it must be a whole number",
    ),
    ("[ddqn]\nbatch_size = true", "ddqn.batch_size: True is not allowed"),
    ("[ddqn]\nbatch_size = [32]", "ddqn.batch_size: [32] is not allowed"),
    (
        "[ddqn]\nlearning_starts = -1",
        "ddqn.learning_starts: -1 is not allowed; it must be a whole number >= 0",
    ),
    ("[ddqn]\ntrain_freq = 0", "ddqn.train_freq: 0 is not allowed"),
    ("[ddqn]\ntarget_update = 0", "ddqn.target_update: 0 is not allowed"),
    ("[ddqn]\ntarget_update = 1.5", "ddqn.target_update: 1.5 is not allowed"),
    ("[ddqn]\nexploration_fraction = 2", "ddqn.exploration_fraction: 2 is not allowed"),
    ("[ddqn]\nepsilon_start = nan", "ddqn.epsilon_start: nan is not allowed"),
    ("[ddqn]\nepsilon_end = -0.1", "ddqn.epsilon_end: -0.1 is not allowed"),
    (
        "[ddqn]\nmax_grad_norm = inf",
        "ddqn.max_grad_norm: inf is not allowed; it must be a finite number > 0",
    ),
    ("[ddqn]\nmax_grad_norm = 0", "ddqn.max_grad_norm: 0 is not allowed"),
    (
        "[ddqn]\ntolerance_exploration = 1",
        "ddqn.tolerance_exploration: 1 is not allowed; it must be true or false",
    ),
    ('[ddqn]\ntolerance_exploration = "yes"', "ddqn.tolerance_exploration: 'yes' is not allowed"),
    ("[ddqn]\ncheckpoint_window = -1", "ddqn.checkpoint_window: -1 is not allowed"),
    ("[ddqn]\ncheckpoint_window = 1.5", "ddqn.checkpoint_window: 1.5 is not allowed"),
    (
        '[ddqn]\nadaptive_checkpoint = "best"',
        "ddqn.adaptive_checkpoint: 'best' is not allowed; choose one of",
    ),
    ("[ddqn]\nadaptive_checkpoint = 1", "ddqn.adaptive_checkpoint: 1 is not allowed"),
    ("[ddqn]\nhidden = 64", "ddqn.hidden: 64 is not allowed; it must be a list"),
    ("[ddqn]\nhidden = []", "ddqn.hidden: [] is not allowed; it must be a list of at least one"),
    ("[ddqn]\nhidden = [0]", "ddqn.hidden: 0 is not allowed; it must be a whole number >= 1"),
    ("[ddqn]\nhidden = [64.5]", "ddqn.hidden: 64.5 is not allowed"),
    ("[ddqn]\nhidden = [64.0]", "ddqn.hidden: 64.0 is not allowed"),
    ("[ddqn]\nhidden = [true]", "ddqn.hidden: True is not allowed"),
    ('[ddqn]\nhidden = ["64"]', "ddqn.hidden: '64' is not allowed"),
    ("[ddqn]\nhidden = [[64]]", "ddqn.hidden: [64] is not allowed"),
    # [cross_eval]
    ("cross_eval = 1", "cross_eval: 1 is not allowed; it must be a table of settings"),
    ("[cross_eval]\nshade = 1", "unknown cross_eval setting(s): shade"),
    ("[cross_eval]\npilots = []", "cross_eval.pilots: [] is not allowed"),
    (
        '[cross_eval]\npilots = "sensor"',
        "cross_eval.pilots: 'sensor' is not allowed; it must be a list",
    ),
    ('[cross_eval]\npilots = ["pilot-x"]', "cross_eval.pilots: 'pilot-x' is not allowed"),
    ('[cross_eval]\nmethod = "x"', "cross_eval.method: 'x' is not allowed"),
    (
        "[cross_eval]\nvalue = nan",
        "cross_eval.value: nan is not allowed; it must be a finite number",
    ),
    (
        "[cross_eval]\nvalue = -1",
        "cross_eval.value: -1 is not allowed; it must be a finite number >= 0.0",
    ),
    ('[cross_eval]\nvalue = "a"', "cross_eval.value: 'a' is not allowed"),
    ("[cross_eval]\nvalue = true", "cross_eval.value: True is not allowed"),
    (
        '[cross_eval]\nmethod = "budget"\nvalue = 2.5',
        "cross_eval.value: 2.5 is not allowed; it must be a whole number",
    ),
    ('[cross_eval]\nmethod = "tolerance"\nvalue = 2', "cross_eval.value: 2 is not allowed"),
    ("[cross_eval]\nseeds = [0.5]", "cross_eval.seeds: 0.5 is not allowed"),
    ("[cross_eval]\nseeds = []", "cross_eval.seeds: [] is not allowed"),
    ("[cross_eval]\nseeds = [1, 1]", "cross_eval.seeds: [1, 1] is not allowed"),
    (
        'pad = "random"\n[settings]\npenalty = [0.5]\n'
        '[cross_eval]\npilots = ["sensor"]\nseeds = [0]',
        "cross_eval: run sensor__penalty-0.5__random__s0",
    ),
    # [conditioned]
    ("conditioned = []", "conditioned: [] is not allowed; it must be a table of settings"),
    ("[conditioned]\npenalties = [nan]", "conditioned.penalties: nan is not allowed"),
    ("[conditioned]\npenalties = 1", "conditioned.penalties: 1 is not allowed; it must be a list"),
    ("[conditioned]\npenalties = [1, 1]", "conditioned.penalties: [1, 1] is not allowed"),
    ("[conditioned]\ntarget_rates = [true]", "conditioned.target_rates: True is not allowed"),
    (
        "[conditioned]\ntarget_rates = [0.1]\ncalibration_episodes = 1.5",
        "conditioned.calibration_episodes: 1.5 is not allowed",
    ),
    (
        "[conditioned]\ntarget_rates = [0.1]\ncalibration_episodes = true",
        "conditioned.calibration_episodes: True is not allowed",
    ),
    (
        "[conditioned]\ntarget_rates = [0.1]\npenalty_range = [0.1]",
        "conditioned.penalty_range: [0.1] is not allowed; it must be a list of two numbers",
    ),
    (
        "[conditioned]\ntarget_rates = [0.1]\npenalty_range = [0.1, inf]",
        "conditioned.penalty_range: [0.1, inf] is not allowed",
    ),
    (
        '[conditioned]\ntarget_rates = [0.1]\npenalty_range = "0.1,10"',
        "conditioned.penalty_range: '0.1,10' is not allowed",
    ),
    (
        "[conditioned]\ntarget_rates = [0.1]\npenalty_range = [0.1, 1, 10]",
        "conditioned.penalty_range: [0.1, 1, 10] is not allowed",
    ),
]


@pytest.mark.parametrize(("snippet", "fragment"), BAD_SWEEP_FILES)
def test_a_bad_sweep_file_is_refused_naming_file_field_value_and_what_is_allowed(
    tmp_path: Path, snippet: str, fragment: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(sweep_toml(snippet))
    with pytest.raises(ConfigError) as raised:
        SweepConfig.from_toml(path)
    message = str(raised.value)
    assert message.startswith(f"{path}: ") and fragment in message
    assert "\n" not in message


def test_the_base_of_the_bad_sweep_files_is_valid(tmp_path: Path) -> None:
    path = tmp_path / "good.toml"
    path.write_text(sweep_toml(""))
    assert SweepConfig.from_toml(path).steps == 10


def new(kind: type) -> Any:
    """Build ``kind`` from a dict of keyword arguments (a config made in Python)."""
    return lambda data: kind(**data)


PENALTY = {"method": "penalty", "penalty": 0.5}
RUN = {"pilot": "sensor", "intervention": PENALTY}

# (what builds the config, its input, fragment of the message)
BAD_DICTS: list[tuple[Any, Any, str]] = [
    # a model sidecar's run (RunConfig.from_dict)
    (
        RunConfig.from_dict,
        {**RUN, "seed": 0.5},
        "seed: 0.5 is not allowed; it must be a whole number >= 0",
    ),
    (RunConfig.from_dict, {**RUN, "seed": True}, "seed: True is not allowed"),
    (RunConfig.from_dict, {**RUN, "steps": "10"}, "steps: '10' is not allowed"),
    (RunConfig.from_dict, {**RUN, "pad": 3}, "pad: 3 is not allowed"),
    (RunConfig.from_dict, {**RUN, "eval_every": -1}, "eval_every: -1 is not allowed"),
    (RunConfig.from_dict, {**RUN, "eval_every": 1.5}, "eval_every: 1.5 is not allowed"),
    (RunConfig.from_dict, {**RUN, "eval_episodes": 0}, "eval_episodes: 0 is not allowed"),
    (RunConfig.from_dict, {**RUN, "ddqn": {"hidden": "64"}}, "ddqn.hidden: '64' is not allowed"),
    (RunConfig.from_dict, {**RUN, "ddqn": 5}, "ddqn: 5 is not allowed; it must be a table"),
    (RunConfig.from_dict, {**RUN, "ddqn": {"lr": 1}}, "unknown ddqn setting(s): lr"),
    (
        RunConfig.from_dict,
        {**RUN, "intervention": "penalty"},
        "intervention: 'penalty' is not allowed",
    ),
    (
        RunConfig.from_dict,
        {**RUN, "intervention": {"method": "penalty", "penalty": "1"}},
        "intervention.penalty: '1' is not allowed; it must be a finite number >= 0.0",
    ),
    (
        RunConfig.from_dict,
        {**RUN, "intervention": {"penalty": 1}},
        "missing intervention setting(s): method",
    ),
    (RunConfig.from_dict, {**RUN, "colour": 1}, "unknown run setting(s): colour"),
    (RunConfig.from_dict, {"pilot": "sensor"}, "missing run setting(s): intervention"),
    (RunConfig.from_dict, [1, 2], "run: [1, 2] is not allowed; it must be a table"),
    (RunConfig.from_dict, {**RUN, "pilot_params": [1]}, "pilot_params: [1] is not allowed"),
    (
        RunConfig.from_dict,
        {**RUN, "pilot_params": {"p": 0.5}},
        "pilot_params: 'p' does not belong to pilot 'sensor'",
    ),
    (
        RunConfig.from_dict,
        {**RUN, "pilot_params": {"deadband": "x"}},
        "pilot_params.deadband: 'x' is not allowed",
    ),
    (
        RunConfig.from_dict,
        {**RUN, "pilot": "noisy", "pilot_params": {"mode": "loud"}},
        "pilot_params.mode: 'loud' is not allowed",
    ),
    (
        new(RunConfig),
        {"pilot": None, "intervention": None, "pilot_params": {"p": 1}},
        "pilot_params: {'p': 1} is not allowed; it must be left out when there is no pilot",
    ),
    (new(RunConfig), {"pilot": "sensor", "intervention": PENALTY}, "intervention: {'method'"),
    (
        new(RunConfig),
        {**RUN, "intervention": InterventionConfig(**PENALTY), "ddqn": {}},
        "ddqn: {} is not allowed; it must be a DDQNConfig",
    ),
    (
        new(RunConfig),
        {**RUN, "intervention": InterventionConfig(**PENALTY), "seed": np.float64(1.0)},
        "seed: np.float64(1.0) is not allowed",
    ),
    # an intervention from Python or a sidecar
    (
        InterventionConfig.from_dict,
        ["penalty"],
        "intervention: ['penalty'] is not allowed; it must be a table",
    ),
    (
        InterventionConfig.from_dict,
        {"method": "penalty", "penalty": 1, "rate": 2},
        "unknown intervention setting(s): rate",
    ),
    (new(InterventionConfig), {"method": 3}, "method: 3 is not allowed; choose one of"),
    (new(InterventionConfig), {"method": ["penalty"]}, "method: ['penalty'] is not allowed"),
    (
        new(InterventionConfig),
        {"method": "budget", "budget": math.inf},
        "budget: inf is not allowed",
    ),
    (new(InterventionConfig), {"method": "budget", "budget": True}, "budget: True is not allowed"),
    (
        new(InterventionConfig),
        {"method": "budget", "budget": 5, "exhausted_penalty": math.nan},
        "exhausted_penalty: nan is not allowed",
    ),
    (
        new(InterventionConfig),
        {"method": "adaptive", "target_rate": 0.1, "initial_penalty": math.inf},
        "initial_penalty: inf is not allowed",
    ),
    (
        new(InterventionConfig),
        {"method": "adaptive", "target_rate": 0.1, "dual_lr": 0.0},
        "dual_lr: 0.0 is not allowed; it must be a finite number > 0.0",
    ),
    (
        new(InterventionConfig),
        {"method": "adaptive", "target_rate": 0.1, "dual": 5},
        "dual: 5 is not allowed",
    ),
    (
        new(InterventionConfig),
        {"method": "penalty", "penalty_range": "0.1,1"},
        "penalty_range: '0.1,1' is not allowed",
    ),
    (
        new(InterventionConfig),
        {"method": "penalty", "penalty_range": (0.1, math.nan)},
        "penalty_range: (0.1, nan) is not allowed",
    ),
    # Double DQN settings from Python
    (new(DDQNConfig), {"hidden": (64, 64.0)}, "hidden: 64.0 is not allowed"),
    (new(DDQNConfig), {"hidden": "64"}, "hidden: '64' is not allowed"),
    (new(DDQNConfig), {"learning_rate": math.inf}, "learning_rate: inf is not allowed"),
    (
        new(DDQNConfig),
        {"batch_size": np.float32(32)},
        "batch_size: np.float32(32.0) is not allowed",
    ),
    (new(DDQNConfig), {"tolerance_exploration": 0}, "tolerance_exploration: 0 is not allowed"),
    # sweeps, their tables and dicts from Python
    (new(CrossEvalConfig), {"pilots": ("sensor",), "value": math.inf}, "value: inf is not allowed"),
    (
        new(ConditionedConfig),
        {"target_rates": (0.1,), "calibration_episodes": 0},
        "calibration_episodes: 0 is not allowed",
    ),
    (new(ConditionedConfig), {}, "penalties and target_rates: both empty"),
    (SweepConfig.from_dict, [1], "sweep: [1] is not allowed; it must be a table"),
    (
        new(SweepConfig),
        {
            "name": "x",
            "pilots": ("sensor",),
            "settings": {"penalty": (1,)},
            "seeds": (0,),
            "steps": 10,
            "ddqn": {},
        },
        "ddqn: {} is not allowed; it must be a DDQNConfig",
    ),
    (
        new(SweepConfig),
        {
            "name": "x",
            "pilots": ("sensor",),
            "settings": {"penalty": (1,)},
            "seeds": (0,),
            "steps": 10,
            "cross_eval": {},
        },
        "cross_eval: {} is not allowed; it must be a CrossEvalConfig or None",
    ),
]


@pytest.mark.parametrize(("build", "data", "fragment"), BAD_DICTS)
def test_a_bad_config_from_python_or_a_sidecar_is_refused_naming_field_and_value(
    build: Any, data: Any, fragment: str
) -> None:
    with pytest.raises(ConfigError) as raised:
        build(data)
    assert fragment in str(raised.value)


# (the option's value parsed or checked, fragment of the message)
BAD_OPTIONS: list[tuple[Any, str]] = [
    (
        lambda: parse_seeds("--seeds", "0-3,2"),
        "--seeds: '0-3,2' is not allowed; it must be a list of distinct seeds (2 is repeated)",
    ),
    (
        lambda: parse_seeds("--seeds", "-5"),
        "--seeds: '-5' is not allowed; it must be whole numbers >= 0",
    ),
    (lambda: parse_seeds("--seeds", "3-1"), "LOW <= HIGH"),
    (lambda: parse_seeds("--seeds", "0,,1"), "--seeds: '0,,1' is not allowed"),
    (lambda: parse_seeds("--seeds", "1.5"), "--seeds: '1.5' is not allowed"),
    (lambda: parse_seeds("--seeds", ""), "--seeds: '' is not allowed"),
    (
        lambda: parse_numbers("--penalty", "0.1,nan"),
        "--penalty: '0.1,nan' is not allowed; it must be finite numbers",
    ),
    (lambda: parse_numbers("--penalty", "inf"), "--penalty: 'inf' is not allowed"),
    (lambda: parse_numbers("--penalty", "1e400"), "--penalty: '1e400' is not allowed"),
    (lambda: parse_numbers("--penalty", "0.5,0.5"), "each given once"),
    (lambda: parse_numbers("--penalty", "0.1,"), "--penalty: '0.1,' is not allowed"),
    (lambda: parse_numbers("--penalty", "big"), "--penalty: 'big' is not allowed"),
    (
        lambda: parse_numbers("--budget", "2.5", whole=True),
        "--budget: '2.5' is not allowed; it must be whole numbers",
    ),
    (lambda: check_seed("--seed", -5), "--seed: -5 is not allowed; it must be a whole number >= 0"),
    (
        lambda: check_count("--workers", 0),
        "--workers: 0 is not allowed; it must be a whole number >= 1",
    ),
    (
        lambda: check_executor("sky"),
        "--executor: 'sky' is not allowed; choose one of 'local', 'ray'",
    ),
    (lambda: check_executor("local", "x"), "--address: 'x' is not allowed"),
    (lambda: parse_penalty_range("5,1"), "penalty_range: '5,1' is not allowed"),
]


@pytest.mark.parametrize(("parse", "fragment"), BAD_OPTIONS)
def test_a_bad_option_value_is_refused_naming_the_option(parse: Any, fragment: str) -> None:
    with pytest.raises(ConfigError) as raised:
        parse()
    assert fragment in str(raised.value)


def test_good_option_text_gives_the_values() -> None:
    assert parse_seeds("--seeds", "0-3, 7") == [0, 1, 2, 3, 7]
    assert parse_numbers("--budget", "25,50.0", whole=True) == [25, 50]
    assert parse_numbers("--penalty", "0.05,1e-1") == [0.05, 0.1]
    assert parse_numbers("--penalty", None) == [None]
    assert check_seed("--seed", 0) == 0 and check_count("--steps", 1) == 1
    check_executor("ray", "auto")
    assert parse_penalty_range("0.1,10") == (0.1, 10.0)


def test_valid_configs_are_unchanged_by_the_checks() -> None:
    for make in PRESETS.values():
        config = make()
        assert SweepConfig.from_dict(config.to_dict()) == config
    for path in sorted(Path(__file__).parents[1].glob("experiments/*.toml")):
        config = SweepConfig.from_toml(path)
        assert SweepConfig.from_dict(config.to_dict()) == config
    run = RunConfig(
        pilot="noisy",
        intervention=InterventionConfig("budget", budget=np.float64(25.0)),
        seed=np.int64(3),
        pilot_params={"p": 0.2, "mode": "burst", "base": "heuristic"},
        ddqn=DDQNConfig(hidden=[8, np.int64(8)], learning_rate=np.float32(0.5)),
    )
    assert type(run.seed) is int and run.intervention.budget == 25 and run.ddqn.hidden == (8, 8)
    assert type(run.ddqn.learning_rate) is float
    assert RunConfig.from_dict(run.to_dict()) == run


CLI_ROWS = [
    ("steps = 300.5", "steps: 300.5 is not allowed"),
    ("[ddqn]\nlearning_rate = inf", "ddqn.learning_rate: inf is not allowed"),
    (
        'pad = "random"\n[cross_eval]\npilots = ["sensor"]\nvalue = 1\nseeds = [0]',
        "cross_eval: run",
    ),
]


@pytest.mark.parametrize(("snippet", "fragment"), CLI_ROWS)
def test_iasa_sweep_refuses_a_bad_file_before_writing_anything(
    tmp_path: Path, snippet: str, fragment: str
) -> None:
    (tmp_path / "bad.toml").write_text(sweep_toml(snippet))
    done = run_iasa("sweep", "--config", "bad.toml", "--out", "out", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert f"error: bad.toml: {fragment}" in done.stderr
    assert "Traceback" not in done.stderr + done.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]  # no out folder
