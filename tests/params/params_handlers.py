"""Handlers of the parameter tests (in-process only)."""

from __future__ import annotations

from typing import Any

from bbd.command import Command, Context, Ok, Result


class Follow(Command):
    """Runs until told to stop; records the `speed` option it was started with
    and every change `handle_options` delivers."""

    def __init__(self, speed: float = 0.0, mode: str = "") -> None:
        super().__init__(speed=speed, mode=mode)
        self.seen: list[dict[str, Any]] = [dict(self.options)]

    async def handle_command(self, goal: dict[str, Any], ctx: Context) -> Result | None:
        self.ctx = ctx
        ctx.subscribe(["test", ctx.execution_id])
        return None

    def handle_options(self, options: dict[str, Any]) -> Result | None:
        self.seen.append(dict(options))
        return None

    async def handle_info(self, message: Any) -> Result | None:
        # any message ends the command: with what it saw and what ctx.params says now
        return Ok({"seen": self.seen, "params": dict(self.ctx.params)})


async def read_params(goal: dict[str, Any], ctx: Context) -> Any:
    """A plain handler: returns ctx.params."""
    return dict(ctx.params)
