"""Running the ``iasa`` command line in a subprocess, as a user would."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

IASA = [sys.executable, "-m", "iasa.cli"]
TIMEOUT = 300  # seconds; a loaded 2-core machine runs a small training in well under this


def run_iasa(
    *args: str, cwd: Path | None = None, timeout: float = TIMEOUT, columns: int | None = None
) -> subprocess.CompletedProcess[str]:
    """``iasa ARGS`` in ``cwd``, output captured; ``columns`` fixes the terminal width."""
    env = None if columns is None else {**os.environ, "COLUMNS": str(columns)}
    return subprocess.run(
        [*IASA, *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        env=env,
    )
