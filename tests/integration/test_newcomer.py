"""What a newcomer meets following the tutorial, over the real daemon and
socket: each test is one problem a first run hit."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from bbd_itest import ROOT, Daemon, daemon_env

SO101 = ROOT / "etc" / "robots" / "so101.toml"


def _bbctl_cmd() -> list[str]:
    script = Path(sys.executable).parent / "bbctl"
    return [str(script)] if script.exists() else [sys.executable, "-m", "bbctl"]


def bbctl(d: Daemon, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    env = daemon_env({"BBD_SOCKET": d.socket})
    return subprocess.run([*_bbctl_cmd(), *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def bbd(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bbd", *args], capture_output=True,
                          text=True, env=daemon_env(), timeout=60, cwd=cwd)


@pytest.fixture
def d(shared_daemon: Daemon) -> Iterator[Daemon]:
    yield shared_daemon
    with shared_daemon.client() as c:
        c.cancel(all=True)
        c.disarm("test cleanup")


# ---- 1. arm / disarm when already there ------------------------------------------------------


def test_disarm_when_disarmed_says_so_and_succeeds(d: Daemon) -> None:
    r = bbctl(d, "disarm")
    assert (r.returncode, r.stdout.strip(), r.stderr) == (0, "already disarmed", "")
    j = json.loads(bbctl(d, "disarm", "--json").stdout)
    assert j["already"] is True and j["safety"] == "disarmed" and j["ok"] is True


def test_arm_when_armed_says_so_and_succeeds(d: Daemon) -> None:
    assert bbctl(d, "arm").returncode == 0
    r = bbctl(d, "arm")
    assert (r.returncode, r.stdout.strip()) == (0, "already armed")
    assert json.loads(bbctl(d, "arm", "--json").stdout)["already"] is True
    # a real refusal stays a refusal: disarm is not allowed while recording is... fine;
    # `record` is only allowed armed, so disarmed it is refused with exit 3
    assert bbctl(d, "disarm").returncode == 0
    assert bbctl(d, "run", "record").returncode == 3


# ---- 2. --timeout: one line, exit 5 -----------------------------------------------------------


def test_timeout_is_one_clear_line(d: Daemon) -> None:
    r = bbctl(d, "run", "hold", "--timeout", "0.1")
    assert r.returncode == 5
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].count("still running") == 1
    eid = re.search(r"bbctl await (\S+)", lines[0])
    assert eid is not None
    with d.client() as c:
        assert c.yield_(eid.group(1), 0.0) is None  # it really keeps running


# ---- 3. unit strings for float arguments -------------------------------------------------------


def test_float_arguments_take_units_in_bbctl_and_on_the_wire(d: Daemon) -> None:
    r = bbctl(d, "run", "echo", "x=30deg/s", "--json")
    assert r.returncode == 0, r.stderr
    assert math.isclose(json.loads(r.stdout)["value"]["x"], math.radians(30))
    # any client: the daemon converts the string itself
    with d.client() as c:
        assert math.isclose(c.run("echo", {"x": "45 mm"})["x"], 0.045)
        assert math.isclose(c.run("echo", {"x": 2})["x"], 2.0)
    bad = bbctl(d, "run", "echo", "x=30furlongs")
    assert bad.returncode == 2 and "unknown unit 'furlongs'" in bad.stderr


# ---- 4. choices in `bbctl commands` ------------------------------------------------------------


def test_commands_show_choices(d: Daemon) -> None:
    human = bbctl(d, "commands").stdout
    assert "[mode:str=slow of slow|fast]" in human


# ---- 12. the sync client's docstring calls methods that exist -----------------------------------


def test_sync_client_docstring_calls_real_methods() -> None:
    import bbctl.sync
    from bbctl.sync import SyncClient

    doc = bbctl.sync.__doc__ or ""
    called = set(re.findall(r"\bc\.(\w+)\(", doc))
    assert called and all(hasattr(SyncClient, m) for m in called), called
    assert "wait=True" not in doc


# ---- 5, 6, 7. bus scan / ping on the emulated SO-101 ---------------------------------------------


@pytest.fixture(scope="module")
def emulated() -> Iterator[Daemon]:
    from bbd_itest import start_daemon

    dmn = start_daemon(robot=SO101, args=("--emulate",), timeout=60.0)
    yield dmn
    dmn.close()


def test_scan_is_a_table_fast_and_leaves_the_bus_up(emulated: Daemon) -> None:
    t0 = time.monotonic()
    r = bbctl(emulated, "bus", "scan", "arm")
    took = time.monotonic() - t0
    assert r.returncode == 0, r.stderr + emulated.logs()[-3000:]
    lines = r.stdout.strip().splitlines()
    assert lines[0].split()[:3] == ["id", "model", "model"]  # "model number" header
    rows = [ln.split() for ln in lines[1:]]
    assert [int(row[0]) for row in rows] == [1, 2, 3, 4, 5, 6]
    assert all(row[1] == "sts3215" for row in rows)
    # absent ids cost one status timeout each (20 ms emulated): 248 of them
    print(f"scan took {took:.2f} s")
    assert took < 12.0, took
    logs = emulated.logs()
    assert "stalled" not in logs and "hardware fault" not in logs, logs[-2000:]
    j = json.loads(bbctl(emulated, "bus", "scan", "arm", "--json").stdout)
    assert [s["id"] for s in j] == [1, 2, 3, 4, 5, 6]
    assert json.loads(bbctl(emulated, "bus", "list", "--json").stdout)["arm"]["state"] == "up"
    assert bbctl(emulated, "arm").returncode == 0
    assert bbctl(emulated, "disarm").returncode == 0


def test_ping_of_an_absent_id_fails(emulated: Daemon) -> None:
    r = bbctl(emulated, "bus", "ping", "arm", "9")
    assert (r.returncode, r.stderr.strip()) == (1, "bbctl: no answer from id 9 on bus arm")
    j = bbctl(emulated, "bus", "ping", "arm", "9", "--json")
    assert j.returncode == 1 and json.loads(j.stdout) is None
    ok = bbctl(emulated, "bus", "ping", "arm", "3")
    assert ok.returncode == 0 and "sts3215" in ok.stdout, ok.stderr


def _unused(*_: Any) -> None:
    textwrap.dedent("")
