"""User-facing errors and the checks that raise them.

Every check names the field, the bad value and what is allowed
(``name: value is not allowed; it must be ...``). The configs call them when
they are constructed, so a config is checked the same way whether it comes from
a TOML file, a model sidecar, Python or command-line options.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import MISSING, fields
from typing import Any, NoReturn, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A bad argument or input file, reported to the user without a traceback."""


class TrainingDivergedError(ConfigError):
    """Training met a NaN or infinity (loss, gradient, weights or lambda) and stopped
    before keeping it; the message names the run, what and the step, with a hint."""


def refuse(name: str, value: object, allowed: str) -> NoReturn:
    """Raise the one error format: ``name: value is not allowed; it must be <allowed>``."""
    raise ConfigError(f"{name}: {value!r} is not allowed; it must be {allowed}")


def check_choice(name: str, value: T, allowed: Iterable[object]) -> T:
    """``value`` if it is one of ``allowed``."""
    allowed = tuple(allowed)
    if isinstance(value, bool) or value not in allowed:
        options = ", ".join(repr(a) for a in allowed)
        raise ConfigError(f"{name}: {value!r} is not allowed; choose one of {options}")
    return value


def check_range(
    name: str,
    value: float,
    low: float | None = None,
    high: float | None = None,
) -> None:
    """Raise :class:`ConfigError` unless ``low <= value <= high`` (bounds optional)."""
    bad_low = low is not None and not value >= low
    bad_high = high is not None and not value <= high
    if bad_low or bad_high:
        refuse(name, value, "a number" + _bounds(low, high))


def _bounds(low: float | None, high: float | None, low_open: bool = False) -> str:
    if low is not None and high is not None:
        return f" in {'(' if low_open else '['}{low}, {high}]"
    if low is not None:
        return f" {'>' if low_open else '>='} {low}"
    return "" if high is None else f" <= {high}"


def check_whole(name: str, value: Any, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an ``int``: an integer (not a bool, not a float) in ``[low, high]``."""
    allowed = "a whole number" + _bounds(low, high)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        refuse(name, value, allowed)
    value = int(value)
    if (low is not None and value < low) or (high is not None and value > high):
        refuse(name, value, allowed)
    return value


def check_number(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
) -> float:
    """``value`` as a ``float``: a finite real number (not a bool) in ``[low, high]``
    (``(low, high]`` if ``low_open``). Always a float, so that 1 and 1.0 are one setting."""
    allowed = "a finite number" + _bounds(low, high, low_open)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        refuse(name, value, allowed)
    number = float(value)
    too_low = low is not None and (number <= low if low_open else number < low)
    if not math.isfinite(number) or too_low or (high is not None and number > high):
        refuse(name, value, allowed)
    return number


def check_flag(name: str, value: Any) -> bool:
    """``value`` if it is ``True`` or ``False`` (not 0 or 1, not a string)."""
    if not isinstance(value, bool):
        refuse(name, value, "true or false")
    return value


def check_list(
    name: str,
    values: Any,
    item: Callable[[str, Any], T],
    empty: bool = False,
    distinct: bool = True,
) -> tuple[T, ...]:
    """``values`` as a tuple: a list (not a string or a table) of items that pass
    ``item(name, value)``; not empty unless ``empty``; no repeats if ``distinct``."""
    if isinstance(values, (str, bytes, Mapping)) or not isinstance(values, Sequence):
        refuse(name, values, "a list")
    checked = tuple(item(name, value) for value in values)
    if not checked and not empty:
        refuse(name, values, "a list of at least one")
    seen: set[Any] = set()
    for value in checked if distinct else ():
        if value in seen:
            refuse(name, values, f"a list without repeats ({value!r} is repeated)")
        seen.add(value)
    return checked


def check_instance(name: str, value: Any, kind: type, optional: bool = False) -> None:
    """Raise unless ``value`` is a ``kind`` (or ``None`` if ``optional``)."""
    if not (isinstance(value, kind) or (optional and value is None)):
        refuse(name, value, f"a {kind.__name__}{' or None' if optional else ''}")


def check_table(what: str, data: Any, kind: type) -> dict[str, Any]:
    """``data`` as a dict: a table of the fields of dataclass ``kind``, none unknown,
    none missing that has no default."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{what}: {data!r} is not allowed; it must be a table of settings")
    known = [f.name for f in fields(kind)]
    unknown = sorted(str(key) for key in data if key not in known)
    if unknown:
        raise ConfigError(
            f"unknown {what} setting(s): {', '.join(unknown)}; allowed: {', '.join(known)}"
        )
    required = [
        f.name for f in fields(kind) if f.default is MISSING and f.default_factory is MISSING
    ]
    missing = [key for key in required if key not in data]
    if missing:
        raise ConfigError(f"missing {what} setting(s): {', '.join(missing)}")
    return dict(data)


@contextmanager
def within(prefix: str) -> Iterator[None]:
    """Prefix the message of a :class:`ConfigError` raised inside (``ddqn.``, ``file.toml: ``)."""
    try:
        yield
    except ConfigError as error:
        raise ConfigError(f"{prefix}{error}") from None


@contextmanager
def renamed(name: str) -> Iterator[None]:
    """Report a :class:`ConfigError` about one value under ``name``, the field it came from."""
    try:
        yield
    except ConfigError as error:
        raise ConfigError(f"{name}: {str(error).partition(': ')[2]}") from None


@contextmanager
def renaming(names: dict[str, str]) -> Iterator[None]:
    """Report a :class:`ConfigError` about a field in ``names`` under its new name (as an
    option of a command spells it); other errors pass unchanged."""
    try:
        yield
    except ConfigError as error:
        field, _, rest = str(error).partition(": ")
        if field not in names:
            raise
        raise ConfigError(f"{names[field]}: {rest}") from None


def from_table(
    what: str, kind: type[T], data: Any, build: Callable[[dict[str, Any]], T] | None = None
) -> T:
    """``kind(**data)`` (or ``build(data)``) for a table of ``kind``'s fields; errors name
    the field as ``what.field``."""
    table = check_table(what, data, kind)
    with within(f"{what}."):
        return kind(**table) if build is None else build(table)
