"""The ``iasa`` command line."""

from __future__ import annotations

import itertools
import os
import sys
from typing import Annotated

import typer
from rich.table import Table

from iasa import __version__
from iasa.console import (
    USER_ERROR,
    Interrupted,
    click_errors,
    console,
    handle_interrupts,
    print_error,
    print_interrupted,
    usage_line,
)
from iasa.errors import ConfigError, check_choice
from iasa.interventions import (
    InterventionConfig,
    parse_penalty_range,
    parse_piece_ranges,
    piece_ranges,
)
from iasa.options import (
    check_executor,
    check_seed,
    parse_numbers,
    parse_seeds,
    parse_widths,
    snapshot_period,
)
from iasa.progress import TrainingProgress
from iasa.schema import METHODS, OUTCOMES, SNAPSHOT_EVERY
from iasa.seeding import CALIBRATION_EPISODES

app = typer.Typer(
    help="Intervention-Aware Shared Autonomy: copilots that assist a pilot on Lunar Lander.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

ExecutorOpt = Annotated[str, typer.Option(help="local (process pool) or ray.")]
AddressOpt = Annotated[str | None, typer.Option(help="Address of an existing Ray cluster.")]
PilotOpt = Annotated[
    str,
    typer.Option(
        help="optimal, heuristic, noop, laggy, noisy or sensor, with parameters if wanted: "
        "noisy:p=0.25, noisy:mode=burst, laggy:p=0.5, sensor:deadband=0.2; or bc:PATH, a "
        "pilot cloned from sessions (iasa train-pilot --from-sessions)."
    ),
]
SnapshotOpt = Annotated[
    float,
    typer.Option(
        help="Seconds of training between snapshots that a killed run resumes from (0: none)."
    ),
]
PadOpt = Annotated[str, typer.Option(help="Landing pad: center or random.")]
MethodOpt = Annotated[str, typer.Option(help="tolerance, budget, penalty or adaptive.")]
AlphaOpt = Annotated[float | None, typer.Option(help="Tolerance in [0, 1] (tolerance method).")]
BudgetOpt = Annotated[int | None, typer.Option(help="Interventions per episode (budget method).")]
PenaltyOpt = Annotated[float | None, typer.Option(help="Cost per intervention (penalty method).")]
TargetOpt = Annotated[float | None, typer.Option(help="Target intervention rate (adaptive).")]
DualLrOpt = Annotated[float | None, typer.Option(help="Dual step size (adaptive, default 0.01).")]
InitialOpt = Annotated[float | None, typer.Option(help="Starting lambda (adaptive, default 1).")]
ExhaustedOpt = Annotated[
    float | None, typer.Option(help="Cost of an attempt once the budget is spent (default 1).")
]
ActionsOpt = Annotated[
    str,
    typer.Option(
        help="discrete (six actions, Double DQN copilots) or continuous (\\[main, lateral, "
        "gate], SAC copilots; pilots heuristic, noop, sensor, laggy or noisy)."
    ),
]
DualOpt = Annotated[
    str | None,
    typer.Option(help="How the adaptive lambda moves: paper, greedy, window or pid (see README)."),
]


def intervention_config(
    method: str,
    alpha: float | None = None,
    budget: int | None = None,
    penalty: float | None = None,
    target_rate: float | None = None,
    dual_lr: float | None = None,
    initial_penalty: float | None = None,
    exhausted_penalty: float | None = None,
    dual: str | None = None,
    penalty_range: tuple[float, float] | None = None,
    relabel: bool | None = None,
    normalise: bool | None = None,
    decompose: bool | None = None,
    relabel_pilot: bool | None = None,
) -> InterventionConfig:
    """The validated method configuration from command-line options."""
    return InterventionConfig(
        method=method,
        alpha=alpha,
        budget=budget,
        penalty=penalty,
        target_rate=target_rate,
        dual_lr=dual_lr,
        initial_penalty=initial_penalty,
        exhausted_penalty=exhausted_penalty,
        dual=dual,
        penalty_range=penalty_range,
        relabel=relabel,
        normalise=normalise,
        decompose=decompose,
        relabel_pilot=relabel_pilot,
    )


def print_summary(title: str, rows: list[tuple[str, dict[str, float]]]) -> None:
    """A table of episode summaries, one row per run."""
    table = Table(title=title)
    columns = ("run", "episodes", "return", "penalised return", "interventions")
    for column in (*columns, "success", "off pad", "crash", "timeout"):
        table.add_column(column, justify="left" if column == "run" else "right")
    for name, s in rows:
        table.add_row(
            name,
            f"{s['episodes']:.0f}",
            f"{s['return']:.1f}",
            f"{s['penalised_return']:.1f}",
            f"{s['intervention_rate']:.1%}",
            *(f"{s[outcome]:.0%}" for outcome in OUTCOMES),
        )
    console.print(table)


@app.command()
def rollout(
    pilot: PilotOpt = "sensor",
    copilot: Annotated[
        str, typer.Option(help="none (the pilot alone) or heuristic (a scripted copilot).")
    ] = "none",
    method: MethodOpt = "penalty",
    alpha: AlphaOpt = None,
    budget: BudgetOpt = None,
    penalty: PenaltyOpt = None,
    target_rate: TargetOpt = None,
    dual_lr: DualLrOpt = None,
    initial_penalty: InitialOpt = None,
    exhausted_penalty: ExhaustedOpt = None,
    pad: PadOpt = "center",
    episodes: Annotated[int, typer.Option(help="Number of episodes.", min=1)] = 20,
    seed: Annotated[int, typer.Option(help="Episode k is reset with seed + k.")] = 0,
    envs: Annotated[int, typer.Option(help="Environments stepped side by side.", min=1)] = 8,
    actions: ActionsOpt = "discrete",
) -> None:
    """Fly a pilot alone or with a scripted copilot and print return, interventions, outcomes."""
    from iasa.continuous_env import ContinuousCopilotBatch
    from iasa.copilot_env import CopilotBatch
    from iasa.lander import observation_size
    from iasa.learning.config import ACTION_KINDS
    from iasa.pilots import heuristic_commands, heuristic_policy
    from iasa.rollout import (
        gate_closed,
        pilot_alone,
        run_episodes,
        scripted_continuous_copilot,
        scripted_copilot,
        summarize,
    )

    check_choice("--actions", actions, ACTION_KINDS)
    check_choice("copilot", copilot, ("none", "heuristic"))
    seed = check_seed("--seed", seed)
    continuous = actions == "continuous"
    if copilot == "none":
        config = InterventionConfig.pilot_alone()
        policy = gate_closed if continuous else pilot_alone
    else:
        config = intervention_config(
            method, alpha, budget, penalty, target_rate, dual_lr, initial_penalty, exhausted_penalty
        )
        tolerance = config.alpha if method == "tolerance" else None
        if continuous:
            policy = scripted_continuous_copilot(
                heuristic_commands, observation_size(pad), tolerance, seed
            )
        else:
            policy = scripted_copilot(heuristic_policy, observation_size(pad), tolerance)
    batch_class = ContinuousCopilotBatch if continuous else CopilotBatch
    batch = batch_class(min(envs, episodes), pilot, config, pad=pad)
    result = run_episodes(batch, policy, episodes, seed)
    name = f"{pilot} alone" if copilot == "none" else f"{pilot} + {copilot} ({config.method})"
    print_summary(
        f"rollout, {actions} actions, pad={pad}, seeds {seed}..{seed + episodes - 1}",
        [(name, summarize(result.episodes))],
    )


DDQN_FIELDS = ("batch_size", "buffer_size", "learning_starts", "target_update", "learning_rate")
#: train's learner options that SAC copilots (--actions continuous) take too
SAC_FIELDS = ("hidden", "batch_size", "buffer_size", "learning_starts", "learning_rate")
#: train's options for Double DQN copilots only
DDQN_ONLY = ("target_update", "checkpoint", "checkpoint_window", "adaptive_checkpoint")


@app.command()
def train(
    ctx: typer.Context,
    pilot: PilotOpt = "laggy",
    actions: ActionsOpt = "discrete",
    method: MethodOpt = "penalty",
    alpha: Annotated[str | None, typer.Option(help="Tolerance value(s), e.g. 0.3,0.7.")] = None,
    budget: Annotated[str | None, typer.Option(help="Budget value(s), e.g. 25,50.")] = None,
    penalty: Annotated[str | None, typer.Option(help="Penalty value(s), e.g. 0.05,0.5.")] = None,
    penalty_range: Annotated[
        str | None,
        typer.Option(
            help="LOW,HIGH: one copilot conditioned on the penalty, for every lambda in the "
            "range (penalty method; lambda drawn log-uniformly per training episode). "
            "0.1,30 is the range we recommend for one copilot: target rates 0.05-0.5 were in "
            "reach for each simulated pilot measured (docs/adaptive.md, section 17); three "
            "copilots on 0.03,1 and 0.45,6.7 and 3,30 joined by iasa combine return more "
            "(section 19)."
        ),
    ] = None,
    pieces: Annotated[
        int | None,
        typer.Option(
            help="With --penalty-range: cut the range into this many pieces of equal width in "
            "log lambda, train one conditioned copilot per piece and seed, and join each "
            "seed's pieces into one copilot (as iasa combine does; docs/adaptive.md, "
            "section 18)."
        ),
    ] = None,
    piece_range: Annotated[
        list[str] | None,
        typer.Option(
            help="LOW,HIGH, given two or more times (instead of --penalty-range): one "
            "conditioned copilot per range and seed, ranges adjoining or overlapping, each "
            "seed's joined into one copilot; the recommended dial is --piece-range 0.03,1 "
            "--piece-range 0.45,6.7 --piece-range 3,30 (docs/adaptive.md, section 19)."
        ),
    ] = None,
    relabel: Annotated[
        bool,
        typer.Option(
            "--relabel",
            help="With --penalty-range: learn each sampled transition at a lambda drawn "
            "afresh from the range, not only the one it was flown at.",
        ),
    ] = False,
    normalise: Annotated[
        bool,
        typer.Option(
            "--normalise",
            help="With --penalty-range: learn the reward divided by 1 + lambda, so that the "
            "values of every level are of one size.",
        ),
    ] = False,
    decompose: Annotated[
        bool,
        typer.Option(
            "--decompose",
            help="With --penalty-range: learn the task's values and the interventions' "
            "apart (two value heads) and act on Q_task - lambda * Q_charged.",
        ),
    ] = False,
    relabel_pilot: Annotated[
        bool,
        typer.Option(
            "--relabel-pilot",
            help="Learn each sampled transition as if the pilot had proposed a random "
            "action (its charge recomputed), so the copilot also knows pilots it was not "
            "trained with, e.g. after a noop pilot (not budget; discrete only).",
        ),
    ] = False,
    target_rate: Annotated[str | None, typer.Option(help="Target rate(s), e.g. 0.1,0.3.")] = None,
    dual: DualOpt = None,
    dual_lr: DualLrOpt = None,
    initial_penalty: InitialOpt = None,
    exhausted_penalty: ExhaustedOpt = None,
    pad: PadOpt = "center",
    seeds: Annotated[str, typer.Option(help="Seeds, e.g. 0-31 or 0,4,9.")] = "0",
    steps: Annotated[int, typer.Option(help="Environment steps per copilot.", min=1)] = 500_000,
    out: Annotated[str, typer.Option(help="Output folder (one subfolder per copilot).")] = "runs",
    workers: Annotated[int, typer.Option(help="Processes (cores) to use.", min=1)] = 2,
    batch_size: Annotated[int, typer.Option(help="Transitions per update.")] = 32,
    buffer_size: Annotated[int, typer.Option(help="Replay capacity per copilot.")] = 50_000,
    learning_starts: Annotated[int, typer.Option(help="Steps before the first update.")] = 1_000,
    target_update: Annotated[int, typer.Option(help="Steps between target copies.")] = 1_500,
    learning_rate: Annotated[float, typer.Option(help="Adam step size.")] = 1e-3,
    hidden: Annotated[
        str | None,
        typer.Option(help="Hidden layer widths, e.g. 64,64 (default: 64,64; continuous 128,128)."),
    ] = None,
    checkpoint: Annotated[
        str,
        typer.Option(
            help="Which weights to keep: evaluation (best of greedy held-out evaluations every "
            "10k steps), training-mean (best mean of --checkpoint-window training episodes) or "
            "final. Adaptive copilots: see --adaptive-checkpoint."
        ),
    ] = "evaluation",
    checkpoint_window: Annotated[
        int,
        typer.Option(help="training-mean: the window of training episodes (0: the final weights)."),
    ] = 100,
    adaptive_checkpoint: Annotated[
        str,
        typer.Option(
            help="How adaptive copilots keep their weights: evaluation, within, band or final "
            "(see docs/adaptive.md)."
        ),
    ] = "evaluation",
    eval_every: Annotated[
        int,
        typer.Option(
            help="Steps between the greedy held-out evaluations that keep the weights under "
            "the evaluation rule (0: every 10k).",
            min=0,
        ),
    ] = 0,
    tensorboard: Annotated[bool, typer.Option(help="Write TensorBoard scalars.")] = True,
    overwrite: Annotated[
        bool, typer.Option(help="Retrain runs already trained in OUT and replace them.")
    ] = False,
    score_episodes: Annotated[
        int,
        typer.Option(
            help="Greedy evaluation episodes of each saved model, printed after training "
            "(0: none).",
            min=0,
        ),
    ] = 10,
    executor: ExecutorOpt = "local",
    address: AddressOpt = None,
    snapshot_every: SnapshotOpt = SNAPSHOT_EVERY,
) -> None:
    """Train copilots: every seed x every value of the method's parameter, at once.

    Runs already trained in OUT are kept (run the same command again to resume); a
    killed training resumes from its last snapshot (every 10 minutes by default).
    With --actions continuous they are SAC copilots on the continuous lander (any method,
    --penalty-range too); --batch-size, --buffer-size, --learning-starts,
    --learning-rate and --hidden then set SAC's settings, whose defaults are SAC's own.
    """
    from iasa.learning.config import ACTION_KINDS, DDQNConfig, RunConfig
    from iasa.learning.runner import train_runs
    from iasa.learning.sac_config import SACConfig

    check_choice("--actions", actions, ACTION_KINDS)
    check_executor(executor, address)
    every = snapshot_period(snapshot_every)
    values = {"alpha": alpha, "budget": budget, "penalty": penalty, "target_rate": target_rate}
    check_choice("method", method, METHODS)
    from iasa.interventions import MAIN_PARAMETER

    main_name = MAIN_PARAMETER[method]
    ranged = {"penalty-range": penalty_range, "piece-range": " ".join(piece_range or []) or None}
    for option, text in ranged.items():
        if text is not None and method != "penalty":
            raise ConfigError(
                f"{option}: {text!r} does not belong to method {method!r}; "
                "only penalty copilots can be conditioned"
            )
        if text is not None and penalty is not None:
            raise ConfigError(
                f"penalty: {penalty!r} cannot be given with --{option}; a conditioned "
                "copilot is flown at a penalty chosen when it is evaluated or played"
            )
    for name, text in values.items():
        if text is not None and name != main_name:
            raise ConfigError(
                f"{name}: {text!r} does not belong to method {method!r}; "
                f"its parameter is {main_name}"
            )
    if actions == "discrete":
        from iasa.learning.checkpoint import check_evaluation_period

        adaptive = method == "adaptive"
        flag = "--adaptive-checkpoint" if adaptive else "--checkpoint"
        kept_by = adaptive_checkpoint if adaptive else checkpoint
        check_evaluation_period("--eval-every", eval_every, {flag: kept_by})
    widths = {} if hidden is None else {"hidden": parse_widths("--hidden", hidden)}
    learner = {"ddqn": DDQNConfig(), "sac": SACConfig()}
    if actions == "continuous":
        given = {n for n in ctx.params if ctx.get_parameter_source(n).name == "COMMANDLINE"}
        if not_used := sorted(set(DDQN_ONLY) & given):
            names = ", ".join(f"--{n.replace('_', '-')}" for n in not_used)
            raise ConfigError(
                f"{names}: Double DQN settings, not used with --actions continuous "
                "(SAC copilots); leave them out"
            )
        chosen = {name: ctx.params[name] for name in SAC_FIELDS if name in given}
        learner["sac"] = SACConfig(**{**chosen, **widths})
    else:
        learner["ddqn"] = DDQNConfig(
            batch_size=batch_size,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            target_update=target_update,
            learning_rate=learning_rate,
            checkpoint=checkpoint,
            checkpoint_window=checkpoint_window,
            adaptive_checkpoint=adaptive_checkpoint,
            **widths,
        )
    runs = []
    seed_list = parse_seeds("--seeds", seeds)
    conditioned = parse_penalty_range(penalty_range) if penalty_range is not None else None
    if pieces is not None and conditioned is None:
        raise ConfigError(f"pieces: {pieces} needs --penalty-range LOW,HIGH, the range to cut")
    ranges = [conditioned] if pieces is None else piece_ranges(conditioned, pieces)
    if piece_range:
        if conditioned is not None:
            raise ConfigError(
                "piece_range: cannot be given with --penalty-range or --pieces; the pieces' "
                "ranges make the whole"
            )
        ranges = parse_piece_ranges(piece_range)
        conditioned = (ranges[0][0], ranges[-1][1])  # each piece reaches beyond the last
    option = f"--{main_name.replace('_', '-')}"
    whole = method == "budget"
    settings = [None] if conditioned else parse_numbers(option, values[main_name], whole)
    for value, piece in itertools.product(settings, ranges):
        config = intervention_config(
            method,
            **({} if conditioned else {main_name: value}),
            dual_lr=dual_lr,
            initial_penalty=initial_penalty,
            exhausted_penalty=exhausted_penalty,
            dual=dual,
            penalty_range=piece,
            relabel=relabel or None,
            normalise=normalise or None,
            decompose=decompose or None,
            relabel_pilot=relabel_pilot or None,
        )
        runs += [
            RunConfig(
                pilot=pilot,
                intervention=config,
                seed=seed,
                steps=steps,
                pad=pad,
                actions=actions,
                eval_every=eval_every,
                **learner,
            )
            for seed in seed_list
        ]
    kind = " (SAC, continuous actions)" if actions == "continuous" else ""
    console.print(f"training {len(runs)} copilot(s){kind} x {steps} steps -> {out}")
    with TrainingProgress(len(runs) * steps, f"{pilot}/{method}") as bar:
        results = train_runs(
            runs,
            out,
            workers,
            bar.update,
            tensorboard,
            executor=executor,
            address=address,
            log=console.print,
            overwrite=overwrite,
            snapshot_every=every,
        )
    trained = [r for r in results if not r.reloaded]
    if trained:
        seconds = max(r.seconds for r in trained)
        console.print(
            f"done: {len(trained) * steps / seconds:,.0f} aggregate steps/s over the slowest unit"
        )
    show_training_summary(results, out, score_episodes)
    if pieces is not None:
        join_pieces(results, out, f"{pieces}pieces")  # the cut follows from the count
    elif piece_range:
        join_pieces(results, out, "pieces-" + "-".join(f"{a:g}to{b:g}" for a, b in ranges))


def join_pieces(results: list, out: str, cut: str) -> None:
    """Each seed's pieces (``--pieces``, ``--piece-range``) saved joined as one copilot
    under ``out``, named as the whole with ``cut`` after its setting."""
    from pathlib import Path

    from iasa.learning.config import RunConfig
    from iasa.models import load_model, pieced_meta, save_pieced

    by_seed: dict[int, list] = {}
    for result in results:
        by_seed.setdefault(result.run.seed, []).append(load_model(Path(out) / result.run.name))
    for seed, models in sorted(by_seed.items()):
        whole = RunConfig.from_dict(pieced_meta(models)["run"])
        setting = whole.intervention.label
        name = whole.name.replace(f"__{setting}__", f"__{setting}-{cut}__", 1)
        folder = save_pieced(Path(out) / name, models)
        console.print(f"joined {len(models)} pieces of seed {seed}: {folder}")


def show_training_summary(results: list, out: str, score_episodes: int) -> None:
    """Two tables: the last 100 training episodes, and the weights saved (kept checkpoint).

    Training episodes explore and mix weights over time; the saved weights
    are the checkpoint a rule kept, scored greedily on evaluation episodes.
    """
    from pathlib import Path

    from iasa.calibration import at_penalty
    from iasa.evaluation import evaluate_models
    from iasa.models import load_model
    from iasa.rollout import summarize

    rows = [
        (r.run.name, {**summarize(r.curve.tail(100)), "episodes": float(len(r.curve))})
        for r in results
    ]
    print_summary("training: the last 100 training episodes (exploring, weights of the time)", rows)
    if score_episodes == 0:
        return
    models = []
    for result in results:
        model = load_model(Path(out) / result.run.name)
        if model.conditioned:  # flown at its range's geometric middle
            model = at_penalty(model, result.run.intervention.parameter)
        models.append(model)
    episodes = evaluate_models(models, score_episodes).episodes
    rows = []
    for result, model in zip(results, models, strict=True):
        table = episodes[episodes["model"] == str(model.path)]
        kept = f"{result.checkpoint} @ {result.checkpoint_step:,}"
        rows.append((f"{result.run.name} ({kept})", summarize(table)))
    print_summary(
        f"saved weights (kept checkpoint @ step): greedy, {score_episodes} evaluation episodes",
        rows,
    )


@app.command()
def evaluate(
    models: Annotated[
        list[str], typer.Argument(help="Model folders, or 'none' for the pilot alone.")
    ],
    episodes: Annotated[int, typer.Option(help="Greedy episodes per copilot.", min=1)] = 100,
    pilot: Annotated[
        str | None,
        typer.Option(
            help="Fly with this pilot (name or spec, e.g. noisy:p=0.25) instead of each model's."
        ),
    ] = None,
    pad: Annotated[
        str | None,
        typer.Option(
            help="Landing pad: center or random. Models fly on their own pad (a model is "
            "refused on another); the pilot alone on this one (default center)."
        ),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="First episode seed (default 1000000).")] = None,
    out: Annotated[
        str | None, typer.Option(help="Write the episode table here (.csv or .parquet).")
    ] = None,
    penalty: Annotated[
        float | None, typer.Option(help="Fly conditioned copilots at this lambda.")
    ] = None,
    target_rate: Annotated[
        float | None,
        typer.Option(
            help="Calibrate each conditioned copilot's lambda to this greedy intervention rate "
            "on held-out episodes, then evaluate."
        ),
    ] = None,
    calibration_episodes: Annotated[
        int, typer.Option(help="Held-out episodes per lambda tried when calibrating.", min=1)
    ] = CALIBRATION_EPISODES,
) -> None:
    """Evaluate copilots greedily and print a summary over seeds with 95% bootstrap CIs.

    A copilot conditioned on the penalty needs --penalty or --target-rate.
    """
    import pandas as pd

    from iasa.evaluation import evaluate_models, evaluate_pilot_alone, summarize_over_seeds
    from iasa.io import check_writable_file
    from iasa.lander import PAD_MODES
    from iasa.models import load_model
    from iasa.seeding import EVAL_SEED

    if out is not None:  # refuse a bad or unwritable file before spending time evaluating
        table_format(out)
        check_writable_file(out)
    if pad is not None:
        check_choice("pad", pad, PAD_MODES)
    if penalty is not None and target_rate is not None:
        raise ConfigError("penalty and target-rate: give one of them, not both")
    seed = EVAL_SEED if seed is None else check_seed("--seed", seed)
    paths = [m for m in models if m != "none"]
    if "none" in models and pilot is None:
        raise ConfigError("pilot: missing; 'none' (the pilot alone) needs --pilot")
    loaded = [load_model(path) for path in paths]
    folders = [model.path.resolve() for model in loaded]
    for model, folder in zip(loaded, folders, strict=True):
        if folders.count(folder) > 1:  # the same episodes twice would count as two seeds
            raise ConfigError(f"models: {model.path} is given twice; give each model once")
    for model in loaded:
        if pad is not None and model.run.pad != pad:
            raise ConfigError(
                f"pad: {pad!r} does not fit model {model.path}, trained on the {model.run.pad} "
                "pad (its observation differs); leave out --pad to fly each model on its own"
            )
    kinds = sorted({model.actions for model in loaded})
    if len(kinds) > 1:  # their summaries would share rows (the tables have no action column)
        raise ConfigError(
            "models: discrete- and continuous-action copilots given together; "
            "evaluate each kind in its own command"
        )
    tables = []
    if "none" in models:  # the pilot alone flies the models' lander
        alone = evaluate_pilot_alone(
            pilot, pad or "center", episodes, seed, actions=kinds[0] if kinds else "discrete"
        )
        tables.append(alone.episodes)
    if loaded:
        if penalty is not None or target_rate is not None:
            loaded = [deploy(m, penalty, target_rate, calibration_episodes, pilot) for m in loaded]
        tables.append(evaluate_models(loaded, episodes, seed, pilot).episodes)
    table = pd.concat(tables, ignore_index=True)
    if out is not None:
        write_table(table, out)
        console.print(f"wrote {len(table)} episodes to {out}")
    show_summary(summarize_over_seeds(table))


