"""bbd.testing: the fake-time loop that the rest of the suite relies on."""

from __future__ import annotations

import asyncio
import socket
import threading

import pytest

from bbd.testing import FakeTimeLoop, run


def test_sleep_takes_no_real_time_and_advances_the_clock() -> None:
    async def body() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await asyncio.sleep(3600)
        return loop.time() - t0

    assert run(body()) == 3600


def test_timers_fire_in_order() -> None:
    async def body() -> list[str]:
        loop = asyncio.get_running_loop()
        order: list[str] = []
        loop.call_later(2.0, order.append, "b")
        loop.call_later(1.0, order.append, "a")
        loop.call_later(3.0, order.append, "c")
        await asyncio.sleep(5)
        return order

    assert run(body()) == ["a", "b", "c"]


def test_wait_for_timeout_is_exact() -> None:
    async def body() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(asyncio.Event().wait(), 2.5)
        return loop.time() - t0

    assert run(body()) == 2.5


def test_threads_and_sockets_still_wake_the_loop() -> None:
    async def body() -> tuple[str, bytes]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[str] = loop.create_future()
        threading.Thread(target=lambda: loop.call_soon_threadsafe(fut.set_result, "hi")).start()
        got = await fut  # no timer pending: the loop really waits for the thread
        a, b = socket.socketpair()
        a.setblocking(False)
        b.sendall(b"x")
        data = await loop.sock_recv(a, 1)
        a.close()
        b.close()
        return got, data

    assert run(body()) == ("hi", b"x")


def test_a_loop_can_start_at_any_time() -> None:
    loop = FakeTimeLoop(start=1000.0)
    try:
        loop.run_until_complete(asyncio.sleep(10))
        assert loop.time() == 1010.0
    finally:
        loop.close()
