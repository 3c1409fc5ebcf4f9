"""A burst of clients connecting at once is queued by the kernel, not refused."""

from __future__ import annotations

import contextlib
import errno
import signal
import socket
from typing import Any

from bbd_itest import Daemon, RawConn

from bbd.rpc.server import LISTEN_BACKLOG

BURST = 400  # above the old backlog of 128, below the new one


def test_a_burst_of_connects_while_the_daemon_is_busy_is_queued(daemon_factory: Any) -> None:
    d: Daemon = daemon_factory()
    d.send_signal(signal.SIGSTOP)  # accepts nothing: only the kernel's backlog holds them
    socks: list[socket.socket] = []
    refused = 0
    try:
        for _ in range(BURST):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.setblocking(False)
            try:
                s.connect(d.socket)
            except OSError as e:
                if e.errno != errno.EAGAIN:
                    raise
                refused += 1
                s.close()
                continue
            socks.append(s)
    finally:
        d.send_signal(signal.SIGCONT)
    assert BURST < LISTEN_BACKLOG
    assert refused == 0, f"{refused} of {BURST} connects refused with EAGAIN"
    for s in socks:
        s.close()
    conn = RawConn(d.socket)  # and the daemon serves afterwards
    try:
        assert conn.call(1, "ping")["result"] == {}
    finally:
        with contextlib.suppress(OSError):
            conn.close()