def deploy(model, penalty: float | None, target_rate: float | None, episodes: int, pilot):
    """A conditioned model at ``penalty``, or calibrated to ``target_rate`` (printed)."""
    from iasa.calibration import at_penalty, calibrate, deploy_calibrated

    if target_rate is None:
        return at_penalty(model, penalty)
    found = calibrate(model, target_rate, episodes, pilot=pilot)
    low, high = model.run.intervention.penalty_range
    reach = (
        ""
        if abs(found.rate - target_rate) <= 0.02
        else f"; out of reach for lambda in [{low:g}, {high:g}]"
    )
    deployed = deploy_calibrated(model, found)
    piece = ""
    if model.pieces:  # which piece flies it
        piece_low, piece_high = deployed.run.intervention.penalty_range
        piece = f"; piece {deployed.meta['piece']}, lambda {piece_low:g}-{piece_high:g}"
    console.print(
        f"{model.path}: lambda {found.penalty:.4g} for target rate {target_rate:g} "
        f"(held-out rate {found.rate:.3f}; {len(found.tried)} lambdas tried{reach}{piece})"
    )
    return deployed


def table_format(path: str) -> str:
    """``parquet`` or ``csv``, from the file's suffix; anything else is refused."""
    for suffix in ("parquet", "csv"):
        if path.endswith(f".{suffix}"):
            return suffix
    raise ConfigError(f"out: {path!r} is not allowed; end it in .csv or .parquet")


