"""Fixtures for the systemd integration tests: real notify sockets, real fds."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from bbd.testing import daemon
from bbd.testing.notify import NotifyListener

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(params=["filesystem", "abstract"])
def listener(request: pytest.FixtureRequest) -> Iterator[NotifyListener]:
    """A NotifyListener on a filesystem path and on an abstract (@) name."""
    with NotifyListener(abstract=request.param == "abstract") as nl:
        yield nl


@pytest.fixture
def child_env() -> dict[str, str]:
    """Environment for a `python -c` child that imports this checkout of bbd."""
    return daemon.child_env([REPO])

