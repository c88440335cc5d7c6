"""One schema for results: old-layout tables read in the current layout, or refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from iasa.errors import ConfigError
from iasa.experiments.presets import preset
from iasa.experiments.sweep import check_or_write_config
from iasa.schema import (
    CONDITIONED,
    FIGURE3_SETTINGS,
    METHODS,
    RESULTS_LAYOUT,
    SWEEP_FILE,
    current_layout,
    is_old_layout,
    read_table,
)


def old_episodes() -> pd.DataFrame:
    """Per-episode rows as iasa wrote them before: ``return`` after penalties."""
    return pd.DataFrame(
        {
            "episode": [0, 1],
            "return": [-494.0, -539.0],  # after penalties
            "raw_return": [24.0, -109.0],  # the task's
            "outcome": ["crash", "timeout"],
        }
    )


def test_an_old_episode_table_is_renamed_by_meaning() -> None:
    table = current_layout(old_episodes())
    assert list(table["return"]) == [24.0, -109.0]
    assert list(table["penalised_return"]) == [-494.0, -539.0]
    assert "raw_return" not in table
    assert not is_old_layout(table)
    pd.testing.assert_frame_equal(current_layout(table), table)  # current: unchanged


def test_an_old_copilot_table_gets_an_unknown_off_pad_rate() -> None:
    old = pd.DataFrame({"return": [1.0], "penalised_return": [0.5], "crash": [0.4]})
    assert is_old_layout(old)
    table = current_layout(old)
    assert table["crash"].tolist() == [0.4]  # kept: off-pad landings cannot be told apart
    assert np.isnan(table["off_pad"]).all()


def test_a_table_with_both_names_is_refused_naming_it() -> None:
    both = old_episodes().assign(penalised_return=0.0)
    with pytest.raises(ConfigError, match=r"evaluation\.parquet: has both raw_return"):
        current_layout(both, "evaluation.parquet")


@pytest.mark.parametrize("suffix", ["csv", "parquet"])
def test_read_table_reads_old_files_in_the_current_layout(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"training.{suffix}"
    old = old_episodes()
    old.to_csv(path, index=False) if suffix == "csv" else old.to_parquet(path, index=False)
    table = read_table(path)
    assert list(table["return"]) == [24.0, -109.0]
    assert list(table["penalised_return"]) == [-494.0, -539.0]
    with pytest.raises(ConfigError, match="written by an older iasa"):
        read_table(path, refuse_old=True)


def test_read_table_names_a_file_it_cannot_read(tmp_path: Path) -> None:
    path = tmp_path / "episodes.parquet"
    path.write_text("not parquet")
    with pytest.raises(ConfigError, match=r"episodes\.parquet: not a readable Parquet table"):
        read_table(path)


def test_a_sweep_folder_of_the_old_layout_is_refused_before_training(tmp_path: Path) -> None:
    config = preset("tiny")
    check_or_write_config(tmp_path, config)
    meta = json.loads((tmp_path / SWEEP_FILE).read_text())
    assert meta["results_layout"] == RESULTS_LAYOUT
    check_or_write_config(tmp_path, config)  # the same sweep resumes
    del meta["results_layout"]  # as a sweep.json before the layout was recorded
    (tmp_path / SWEEP_FILE).write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match=r"written by an older iasa.*another --out folder"):
        check_or_write_config(tmp_path, config)


def test_settings_and_methods_have_one_definition() -> None:
    from iasa.experiments import sweep_config
    from iasa.reporting import figures, results

    assert sweep_config.FIGURE3_SETTINGS is FIGURE3_SETTINGS is figures.FIGURE3_SETTINGS
    assert results.METHODS is METHODS
    assert set(FIGURE3_SETTINGS) == {*METHODS, CONDITIONED}  # the conditioned: penalty's lambda
    assert FIGURE3_SETTINGS[CONDITIONED] == FIGURE3_SETTINGS["penalty"]
