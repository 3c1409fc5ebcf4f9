"""Helpers of the integration tests: start the real `bbd` process on a short
socket path and talk to it.

Readiness comes from a real sd_notify listener (``READY=1``), never a sleep.
Each daemon gets its own directory under /tmp (AF_UNIX paths are limited to
107 bytes), the test robot of ``robots/`` and the handlers of
``bbd_itest_handlers.py`` on PYTHONPATH.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bbd.testing.notify import NotifyListener, NotifyMessage

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
ROBOT = HERE / "robots" / "itest.toml"


def _has_uvloop() -> bool:
    try:
        import uvloop  # noqa: F401
    except ImportError:
        return False
    return True


LOOPS = ["asyncio", *(["uvloop"] if _has_uvloop() else [])]


@dataclass
class Daemon:
    """A running `bbd` child process."""

    proc: subprocess.Popen[bytes]
    dir: Path
    socket: str
    notify: NotifyListener
    log_path: Path
    ready: NotifyMessage | None = None
    env: dict[str, str] = field(default_factory=dict)

    def logs(self) -> str:
        return self.log_path.read_text(errors="replace")

    def client(self, **kw: Any) -> Any:
        from bbctl.sync import SyncClient

        return SyncClient(self.socket, **kw)

    def send_signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"bbd did not stop on {sig}; log:\n{self.logs()}") from None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.notify.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def daemon_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(HERE), str(ROOT), *filter(None, [env.get("PYTHONPATH")])]
    )
    for key in ("BBD_CONFIG", "BBD_SOCKET", "NOTIFY_SOCKET", "LISTEN_FDS", "LISTEN_PID"):
        env.pop(key, None)
    env.update(extra or {})
    return env


def start_daemon(
    *,
    robot: Path | str = ROBOT,
    config: str | None = None,
    loop: str = "asyncio",
    args: tuple[str, ...] = (),
    wait: bool = True,
    timeout: float = 20.0,
    directory: Path | None = None,
    socket_name: str = "bbd.sock",
    watchdog_usec: int | None = None,
    wrapper: list[str] | None = None,
    pass_fds: tuple[int, ...] = (),
) -> Daemon:
    """Start `python -m bbd` and wait for READY=1 (or its exit).

    `config` is daemon-config TOML text; ``{dir}`` in it is the daemon's directory.
    """
    d = directory or Path(tempfile.mkdtemp(prefix="bbd-", dir="/tmp"))
    sock = str(d / socket_name)
    cmd = [*(wrapper or []), sys.executable, "-m", "bbd", "--robot", str(robot),
           "--socket", sock, "--loop", loop, "--log-level", "debug", *args]
    if config is not None:
        cfg = d / "bbd.toml"
        cfg.write_text(textwrap.dedent(config).replace("{dir}", str(d)))
        cmd += ["--config", str(cfg)]
    nl = NotifyListener(abstract=True)
    log_path = d / "bbd.log"
    env = daemon_env(nl.env(watchdog_usec=watchdog_usec))
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=d,
                                pass_fds=pass_fds)
    daemon = Daemon(proc, d, sock, nl, log_path, env=env)
    if wait:
        daemon.ready = wait_ready(daemon, timeout)
    return daemon


def wait_ready(daemon: Daemon, timeout: float = 20.0, after: NotifyMessage | None = None
               ) -> NotifyMessage:
    """READY=1 from the daemon; fails with its log if it exits first."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        try:
            return daemon.notify.wait_for("READY=1", timeout=0.2, after=after)
        except TimeoutError:
            if daemon.proc.poll() is not None:
                raise AssertionError(
                    f"bbd exited with {daemon.proc.returncode} before READY; log:\n"
                    f"{daemon.logs()}"
                ) from None
            if time.monotonic() > deadline:
                raise AssertionError(f"bbd not ready in {timeout} s; log:\n{daemon.logs()}"
                                     ) from None


SHARED_CONFIG = """
max_in_flight = 8
max_frame = 65536
subscriber_queue = 16
result_ttl = 60
"""


class RawConn:
    """A bare socket speaking frames, for what the client library never sends."""

    def __init__(self, path: str) -> None:
        import socket as _socket

        from bbd.rpc.framing import FrameDecoder

        self.sock = _socket.socket(_socket.AF_UNIX, _socket.SOCK_STREAM)
        self.sock.settimeout(10.0)
        self.sock.connect(path)
        self.dec = FrameDecoder(1 << 26)
        self.frames: list[bytes] = []

    def send_bytes(self, data: bytes) -> None:
        self.sock.sendall(data)

    def send(self, obj: Any) -> None:
        from bbd.rpc import schema
        from bbd.rpc.framing import encode_frame

        self.send_bytes(encode_frame(schema.encode(obj)))

    def request(self, rid: int, method: str, params: dict[str, Any] | None = None) -> None:
        self.send({"id": rid, "method": method, "params": params or {}})

    def recv(self, timeout: float = 10.0) -> Any:
        """The next frame, decoded; raises EOFError when the daemon closed."""
        from bbd.rpc import schema

        self.sock.settimeout(timeout)
        while not self.frames:
            data = self.sock.recv(1 << 16)
            if not data:
                raise EOFError("closed by the daemon")
            self.frames.extend(self.dec.feed(data))
        return schema.ANY_DECODER.decode(self.frames.pop(0))

    def response(self, rid: int, timeout: float = 10.0) -> Any:
        """The response to `rid`, skipping events."""
        while True:
            msg = self.recv(timeout)
            if msg.get("id") == rid and "event" not in msg:
                return msg

    def call(self, rid: int, method: str, params: dict[str, Any] | None = None) -> Any:
        self.request(rid, method, params)
        return self.response(rid)

    def close(self) -> None:
        self.sock.close()


def run_as(uid: int, gid: int, fn: Any) -> Any:
    """Run `fn()` in a forked child that dropped to `uid`/`gid`; its JSON-able
    result, or raises with the child's exception text. (A forked child, not a
    new interpreter: /root, where Python lives here, is not readable by nobody.)"""
    import json

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(gid)
            os.setuid(uid)
            data = json.dumps({"ok": fn()})
        except BaseException as e:
            data = json.dumps({"exc": f"{type(e).__name__}: {e}"})
        os.write(w, data.encode())
        os._exit(0)
    os.close(w)
    chunks = []
    while True:
        chunk = os.read(r, 65536)
        if not chunk:
            break
        chunks.append(chunk)
    os.close(r)
    os.waitpid(pid, 0)
    out = json.loads(b"".join(chunks) or b'{"exc": "child died"}')
    if "exc" in out:
        raise AssertionError(f"child as uid {uid}: {out['exc']}")
    return out["ok"]
