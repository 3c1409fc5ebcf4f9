"""Fixtures for the MuJoCo bus tests: example robots and a running simulated bus.

Everything here is real: the robot files of ``etc/robots``, MuJoCo physics and
the bus thread. Only time is ours: lockstep buses advance when a test says so.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from bbd.config import load_robot

ROBOTS = Path(__file__).resolve().parents[3] / "etc" / "robots"
EXAMPLES = ("so101", "wx200", "pantilt")


def robot_file(name: str) -> Path:
    return ROBOTS / f"{name}.toml"


def load_example(name: str) -> Any:
    """The example robot, loaded as the daemon loads it."""
    return load_robot(robot_file(name))


@pytest.fixture(scope="session")
def so101() -> Any:
    return load_example("so101")


@pytest.fixture(scope="session")
def example() -> Callable[[str], Any]:
    """Load an example robot by name (cached)."""
    cache: dict[str, Any] = {}

    def get(name: str) -> Any:
        if name not in cache:
            cache[name] = load_example(name)
        return cache[name]

    return get
