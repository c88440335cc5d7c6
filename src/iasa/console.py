"""Console output, user errors and interrupts, shared by every command line of iasa.

User mistakes are :class:`~iasa.errors.ConfigError`: they are printed as one
line ``error: ...`` on stderr and end the command with exit status 2, never a
traceback. Ctrl-C (SIGINT) and SIGTERM stop a command with one line saying what
is kept and exit status 130 / 143 (see :func:`handle_interrupts`).
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable
from functools import wraps
from typing import Any

import typer
from rich.console import Console

from iasa.errors import ConfigError

USER_ERROR = 2  # exit status of a user mistake
INTERRUPTED = {signal.SIGINT: 130, signal.SIGTERM: 143}  # exit status by signal (128 + number)

#: standard output; wide enough for tables when it is not a terminal (a log file)
console = Console(width=None if sys.stdout.isatty() else 160)


def print_error(error: BaseException | str) -> None:
    """One line on stderr: ``error: <message>`` (the message is printed as is)."""
    Console(stderr=True, soft_wrap=True).print(f"error: {error}", markup=False, highlight=False)


def print_notice(message: str) -> None:
    """One line on stderr, as is: what a command does while it stops."""
    Console(stderr=True, soft_wrap=True).print(message, markup=False, highlight=False)


def reported(command: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a command: a :class:`ConfigError` becomes one line and exit status 2."""

    @wraps(command)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except ConfigError as error:
            print_error(error)
            raise typer.Exit(USER_ERROR) from None

    return run


class Interrupted(BaseException):  # like KeyboardInterrupt: not caught by "except Exception"
    """Ctrl-C (SIGINT) or SIGTERM arrived: raised in the main thread so that cleanups run.

    Not a ``KeyboardInterrupt``, which the command-line framework would turn
    into a silent exit.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _raise_interrupted(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def handle_interrupts() -> None:
    """Make SIGINT and SIGTERM raise :class:`Interrupted` (``finally`` blocks run, workers
    are stopped), even where SIGINT was inherited as ignored (a command started in the
    background of a script)."""
    signal.signal(signal.SIGINT, _raise_interrupted)
    signal.signal(signal.SIGTERM, _raise_interrupted)


def print_interrupted(signum: int) -> int:
    """Say that the command was stopped and how to go on; returns the exit status."""
    name = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
    print_error(
        f"interrupted ({name}): every finished run is saved; run the same command again "
        "to resume (finished runs are skipped, trainings go on from their last snapshot)"
    )
    return INTERRUPTED[signum]
