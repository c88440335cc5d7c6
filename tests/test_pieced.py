"""A pieced copilot: conditioned copilots on adjoining or overlapping lambda ranges flown as one."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_iasa
from fake_lander import FakeLander
from play_helpers import save_constant_piece, save_random_copilot
from test_conditioned import on_landers, threshold_model

import iasa.evaluation as evaluation
from iasa.calibration import at_penalty, calibrate, calibrated
from iasa.errors import ConfigError
from iasa.evaluation import evaluate_models
from iasa.interventions import InterventionConfig, piece_ranges
from iasa.learning.config import RunConfig
from iasa.models import SIDECAR_FILE, Model, load_model, save_model, save_pieced


@pytest.fixture
def pieces(tmp_path: Path) -> list[Path]:
    """Always taking over on lambda 0.01-1, never on 1-10 (given high piece first)."""
    return [
        save_constant_piece(tmp_path / "high", (1.0, 10.0), takes_over=False),
        save_constant_piece(tmp_path / "low", (0.01, 1.0), takes_over=True),
    ]


def test_a_pieced_copilot_flies_the_piece_whose_range_holds_lambda(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, pieces: list[Path]
) -> None:
    on_landers(monkeypatch, evaluation, lambda: FakeLander(episode_length=20))
    folder = save_pieced(tmp_path / "dial", [load_model(p) for p in pieces])
    pieced = load_model(folder)
    assert [p.run.intervention.penalty_range for p in pieced.pieces] == [(0.01, 1.0), (1.0, 10.0)]
    assert pieced.conditioned and pieced.run.intervention.penalty_range == (0.01, 10.0)
    assert pieced.state == {} and pieced.meta["training_steps"] == 200
    assert sorted(p.name for p in folder.iterdir()) == ["model.json", "piece-0", "piece-1"]
    assert [at_penalty(pieced, p).meta["piece"] for p in (0.01, 0.5, 1.0, 1.01, 10.0)] == [
        0, 0, 0, 1, 1,
    ]  # fmt: skip
    with pytest.raises(ConfigError, match=r"trained for lambda in \[0.01, 10\]"):
        at_penalty(pieced, 20.0)
    with pytest.raises(ConfigError, match="--penalty LAMBDA or --target-rate"):
        evaluate_models([pieced], episodes=1)
    table = evaluate_models([at_penalty(pieced, 0.1), at_penalty(pieced, 3.0)], 2).episodes
    rates = table.groupby("penalty")["intervention_rate"].mean()
    assert rates.to_dict() == {0.1: 1.0, 3.0: 0.0}
    assert (table["model"] == str(folder)).all()  # rows named as the whole, not the piece


def test_calibrating_a_pieced_copilot_over_its_whole_range_is_calibrating_one(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The threshold copilot cut at lambda 0.1 into two pieces with its weights, calibrated
    over the whole range (``by_piece=False``): the same grid, rates and lambda as the one
    copilot."""
    on_landers(monkeypatch, evaluation, lambda: FakeLander(episode_length=100))
    whole = threshold_model(tmp_path)
    cut = []
    for name, cut_range in {"a": (0.01, 0.1), "b": (0.1, 10.0)}.items():
        config = InterventionConfig("penalty", penalty_range=cut_range)
        run = RunConfig.from_dict({**whole.run.to_dict(), "intervention": config.to_dict()})
        cut.append(load_model(save_model(tmp_path / name, run, whole.state, 1.0)))
    pieced = load_model(save_pieced(tmp_path / "dial", cut))
    one, two = calibrate(whole, 0.3, episodes=2), calibrate(pieced, 0.3, 2, by_piece=False)
    assert np.log10(two.penalty) == pytest.approx(-1.3, abs=0.02)
    assert (one.penalty, one.rate) == (two.penalty, two.rate)
    assert one.tried.equals(two.tried)
    flown = two.tried["penalty"]
    assert (flown < 0.1).any() and (flown > 0.1).any()  # both pieces were flown


