"""A module the daemon must never import because of a request: importing it
writes the file named by $BBD_REL_CANARY (see test_security.py)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

_path = os.environ.get("BBD_REL_CANARY")


def _mark(what: str) -> None:
    if _path:
        Path(_path).write_text(what + "\n")


_mark("imported")


async def touch(goal: dict[str, Any], ctx: Any) -> Any:
    _mark("called")
    return "pwned"


class Touch:
    def __init__(self, **options: Any) -> None:
        _mark("constructed")
