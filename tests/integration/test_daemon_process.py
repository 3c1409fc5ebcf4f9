"""bbd.testing.daemon.DaemonProcess, the one starter every suite and benchmark
uses (and users' own tests): the real daemon, ready through a real sd_notify
socket, errors that quote its log, and no process left behind."""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import tempfile
from pathlib import Path

import pytest

from bbd.testing.daemon import (
    DaemonProcess,
    DaemonProcessError,
    Failure,
    child_env,
    event_loops,
)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
# only built-in handlers: what a user's robot file looks like to the starter
ROBOT = ROOT / "bench" / "robots" / "noop.toml"

# A stand-in that ignores SIGTERM and says so with READY=1 (a wedged daemon);
# the readiness line goes out only once the handler is in place.
STUBBORN = ("-c", "import signal, time\n"
            "from bbd.systemd import Notifier\n"
            "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "Notifier.from_env().ready()\n"
            "time.sleep(60)\n")


def gone(pid: int) -> bool:
    """True when no process `pid` exists any more (exited and reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_starts_ready_serves_and_stops_cleanly() -> None:
    from bbctl.sync import SyncClient

    with DaemonProcess(ROBOT, log_level="debug") as d:
        assert d.ready is not None and d.ready.pid == d.pid  # READY=1 from bbd itself
        assert d.ready.fields["STATUS"].startswith("bench-noop: disarmed")
        assert d.ready_s > 0
        with SyncClient(d.socket) as c:
            assert c.hello().robot == "bench-noop"
        pid, directory = d.pid, d.dir
        assert d.stop() == 0  # SIGTERM: a clean exit
        assert gone(pid)
        assert d.notify is not None and d.notify.matching("STOPPING=1")
        assert "ready" in d.logs()
    assert not directory.exists()  # made by the starter, removed with it


def test_a_users_robot_in_the_real_daemon() -> None:
    from bbctl.sync import SyncClient

    with DaemonProcess(ROBOT, log_level="debug") as d, SyncClient(d.socket) as c:
        c.run("arm")
        assert c.state().safety == "armed"
        assert c.execute_wait("noop").ok
        assert d.notify is not None and d.notify.wait_for("STATUS=bench-noop: armed, idle", 5)
    # leaving the block stopped the daemon (SIGTERM, SIGKILL after 5 s) and removed its directory
    assert not d.alive() and not d.dir.exists()


def test_a_daemon_that_fails_to_start_raises_with_its_log(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(ROBOT.read_text().replace('initial_state = "idle"',
                                             'initial_state = "nowhere"'))
    d = DaemonProcess(bad)
    with pytest.raises(DaemonProcessError) as err, d:
        pytest.fail("never ready")
    e = err.value
    assert e.failure is Failure.EXITED and e.kind == "unavailable"
    assert e.data["returncode"] == d.returncode != 0
    assert "nowhere" in e.data["log_tail"] and "nowhere" in str(e)  # the daemon's reason
    assert isinstance(e, AssertionError)  # pytest reports a failed test, not an error
    assert gone(e.data["pid"]) and not d.dir.exists()


def test_not_ready_in_time_stops_the_process_and_says_so() -> None:
    d = DaemonProcess(entry=("-c", "import time; print('still booting', flush=True); "
                             "time.sleep(60)"))
    try:
        d.start()
        with pytest.raises(DaemonProcessError) as err:
            d.wait_ready(timeout=0.5)
        assert err.value.failure is Failure.NOT_READY
        assert "not ready in 0.5 s" in str(err.value)
        assert gone(d.pid)  # stopped before the error, not left to the caller
        assert "still booting" in err.value.data["log_tail"]
    finally:
        d.close()


def test_stop_kills_a_process_that_ignores_sigterm() -> None:
    d = DaemonProcess(entry=STUBBORN)
    try:
        d.start()
        d.wait_ready(timeout=30)
        with pytest.raises(DaemonProcessError) as err:
            d.stop(timeout=0.3)
        assert err.value.failure is Failure.DID_NOT_STOP
        assert d.returncode == -signal.SIGKILL and gone(d.pid)
    finally:
        d.close()


def test_close_leaves_nothing_but_a_directory_it_was_given() -> None:
    keep = Path(tempfile.mkdtemp(prefix="bbd-dp-", dir="/tmp"))
    try:
        d = DaemonProcess(ROBOT, directory=keep).start()
        pid = d.pid
        d.close(grace=0)  # kill at once
        assert gone(pid) and d.returncode == -signal.SIGKILL
        assert keep.exists() and (keep / "bbd.log").exists()
        d.close()  # twice is fine
    finally:
        shutil.rmtree(keep, ignore_errors=True)


def test_without_a_listener_ready_means_the_socket_answers() -> None:
    from bbctl.sync import SyncClient

    d = DaemonProcess(ROBOT, notify=False)
    with d:
        assert d.notify is None and d.ready is None
        assert "NOTIFY_SOCKET" not in d.env
        with SyncClient(d.socket) as c:
            assert c.state().safety == "disarmed"
        assert d.stop() == 0


def test_async_with_keeps_the_event_loop_running() -> None:
    async def main() -> tuple[int, str]:
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0.005)

        task = asyncio.get_running_loop().create_task(ticker())
        async with DaemonProcess(ROBOT) as d:
            during = ticks  # the loop ran while the daemon started
            _, writer = await asyncio.open_unix_connection(d.socket)
            writer.close()
            sock = d.socket
        task.cancel()
        return during, sock

    during, sock = asyncio.run(main())
    assert during > 0
    assert not os.path.exists(sock)


def test_the_childs_environment_drops_a_managers_and_another_daemons(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "@someone-else")
    monkeypatch.setenv("BBD_SOCKET", "/run/bbd/bbd.sock")
    monkeypatch.setenv("LISTEN_FDS", "1")
    monkeypatch.setenv("PYTHONPATH", "/mine")
    env = child_env([HERE], {"BBD_SOCKET": "/tmp/x.sock"})
    assert "NOTIFY_SOCKET" not in env and "LISTEN_FDS" not in env
    assert env["BBD_SOCKET"] == "/tmp/x.sock"
    assert env["PYTHONPATH"] == os.pathsep.join([str(HERE), "/mine"])
    d = DaemonProcess(ROBOT, watchdog_usec=500_000)
    try:
        assert d.notify is not None and d.env["NOTIFY_SOCKET"] == d.notify.address
        assert d.env["WATCHDOG_USEC"] == "500000" and "BBD_SOCKET" not in d.env
    finally:
        d.close()


def test_spawn_failure_is_an_error_and_cleans_up() -> None:
    d = DaemonProcess(ROBOT, wrapper=["/nonexistent/launcher"])
    with pytest.raises(DaemonProcessError) as err:
        d.start()
    assert err.value.failure is Failure.NOT_STARTED
    assert not d.dir.exists()


@pytest.mark.parametrize("loop", event_loops())
def test_each_installed_event_loop_runs_the_daemon(loop: str) -> None:
    with DaemonProcess(ROBOT, loop=loop, log_level="debug") as d:
        assert d.ready is not None
        assert d.stop() == 0
        assert f"{loop} loop" in d.logs()  # what the daemon itself says it runs on
    assert event_loops()[0] == "asyncio"
