"""The report of a results folder: one self-contained HTML file and a Markdown summary.

:func:`build_report` draws every figure (PNG + SVG next to the Markdown), builds
the tables (Figure 2's numbers, the paper's comparisons, the adaptive method,
the cross-evaluation beside Reddy et al. 2018, the qualitative findings) and
writes ``report.html`` (figures embedded as base64 PNG) and ``summary.md``
(figures referenced as the files beside it), atomically. A table is formatted
once, as strings (:class:`Table`), and both files print those same strings.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from iasa import __version__
from iasa.io import write_text_atomic
from iasa.reporting.comparisons import (
    REDDY_2018_DIAGONAL,
    REDDY_2018_ORDER,
    REDDY_2018_RETURN,
    REDDY_COLUMN_TO_OURS,
    REDDY_ROW_TO_OURS,
    CrossMatrix,
    best_return_at_rate,
    cross_evaluation,
    lowest_rate_for_return,
    main_copilots,
    qualitative_findings,
    summarize_settings,
)
from iasa.reporting.figures import NOT_IN_RESULTS, FigureOutcome, make_figures, sensor_sides
from iasa.reporting.results import (
    ACTION_LABELS,
    INTERVENTION_MEANING,
    Results,
    load_results,
    order_methods,
    order_pilots,
)
from iasa.schema import GROUP_COLUMNS, METHODS, OUTCOMES

DEFAULT_TARGET_RETURNS = (100.0, 200.0)
DEFAULT_TARGET_RATES = (0.1, 0.3)


# -- number formats (one place: the HTML and the Markdown print these) -------------------------


def fmt_return(value: float) -> str:
    return "-" if pd.isna(value) else f"{value:.1f}"


def fmt_rate(value: float) -> str:
    return "-" if pd.isna(value) else f"{value:.1%}"


def fmt_share(value: float) -> str:
    return "-" if pd.isna(value) else f"{value:.0%}"


def fmt_lambda(value: float) -> str:
    return "-" if pd.isna(value) else f"{value:.3g}"


def with_ci(row: pd.Series, metric: str, fmt: Callable[[float], str]) -> str:
    """``"123.4 [110.2, 130.5]"``: a mean with its CI (just the mean when the CI is one point)."""
    mean, low, high = row[metric], row[f"{metric}_low"], row[f"{metric}_high"]
    if pd.isna(mean):
        return "-"
    if pd.isna(low) or low == high:
        return fmt(mean)
    return f"{fmt(mean)} [{fmt(low)}, {fmt(high)}]"


def fmt_setting(parameter: str, value: float) -> str:
    return "-" if pd.isna(value) else f"{parameter} = {value:g}"


def fmt_seconds(seconds: float) -> str:
    seconds = float(seconds)
    hours, rest = divmod(round(seconds), 3600)
    minutes, secs = divmod(rest, 60)
    return f"{seconds:,.1f} s ({hours}:{minutes:02d}:{secs:02d})"


@dataclass
class Table:
    """A titled table of already formatted strings, with a caption."""

    title: str
    frame: pd.DataFrame
    caption: str = ""
    missing: str | None = None  # set instead of ``frame`` rows when there is nothing to show


@dataclass
class Section:
    title: str
    tables: list[Table] = field(default_factory=list)
    figures: list[FigureOutcome] = field(default_factory=list)
    text: str = ""


# -- tables ---------------------------------------------------------------------------------------


def run_table(results: Results) -> Table:
    """What was run: preset, versions, timings, sizes."""
    sweep, copilots = results.sweep, results.copilots
    trained = copilots[copilots["method"] != "none"]
    settings = trained.drop_duplicates(["method", "parameter", "value"])
    rows = [
        ("results folder", str(results.folder)),
        ("preset", results.preset),
        ("actions", results.actions_label),
        ("package version (sweep)", str(sweep.get("package_version", "-"))),
        ("package version (report)", __version__),
        ("pilots", ", ".join(order_pilots(copilots["pilot"]))),
        ("methods", ", ".join(order_methods(trained["method"]))),
        ("settings (method x value)", str(len(settings))),
        ("seeds per setting", str(_seeds_per_setting(trained))),
        ("copilots", str(len(trained.drop_duplicates(_COPILOT_KEYS)))),
        ("evaluation episodes", f"{len(results.episodes):,}"),
    ]
    for key, value in results.timings.items():
        text = fmt_seconds(value) if key.endswith("seconds") and _is_number(value) else str(value)
        rows.append((f"timings: {key}", text))
    frame = pd.DataFrame(rows, columns=["", "value"])
    caption = f"An intervention is a step where {INTERVENTION_MEANING[results.actions]}."
    if results.continuous:
        caption += (
            " The pilots are the continuous versions of the simulated pilots "
            "(iasa.continuous_pilots), flying the continuous lander alone too: compare these "
            "copilots with a discrete sweep's through each one's pilot-alone line."
        )
    return Table("What was run", frame, caption)


_COPILOT_KEYS = ["trained_pilot", "pad", "method", "parameter", "value", "seed"]


def _seeds_per_setting(trained: pd.DataFrame) -> int:
    if trained.empty:
        return 0
    return int(trained.groupby(list(GROUP_COLUMNS), dropna=False)["seed"].nunique().max())


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _copilot_label(row: pd.Series) -> str:
    return "pilot alone" if row["method"] == "none" else row["method"]


def figure2_table(copilots: pd.DataFrame, pad: str = "center", actions: str = "discrete") -> Table:
    """Figure 2's numbers: per pilot and setting, mean over seeds [95% CI]."""
    summary = summarize_settings(main_copilots(copilots, pad))
    rows = []
    for pilot in order_pilots(summary["pilot"]):
        mine = summary[summary["pilot"] == pilot]
        ordered = [mine[mine["method"] == "none"]] + [
            mine[mine["method"] == m].sort_values("value") for m in order_methods(mine["method"])
        ]
        for _, row in pd.concat(ordered).iterrows():
            rows.append(
                {
                    "pilot": pilot,
                    "method": _copilot_label(row),
                    "setting": fmt_setting(row["parameter"], row["value"]),
                    "seeds": "-" if row["method"] == "none" else str(int(row["seeds"])),
                    "return": with_ci(row, "return", fmt_return),
                    "return IQM": with_ci(row, "return_iqm", fmt_return),
                    "intervention rate": with_ci(row, "intervention_rate", fmt_rate),
                    "success": with_ci(row, "success", fmt_share),
                    "off pad": fmt_share(row["off_pad"]),
                    "crash": fmt_share(row["crash"]),
                    "timeout": fmt_share(row["timeout"]),
                }
            )
    frame = pd.DataFrame(rows)
    caption = (
        f"Copilots ({ACTION_LABELS[actions]}) flown by the pilot they were trained with, "
        f"{pad} pad; mean over seeds of "
        "each copilot's mean over its evaluation episodes, [95% percentile-bootstrap CI over "
        "seeds]; return IQM: the interquartile mean over seeds, with its bootstrap CI (as "
        "rliable reports them). Return is the task's, before intervention penalties. Off "
        "pad: at rest outside the flags; crash: body contact or leaving the screen. The "
        "pilot alone is one run (no seeds), so it has no CI."
    )
    missing = None if len(frame) else f"{NOT_IN_RESULTS} (no copilots on the {pad} pad)"
    return Table(
        f"Figure 2 in numbers ({pad} pad, {ACTION_LABELS[actions]})", frame, caption, missing
    )


