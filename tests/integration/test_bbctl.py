"""The `bbctl` command against the real daemon: output, --json, exit codes."""

from __future__ import annotations

import json
import math
import select
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from bbd_itest import Daemon, daemon_env


def _bbctl_cmd() -> list[str]:
    script = Path(sys.executable).parent / "bbctl"
    return [str(script)] if script.exists() else [sys.executable, "-m", "bbctl.cli"]


@pytest.fixture
def d(shared_daemon: Daemon) -> Iterator[Daemon]:
    yield shared_daemon
    with shared_daemon.client() as c:
        c.cancel(all=True)
        c.disarm("test cleanup")


def bbctl(d: Daemon | None, *args: str) -> subprocess.CompletedProcess[str]:
    env = daemon_env({"BBD_SOCKET": d.socket if d else "/tmp/nothing-here.sock"})
    return subprocess.run([*_bbctl_cmd(), *args], capture_output=True, text=True, env=env,
                          timeout=30)


def _json(r: subprocess.CompletedProcess[str]) -> Any:
    return json.loads(r.stdout)


def test_status_human_and_json(d: Daemon) -> None:
    r = bbctl(d, "status")
    assert r.returncode == 0, r.stderr
    assert "robot" in r.stdout and "itest" in r.stdout and "disarmed" in r.stdout
    j = _json(bbctl(d, "status", "--json"))
    assert j["safety"] == "disarmed" and j["categories"]["work"] == [0, 2]
    # --json is accepted before the verb too
    assert _json(bbctl(d, "--json", "info"))["robot"] == "itest"


def test_run_parses_values_by_declared_type(d: Daemon) -> None:
    r = bbctl(d, "run", "echo", "x=30deg", "n=5", "flag=yes", "mode=fast", "pos.j1=0.5",
              "--json")
    assert r.returncode == 0, r.stderr
    out = _json(r)
    assert out["ok"] is True
    v = out["value"]
    assert math.isclose(v["x"], math.radians(30))
    assert (v["n"], v["flag"], v["mode"], v["pos"]) == (5, True, "fast", {"j1": 0.5})


def test_exit_codes(d: Daemon) -> None:
    refused = bbctl(d, "run", "only_idle")
    assert refused.returncode == 3
    assert refused.stderr.strip() == \
        "bbctl: only_idle is not allowed in state disarmed; allowed: idle"
    assert bbctl(d, "run", "fail").returncode == 1
    assert bbctl(d, "run", "echo", "x=abc").returncode == 2  # parsed locally: not a number
    assert bbctl(d, "run", "echo").returncode == 3  # the daemon: x is required
    assert bbctl(d, "frobnicate").returncode == 2
    assert bbctl(None, "status").returncode == 4
    timeout = bbctl(d, "run", "hold", "--timeout", "0.2")
    assert timeout.returncode == 5
    assert "bbctl await" in timeout.stderr


def test_json_errors_are_machine_readable(d: Daemon) -> None:
    r = bbctl(d, "run", "only_idle", "--json")
    assert r.returncode == 3
    err = _json(r)["error"]
    assert err["kind"] == "not_allowed" and err["data"]["allowed_states"] == ["idle"]
    r = bbctl(None, "ping", "--json")
    assert r.returncode == 4 and _json(r)["error"]["kind"] == "connect"


def test_no_wait_await_yield_cancel(d: Daemon) -> None:
    r = bbctl(d, "run", "hold", "--no-wait", "--json")
    eid = _json(r)["id"]
    assert _json(bbctl(d, "yield", eid, "--json")) is None
    assert bbctl(d, "yield", eid).stdout.strip() == f"{eid}: running"
    assert _json(bbctl(d, "cancel", eid, "--json")) == {"cancelled": [eid]}
    out = bbctl(d, "await", eid, "--json")
    assert out.returncode == 1 and _json(out)["error"]["kind"] == "cancelled"
    assert bbctl(d, "cancel").returncode == 2


def test_arm_disarm_estop(d: Daemon) -> None:
    assert bbctl(d, "arm").returncode == 0
    assert _json(bbctl(d, "status", "--json"))["safety"] == "armed"
    assert bbctl(d, "disarm").returncode == 0
    assert bbctl(d, "arm").returncode == 0
    r = bbctl(d, "estop", "--json")
    out = _json(r)
    assert r.returncode == 0 and out["state"] == "disarmed" and out["confirmed"] is True
    assert out["cut_ms"] is not None, "bbctl estop goes through the e-stop socket"
    assert out["torque_off"] == {}  # this robot has no buses
    assert bbctl(d, "force-disarm").returncode == 3  # only valid in error


