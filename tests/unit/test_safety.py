"""The safety controller on its own: arm/disarm hooks, timeouts, error."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from bbd.errors import BbdError, ErrorKind
from bbd.messages import Transition
from bbd.pubsub import PubSub
from bbd.safety import Safety, SafetyState
from bbd.testing import drain


class Hooks:
    def __init__(self) -> None:
        self.log: list[str] = []
        self.disarm_result: Any = True
        self.disarm_raises = False
        self.disarm_hangs = False
        self.arm_raises = False

    async def arm(self) -> None:
        self.log.append("arm")
        if self.arm_raises:
            raise OSError("servo 3 not answering")

    async def disarm(self) -> Any:
        self.log.append("disarm")
        if self.disarm_hangs:
            await asyncio.Event().wait()
        if self.disarm_raises:
            raise OSError("port gone")
        return self.disarm_result


def transitions(sub: Any) -> list[tuple[str, str]]:
    return [(m.payload.from_, m.payload.to) for m in drain(sub)
            if isinstance(m.payload, Transition) and m.payload.kind == "safety"]


def test_arm_then_disarm_runs_the_hooks_and_publishes(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        ps = PubSub()
        sub = ps.subscribe(["state_machine"])
        s = Safety(ps)
        h = Hooks()
        s.register("bus", disarm=h.disarm, arm=h.arm)
        assert s.state is SafetyState.DISARMED
        assert await s.arm() is SafetyState.ARMED
        assert await s.disarm("done") is SafetyState.DISARMED
        assert h.log == ["arm", "disarm"]
        assert transitions(sub) == [("disarmed", "armed"), ("armed", "disarming"),
                                    ("disarming", "disarmed")]

    arun(body)


def test_disarm_hooks_run_concurrently_with_their_own_timeouts(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        started: list[float] = []

        def slow(delay: float) -> Any:
            async def hook() -> bool:
                started.append(asyncio.get_running_loop().time())
                await asyncio.sleep(delay)
                return True
            return hook

        s.register("a", disarm=slow(2.0), timeout=5.0)
        s.register("b", disarm=slow(3.0), timeout=5.0)
        await s.arm()
        t0 = asyncio.get_running_loop().time()
        assert await s.disarm() is SafetyState.DISARMED
        elapsed = asyncio.get_running_loop().time() - t0
        assert elapsed == pytest.approx(3.0)  # concurrent: the slowest, not the sum
        assert started == [t0, t0]

    arun(body)


@pytest.mark.parametrize("fault", ["false", "raises", "hangs"])
def test_any_disarm_failure_leaves_error(arun, fault: str) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        good, bad = Hooks(), Hooks()
        bad.disarm_result = fault != "false"
        bad.disarm_raises = fault == "raises"
        bad.disarm_hangs = fault == "hangs"
        s.register("good", disarm=good.disarm)
        s.register("bad", disarm=bad.disarm, timeout=5.0)
        await s.arm()
        t0 = asyncio.get_running_loop().time()
        assert await s.disarm("stop") is SafetyState.ERROR
        if fault == "hangs":
            assert asyncio.get_running_loop().time() - t0 == pytest.approx(5.0)
            assert "timed out after 5 s" in s.reason
        assert good.log == ["disarm"]  # the good one still ran
        assert [f.hook for f in s.last_failures] == ["bad"]
        # error sticks: arming is refused, a disarm retries but stays in error
        with pytest.raises(BbdError) as e:
            await s.arm()
        assert e.value.kind is ErrorKind.SAFETY_ERROR
        bad.disarm_result, bad.disarm_raises, bad.disarm_hangs = True, False, False
        assert await s.disarm() is SafetyState.ERROR
        assert await s.force_disarm() is SafetyState.DISARMED
        assert await s.arm() is SafetyState.ARMED

    arun(body)


def test_force_disarm_only_in_error(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        for state in ("disarmed", "armed"):
            if state == "armed":
                await s.arm()
            with pytest.raises(BbdError) as e:
                await s.force_disarm()
            assert e.value.kind is ErrorKind.NOT_ALLOWED
            assert e.value.data["current_state"] == state

    arun(body)


def test_failed_arm_disarms_and_raises(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        ok, bad = Hooks(), Hooks()
        bad.arm_raises = True
        s.register("ok", disarm=ok.disarm, arm=ok.arm)
        s.register("bad", disarm=bad.disarm, arm=bad.arm)
        with pytest.raises(BbdError) as e:
            await s.arm()
        assert e.value.kind is ErrorKind.SAFETY_ERROR
        assert "servo 3 not answering" in e.value.message
        assert "bad" in e.value.data["failures"]
        assert s.state is SafetyState.DISARMED
        assert ok.log == ["arm", "disarm"]  # torque that went on is taken off again

    arun(body)


def test_failed_arm_with_failed_disarm_is_error(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        h = Hooks()
        h.arm_raises, h.disarm_result = True, False
        s.register("bus", disarm=h.disarm, arm=h.arm)
        with pytest.raises(BbdError):
            await s.arm()
        assert s.state is SafetyState.ERROR

    arun(body)


def test_concurrent_disarms_share_one_run(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        count = 0

        async def hook() -> bool:
            nonlocal count
            count += 1
            await asyncio.sleep(1.0)
            return True

        s.register("bus", disarm=hook)
        await s.arm()
        a, b = await asyncio.gather(s.disarm("a"), s.disarm("b"))
        assert a is b is SafetyState.DISARMED
        assert count == 1
        assert await s.disarm() is SafetyState.DISARMED  # no-op when disarmed
        assert count == 1

    arun(body)


def test_a_cancelled_caller_does_not_cancel_the_disarm(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        done: list[bool] = []

        async def hook() -> bool:
            await asyncio.sleep(1.0)
            done.append(True)
            return True

        s.register("bus", disarm=hook)
        await s.arm()
        caller = asyncio.create_task(s.disarm())
        await asyncio.sleep(0.1)
        caller.cancel()
        await asyncio.sleep(2.0)
        assert done == [True] and s.state is SafetyState.DISARMED

    arun(body)


def test_disarm_during_arming_aborts_the_arm(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        log: list[str] = []

        async def arm() -> None:
            await asyncio.sleep(1.0)
            log.append("arm done")

        async def disarm() -> bool:
            log.append("disarm")
            return True

        s.register("bus", disarm=disarm, arm=arm)
        arming = asyncio.create_task(s.arm())
        await asyncio.sleep(0.5)
        assert await s.disarm("e-stop") is SafetyState.DISARMED
        with pytest.raises(BbdError) as e:
            await arming
        assert e.value.kind is ErrorKind.SAFETY_ERROR
        assert s.state is SafetyState.DISARMED  # never armed
        assert log == ["disarm", "arm done"]

    arun(body)


def test_listeners_see_every_change_and_a_bad_listener_is_harmless(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        seen: list[tuple[str, str]] = []

        def bad(old: SafetyState, new: SafetyState) -> None:
            raise RuntimeError("listener bug")

        s.add_listener(bad)
        s.add_listener(lambda o, n: seen.append((o.value, n.value)))
        await s.arm()
        await s.disarm()
        assert seen == [("disarmed", "armed"), ("armed", "disarming"),
                        ("disarming", "disarmed")]

    arun(body)


def test_sync_hooks_are_accepted(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        s.register("sync", disarm=lambda: True, arm=lambda: None)
        await s.arm()
        assert await s.disarm() is SafetyState.DISARMED

    arun(body)


def test_disarming_is_visible_as_soon_as_disarm_is_called(arun) -> None:  # type: ignore[no-untyped-def]
    async def body() -> None:
        s = Safety()
        s.register("bus", disarm=lambda: True)
        await s.arm()
        task = asyncio.create_task(s.disarm())
        await asyncio.sleep(0)  # the disarm call has started, its hooks have not run
        assert s.state is SafetyState.DISARMING
        assert await task is SafetyState.DISARMED

    arun(body)
