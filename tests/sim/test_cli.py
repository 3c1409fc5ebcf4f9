"""`bbctl joints --watch`, the command a newcomer runs, piped: it keeps
printing the joints while the simulation moves them."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable

from bbd_simtest import SO101, LineReader, SimDaemon, daemon_env, positions, step

Sim = Callable[..., SimDaemon]

HEADER = ("joint", "position", "deg", "velocity", "effort")
JOINTS = 6  # the SO-101's


def tables(lines: list[str]) -> list[dict[str, float]]:
    """Joint name -> position, for each whole table `bbctl joints` printed."""
    out: list[dict[str, float]] = []
    current: dict[str, float] | None = None
    for line in lines:
        cells = line.split()
        if tuple(cells) == HEADER:
            current = {}
        elif current is not None and len(cells) == len(HEADER):
            current[cells[0]] = float(cells[1])
            if len(current) == JOINTS:
                out.append(current)
                current = None
    return out


def shows(position: float) -> Callable[[list[str]], bool]:
    """True once the newest table prints `position` for shoulder_lift (the
    table rounds to four digits)."""
    def done(lines: list[str]) -> bool:
        t = tables(lines)
        return bool(t) and abs(t[-1]["shoulder_lift"] - position) <= 1e-4 + 1e-3 * abs(position)
    return done


def test_joints_watch_prints_live_updates(sim: Sim) -> None:
    d = sim(SO101)  # lockstep: the joints move exactly when the test says
    proc = subprocess.Popen(
        [sys.executable, "-m", "bbctl.cli", "joints", "--watch", "--rate", "50"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        env=daemon_env({"BBD_SOCKET": d.socket}),
    )
    try:
        out = LineReader(proc)
        # the first table comes from `joints`, once the subscription is in place
        out.wait(lambda lines: len(tables(lines)) >= 1, timeout=10)
        with d.client() as c:
            shown = []
            for _ in range(4):
                # the arm starts limp: each step lets the shoulder fall further
                step(c, 5)
                now = positions(c)["shoulder_lift"]
                out.wait(shows(now), timeout=5)
                shown.append(tables(out.lines)[-1]["shoulder_lift"])
        assert shown == sorted(shown) and len(set(shown)) == 4, shown
        assert proc.poll() is None  # still watching
    finally:
        proc.kill()
        proc.wait()


def bbctl(d: SimDaemon, *args: str) -> subprocess.CompletedProcess[str]:
    """Run ``bbctl ARGS...`` against `d`; fails with its output unless it exits 0."""
    proc = subprocess.run([sys.executable, "-m", "bbctl.cli", *args], capture_output=True,
                          text=True, timeout=60, env=daemon_env({"BBD_SOCKET": d.socket}))
    assert proc.returncode == 0, (args, proc.returncode, proc.stdout, proc.stderr)
    return proc


def test_newcomer_session_with_the_cli(sim: Sim) -> None:
    """What the README has a newcomer type, against the simulated SO-101
    (ten times real time): arm, move a joint by degrees, run the demo, disarm."""
    d = sim(SO101, lockstep=False, speed=10.0)
    bbctl(d, "arm")
    bbctl(d, "run", "move_to", "positions.shoulder_pan=30deg", "positions.elbow_flex=0.5")
    with d.client() as c:
        here = positions(c)
        assert abs(here["shoulder_pan"] - 0.5236) < 0.02 and abs(here["elbow_flex"] - 0.5) < 0.02
        bbctl(d, "run", "demo")  # through its poses and back to the last one, all zero
        assert all(abs(p) < 0.05 for p in positions(c).values()), positions(c)
        bbctl(d, "disarm")
        assert c.state().state == "disarmed"
    status = bbctl(d, "status").stdout
    assert "disarmed" in status