def write_table(table, path: str) -> None:
    """Write a table atomically as CSV or Parquet, by the file's suffix."""
    from iasa.io import write_atomic

    if table_format(path) == "parquet":
        write_atomic(path, lambda tmp: table.to_parquet(tmp, index=False))
    else:
        write_atomic(path, lambda tmp: table.to_csv(tmp, index=False))


def show_summary(summary) -> None:
    """Print a summary over seeds with CIs."""
    table = Table(title="evaluation: mean over seeds [95% bootstrap CI]")
    for column in (
        "pilot",
        "copilot",
        "seeds",
        "return",
        "return IQM",
        "interventions",
        "success",
        "off pad",
        "crash",
        "timeout",
    ):
        table.add_column(column)
    for _, row in summary.iterrows():
        copilot = (
            "none"
            if row["method"] == "none"
            else (f"{row['trained_pilot']}/{row['method']} {row['parameter']}={row['value']:g}")
        )

        def ci(m: str, fmt: str, row=row) -> str:
            return f"{row[m]:{fmt}} [{row[m + '_low']:{fmt}}, {row[m + '_high']:{fmt}}]"

        table.add_row(
            row["pilot"],
            copilot,
            str(row["seeds"]),
            ci("return", ".1f"),
            ci("return_iqm", ".1f"),
            ci("intervention_rate", ".1%"),
            ci("success", ".0%"),
            f"{row['off_pad']:.0%}",
            f"{row['crash']:.0%}",
            f"{row['timeout']:.0%}",
        )
    console.print(table)


