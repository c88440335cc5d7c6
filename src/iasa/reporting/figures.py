"""The paper's figures, drawn from a results folder's tables (never by retraining).

Each ``*_figure`` function takes tables and returns a matplotlib
:class:`~matplotlib.figure.Figure` (or ``None`` when the tables hold nothing to
draw). Figures are built with the object API, not ``pyplot``, so nothing depends
on a global backend or figure registry; PNGs are rendered by Agg.
:func:`make_figures` draws all of them from :class:`~iasa.reporting.results.Results`
and writes each as PNG and SVG, atomically.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from iasa.io import write_atomic
from iasa.lander import CHUNKS
from iasa.reporting.comparisons import main_copilots, pilot_alone_summary, summarize_settings
from iasa.reporting.results import (
    ACTION_LABELS,
    INTERVENTION_MEANING,
    Results,
    order_methods,
    order_pilots,
)
from iasa.schema import FIGURE3_SETTINGS, OUTCOMES

#: Heat-map frame in normalised lander coordinates: x in [-1, 1] (the episode ends at
#: |x| >= 1), y in [0, 1.5] (0 = legs on the pad, the lander starts near 1.4).
EXTENT = (-1.0, 1.0, 0.0, 1.5)
#: Heat-map cells along x and y (0.05 x 0.05 each).
BINS = (40, 30)
#: The pad spans two terrain chunks centred on its x: +-2 / (CHUNKS - 1) in normalised x.
PAD_HALF_WIDTH = 2 / (CHUNKS - 1)

METHOD_COLORS = {
    "tolerance": "tab:blue",
    "budget": "tab:orange",
    "penalty": "tab:green",
    "adaptive": "tab:red",
    "conditioned": "tab:olive",
}
METHOD_MARKERS = {
    "tolerance": "o",
    "budget": "s",
    "penalty": "^",
    "adaptive": "D",
    "conditioned": "v",
}
PILOT_COLORS = {
    "optimal": "tab:purple",
    "laggy": "tab:orange",
    "noisy": "tab:green",
    "sensor": "tab:blue",
    "noop": "tab:gray",
    "human": "tab:red",
}
PARAMETER_LABELS = {
    "alpha": "\u03b1",
    "budget": "budget",
    "penalty": "\u03bb",
    "target_rate": "target rate",
}
METRIC_LABELS = {
    "return": "return (task, before penalties)",
    "penalised_return": "return after intervention penalties",
    "success": "success rate",
    "off_pad": "rate of landings off the pad",
    "crash": "crash rate",
    "timeout": "timeout rate",
    "intervention_rate": "intervention rate",
    "penalty": "\u03bb (penalty in force)",
}
_PNG_DPI = 130


def ci_error(rows: pd.DataFrame, metric: str) -> np.ndarray:
    """``[2, N]`` error-bar lengths below and above each mean, from ``{metric}_low/_high``."""
    mean = rows[metric].to_numpy(dtype=float)
    low, high = (
        rows[f"{metric}_low"].to_numpy(dtype=float),
        rows[f"{metric}_high"].to_numpy(dtype=float),
    )
    return np.clip([mean - low, high - mean], 0, None)


def setting_label(method: str, parameter: str, value: float) -> str:
    """``"penalty, λ = 5"``: a method and the value of its main parameter."""
    if parameter == method:  # "budget = 50", not "budget, budget = 50"
        return f"{method} = {value:g}"
    return f"{method}, {PARAMETER_LABELS.get(parameter, parameter)} = {value:g}"


def save_figure(figure: Figure, folder: str | Path, name: str) -> list[Path]:
    """Write ``figure`` as ``folder/name.png`` and ``folder/name.svg``, each atomically."""
    folder = Path(folder)
    paths = []
    # A fixed hash salt and no date make the SVG the same bytes for the same tables.
    with matplotlib.rc_context({"svg.hashsalt": "iasa", "svg.fonttype": "path"}):
        for suffix, options in (
            ("png", {"dpi": _PNG_DPI, "metadata": {"Software": None}}),
            ("svg", {"metadata": {"Date": None}}),
        ):
            path = folder / f"{name}.{suffix}"
            write_atomic(path, lambda tmp, s=suffix, o=options: figure.savefig(tmp, format=s, **o))
            paths.append(path)
            # The first save laid the figure out; keep that layout (no second solve).
            figure.set_layout_engine("none")
    return paths


def _new_figure(columns: int, rows: int = 1, width: float = 3.4, height: float = 3.0, **kw):
    # At least 5.5 inches wide, so one panel still has room for the title and legend.
    figure = Figure(figsize=(max(width * columns, 5.5), height * rows), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False, **kw)
    return figure, axes


def _suptitle(figure: Figure, text: str) -> None:
    """A figure title wrapped to the figure's width (a narrow figure must not clip it)."""
    import textwrap

    width = int(figure.get_figwidth() * 11)  # characters of the default title font per inch
    figure.suptitle("\n".join(textwrap.wrap(text, max(width, 30))))


