"""Parameters through the real daemon: params.list/get/set over the socket,
ParameterChanged events, persistence across a restart and a kill -9, a bad
state file at start, and bound registers under --emulate."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from paramtest import ARM_ROBOT

from bbctl.base import RpcError
from bbd.params import state_file


def file_values(state_dir: Path, robot: str = "ptest") -> dict[str, Any]:
    data = json.loads(state_file(state_dir, robot).read_text())
    assert data["format"] == "bbd-params" and data["robot"] == robot
    values: dict[str, Any] = data["values"]
    return values


def wait_for(cond: Any, timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            if cond():
                return
        except (OSError, ValueError, KeyError):
            pass
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_list_get_set_over_the_socket(daemon_factory: Any, state_dir: Path) -> None:
    d = daemon_factory(state_dir)
    with d.client() as c:
        listed = c.params_list()
        assert set(listed) == {"motion.speed", "motion.gain", "counter.count",
                               "flags.verbose", "labels.name", "mode.kind"}
        assert listed["motion.gain"].max == 2.0 and listed["motion.gain"].type == "float"
        raw = c.call("params.list")
        assert raw["motion.speed"]["unit"] == "deg/s"
        assert raw["mode.kind"]["choices"] == ["slow", "fast"]
        assert c.params_get("motion.speed") == pytest.approx(math.radians(30))

        sub = c.subscribe(["param", "motion"])
        assert c.params_set("motion.gain", 1.5) == 1.5
        assert c.params_set("motion.speed", "90 deg/s") == pytest.approx(math.pi / 2)
        assert c.params_get("motion.gain") == 1.5
        ev = sub.next(5.0)
        assert ev is not None and ev.type == "ParameterChanged"
        assert ev.topic == ["param", "motion", "gain"]
        assert ev.payload == {"name": "motion.gain", "old": 1.0, "new": 1.5}

        with pytest.raises(RpcError) as e:
            c.params_set("motion.gain", 2.5)
        assert e.value.kind == "invalid_argument"
        assert e.value.data["argument"] == "value" and e.value.data["reason"] == "above max"
        assert e.value.data["max"] == 2.0
        with pytest.raises(RpcError) as e:
            c.params_set("flags.verbose", "yes")
        assert e.value.kind == "invalid_argument" and e.value.data["expected"] == "bool"
        with pytest.raises(RpcError) as e:
            c.params_get("motion.sped")
        assert e.value.kind == "unknown_param" and e.value.data["name"] == "motion.sped"
        assert "motion.speed" in e.value.data["known"]
        with pytest.raises(RpcError) as e:
            c.call("params.set", {"name": "motion.gain"})
        assert e.value.kind == "invalid_params"
        assert c.params_get("motion.gain") == 1.5
        assert c.stats()["params"]["sets"] == 2


def test_values_persist_across_a_restart(daemon_factory: Any, state_dir: Path) -> None:
    d = daemon_factory(state_dir)
    with d.client() as c:
        c.params_set("counter.count", 77)
        c.params_set("mode.kind", "fast")
        c.params_set("labels.name", "left arm")
    assert d.stop() == 0
    assert file_values(state_dir) == {"counter.count": 77, "mode.kind": "fast",
                                      "labels.name": "left arm"}
    d2 = daemon_factory(state_dir)
    with d2.client() as c:
        assert c.params_get("counter.count") == 77
        assert c.params_get("mode.kind") == "fast"
        assert c.params_get("labels.name") == "left arm"
        assert c.params_get("motion.gain") == 1.0  # never set: the robot file's default


def test_kill_9_during_a_stream_of_writes_leaves_a_written_value(daemon_factory: Any,
                                                                 state_dir: Path) -> None:
    rng = random.Random(1234)
    sent: set[int] = set()
    path = state_file(state_dir, "ptest")
    for round_ in range(4):
        d = daemon_factory(state_dir)
        with d.client() as c:
            # a value that is surely on disk, so the file exists before the kill
            first = 1_000 * (round_ + 1)
            c.params_set("counter.count", first)
            sent.add(first)
            wait_for(lambda first=first: file_values(state_dir)["counter.count"] == first,
                     what="the first value on disk")
            stop = threading.Event()
            acked: list[int] = []

            def writer(c: Any = c, stop: threading.Event = stop, acked: list[int] = acked,
                       base: int = first) -> None:
                i = base
                while not stop.is_set():
                    i += 1
                    sent.add(i)
                    try:
                        c.params_set("counter.count", i)
                    except Exception:
                        return  # the daemon died under us
                    acked.append(i)

            t = threading.Thread(target=writer, daemon=True)
            t.start()
            wait_for(lambda acked=acked: len(acked) >= 20, what="writes acknowledged")
            time.sleep(rng.uniform(0.0, 0.3))
            d.proc.send_signal(signal.SIGKILL)
            d.proc.wait(10)
            stop.set()
            t.join(10)
        assert acked, "no write was acknowledged"
        value = file_values(state_dir)["counter.count"]  # readable, ours, parseable
        assert value in sent, value
        assert value >= first
        # the next daemon starts from that value, with nothing moved aside
        d2 = daemon_factory(state_dir)
        with d2.client() as c:
            assert c.params_get("counter.count") == value
        assert d2.stop() == 0
        assert not list(state_dir.glob(path.name + ".corrupt-*"))
        assert not list(state_dir.glob(path.name + ".*.tmp"))


def test_a_corrupt_file_at_start_is_moved_aside(daemon_factory: Any, state_dir: Path) -> None:
    path = state_file(state_dir, "ptest")
    path.write_bytes(b'{"format": "bbd-params", "version": 1, "robot": "ptest", "val')
    d = daemon_factory(state_dir)
    with d.client() as c:
        assert c.params_get("counter.count") == 0
        c.params_set("counter.count", 3)
    aside = list(state_dir.glob(path.name + ".corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes().endswith(b'"val')
    assert "is unusable" in d.logs() and aside[0].name in d.logs()
    assert d.stop() == 0
    assert file_values(state_dir) == {"counter.count": 3}


def test_bound_registers_under_emulate(daemon_factory: Any, state_dir: Path) -> None:
    d = daemon_factory(state_dir, robot=ARM_ROBOT, args=("--emulate",))
    with d.client() as c:
        assert c.params_set("servo.p_gain", 40) == 40
        c.run("arm", timeout=10.0)
        with pytest.raises(RpcError) as e:
            c.params_set("servo.p_gain", 20)
        assert e.value.kind == "not_allowed"
        assert e.value.data["current_state"] == "armed"
        assert e.value.data["allowed_states"] == ["disarmed"]
        assert c.params_get("servo.p_gain") == 40
        assert c.params_set("servo.torque_limit", 600) == 600  # SRAM: fine while armed
        c.run("disarm", timeout=10.0)
        assert c.params_set("servo.p_gain", 20) == 20
        stats = c.stats()["params"]
        assert stats["apply_errors"] == 0 and stats["applied"] >= 2 + 1 + 2 + 2 + 2
    assert d.stop() == 0
    assert file_values(state_dir, "parm") == {"servo.p_gain": 20, "servo.torque_limit": 600}


def _observer_probe(path: str) -> dict[str, Any]:
    from bbctl.sync import SyncClient

    out: dict[str, Any] = {}
    with SyncClient(path) as c:
        out["role"] = c.hello().role
        out["get"] = c.params_get("counter.count")
        out["list"] = sorted(c.params_list())
        try:
            c.params_set("counter.count", 5)
            out["set"] = "ok"
        except RpcError as e:
            out["set"] = e.kind
    return out


@pytest.mark.skipif(os.getuid() != 0, reason="drops privileges to nobody: needs root")
def test_observers_read_parameters_and_cannot_write_them(daemon_factory: Any,
                                                         state_dir: Path) -> None:
    from bbd_itest import run_as

    # the socket's group is nobody's own, so nobody connects without being an operator
    d = daemon_factory(state_dir, config='socket_group = "nogroup"\n')
    os.chmod(d.dir, 0o755)
    got = run_as(65534, 65534, lambda: _observer_probe(d.socket))
    assert got["role"] == "observer" and got["get"] == 0 and "counter.count" in got["list"]
    assert got["set"] == "forbidden"
    with d.client() as c:
        assert c.params_get("counter.count") == 0


def test_bbctl_params(daemon_factory: Any, state_dir: Path) -> None:
    import subprocess
    import sys

    from bbd_itest import daemon_env

    d = daemon_factory(state_dir)

    def bbctl(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "bbctl.cli", *args], capture_output=True,
                              text=True, timeout=30, env=daemon_env({"BBD_SOCKET": d.socket}))

    r = bbctl("params", "set", "motion.speed", "60 deg/s")
    assert r.returncode == 0, r.stderr
    r = bbctl("--json", "params", "get", "motion.speed")
    assert r.returncode == 0 and json.loads(r.stdout) == pytest.approx(math.radians(60))
    r = bbctl("params")
    assert r.returncode == 0 and "motion.speed" in r.stdout and "mode.kind" in r.stdout
    r = bbctl("params", "set", "motion.gain", "9")
    assert r.returncode != 0 and "above max" in r.stderr + r.stdout
    r = bbctl("params", "get", "nope")
    assert r.returncode != 0 and "unknown" in r.stderr + r.stdout


def test_a_reload_keeps_values_that_still_fit(daemon_factory: Any, state_dir: Path,
                                             tmp_path: Path) -> None:
    from bbd_itest import wait_ready
    from paramtest import PARAMS_ROBOT

    robot = tmp_path / "ptest.toml"
    text = PARAMS_ROBOT.read_text()
    robot.write_text(text)
    d = daemon_factory(state_dir, robot=robot)
    c = d.client()
    c.connect()
    c.params_set("motion.gain", 1.5)
    c.params_set("counter.count", 12)
    # the new robot file narrows gain and adds a parameter
    old = "min = 0.5\nmax = 2.0"
    assert old in text
    robot.write_text(text.replace(old, "min = 0.5\nmax = 1.2") + textwrap.dedent("""
        [parameters.motion.extra]
        type = "int"
        default = 7
        """))
    before = d.notify.messages[-1]
    d.send_signal(signal.SIGHUP)
    reloading = d.notify.wait_for("RELOADING=1", timeout=10, after=before)
    wait_ready(d, 20, after=reloading)
    assert "reloaded" in d.logs()
    assert c.params_get("counter.count") == 12
    assert c.params_get("motion.gain") == 1.0  # 1.5 no longer fits: the default
    assert c.params_get("motion.extra") == 7
    assert "motion.gain" in d.logs() and "no longer fits" in d.logs()
    c.params_set("motion.extra", 8)
    c.close()
    assert d.stop() == 0
    assert file_values(state_dir)["motion.extra"] == 8