@app.command("train-pilot")
def train_pilot(
    ctx: typer.Context,
    pad: PadOpt = "center",
    seeds: Annotated[str, typer.Option(help="Seeds to train; the best is kept.")] = "0-7",
    steps: Annotated[int, typer.Option(help="Environment steps per pilot.", min=1)] = 500_000,
    eval_every: Annotated[int, typer.Option(help="Steps between checkpoint evaluations.")] = 25_000,
    eval_episodes: Annotated[int, typer.Option(help="Episodes per checkpoint evaluation.")] = 20,
    out: Annotated[
        str | None,
        typer.Option(
            help="Output folder; the best pilot goes to OUT/best (default runs/pilot); "
            "a clone is the model folder OUT itself (default runs/clone)."
        ),
    ] = None,
    workers: Annotated[int, typer.Option(help="Processes (cores) to use.", min=1)] = 2,
    from_sessions: Annotated[
        list[str] | None,
        typer.Option(
            "--from-sessions",
            help="Clone a person instead: their solo episodes in these session folders or "
            "Minari datasets (repeat the option or separate by commas); fly the clone as "
            "--pilot bc:OUT.",
        ),
    ] = None,
    max_epochs: Annotated[
        int, typer.Option(help="Clone: most epochs (early stopping ends sooner).", min=1)
    ] = 300,
    assisted: Annotated[
        bool,
        typer.Option(
            "--assisted",
            help="Clone: learn from assisted episodes too (the person's own keys at every "
            "step while a copilot flew with them: the states it leads them into).",
        ),
    ] = False,
    actions: Annotated[
        str,
        typer.Option(
            help="discrete (Double DQN, six actions) or continuous (SAC, [main, lateral] "
            "commands: the continuous optimal pilot; seeds train at once in one process)."
        ),
    ] = "discrete",
) -> None:
    """Train the optimal pilot (Double DQN on the full state) and keep the best checkpoint,
    or with --actions continuous a SAC pilot for the continuous lander, or with
    --from-sessions a pilot cloned from a person's recorded solo (and, --assisted,
    assisted) episodes."""
    seed_list = parse_seeds("--seeds", seeds)
    command = "iasa " + " ".join(sys.argv[1:])
    given = {name for name in ctx.params if ctx.get_parameter_source(name).name == "COMMANDLINE"}
    from iasa.learning.config import ACTION_KINDS

    check_choice("--actions", actions, ACTION_KINDS)
    if actions == "continuous":
        out = out or "runs/pilot"
        train_continuous_pilot(
            pad, seed_list, steps, out, eval_every, eval_episodes, given, command
        )
        return
    dqn_only = {"pad", "steps", "eval_every", "eval_episodes", "workers"} & given
    if from_sessions and dqn_only:
        names = ", ".join(f"--{n.replace('_', '-')}" for n in sorted(dqn_only))
        raise ConfigError(
            f"{names}: not used with --from-sessions (a clone takes the pad and step limit "
            "of its sessions); leave them out"
        )
    clone_only = {"max_epochs", "assisted"} & given
    if not from_sessions and clone_only:
        names = ", ".join(f"--{n.replace('_', '-')}" for n in sorted(clone_only))
        raise ConfigError(f"{names}: only used with --from-sessions (cloning a person)")
    if from_sessions:
        folders = [part.strip() for item in from_sessions for part in item.split(",")]
        folders = [folder for folder in folders if folder]
        clone_pilot(folders, seed_list, out or "runs/clone", max_epochs, assisted, command)
        return
    from iasa.learning.pilot_training import train_pilots

    out = out or "runs/pilot"
    console.print(f"training {len(seed_list)} pilot(s), pad={pad}, {steps} steps -> {out}")
    with TrainingProgress(len(seed_list) * steps, f"pilot/{pad}") as bar:
        best, score = train_pilots(
            pad, seed_list, steps, out, eval_every, eval_episodes, workers, bar.update, command
        )
    console.print(
        f"best pilot: seed {best.run.seed}, step {score['checkpoint_step']}: mean return "
        f"{score['mean_return']:.1f}, success {score['success_rate']:.0%}, off pad "
        f"{score['off_pad_rate']:.0%}, crash {score['crash_rate']:.0%} over "
        f"{score['episodes']} fresh episodes -> {out}/best"
    )


