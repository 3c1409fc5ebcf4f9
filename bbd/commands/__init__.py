"""Built-in command handlers, referenced from robot files as ``bbd.commands:Name``.

Example::

    [commands.arm]
    handler = "bbd.commands:Arm"
    allowed_states = ["disarmed"]

    [commands.move_to]
    handler = "bbd.commands:MoveTo"
    category = "motion"
    timeout = 10.0
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping
from typing import Any, ClassVar

from bbd.command import Command, Context, Err, Ok, Result
from bbd.errors import BbdError, ErrorKind
from bbd.messages import BeginMotion, EndMotion
from bbd.robot import ArgType, ArgumentSpec, Robot
from bbd.safety import SafetyState


class _NoOptions(Command):
    """A built-in that takes no handler options (a typo in the robot file's
    ``options`` is then a load error, not silently ignored)."""

    def __init__(self) -> None:
        super().__init__()


class Arm(_NoOptions):
    """Arm the robot (hardware holds its present pose), then enter the
    robot's initial state."""

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        try:
            await ctx.safety.arm()
        except BbdError as e:
            return Err(e.kind_name, e.message, **e.data)
        return Ok(None, next_state=ctx.robot.initial_state)

    def handle_safety_state_change(self, state: SafetyState) -> Result | None:
        # a failed arm disarms again; that is this command's own business
        return None


class Disarm(_NoOptions):
    """Disarm the robot: every disarm hook, torque off; ends in ``disarmed``
    (or fails with ``safety_error`` when a disarm could not be confirmed)."""

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        state = await ctx.safety.disarm(f"command {ctx.command}")
        if state is SafetyState.ERROR:
            return Err(ErrorKind.SAFETY_ERROR, ctx.safety.reason, state=state.value)
        return Ok(None, next_state="disarmed")

    def handle_safety_state_change(self, state: SafetyState) -> Result | None:
        return None  # the change is this command's doing


class SetState(Command):
    """Move the robot to the operational state given by option ``to``."""

    state_options = ("to",)

    def __init__(self, to: str) -> None:
        super().__init__(to=to)
        self.to = to

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        return Ok({"state": self.to}, next_state=self.to)


class Noop(_NoOptions):
    """Do nothing and succeed (for tests, benchmarks and health checks)."""

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        return Ok(None)


class Wait(_NoOptions):
    """Sleep for ``seconds``, then succeed (for tests and demos)."""

    arguments: ClassVar[Mapping[str, ArgumentSpec]] = {
        "seconds": ArgumentSpec("seconds", ArgType.FLOAT, required=True,
                                doc="how long to wait (s)"),
    }

    @classmethod
    def validate(cls, goal: Mapping[str, Any], robot: Robot) -> None:
        if goal.get("seconds", 0.0) < 0:
            raise BbdError(ErrorKind.INVALID_ARGUMENT, "seconds must not be negative",
                           argument="seconds", reason="negative")

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        await asyncio.sleep(goal["seconds"])
        return Ok({"waited": goal["seconds"]})


def _float_arg(name: str, doc: str, default: float | None = None) -> ArgumentSpec:
    return ArgumentSpec(name, ArgType.FLOAT, default=default, doc=doc)


