"""NotifyListener, the receiver shipped for users' own tests."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bbd.testing.notify import NotifyListener

SEND = """
import os, socket
addr = os.environ["NOTIFY_SOCKET"]
addr = "\\0" + addr[1:] if addr.startswith("@") else addr
s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
for text in ("STATUS=starting", "READY=1\\nSTATUS=up"):
    s.sendto(text.encode(), addr)
"""


def test_records_sender_pid_lines_and_order(listener: NotifyListener) -> None:
    proc = subprocess.Popen([sys.executable, "-c", SEND], env=dict(os.environ, **listener.env()))
    ready = listener.wait_for("READY=1", timeout=10, proc=proc)
    assert proc.wait(10) == 0
    assert ready.pid == proc.pid  # what systemd checks for NotifyAccess=main
    assert ready.fields == {"READY": "1", "STATUS": "up"}
    assert [m.raw for m in listener.messages] == ["STATUS=starting", "READY=1\nSTATUS=up"]
    assert listener.lines() == ["STATUS=starting", "READY=1", "STATUS=up"]
    assert listener.wait_for("STATUS=", timeout=1).raw == "STATUS=starting"
    assert listener.wait_for("STATUS=", timeout=1, after=0) is ready
    assert ready.ts >= listener.messages[0].ts


def test_gives_up_when_the_process_exits_without_the_line(listener: NotifyListener) -> None:
    proc = subprocess.Popen([sys.executable, "-c", SEND], env=dict(os.environ, **listener.env()))
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="exited with 0") as err:
        listener.wait_for("STOPPING=1", timeout=60, proc=proc)
    assert time.monotonic() - t0 < 30
    assert "READY=1" in str(err.value)  # says what did arrive


def test_timeout_lists_what_arrived(listener: NotifyListener) -> None:
    with pytest.raises(TimeoutError, match=r"received \[\]"):
        listener.wait_for("READY=1", timeout=0.01)


def test_filesystem_socket_is_removed_on_close(tmp_path: Path) -> None:
    path = tmp_path / "n.sock"
    with NotifyListener(path) as nl:
        assert nl.env() == {"NOTIFY_SOCKET": str(path)} and path.exists()
        assert nl.env(watchdog_usec=5, watchdog_pid=7) == {
            "NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "5", "WATCHDOG_PID": "7"}
    assert not path.exists()
