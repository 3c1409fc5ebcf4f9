"""EstopServer on a real Unix socket with its real threads; the target (what
the daemon's hardware and runtime do) is a recording stand-in, so each test
decides how the torque-off and the loop's disarm behave."""

from __future__ import annotations

import os
import socket
import struct
import threading
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import msgspec
import pytest

from bbd.errors import BbdError, ErrorKind
from bbd.rpc.estop import ESTOP_MAX_FRAME, EstopServer
from bbd.rpc.framing import FrameDecoder, encode_frame
from bbd.rpc.schema import Role


class Target:
    robot = "testbot"

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.cut: dict[str, str] = {"arm": "sent"}
        self.answer: Future[str] | None = None  # None: disarmed at once
        self.fail: Exception | None = None

    def cut_torque(self) -> dict[str, str]:
        self.calls.append("cut")
        return dict(self.cut)

    def disarm(self, reason: str) -> Future[str]:
        self.calls.append(f"disarm:{reason}")
        if self.answer is not None:
            return self.answer
        fut: Future[str] = Future()
        if self.fail is not None:
            fut.set_exception(self.fail)
        else:
            fut.set_result("disarmed")
        return fut

    def safety_state(self) -> str:
        return "disarming"


class Roles:
    def __init__(self, role: Role = Role.OPERATOR) -> None:
        self.role = role

    def role_for(self, uid: int, gid: int) -> Role:
        return self.role


class Conn:
    def __init__(self, path: str) -> None:
        self.s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.s.settimeout(5)
        self.s.connect(path)
        self.dec = FrameDecoder(1 << 20)
        self.frames: list[bytes] = []

    def send_raw(self, body: bytes) -> None:
        self.s.sendall(encode_frame(body))

    def call(self, method: str, params: Any = None, rid: int = 1) -> dict[str, Any]:
        req: dict[str, Any] = {"id": rid, "method": method}
        if params is not None:
            req["params"] = params
        self.send_raw(msgspec.msgpack.encode(req))
        return self.recv()

    def recv(self) -> dict[str, Any]:
        while not self.frames:
            data = self.s.recv(65536)
            if not data:
                raise EOFError("closed")
            self.frames.extend(self.dec.feed(data))
        out: dict[str, Any] = msgspec.msgpack.decode(self.frames.pop(0))
        return out


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[tuple[EstopServer, Target, str]]:
    target = Target()
    server = EstopServer(target, Roles(), confirm_timeout=0.3, max_connections=3)
    path = str(tmp_path / "bbd-estop.sock")
    server.start_unix(path, group=None)
    yield server, target, path
    server.close()


def test_disarm_cuts_torque_first_then_asks_the_loop(rig: tuple[EstopServer, Target,
                                                                str]) -> None:
    server, target, path = rig
    r = Conn(path).call("safety.disarm", {"reason": "button"})
    assert target.calls == ["cut", "disarm:button"]
    res = r["result"]
    assert res["state"] == "disarmed" and res["confirmed"] is True
    assert res["torque_off"] == {"arm": "sent"} and res["cut_ms"] >= 0
    assert server.stats()["served"] == 1


def test_a_loop_that_does_not_answer_still_gets_the_torque_cut(
        rig: tuple[EstopServer, Target, str]) -> None:
    _, target, path = rig
    target.answer = Future()  # never resolved: a wedged event loop
    res = Conn(path).call("safety.disarm")["result"]
    assert target.calls[0] == "cut"
    assert res["confirmed"] is False and res["state"] == "disarming"
    assert "did not confirm" in res["message"] and res["torque_off"] == {"arm": "sent"}


def test_a_failed_disarm_is_reported_with_the_cut(rig: tuple[EstopServer, Target,
                                                             str]) -> None:
    _, target, path = rig
    target.fail = BbdError(ErrorKind.UNAVAILABLE, "the daemon is stopping")
    target.cut = {"arm": "failed: [Errno 5] EIO"}
    res = Conn(path).call("safety.disarm")["result"]
    assert res["confirmed"] is False and "the daemon is stopping" in res["message"]
    assert res["torque_off"] == {"arm": "failed: [Errno 5] EIO"}


def test_hello_ping_and_nothing_else(rig: tuple[EstopServer, Target, str]) -> None:
    _, target, path = rig
    c = Conn(path)
    hello = c.call("hello", {"client": "t"})["result"]
    assert hello == {"protocol": 1, "daemon": hello["daemon"], "robot": "testbot",
                     "role": "operator"}
    assert c.call("ping", rid=2) == {"id": 2, "result": {}}
    err = c.call("execute", {"command": "arm"}, rid=3)["error"]
    assert err["kind"] == "unknown_method" and "main socket" in err["message"]
    assert target.calls == []


def test_bad_input_gets_a_clear_error_and_the_connection_stays(
        rig: tuple[EstopServer, Target, str]) -> None:
    _, target, path = rig
    c = Conn(path)
    c.send_raw(b"\xc1")  # not MessagePack
    err = c.recv()
    assert err["id"] is None and err["error"]["kind"] == "bad_request"
    bad = c.call("safety.disarm", {"reason": 5}, rid=4)["error"]
    assert bad["kind"] == "invalid_params" and "reason" in bad["message"]
    assert c.call("ping", rid=5)["result"] == {}
    assert target.calls == []


def test_an_oversized_frame_is_refused_and_closed(rig: tuple[EstopServer, Target,
                                                             str]) -> None:
    _, _, path = rig
    c = Conn(path)
    c.s.sendall(struct.pack(">I", ESTOP_MAX_FRAME + 1))
    assert c.recv()["error"]["kind"] == "frame_too_large"
    with pytest.raises(EOFError):
        c.recv()


def test_observers_may_not_estop(tmp_path: Path) -> None:
    target = Target()
    server = EstopServer(target, Roles(Role.OBSERVER))
    path = str(tmp_path / "e.sock")
    server.start_unix(path, group=None)
    try:
        err = Conn(path).call("safety.disarm")["error"]
        assert err["kind"] == "forbidden" and target.calls == []
    finally:
        server.close()


def test_connections_beyond_the_limit_are_told_busy(rig: tuple[EstopServer, Target,
                                                               str]) -> None:
    _, _, path = rig
    held = [Conn(path) for _ in range(3)]
    for c in held:
        c.call("ping")  # each is being served by its own thread
    extra = Conn(path)
    assert extra.recv()["error"]["kind"] == "busy"
    held[0].s.close()
    # a slot frees up once the server sees the close
    for _ in range(50):
        c = Conn(path)
        try:
            if "result" in c.call("ping"):
                break
        except (EOFError, OSError):
            pass
        threading.Event().wait(0.02)
    else:
        raise AssertionError("no slot freed after a client left")


def test_close_removes_the_socket_and_ends_connections(tmp_path: Path) -> None:
    server = EstopServer(Target(), Roles())
    path = str(tmp_path / "e.sock")
    server.start_unix(path, group=None)
    c = Conn(path)
    c.call("ping")
    server.close()
    assert not os.path.exists(path)
    with pytest.raises((EOFError, OSError)):
        c.recv()
