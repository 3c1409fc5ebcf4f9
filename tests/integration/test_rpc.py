"""The protocol over a real socket against the real daemon (both event loops).

The daemon is shared by the module: every test leaves it disarmed with
nothing running (the `clean` fixture checks and restores that).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from typing import Any

import pytest
from bbd_itest import Daemon, RawConn

from bbctl.base import CommandFailed, RpcError
from bbctl.client import Client
from bbctl.sync import SyncClient
from bbd.rpc.framing import encode_frame


@pytest.fixture
def d(shared_daemon: Daemon) -> Iterator[Daemon]:
    yield shared_daemon
    # leave it as we found it: disarmed, nothing running, the daemon alive
    assert shared_daemon.proc.poll() is None, shared_daemon.logs()
    with shared_daemon.client() as c:
        c.cancel(all=True)
        c.disarm("test cleanup")
        st = c.state()
        assert st.safety == "disarmed"


@pytest.fixture
def c(d: Daemon) -> Iterator[SyncClient]:
    with d.client() as client:
        yield client


def _still_fine(d: Daemon) -> None:
    """The daemon answers a fresh connection."""
    with d.client() as other:
        other.ping()
        assert other.state().state in ("disarmed", "idle")


# --------------------------------------------------------------------------- basics


def test_hello_names_protocol_robot_and_role(c: SyncClient) -> None:
    h = c.hello()
    assert (h.protocol, h.robot, h.role) == (1, "itest", "operator")
    assert h.daemon


def test_info_and_commands_describe_the_robot(c: SyncClient) -> None:
    info = c.info()
    assert info.robot == "itest" and info.simulation is None and info.pid > 0
    assert {"disarmed", "idle", "recording"} <= set(info.states)
    assert info.categories == {"default": 1, "motion": 1, "work": 2}
    cmds = {x.name: x for x in c.commands()}
    echo = cmds["echo"]
    assert echo.category == "work"
    assert echo.arguments["x"].type == "float" and echo.arguments["x"].required
    assert echo.arguments["mode"].choices == ["slow", "fast"]


def test_arm_then_state_reads_what_the_command_left(c: SyncClient) -> None:
    out = c.execute_wait("arm")
    assert out.ok and out.next_state == "idle"
    st = c.state()
    assert (st.state, st.safety, st.operational_state) == ("idle", "armed", "idle")
    out = c.execute_wait("disarm")
    assert out.ok
    assert c.state().safety == "disarmed"


def test_refusals_carry_their_facts(c: SyncClient) -> None:
    with pytest.raises(RpcError) as e:
        c.execute("only_idle")
    assert e.value.kind == "not_allowed"
    assert e.value.data["current_state"] == "disarmed"
    assert e.value.data["allowed_states"] == ["idle"]
    with pytest.raises(RpcError) as e:
        c.execute("nope")
    assert e.value.kind == "unknown_command"
    with pytest.raises(RpcError) as e:
        c.execute("echo", {"x": "abc"})
    assert e.value.kind == "invalid_argument" and e.value.data["argument"] == "x"
    with pytest.raises(RpcError) as e:
        c.execute("echo", {})
    assert e.value.kind == "invalid_argument"


def test_run_returns_the_value_and_failures_raise(c: SyncClient) -> None:
    assert c.run("echo", {"x": 1})["x"] == 1.0
    with pytest.raises(CommandFailed) as e:
        c.run("fail")
    assert e.value.kind == "nope" and e.value.data == {"answer": 42}
    out = c.execute_wait("boom")
    assert not out.ok and out.error is not None and out.error.kind == "crashed"
    assert "exploded" in out.error.message


def test_values_the_wire_cannot_carry_are_errors_not_silence(c: SyncClient) -> None:
    sub = c.subscribe(["test", "opaque"])
    out = c.execute_wait("opaque")
    assert not out.ok and out.error is not None and out.error.kind == "crashed"
    ev = sub.next(timeout=5)  # the unencodable event is skipped, the next one arrives
    assert ev is not None and ev.payload["text"] == "after"
    sub.close()
    c.ping()


# --------------------------------------------------------------------------- executions


def test_await_yield_cancel_of_a_running_command(c: SyncClient) -> None:
    eid = c.execute("hold")
    assert c.yield_(eid) is None
    with pytest.raises(RpcError) as e:
        c.await_(eid, timeout=0.2)
    assert e.value.kind == "timeout" and e.value.data["id"] == eid
    assert [x.id for x in c.state().executing] == [eid]
    assert c.cancel(eid) == [eid]
    out = c.await_(eid)
    assert not out.ok and out.error is not None and out.error.kind == "cancelled"
    # the same outcome, again, for anyone
    assert c.yield_(eid) == out
    with pytest.raises(RpcError) as e:
        c.await_("never-was")
    assert e.value.kind == "unknown_execution"


def test_execute_wait_timeout_names_the_running_execution(c: SyncClient) -> None:
    with pytest.raises(RpcError) as e:
        c.execute_wait("hold", timeout=0.1)
    assert e.value.kind == "timeout"
    eid = e.value.data["id"]
    assert c.yield_(eid) is None  # it keeps running
    assert c.cancel(category="work") == [eid]


def test_category_full(c: SyncClient) -> None:
    ids = [c.execute("hold"), c.execute("hold")]
    with pytest.raises(RpcError) as e:
        c.execute("hold")
    assert e.value.kind == "category_full"
    assert e.value.data["limit"] == 2 and sorted(e.value.data["running"]) == sorted(ids)
    assert sorted(c.cancel(all=True)) == sorted(ids)


def test_pipelined_requests_come_back_out_of_order(d: Daemon, c: SyncClient) -> None:
    eid = c.execute("hold")
    raw = RawConn(d.socket)
    try:
        frames = b"".join(
            encode_frame(f)
            for f in (
                _msg(1, "await", {"id": eid}),
                _msg(2, "ping"),
                _msg(3, "state"),
            )
        )
        raw.send_bytes(frames)  # one write: the daemon sees them together
        first, second = raw.recv(), raw.recv()
        assert {first["id"], second["id"]} == {2, 3}
        # the blocking await held neither this connection nor another one
        assert c.cancel(eid) == [eid]
        done = raw.recv()
        assert done["id"] == 1 and done["result"]["error"]["kind"] == "cancelled"
    finally:
        raw.close()


def _msg(rid: int, method: str, params: dict[str, Any] | None = None) -> bytes:
    from bbd.rpc import schema

    return schema.encode({"id": rid, "method": method, "params": params or {}})


def test_too_many_in_flight_is_busy_and_only_for_that_connection(d: Daemon,
                                                                 c: SyncClient) -> None:
    eid = c.execute("hold")
    raw = RawConn(d.socket)
    try:
        for i in range(8):  # the shared daemon's max_in_flight
            raw.request(i + 1, "await", {"id": eid})
        raw.request(99, "await", {"id": eid})
        busy = raw.response(99)
        assert busy["error"]["kind"] == "busy" and busy["error"]["data"]["limit"] == 8
        assert raw.call(100, "ping") == {"id": 100, "result": {}}  # quick ones still go
        _still_fine(d)
        c.cancel(eid)
        got = {raw.recv()["id"] for _ in range(8)}
        assert got == set(range(1, 9))
    finally:
        raw.close()


# --------------------------------------------------------------------------- bad input


BAD_FRAMES = {
    "not msgpack": (b"\xc1\xc1\xc1", "bad_request", None),
    "not a map": (_msg(0, "x")[:0] + b"\x93\x01\x02\x03", "bad_request", None),
    "no method": (b"\x81\xa2id\x05", "bad_request", 5),
    "id not an int": (b"\x82\xa2id\xa1x\xa6method\xa4ping", "bad_request", None),
    "unknown method": (_msg(6, "fly"), "unknown_method", 6),
    "params not a map": (b"\x83\xa2id\x07\xa6method\xa5state\xa6params\x01", "invalid_params", 7),
    "wrong param type": (_msg(8, "execute", {"command": 3}), "invalid_params", 8),
    "missing param": (_msg(9, "await", {}), "invalid_params", 9),
    "negative timeout": (_msg(10, "await", {"id": "x", "timeout": -1}), "invalid_params", 10),
    "cancel without target": (_msg(11, "cancel", {}), "invalid_params", 11),
    "unknown command": (_msg(12, "execute", {"command": "fly"}), "unknown_command", 12),
    "unknown argument": (_msg(13, "execute", {"command": "echo", "args": {"x": 1, "zz": 2}}),
                         "invalid_argument", 13),
    "bad argument type": (_msg(14, "execute", {"command": "echo", "args": {"x": "a"}}),
                          "invalid_argument", 14),
    "bad choice": (_msg(15, "execute", {"command": "echo", "args": {"x": 1, "mode": "warp"}}),
                   "invalid_argument", 15),
    "empty topic segment": (_msg(16, "subscribe", {"topic": ["a", ""]}), "invalid_params", 16),
}


@pytest.mark.parametrize("case", list(BAD_FRAMES))
def test_bad_input_gets_its_kind_and_the_connection_survives(d: Daemon, c: SyncClient,
                                                             case: str) -> None:
    body, kind, rid = BAD_FRAMES[case]
    raw = RawConn(d.socket)
    try:
        raw.send_bytes(encode_frame(body))
        msg = raw.recv()
        assert msg["id"] == rid
        assert msg["error"]["kind"] == kind, msg
        assert isinstance(msg["error"]["message"], str) and msg["error"]["message"]
        # framing is still in sync on this connection, and the others are fine
        assert raw.call(1000, "ping") == {"id": 1000, "result": {}}
        c.ping()
    finally:
        raw.close()


def test_a_huge_frame_closes_only_that_connection(d: Daemon, c: SyncClient) -> None:
    raw = RawConn(d.socket)
    try:
        # a good request in the same write is answered before the refusal
        raw.send_bytes(encode_frame(_msg(1, "ping")) + (65537).to_bytes(4, "big") + b"x" * 100)
        assert raw.recv() == {"id": 1, "result": {}}
        msg = raw.recv()
        assert msg["id"] is None and msg["error"]["kind"] == "frame_too_large"
        assert msg["error"]["data"] == {"size": 65537, "limit": 65536}
        with pytest.raises((EOFError, ConnectionResetError)):
            raw.recv()
    finally:
        raw.close()
    c.ping()
    _still_fine(d)


def test_a_frame_at_the_limit_is_accepted(c: SyncClient) -> None:
    pad = "p" * 65000  # unknown keys are ignored; the frame stays under 64 KiB
    out = c.call("ping", {"pad": pad})
    assert out == {}


# --------------------------------------------------------------------------- subscriptions


def test_subscription_delivers_in_order_with_types(c: SyncClient) -> None:
    sub = c.subscribe(["test", "chatter"])
    assert c.run("chatter", {"count": 10}) == 10
    events = [sub.next(timeout=5) for _ in range(10)]
    assert [e.payload["data"]["i"] for e in events if e] == list(range(10))
    assert {e.type for e in events if e} == {"Text"}
    assert all(e and e.topic == ["test", "chatter"] and e.dropped == 0 for e in events)
    sub.close()


def test_subscription_type_filter_and_prefix(c: SyncClient) -> None:
    sub = c.subscribe(["command"], types=["CommandEvent"])
    eid = c.execute("echo", {"x": 2})
    statuses: list[str] = []
    while len(statuses) < 2:
        ev = sub.next(timeout=5)
        assert ev is not None
        assert ev.topic[:3] == ["command", "echo", eid]
        statuses.append(ev.payload["status"])
    assert statuses == ["started", "succeeded"]
    sub.close()


def test_max_rate_coalesces_to_the_newest_and_counts_drops(c: SyncClient) -> None:
    sub = c.subscribe(["test", "chatter"], max_rate=4.0)
    assert c.run("chatter", {"count": 200}) == 200
    first = sub.next(timeout=5)
    last = sub.next(timeout=5)
    assert first is not None and last is not None
    # the first goes at once (what the bounded queue kept of the burst: every
    # message before it counted as dropped); the rest wait for the next slot,
    # and the newest wins
    assert first.payload["data"]["i"] == first.dropped
    assert last.payload["data"]["i"] == 199
    assert first.dropped + last.dropped == 198
    assert last.ts - first.ts >= 0  # published order kept
    assert sub.next(timeout=0.4) is None
    sub.close()


def test_a_slow_reader_loses_oldest_events_counted_never_blocks_the_daemon(
        d: Daemon, c: SyncClient) -> None:
    raw = RawConn(d.socket)
    try:
        assert raw.call(1, "subscribe", {"topic": ["test", "chatter"]})["result"]["sub"] == 1
        n = 30000
        # the raw connection does not read while this runs: its queue overflows
        assert c.run("chatter", {"count": n}) == n
        _still_fine(d)
        got = dropped = 0
        last_i = -1
        while got + dropped < n:
            ev = raw.recv(timeout=5)
            i = ev["payload"]["data"]["i"]
            assert i > last_i  # never reordered, never duplicated
            last_i = i
            got += 1
            dropped += ev["dropped"]
        assert got + dropped == n and dropped > 0 and last_i == n - 1
    finally:
        raw.close()


def test_unsubscribe_stops_events(c: SyncClient) -> None:
    sub = c.subscribe(["test", "chatter"])
    sub.close()
    c.run("chatter", {"count": 5})
    c.ping()
    assert not c._events  # nothing queued for a closed subscription
    assert sub.next(timeout=0.2) is None


def test_a_client_that_never_reads_is_throttled_not_buffered(d: Daemon, c: SyncClient) -> None:
    import select

    raw = RawConn(d.socket)
    try:
        raw.sock.setblocking(False)
        frame = encode_frame(_msg(1, "state"))
        sent, cap = 0, 100_000
        pending = b""
        # send whenever the socket takes more; a daemon that keeps reading
        # requests it cannot deliver answers to (buffering them) takes all of them
        while sent < cap:
            _, writable, _ = select.select([], [raw.sock], [], 0.5)
            if not writable:
                break  # stalled: the daemon stopped reading us
            if not pending:
                pending = frame * 64
            try:
                n = raw.sock.send(pending)
            except BlockingIOError:
                continue
            pending = pending[n:]
            sent += n // len(frame)
        assert sent < cap, "the daemon kept reading requests whose answers nobody reads"
        _still_fine(d)
        c.ping()
    finally:
        raw.close()


# --------------------------------------------------------------------------- disconnects


def _wait_stats(c: SyncClient, key: str, want: int, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        got = c.stats()["rpc"][key]
        if got == want:
            return
        assert time.monotonic() < deadline, f"rpc.{key} stays {got}, want {want}"


def test_disconnect_mid_await_leaves_the_command_running(d: Daemon, c: SyncClient) -> None:
    eid = c.execute("hold")
    raw = RawConn(d.socket)
    raw.request(1, "await", {"id": eid})
    raw.call(2, "ping")  # the await is in flight
    raw.close()
    _wait_stats(c, "connections", 1)
    assert c.yield_(eid) is None
    assert c.cancel(eid) == [eid]
    assert c.await_(eid).error.kind == "cancelled"  # type: ignore[union-attr]


def test_disconnect_mid_subscription(d: Daemon, c: SyncClient) -> None:
    raw = RawConn(d.socket)
    raw.call(1, "subscribe", {"topic": []})
    raw.close()
    c.run("chatter", {"count": 500})
    _wait_stats(c, "subscriptions", 0)
    _still_fine(d)


def test_disconnect_mid_frame(d: Daemon, c: SyncClient) -> None:
    raw = RawConn(d.socket)
    raw.send_bytes((100).to_bytes(4, "big") + b"\x82\xa2id")
    raw.close()
    _wait_stats(c, "connections", 1)
    _still_fine(d)


# --------------------------------------------------------------------------- async client


def test_async_client_pipelines_and_iterates(d: Daemon) -> None:
    async def main() -> None:
        async with Client(d.socket) as cl:
            assert cl.role == "operator"
            eid = await cl.execute("hold")
            waiter = asyncio.ensure_future(cl.await_(eid))
            # many calls at once on one connection while the await blocks
            pongs = await asyncio.gather(*(cl.ping() for _ in range(50)))
            assert pongs == [None] * 50
            assert not waiter.done()
            sub = await cl.subscribe(["test", "chatter"])
            # fewer than the daemon's subscriber_queue (16): none dropped
            assert await cl.run("chatter", {"count": 12}) == 12
            seen = []
            async for ev in sub:
                seen.append(ev.payload["data"]["i"])
                if len(seen) == 12:
                    break
            assert seen == list(range(12))
            await sub.close()
            assert await cl.cancel(eid) == [eid]
            out = await waiter
            assert out.error is not None and out.error.kind == "cancelled"
            with pytest.raises(RpcError) as e:
                await cl.execute("only_idle")
            assert e.value.kind == "not_allowed"
            # reconnect on demand
            await cl.close()
            assert not cl.connected
            assert (await cl.state()).safety == "disarmed"

    asyncio.run(asyncio.wait_for(main(), 30))
