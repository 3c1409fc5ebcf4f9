"""Emulated servo chains on a pseudo-terminal, with scripted faults.

The real pyserial and dynamixel-sdk stacks open the pty's slave end (through a
stable symlink, like a udev name) and never know. A `ChainEmulator` is the
wire protocol of one servo family: it parses request packets from the bytes
the driver wrote and answers with status packets. `PtyLink` owns the pty and a
thread that moves bytes and advances the emulated servos' motion.

Example::

    chain = FeetechChain({1: "sts3215", 2: "sts3215"})      # a ChainEmulator
    with PtyLink(chain, link="/tmp/x/ttyEMU0") as link:
        bus = serial.Serial(link.path, 1_000_000, timeout=0.01)
        chain.faults.drop = 1          # the next reply is lost
        chain.faults.missing.add(2)    # id 2 stops answering
        link.unplug(); link.replug()   # the port goes away and comes back
"""

from __future__ import annotations

import abc
import contextlib
import os
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any


@dataclass
class Faults:
    """Faults to inject; the emulator thread reads them on every reply.

    Counters (`drop`, `corrupt`, `late`) apply to the next N replies.
    """

    drop: int = 0
    corrupt: int = 0
    late: int = 0
    late_s: float = 0.05
    delay_s: float = 0.0  # added to every reply
    missing: set[int] = field(default_factory=set)
    error_bits: dict[int, int] = field(default_factory=dict)
    hang: bool = False  # answer nothing at all


@dataclass(frozen=True)
class Reply:
    servo_id: int
    data: bytes


@dataclass(frozen=True)
class Frame:
    """A request as seen on the wire, for tests and benchmarks."""

    t: float  # monotonic
    packet: Any


class ChainEmulator(abc.ABC):
    """The wire protocol and register state of one chain of servos."""

    def __init__(self) -> None:
        self.faults = Faults()
        self.lock = threading.RLock()

    @abc.abstractmethod
    def parse(self, buf: bytearray) -> list[Any]:
        """Consume every complete request packet at the start of `buf`
        (discarding garbage before a header); leave a partial one in place."""

    @abc.abstractmethod
    def answer(self, packet: Any) -> list[Reply]:
        """Apply a request to the registers and return the status replies."""

    def advance(self, dt: float) -> None:
        """Move the emulated servos for `dt` seconds (toward their goals)."""

    def corrupt(self, data: bytes) -> bytes:
        """A reply with a wrong checksum (the last byte)."""
        return data[:-1] + bytes([data[-1] ^ 0xFF])


class PtyLink:
    """A pty whose slave is the emulated servo port. See the module doc."""

    def __init__(self, chain: ChainEmulator, link: str | os.PathLike[str] | None = None,
                 max_frames: int = 10_000) -> None:
        self.chain = chain
        self.link = Path(link) if link is not None else None
        self.frames: deque[Frame] = deque(maxlen=max_frames)
        self._master = -1
        self._slave = -1
        self._slave_path = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frame_event = threading.Condition()

    @property
    def path(self) -> str:
        """What a driver opens: the stable symlink if given, else the pty."""
        return str(self.link) if self.link is not None else self._slave_path

    @property
    def plugged(self) -> bool:
        return self._master >= 0

    def start(self) -> PtyLink:
        self._open_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="pty-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._close_pty()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def unplug(self) -> None:
        """The adapter goes away: the pty is closed (the driver's next read or
        write fails) and the stable name disappears."""
        self._close_pty()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def replug(self) -> None:
        """The adapter comes back under the same stable name (a new pty)."""
        if not self.plugged:
            self._open_pty()

    def wait_frame(self, predicate: Any, timeout: float = 1.0) -> Frame | None:
        """Block until a request matching `predicate(packet)` was received."""
        deadline = time.monotonic() + timeout
        seen = 0
        with self.frame_event:
            while True:
                frames = list(self.frames)
                for f in frames[seen:]:
                    if predicate(f.packet):
                        return f
                seen = len(frames)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.frame_event.wait(left)

    def __enter__(self) -> PtyLink:
        return self.start()

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        # keep the slave open so the master never sees a hangup between opens
        self._master, self._slave, self._slave_path = master, slave, os.ttyname(slave)
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(self._slave_path, tmp)
            os.replace(tmp, self.link)

    def _close_pty(self) -> None:
        master, slave = self._master, self._slave
        self._master = self._slave = -1
        for fd in (master, slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)

    def _run(self) -> None:
        buf = bytearray()
        last = time.monotonic()
        pending: list[tuple[float, bytes]] = []  # (due, bytes) for late replies
        while not self._stop.is_set():
            master = self._master
            now = time.monotonic()
            self.chain.advance(now - last)
            last = now
            if master < 0:
                buf.clear()
                pending.clear()
                time.sleep(0.001)
                continue
            timeout = 0.001 if pending else 0.005
            try:
                ready, _, _ = select.select([master], [], [], timeout)
                if ready:
                    buf += os.read(master, 4096)
            except (OSError, ValueError):
                continue  # unplugged between the check and the call
            for packet in self.chain.parse(buf):
                with self.frame_event:
                    self.frames.append(Frame(time.monotonic(), packet))
                    self.frame_event.notify_all()
                for due, data in self._replies(packet):
                    pending.append((due, data))
            now = time.monotonic()
            due_now = [p for p in pending if p[0] <= now]
            pending = [p for p in pending if p[0] > now]
            for _, data in sorted(due_now, key=lambda p: p[0]):
                with contextlib.suppress(OSError):
                    os.write(master, data)

    def _replies(self, packet: Any) -> list[tuple[float, bytes]]:
        f = self.chain.faults
        out: list[tuple[float, bytes]] = []
        with self.chain.lock:
            replies = self.chain.answer(packet)
        now = time.monotonic()
        for reply in replies:
            if f.hang or reply.servo_id in f.missing:
                continue
            if f.drop > 0:
                f.drop -= 1
                continue
            data = reply.data
            if f.corrupt > 0:
                f.corrupt -= 1
                data = self.chain.corrupt(data)
            due = now + f.delay_s
            if f.late > 0:
                f.late -= 1
                due += f.late_s
            out.append((due, data))
        return out
