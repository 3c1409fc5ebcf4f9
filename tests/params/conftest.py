"""Fixtures of the parameter tests: the test robots, a state directory, and
real daemons (started with the integration tests' helpers: a real `bbd`
process, a real socket, readiness from a real sd_notify listener)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "integration"))
sys.path.insert(0, str(HERE))  # params_handlers, paramtest

from bbd_itest import Daemon, start_daemon  # noqa: E402
from paramtest import PARAMS_ROBOT  # noqa: E402


@pytest.fixture
def state_dir(tmp_path: Path) -> Path:
    d = tmp_path / "state"
    d.mkdir()
    return d


@pytest.fixture
def daemon_factory() -> Iterator[Any]:
    """Start daemons inside a test; every one is killed and cleaned up after it."""
    started: list[Daemon] = []

    def factory(state_dir: Path, robot: Path = PARAMS_ROBOT, args: tuple[str, ...] = (),
                **kw: Any) -> Daemon:
        d = start_daemon(robot=robot, args=("--state-dir", str(state_dir), *args), **kw)
        started.append(d)
        return d

    yield factory
    for d in started:
        d.close()
