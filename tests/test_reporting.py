"""Figures, comparison tables and the report, from a fixed synthetic results folder."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import matplotlib.image
import numpy as np
import pandas as pd
import pytest
import typer
from reporting_fixtures import CROSS_SETTING, write_results_folder
from typer.testing import CliRunner

from iasa.errors import ConfigError
from iasa.reporting.commands import register
from iasa.reporting.comparisons import (
    REDDY_2018_RETURN,
    best_return_at_rate,
    cross_evaluation,
    lowest_rate_for_return,
    qualitative_findings,
    summarize_settings,
)
from iasa.reporting.figures import (
    BINS,
    HeatmapPanel,
    binned_curves,
    figure3_panels,
    heatmap_figure,
    position_distribution,
)
from iasa.reporting.report import build_report
from iasa.reporting.results import load_results
from iasa.stats import bootstrap_ci

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FIGURES = (
    "figure2_return",
    "figure2_success",
    "figure3_positions",
    "adaptive_target",
    "training_return",
    "training_intervention_rate",
)


# -- hand-made per-copilot tables -----------------------------------------------------------------


def copilot_rows(pilot, method, parameter, value, returns, rates, pad="center", trained=None):
    """One row per seed: the per-copilot table a sweep writes (columns that matter here)."""
    return [
        {
            "pilot": pilot,
            "trained_pilot": pilot if trained is None else trained,
            "pad": pad,
            "method": method,
            "parameter": parameter,
            "value": value,
            "seed": seed,
            "return": r,
            "intervention_rate": rate,
            "success": float(r > 150),
            "off_pad": float(100 < r <= 150),
            "crash": float(r < 0),
            "timeout": float(0 <= r <= 100),
        }
        for seed, (r, rate) in enumerate(zip(returns, rates, strict=True))
    ]


@pytest.fixture
def hand_made() -> pd.DataFrame:
    rows = [
        *copilot_rows("laggy", "none", "none", np.nan, [20.0], [0.0]),
        # penalty: 0.1 and 5 reach 200; 5 is the cheaper one. 1 stays under 200.
        *copilot_rows("laggy", "penalty", "penalty", 0.1, [210.0, 230.0], [0.50, 0.60]),
        *copilot_rows("laggy", "penalty", "penalty", 1.0, [190.0, 200.0], [0.20, 0.20]),
        *copilot_rows("laggy", "penalty", "penalty", 5.0, [205.0, 215.0], [0.30, 0.32]),
        # tolerance never reaches 200; two settings tie on return 150 (the cheaper wins).
        *copilot_rows("laggy", "tolerance", "alpha", 0.2, [140.0, 160.0], [0.25, 0.27]),
        *copilot_rows("laggy", "tolerance", "alpha", 0.8, [150.0, 150.0], [0.10, 0.10]),
        # not main rows: a cross-evaluation and a random-pad copilot, both "better": ignored.
        *copilot_rows("laggy", "penalty", "penalty", 9.0, [300.0, 300.0], [0.0, 0.0], "random"),
        *copilot_rows(
            "laggy", "penalty", "penalty", 9.0, [300.0, 300.0], [0.0, 0.0], trained="noisy"
        ),
    ]
    return pd.DataFrame(rows)


def test_lowest_rate_for_return_picks_the_cheapest_setting_that_reaches_the_target(hand_made):
    table = lowest_rate_for_return(hand_made, 200.0).set_index("method")
    penalty = table.loc["penalty"]
    assert penalty["reached"] and penalty["value"] == 5.0
    assert penalty["return"] == pytest.approx(210.0)
    assert penalty["intervention_rate"] == pytest.approx(0.31)
    low, high = bootstrap_ci(np.array([0.30, 0.32]))
    assert (penalty["intervention_rate_low"], penalty["intervention_rate_high"]) == (low, high)
    assert not table.loc["tolerance", "reached"]
    assert np.isnan(table.loc["tolerance", "value"])
    assert list(table.index) == ["tolerance", "penalty"]  # display order; no "none" row


def test_lowest_rate_for_return_is_the_cheapest_at_a_lower_target(hand_made):
    table = lowest_rate_for_return(hand_made, 150.0).set_index("method")
    assert table.loc["penalty", "value"] == 1.0  # 195 at 20%
    assert table.loc["tolerance", "value"] == 0.8  # 150 reaches 150 exactly, at 10%


def test_best_return_at_rate_picks_the_best_setting_under_the_rate(hand_made):
    table = best_return_at_rate(hand_made, 0.3).set_index("method")
    assert table.loc["penalty", "value"] == 1.0  # 5 (31%) is over the limit
    assert table.loc["penalty", "return"] == pytest.approx(195.0)
    assert table.loc["tolerance", "value"] == 0.8  # ties 150 with 0.2, at a lower rate
    assert table.loc["tolerance", "intervention_rate"] == pytest.approx(0.10)


def test_best_return_at_rate_counts_a_mean_equal_to_the_target():
    rows = copilot_rows("noisy", "budget", "budget", 25.0, [100.0] * 3, [0.1] * 3)
    table = best_return_at_rate(pd.DataFrame(rows), 0.1)  # mean of 0.1s is 0.1000...02
    assert table["reached"].tolist() == [True]


def test_best_return_at_rate_without_eligible_setting_is_not_reached(hand_made):
    table = best_return_at_rate(hand_made, 0.05).set_index("method")
    assert not table["reached"].any()


def findings_of(rows: list[dict], sides: tuple[float, float] | None = None) -> pd.Series:
    table = qualitative_findings(pd.DataFrame(rows), 200.0, interventions_left_right=sides)
    return table.set_index("finding")["holds"]


def test_findings_count_a_conditioned_copilot_as_the_penalty_method():
    rows = [
        *copilot_rows("laggy", "none", "none", np.nan, [20.0], [0.0]),
        *copilot_rows("laggy", "tolerance", "alpha", 0.7, [205.0, 205.0], [0.40, 0.40]),
        *copilot_rows("laggy", "conditioned", "penalty", 5.0, [210.0, 220.0], [0.10, 0.12]),
        *copilot_rows("laggy", "budget", "budget", 50.0, [10.0, 12.0], [0.20, 0.20]),
    ]
    holds = findings_of(rows, sides=(0.3, 0.25))
    cheapest = "the penalty method reaches a return of 200 at the lowest intervention rate"
    assert holds[cheapest] is True
    assert bool(holds["the budget method does poorly with the laggy pilot"])
    # budget (10-12) does not beat the pilot alone (20): not every method improves it
    assert not holds["every method improves most pilots"]
    assert bool(holds["with the sensor pilot, interventions concentrate on both sides of the pad"])
    # the tolerance copilot now reaches 200 at a lower rate than the conditioned one
    rows[1:3] = copilot_rows("laggy", "tolerance", "alpha", 0.7, [205.0, 205.0], [0.05, 0.05])
    assert findings_of(rows)[cheapest] is False


def test_findings_say_cannot_tell_without_the_evidence():
    rows = copilot_rows("laggy", "tolerance", "alpha", 0.7, [100.0, 120.0], [0.3, 0.3])
    holds = findings_of(rows)
    cheapest = "the penalty method reaches a return of 200 at the lowest intervention rate"
    sides = "with the sensor pilot, interventions concentrate on both sides of the pad"
    assert holds[cheapest] is None  # nobody reaches 200
    assert holds[sides] is None


def test_summarize_settings_means_and_cis_over_seeds(hand_made):
    summary = summarize_settings(hand_made)
    row = summary[(summary["method"] == "penalty") & (summary["value"] == 0.1)].iloc[0]
    assert row["seeds"] == 2 and row["return"] == pytest.approx(220.0)
    assert (row["return_low"], row["return_high"]) == bootstrap_ci(np.array([210.0, 230.0]))
    alone = summary[summary["method"] == "none"].iloc[0]
    assert alone["return"] == alone["return_low"] == alone["return_high"] == 20.0


def test_cross_evaluation_matrix_rows_trained_columns_tested():
    rows = [
        *copilot_rows("sensor", "none", "none", np.nan, [-150.0], [0.0], "random", "none"),
        *copilot_rows("laggy", "none", "none", np.nan, [30.0], [0.0], "random", "none"),
        *copilot_rows("sensor", "tolerance", "alpha", 0.6, [90.0, 94.0], [0.2, 0.2], "random"),
        *copilot_rows(
            "laggy", "tolerance", "alpha", 0.6, [50.0, 54.0], [0.2, 0.2], "random", "sensor"
        ),
        *copilot_rows("laggy", "tolerance", "alpha", 0.6, [70.0, 80.0], [0.2, 0.2], "random"),
        # a centre-pad copilot is no part of the cross-evaluation
        *copilot_rows("laggy", "tolerance", "alpha", 0.6, [999.0], [0.2]),
    ]
    (matrix,) = cross_evaluation(pd.DataFrame(rows))
    assert (matrix.method, matrix.value) == ("tolerance", 0.6)
    assert list(matrix.returns.index) == ["none", "sensor", "laggy"]
    assert list(matrix.returns.columns) == ["sensor", "laggy"]
    assert matrix.returns.at["none", "sensor"] == -150.0
    assert matrix.returns.at["sensor", "sensor"] == 92.0
    assert matrix.returns.at["sensor", "laggy"] == 52.0
    assert matrix.returns.at["laggy", "laggy"] == 75.0
    assert np.isnan(matrix.returns.at["laggy", "sensor"])  # never evaluated
    assert matrix.crash.at["none", "sensor"] == 1.0
    assert REDDY_2018_RETURN.at["sensor", "sensor"] == 92.0


# -- heat maps and curves ----------------------------------------------------------------------


def test_position_distribution_sums_to_one_and_keeps_positions_outside_the_frame():
    steps = pd.DataFrame(
        {
            "x": [-0.99, 0.0, 0.01, 2.0, 0.5],
            "y": [0.01, 0.7, 0.7, 3.0, -0.2],
            "intervened": [True, False, True, True, False],
        }
    )
    visits = position_distribution(steps)
    assert visits.shape == (BINS[1], BINS[0])
    assert visits.sum() == pytest.approx(1.0)
    assert visits[0, 0] == pytest.approx(0.2)  # bottom-left cell
    assert visits[-1, -1] == pytest.approx(0.2)  # (2, 3) clipped into the top-right cell
    interventions = position_distribution(steps, steps["intervened"])
    assert interventions.sum() == pytest.approx(1.0)
    assert interventions[0, 0] == pytest.approx(1 / 3)
    assert position_distribution(steps, np.zeros(5, bool)).sum() == 0.0


def test_figure3_uses_the_nearest_setting_and_says_so(results_folder):
    panels = figure3_panels(load_results(results_folder).positions)
    titles = {p.title.split(",")[0].split(" =")[0]: p for p in panels}
    assert list(titles) == ["tolerance", "budget", "penalty", "adaptive"]
    penalty = titles["penalty"]
    assert set(penalty.steps["value"]) == {2.0} and "nearest to 5" in penalty.title
    assert set(titles["budget"].steps["value"]) == {50.0} and not titles["budget"].note


def test_heatmap_figure_takes_a_steps_table_like_a_play_session():
    rng = np.random.default_rng(0)
    steps = pd.DataFrame(
        {
            "x": rng.uniform(-1, 1, 50),
            "y": rng.uniform(0, 1.5, 50),
            "intervened": rng.random(50) < 0.3,
        }
    )
    figure = heatmap_figure([HeatmapPanel("human + copilot", steps)], pad_x=None)
    assert len(figure.axes) == 4  # two maps and their colour bars


def test_binned_curves_average_within_bins_then_over_seeds():
    training = pd.DataFrame(
        {
            "step": [10, 20, 90, 100, 10, 95],
            "return": [0.0, 2.0, 10.0, 20.0, 4.0, 30.0],
            "pilot": "laggy",
            "pad": "center",
            "method": "penalty",
            "parameter": "penalty",
            "value": 1.0,
            "seed": [0, 0, 0, 0, 1, 1],
        }
    )
    curve = binned_curves(training, "return", bins=2)
    assert curve["step"].tolist() == [25.0, 75.0]
    # bin 1: seed 0 -> 1, seed 1 -> 4; bin 2: seed 0 -> 15, seed 1 -> 30
    assert curve["return"].tolist() == [2.5, 22.5]
    assert curve["seeds"].tolist() == [2, 2]


# -- results folders ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def results_folder(tmp_path_factory) -> Path:
    return write_results_folder(tmp_path_factory.mktemp("results"))


@pytest.fixture(scope="module")
def report(results_folder):
    return build_report(results_folder)


def test_load_results_of_a_folder_that_is_not_one_names_the_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="is not a folder"):
        load_results(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match=r"episodes\.parquet is missing"):
        load_results(tmp_path)
    folder = write_results_folder(tmp_path / "r", positions=False, training=False, cross=False)
    (folder / "sweep.json").unlink()
    with pytest.raises(ConfigError, match=r"sweep\.json is missing") as error:
        load_results(folder)
    assert str(folder) in str(error.value)


def test_load_results_rejects_unreadable_or_incomplete_tables(tmp_path):
    folder = write_results_folder(tmp_path, positions=False, training=False, cross=False)
    table = pd.read_parquet(folder / "copilots.parquet").drop(columns=["intervention_rate"])
    table.to_parquet(folder / "copilots.parquet")
    with pytest.raises(ConfigError, match=r"missing column.*intervention_rate"):
        load_results(folder)
    (folder / "copilots.parquet").write_text("not parquet")
    with pytest.raises(ConfigError, match="not a readable Parquet"):
        load_results(folder)


def test_load_results_treats_empty_optional_tables_as_absent(tmp_path):
    folder = write_results_folder(tmp_path, positions=False, training=False, cross=False)
    pd.DataFrame().to_parquet(folder / "positions.parquet")  # what a sweep writes for none
    results = load_results(folder)
    assert results.positions is None and results.training is None
    assert results.notes == [
        "positions.parquet: not in these results",
        "training.parquet: not in these results",
    ]


def test_load_results_rejects_a_sweep_file_that_is_not_an_object(tmp_path):
    folder = write_results_folder(tmp_path, positions=False, training=False, cross=False)
    (folder / "sweep.json").write_text("[1, 2]")
    with pytest.raises(ConfigError, match="JSON object"):
        load_results(folder)


def test_an_old_layout_folder_is_read_by_meaning_and_its_unknowns_are_said(
    tmp_path, results_folder
):
    old = load_results(write_results_folder(tmp_path / "old", old_layout=True))
    new = load_results(results_folder)
    for name in ("episodes", "training"):
        for column in ("return", "penalised_return"):
            pd.testing.assert_series_equal(
                getattr(old, name)[column], getattr(new, name)[column], check_names=False
            )
    assert "raw_return" not in old.episodes and "raw_return" not in old.training
    assert old.copilots["off_pad"].isna().all()
    assert (old.copilots["crash"] >= new.copilots["crash"]).all()
    assert any("written before off_pad" in note for note in old.notes)
    assert not any("off_pad" in note for note in new.notes)
    text = build_report(old, tmp_path / "report").markdown.read_text()
    assert "written before off_pad" in text


def test_figure2_table_keeps_off_pad_landings_apart_from_crashes(report, results_folder):
    copilots = pd.read_parquet(results_folder / "copilots.parquet")
    assert copilots["off_pad"].sum() > 0 and copilots["crash"].sum() > 0
    text = report.markdown.read_text()
    header = next(line for line in text.splitlines() if line.startswith("| pilot | method |"))
    assert "| return IQM |" in header and "| off pad | crash |" in header


def test_report_writes_html_markdown_and_every_figure(report, results_folder):
    folder = results_folder / "report"
    assert report.html == folder / "report.html" and report.markdown == folder / "summary.md"
    for name in FIGURES:
        png, svg = folder / f"{name}.png", folder / f"{name}.svg"
        assert png.read_bytes()[:8] == PNG_SIGNATURE
        image = matplotlib.image.imread(png)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
        root = ET.parse(svg).getroot()
        assert root.tag.endswith("svg")
        assert root.find(".//{http://www.w3.org/2000/svg}path") is not None
    assert not list(folder.glob(".*.tmp"))  # atomic writes leave no temporary file


def test_report_html_is_self_contained_and_holds_the_tables_numbers(report, results_folder):
    text = report.html.read_text()
    assert text.count("data:image/png;base64,") == len(FIGURES)
    assert 'src="http' not in text and "<link" not in text
    copilots = pd.read_parquet(results_folder / "copilots.parquet")
    main = copilots[
        (copilots["pad"] == "center") & (copilots["pilot"] == copilots["trained_pilot"])
    ]
    laggy_penalty = main[(main["pilot"] == "laggy") & (main["method"] == "penalty")]
    setting = laggy_penalty[laggy_penalty["value"] == 2.0]
    assert f"{setting['return'].mean():.1f}" in text
    assert f"{setting['intervention_rate'].mean():.1%}" in text
    alone = copilots[(copilots["method"] == "none") & (copilots["pad"] == "center")]
    assert f"{alone.set_index('pilot').at['sensor', 'return']:.1f}" in text
    # The cross-evaluation: laggy-trained copilots flown by the sensor pilot, rounded as printed.
    method, _, value = CROSS_SETTING
    cross = copilots[
        (copilots["pad"] == "random")
        & (copilots["method"] == method)
        & (copilots["value"] == value)
        & (copilots["trained_pilot"] == "laggy")
        & (copilots["pilot"] == "sensor")
    ]
    assert f"<td>{cross['return'].mean():.0f}</td>" in text
    assert "<td>92 (0.46/0.31)</td>" in text  # Reddy's diagonal beside ours
    assert "<th>noop (their none)</th>" in text
    sweep = json.loads((results_folder / "sweep.json").read_text())
    assert "3,723.5 s (1:02:04)" in text and sweep["preset"] in text
    assert "nearest, 2" in text  # Figure 3's substituted penalty is said


def test_report_markdown_references_figures_next_to_it(report):
    text = report.markdown.read_text()
    for name in FIGURES:
        assert f"]({name}.png)" in text
        assert (report.markdown.parent / f"{name}.png").exists()
    assert "| laggy | penalty | penalty = 2 | 2 |" in text


# -- the commands ---------------------------------------------------------------------------------


@pytest.fixture
def app() -> typer.Typer:
    app = typer.Typer()

    @app.command()
    def version() -> None:  # a second command, so typer keeps subcommand names
        pass

    register(app)
    return app


@pytest.fixture(scope="module")
def sparse_folder(tmp_path_factory) -> Path:
    """Results without positions, training curves or cross-evaluations."""
    folder = tmp_path_factory.mktemp("sparse")
    return write_results_folder(folder, positions=False, training=False, cross=False)


def test_report_command_without_optional_tables_says_so(app, sparse_folder):
    arguments = ["report", str(sparse_folder), "--target-rate", "0.2", "--target-return", "150"]
    result = CliRunner().invoke(app, arguments)
    assert result.exit_code == 0, result.output
    folder = sparse_folder / "report"
    text = (folder / "report.html").read_text()
    assert text.count("not in these results") >= 4  # Figure 3, 2 training, cross-evaluation
    assert "at most 20%" in text and "at least 150" in text and "at most 10%" not in text
    assert "skipped figure3_positions" in result.output
    assert (folder / "figure2_return.png").exists() and (folder / "adaptive_target.svg").exists()
    assert not (folder / "figure3_positions.png").exists()
    assert "not in these results" in (folder / "summary.md").read_text()


def test_figures_command_writes_png_and_svg(app, sparse_folder, tmp_path):
    result = CliRunner().invoke(app, ["figures", str(sparse_folder), "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f"{name}.{suffix}"
        for name in ("adaptive_target", "figure2_return", "figure2_success")
        for suffix in ("png", "svg")
    ]


def test_report_command_rejects_a_target_rate_above_one(app, sparse_folder):
    result = CliRunner().invoke(app, ["report", str(sparse_folder), "--target-rate", "5"])
    assert isinstance(result.exception, ConfigError)
    assert "--target-rate" in str(result.exception)


def test_report_command_on_a_folder_that_is_not_results_raises_config_error(app, tmp_path):
    result = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert isinstance(result.exception, ConfigError)
    assert "episodes.parquet is missing" in str(result.exception)