def train_continuous_pilot(
    pad: str,
    seeds: list[int],
    steps: int,
    out: str,
    eval_every: int,
    select_episodes: int,
    given: set[str],
    command: str,
) -> None:
    """``train-pilot --actions continuous``: SAC pilots flying alone, the best saved."""
    unused = {"workers", "from_sessions", "max_epochs", "assisted"} & given
    if unused:
        names = ", ".join(f"--{n.replace('_', '-')}" for n in sorted(unused))
        raise ConfigError(
            f"{names}: not used with --actions continuous (the SAC seeds train at once in "
            "one process); leave them out"
        )
    from iasa.errors import check_whole
    from iasa.lander import PAD_MODES
    from iasa.learning.pilot_training import train_continuous_pilots

    check_choice("pad", pad, PAD_MODES)
    check_whole("--eval-every", eval_every, 0)
    console.print(f"training {len(seeds)} SAC pilot(s), pad={pad}, {steps} steps -> {out}")
    with TrainingProgress(len(seeds) * steps, f"pilot/{pad}/continuous") as bar:
        seed, score = train_continuous_pilots(
            pad,
            seeds,
            steps,
            out,
            select_episodes,
            progress=lambda info: bar.update(0, info),
            command=command,
            eval_every=eval_every,
        )
    kept = f"step {score['checkpoint_step']}" if score["checkpoint"] != "final" else "final"
    console.print(
        f"best pilot: seed {seed} ({kept} weights): mean return {score['mean_return']:.1f}, "
        f"success {score['success_rate']:.0%}, crash {score['crash_rate']:.0%} over "
        f"{score['episodes']} fresh episodes -> {out}/best"
    )


