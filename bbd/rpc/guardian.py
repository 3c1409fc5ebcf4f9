"""The e-stop guardian: a small child process that owns the e-stop socket.

Why a process: threads in the daemon (bbd/rpc/estop.py) do not wait for the
event loop, but they share its GIL. Under a saturating RPC load the GIL
holder is itself preempted often, so an e-stop thread still waited several
ms (p99 5.7-8 ms measured, even under SCHED_FIFO). The guardian has a GIL of
its own, runs under SCHED_FIFO when allowed (`LimitRTPRIO=` in bbd.service),
and holds its own emergency path to every serial bus (a second fd on the
port, the same broadcast torque-off the driver sends). On `safety.disarm` it
sends that torque-off first, then forwards the request to the daemon's
in-process e-stop server (an abstract socket) for the rest (cut the buses it
cannot reach, hold goals, cancel commands, disarm, confirm) and answers with
both.

Buses whose emergency path only works inside the daemon (the simulation's
torque flag, an emulated PCA9685) are cut by the daemon's e-stop thread.

If the guardian cannot start or dies, the daemon serves the e-stop socket in
process (bbd/rpc/estop.py) and says so in the log and in ``stats.estop``.

The child: ``python -m bbd.rpc.guardian FD`` with the pickled `GuardianSpec`
on stdin; it exits when stdin reaches EOF (the daemon stopped or died).

Example::

    g = Guardian(listening_socket, GuardianSpec(robot="so101", internal=addr,
                 access=policy, buses=guarded_buses(hardware)))
    g.start()             # serves the e-stop socket from now on
    g.stop()
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import msgspec

from bbd.config import BusConfig
from bbd.rpc import schema
from bbd.rpc.estop import CONFIRM_TIMEOUT, EstopServer
from bbd.rpc.framing import FrameDecoder, encode_frame

log = logging.getLogger("bbd.rpc.guardian")

#: SCHED_FIFO priority of the guardian (refused quietly without LimitRTPRIO/CAP_SYS_NICE)
GUARDIAN_PRIORITY = 30


@dataclass
class GuardedBus:
    """A bus the guardian reaches on its own: how to build the driver's
    never-started instance whose `emergency_stop` it calls."""

    name: str
    config: BusConfig
    actuators: list[Any]


@dataclass
class GuardianSpec:
    robot: str
    #: abstract socket address of the daemon's in-process e-stop server
    internal: str
    access: Any
    buses: list[GuardedBus] = field(default_factory=list)
    confirm_timeout: float = CONFIRM_TIMEOUT
    log_level: str = "info"


def guarded_buses(buses: Sequence[tuple[str, Any]]) -> list[GuardedBus]:
    """The buses (name, Bus) whose driver's emergency path works from another
    process (`Bus.emergency_any_process`)."""
    from drivers import bus_class

    out: list[GuardedBus] = []
    for name, bus in buses:
        try:
            cls = bus_class(bus.config.driver)
        except (KeyError, AttributeError):
            continue
        if getattr(cls, "emergency_any_process", False):
            out.append(GuardedBus(name, bus.config, list(bus.actuators)))
    return out


class Guardian:
    """The parent's handle on the guardian process. See the module doc."""

    def __init__(self, sock: socket.socket, spec: GuardianSpec,
                 on_exit: Callable[[int], None] | None = None) -> None:
        self.sock = sock
        self.spec = spec
        self.on_exit = on_exit
        self.proc: subprocess.Popen[bytes] | None = None
        self._stopping = False

    def start(self, ready_timeout: float = 10.0) -> None:
        """Spawn the child and wait until it serves (raises RuntimeError if not)."""
        fd = self.sock.fileno()
        r, w = os.pipe()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bbd.rpc.guardian", str(fd), str(w)],
            stdin=subprocess.PIPE, pass_fds=(fd, w), close_fds=True)
        os.close(w)
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(pickle.dumps(self.spec))
            self.proc.stdin.flush()
        except OSError as e:
            os.close(r)
            raise RuntimeError(f"e-stop guardian did not start: {e}") from e
        # the child writes one byte once it serves, or closes the pipe failing
        with os.fdopen(r, "rb") as ready:
            import select

            got = select.select([ready], [], [], ready_timeout)[0] and ready.read(1)
        if not got:
            self.stop()
            raise RuntimeError("e-stop guardian did not start (see its log lines above)")
        threading.Thread(target=self._watch, name="estop-guardian-watch", daemon=True).start()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else None

    def stop(self, timeout: float = 2.0) -> None:
        """Close its stdin (it exits), kill it if it does not. Blocking."""
        self._stopping = True
        proc = self.proc
        if proc is None:
            return
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(1.0)

    def _watch(self) -> None:
        proc = self.proc
        assert proc is not None
        code = proc.wait()
        if not self._stopping and self.on_exit is not None:
            self.on_exit(code)