def _method_legend(figure: Figure, methods: Sequence[str], extra: Sequence = ()) -> None:
    from matplotlib.lines import Line2D

    handles = [
        Line2D(
            [],
            [],
            color=METHOD_COLORS.get(m, "black"),
            marker=METHOD_MARKERS.get(m, "o"),
            label=m,
        )
        for m in methods
    ]
    handles = [*handles, *extra]
    fits = max(1, int(figure.get_figwidth() / 1.5))  # about 1.5 inches per entry
    figure.legend(
        handles=handles, loc="outside lower center", ncols=min(len(handles), fits), frameon=False
    )


# -- Figure 2 -----------------------------------------------------------------------------------


def tradeoff_figure(
    copilots: pd.DataFrame,
    metric: str = "return",
    pad: str = "center",
    confidence: float = 0.95,
    actions: str = "discrete",
) -> Figure | None:
    """Figure 2: one panel per pilot, ``metric`` against intervention rate, one curve per
    method (points = settings sorted by rate, mean over seeds, CI over seeds both ways),
    the pilot alone as a dashed line. ``None`` when there are no copilots on ``pad``.
    The title names the copilots' kind of ``actions``."""
    from matplotlib.lines import Line2D

    summary = summarize_settings(main_copilots(copilots, pad), confidence)
    trained = summary[summary["method"] != "none"]
    if trained.empty:
        return None
    alone = pilot_alone_summary(summary)
    pilots = order_pilots(trained["pilot"])
    methods = order_methods(trained["method"])
    figure, axes = _new_figure(len(pilots), sharey=True)
    for ax, pilot in zip(axes[0], pilots, strict=True):
        for method in methods:
            rows = trained[(trained["pilot"] == pilot) & (trained["method"] == method)]
            if rows.empty:
                continue
            rows = rows.sort_values(["intervention_rate", "value"])
            x, y = rows["intervention_rate"].to_numpy(), rows[metric].to_numpy()
            xerr, yerr = ci_error(rows, "intervention_rate"), ci_error(rows, metric)
            ax.errorbar(
                x,
                y,
                xerr=xerr,
                yerr=yerr,
                color=METHOD_COLORS.get(method, "black"),
                marker=METHOD_MARKERS.get(method, "o"),
                markersize=4,
                linewidth=1.3,
                elinewidth=0.8,
                capsize=2,
                alpha=0.9,
            )
        if pilot in alone.index:
            ax.axhline(alone.at[pilot, metric], color="black", linestyle="--", linewidth=1.1)
        ax.set_title(f"{pilot} pilot")
        ax.set_xlabel("intervention rate")
        ax.set_xlim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel(METRIC_LABELS.get(metric, metric))
    if metric in OUTCOMES:
        axes[0, 0].set_ylim(-0.03, 1.03)
    alone_handle = Line2D([], [], color="black", linestyle="--", label="pilot alone")
    _method_legend(figure, methods, [alone_handle])
    seeds = int(trained["seeds"].max())
    _suptitle(
        figure,
        f"{METRIC_LABELS.get(metric, metric).capitalize()} against intervention rate "
        f"({pad} pad; {ACTION_LABELS[actions]}; mean over up to {seeds} seeds, "
        f"{confidence:.0%} bootstrap CIs)",
    )
    return figure


# -- Figure 3 -----------------------------------------------------------------------------------


