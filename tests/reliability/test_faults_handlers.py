"""Fault matrix, handler faults (issue 8, point 6): a hostile handler in the
robot file, run through the real daemon over its socket.

Each fault must end the execution with an Outcome that says what happened,
free its category slot, and leave the daemon serving everyone else.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from bbd_rel import Bbd, clean, robot_file, start, until

from bbctl.sync import SyncClient


@pytest.fixture(scope="module")
def d() -> Iterator[Bbd]:
    daemon = start(robot=robot_file("rel.toml"))
    yield daemon
    daemon.close()


@pytest.fixture
def c(d: Bbd) -> Iterator[SyncClient]:
    with d.client() as client:
        yield client
        assert d.alive(), d.logs()[-3000:]
        clean(client)


def _slot_is_free(c: SyncClient) -> None:
    """The hostile category (limit 1) takes a new command: the slot was released."""
    out = c.execute_wait("crash_command", timeout=10)
    assert out.error is not None and out.error.kind == "crashed"


@pytest.mark.parametrize(("command", "hook"), [
    ("crash_init", "__init__"),
    ("crash_command", "handle_command"),
    ("crash_info", "handle_info"),
])
def test_a_hook_that_raises_ends_the_execution_as_crashed(c: SyncClient, command: str,
                                                          hook: str) -> None:
    before = c.stats()["runtime"]["executions"].get("crashed", 0)
    out = c.execute_wait(command, timeout=10)
    assert not out.ok and out.error is not None
    assert out.error.kind == "crashed"
    assert f"boom in {hook}" in out.error.message  # what raised, for people
    assert "Traceback" not in out.error.message  # the traceback goes to the log only
    assert c.stats()["runtime"]["executions"]["crashed"] == before + 1
    # the same outcome for a later await, and the slot is free again
    assert c.await_(out.id) == out
    _slot_is_free(c)


def test_result_that_raises_on_cancel_is_crashed_not_lost(c: SyncClient) -> None:
    eid = c.execute("crash_result")
    assert c.cancel(eid) == [eid]
    out = c.await_(eid, timeout=10)
    assert out.error is not None and out.error.kind == "crashed"
    assert "boom in result" in out.error.message
    _slot_is_free(c)


def test_safety_hook_that_raises_still_stops_the_command_and_disarms(c: SyncClient) -> None:
    c.run("arm")
    eid = c.execute("crash_safety")
    until(lambda: c.state().executing, what="crash_safety running")
    c.run("disarm")  # no cancel list: the handler hears the safety change
    out = c.await_(eid, timeout=10)
    assert out.error is not None and out.error.kind == "crashed"
    assert out.error.data.get("hook") == "handle_safety_state_change"
    assert c.state().safety == "disarmed"
    _slot_is_free(c)


@pytest.mark.parametrize("command", ["garbage_command", "garbage_value"])
def test_a_hook_returning_garbage_is_crashed(c: SyncClient, command: str) -> None:
    out = c.execute_wait(command, timeout=10)
    assert out.error is not None and out.error.kind == "crashed"
    _slot_is_free(c)


def test_a_handler_ignoring_cancellation_is_abandoned_after_the_grace(c: SyncClient) -> None:
    abandoned = c.stats()["runtime"]["abandoned"]
    eid = c.execute("stubborn")
    until(lambda: c.state().executing, what="stubborn running")
    t0 = time.monotonic()
    assert c.cancel(eid) == [eid]
    out = c.await_(eid, timeout=10)
    waited = time.monotonic() - t0
    assert out.error is not None and out.error.kind == "cancelled"
    assert out.error.data.get("abandoned") is True
    assert 0.5 < waited < 5.0  # the grace (1 s), not the handler's 30 s
    assert c.stats()["runtime"]["abandoned"] == abandoned + 1
    # its slot is released although its task is still running
    assert c.state().executing == []
    _slot_is_free(c)
    # the late Ok("too late") of the abandoned task never replaces the outcome
    assert c.await_(eid) == out


def test_a_busy_loop_delays_everyone_but_nothing_is_lost(d: Bbd, c: SyncClient) -> None:
    """A handler that never awaits holds the event loop: other clients wait
    (their requests are answered after it, none dropped), the lag shows in
    stats, and the daemon is normal again afterwards."""
    seconds = 0.6
    answers: list[tuple[int, float]] = []
    started = threading.Event()

    def other() -> None:
        with d.client("other") as o:
            started.wait(5)
            for i in range(20):
                t = time.monotonic()
                o.ping()
                answers.append((i, time.monotonic() - t))

    t = threading.Thread(target=other)
    t.start()
    eid = c.execute("busy", {"seconds": seconds})
    started.set()
    out = c.await_(eid, timeout=10)
    t.join(10)
    assert out.ok and out.value["spins"] > 0
    assert [i for i, _ in answers] == list(range(20))  # every ping answered, in order
    loop = c.stats()["loop"]
    assert loop["lag_max_ms"] >= seconds * 1e3 * 0.5, loop
    # afterwards the loop is free: a ping is quick again
    t0 = time.monotonic()
    c.ping()
    assert time.monotonic() - t0 < 0.5  # less than the 0.6 s it was held


def test_the_daemon_log_has_the_tracebacks_of_crashed_hooks(d: Bbd, c: SyncClient) -> None:
    c.execute_wait("crash_command", timeout=10)
    logs: Any = d.logs()
    assert "boom in handle_command" in logs and "Traceback" in logs
