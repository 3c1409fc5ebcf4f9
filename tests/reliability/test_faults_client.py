"""Fault matrix, client faults (issue 8, point 6): clients that go away in the
middle of something, and clients that never read what they asked for.

The daemon must release everything a departed client held (its waits, its
subscriptions), never buffer without bound for a peer that does not read, and
never let one client slow down the others.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import pytest
from bbd_rel import Bbd, RawConn, clean, robot_file, settle, start, until

from bbctl.sync import SyncClient
from bbd.rpc import schema
from bbd.rpc.framing import encode_frame


@pytest.fixture(scope="module", params=["uvloop", "asyncio"])
def d(request: pytest.FixtureRequest) -> Iterator[Bbd]:
    """Both event loops: their transports' flow control differs."""
    daemon = start(robot=robot_file("rel.toml"), loop=request.param)
    yield daemon
    daemon.close()


@pytest.fixture
def c(d: Bbd) -> Iterator[SyncClient]:
    with d.client() as client:
        yield client
        assert d.alive(), d.logs()[-3000:]
        clean(client)


def _tasks(c: SyncClient) -> int:
    n: int = c.stats()["loop"]["tasks"]
    return n


def test_disconnect_mid_await_releases_the_waits_and_keeps_the_command(
        d: Bbd, c: SyncClient) -> None:
    tasks0 = _tasks(c)
    eid = c.execute("hold")
    raws = [RawConn(d.socket) for _ in range(5)]
    for raw in raws:
        for i in range(10):  # awaits and yields with a timeout
            raw.request(i * 2, "await", {"id": eid})
            raw.request(i * 2 + 1, "yield", {"id": eid, "timeout": 30})
        raw.request(100, "execute", {"command": "hold", "wait": True})
        raw.call(999, "ping")  # everything before it was dispatched
    assert c.stats()["rpc"]["in_flight"] == 5 * 21
    for raw in raws:
        raw.close()
    settle(c, "connections", 1)
    settle(c, "in_flight", 0)
    # the command is not the departed clients' to stop; it still runs
    assert c.yield_(eid) is None
    c.cancel(all=True)
    until(lambda: c.state().executing == [], what="cancelled")
    until(lambda: _tasks(c) <= tasks0 + 1, what="tasks back to the baseline")


def test_disconnect_mid_subscription_ends_its_forwarders(d: Bbd, c: SyncClient) -> None:
    subs0 = c.stats()["runtime"]["pubsub"]["subscribers"]
    raws = [RawConn(d.socket) for _ in range(5)]
    for raw in raws:
        for i in range(4):
            assert "result" in raw.call(i, "subscribe", {"topic": []})
    assert c.stats()["rpc"]["subscriptions"] == 20
    for raw in raws:
        raw.close()
    for i in range(50):  # publishes to the departed subscribers' queues
        c.run("echo", {"x": i})
    settle(c, "subscriptions", 0)
    until(lambda: c.stats()["runtime"]["pubsub"]["subscribers"] == subs0,
          what="pubsub subscribers back to before")


def test_disconnect_mid_frame_and_mid_execute(d: Bbd, c: SyncClient) -> None:
    raw = RawConn(d.socket)
    body = schema.encode({"id": 1, "method": "execute",
                          "params": {"command": "echo", "args": {"x": 1}, "wait": True}})
    raw.send_bytes(encode_frame(body)[:-3])
    raw.close()
    raw = RawConn(d.socket)
    raw.send(schema.decode_params("x", body))  # the whole execute, then gone
    raw.close()
    settle(c, "connections", 1)
    assert c.run("echo", {"x": 2}) == {"x": 2, "pos": {}, "tags": []}


def _never_reading_socket(path: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(path)
    return s


def test_a_client_that_never_reads_its_answers_is_not_buffered_without_bound(
        d: Bbd, c: SyncClient) -> None:
    """A peer pipelines requests with large answers and never reads: the
    daemon stops reading from it (its sends block) instead of queueing the
    answers in memory, and other clients are served as usual."""
    rss0 = d.rss_kb()
    s = _never_reading_socket(d.socket)
    s.settimeout(0.3)
    batch = encode_frame(schema.encode({"id": 1, "method": "commands"})) * 200
    sent = 0
    blocked = False
    t0 = time.monotonic()
    while time.monotonic() - t0 < 3.0:
        try:
            s.sendall(batch)
        except TimeoutError:
            blocked = True
            break
        sent += 200
    # meanwhile everyone else is served promptly
    t1 = time.monotonic()
    for _ in range(20):
        c.ping()
    others = time.monotonic() - t1
    growth = d.rss_kb() - rss0
    s.close()
    settle(c, "connections", 1)
    print(f"never-reading peer: {sent} requests sent, RSS +{growth} kB")
    assert blocked, f"the daemon kept reading: {sent} requests accepted, RSS +{growth} kB"
    assert growth < 16 * 1024, f"RSS grew {growth} kB for {sent} unread answers"
    assert others < 1.0


def test_a_subscriber_that_never_reads_loses_events_not_memory(
        d: Bbd, c: SyncClient) -> None:
    rss0 = d.rss_kb()
    s = _never_reading_socket(d.socket)
    s.sendall(encode_frame(schema.encode({"id": 1, "method": "subscribe",
                                          "params": {"topic": []}})))
    settle(c, "subscriptions", 1)
    dropped0 = c.stats()["rpc"]["events_dropped"]
    done = threading.Event()

    def load() -> None:
        with d.client("load") as o:
            for i in range(400):
                o.run("echo", {"x": i, "tags": list(range(50))})
        done.set()

    t = threading.Thread(target=load)
    t.start()
    t.join(60)
    assert done.is_set()
    t1 = time.monotonic()
    c.ping()
    assert time.monotonic() - t1 < 0.5
    growth = d.rss_kb() - rss0
    s.close()
    settle(c, "subscriptions", 0)
    stats = c.stats()
    # the subscriber's queue is bounded: the surplus is counted, then freed
    assert stats["runtime"]["pubsub"].get("dropped", 1) > 0 or \
        stats["rpc"]["events_dropped"] > dropped0, stats
    assert growth < 16 * 1024, f"RSS grew {growth} kB"
