"""A real sd_notify receiver for tests: what systemd would see from your daemon.

`NotifyListener` binds an AF_UNIX datagram socket (a filesystem path or an
abstract name), receives in a background thread, and keeps every datagram
with its arrival time (monotonic) and the sender's PID (SCM_CREDENTIALS, the
same check systemd makes for ``NotifyAccess=main``).

Example::

    with NotifyListener(abstract=True) as nl:
        proc = subprocess.Popen(["bbd", "--robot", "arm.toml"], env={**os.environ, **nl.env()})
        msg = nl.wait_for("READY=1", timeout=10)
        assert msg.pid == proc.pid
        nl.wait_for("WATCHDOG=1", timeout=5, after=msg)
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import struct
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

_UCRED = struct.Struct("3i")  # struct ucred {pid_t pid; uid_t uid; gid_t gid;}


@dataclass(frozen=True, slots=True)
class NotifyMessage:
    """One datagram: its lines in order, as a dict, arrival time and sender.

    Example::

        msg.fields["STATUS"]       # "disarmed, 2 buses up"
        "READY=1" in msg           # True if that exact line is in the datagram
    """

    index: int
    ts: float  # time.monotonic() at arrival
    raw: str
    pid: int | None
    lines: tuple[str, ...] = field(default=())

    @property
    def fields(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for line in self.lines:
            key, _, value = line.partition("=")
            out[key] = value
        return out

    def __contains__(self, line: object) -> bool:
        return line in self.lines


class NotifyListener:
    """Collects sd_notify datagrams sent to `address` (put it in ``NOTIFY_SOCKET``).

    `path` binds a filesystem socket there; without it a fresh path in a
    temporary directory is used, or with ``abstract=True`` a unique abstract
    name (``@bbd-notify-<pid>-<n>``).

    Example::

        with NotifyListener() as nl:
            env = {**os.environ, **nl.env(watchdog_usec=200_000)}
            ...
            nl.wait_for("STOPPING=1", timeout=5)
            assert [m.lines[0] for m in nl.messages][:1] == ["READY=1"]
    """

    _serial = 0

    def __init__(self, path: str | os.PathLike[str] | None = None, *,
                 abstract: bool = False) -> None:
        self._tmpdir: tempfile.TemporaryDirectory[str] | None = None
        if abstract:
            NotifyListener._serial += 1
            name = f"bbd-notify-{os.getpid()}-{NotifyListener._serial}-{id(self):x}"
            self.address = "@" + name
            bind_to: str | bytes = b"\0" + name.encode()
            self.path: Path | None = None
        else:
            if path is None:
                self._tmpdir = tempfile.TemporaryDirectory(prefix="bbd-notify-")
                path = Path(self._tmpdir.name) / "notify.sock"
            self.path = Path(path)
            self.address = str(self.path)
            bind_to = self.address
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self._sock.bind(bind_to)
        self.messages: list[NotifyMessage] = []
        self._cond = threading.Condition()
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name="notify-listener", daemon=True)
        self._thread.start()

    def env(self, watchdog_usec: int | None = None,
            watchdog_pid: int | None = None) -> dict[str, str]:
        """The environment a service manager would give: ``NOTIFY_SOCKET`` (+ watchdog).

        Example::

            nl.env(watchdog_usec=500_000)
            # {"NOTIFY_SOCKET": "@bbd-notify-...", "WATCHDOG_USEC": "500000"}
        """
        env = {"NOTIFY_SOCKET": self.address}
        if watchdog_usec is not None:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        if watchdog_pid is not None:
            env["WATCHDOG_PID"] = str(watchdog_pid)
        return env

    def _run(self) -> None:
        cmsg_space = socket.CMSG_SPACE(_UCRED.size)
        while True:
            ready, _, _ = select.select([self._sock.fileno(), self._stop_r], [], [])
            if self._stop_r in ready:
                return
            try:
                data, ancdata, _flags, _addr = self._sock.recvmsg(65536, cmsg_space)
            except OSError:
                return
            ts = time.monotonic()
            pid: int | None = None
            for level, kind, payload in ancdata:
                if (level, kind) == (socket.SOL_SOCKET, socket.SCM_CREDENTIALS):
                    pid = _UCRED.unpack(payload[: _UCRED.size])[0]
            raw = data.decode(errors="replace")
            lines = tuple(line for line in raw.split("\n") if line)
            with self._cond:
                msg = NotifyMessage(len(self.messages), ts, raw, pid, lines)
                self.messages.append(msg)
                self._cond.notify_all()

    def lines(self) -> list[str]:
        """Every line received so far, in order, across datagrams."""
        with self._cond:
            return [line for msg in self.messages for line in msg.lines]

    def wait_for(self, line: str, timeout: float = 5.0, *,
                 after: NotifyMessage | int | None = None,
                 proc: subprocess.Popen[Any] | None = None) -> NotifyMessage:
        """The first datagram containing `line` (``"READY=1"``, or a ``KEY=`` prefix).

        `line` ending in ``=`` matches any value of that key (``"STATUS="``).
        `after` skips datagrams up to and including that one (or index).
        With `proc`, gives up as soon as that process has exited (and all it
        sent has been read) instead of waiting out the timeout.
        Raises TimeoutError listing what did arrive.

        Example::

            ready = nl.wait_for("READY=1", timeout=10, proc=daemon)
            nl.wait_for("WATCHDOG=1", timeout=2, after=ready)
        """
        start = 0 if after is None else (after.index if isinstance(after, NotifyMessage)
                                         else after) + 1
        deadline = time.monotonic() + timeout
        final = False
        with self._cond:
            while True:
                for msg in self.messages[start:]:
                    if _matches(msg, line):
                        return msg
                remaining = deadline - time.monotonic()
                exited = proc is not None and proc.poll() is not None and self._drained()
                if exited and not final:
                    # The receiver thread may hold a datagram it read but has not
                    # appended yet (it waits for this lock): one more short wait.
                    final = True
                    self._cond.wait(0.05)
                    continue
                if remaining <= 0 or exited:
                    got = [m.raw for m in self.messages]
                    why = (f"process {proc.pid} exited with {proc.returncode}"
                           if exited and proc is not None else f"within {timeout} s")
                    raise TimeoutError(f"no {line!r} {why} on {self.address}; "
                                       f"received {got!r}")
                self._cond.wait(remaining if proc is None else min(remaining, 0.05))

    def _drained(self) -> bool:
        # Nothing left in the socket's receive queue (the sender is gone, so
        # what is there is all there will be; the thread reads it promptly).
        ready, _, _ = select.select([self._sock.fileno()], [], [], 0)
        return not ready

    def matching(self, line: str) -> list[NotifyMessage]:
        """Every datagram received so far that contains `line` (same rule as `wait_for`)."""
        with self._cond:
            return [m for m in self.messages if _matches(m, line)]

    def close(self) -> None:
        """Stop the receiver thread and remove the socket."""
        if self._thread.is_alive():
            os.write(self._stop_w, b"x")
            self._thread.join(5)
        self._sock.close()
        for fd in (self._stop_r, self._stop_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._stop_r = self._stop_w = -1
        if self.path is not None:
            self.path.unlink(missing_ok=True)
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> NotifyListener:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _matches(msg: NotifyMessage, line: str) -> bool:
    if line.endswith("="):
        return any(candidate.startswith(line) for candidate in msg.lines)
    return line in msg.lines