def clone_pilot(
    folders: list[str], seeds: list[int], out: str, epochs: int, assisted: bool, command: str
) -> None:
    """Train a clone per seed on the sessions' solo (and ``assisted``) episodes, keep the
    best, report its fidelity."""
    from iasa.cloning import (
        FIDELITY_FILE,
        CloneConfig,
        best_clone,
        fidelity,
        save_clone,
        session_demonstrations,
    )
    from iasa.pilots import canonical_pilot

    demos = session_demonstrations(folders, assisted)
    solo = demos.solo()
    console.print(
        f"cloning {solo.episode_count} solo and {demos.episode_count - solo.episode_count} "
        f"assisted episode(s), {len(demos.actions)} steps, "
        f"pad={demos.pad}, {len(seeds)} seed(s) -> {out}"
    )
    best, _ = best_clone(demos, CloneConfig(max_epochs=epochs), seeds)
    save_clone(out, demos, best, command)
    m = best.metrics
    console.print(
        f"clone: seed {best.config.seed}, epoch {m['best_epoch']}: held-out action agreement "
        f"{m['validation_accuracy']:.1%} (commonest action {m['majority_accuracy']:.1%}, "
        f"chance {1 / 6:.1%}), log-likelihood {m['validation_log_likelihood']:.3f} nats/step "
        f"(uniform {m['uniform_log_likelihood']:.3f}) on {len(best.validation_episodes)} "
        "held-out episode(s)"
    )
    if not solo.episode_count:
        console.print(f"fly it as --pilot bc:{out} (no solo episode to measure its fidelity on)")
        return
    table = fidelity(solo, canonical_pilot(f"bc:{out}"))
    write_table(table, os.path.join(out, FIDELITY_FILE))
    show_fidelity(table, "fidelity: the person's solo episodes and the clone on the same seeds")
    console.print(f"fly it as --pilot bc:{out} (fidelity table: {out}/{FIDELITY_FILE})")


