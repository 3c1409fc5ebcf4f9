"""Fixtures of the integration tests (helpers are in bbd_itest.py)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

# the tests import bbd_itest; the daemon imports bbd_itest_handlers (PYTHONPATH)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bbd_itest import LOOPS, SHARED_CONFIG, Daemon, start_daemon


@pytest.fixture
def daemon_factory() -> Iterator[Any]:
    """Start daemons inside a test; all are killed and cleaned up after it."""
    started: list[Daemon] = []

    def factory(**kw: Any) -> Daemon:
        d = start_daemon(**kw)
        started.append(d)
        return d

    yield factory
    for d in started:
        d.close()


@pytest.fixture(scope="module", params=LOOPS)
def shared_daemon(request: pytest.FixtureRequest) -> Iterator[Daemon]:
    """One daemon per module and event loop, for tests that do not interfere
    (each leaves the robot disarmed with nothing running)."""
    d = start_daemon(loop=request.param, config=SHARED_CONFIG)
    yield d
    d.close()
