"""The benchmark scripts still run against the package: each starts (``--help``), and the
person-in-the-loop ones fly tiny budgets with untrained copilots and write their tables.

What they measure is not tested here (a benchmark's numbers are its own output); that
they import, parse and write what their docstrings say is.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from play_helpers import save_constant_piece, save_random_copilot, save_sac_copilot

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
SCRIPTS = sorted(BENCHMARKS.glob("*.py"))
TIMEOUT = 300


def run_script(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(BENCHMARKS / script), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        check=False,
    )


def test_every_benchmark_script_starts(tmp_path: Path) -> None:
    """One process imports each script as ``__main__`` with ``--help`` (argparse exits 0):
    a name a script imports from ``iasa`` that no longer exists fails here."""
    code = (
        "import runpy, sys\n"
        f"sys.path.insert(0, {str(BENCHMARKS)!r})\n"
        "failed = []\n"
        "for path in sys.argv[1:]:\n"
        "    sys.argv = [path, '--help']\n"
        "    try:\n"
        "        runpy.run_path(path, run_name='__main__')\n"
        "    except SystemExit as stop:\n"
        "        if stop.code not in (0, None):\n"
        "            failed.append(path)\n"
        "    else:\n"
        "        failed.append(path + ' (no --help)')\n"
        "print('FAILED', failed)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, *map(str, SCRIPTS)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "FAILED []" in done.stdout, done.stdout[-2000:]
    assert len(SCRIPTS) >= 17


@pytest.fixture(scope="module")
def copilots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two untrained penalty copilots (seeds 0 and 1) in ``plain/`` and two in
    ``relabelled/`` (the same seeds: the sets pair by seed)."""
    root = tmp_path_factory.mktemp("copilots")
    for folder in ("plain", "relabelled"):
        for seed in (0, 1):
            save_random_copilot(root / folder / f"s{seed}", "penalty", seed=seed)
    return root


