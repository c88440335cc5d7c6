"""Command-line option values, parsed strictly and checked like config fields.

Typer converts ``--steps 10`` to an int, but accepts ``--seed -5`` and
``--learning-rate nan``, and lists of values arrive as text (``--seeds 0-3``,
``--penalty 0.05,0.5``). These functions turn such text into values or raise a
:class:`~iasa.errors.ConfigError` naming the option, the text and what is allowed.
"""

from __future__ import annotations

import math

from iasa.errors import check_choice, check_whole, refuse


def parse_seeds(option: str, text: str) -> list[int]:
    """``"0-3"`` -> [0, 1, 2, 3]; ``"1,5,7"`` -> [1, 5, 7]; both may mix; each seed once."""
    seeds: list[int] = []
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        try:
            first = int(low)
            last = int(high) if dash else first
        except ValueError:
            refuse(option, text, "whole numbers >= 0 like 0-9 or 1,3,5")
        if last < first:
            refuse(option, text, "ranges LOW-HIGH with LOW <= HIGH, like 0-9")
        seeds += range(first, last + 1)
    seen: set[int] = set()
    for seed in seeds:
        if seed in seen:
            refuse(option, text, f"a list of distinct seeds ({seed} is repeated)")
        seen.add(seed)
    return seeds


def parse_numbers(
    option: str, text: str | None, whole: bool = False
) -> list[float] | list[int] | list[None]:
    """``"0.05,0.1"`` -> [0.05, 0.1] (``whole``: ``"25,50"`` -> [25, 50]); each finite,
    each once; ``None`` (the option not given) -> [None]."""
    if text is None:
        return [None]
    kind = "whole numbers like 25,50" if whole else "finite numbers like 0.05,0.1"
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        refuse(option, text, kind)
    if not all(math.isfinite(v) and (v.is_integer() or not whole) for v in values):
        refuse(option, text, kind)
    if len(set(values)) != len(values):
        refuse(option, text, f"{kind}, each given once")
    return [int(value) for value in values] if whole else values


def parse_widths(option: str, text: str) -> tuple[int, ...]:
    """``"64,64"`` -> (64, 64): hidden layer widths, whole numbers >= 1 (repeats allowed)."""
    try:
        widths = tuple(int(part) for part in text.split(","))
    except ValueError:
        refuse(option, text, "whole numbers >= 1 like 64,64")
    if not all(width >= 1 for width in widths):
        refuse(option, text, "whole numbers >= 1 like 64,64")
    return widths


def check_seed(option: str, value: int) -> int:
    """An episode or run seed: a whole number >= 0 (Gymnasium refuses negative seeds)."""
    return check_whole(option, value, 0)


def check_count(option: str, value: int) -> int:
    """A number of things (steps, episodes, workers, environments): a whole number >= 1."""
    return check_whole(option, value, 1)


def check_executor(executor: str, address: str | None = None) -> None:
    """``local`` or ``ray``; ``--address`` only with ``ray``."""
    from iasa.learning.runner import EXECUTORS  # imports torch: only when it is needed

    check_choice("--executor", executor, EXECUTORS)
    if address is not None and executor != "ray":
        refuse("--address", address, "left out unless --executor ray")


def snapshot_period(seconds: float) -> float | None:
    """``--snapshot-every``'s seconds as the trainers take them: ``None`` (never) for 0."""
    if not math.isfinite(seconds) or seconds < 0:
        refuse("--snapshot-every", seconds, "a number of seconds >= 0 (0: no snapshots)")
    return None if seconds == 0 else float(seconds)