def _choice_frame(table: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for _, row in table.iterrows():
        reached = bool(row["reached"])
        rows.append(
            {
                "pilot": row["pilot"],
                "method": row["method"],
                "setting": fmt_setting(row["parameter"], row["value"])
                if reached
                else "not reached",
                "seeds": str(int(row["seeds"])) if reached else "-",
                "return": with_ci(row, "return", fmt_return) if reached else "-",
                "intervention rate": (
                    with_ci(row, "intervention_rate", fmt_rate) if reached else "-"
                ),
            }
        )
    return pd.DataFrame(rows)


def comparison_tables(
    copilots: pd.DataFrame,
    target_returns: Sequence[float],
    target_rates: Sequence[float],
    actions: str = "discrete",
) -> list[Table]:
    """The paper's two comparisons, one table per target."""
    where = f"centre pad, {ACTION_LABELS[actions]}"
    tables = []
    for target in target_returns:
        frame = _choice_frame(lowest_rate_for_return(copilots, target))
        tables.append(
            Table(
                f"Lowest intervention rate for a return of at least {target:g}",
                frame,
                f"Per pilot and method, among settings whose mean return over seeds is >= "
                f"{target:g}, the one with the lowest mean intervention rate; its return and "
                f"rate with 95% bootstrap CIs over seeds ({where}).",
                None if len(frame) else f"{NOT_IN_RESULTS} (no copilots on the centre pad)",
            )
        )
    for target in target_rates:
        frame = _choice_frame(best_return_at_rate(copilots, target))
        tables.append(
            Table(
                f"Best return at an intervention rate of at most {target:.0%}",
                frame,
                f"Per pilot and method, among settings whose mean intervention rate over seeds "
                f"is <= {target:.0%}, the one with the highest mean return; with 95% bootstrap "
                f"CIs over seeds ({where}).",
                None if len(frame) else f"{NOT_IN_RESULTS} (no copilots on the centre pad)",
            )
        )
    return tables


def adaptive_table(copilots: pd.DataFrame, actions: str = "discrete") -> Table:
    """The adaptive method: target, achieved rate, return, saved lambda."""
    summary = summarize_settings(main_copilots(copilots))
    dialled = (summary["method"] == "adaptive") | (
        (summary["method"] == "conditioned") & (summary["parameter"] == "target_rate")
    )
    adaptive = summary[dialled]
    rows = []
    for pilot in order_pilots(adaptive["pilot"]):
        mine = adaptive[adaptive["pilot"] == pilot].sort_values(["method", "value"])
        for _, row in mine.iterrows():
            rows.append(
                {
                    "pilot": pilot,
                    "copilot": row["method"],
                    "target rate": fmt_rate(row["value"]),
                    "achieved rate": with_ci(row, "intervention_rate", fmt_rate),
                    "return": with_ci(row, "return", fmt_return),
                    "saved \u03bb": fmt_lambda(row.get("saved_penalty", np.nan)),
                }
            )
    frame = pd.DataFrame(rows)
    caption = (
        "Achieved evaluation intervention rate against the target (mean over seeds, "
        "95% bootstrap CI), and the \u03bb saved with the model, in force at its kept "
        f"checkpoint (mean over seeds), centre pad, {ACTION_LABELS[actions]}. A conditioned "
        "copilot's \u03bb is the one "
        "calibrated to the target on held-out episodes."
    )
    missing = None if len(frame) else f"{NOT_IN_RESULTS} (no adaptive copilots)"
    return Table("Adaptive penalty: target against achieved rate", frame, caption, missing)


def _cross_cell(matrix: CrossMatrix, trained: str, pilot: str) -> str:
    value = matrix.returns.at[trained, pilot]
    if pd.isna(value):
        return "-"
    text = f"{value:.0f}"
    if trained == pilot or (trained == "none" and pilot == "noop"):
        shares = (matrix.success, matrix.off_pad, matrix.crash)
        text += " (" + "/".join(_fmt_fraction(m.at[trained, pilot]) for m in shares) + ")"
    return text


def _fmt_fraction(value: float) -> str:
    return "-" if pd.isna(value) else f"{value:.2f}"


def cross_tables(copilots: pd.DataFrame, actions: str = "discrete") -> list[Table]:
    """Our cross-evaluation matrix per copilot setting, and Reddy et al. 2018's beside it."""
    matrices = cross_evaluation(copilots)
    if not matrices:
        return [
            Table(
                "Cross-evaluation (random pad)",
                pd.DataFrame(),
                missing=f"{NOT_IN_RESULTS} (no copilots evaluated on the random pad)",
            )
        ]
    tables = []
    for matrix in matrices:
        rows = []
        for trained in matrix.returns.index:
            label = "none (pilot alone)" if trained == "none" else trained
            cells = {p: _cross_cell(matrix, trained, p) for p in matrix.returns.columns}
            rows.append({"trained with \u2193 / tested with \u2192": label, **cells})
        tables.append(
            Table(
                f"Cross-evaluation, ours: {matrix.method}, {matrix.parameter} = {matrix.value:g}",
                pd.DataFrame(rows),
                f"Random pad, {ACTION_LABELS[actions]}; mean return over seeds (each seed's "
                "mean over its episodes); "
                "on the diagonal (success/off pad/crash). Row 'none' is the pilot flying alone.",
            )
        )
    rows = []
    for theirs_row in REDDY_2018_ORDER:
        label = "none (pilot alone)" if theirs_row == "none" else REDDY_ROW_TO_OURS[theirs_row]
        cells = {}
        for theirs_column in REDDY_2018_ORDER:
            text = f"{REDDY_2018_RETURN.at[theirs_row, theirs_column]:.0f}"
            if theirs_row == theirs_column:
                success, crash = REDDY_2018_DIAGONAL[theirs_row]
                text += f" ({success:.2f}/{crash:.2f})"
            ours = REDDY_COLUMN_TO_OURS[theirs_column]
            cells[ours if ours == theirs_column else f"{ours} (their {theirs_column})"] = text
        rows.append({"trained with \u2193 / tested with \u2192": label, **cells})
    tables.append(
        Table(
            "Cross-evaluation, Reddy et al. 2018",
            pd.DataFrame(rows),
            "Their Lunar Lander table (random pad, mean return; diagonal success/crash). "
            "Their row 'none' (no copilot) is our pilot alone; their column 'none' (tested "
            "with no pilot input) is shown as our noop pilot, which always sends "
            "'do nothing', so their none/none cell is the noop pilot alone. Our 'crash' "
            "is body contact or leaving the screen, and coming to rest off the pad is counted "
            "apart (off pad); their outcome accounting may differ. Their copilots chose among "
            "six discrete actions"
            + (
                "; ours here have continuous actions (SAC), so the tables compare the "
                "setting, not the same kind of agent."
                if actions == "continuous"
                else "."
            ),
        )
    )
    return tables


def findings_table(results: Results, target_return: float) -> Table:
    sides = sensor_sides(results.positions) if results.positions is not None else None
    table = qualitative_findings(results.copilots, target_return, interventions_left_right=sides)
    holds = {True: "yes", False: "no", None: "cannot tell"}
    frame = table.assign(holds=[holds[h] for h in table["holds"]])
    caption = (
        "Each verdict follows the rule beside it, from these results alone (centre pad); "
        "read it with the figures, not instead of them."
    )
    absent = [m for m in METHODS if m not in set(results.copilots["method"])]
    if absent:
        caption += (
            f" Not in these results: {', '.join(absent)}; 'every method' means the methods "
            "present, and a finding about an absent method cannot be told."
        )
    if results.continuous:
        caption += (
            " The seed stated these findings for six discrete actions and Double DQN "
            "copilots; here they are tested on continuous actions with SAC copilots, as "
            "hypotheses: the rules are the same, an intervention is an open gate."
        )
    return Table("The seed's qualitative findings, measured", frame, caption)


def config_text(results: Results) -> str:
    return json.dumps(results.config, indent=2, sort_keys=True, default=str)


# -- output: HTML and Markdown ------------------------------------------------------------------

_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: 0.2em; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ddd; padding: 3px 8px; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
figure { margin: 1em 0 2em; } figure img { max-width: 100%; }
figcaption, .caption { color: #555; font-size: 0.9em; max-width: 70em; }
.missing { color: #a33; font-style: italic; }
.side { display: flex; flex-wrap: wrap; gap: 2em; align-items: flex-start; }
pre { background: #f7f7f7; padding: 1em; overflow-x: auto; font-size: 0.85em; }
"""


def _html_table(table: Table) -> str:
    parts = [f"<h3>{html.escape(table.title)}</h3>"]
    if table.missing:
        parts.append(f'<p class="missing">{html.escape(table.missing)}</p>')
    else:
        parts.append(table.frame.to_html(index=False, escape=True, border=0))
    if table.caption:
        parts.append(f'<p class="caption">{html.escape(table.caption)}</p>')
    return "\n".join(parts)


def _html_figure(outcome: FigureOutcome) -> str:
    title = html.escape(outcome.title)
    if outcome.png is None:
        return f'<h3>{title}</h3>\n<p class="missing">{html.escape(outcome.missing or "")}</p>'
    data = base64.b64encode(outcome.png.read_bytes()).decode("ascii")
    notes = "".join(f"<br><b>Note:</b> {html.escape(n)}" for n in outcome.notes)
    return (
        f'<h3>{title}</h3>\n<figure><img alt="{title}" src="data:image/png;base64,{data}">'
        f"<figcaption>{html.escape(outcome.caption)}{notes}</figcaption></figure>"
    )


def render_html(title: str, sections: Sequence[Section]) -> str:
    body = [f"<h1>{html.escape(title)}</h1>"]
    for section in sections:
        body.append(f"<h2>{html.escape(section.title)}</h2>")
        if section.text:
            body.append(f"<pre>{html.escape(section.text)}</pre>")
        body += [_html_figure(f) for f in section.figures]
        if section.title.startswith("Cross-evaluation") and len(section.tables) > 1:
            body.append('<div class="side">')
            body += [f"<div>{_html_table(t)}</div>" for t in section.tables]
            body.append("</div>")
        else:
            body += [_html_table(t) for t in section.tables]
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown_table(frame: pd.DataFrame) -> str:
    """A GitHub-flavoured pipe table of a frame of strings."""
    header = "| " + " | ".join(_md_escape(c) for c in frame.columns) + " |"
    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    lines = [header, rule]
    lines += ["| " + " | ".join(_md_escape(v) for v in row) + " |" for row in frame.to_numpy()]
    return "\n".join(lines)


def render_markdown(title: str, sections: Sequence[Section], folder: Path) -> str:
    lines = [f"# {title}", ""]
    for section in sections:
        lines += [f"## {section.title}", ""]
        if section.text:
            lines += ["```json", section.text, "```", ""]
        for outcome in section.figures:
            lines += [f"### {outcome.title}", ""]
            if outcome.png is None:
                lines += [f"*{outcome.missing}*", ""]
                continue
            png = outcome.png.relative_to(folder).as_posix()
            svg = png.removesuffix(".png") + ".svg"
            lines += [f"![{outcome.title}]({png})", "", f"{outcome.caption} ([SVG]({svg}))", ""]
            lines += [f"**Note:** {n}" for n in outcome.notes] + ([""] if outcome.notes else [])
        for table in section.tables:
            lines += [f"### {table.title}", ""]
            if table.missing:
                lines += [f"*{table.missing}*", ""]
            else:
                lines += [markdown_table(table.frame), ""]
            if table.caption:
                lines += [table.caption, ""]
    return "\n".join(lines).rstrip() + "\n"


# -- the report -----------------------------------------------------------------------------------


@dataclass
class Report:
    """What :func:`build_report` wrote."""

    html: Path
    markdown: Path
    figures: list[FigureOutcome]


def build_report(
    results: str | Path | Results,
    out: str | Path | None = None,
    target_returns: Sequence[float] = DEFAULT_TARGET_RETURNS,
    target_rates: Sequence[float] = DEFAULT_TARGET_RATES,
) -> Report:
    """Write ``report.html``, ``summary.md`` and the figures into ``out``
    (default ``RESULTS/report``). Reads tables only; never trains."""
    if not isinstance(results, Results) and is_session(results):
        return build_session_report(results, out)
    if not isinstance(results, Results):
        results = load_results(results)
    out = Path(out) if out is not None else results.folder / "report"
    outcomes = {o.name: o for o in make_figures(results, out)}
    copilots, actions = results.copilots, results.actions
    target_returns = list(target_returns) or list(DEFAULT_TARGET_RETURNS)
    target_rates = list(target_rates) or list(DEFAULT_TARGET_RATES)

    sections = [
        Section("Run", [run_table(results)]),
        Section(
            "Figure 2: return and success against intervention rate",
            [figure2_table(copilots, actions=actions)],
            [outcomes["figure2_return"], outcomes["figure2_success"]],
        ),
        Section(
            "The paper's comparisons",
            comparison_tables(copilots, target_returns, target_rates, actions),
        ),
        Section("Figure 3: where interventions happen", figures=[outcomes["figure3_positions"]]),
        Section(
            "The adaptive penalty",
            [adaptive_table(copilots, actions)],
            [outcomes["adaptive_target"]],
        ),
        Section(
            "Training curves",
            figures=[outcomes["training_return"], outcomes["training_intervention_rate"]],
        ),
        Section(
            "Cross-evaluation on the random pad, beside Reddy et al. 2018 (discrete actions)",
            cross_tables(copilots, actions),
        ),
        Section("Qualitative findings", [findings_table(results, max(target_returns))]),
        Section("Sweep configuration", text=config_text(results)),
    ]
    notes = [*results.notes]
    if notes:
        sections.append(Section("Notes", [Table("Absent tables", pd.DataFrame({"note": notes}))]))
    title = f"iasa results: {results.preset} ({results.actions_label})"
    html_path = write_text_atomic(out / "report.html", render_html(title, sections))
    md_path = write_text_atomic(out / "summary.md", render_markdown(title, sections, out))
    return Report(html_path, md_path, list(outcomes.values()))


def is_session(folder: str | Path) -> bool:
    """Whether ``folder`` is a play session (``iasa play``) rather than a results folder."""
    from iasa.play.session import SESSION_FILE

    return (Path(folder) / SESSION_FILE).is_file()


def build_session_report(folder: str | Path, out: str | Path | None = None) -> Report:
    """The report of a play session: solo vs assisted summary and the intervention heat maps."""
    from iasa.play.session import load_session, summarize_session
    from iasa.reporting.figures import HeatmapPanel, heatmap_figure, save_figure

    folder = Path(folder)
    out = Path(out) if out is not None else folder / "report"
    episodes, steps = load_session(folder)
    summary = summarize_session(episodes)
    returns = ("return", "penalised_return")
    shown = summary.assign(
        episodes=summary["episodes"].map(lambda v: f"{v:.0f}"),
        **{k: summary[k].map(fmt_return) for k in returns},
        intervention_rate=summary["intervention_rate"].map(fmt_rate),
        **{k: summary[k].map(fmt_share) for k in OUTCOMES},
    )
    shown = shown[["condition", "episodes", *returns, "intervention_rate", *OUTCOMES, "partial"]]
    panels = [
        HeatmapPanel(f"{condition}", steps[steps["condition"] == condition])
        for condition in dict.fromkeys(steps["condition"])
        if len(steps)
    ]
    figure = heatmap_figure(panels, f"Session {folder.name}: where the copilot intervened")
    caption = (
        "Top: lander positions where the copilot overrode the person; bottom: all "
        "positions; each map sums to 1."
    )
    outcome = FigureOutcome("session_heatmap", "Interventions", caption)
    if figure is None:
        outcome.missing = "no steps recorded"
    else:
        outcome.paths = save_figure(figure, out, "session_heatmap")
    sections = [
        Section(
            "Solo and assisted",
            [Table("Session summary", shown, "Finished episodes only; partial ones are counted.")],
        ),
        Section("Where the copilot intervened", figures=[outcome]),
    ]
    title = f"iasa play session: {folder.name}"
    html_path = write_text_atomic(out / "report.html", render_html(title, sections))
    md_path = write_text_atomic(out / "summary.md", render_markdown(title, sections, out))
    return Report(html_path, md_path, [outcome])
