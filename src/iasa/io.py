"""Atomic file writes: a temporary file in the same folder, then a rename."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from iasa.errors import ConfigError


def write_atomic(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` and rename the result onto ``path`` (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file ordinary permissions
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_files(folder: str | Path, files: dict[str, bytes]) -> Path:
    """Write each file atomically, in order; the last one marks the folder complete.

    A folder written before (``--overwrite``, a model saved again) loses its
    marker first, so a kill part-way leaves an unfinished folder, never an old
    marker beside new files.
    """
    folder = Path(folder)
    if files:
        (folder / list(files)[-1]).unlink(missing_ok=True)
    for name, data in files.items():
        write_atomic(folder / name, lambda tmp, data=data: tmp.write_bytes(data))
    return folder


def check_writable(folder: str | Path, what: str = "out") -> Path:
    """Raise :class:`ConfigError` unless ``folder`` is (or can be made) a writable folder.

    Called before any work, so that nothing is trained or evaluated for
    results that could not be saved.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{what}: {folder} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", suffix=".tmp", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as error:
        raise ConfigError(f"{what}: cannot write into {folder} ({error.strerror})") from None
    return folder


def check_writable_file(path: str | Path, what: str = "out") -> Path:
    """Raise :class:`ConfigError` unless a file can be written at ``path`` (not a folder)."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what}: {path} is a folder; give a file name")
    check_writable(path.parent, what)
    return path


def remove_leftovers(folder: str | Path) -> list[Path]:
    """Delete the temporary files of writes that were killed (``.NAME.*.tmp``) under ``folder``."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    leftovers = [p for p in folder.rglob(".*.tmp") if p.is_file()]
    for path in leftovers:
        path.unlink(missing_ok=True)
    return leftovers


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_atomic(path, lambda tmp: tmp.write_text(text))


def write_json_atomic(path: str | Path, data: Any) -> Path:
    return write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")
