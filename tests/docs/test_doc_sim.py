"""The docs' examples in the real daemon: `bbd --sim --sim-lockstep` with the
handlers on PYTHONPATH, as docs/tutorial.md and docs/howto-command.md run
them, driven over the real socket (helpers from tests/sim)."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "docs" / "examples"
sys.path.insert(0, str(ROOT / "tests" / "sim"))

from bbd_simtest import SO101, drive, start_sim  # noqa: E402

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                                reason="mujoco is not installed (pip install 'bbd[sim]')")


@pytest.fixture(autouse=True)
def examples_on_pythonpath(monkeypatch: pytest.MonkeyPatch) -> None:
    # what the pages tell the reader to do: PYTHONPATH=docs/examples bbd ...
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        filter(None, [str(EXAMPLES), os.environ.get("PYTHONPATH")])))


def test_sweep_runs_in_the_simulated_daemon() -> None:
    with start_sim(EXAMPLES / "sweep-robot.toml") as d, d.client() as c:
        assert drive(c, c.execute("arm")).ok
        outcome = drive(c, c.execute("sweep", {"joint": "pan", "amplitude": 0.3,
                                               "count": 1}))
        assert outcome.ok, outcome
        assert outcome.value["swings"] == 1
        assert abs(outcome.value["position"]) < 0.03
        assert c.state().operational_state == "idle"


def test_tutorial_robot_nods_in_the_simulated_daemon(tmp_path: Path) -> None:
    text = SO101.read_text()
    old = 'allowed_states = ["idle", "recording"]\ncancel = ["*"]'
    assert text.count(old) == 1
    text = text.replace(old, 'allowed_states = ["idle", "recording", "showing"]\n'
                        'cancel = ["*"]')
    robot = tmp_path / "myarm.toml"
    robot.write_text(text + "\n" + (EXAMPLES / "myarm-additions.toml").read_text())
    with start_sim(robot) as d, d.client() as c:
        assert drive(c, c.execute("arm")).ok
        assert drive(c, c.execute("show")).ok
        outcome = drive(c, c.execute("nod", {"times": 1}))
        assert outcome.ok and outcome.value == {"nods": 1}, outcome
        assert c.state().operational_state == "showing"
        assert drive(c, c.execute("disarm")).ok
