"""Fixtures of the reliability suite (helpers are in bbd_rel.py).

Bounded by default (the whole folder runs in about a minute and a half);
``BBD_SOAK_SECONDS`` and ``BBD_FUZZ_EXAMPLES`` make the soak and the fuzzers
run longer.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, settings

# the tests import bbd_rel; the daemon imports the handler and driver modules
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bbd_rel import Bbd, start

FUZZ_EXAMPLES = int(os.environ.get("BBD_FUZZ_EXAMPLES", "300"))

settings.register_profile(
    "bbd-rel", max_examples=FUZZ_EXAMPLES, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@pytest.fixture
def daemon_factory() -> Iterator[Any]:
    """Start daemons inside a test; every one is killed and cleaned up after it."""
    started: list[Bbd] = []

    def factory(**kw: Any) -> Bbd:
        d = start(**kw)
        started.append(d)
        return d

    yield factory
    for d in started:
        d.close()