def show_fidelity(table, title: str) -> None:
    """Person beside clone: return, outcome rates, mean steps and the share of each action."""
    from iasa.actions import ACTION_NAMES

    view = Table(title=title)
    columns = ("pilot", "episodes", "return", *OUTCOMES, "steps", *ACTION_NAMES)
    for column in columns:
        view.add_column(column.replace("_", " "), justify="left" if column == "pilot" else "right")
    for _, row in table.iterrows():
        view.add_row(
            "person" if row["pilot"] == "person" else "clone",
            str(row["episodes"]),
            f"{row['return']:.1f}",
            *(f"{row[outcome]:.0%}" for outcome in OUTCOMES),
            f"{row['steps']:.0f}",
            *(f"{row[f'action_{name}']:.1%}" for name in ACTION_NAMES),
        )
    console.print(view)


def load_sweep_config(preset: str | None, config: str | None):
    """The sweep from ``--preset`` or ``--config`` (exactly one)."""
    from iasa.experiments.presets import preset as named_preset
    from iasa.experiments.sweep_config import SweepConfig

    if (preset is None) == (config is None):
        raise ConfigError("sweep: give exactly one of --preset NAME or --config FILE.toml")
    return named_preset(preset) if preset is not None else SweepConfig.from_toml(config)


def _run_sweep(
    sweep_config, out: str, workers: int, executor: str, address: str | None, every: float
):
    """Run a sweep with a progress bar (plain lines in a log) over its unfinished runs."""
    from iasa.experiments.sweep import pending_runs, run_sweep

    check_executor(executor, address)
    every = snapshot_period(every)
    pending = pending_runs(sweep_config, out)
    total = sum(run.steps for run in pending)
    with TrainingProgress(total, f"sweep {sweep_config.name}", len(pending)) as bar:
        return run_sweep(
            sweep_config, out, workers, executor, address, console.print, bar.update, every
        )


