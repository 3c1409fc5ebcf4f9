"""Misbehaving and instrumented handlers for tests (unit, daemon and your own).

Reference them from a test robot file, e.g. ``handler =
"bbd.testing.handlers:Crash"`` with ``options = { where = "info" }``.
They are deliberately bad: never use them on a real robot.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Mapping
from typing import Any, ClassVar

from bbd.command import Command, Context, Err, Ok, Result
from bbd.messages import Text
from bbd.robot import ArgType, ArgumentSpec
from bbd.safety import SafetyState


class Crash(Command):
    """Raises RuntimeError in the hook named by option `where`: init,
    command, info, result or safety."""

    def __init__(self, where: str = "command") -> None:
        super().__init__(where=where)
        if where == "init":
            raise RuntimeError("boom in __init__")
        self.where = where

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        if self.where == "command":
            raise RuntimeError("boom in handle_command")
        if self.where == "info":
            ctx.send_after(0.0, "tick")
        return None

    async def handle_info(self, message: Any) -> Result | None:
        raise RuntimeError("boom in handle_info")

    def result(self, reason: str) -> Result:
        if self.where == "result":
            raise RuntimeError("boom in result")
        return Err(reason)

    def handle_safety_state_change(self, state: SafetyState) -> Result | None:
        if self.where == "safety":
            raise RuntimeError("boom in handle_safety_state_change")
        return super().handle_safety_state_change(state)


class Hang(Command):
    """Never finishes on its own (until cancelled, timed out or disarmed)."""

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        await asyncio.Event().wait()
        return None


class Stubborn(Command):
    """Ignores cancellation: after the first cancel it keeps running for
    `ignore` seconds (loop time), swallowing further cancels, then returns
    Ok("too late"). A handler that ignores cancellation *forever* would also
    block the event loop's own shutdown, so none is provided."""

    def __init__(self, ignore: float = 30.0) -> None:
        super().__init__(ignore=ignore)
        self.ignore = ignore

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        loop = asyncio.get_running_loop()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.Event().wait()
        deadline = loop.time() + self.ignore
        while loop.time() < deadline:
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.sleep(deadline - loop.time())
        return Ok("too late")


class Garbage(Command):
    """Returns something that is not a result, from the hook in option `where`
    (command or info), or an unencodable value (where = "value")."""

    def __init__(self, where: str = "command") -> None:
        super().__init__(where=where)
        self.where = where

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Any:
        if self.where == "command":
            return 42
        if self.where == "value":
            return Ok(object())
        if self.where == "next_state":
            return Ok(None, next_state="nowhere")
        ctx.send_after(0.0, "tick")
        return None

    async def handle_info(self, message: Any) -> Any:
        return "not a result"


class Gate(Command):
    """Runs until a `Text` is published on ``["test", "gate"]``: text "ok"
    ends with Ok(data), anything else with Err("refused"). Counts the other
    messages it saw."""

    def __init__(self, keep_on_disarm: bool = False) -> None:
        super().__init__(keep_on_disarm=keep_on_disarm)
        self.keep_on_disarm = keep_on_disarm
        self.seen = 0

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        ctx.subscribe(["test", "gate"], types=[Text])
        return None

    async def handle_info(self, message: Any) -> Result | None:
        self.seen += 1
        text = message.payload
        if text.text == "ok":
            return Ok({"data": text.data, "seen": self.seen})
        if text.text == "wait":
            return None
        return Err("refused", text.text)

    def handle_safety_state_change(self, state: SafetyState) -> Result | None:
        if self.keep_on_disarm:
            return None
        return super().handle_safety_state_change(state)


class Ticker(Command):
    """send_after every `period` s, `count` times; Ok(loop times seen)."""

    arguments: ClassVar[Mapping[str, ArgumentSpec]] = {
        "count": ArgumentSpec("count", ArgType.INT, default=3),
        "period": ArgumentSpec("period", ArgType.FLOAT, default=1.0),
    }

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        self.goal, self.ctx = goal, ctx
        self.times: list[float] = []
        ctx.send_after(goal["period"], "tick")
        return None

    async def handle_info(self, message: Any) -> Result | None:
        self.times.append(asyncio.get_running_loop().time())
        if len(self.times) >= self.goal["count"]:
            return Ok({"ticks": self.times})
        self.ctx.send_after(self.goal["period"], "tick")
        return None


class Transit(Command):
    """ctx.transition_state(goal["state"]), then Ok; with `then` also a
    next_state; with `crash` it raises after the transition instead."""

    arguments: ClassVar[Mapping[str, ArgumentSpec]] = {
        "state": ArgumentSpec("state", ArgType.STR, required=True),
        "then": ArgumentSpec("then", ArgType.STR),
        "crash": ArgumentSpec("crash", ArgType.BOOL, default=False),
    }

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        await ctx.transition_state(goal["state"])
        if goal.get("crash"):
            raise RuntimeError("crashed after the transition")
        return Ok(None, next_state=goal.get("then"))


async def echo(goal: dict[str, Any], ctx: Context) -> Any:
    """Plain handler: returns its goal."""
    return goal


async def nap(goal: dict[str, Any], ctx: Context) -> Any:
    """Plain handler: sleeps `seconds` (default 1)."""
    await asyncio.sleep(goal.get("seconds", 1.0))
    return {"slept": goal.get("seconds", 1.0)}


async def explode(goal: dict[str, Any], ctx: Context) -> Any:
    """Plain handler: raises ValueError."""
    raise ValueError("plain boom")


async def bad_value(goal: dict[str, Any], ctx: Context) -> Any:
    """Plain handler: returns a value that cannot be encoded."""
    return {"x": object()}


nap.arguments = {  # type: ignore[attr-defined]
    "seconds": ArgumentSpec("seconds", ArgType.FLOAT, default=1.0),
}
