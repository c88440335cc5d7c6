"""The ``iasa play``, ``session-summary`` and ``export`` commands (see :func:`register`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from iasa.console import console, reported
from iasa.errors import ConfigError, check_choice


def play(
    copilot: Annotated[
        str, typer.Option(help="A saved copilot (model folder) of any method, or none (solo).")
    ] = "none",
    actions: Annotated[
        str | None,
        typer.Option(
            help="The lander: discrete (six actions, keys on/off) or continuous (\\[main, "
            "lateral] commands: keys full thrust, a gamepad stick proportional; SAC "
            "copilots). Default: the copilot's own kind (solo: discrete)."
        ),
    ] = None,
    pad: Annotated[
        str | None, typer.Option(help="center or random (default: the copilot's own pad).")
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(help="Episodes to fly (default 5).", min=1)
    ] = None,
    seed: Annotated[int, typer.Option(help="Episode k is reset with seed + k.", min=0)] = 0,
    fps: Annotated[
        float, typer.Option(help="Steps per second (the environment's 50; 0 = no limit).")
    ] = 50.0,
    scale: Annotated[float, typer.Option(help="Window size: 600x400 times this.")] = 1.5,
    out: Annotated[
        str | None, typer.Option(help="Session folder (default sessions/play-TIME).")
    ] = None,
    protocol: Annotated[
        int | None,
        typer.Option(
            help="Study protocol: N solo and N assisted episodes, block order by seed parity "
            "(with --learn: N solo, N learning and N frozen assisted episodes)."
        ),
    ] = None,
    end_pause: Annotated[
        float, typer.Option(help="Seconds the outcome stays on screen after an episode.")
    ] = 1.5,
    penalty: Annotated[
        float | None,
        typer.Option(help="A conditioned copilot's starting lambda (- and + turn it live)."),
    ] = None,
    target_rate: Annotated[
        float | None,
        typer.Option(help="Start a conditioned copilot at the lambda calibrated to this rate."),
    ] = None,
    learn: Annotated[
        bool,
        typer.Option(
            "--learn",
            help="The copilot keeps learning from your assisted episodes; its model is saved "
            "in --out after each one (needs --out; the same --out resumes).",
        ),
    ] = False,
    updates_per_step: Annotated[
        float | None,
        typer.Option(help="With --learn: updates per step (default: as trained)."),
    ] = None,
    defer: Annotated[
        float,
        typer.Option(
            help="With --learn: share of learning steps on which the copilot proposes your "
            "own action (a SAC copilot: its gate closed), so it learns what leaving you in "
            "control is worth (0-1; default 0: it proposes its greedy action)."
        ),
    ] = 0.0,
    learning_rate: Annotated[
        float | None,
        typer.Option(help="With --learn: Adam's step size (default: as trained)."),
    ] = None,
    explore: Annotated[
        float,
        typer.Option(
            help="With --learn: share of learning steps that explore (0-1; Double DQN a "
            "random action, SAC one sampled from its policy; default 0: you are flying)."
        ),
    ] = 0.0,
    rehearsal: Annotated[
        int,
        typer.Option(
            help="With --learn, Double DQN: transitions of the copilot flown with its own "
            "training pilot, put in its replay before yours (default 0)."
        ),
    ] = 0,
    learn_penalty: Annotated[
        float | None,
        typer.Option(
            help="With --learn, penalty and adaptive copilots: the lambda it learns with, "
            "reward - lambda x interventions (default: the one it flies with)."
        ),
    ] = None,
) -> None:
    """Fly the lander yourself (W/Up main engine, A/Left D/Right side engines), recorded."""
    from iasa.play.window import probe_display

    probe_display()  # before the slow imports: no display fails at once
    from iasa.play.app import PlayApp, PlayConfig
    from iasa.play.session import load_session, summarize_session

    config = PlayConfig(
        copilot=copilot,
        actions=actions,
        pad=pad,
        episodes=episodes,
        seed=seed,
        fps=fps,
        scale=scale,
        out=out,
        protocol=protocol,
        end_pause=end_pause,
        penalty=penalty,
        target_rate=target_rate,
        learn=learn,
        updates_per_step=updates_per_step,
        defer=defer,
        learning_rate=learning_rate,
        explore=explore,
        rehearsal=rehearsal,
        learn_penalty=learn_penalty,
    )
    app = PlayApp(config)
    if app.resumed:
        console.print(f"resuming the session in {app.folder} at planned episode {app.position + 1}")
    folder = app.run()
    console.print(f"session recorded in {folder}")
    if app.learner is not None:
        from iasa.learning.online import saved_models

        saved = saved_models(folder)
        if saved:
            console.print(f"the copilot's latest model: {saved[-1]}")
    episodes_table, _ = load_session(folder)
    if not episodes_table.empty:
        show_session_summary(summarize_session(episodes_table), f"session {folder}", console)


def session_summary(
    folders: Annotated[list[str], typer.Argument(help="Session folder(s) written by iasa play.")],
) -> None:
    """Print solo vs assisted mean return, outcome rates and intervention rate of sessions."""
    import pandas as pd

    from iasa.play.session import load_session, read_meta, session_actions, summarize_session

    landers = {session_actions(read_meta(folder)) for folder in folders}
    if len(landers) > 1:  # their rows would pool flights of two different games
        raise ConfigError(
            "sessions: flown on the discrete and the continuous lander; summarise the "
            "sessions of each lander in their own command"
        )
    tables = [load_session(folder)[0] for folder in folders]
    episodes = pd.concat(tables, ignore_index=True)
    if episodes.empty:
        raise ConfigError(f"session {', '.join(folders)}: no recorded episode")
    title = f"session {folders[0]}" if len(folders) == 1 else f"{len(folders)} sessions"
    show_session_summary(summarize_session(episodes), title)


def show_session_summary(summary, title: str, out: Console | None = None) -> None:
    """A table: one row per condition (finished episodes), partial ones counted aside."""
    table = Table(title=f"{title}: finished episodes per condition")
    columns = (
        "condition",
        "episodes",
        "partial",
        "return",
        "penalised return",
        "interventions",
        "success",
        "off pad",
        "crash",
        "timeout",
    )
    for column in columns:
        table.add_column(column, justify="left" if column == "condition" else "right")
    for _, row in summary.iterrows():
        if row["episodes"] == 0:
            table.add_row(row["condition"], "0", str(row["partial"]), *["-"] * (len(columns) - 3))
            continue
        table.add_row(
            row["condition"],
            f"{row['episodes']:.0f}",
            str(row["partial"]),
            f"{row['return']:.1f}",
            f"{row['penalised_return']:.1f}",
            f"{row['intervention_rate']:.1%}",
            f"{row['success']:.0%}",
            f"{row['off_pad']:.0%}",
            f"{row['crash']:.0%}",
            f"{row['timeout']:.0%}",
        )
    (out or console).print(table)


def export(
    session: Annotated[str, typer.Argument(help="A session folder written by iasa play.")],
    format: Annotated[str, typer.Option(help="Dataset format: minari.")] = "minari",
    out: Annotated[
        str | None, typer.Option(help="The dataset folder to write (default SESSION-minari).")
    ] = None,
) -> None:
    """Write a recorded session as a Minari dataset (offline RL data, with its metadata)."""
    from iasa.export import FORMATS, export_session
    from iasa.io import check_writable
    from iasa.play.session import read_meta, require_discrete

    check_choice("format", format, FORMATS)
    # a session folder of the six discrete actions, before anything is written
    require_discrete(read_meta(session), session, "export")
    target = Path(out or f"{session.rstrip('/')}-minari")
    if target.exists():
        raise ConfigError(f"out: {target} exists; give a new folder for the dataset")
    check_writable(target.resolve().parent)
    written = export_session(session, target, format)
    console.print(f"wrote the {format} dataset {written}")


def register(app: typer.Typer) -> None:
    """Add ``play``, ``session-summary`` and ``export`` to the ``iasa`` command line."""
    app.command("play")(reported(play))
    app.command("session-summary")(reported(session_summary))
    app.command("export")(reported(export))
