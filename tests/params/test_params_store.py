"""The parameter store in-process: set/get/validation, ParameterChanged,
persistence (atomic, coalesced, bad files moved aside), ctx.params and
handler options that follow a parameter."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import pytest
from paramtest import PARAMS_ROBOT

from bbd.config import load_robot, load_robot_text
from bbd.errors import BbdError, ErrorKind
from bbd.messages import ParameterChanged
from bbd.params import ParamStore, read_state, state_file, write_atomic
from bbd.pubsub import PubSub
from bbd.runtime import Runtime
from bbd.safety import Safety
from bbd.testing import drain

ROBOT = load_robot(PARAMS_ROBOT)


def run(coro: Any) -> Any:
    return asyncio.run(coro)


async def started(state_dir: Path | None, **kw: Any) -> ParamStore:
    store = ParamStore(ROBOT, PubSub(), Safety(), state_dir, **kw)
    await store.start()
    return store


def on_disk(state_dir: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(state_file(state_dir, ROBOT.name).read_text())
    return data


def test_get_list_and_set(state_dir: Path) -> None:
    async def main() -> None:
        store = await started(state_dir)
        assert store.get("motion.gain") == 1.0
        listed = store.list()
        assert set(listed) == set(ROBOT.parameters)
        assert listed["motion.gain"] == {
            "value": 1.0, "type": "float", "min": 0.5, "max": 2.0, "doc": "a plain float",
            "default": 1.0, "unit": ""}
        assert listed["mode.kind"]["choices"] == ["slow", "fast"]
        assert await store.set("motion.gain", 2) == 2.0
        assert store.get("motion.gain") == 2.0 and store.values["motion.gain"] == 2.0
        assert await store.set("motion.speed", "90 deg/s") == pytest.approx(math.pi / 2)
        await store.close()
    run(main())


def test_refusals_carry_the_facts(state_dir: Path) -> None:
    async def main() -> None:
        store = await started(state_dir)
        with pytest.raises(BbdError) as e:
            await store.set("motion.gain", 2.5)
        assert e.value.kind is ErrorKind.INVALID_ARGUMENT
        assert e.value.data.items() >= {"argument": "value", "reason": "above max", "max": 2.0,
                                        "name": "motion.gain", "value": 2.5}.items()
        with pytest.raises(BbdError) as e:
            await store.set("motion.gain", "fast")
        assert e.value.data["expected"] == "float"
        with pytest.raises(BbdError) as e:
            await store.set("motion.gian", 1.0)
        assert e.value.kind is ErrorKind.UNKNOWN_PARAM
        assert e.value.data["name"] == "motion.gian" and "motion.gain" in e.value.data["known"]
        with pytest.raises(BbdError) as e:
            store.get("nope")
        assert e.value.kind is ErrorKind.UNKNOWN_PARAM
        # a refused write changes nothing and writes nothing
        assert store.get("motion.gain") == 1.0
        await store.close()
        assert not state_file(state_dir, ROBOT.name).exists()
    run(main())


def test_every_change_is_published_on_its_topic(state_dir: Path) -> None:
    async def main() -> None:
        store = await started(state_dir)
        assert store.pubsub is not None
        sub = store.pubsub.subscribe(["param", "mode"])
        everything = store.pubsub.subscribe(["param"])
        await store.set("mode.kind", "fast")
        await store.set("motion.gain", 1.5)
        await store.set("mode.kind", "fast")  # no change: nothing published
        (msg,) = drain(sub)
        assert list(msg.topic) == ["param", "mode", "kind"]
        assert msg.payload == ParameterChanged(name="mode.kind", old="slow", new="fast")
        assert [m.payload.name for m in drain(everything)] == ["mode.kind", "motion.gain"]
        await store.close()
    run(main())


def test_values_survive_a_new_store_and_only_set_ones_are_stored(state_dir: Path) -> None:
    async def main() -> None:
        store = await started(state_dir)
        await store.set("counter.count", 42)
        await store.set("labels.name", "left arm")
        await store.close()
        assert on_disk(state_dir)["values"] == {"counter.count": 42, "labels.name": "left arm"}
        again = await started(state_dir)
        assert again.get("counter.count") == 42 and again.get("labels.name") == "left arm"
        assert again.get("motion.gain") == 1.0
        await again.close()
    run(main())


def test_a_burst_of_sets_is_few_writes_and_the_last_value_lands(state_dir: Path) -> None:
    async def main() -> None:
        store = await started(state_dir, coalesce=0.05)
        for i in range(500):
            await store.set("counter.count", i)
        await store.flush()
        assert on_disk(state_dir)["values"]["counter.count"] == 499
        assert 1 <= store.counters.writes <= 3
        for i in range(500, 600):
            await store.set("counter.count", i)
        await store.close()
        assert on_disk(state_dir)["values"]["counter.count"] == 599
        assert store.counters.writes <= 5
        with pytest.raises(BbdError) as e:
            await store.set("counter.count", 1)
        assert e.value.kind is ErrorKind.UNAVAILABLE
    run(main())


def test_writes_happen_off_the_event_loop(state_dir: Path, monkeypatch: Any) -> None:
    import threading

    import bbd.params

    threads: list[str] = []
    real = bbd.params.write_atomic

    def spy(path: Path, data: bytes) -> None:
        threads.append(threading.current_thread().name)
        real(path, data)

    monkeypatch.setattr(bbd.params, "write_atomic", spy)

    async def main() -> None:
        store = await started(state_dir, coalesce=0)
        await store.set("counter.count", 1)
        await store.close()
    run(main())
    assert threads and threading.main_thread().name not in threads


@pytest.mark.parametrize("content", [
    b"{not json",
    b"",
    b"\x00\x01\x02garbage",
    b'{"format": "something-else", "version": 1, "robot": "ptest", "values": {}}',
    b'{"format": "bbd-params", "version": 1, "robot": "another", "values": {}}',
    b'{"format": "bbd-params", "version": 99, "robot": "ptest", "values": {}}',
    b'[1, 2, 3]',
])
def test_a_corrupt_or_foreign_file_is_moved_aside(state_dir: Path, content: bytes,
                                                  caplog: Any) -> None:
    path = state_file(state_dir, ROBOT.name)
    path.write_bytes(content)

    async def main() -> None:
        store = await started(state_dir)
        assert store.get("counter.count") == 0  # the default
        await store.set("counter.count", 5)
        await store.close()
    run(main())
    aside = sorted(state_dir.glob(path.name + ".corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == content
    assert on_disk(state_dir)["values"] == {"counter.count": 5}
    assert any("moved it to" in r.getMessage() and r.levelname == "ERROR"
               for r in caplog.records)


def test_persisted_values_that_no_longer_fit_fall_back_with_a_warning(state_dir: Path,
                                                                      caplog: Any) -> None:
    write_atomic(state_file(state_dir, ROBOT.name), json.dumps({
        "format": "bbd-params", "version": 1, "robot": "ptest", "values": {
            "motion.gain": 7.0, "counter.count": "12", "mode.kind": "medium",
            "flags.verbose": True, "gone.param": 3}}).encode())

    async def main() -> ParamStore:
        store = await started(state_dir)
        await store.close()
        return store
    store = run(main())
    assert store.get("motion.gain") == 1.0 and store.get("counter.count") == 0
    assert store.get("mode.kind") == "slow"
    assert store.get("flags.verbose") is True  # this one still fits
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("motion.gain" in w and "above max" in w for w in warnings)
    assert any("gone.param" in w and "does not declare" in w for w in warnings)


def test_a_temp_file_left_by_a_crash_is_removed_and_the_old_value_kept(state_dir: Path
                                                                       ) -> None:
    path = state_file(state_dir, ROBOT.name)
    write_atomic(path, json.dumps({"format": "bbd-params", "version": 1, "robot": "ptest",
                                   "values": {"counter.count": 9}}).encode())
    stale = path.with_name(path.name + ".abc123.tmp")
    stale.write_bytes(b'{"format": "bbd-pa')  # a write cut short before its rename
    assert read_state(path, "ptest") == {"counter.count": 9}
    assert not stale.exists()


def test_an_unwritable_state_dir_keeps_running(tmp_path: Path, caplog: Any) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")

    async def main() -> ParamStore:
        store = await started(blocker / "sub", coalesce=0)
        await store.set("counter.count", 3)
        with pytest.raises(BbdError) as e:
            await store.flush()
        assert e.value.kind is ErrorKind.INTERNAL
        assert store.get("counter.count") == 3
        await store.close()
        return store
    store = run(main())
    assert store.counters.write_errors >= 1


# ---- commands: ctx.params and options that follow a parameter ------------------------------

COMMANDS = """
name = "cmds"
[commands.follow]
handler = "params_handlers:Follow"
allowed_states = ["disarmed"]
options = { speed = { param = "motion.speed" }, mode = "fixed" }
[commands.read]
handler = "params_handlers:read_params"
allowed_states = ["disarmed"]
[parameters.motion.speed]
type = "float"
default = 1.0
max = 5.0
[parameters.motion.other]
type = "int"
default = 0
"""


def test_commands_read_params_and_follow_referenced_ones() -> None:
    robot = load_robot_text(COMMANDS, file="cmds.toml")

    async def main() -> None:
        runtime = Runtime(robot)
        store = ParamStore(robot, runtime.pubsub, runtime.safety, None)
        await store.start()
        runtime.params = store
        await runtime.start()
        await store.set("motion.speed", 2.0)
        out = await runtime.wait(await runtime.execute("read"))
        assert out.ok and out.value == {"motion.speed": 2.0, "motion.other": 0}
        exec_id = await runtime.execute("follow")
        await asyncio.sleep(0.01)
        await store.set("motion.speed", 3.0)
        await store.set("motion.other", 4)  # not referenced: no handle_options
        await store.set("motion.speed", 4.0)
        await asyncio.sleep(0.01)
        runtime.pubsub.publish(["test", exec_id], ParameterChanged(name="x", old=0, new=0))
        out = await runtime.wait(exec_id, timeout=2.0)
        assert out.ok, out
        assert out.value["seen"] == [{"speed": 2.0, "mode": "fixed"},
                                     {"speed": 3.0, "mode": "fixed"},
                                     {"speed": 4.0, "mode": "fixed"}]
        assert out.value["params"] == {"motion.speed": 4.0, "motion.other": 4}
        await runtime.shutdown()
        await store.close()
    run(main())


def test_without_a_store_commands_see_the_defaults() -> None:
    robot = load_robot_text(COMMANDS, file="cmds.toml")

    async def main() -> None:
        runtime = Runtime(robot)
        await runtime.start()
        out = await runtime.wait(await runtime.execute("read"))
        assert out.value == {"motion.speed": 1.0, "motion.other": 0}
        await runtime.shutdown()
    run(main())


def test_write_atomic_syncs_the_data_before_the_rename_and_the_dir_after(
        tmp_path: Path, monkeypatch: Any) -> None:
    import os


    path = tmp_path / "new" / "params-x.json"
    calls: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        import stat

        calls.append("fsync dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync file")
        real_fsync(fd)

    def replace(src: Any, dst: Any) -> None:
        calls.append("replace")
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    write_atomic(path, b"one")
    # the new directory's entry, the data, the rename, the rename's directory entry
    assert calls == ["fsync dir", "fsync file", "replace", "fsync dir"]
    assert path.read_bytes() == b"one"


@pytest.mark.parametrize("fail_at", ["write", "fsync", "replace"])
def test_a_write_cut_short_leaves_the_old_file(tmp_path: Path, monkeypatch: Any,
                                               fail_at: str) -> None:
    import os


    path = tmp_path / "params-x.json"
    write_atomic(path, b"old")

    def boom(*a: Any, **k: Any) -> None:
        raise OSError(28, "No space left on device")

    if fail_at == "write":
        real_fdopen = os.fdopen

        class Full:
            def __init__(self, f: Any) -> None:
                self.f = f

            def __enter__(self) -> Any:
                self.f.write = boom
                return self.f

            def __exit__(self, *exc: Any) -> None:
                self.f.close()

        monkeypatch.setattr(os, "fdopen", lambda fd, mode: Full(real_fdopen(fd,
                                                                                       mode)))
    else:
        monkeypatch.setattr(os, fail_at, boom)
    with pytest.raises(OSError):
        write_atomic(path, b"new")
    monkeypatch.undo()
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["params-x.json"]  # no temp file left


def test_close_does_not_wait_forever_for_a_hung_disk(state_dir: Path, monkeypatch: Any,
                                                     caplog: Any) -> None:
    import threading

    import bbd.params

    release = threading.Event()

    def hung(path: Path, data: bytes) -> None:
        release.wait(10)

    monkeypatch.setattr(bbd.params, "write_atomic", hung)

    async def main() -> None:
        store = await started(state_dir, coalesce=0)
        await store.set("counter.count", 1)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await store.close(timeout=0.2)
        assert loop.time() - t0 < 2.0
        release.set()
    run(main())
    assert any("did not finish" in r.getMessage() for r in caplog.records)


def test_a_daemon_that_cannot_create_the_default_state_dir_uses_the_users(
        tmp_path: Path, monkeypatch: Any) -> None:
    import bbd.daemon
    from bbd.config import DaemonConfig
    from bbd.daemon import Daemon, Loaded, Options

    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(bbd.daemon, "_can_create", lambda path: False)

    async def main(opts: Options) -> Path | None:
        d = Daemon(opts)
        d.loaded = Loaded(DaemonConfig(), None, ROBOT, str(PARAMS_ROBOT))
        runtime = Runtime(ROBOT)
        await d._build_params(runtime)
        assert d.params is not None and runtime.params is d.params
        await d.params.close()
        return d.params.path

    assert run(main(Options())) == tmp_path / "xdg" / "bbd" / "params-ptest.json"
    # an explicit --state-dir is used as given, even when it cannot be written
    assert run(main(Options(state_dir=str(tmp_path / "mine")))) == \
        tmp_path / "mine" / "params-ptest.json"
