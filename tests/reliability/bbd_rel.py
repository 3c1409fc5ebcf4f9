"""Helpers of the reliability suite: start the real `bbd` under test, talk to
it with the client library or with raw frames, and read its resources.

Readiness is a real sd_notify ``READY=1`` (never a sleep). Each daemon gets a
short directory under /tmp (AF_UNIX paths are limited to 107 bytes); the
handlers, drivers and robots of this folder are on its PYTHONPATH.

Example::

    d = start(robot=robot_file("rel.toml"))
    with d.client() as c:
        c.ping()
    d.rss_kb()          # VmRSS from /proc/<pid>/status
    d.close()
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bbctl.sync import SyncClient
from bbd.testing.notify import NotifyListener, NotifyMessage
from bbd.testing.wire import RawConn, run_as  # noqa: F401 - the suites' tests import them here

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
ROBOTS = HERE / "robots"
#: the entry that registers the fault-injecting drivers of bbd_rel_driver.py
DRIVER_ENTRY = (str(HERE / "bbd_rel_driver.py"),)

#: a small daemon config: bounded queues, short result retention
CONFIG = """
max_in_flight = 32
max_frame = 65536
subscriber_queue = 64
result_ttl = 30
"""


def robot_file(name: str) -> Path:
    return ROBOTS / name


def write_robot(directory: Path, template: str, **subst: str) -> Path:
    """Copy a robot template of ``robots/`` into `directory`, replacing
    ``{key}`` by each value (e.g. the port of an emulator made by the test)."""
    text = (ROBOTS / template).read_text()
    for key, value in subst.items():
        text = text.replace("{" + key + "}", value)
    out = directory / template.replace(".in", "")
    out.write_text(text)
    return out


@dataclass
class Bbd:
    """A running `bbd` child process."""

    proc: subprocess.Popen[bytes]
    dir: Path
    socket: str
    notify: NotifyListener
    log_path: Path
    ready: NotifyMessage | None = None
    owns_dir: bool = True
    clients: list[SyncClient] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def logs(self) -> str:
        return self.log_path.read_text(errors="replace")

    def client(self, name: str = "rel") -> SyncClient:
        c = SyncClient(self.socket, client_name=name)
        self.clients.append(c)
        return c

    def alive(self) -> bool:
        return self.proc.poll() is None

    def rss_kb(self) -> int:
        """Resident set size of the daemon (kB)."""
        return proc_status(self.pid)["VmRSS"]

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        """Send `sig` and wait for the exit code (fails with the log if it hangs)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"bbd did not stop on {sig}; log:\n{self.logs()}") from None

    def close(self) -> None:
        for c in self.clients:
            c.close()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.notify.close()
        if self.owns_dir:
            shutil.rmtree(self.dir, ignore_errors=True)


def proc_status(pid: int) -> dict[str, int]:
    """The kB fields of /proc/<pid>/status (VmRSS, VmHWM, Threads...)."""
    out: dict[str, int] = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        parts = value.split()
        if parts and parts[0].isdigit():
            out[key] = int(parts[0])
    return out


def new_dir() -> Path:
    return Path(tempfile.mkdtemp(prefix="bbd-rel-", dir="/tmp"))


def start(
    *,
    robot: Path,
    config: str | None = CONFIG,
    loop: str = "uvloop",
    args: tuple[str, ...] = (),
    entry: tuple[str, ...] = ("-m", "bbd"),
    env: dict[str, str] | None = None,
    directory: Path | None = None,
    wait: bool = True,
    timeout: float = 30.0,
) -> Bbd:
    """Start the daemon and wait for READY=1 (or fail with its log).
    `config` is daemon TOML text; ``{dir}`` in it is the daemon's directory."""
    owns = directory is None
    d = directory or new_dir()
    sock = str(d / "bbd.sock")
    cmd = [sys.executable, *entry, "--robot", str(robot), "--socket", sock, "--loop", loop,
           "--log-level", "debug", *args]
    if config is not None:
        cfg = d / "bbd.toml"
        cfg.write_text(textwrap.dedent(config).replace("{dir}", str(d)))
        cmd += ["--config", str(cfg)]
    nl = NotifyListener(abstract=True)
    full_env = {k: v for k, v in os.environ.items()
                if not k.startswith(("NOTIFY_", "WATCHDOG_", "LISTEN_", "BBD_"))}
    full_env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(ROOT)])
    full_env.update(nl.env())
    full_env.update(env or {})
    log_path = d / f"bbd-{time.monotonic_ns()}.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=full_env, cwd=d)
    b = Bbd(proc, d, sock, nl, log_path, owns_dir=owns)
    if wait:
        try:
            b.ready = nl.wait_for("READY=1", timeout, proc=proc)
        except TimeoutError as e:
            out = b.logs()
            b.close()
            raise AssertionError(f"bbd not ready: {e}; log:\n{out}") from None
    return b


def until(cond: Callable[[], Any], timeout: float = 10.0, what: str = "condition",
          every: float = 0.02) -> Any:
    """Poll `cond` (a state the daemon reaches through its own clock) until it
    is truthy; its value. Fails naming `what`."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what} (last: {value!r})")
        time.sleep(every)


def rpc_stats(c: SyncClient) -> dict[str, Any]:
    stats: dict[str, Any] = c.stats()
    return stats


def settle(c: SyncClient, key: str, want: int, timeout: float = 10.0) -> None:
    """Wait until ``stats.rpc[key] == want`` (connections, in_flight...)."""
    until(lambda: c.stats()["rpc"][key] == want, timeout, f"rpc.{key} == {want}")


def clean(c: SyncClient) -> None:
    """Leave the daemon with nothing running and the robot disarmed."""
    c.cancel(all=True)
    st = c.state()
    if st.safety == "error":
        c.force_disarm()
    elif st.safety != "disarmed":
        c.disarm("test cleanup")
    until(lambda: c.state().safety == "disarmed" and not c.state().executing, 10,
          "disarmed with nothing running")


def iter_lines(path: Path) -> Iterator[str]:
    yield from path.read_text(errors="replace").splitlines()