def test_finetune_scripted_writes_every_setting_copilot_and_phase(
    copilots: Path, tmp_path: Path
) -> None:
    models = [str(copilots / "plain" / s) for s in ("s0", "s1")]
    done = run_script(
        "finetune_scripted.py",
        "--copilots",
        *models,
        "--learn-episodes",
        "1",
        "--eval-episodes",
        "2",
        "--setting",
        "default",
        "--setting",
        "penalty=0.1",
        "--out",
        "t.csv",
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    table = pd.read_csv(tmp_path / "t.csv", keep_default_na=False)
    phases = table.groupby(["setting", "phase"]).size().to_dict()
    assert phases == {
        ("", "person alone"): 1,
        ("", "without fine-tuning"): 2,
        ("default", "fine-tuned"): 2,
        ("penalty=0.1", "fine-tuned"): 2,
    }
    assert "paired difference" in done.stdout
    bad = run_script(
        "finetune_scripted.py", "--copilots", *models, "--setting", "x=1", cwd=tmp_path
    )
    assert bad.returncode != 0 and "is not field=value" in bad.stderr


def test_relabel_pilot_transfer_pairs_the_two_sets_by_seed(copilots: Path, tmp_path: Path) -> None:
    plain = [str(copilots / "plain" / s) for s in ("s0", "s1")]
    relabelled = [str(copilots / "relabelled" / s) for s in ("s0", "s1")]
    args = ("--pilots", "noop", "--episodes", "2", "--out", "r.csv")
    done = run_script(
        "relabel_pilot_transfer.py", "--plain", *plain, "--relabelled", *relabelled, *args,
        cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    table = pd.read_csv(tmp_path / "r.csv")
    assert len(table) == 2 * 2 * 2  # sets x copilots x (noop, the person)
    unpaired = run_script(
        "relabel_pilot_transfer.py", "--plain", *plain, "--relabelled", relabelled[0], *args,
        cwd=tmp_path,
    )  # fmt: skip
    assert unpaired.returncode == 2 and "must have the same seeds" in unpaired.stderr


def test_gate_margins_opens_the_gate_by_the_margin(tmp_path: Path) -> None:
    """An always-open gate (margin -2) intervenes on every step; a gate opened only above
    2 never does; both fly the same evaluation episodes, tabulated in ``--out``."""
    model = save_sac_copilot(tmp_path / "sac", "penalty")
    out = tmp_path / "margins.csv"
    done = run_script(
        "gate_margins.py", str(model), "--episodes", "1", "--margins", "-2", "2",
        "--out", str(out), cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    table = pd.read_csv(out)
    assert len(table) == 3 and table["margin"].isna().sum() == 1  # as trained, -2, 2
    rates = table.set_index(table["margin"].fillna(0.0))["intervention_rate"]
    assert rates[-2.0] == 1.0 and rates[2.0] == 0.0
    assert table["undecided_0.5"].between(0, 1).all()
    assert (table["undecided_0.25"] <= table["undecided_0.5"]).all()  # a narrower band
    bad = run_script("gate_margins.py", str(tmp_path / "none"), cwd=tmp_path)
    assert bad.returncode != 0 and "error:" in bad.stderr and "Traceback" not in bad.stderr


def test_assistance_figure_draws_the_kept_tables(tmp_path: Path) -> None:
    """The README figure from the tables in docs/results/assistance-dial: written where
    asked, with each copilot's rate summary (the adaptive default within 0.03 at 20/20)."""
    tables = BENCHMARKS.parent / "docs" / "results" / "assistance-dial"
    sweep = ",".join(
        str(tables / f"{name}-copilots.parquet")
        for name in ("adaptive-500k", "assistance-500k", "penalty-500k")
    )
    variant = f"narrow={tables / 'conditioned-dial-30-500k-copilots.parquet'}"
    out = tmp_path / "figure.png"
    done = run_script(
        "assistance_figure.py", "--sweep", sweep, "--variant", variant,
        "--conditioned-label", "conditioned, lambda 0.01-100", "--out", str(out), cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert out.stat().st_size > 10_000
    assert "narrow: target -> achieved rate" in done.stdout
    assert "conditioned, lambda 0.01-100: target -> achieved rate" in done.stdout  # the label
    assert "\nconditioned: target" not in done.stdout
    assert "within 0.03: 20/20" in done.stdout.split("adaptive (default):")[1].split("\n\n")[0]


def test_pieced_dial_combines_the_sweeps_and_calibrates_by_piece_or_whole(
    tmp_path: Path,
) -> None:
    """Two "sweeps" of one copilot each (lambda 0.01-1 always takes over, 1-10 never):
    one pieced copilot is saved, calibrated to 0.5 and tabulated: piece by piece, where
    neither piece reaches 0.5 and the lower one flies it at its floor (the first of the
    nearest rates), and with ``--whole-range`` across the cut."""
    from iasa.experiments.sweep import RUNS_FOLDER
    from iasa.models import load_model

    for name, (low, high), takes_over in (("low", (0.01, 1.0), True), ("high", (1.0, 10.0), False)):
        save_constant_piece(tmp_path / name / RUNS_FOLDER / "noop_s0", (low, high), takes_over)
    chosen = {}
    for how in ("by-piece", "--whole-range"):
        out = tmp_path / f"{how}.parquet"
        done = run_script(
            "pieced_dial.py", "--sweeps", f"{tmp_path / 'low'},{tmp_path / 'high'}",
            "--models", str(tmp_path / how), "--targets", "0.5", "--episodes", "1",
            "--eval-episodes", "1", "--workers", "1", "--out", str(out),
            *([how] if how.startswith("--") else []), cwd=tmp_path,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        assert len(load_model(tmp_path / how / "noop_s0").pieces) == 2
        table = pd.read_parquet(out)
        assert len(table) == 1 and table["target"].tolist() == [0.5]
        chosen[how] = (table["piece"].iloc[0], table["chosen_penalty"].iloc[0])
    assert chosen["by-piece"] == (0, 0.01)
    piece, penalty = chosen["--whole-range"]
    assert piece == (0 if penalty <= 1.0 else 1)
    assert 0.1 < penalty < 10  # between the grid's points at the cut
