"""Handlers for the systemd tests (put on PYTHONPATH of the daemon under test)."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from bbd.command import Context


async def block_loop(goal: dict[str, Any], ctx: Context) -> Any:
    """Block the whole event loop (never do this in a real handler)."""
    time.sleep(float(goal["seconds"]))  # noqa: ASYNC251 - the injected fault
    return goal["seconds"]


async def pause(goal: dict[str, Any], ctx: Context) -> Any:
    """Let `seconds` pass without blocking anything."""
    await asyncio.sleep(float(goal["seconds"]))
    return goal["seconds"]
