"""nod: the tutorial's first command, a plain ``async def`` handler.

docs/tutorial.md adds it to a copy of the SO-101 robot file; tests/docs runs
it. A plain handler gets the validated goal and a Context; whatever it returns
becomes ``Ok(value)``, and a cancel arrives as CancelledError at its await.
"""

from __future__ import annotations

from typing import Any

from bbd.command import Context
from bbd.messages import JointState
from bbd.robot import ArgType, ArgumentSpec


async def nod(goal: dict[str, Any], ctx: Context) -> dict[str, Any]:
    """Nod the wrist `times` times, then come back to where it started."""
    start = ctx.joints["wrist_flex"].position
    # a plain handler iterates its subscription (closed when the command ends)
    readings = ctx.subscribe(["sensor"], types=[JointState])
    for _ in range(goal["times"]):
        for target in (start + 0.5, start):
            await ctx.set_positions({"wrist_flex": target})
            while abs(ctx.joints["wrist_flex"].position - target) > 0.03:
                await readings.get()  # wait for the next reading; a cancel lands here
    return {"nods": goal["times"]}


# Declared arguments; the robot file may override them by name.
nod.arguments = {  # type: ignore[attr-defined]
    "times": ArgumentSpec("times", ArgType.INT, default=2, doc="how many nods"),
}
