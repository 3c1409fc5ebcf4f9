"""Test doubles shipped for users' own tests: virtual time and a fake robot.

- `FakeTimeLoop`: an asyncio event loop whose clock jumps straight to the next
  timer whenever nothing is ready, so a 10 s timeout takes microseconds and
  always fires in the same order. Use `run(coro)` like `asyncio.run`.
- `FakeActuation`: an `Actuation` whose joints move toward their goals at a
  fixed speed on the loop's clock, with safety hooks that can fail on demand.
- `DaemonProcess` (`bbd.testing.daemon`): the real `bbd` process on a socket
  of its own, ready through a real sd_notify listener, never left running.

Example::

    from bbd.testing import FakeActuation, run

    async def main():
        runtime = Runtime(robot, actuation=FakeActuation(robot))
        ...
    run(main())          # virtual time: asyncio.sleep(60) returns at once
"""

from __future__ import annotations

import asyncio
import selectors
from collections.abc import AsyncIterator, Coroutine, Mapping
from contextlib import asynccontextmanager
from typing import Any, TypeVar

from bbd.command import JointSample
from bbd.pubsub import Message, Subscription
from bbd.robot import Robot
from bbd.runtime import Runtime
from bbd.safety import Safety
from bbd.testing.daemon import DaemonProcess, DaemonProcessError

T = TypeVar("T")


class _VirtualSelector(selectors.BaseSelector):
    """Wraps a real selector: polls it without blocking, and when nothing is
    ready, advances the loop's virtual clock by the timeout instead of
    sleeping. With no timer pending (timeout None) it really blocks, which is
    what a thread waking the loop through call_soon_threadsafe needs."""

    def __init__(self, loop: FakeTimeLoop) -> None:
        self._real = selectors.DefaultSelector()
        self._loop = loop

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._real.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._real.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._real.modify(fileobj, events, data)

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = self._real.select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:
            return self._real.select(None)
        self._loop.advance(timeout)
        return []

    def close(self) -> None:
        self._real.close()

    def get_key(self, fileobj: Any) -> selectors.SelectorKey:
        return self._real.get_key(fileobj)

    def get_map(self) -> Mapping[Any, selectors.SelectorKey]:
        return self._real.get_map()


