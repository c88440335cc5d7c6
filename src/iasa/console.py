"""Console output, user errors and interrupts, shared by every command line of iasa.

User mistakes are :class:`~iasa.errors.ConfigError`: they are printed as one
line ``error: ...`` on stderr and end the command with exit status 2, never a
traceback. Ctrl-C (SIGINT) and SIGTERM stop a command with one line saying what
is kept and exit status 130 / 143 (see :func:`handle_interrupts`).
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Sequence
from functools import wraps
from typing import Any

import typer
from rich.console import Console

from iasa.errors import ConfigError

try:  # recent typer parses with its own copy of click, raising its own exceptions
    from typer._click import exceptions as click_errors
except ImportError:  # older typer: click itself
    from click import exceptions as click_errors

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


def usage_line(error: click_errors.UsageError, args: Sequence[str]) -> str:
    """A command-line parsing mistake caught by click (a value of the wrong type, an
    unknown option, a missing argument) as one line naming the option, the value given
    and what is allowed, with where to read the options."""
    if error.ctx is not None:
        command = error.ctx.command_path
    else:  # a mistake found before the command's context was made
        command = " ".join(["iasa", *args[:1]]) if args and not args[0].startswith("-") else "iasa"
    where = f"(see '{command} --help')"
    wrong_value = isinstance(error, click_errors.BadParameter) and not isinstance(
        error,
        click_errors.MissingParameter,  # whose message is in format_message()
    )
    if wrong_value and error.param is not None:
        names = [*getattr(error.param, "opts", ()), *getattr(error.param, "secondary_opts", ())]
        hint = error.param_hint or (names[0] if names else error.param.name)
        given = _given(args, names)
        value = f"{given!r} is not allowed: " if given is not None else ""
        return f"{hint}: {value}{error.message.rstrip('.')} {where}"
    return f"{error.format_message().rstrip('.')} {where}"


def _given(args: Sequence[str], names: Sequence[str]) -> str | None:
    """The value given to the last of an option's ``names`` in ``args``, if any."""
    given = None
    for index, arg in enumerate(args):
        for name in names:
            if arg == name and index + 1 < len(args):
                given = args[index + 1]
            elif arg.startswith(f"{name}="):
                given = arg[len(name) + 1 :]
    return given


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
