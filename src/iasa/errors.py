"""User-facing errors: each names the argument, the bad value and what is allowed."""

from __future__ import annotations

from collections.abc import Iterable


class ConfigError(ValueError):
    """A bad argument or input file, reported to the user without a traceback."""


def check_choice(name: str, value: object, allowed: Iterable[object]) -> None:
    """Raise :class:`ConfigError` unless ``value`` is one of ``allowed``."""
    allowed = tuple(allowed)
    if value not in allowed:
        options = ", ".join(repr(a) for a in allowed)
        raise ConfigError(f"{name}: {value!r} is not allowed; choose one of {options}")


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
        if low is not None and high is not None:
            allowed = f"a number in [{low}, {high}]"
        elif low is not None:
            allowed = f"a number >= {low}"
        else:
            allowed = f"a number <= {high}"
        raise ConfigError(f"{name}: {value!r} is not allowed; it must be {allowed}")
