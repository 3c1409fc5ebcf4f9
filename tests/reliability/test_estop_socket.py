"""The e-stop socket through the real daemon, against an emulated Feetech chain
on a real pty owned by this test (so the test sees torque on the servos).

What a user depends on: `bbctl estop` (SyncClient.estop) turns torque off on
the servos even while the daemon's event loop is blocked, then the daemon
finishes the disarm (commands cancelled, robot disarmed) and says so; the
main socket's `safety.disarm` keeps working as before.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from bbd_rel import EmuRig, robot_file, start, until

from bbctl.sync import SyncClient
from bbd.rpc.schema import SafetyResult, estop_socket

Rig = EmuRig


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


@pytest.fixture
def c(rig: Rig) -> Iterator[SyncClient]:
    with rig.d.client() as client:
        yield client
        assert rig.d.alive(), rig.d.logs()[-3000:]
        client.cancel(all=True)
        if client.state().safety != "disarmed":
            client.disarm("test cleanup")


def _arm_and_hold(c: SyncClient, rig: Rig) -> str:
    c.run("arm")
    until(lambda: rig.torque() == [1, 1], 2, "torque on")
    return c.execute("hold")


def test_estop_turns_torque_off_while_the_event_loop_is_blocked(rig: Rig,
                                                                 c: SyncClient) -> None:
    assert c.stats()["estop"]["served_by"] == "guardian"
    hold = _arm_and_hold(c, rig)
    busy_s = 2.5
    ends: list[float] = []

    def hog() -> None:  # answered once the handler has run: after busy_s
        with SyncClient(c.path) as c2:
            c2.execute_wait("busy", {"seconds": busy_s}, timeout=10)
            ends.append(time.monotonic())

    hogger = threading.Thread(target=hog, daemon=True)
    hogger.start()
    time.sleep(0.5)  # the busy handler is blocking the loop by now (checked below)
    box: list[SafetyResult] = []
    t0 = time.monotonic()
    th = threading.Thread(target=lambda: box.append(c.estop("test: loop blocked")), daemon=True)
    th.start()
    until(lambda: rig.torque() == [0, 0], 1.0, "torque off on the servos", every=0.005)
    t_cut = time.monotonic()
    hogger.join(10)
    th.join(10)
    assert ends, "the busy command never answered"
    # busy began before the e-stop (it ended sooner than busy_s after t0) and
    # ended after the torque went off: the cut happened while the loop was blocked
    assert t_cut < ends[0] < t0 + busy_s
    assert box, "bbctl estop got no answer"
    r = box[0]
    assert r.state == "disarmed" and r.confirmed, r
    assert r.torque_off == {"arm": "sent"} and r.cut_ms is not None
    out = c.await_(hold, timeout=5)
    assert out.error is not None and out.error.kind == "cancelled", out
    assert c.state().safety == "disarmed"


def test_estop_when_disarmed_still_sends_the_torque_off(rig: Rig, c: SyncClient) -> None:
    # the guardian does not know the state: it sends the (harmless) torque-off anyway
    r = c.estop("test: already disarmed")
    assert (r.state, r.torque_off, r.confirmed) == ("disarmed", {"arm": "sent"}, True)


def test_the_estop_socket_answers_only_what_it_serves(rig: Rig, c: SyncClient) -> None:
    path = estop_socket(c.path)
    with SyncClient(path) as e:
        assert e.hello_result is not None and e.hello_result.role == "operator"
        with pytest.raises(Exception) as info:
            e.execute("hold")
        err: Any = info.value
        assert err.kind == "unknown_method" and "main socket" in err.message
        e.ping()  # the connection stays usable after a refusal
    assert c.stats()["estop"]["path"] == path


def test_main_socket_safety_disarm_still_works(rig: Rig, c: SyncClient) -> None:
    _arm_and_hold(c, rig)
    assert c.disarm("test: main socket") == "disarmed"
    until(lambda: rig.torque() == [0, 0], 2, "torque off")


def _fds_on(pid: int, path: str) -> list[str]:
    out = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            # a vanished device reads "<path> (deleted)"
            if os.readlink(f"/proc/{pid}/fd/{fd}").split(" (deleted)")[0] == path:
                out.append(fd)
    return out


def test_the_guardian_lets_go_of_an_unplugged_adapter_and_finds_it_again(
        rig: Rig, c: SyncClient) -> None:
    """Held, an fd on a vanished USB adapter keeps its name (ttyUSB0) from the
    replugged one; the guardian drops it and reopens the port once it is back."""
    guardian = c.stats()["estop"]["guardian_pid"]
    pts = os.path.realpath(rig.dir / "arm.tty")
    assert _fds_on(guardian, pts), "the guardian keeps an fd on the port"
    rig.link.unplug()
    until(lambda: not _fds_on(guardian, pts), 2, "the guardian dropping the dead fd")
    rig.link.replug()
    until(lambda: c.stats()["hardware"]["arm"]["state"] == "up", 15, "the bus back up")
    new_pts = os.path.realpath(rig.dir / "arm.tty")
    until(lambda: _fds_on(guardian, new_pts), 2, "the guardian on the new port")
    if c.state().safety == "error":
        c.force_disarm()
    _arm_and_hold(c, rig)
    r = c.estop("test: after replug")
    assert r.state == "disarmed" and r.torque_off == {"arm": "sent"}, r
    until(lambda: rig.torque() == [0, 0], 2, "torque off")


def test_a_dead_guardian_leaves_the_estop_to_the_daemon(rig: Rig, c: SyncClient) -> None:
    """Last in this module: the guardian is killed, the daemon serves the e-stop
    socket from its own threads, and an e-stop still turns torque off."""
    pid = c.stats()["estop"]["guardian_pid"]
    assert pid and rig.d.pid != pid
    os.kill(pid, signal.SIGKILL)
    until(lambda: c.stats()["estop"]["served_by"] == "daemon", 5, "the daemon serving it")
    assert "e-stop guardian exited" in rig.d.logs()
    _arm_and_hold(c, rig)
    r = c.estop("test: no guardian")
    assert r.state == "disarmed" and r.confirmed and r.torque_off == {"arm": "sent"}
    until(lambda: rig.torque() == [0, 0], 2, "torque off")


def test_the_guardian_goes_when_the_daemon_is_killed() -> None:
    other = EmuRig()
    try:
        with other.d.client() as c:
            pid = c.stats()["estop"]["guardian_pid"]
        assert pid
        os.kill(other.d.pid, signal.SIGKILL)
        # its stdin reaches EOF when the daemon is gone: it exits, no orphan
        until(lambda: not _alive(pid), 5, "the guardian gone")
    finally:
        other.close()


def test_without_a_serial_bus_the_daemon_serves_the_estop_itself() -> None:
    """Nothing for a guardian to reach on its own: no extra process."""
    d = start(robot=robot_file("rel.toml"))
    try:
        with d.client() as c:
            st = c.stats()["estop"]
            assert (st["served_by"], st["guardian_pid"]) == ("daemon", None)
            r = c.estop("test: no buses")
            assert (r.state, r.confirmed, r.torque_off) == ("disarmed", True, {})
    finally:
        d.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (not yet reaped by init) counts as gone
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(") ", 1)[1][0] != "Z"