# --------------------------------------------------------------------------- the child


class _Target:
    """The guardian's EstopTarget: its own emergency paths, then the daemon."""

    def __init__(self, spec: GuardianSpec, buses: list[tuple[str, Any]]) -> None:
        self.spec = spec
        self.buses = buses
        self.robot = spec.robot
        self._enc = msgspec.msgpack.Encoder()

    def cut_torque(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for name, bus in self.buses:
            try:
                bus.emergency_stop()
            except Exception as e:
                out[name] = f"failed: {e}"
            else:
                out[name] = "sent"
        return out

    def disarm(self, reason: str) -> Future[Any]:
        fut: Future[Any] = Future()
        try:
            fut.set_result(self._forward(reason))
        except Exception as e:
            fut.set_exception(e)
        return fut

    def _forward(self, reason: str) -> schema.SafetyResult:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(self.spec.confirm_timeout + 1.0)
        try:
            s.connect(self.spec.internal)
            req = {"id": 1, "method": "safety.disarm", "params": {"reason": reason}}
            s.sendall(encode_frame(self._enc.encode(req)))
            dec = FrameDecoder(1 << 20)
            while True:
                data = s.recv(65536)
                if not data:
                    raise ConnectionError("the daemon closed the e-stop link")
                frames = dec.feed(data)
                if frames:
                    break
        finally:
            s.close()
        msg = schema.INCOMING_DECODER.decode(frames[0])
        if msg.error is not None:
            raise RuntimeError(f"{msg.error.kind}: {msg.error.message}")
        assert not isinstance(msg.result, msgspec.UnsetType)
        return msgspec.msgpack.decode(msg.result, type=schema.SafetyResult)

    def safety_state(self) -> str:
        return "unknown"


def child_main(argv: list[str]) -> int:
    fd, ready_fd = int(argv[0]), int(argv[1])
    # the daemon stops us (closing stdin) once its buses are off: a terminal's
    # Ctrl-C or a signal to the whole process group must not end the e-stop first
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    spec: GuardianSpec = pickle.load(sys.stdin.buffer)
    from bbd.daemon import setup_logging

    setup_logging(spec.log_level)
    sys.setswitchinterval(0.0005)
    from drivers import bus_class
    from drivers.base import apply_realtime

    policy = apply_realtime("estop-guardian", GUARDIAN_PRIORITY)
    buses: list[tuple[str, Any]] = []
    for b in spec.buses:
        bus = bus_class(b.config.driver)(b.name, b.config, b.actuators)
        with contextlib.suppress(Exception):  # not there now: a fresh open at e-stop time
            bus.prepare_emergency()
        buses.append((b.name, bus))
    server = EstopServer(_Target(spec, buses), spec.access, spec.confirm_timeout + 1.5)
    server.start_socket(socket.socket(fileno=fd))
    os.write(ready_fd, b"1")
    os.close(ready_fd)
    log.info("pid %d serving the e-stop socket (%s; own path to %s)", os.getpid(), policy,
             ", ".join(n for n, _ in buses) or "no bus")
    # until the daemon goes away (it closes our stdin, or it died)
    while sys.stdin.buffer.read(4096):
        pass
    # no server.close(): shutting the listening socket down would shut the
    # daemon's copy too (one socket, two fds); exiting closes ours
    for _, bus in buses:
        with contextlib.suppress(Exception):
            bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
