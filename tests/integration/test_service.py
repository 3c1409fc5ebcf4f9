"""The daemon under a service manager's conventions: the watchdog, socket
activation, and `--sim` with real hardware plumbing (MuJoCo)."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest
from bbd_itest import ROOT, Daemon, daemon_env, wait_ready

from bbctl.base import RpcError


def test_watchdog_is_fed_from_the_loop(daemon_factory: Any) -> None:
    d: Daemon = daemon_factory(watchdog_usec=200_000)
    assert d.ready is not None
    # three pings in a row, each after the last: the loop's timer keeps going
    last = d.ready
    for _ in range(3):
        last = d.notify.wait_for("WATCHDOG=1", timeout=2, after=last)
        assert last.pid == d.proc.pid


ACTIVATE = (
    "import os, sys; os.dup2(int(sys.argv[1]), 3); os.environ['LISTEN_FDS'] = '1'; "
    "os.environ['LISTEN_PID'] = str(os.getpid()); os.execv(sys.argv[2], sys.argv[2:])"
)


def test_socket_activation_uses_the_passed_socket(daemon_factory: Any) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bbd-", dir="/tmp"))
    path = str(tmp / "activated.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(8)
    fd = listener.fileno()
    # the "service manager" keeps the socket; the daemon gets it as fd 3
    d: Daemon = daemon_factory(
        directory=tmp, socket_name="unused.sock", pass_fds=(fd,),
        wrapper=[sys.executable, "-c", ACTIVATE, str(fd)],
    )
    listener.close()
    assert not os.path.exists(tmp / "unused.sock")
    from bbctl.sync import SyncClient

    with SyncClient(path) as c:
        assert c.hello().robot == "itest"
    assert "listening on the socket passed by systemd" in d.logs()
    assert d.stop() == 0
    # the socket belongs to the socket unit: the daemon leaves it in place
    assert os.path.exists(path)


def _has_mujoco() -> bool:
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _has_mujoco(), reason="mujoco is not installed")
def test_sim_lockstep_runs_the_example_robot(daemon_factory: Any) -> None:
    d: Daemon = daemon_factory(robot=ROOT / "etc" / "robots" / "so101.toml",
                               args=("--sim-lockstep",))
    with d.client() as c:
        info = c.info()
        assert info.robot == "so101" and info.simulation == "mujoco lockstep"
        # (right after READY the first reading may still be on its way from the
        # bus thread; in lockstep a step makes one)
        step = c.call("sim.step", {"ticks": 5})
        assert step["ticks"] == 5
        assert "shoulder_pan" in c.joints()
        assert c.execute_wait("arm").ok
        assert "hardware" in c.stats()
        with pytest.raises(RpcError) as e:
            c.call("bus.scan", {"bus": "sim"})  # refused while armed
        assert e.value.kind in ("not_allowed", "invalid_params")
        assert c.disarm("test") == "disarmed"
        # `bbctl joints --watch`, piped: one NDJSON line per reading
        script = Path(sys.executable).parent / "bbctl"
        cmd = [str(script)] if script.exists() else [sys.executable, "-m", "bbctl.cli"]
        watcher = subprocess.Popen([*cmd, "joints", "--watch", "--json", "--rate", "50"],
                                   stdout=subprocess.PIPE, env=daemon_env(
                                       {"BBD_SOCKET": d.socket}))
        try:
            assert watcher.stdout is not None
            line = b""
            for _ in range(100):
                c.call("sim.step", {"ticks": 1})
                if select.select([watcher.stdout], [], [], 0.05)[0]:
                    line = watcher.stdout.readline()
                    break
            reading = json.loads(line)
            assert set(reading["joints"]) >= {"shoulder_pan", "gripper"}
        finally:
            watcher.terminate()
            watcher.wait(5)
    assert d.stop() == 0
    # with hardware, the stop asks the service manager for time to disarm
    stopping = d.notify.wait_for("STOPPING=1", timeout=1)
    d.notify.wait_for("EXTEND_TIMEOUT_USEC=", timeout=1, after=stopping)


@pytest.mark.skipif(not _has_mujoco(), reason="mujoco is not installed")
def test_sighup_rebuilds_the_simulated_hardware(daemon_factory: Any) -> None:
    d: Daemon = daemon_factory(robot=ROOT / "etc" / "robots" / "so101.toml",
                               args=("--sim-lockstep",))
    c = d.client()
    c.connect()
    sub = c.subscribe(["sensor"], types=["JointState"])
    before = d.notify.messages[-1]
    d.send_signal(signal.SIGHUP)
    reloading = d.notify.wait_for("RELOADING=1", timeout=10, after=before)
    wait_ready(d, 20, after=reloading)
    assert "reloaded" in d.logs() and "Traceback" not in d.logs()
    assert c.call("sim.step", {"ticks": 2})["ticks"] == 2  # the new bus answers
    assert sub.next(timeout=5) is not None  # the subscription moved with it
    assert c.execute_wait("arm").ok
    assert c.disarm("test") == "disarmed"
    c.close()
    assert d.stop() == 0
