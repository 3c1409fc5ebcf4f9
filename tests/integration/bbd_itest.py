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
from bbd.testing.wire import RawConn, run_as  # noqa: F401 - the suites' tests import them here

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