def test_ping_prints_round_trip_statistics(d: Daemon) -> None:
    j = _json(bbctl(d, "ping", "-c", "20", "--json"))
    assert j["count"] == 20 and 0 < j["min_us"] <= j["p50_us"] <= j["max_us"]
    assert "min/avg/p50/p99/max" in bbctl(d, "ping", "-c", "3").stdout


def test_listing_verbs(d: Daemon) -> None:
    cmds = _json(bbctl(d, "commands", "--json"))
    assert "echo" in {c["name"] for c in cmds}
    human = bbctl(d, "commands").stdout
    assert "x:float" in human and "[n:int=3]" in human
    assert _json(bbctl(d, "stats", "--json"))["rpc"]["requests"] > 0
    assert "rpc.requests" in bbctl(d, "stats").stdout
    assert bbctl(d, "joints").stdout.strip() == "no joint readings"
    assert bbctl(d, "params").stdout.strip() == "no parameters"
    assert bbctl(d, "params", "get", "speed").returncode == 3


def test_bus_verbs_without_hardware_say_so(d: Daemon) -> None:
    r = bbctl(d, "bus", "scan", "arm")
    assert r.returncode == 3
    assert "bus.scan is not available on this daemon" in r.stderr


def test_help_documents_exit_codes() -> None:
    r = bbctl(None, "--help")
    assert r.returncode == 0
    for code in ("0  ok", "3  refused", "4  cannot connect", "5  timeout"):
        assert code in r.stdout


def test_watch_prints_ndjson_when_piped(d: Daemon) -> None:
    env = daemon_env({"BBD_SOCKET": d.socket})
    proc = subprocess.Popen([*_bbctl_cmd(), "watch", "test/chatter", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        assert proc.stdout is not None
        line = b""
        deadline = time.monotonic() + 10
        with d.client() as c:
            # publish until the watcher (subscribing as it starts) shows one
            while not line and time.monotonic() < deadline:
                c.run("chatter", {"count": 1})
                ready, _, _ = select.select([proc.stdout], [], [], 0.2)
                if ready:
                    line = proc.stdout.readline()
        ev = json.loads(line)
        assert ev["topic"] == ["test", "chatter"] and ev["type"] == "Text"
    finally:
        proc.terminate()
        proc.wait(5)


def test_socket_path_resolution(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import os

    from bbctl.base import socket_path
    from bbd.rpc import schema

    monkeypatch.delenv("BBD_SOCKET", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    if os.path.exists(schema.DEFAULT_SOCKET):
        pytest.skip("a system daemon runs here")
    assert socket_path() == schema.DEFAULT_SOCKET  # nothing anywhere: the documented default
    mine = tmp_path / "bbd" / "bbd.sock"
    mine.parent.mkdir()
    mine.touch()
    assert socket_path() == str(mine)  # a daemon started without root
    monkeypatch.setenv("BBD_SOCKET", "/x.sock")
    assert socket_path() == "/x.sock"
    assert socket_path("/y.sock") == "/y.sock"


def test_watch_redraws_in_place_on_a_terminal(d: Daemon) -> None:
    import os
    import pty

    env = daemon_env({"BBD_SOCKET": d.socket})
    master, slave = pty.openpty()
    proc = subprocess.Popen([*_bbctl_cmd(), "watch", "test/chatter"], stdout=slave,
                            stderr=subprocess.PIPE, env=env)
    os.close(slave)
    try:
        seen = b""
        deadline = time.monotonic() + 10
        with d.client() as c:
            # a second draw moves the cursor up over the first: ESC [ n F
            while b"\x1b[" not in seen and time.monotonic() < deadline:
                c.run("chatter", {"count": 1})
                ready, _, _ = select.select([master], [], [], 0.2)
                if ready:
                    seen += os.read(master, 65536)
        assert b"topic" in seen and b"test/chatter" in seen
        assert b"\x1b[" in seen and b"F\x1b[J" in seen
    finally:
        proc.terminate()
        proc.wait(5)
        os.close(master)