class FakeTimeLoop(asyncio.SelectorEventLoop):
    """An event loop with virtual time (see the module doc). Real sockets and
    pipes still work; only the waiting for timers is skipped.

    Example::

        loop = FakeTimeLoop(start=1000.0)
        loop.run_until_complete(asyncio.sleep(3600))
        loop.time()    # 4600.0, immediately
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = start
        super().__init__(_VirtualSelector(self))
        # asyncio pops timers due within the clock resolution; keep it exact
        self._clock_resolution = 1e-9

    def time(self) -> float:
        return self._now

    def advance(self, seconds: float) -> None:
        """Move the clock forward (timers due by then run on the next turn)."""
        if seconds > 0:
            self._now += seconds


def new_loop() -> FakeTimeLoop:
    """A fresh FakeTimeLoop (a `loop_factory` for asyncio.Runner)."""
    return FakeTimeLoop()


def run(coro: Coroutine[Any, Any, T], *, debug: bool | None = None) -> T:
    """`asyncio.run` on a FakeTimeLoop.

    Example::

        assert run(asyncio.sleep(5, result=1)) == 1
    """
    with asyncio.Runner(loop_factory=new_loop, debug=debug) as runner:
        return runner.run(coro)


class FakeActuation:
    """An Actuation for unit tests: each joint moves toward its goal at
    `speed` (rad/s or m/s, capped by the call's velocity and the joint's
    limit) measured on the running loop's clock, and stops when torque is off.

    `register(safety)` adds arm/disarm hooks; set `fail_arm`, `fail_disarm`
    (returns False) or `hang_disarm` (never answers) to inject faults.

    Example::

        act = FakeActuation(robot, speed=1.0, positions={"elbow": 0.3})
        act.register(runtime.safety)
        act.set_positions({"elbow": 1.0})
        act.joint_states()["elbow"].position
    """

    def __init__(self, robot: Robot, speed: float = 1.0,
                 positions: Mapping[str, float] | None = None) -> None:
        self.robot = robot
        self.speed = speed
        self.joints = [j.name for j in robot.topology.movable_joints()]
        start = dict(positions or {})
        self._pos: dict[str, float] = {j: float(start.get(j, 0.0)) for j in self.joints}
        self._goal: dict[str, float] = dict(self._pos)
        self._vel: dict[str, float] = {j: speed for j in self.joints}
        self._moving: dict[str, float] = {j: 0.0 for j in self.joints}
        self._t: float | None = None
        self.torque = False
        self.fail_arm = False
        self.fail_disarm = False
        self.hang_disarm = False
        self.calls: list[tuple[str, Any]] = []

    def _now(self) -> float:
        try:
            return asyncio.get_running_loop().time()
        except RuntimeError:
            return self._t or 0.0

    def _advance(self) -> None:
        now = self._now()
        if self._t is None:
            self._t = now
        dt = max(0.0, now - self._t)
        self._t = now
        for j in self.joints:
            self._moving[j] = 0.0
            if not self.torque or dt == 0:
                continue
            err = self._goal[j] - self._pos[j]
            step = self._vel[j] * dt
            if abs(err) <= step:
                self._pos[j] = self._goal[j]
            else:
                self._pos[j] += step if err > 0 else -step
                self._moving[j] = self._vel[j] if err > 0 else -self._vel[j]

    def set_positions(self, targets: Mapping[str, float],
                      velocity: float | None = None) -> dict[str, float]:
        self._advance()
        self.calls.append(("set_positions", dict(targets)))
        out: dict[str, float] = {}
        joints = self.robot.topology.joints
        for name, value in targets.items():
            if name not in self._pos:
                raise KeyError(f"no actuator for joint {name!r}")
            lim = joints[name].limit
            v = float(value)
            if lim.lower is not None:
                v = max(v, lim.lower)
            if lim.upper is not None:
                v = min(v, lim.upper)
            speed = self.speed if velocity is None else min(abs(velocity), self.speed)
            if lim.velocity is not None:
                speed = min(speed, lim.velocity)
            self._goal[name] = out[name] = v
            self._vel[name] = speed
        return out

    def joint_states(self) -> dict[str, JointSample]:
        self._advance()
        return {j: JointSample(position=self._pos[j], velocity=self._moving[j], ts=self._now())
                for j in self.joints}

    def goals(self) -> dict[str, float]:
        return dict(self._goal)

    # -- safety hooks

    async def arm(self) -> None:
        self._advance()
        self.calls.append(("arm", None))
        if self.fail_arm:
            raise RuntimeError("fake arm failure")
        self._goal = dict(self._pos)  # never jump to a stale target
        self.torque = True

    async def disarm(self) -> bool:
        self._advance()
        self.calls.append(("disarm", None))
        if self.hang_disarm:
            await asyncio.Event().wait()
        if self.fail_disarm:
            return False
        self.torque = False
        return True

    def register(self, safety: Safety, name: str = "fake", timeout: float = 5.0) -> None:
        safety.register(name, disarm=self.disarm, arm=self.arm, timeout=timeout)


@asynccontextmanager
async def started_runtime(robot: Robot, *, armed: bool = False, speed: float = 1.0,
                          **kwargs: Any) -> AsyncIterator[tuple[Runtime, FakeActuation]]:
    """A started Runtime whose hardware is a FakeActuation; shut down on exit.

    Example::

        async with started_runtime(robot, armed=True) as (runtime, act):
            outcome = await runtime.wait(await runtime.execute("home"))
    """
    act = FakeActuation(robot, speed=speed)
    runtime = Runtime(robot, actuation=act, **kwargs)
    act.register(runtime.safety)
    await runtime.start()
    if armed:
        outcome = await runtime.wait(await runtime.execute(_arm_command(robot)))
        if not outcome.ok:
            raise RuntimeError(f"could not arm: {outcome}")
    try:
        yield runtime, act
    finally:
        await runtime.shutdown()


def _arm_command(robot: Robot) -> str:
    from bbd.commands import Arm

    for spec in robot.commands.values():
        if isinstance(spec.handler, type) and issubclass(spec.handler, Arm):
            return spec.name
    raise RuntimeError("the robot has no arm command")


def drain(sub: Subscription) -> list[Message]:
    """Everything queued on `sub`, oldest first, without waiting."""
    out = []
    while True:
        try:
            out.append(sub.get_nowait())
        except asyncio.QueueEmpty:
            return out


async def settle(turns: int = 10) -> None:
    """Let ready callbacks and tasks run a few turns (no time passes)."""
    for _ in range(turns):
        await asyncio.sleep(0)


__all__ = ["DaemonProcess", "DaemonProcessError", "FakeActuation", "FakeTimeLoop", "drain",
           "new_loop", "run", "settle", "started_runtime"]
