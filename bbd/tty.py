"""One frame written whole on a tty fd and drained onto the wire: what an
emergency torque-off needs. No I/O library, no asyncio: the e-stop guardian
process (bbd/rpc/guardian.py) uses it as well as the drivers.

Example::

    fd = os.open("/dev/ttyUSB0", os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
    write_frame(fd, FeetechBus.emergency_frame)   # raises OSError if it could not
"""

from __future__ import annotations

import contextlib
import os
import select
import termios
import time


def write_frame(fd: int, data: bytes, budget: float = 0.05) -> None:
    """Write all of `data` on `fd` (non-blocking: waits for room at most
    `budget` seconds, then raises BlockingIOError), then tcdrain it so it is
    on the wire, not just in a buffer (a drain that fails is ignored)."""
    view = memoryview(data)
    deadline = time.monotonic() + budget
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            if time.monotonic() > deadline:
                raise
            select.select([], [fd], [], 0.005)
    with contextlib.suppress(termios.error, OSError):
        termios.tcdrain(fd)
