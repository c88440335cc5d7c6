"""``iasa report`` and ``iasa figures``: added to the main app by :func:`register`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

ResultsArg = Annotated[Path, typer.Argument(help="A sweep's results folder.")]
TargetReturnOpt = Annotated[
    list[float] | None,
    typer.Option(help="Target return for 'lowest intervention rate' (repeatable; 100, 200)."),
]
TargetRateOpt = Annotated[
    list[float] | None,
    typer.Option(help="Target intervention rate for 'best return' (repeatable; 0.1, 0.3)."),
]


def report(
    results: ResultsArg,
    out: Annotated[
        Path | None, typer.Option(help="Output folder (default RESULTS/report).")
    ] = None,
    target_return: TargetReturnOpt = None,
    target_rate: TargetRateOpt = None,
) -> None:
    """Write a self-contained HTML report and a Markdown summary of a results folder."""
    from iasa.console import console
    from iasa.errors import ConfigError, check_range
    from iasa.io import check_writable
    from iasa.reporting.report import DEFAULT_TARGET_RATES, DEFAULT_TARGET_RETURNS, build_report

    for rate in target_rate or ():
        check_range("--target-rate", rate, 0.0, 1.0)
    if not results.is_dir():
        raise ConfigError(f"results: {results} is not a folder (give a sweep's results folder)")
    check_writable(out or results / "report")
    written = build_report(
        results,
        out,
        target_return or DEFAULT_TARGET_RETURNS,
        target_rate or DEFAULT_TARGET_RATES,
    )
    _print_figures(console, written.figures)
    console.print(f"wrote {written.html}\nwrote {written.markdown}")


def figures(
    results: ResultsArg,
    out: Annotated[
        Path | None, typer.Option(help="Output folder (default RESULTS/figures).")
    ] = None,
) -> None:
    """Draw the figures of a results folder as PNG and SVG (reads tables; never trains)."""
    from iasa.console import console
    from iasa.io import check_writable
    from iasa.reporting.figures import make_figures
    from iasa.reporting.results import load_results

    loaded = load_results(results)
    folder = check_writable(out or loaded.folder / "figures")
    _print_figures(console, make_figures(loaded, folder))


def _print_figures(console, outcomes) -> None:
    for outcome in outcomes:
        if outcome.missing:
            console.print(f"skipped {outcome.name}: {outcome.missing}")
        else:
            console.print(f"wrote {', '.join(str(p) for p in outcome.paths)}")
        for note in outcome.notes:
            console.print(f"  note: {note}")


def register(app: typer.Typer) -> None:
    """Add ``report`` and ``figures`` to ``app``."""
    app.command("report")(report)
    app.command("figures")(figures)
