"""Fixtures for the core unit tests: a test robot, a runtime on a fake-time
loop, and a runner for coroutines (no pytest-asyncio here)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import pytest

from bbd.config import load_robot
from bbd.robot import Robot
from bbd.testing import FakeTimeLoop

ROBOTS = Path(__file__).parent / "robots"

Runner = Callable[[Callable[[], Coroutine[Any, Any, Any]]], Any]


@pytest.fixture
def robot() -> Robot:
    return load_robot(ROBOTS / "arm.toml")


def _run_on(factory: Callable[[], asyncio.AbstractEventLoop],
            fn: Callable[[], Coroutine[Any, Any, Any]]) -> Any:
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(asyncio.wait_for(fn(), 3600))


@pytest.fixture
def arun() -> Runner:
    """Run an async test body on a fake-time loop."""
    return lambda fn: _run_on(FakeTimeLoop, fn)


def _uvloop_factory() -> asyncio.AbstractEventLoop:
    import uvloop

    return uvloop.new_event_loop()


@pytest.fixture(params=["fake", "asyncio", "uvloop"])
def any_loop(request: pytest.FixtureRequest) -> Runner:
    """Run an async body on every loop kind (bodies must not depend on time)."""
    factories: dict[str, Callable[[], asyncio.AbstractEventLoop]] = {
        "fake": FakeTimeLoop, "asyncio": asyncio.new_event_loop, "uvloop": _uvloop_factory,
    }
    factory = factories[request.param]
    return lambda fn: _run_on(factory, fn)
