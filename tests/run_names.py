"""Run folders by their readable label (a run's name is ``{label}__{8-hex hash}``)."""

from __future__ import annotations

import re
from pathlib import Path

_HASHED = re.compile(r"^(?P<label>.+)__[0-9a-f]{8}$")


def label_of(name: str) -> str:
    """The readable part of a run name; fails unless the name ends in its hash."""
    match = _HASHED.match(name)
    assert match is not None, f"{name!r} is not a run name ending in an 8-digit hash"
    return match.group("label")


def labels_in(folder: Path) -> set[str]:
    """The labels of the run folders in ``folder``."""
    return {label_of(p.name) for p in _runs(folder)}


def folder_of(out: Path, label: str) -> Path:
    """The one run folder in ``out`` with this label."""
    found = [p for p in _runs(out) if label_of(p.name) == label]
    assert len(found) == 1, f"{len(found)} folders labelled {label!r} in {out}"
    return found[0]


def _runs(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.is_dir() and p.name != "best"]  # train-pilot's best
