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
    """Raise :class:`ConfigError` unless a file can be written at ``path`` (not a folder).

    Folders made to find out are removed again (:func:`write_atomic` makes them when
    the file is written), so a command refused later leaves none behind.
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what}: {path} is a folder; give a file name")
    missing = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
    try:
        check_writable(path.parent, what)
    finally:
        for folder in missing:  # deepest first
            try:
                folder.rmdir()
            except OSError:  # not made here, or no longer empty
                break
    return path


#: The file in an output folder whose lock a command holds while it writes there.
LOCK_FILE = ".iasa.lock"


class FolderLock:
    """An output folder held by this process (``with FolderLock(folder):``): a second
    command given the same folder while this one runs is refused with a
    :class:`ConfigError` naming the process that holds it, instead of deleting this
    one's temporary files (:func:`remove_leftovers`) and training the same runs again.

    An advisory ``flock`` on :data:`LOCK_FILE`, which holds the holder's process id
    and is removed when the holder leaves. The operating system releases the lock
    when the holder ends, however it ends (``kill -9`` included), so a file left by
    a killed holder never blocks: the next command takes it over. Where ``fcntl`` is
    missing (Windows) nothing is locked.
    """

    def __init__(self, folder: str | Path, what: str = "out") -> None:
        self.folder, self.what = Path(folder), what
        self.path = self.folder / LOCK_FILE
        self._fd: int | None = None

    def __enter__(self) -> FolderLock:
        try:
            import fcntl
        except ImportError:  # not POSIX: no locking
            return self
        while self._fd is None:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as error:  # e.g. another user's lock file
                raise ConfigError(
                    f"{self.what}: cannot open {self.path} ({error.strerror})"
                ) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise ConfigError(
                    f"{self.what}: {self.folder} is in use by another iasa command (process "
                    f"{holder}); wait for it to finish or stop it, or give another folder"
                ) from None
            if _same_file(fd, self.path):
                self._fd = fd
            else:  # its holder removed it between our open and our lock: open it anew
                os.close(fd)
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f"{os.getpid()}\n".encode())
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            self.path.unlink(missing_ok=True)  # before the lock goes: see _same_file
            os.close(self._fd)  # closing releases the lock
            self._fd = None


def _same_file(fd: int, path: Path) -> bool:
    """Whether ``path`` still names the file open as ``fd`` (not removed or replaced)."""
    try:
        return os.stat(path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False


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