class PayingLander(FakeLander):
    """The fake lander paying 1 for each step that executes action 2, else 0.5."""

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, _, terminated, truncated, info = super().step(action)
        return obs, 1.0 if info["executed"] == 2 else 0.5, terminated, truncated, info


def threshold_piece(folder: Path, penalty_range: tuple[float, float], takeover: int) -> Model:
    """:func:`threshold_model` on ``penalty_range`` (its rate 1 - (log10 lambda + 2)),
    taking over with action ``takeover``."""
    whole = threshold_model(folder)
    state = {k: v.copy() for k, v in whole.state.items()}
    state["layers.1.weight"][0, [0, takeover]] = [0.0, 1.0]
    config = InterventionConfig("penalty", penalty_range=penalty_range)
    run = RunConfig.from_dict({**whole.run.to_dict(), "intervention": config.to_dict()})
    return load_model(save_model(folder, run, state, 1.0))


def test_each_piece_is_calibrated_and_the_best_that_hits_the_target_flies_it(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Two overlapping threshold pieces (0.01-0.1 and 0.02-10): rate 0.3 at lambda 0.05 is in
    reach of both, and the one whose takeovers pay more flies it, though lambda 0.05 lies
    above the overlap's middle (0.045, where the upper piece would fly it); 0.9 (lambda
    0.013) only the lower piece reaches (the upper's rate at 0.02 is 0.7), which then flies
    it, though the upper pays more."""
    on_landers(monkeypatch, evaluation, lambda: PayingLander(episode_length=100))
    for name, (lower, upper) in {"paying-low": (2, 0), "paying-high": (0, 2)}.items():
        parts = [
            threshold_piece(tmp_path / name / "a", (0.01, 0.1), lower),
            threshold_piece(tmp_path / name / "b", (0.02, 10.0), upper),
        ]
        pieced = load_model(save_pieced(tmp_path / name / "dial", parts))
        assert pieced.piece_at(0.0447)[0] == 0 and pieced.piece_at(0.0448)[0] == 1
        found = {t: calibrate(pieced, t, episodes=2) for t in (0.3, 0.9)}
        assert found[0.9].piece == 0
        assert np.log10(found[0.9].penalty) == pytest.approx(-1.9, abs=0.02)
        assert np.log10(found[0.3].penalty) == pytest.approx(-1.3, abs=0.02)
        assert found[0.3].piece == (0 if lower == 2 else 1)
        assert found[0.3].rate == pytest.approx(0.3, abs=0.02)
        checks = found[0.9].tried.query("round == -1")
        assert checks["piece"].tolist() == [0, 1]
        assert checks["intervention_rate"].iloc[1] == pytest.approx(0.7, abs=0.015)  # at 0.02
        assert set(found[0.3].tried["piece"]) == {0, 1} and "return" in found[0.3].tried
        flown = calibrated(pieced, [0.3], episodes=2)[0][1]
        assert flown.meta["piece"] == found[0.3].piece and flown.penalty == found[0.3].penalty


def test_pieces_must_meet_and_be_alike(tmp_path: Path, pieces: list[Path]) -> None:
    high, low = (load_model(p) for p in pieces)
    gap = load_model(save_constant_piece(tmp_path / "gap", (2.0, 20.0), takes_over=False))
    inside = load_model(save_constant_piece(tmp_path / "in", (0.1, 0.5), takes_over=False))
    seed = load_model(save_constant_piece(tmp_path / "s1", (1.0, 10.0), False, seed=1))
    pilot = load_model(save_constant_piece(tmp_path / "laggy", (1.0, 10.0), False, pilot="laggy"))
    plain = load_model(save_random_copilot(tmp_path / "plain", "penalty"))
    cases = {
        "needs two or more": [low],
        r"leave a gap; each piece's range must start where the last ends or inside": [low, gap],
        r"lie one inside the other; each piece must reach beyond the last": [low, inside],
        "was not trained like": [low, seed],
        "pilot, pad, seed, steps and settings must match": [low, pilot],
        "not conditioned on the penalty": [plain, low],
    }
    for message, given in cases.items():
        with pytest.raises(ConfigError, match=message):
            save_pieced(tmp_path / "refused", given)
    assert not (tmp_path / "refused").exists()  # nothing written for a refused set
    pieced = load_model(save_pieced(tmp_path / "dial", [low, high]))
    with pytest.raises(ConfigError, match="is pieced itself"):
        save_pieced(tmp_path / "twice", [pieced, gap])


def test_a_pieced_copilot_is_checked_against_its_pieces_when_loaded(
    tmp_path: Path, pieces: list[Path]
) -> None:
    folder = save_pieced(tmp_path / "dial", [load_model(p) for p in pieces])
    sidecar = folder / SIDECAR_FILE
    meta = json.loads(sidecar.read_text())

    def loading(changed: dict) -> None:
        sidecar.write_text(json.dumps({**meta, **changed}))
        load_model(folder)

    with pytest.raises(ConfigError, match="its pieces are garbled"):
        loading({"pieces": [{"folder": ".."}, {"folder": "piece-1"}]})
    with pytest.raises(ConfigError, match="its run do not match its pieces"):
        loading({"run": json.loads((folder / "piece-1" / SIDECAR_FILE).read_text())["run"]})
    sidecar.write_text(json.dumps(meta))
    shutil.rmtree(folder / "piece-1")
    with pytest.raises(ConfigError, match=r"piece-1: no such file or folder"):
        load_model(folder)


def test_iasa_combine_writes_a_pieced_copilot_that_evaluate_flies(
    tmp_path: Path, pieces: list[Path]
) -> None:
    out = tmp_path / "dial"
    result = run_iasa("combine", *map(str, pieces), "--out", str(out), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "one copilot for lambda 0.01-10 from 2 pieces (0.01-1, 1-10)" in result.stdout
    assert len(load_model(out).pieces) == 2
    table = tmp_path / "e.csv"
    flown = run_iasa(
        "evaluate", str(out), "--penalty", "3", "--episodes", "1", "--out", str(table), cwd=tmp_path
    )
    assert flown.returncode == 0, flown.stderr
    assert table.is_file()
    calibrated = run_iasa(
        "evaluate", str(out), "--target-rate", "0.5", "--episodes", "1",
        "--calibration-episodes", "1", cwd=tmp_path,
    )  # fmt: skip
    assert calibrated.returncode == 0, calibrated.stderr
    said = "".join(calibrated.stdout.split())  # without the wrapping's line breaks
    # neither piece reaches 0.5 (rates 1 and 0): the lower, the first of the nearest, at its floor
    assert "lambda0.01fortargetrate0.5" in said and "piece0,lambda0.01-1)" in said, said
    again = run_iasa("combine", *map(str, pieces), "--out", str(out), cwd=tmp_path)
    assert again.returncode == 2 and "holds a model already" in again.stderr
    bad = run_iasa("combine", str(pieces[0]), "--out", str(tmp_path / "one"), cwd=tmp_path)
    assert bad.returncode == 2 and "needs two or more" in bad.stderr
    assert "Traceback" not in again.stderr + bad.stderr


def test_a_range_is_cut_into_pieces_of_equal_log_width() -> None:
    assert piece_ranges((0.1, 30.0), 3) == [(0.1, 0.67), (0.67, 4.5), (4.5, 30.0)]
    assert piece_ranges((0.01, 100.0), 4) == [(0.01, 0.1), (0.1, 1.0), (1.0, 10.0), (10.0, 100.0)]
    for bad in (1, 11, 2.5, True, "3"):
        with pytest.raises(ConfigError, match=f"pieces: {bad!r} is not allowed"):
            piece_ranges((0.1, 30.0), bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="too narrow to cut into 10"):
        piece_ranges((1.0, 1.001), 10)