SweepPresetOpt = Annotated[
    str | None,
    typer.Option(help="paper, quick, tiny, continuous-quick or continuous-tiny."),
]
SweepFileOpt = Annotated[str | None, typer.Option(help="A sweep TOML file instead of a preset.")]


@app.command()
def sweep(
    preset: SweepPresetOpt = None,
    config: SweepFileOpt = None,
    out: Annotated[str, typer.Option(help="Sweep folder (resumes if it holds this sweep).")] = (
        "results/sweep"
    ),
    workers: Annotated[int, typer.Option(help="Local processes.", min=1)] = 2,
    executor: ExecutorOpt = "local",
    address: AddressOpt = None,
    snapshot_every: SnapshotOpt = SNAPSHOT_EVERY,
) -> None:
    """Train and evaluate pilots x methods x settings x seeds; killed, it resumes where it was
    (finished copilots are kept, trainings resume from their last snapshot)."""
    sweep_config = load_sweep_config(preset, config)
    tables = _run_sweep(sweep_config, out, workers, executor, address, snapshot_every)
    copilots = tables["copilots"]
    console.print(f"{len(copilots)} copilot/baseline rows -> {out}/copilots.parquet")


@app.command()
def reproduce(
    out: Annotated[str, typer.Option(help="Results folder.")] = "results/quick",
    preset: Annotated[str, typer.Option(help="Sweep preset.")] = "quick",
    workers: Annotated[int, typer.Option(help="Local processes.", min=1)] = 2,
    executor: ExecutorOpt = "local",
    address: AddressOpt = None,
    snapshot_every: SnapshotOpt = SNAPSHOT_EVERY,
) -> None:
    """The main job: the quick sweep (resumable), then its figures and report."""
    from iasa.reporting.report import build_report

    sweep_config = load_sweep_config(preset, None)
    _run_sweep(sweep_config, out, workers, executor, address, snapshot_every)

    written = build_report(out)
    console.print(f"wrote {written.html}\nwrote {written.markdown}")


@app.command()
def combine(
    pieces: Annotated[
        list[str],
        typer.Argument(help="Conditioned copilot folders whose lambda ranges adjoin or overlap."),
    ],
    out: Annotated[str, typer.Option(help="Folder of the pieced copilot.")],
) -> None:
    """Combine conditioned copilots trained on adjoining or overlapping lambda ranges into
    one copilot over the whole range: flown at a lambda (--penalty, play's dial) it is the
    piece whose range holds it (in an overlap, the lower piece up to its geometric middle);
    --target-rate calibrates each piece and flies the one with the best held-out return
    among those that reach the rate.

    Train the pieces with the same settings and seed, one --penalty-range each, e.g.
    0.03,1 then 0.45,6.7 then 3,30.
    """
    from pathlib import Path

    from iasa.io import check_writable
    from iasa.models import SIDECAR_FILE, load_model, save_pieced

    folder = Path(out)
    if (folder / SIDECAR_FILE).exists():
        raise ConfigError(f"out: {out} holds a model already; choose another folder")
    loaded = [load_model(path) for path in pieces]
    check_writable(folder)
    saved = load_model(save_pieced(folder, loaded))
    ranges = ", ".join(
        f"{p.run.intervention.penalty_range[0]:g}-{p.run.intervention.penalty_range[1]:g}"
        for p in saved.pieces
    )
    low, high = saved.run.intervention.penalty_range
    console.print(
        f"wrote {folder}: one copilot for lambda {low:g}-{high:g} from {len(saved.pieces)} "
        f"pieces ({ranges}); fly it with iasa evaluate {out} --penalty LAMBDA or "
        "--target-rate RATE, or iasa play --copilot " + out
    )


@app.command()
def version() -> None:
    """Print the package version."""
    console.print(__version__)


def _register_subcommands() -> None:
    from iasa.play.commands import register as register_play
    from iasa.reporting.commands import register as register_reporting

    register_reporting(app)
    register_play(app)


_register_subcommands()


def main() -> None:
    """Entry point: user mistakes are reported in one line with a non-zero exit."""
    # The networks are tiny: intra-op threads only add synchronisation (milliseconds
    # per matmul when the other core is busy). Cores are used as processes instead.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    handle_interrupts()
    try:
        # not standalone: click's own mistakes (a value of the wrong type, an unknown
        # option) come here to be said in one line, as ours are
        status = app(prog_name="iasa", standalone_mode=False)
    except click_errors.NoArgsIsHelpError as error:  # `iasa` or a group alone: its help
        error.show()
        sys.exit(error.exit_code)
    except click_errors.UsageError as error:
        print_error(usage_line(error, sys.argv[1:]))
        sys.exit(USER_ERROR)
    except click_errors.ClickException as error:
        error.show()
        sys.exit(error.exit_code)
    except typer.Abort:
        sys.exit(1)
    except ConfigError as error:
        print_error(error)
        sys.exit(USER_ERROR)
    except Interrupted as interrupt:
        sys.exit(print_interrupted(interrupt.signum))
    if isinstance(status, int) and not isinstance(status, bool):  # typer.Exit's status
        sys.exit(status)


if __name__ == "__main__":
    main()