def position_distribution(
    steps: pd.DataFrame,
    where: pd.Series | np.ndarray | None = None,
    bins: tuple[int, int] = BINS,
    extent: tuple[float, float, float, float] = EXTENT,
) -> np.ndarray:
    """Histogram of the (x, y) positions of ``steps`` (rows where ``where`` is True),
    divided by its total so it sums to 1; all zeros when no row is selected.

    Shape ``(bins[1], bins[0])``: rows are y cells from the bottom, columns x cells
    from the left (``imshow(..., origin="lower")``). Positions outside ``extent``
    are counted in the nearest edge cell, so no step is dropped.
    """
    x = steps["x"].to_numpy(dtype=float)
    y = steps["y"].to_numpy(dtype=float)
    if where is not None:
        mask = np.asarray(where, dtype=bool)
        x, y = x[mask], y[mask]
    x_low, x_high, y_low, y_high = extent
    x_edges = np.linspace(x_low, x_high, bins[0] + 1)
    y_edges = np.linspace(y_low, y_high, bins[1] + 1)
    # Clip into the frame (just inside the upper edge, which histogram2d would drop).
    x = np.clip(x, x_low, np.nextafter(x_high, x_low))
    y = np.clip(y, y_low, np.nextafter(y_high, y_low))
    counts, _, _ = np.histogram2d(y, x, bins=[y_edges, x_edges])
    total = counts.sum()
    return counts / total if total > 0 else counts


@dataclass
class HeatmapPanel:
    """One column of a heat-map figure: its title and its per-step rows."""

    title: str
    steps: pd.DataFrame
    note: str = ""


def figure3_panels(
    positions: pd.DataFrame,
    settings: dict[str, float] | None = None,
    pilot: str = "sensor",
    pad: str = "center",
) -> list[HeatmapPanel]:
    """Figure 3's columns: per method, the steps of ``pilot`` on ``pad`` at the method's
    reference setting, or at the nearest value present (said in the title and note)."""
    settings = FIGURE3_SETTINGS if settings is None else settings
    own = positions["pilot"] == pilot
    if "trained_pilot" in positions:
        own &= positions["trained_pilot"] == pilot
    steps = positions[own & (positions["pad"] == pad) & (positions["method"] != "none")]
    panels = []
    for method in order_methods(steps["method"]):
        mine = steps[steps["method"] == method]
        values = np.sort(mine["value"].dropna().unique())
        if not len(values):
            continue
        wanted = settings.get(method, float(values[0]))
        chosen = float(values[np.argmin(np.abs(values - wanted))])
        parameter = str(mine["parameter"].iloc[0])
        title = setting_label(method, parameter, chosen)
        note = ""
        if not np.isclose(chosen, wanted):
            title += f"\n(nearest to {wanted:g}, not in results)"
            note = f"{method}: {wanted:g} is not in these results; shown at the nearest, {chosen:g}"
        panels.append(HeatmapPanel(title, mine[np.isclose(mine["value"], chosen)], note))
    return panels


def _draw_pad(ax, pad_x: float) -> None:
    left, right = pad_x - PAD_HALF_WIDTH, pad_x + PAD_HALF_WIDTH
    ax.plot([left, right], [0.005, 0.005], color="cyan", linewidth=3, solid_capstyle="butt")
    for flag in (left, right):
        ax.plot([flag, flag], [0.0, 0.08], color="cyan", linewidth=1.2)


def heatmap_figure(
    panels: Sequence[HeatmapPanel],
    title: str = "Where interventions happen",
    pad_x: float | None = 0.0,
    bins: tuple[int, int] = BINS,
    extent: tuple[float, float, float, float] = EXTENT,
) -> Figure | None:
    """Top row: where interventions happened; bottom row: all visited positions; one
    column per panel. Each map is a distribution (sums to 1); the colour scale is
    shared along a row. ``pad_x`` marks the pad (``None`` for no mark, e.g. random pads).

    Works on any per-step table with x, y and intervened columns (sweep positions or
    a play session's steps)."""
    if not panels:
        return None
    maps = [
        [
            position_distribution(p.steps, p.steps["intervened"].astype(bool), bins, extent)
            for p in panels
        ],
        [position_distribution(p.steps, None, bins, extent) for p in panels],
    ]
    figure, axes = _new_figure(len(panels), 2, width=3.3, height=2.7, sharex=True, sharey=True)
    row_titles = ("intervention positions", "visited positions")
    for row, row_maps in enumerate(maps):
        top = max(float(m.max()) for m in row_maps) or 1.0
        for column, (ax, distribution) in enumerate(zip(axes[row], row_maps, strict=True)):
            panel = panels[column]
            image = ax.imshow(
                distribution,
                origin="lower",
                extent=extent,
                aspect="auto",
                cmap="magma",
                vmin=0.0,
                vmax=top,
                interpolation="nearest",
            )
            if pad_x is not None:
                _draw_pad(ax, pad_x)
            count = (
                int(panel.steps["intervened"].astype(bool).sum()) if row == 0 else len(panel.steps)
            )
            what = "interventions" if row == 0 else "steps"
            ax.text(
                0.02,
                0.97,
                f"{count:,} {what}",
                transform=ax.transAxes,
                va="top",
                color="white",
                fontsize=8,
            )
            if row == 0:
                ax.set_title(panel.title, fontsize=9)
            if row == 1:
                ax.set_xlabel("x (normalised)")
                ax.set_xticks([-0.8, -0.4, 0.0, 0.4, 0.8])
            if column == 0:
                ax.set_ylabel(f"{row_titles[row]}\ny (normalised)")
        figure.colorbar(image, ax=list(axes[row]), shrink=0.9, pad=0.01, label="share of the map")
    _suptitle(figure, title)
    return figure


