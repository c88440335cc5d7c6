"""Where work units run: a local process pool (default) or a Ray cluster."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from iasa.errors import ConfigError, check_choice
from iasa.learning.config import RunConfig

EXECUTORS = ("local", "ray")


def run_units(
    units: list[list[RunConfig]],
    function: Callable[..., Any],
    args: tuple,
    save: Callable[[Any], list[str]],
    executor: str = "local",
    workers: int = 2,
    address: str | None = None,
    log: Callable[[str], None] = print,
) -> None:
    """Run ``function(unit, *args)`` for every unit and ``save`` each result here as it comes.

    ``save`` returns the names of the runs it finished (for the log).
    """
    check_choice("executor", executor, EXECUTORS)
    if address is not None and executor != "ray":
        raise ConfigError("address: only used with --executor ray")
    if not units:
        return
    total = sum(len(unit) for unit in units)
    done = 0

    def report(result: Any) -> None:
        nonlocal done
        names = save(result)
        done += len(names)
        log(f"  finished {done}/{total} copilots ({names[0]}{' ...' if len(names) > 1 else ''})")

    if executor == "ray":
        _run_ray(units, function, args, address, report)
    elif workers <= 1:
        for unit in units:
            report(function(unit, *args))
    else:
        context = mp.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            pending = {pool.submit(function, unit, *args) for unit in units}
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    report(future.result())


def _run_ray(
    units: list[list[RunConfig]],
    function: Callable[..., Any],
    args: tuple,
    address: str | None,
    report: Callable[[Any], None],
) -> None:
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "executor: 'ray' needs Ray; install it with pip install 'iasa[ray]'"
        ) from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(
            address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True
        )
    try:
        remote = ray.remote(num_cpus=1)(function)
        pending = [remote.remote(unit, *args) for unit in units]
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for ref in finished:
                report(ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()
