"""Fixtures for the MuJoCo bus tests: example robots and a running simulated bus.

Everything here is real: the robot files of ``etc/robots``, MuJoCo physics and
the bus thread. Only time is ours: lockstep buses advance when a test says so.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from bbd.config import load_robot, load_robot_text
from bbd.errors import ConfigError

ROBOTS = Path(__file__).resolve().parents[3] / "etc" / "robots"
EXAMPLES = ("so101", "wx200", "pantilt")


def robot_file(name: str) -> Path:
    return ROBOTS / f"{name}.toml"


def load_example(name: str) -> Any:
    """The example robot. While the built-in command handlers are still being
    written, fall back to the file without its [commands] section: these tests
    are about the topology and the physics."""
    path = robot_file(name)
    try:
        return load_robot(path)
    except ConfigError as e:
        if not e.path.startswith("commands"):
            raise
    text = path.read_text()
    head, _, rest = text.partition("# ---- commands")
    _, _, tail = rest.partition("# ---- topology")
    return load_robot_text(head + "# ---- topology" + tail, file=str(path), source=path)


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