def figure3(positions: pd.DataFrame, actions: str = "discrete") -> tuple[Figure | None, list[str]]:
    """Figure 3 from a positions table: sensor pilot, centre pad, reference settings.
    Returns the figure (``None`` when nothing matches) and notes on substituted settings."""
    panels = figure3_panels(positions)
    notes = [p.note for p in panels if p.note]
    title = (
        f"Sensor pilot, centre pad, {ACTION_LABELS[actions]}: where interventions happen (top) "
        "and positions visited (bottom)"
    )
    return heatmap_figure(panels, title), notes


def sensor_sides(positions: pd.DataFrame, margin: float = 0.1) -> tuple[float, float] | None:
    """Share of Figure 3's interventions left of ``-margin`` and right of ``+margin``
    (pad-relative x, pooled over methods); ``None`` without interventions."""
    panels = figure3_panels(positions)
    if not panels:
        return None
    steps = pd.concat([p.steps for p in panels])
    x = steps.loc[steps["intervened"].astype(bool), "x"].to_numpy(dtype=float)
    if not len(x):
        return None
    return float((x < -margin).mean()), float((x > margin).mean())


# -- Training curves and the adaptive method ------------------------------------------------------


def binned_curves(
    training: pd.DataFrame, metric: str, bins: int = 40, by: Sequence[str] | None = None
) -> pd.DataFrame:
    """Training curves smoothed and averaged over seeds.

    Steps are cut into ``bins`` equal intervals of ``[0, max step]``; each seed's
    episodes are averaged within an interval, then the seeds are averaged
    (seeds without an episode in an interval are left out of it). Returns columns
    ``by`` (default pilot, pad, method, parameter, value), ``step`` (the interval's
    centre), ``metric`` and ``seeds``.
    """
    by = list(by or ("pilot", "pad", "method", "parameter", "value"))
    top = float(training["step"].max())
    edges = np.linspace(0.0, top, bins + 1)
    index = np.clip(np.searchsorted(edges, training["step"], side="left") - 1, 0, bins - 1)
    table = training.assign(_bin=index)
    per_seed = table.groupby([*by, "seed", "_bin"], dropna=False)[metric].mean().reset_index()
    curve = (
        per_seed.groupby([*by, "_bin"], dropna=False)[metric]
        .agg(["mean", "size"])
        .reset_index()
        .rename(columns={"mean": metric, "size": "seeds"})
    )
    curve["step"] = (edges[curve["_bin"]] + edges[curve["_bin"] + 1]) / 2
    return curve.drop(columns="_bin")[[*by, "step", metric, "seeds"]]


def _value_colors(values: Sequence[float]) -> dict[float, tuple]:
    colormap = matplotlib.colormaps["viridis"]
    values = sorted(values)
    span = max(1, len(values) - 1)
    return {v: colormap(0.9 * i / span) for i, v in enumerate(values)}


def _labelled(values: Sequence[float], most: int = 6) -> set[float]:
    """The values whose lines get a legend entry: all, or ``most`` spread evenly (ends kept);
    the colour scale orders the rest."""
    values = sorted(values)
    if len(values) <= most:
        return set(values)
    return {values[i] for i in np.linspace(0, len(values) - 1, most).round().astype(int)}