class MoveTo(Command):
    """Move joints to targets (joint space, SI units) and finish when every
    joint is within ``tolerance``; fails with the command's timeout.

    On cancel, timeout or disarm the arm holds where it is (goals := present
    positions).
    """

    arguments: ClassVar[Mapping[str, ArgumentSpec]] = {
        "positions": ArgumentSpec("positions", ArgType.MAP, required=True,
                                  doc="joint name -> target position (rad or m)"),
        "velocity": _float_arg("velocity", "joint speed limit (rad/s or m/s); default: "
                               "each joint's limit"),
        "tolerance": _float_arg("tolerance", "how close counts as reached (rad or m)", 0.02),
    }
    #: how often joint states are checked (s); the bus rate is a good choice
    poll_interval: ClassVar[float] = 0.01

    def __init__(self, poll_interval: float | None = None) -> None:
        super().__init__()
        self.interval = poll_interval or self.poll_interval
        self.targets: dict[str, float] = {}
        self.ctx: Context | None = None

    @classmethod
    def validate(cls, goal: Mapping[str, Any], robot: Robot) -> None:
        positions = goal.get("positions")
        if positions is not None:
            cls._check_positions(positions, robot)
        for key in ("velocity", "tolerance"):
            v = goal.get(key)
            if v is not None and v <= 0:
                raise BbdError(ErrorKind.INVALID_ARGUMENT, f"{key} must be positive",
                               argument=key, reason="not positive")

    @staticmethod
    def _check_positions(positions: Mapping[str, Any], robot: Robot) -> None:
        if not positions:
            raise BbdError(ErrorKind.INVALID_ARGUMENT, "positions is empty",
                           argument="positions", reason="empty")
        joints = robot.topology.joints
        for name, value in positions.items():
            j = joints.get(name)
            if j is None or not j.movable:
                movable = [n for n, jj in joints.items() if jj.movable]
                raise BbdError(ErrorKind.INVALID_ARGUMENT, f"unknown joint {name!r}; "
                               f"expected one of: {', '.join(movable)}",
                               argument="positions", reason=f"unknown joint {name!r}",
                               joint=name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise BbdError(ErrorKind.INVALID_ARGUMENT, f"positions.{name}: expected a "
                               f"number, got {type(value).__name__}", argument="positions",
                               reason=f"{name}: not a number", joint=name)

    def goal_positions(self, goal: dict[str, Any], ctx: Context) -> dict[str, float]:
        """The targets to move to (Home overrides this)."""
        return {k: float(v) for k, v in goal["positions"].items()}

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        self.ctx = ctx
        tolerance = float(goal.get("tolerance") or 0.02)
        velocity = goal.get("velocity")
        targets = self.goal_positions(goal, ctx)
        try:
            before = ctx.joints
            self.targets = await ctx.set_positions(targets, velocity)
            self._begin(before, velocity)
            while True:
                now = ctx.joints
                if all(j in now and abs(now[j].position - t) <= tolerance
                       for j, t in self.targets.items()):
                    for j in self.targets:
                        ctx.publish(["actuator", j], EndMotion(position=now[j].position))
                    return Ok({"positions": {j: now[j].position for j in self.targets}})
                await asyncio.sleep(self.interval)
        except asyncio.CancelledError:
            self._hold()
            raise

    def _begin(self, before: Mapping[str, Any], velocity: float | None) -> None:
        assert self.ctx is not None
        joints = self.ctx.robot.topology.joints
        for j, target in self.targets.items():
            start = before[j].position if j in before else target
            speed = velocity or joints[j].limit.velocity
            eta = abs(target - start) / speed if speed else 0.0
            self.ctx.publish(["actuator", j], BeginMotion(
                initial_position=start, target_position=target,
                expected_arrival=time.time() + eta))

    def _hold(self) -> None:
        """Stop where we are: goals := present positions (best effort; when
        disarmed the hardware already let go)."""
        ctx = self.ctx
        if ctx is None or not self.targets or not ctx.active:
            return
        try:
            present = ctx.joints
            here = {j: present[j].position for j in self.targets if j in present}
            if ctx.safety.state is SafetyState.ARMED and here:
                ctx.set_positions_nowait(here)
            for j, p in here.items():
                ctx.publish(["actuator", j], EndMotion(position=p, reached=False))
        except Exception:  # holding must never mask the cancellation
            ctx.log.exception("could not hold position")


class Home(MoveTo):
    """Move every movable joint to its ``home`` position (0 when unset)."""

    arguments: ClassVar[Mapping[str, ArgumentSpec]] = {
        k: v for k, v in MoveTo.arguments.items() if k != "positions"
    }

    def goal_positions(self, goal: dict[str, Any], ctx: Context) -> dict[str, float]:
        present = ctx.joints
        return {j.name: j.home for j in ctx.robot.topology.movable_joints()
                if not present or j.name in present}


__all__ = ["Arm", "Disarm", "Home", "MoveTo", "Noop", "SetState", "Wait"]
