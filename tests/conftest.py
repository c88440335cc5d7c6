"""Shared test setup: headless rendering and copilot envs built on the fake lander."""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Iterator
from typing import Any

import pytest

os.environ["SDL_VIDEODRIVER"] = "dummy"  # before pygame is imported anywhere
os.environ.setdefault("MKL_CBWR", "AVX2,STRICT")  # as iasa sets it, before MKL first runs


def pytest_configure(config: pytest.Config) -> None:
    # Box2D's SWIG bindings warn when imported; not ours to fix. (iasa, which
    # imports Box2D, is imported by the test modules, after this filter is set.)
    config.addinivalue_line("filterwarnings", "ignore:builtin type .* has no __module__")


@pytest.fixture(autouse=True)
def _signal_handlers_restored() -> Iterator[None]:
    """Each test starts with the Ctrl-C and SIGTERM handlers the run started with: a command
    run in-process (``CliRunner``) installs iasa's (:func:`iasa.console.handle_interrupts`)."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for signum, handler in handlers.items():
        if handler is not None:
            signal.signal(signum, handler)


@pytest.fixture
def fake_copilot_env() -> Callable[..., Any]:
    """Factory: a CopilotLunarLander whose batch runs on one FakeLander.

    ``make(method, pilot=None, episode_length=10, adapt_penalty=True, **params)``
    returns the env and the fake lander (whose ``executed`` list records every
    action that reached it). The default pilot plays ``t % 6`` at step ``t``.
    """
    from fake_lander import FakeLander, cycling_pilot

    from iasa.copilot_env import CopilotBatch, CopilotLunarLander
    from iasa.interventions import InterventionConfig

    def make(
        method: str,
        pilot: Any = None,
        episode_length: int = 10,
        adapt_penalty: bool = True,
        **params: Any,
    ) -> tuple[CopilotLunarLander, FakeLander]:
        env = CopilotLunarLander(pilot="noop", method=method, **params)
        lander = FakeLander(episode_length)
        env.batch = CopilotBatch(
            1,
            pilot or cycling_pilot(),
            InterventionConfig(method=method, **params),
            adapt_penalty=adapt_penalty,
            landers=[lander],
        )
        env.observation_space = env.batch.observation_space
        return env, lander

    return make


@pytest.fixture
def one_thread() -> Iterator[None]:
    """PyTorch on one thread for the test: tiny networks, where intra-op threads only add
    synchronisation (several times slower on 2 cores); the count is restored after."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