def training_figure(
    training: pd.DataFrame,
    metric: str = "return",
    pad: str = "center",
    bins: int = 40,
    actions: str = "discrete",
) -> Figure | None:
    """Training curves of ``metric`` against step: one row per pilot, one column per
    method, one line per setting (mean over seeds, binned). ``None`` without rows."""
    table = training[(training["pad"] == pad) & (training["method"] != "none")]
    if table.empty:
        return None
    curves = binned_curves(table, metric, bins)
    pilots, methods = order_pilots(curves["pilot"]), order_methods(curves["method"])
    figure, axes = _new_figure(len(methods), len(pilots), 3.3, 2.5, sharex=True, sharey="row")
    for row, pilot in enumerate(pilots):
        for column, method in enumerate(methods):
            ax = axes[row, column]
            mine = curves[(curves["pilot"] == pilot) & (curves["method"] == method)]
            colors = _value_colors(mine["value"].unique())
            labelled = _labelled(mine["value"].unique())
            for value, curve in mine.groupby("value", sort=True):
                name = str(curve["parameter"].iloc[0])
                parameter = PARAMETER_LABELS.get(name, name)
                ax.plot(
                    curve["step"],
                    curve[metric],
                    color=colors[value],
                    linewidth=1.3,
                    label=f"{parameter} = {value:g}" if value in labelled else "_nolegend_",
                )
            if row == 0:
                ax.set_title(method)
            if row == len(pilots) - 1:
                ax.set_xlabel("training step")
            if column == 0:
                ax.set_ylabel(f"{pilot} pilot\n{METRIC_LABELS.get(metric, metric)}")
            if metric == "intervention_rate":
                ax.set_ylim(-0.03, 1.03)
            ax.grid(alpha=0.3)
            if row == 0 and len(mine):  # the settings are the same in every row
                ax.legend(fontsize=7, frameon=False)
    _suptitle(
        figure,
        f"Training: {METRIC_LABELS.get(metric, metric)} per training episode "
        f"({pad} pad; {ACTION_LABELS[actions]}; mean over seeds in {bins} step bins)",
    )
    return figure


def adaptive_figure(
    copilots: pd.DataFrame,
    training: pd.DataFrame | None = None,
    pad: str = "center",
    confidence: float = 0.95,
    actions: str = "discrete",
) -> Figure | None:
    """The adaptive method: achieved intervention rate against its target (y = x dashed),
    with the conditioned copilot calibrated to each target (dotted, hollow markers) when
    present, and, with ``training``, lambda over training per target, one panel per pilot."""
    summary = summarize_settings(main_copilots(copilots, pad), confidence)
    adaptive = summary[summary["method"] == "adaptive"]
    calibrated = summary[
        (summary["method"] == "conditioned") & (summary["parameter"] == "target_rate")
    ]
    if adaptive.empty and calibrated.empty:
        return None
    curves = None
    if training is not None:
        rows = training[(training["method"] == "adaptive") & (training["pad"] == pad)]
        curves = binned_curves(rows, "penalty") if len(rows) else None
    lambda_pilots = [] if curves is None else order_pilots(curves["pilot"])
    figure, axes = _new_figure(1 + len(lambda_pilots), width=3.5, height=3.2)
    ax = axes[0, 0]
    ax.plot([0, 1], [0, 1], color="black", linestyle="--", linewidth=1, label="achieved = target")
    for table, style, what in (
        (adaptive, {"marker": "o"}, "adaptive"),
        (calibrated, {"marker": "v", "linestyle": ":", "markerfacecolor": "none"}, "conditioned"),
    ):
        for pilot in order_pilots(table["pilot"]):
            rows = table[table["pilot"] == pilot].sort_values("value")
            rate = rows["intervention_rate"].to_numpy()
            yerr = ci_error(rows, "intervention_rate")
            ax.errorbar(
                rows["value"],
                rate,
                yerr=yerr,
                markersize=4,
                capsize=2,
                color=PILOT_COLORS.get(pilot),
                label=f"{pilot}, {what}",
                **style,
            )
    ax.set(xlim=(-0.03, 1.03), ylim=(-0.03, 1.03), xlabel="target intervention rate")
    ax.set_ylabel("achieved intervention rate (evaluation)")
    ax.set_title("Achieved rate against target")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, frameon=False)
    for ax, pilot in zip(axes[0, 1:], lambda_pilots, strict=True):
        mine = curves[curves["pilot"] == pilot]
        colors = _value_colors(mine["value"].unique())
        labelled = _labelled(mine["value"].unique())
        for value, curve in mine.groupby("value", sort=True):
            label = f"target {value:g}" if value in labelled else "_nolegend_"
            ax.plot(curve["step"], curve["penalty"], color=colors[value], label=label)
        ax.set_title(f"\u03bb during training, {pilot} pilot")
        ax.set_xlabel("training step")
        ax.set_ylabel("\u03bb")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, frameon=False)
    title = (
        f"Adaptive penalty ({pad} pad; {ACTION_LABELS[actions]}; mean over seeds, "
        f"{confidence:.0%} bootstrap CIs)"
    )
    if curves is None:
        title += "; \u03bb over training: not in these results"
    _suptitle(figure, title)
    return figure


