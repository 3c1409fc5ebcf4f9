"""Handlers of the reliability robots (imported by the daemon under test via
PYTHONPATH). The hostile ones that bbd.testing.handlers lacks live here."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from bbd.command import Command, Context, Ok, Result


async def echo(goal: dict[str, Any], ctx: Context) -> Any:
    """Return the validated goal: the good client checks it came back intact."""
    return goal


async def hold(goal: dict[str, Any], ctx: Context) -> Any:
    """Run until cancelled, disarmed or the daemon stops."""
    await asyncio.Event().wait()


class Busy(Command):
    """Blocks the event loop (a CPU-bound handler that never awaits) for
    `seconds`: every client and the bus hand-off stall meanwhile."""

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        end = time.monotonic() + float(goal["seconds"])
        n = 0
        while time.monotonic() < end:
            n += 1
        return Ok({"spins": n})