# -- all figures ----------------------------------------------------------------------------------


@dataclass
class FigureOutcome:
    """One figure of a results folder: the files written, or why it was not drawn."""

    name: str
    title: str
    caption: str
    paths: list[Path] = field(default_factory=list)
    missing: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def png(self) -> Path | None:
        return next((p for p in self.paths if p.suffix == ".png"), None)


NOT_IN_RESULTS = "not in these results"


def make_figures(results: Results, out: str | Path) -> list[FigureOutcome]:
    """Draw every figure of ``results`` into ``out`` (PNG + SVG); skipped ones say why."""
    out = Path(out)
    outcomes = []

    def emit(name: str, title: str, caption: str, figure: Figure | None, why: str, notes=()):
        outcome = FigureOutcome(name, title, caption, notes=list(notes))
        if figure is None:
            outcome.missing = why
        else:
            outcome.paths = save_figure(figure, out, name)
        outcomes.append(outcome)

    copilots, training, positions = results.copilots, results.training, results.positions
    actions, kind = results.actions, f" ({results.actions_label})"
    intervention = f"An intervention is a step where {INTERVENTION_MEANING[actions]}."
    no_main = f"{NOT_IN_RESULTS} (no copilots flown by their own pilot on the centre pad)"
    for metric, label in (("return", "task return"), ("success", "success rate")):
        emit(
            f"figure2_{metric}",
            f"Figure 2: {label} against intervention rate{kind}",
            f"Mean over seeds of each setting's {label} against its intervention rate, "
            "one curve per method (points are settings, sorted by intervention rate); "
            "error bars are 95% bootstrap confidence intervals over seeds in both "
            f"directions; the dashed line is the pilot flying alone. {intervention}",
            tradeoff_figure(copilots, metric, actions=actions),
            no_main,
        )

    if positions is None:
        emit("figure3_positions", "Figure 3: positions", "", None, f"positions: {NOT_IN_RESULTS}")
    else:
        figure, notes = figure3(positions, actions)
        emit(
            "figure3_positions",
            "Figure 3: where interventions happen "
            f"(sensor pilot, centre pad; {results.actions_label})",
            "Histograms of the lander's normalised (x, y) position when the copilot "
            "decided: top row, steps where it intervened; bottom row, every step. "
            f"{intervention} "
            "As in the paper, each map is divided by its total, so its cells sum to 1 "
            "(a distribution over positions); the colour scale is shared along a row. "
            "Positions outside the frame count in its edge cells. The cyan mark is the pad. "
            "Settings: "
            + ", ".join(f"{m} {v:g}" for m, v in FIGURE3_SETTINGS.items())
            + " (the paper's, with discrete actions), or the nearest value in these results.",
            figure,
            f"{NOT_IN_RESULTS} (no sensor-pilot positions on the centre pad)",
            notes,
        )

    emit(
        "adaptive_target",
        f"Adaptive penalty: achieved rate and \u03bb{kind}",
        "Left: the adaptive method's achieved evaluation intervention rate against its "
        "target (mean over seeds, 95% bootstrap CI; dashed: achieved = target). Right: "
        "\u03bb during training per target, mean over seeds in step bins.",
        adaptive_figure(copilots, training, actions=actions),
        f"{NOT_IN_RESULTS} (no adaptive copilots on the centre pad)",
        []
        if training is not None
        else [f"\u03bb over training: training.parquet {NOT_IN_RESULTS}"],
    )

    for metric in ("return", "intervention_rate"):
        label = METRIC_LABELS[metric]
        emit(
            f"training_{metric}",
            f"Training curves: {label}{kind}",
            f"Training {label} per episode against the training step, one row per pilot, "
            "one column per method, one line per setting; mean over seeds of each "
            "seed's episodes within equal step bins (centre pad).",
            None if training is None else training_figure(training, metric, actions=actions),
            f"training: {NOT_IN_RESULTS}",
        )
    return outcomes
