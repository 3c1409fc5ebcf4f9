"""Security (issue 8, point 8): who may do what over the socket, the socket's
permissions, the limits on frames and arguments, and that nothing on the wire
can make the daemon import or run code.

The tests run as root, which is always an operator; the role tests use a real
non-root peer: a forked child that drops to uid `nobody` (gid `nogroup`),
with the socket's group set to `nogroup` so that it can connect at all.
"""

from __future__ import annotations

import grp
import os
import pwd
import socket
import stat
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
from bbd_rel import Bbd, RawConn, robot_file, run_as, settle, start

from bbd.rpc import schema
from bbd.rpc.framing import encode_frame
from bbd.rpc.schema import OBSERVER_METHODS, Method

NOBODY = pwd.getpwnam("nobody")
NOGROUP = grp.getgrnam("nogroup")

#: a valid params map for every built-in method (what an operator could send)
PARAMS: dict[str, dict[str, Any]] = {
    Method.HELLO: {"client": "x"},
    Method.PING: {},
    Method.INFO: {},
    Method.STATE: {},
    Method.COMMANDS: {},
    Method.EXECUTE: {"command": "arm", "wait": True},
    Method.AWAIT: {"id": "nope", "timeout": 0},
    Method.YIELD: {"id": "nope"},
    Method.CANCEL: {"all": True},
    Method.SUBSCRIBE: {"topic": []},
    Method.UNSUBSCRIBE: {"sub": 1},
    Method.JOINTS: {},
    Method.SAFETY_DISARM: {"reason": "observer"},
    Method.SAFETY_FORCE_DISARM: {},
    Method.PARAMS_LIST: {},
    Method.PARAMS_GET: {"name": "x"},
    Method.PARAMS_SET: {"name": "x", "value": 1},
    Method.STATS: {},
}
MUTATING = sorted(m.value for m in Method if m.value not in OBSERVER_METHODS)

ACCESS_CONFIG = """
socket_group = "nogroup"
max_frame = 65536
max_in_flight = 8
{access}
"""


def _daemon(access: str = "", **kw: Any) -> Bbd:
    d = start(robot=robot_file("rel.toml"), config=ACCESS_CONFIG.format(access=access), **kw)
    os.chmod(d.dir, 0o755)  # mkdtemp made it 0700: let a non-root peer reach the socket
    return d


@pytest.fixture(scope="module")
def d() -> Iterator[Bbd]:
    daemon = _daemon()
    yield daemon
    daemon.close()


def _as_nobody(fn: Callable[[], Any]) -> Any:
    return run_as(NOBODY.pw_uid, NOGROUP.gr_gid, fn)


def _calls(path: str, methods: list[str]) -> Any:
    """In the child: hello, then each method once; {method: error kind or "ok"}."""
    def fn() -> Any:
        raw = RawConn(path)
        hello = raw.call(0, "hello", {"client": "nobody"})
        out: dict[str, Any] = {"role": hello["result"]["role"], "uid": os.getuid()}
        for i, m in enumerate(methods, 1):
            reply = raw.call(i, m, PARAMS.get(m, {}))
            err = reply.get("error")
            out[m] = "ok" if err is None else [err["kind"], err["data"]]
        raw.close()
        return out
    return fn


def test_socket_is_0660_with_the_configured_group(d: Bbd) -> None:
    st = os.stat(d.socket)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o660
    assert st.st_gid == NOGROUP.gr_gid and st.st_uid == os.getuid()


def test_a_peer_outside_the_socket_group_cannot_connect(d: Bbd) -> None:
    daemon_user = pwd.getpwnam("daemon")  # neither owner nor in nogroup

    def fn() -> str:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(d.socket)
        except PermissionError:
            return "refused"
        finally:
            s.close()
        return "connected"

    assert run_as(daemon_user.pw_uid, daemon_user.pw_gid, fn) == "refused"


def test_observer_is_refused_every_mutating_method(d: Bbd) -> None:
    with d.client() as c:
        before = c.stats()["runtime"]["executions"]
        out = _as_nobody(_calls(d.socket, MUTATING))
        assert out["uid"] == NOBODY.pw_uid and out["role"] == "observer"
        for m in MUTATING:
            assert out[m] == ["forbidden", {"method": m, "role": "observer"}], (m, out[m])
        # and none of them happened
        st = c.state()
        assert st.safety == "disarmed" and st.executing == []
        assert c.stats()["runtime"]["executions"] == before


def test_observer_may_use_every_read_only_method(d: Bbd) -> None:
    readonly = sorted(OBSERVER_METHODS)
    out = _as_nobody(_calls(d.socket, readonly))
    for m in readonly:
        assert out[m] == "ok" or out[m][0] != "forbidden", (m, out[m])


def test_a_configured_non_root_operator_may_execute() -> None:
    d = _daemon('[access]\noperators = ["nobody"]')
    try:
        out = _as_nobody(_calls(d.socket, ["execute", "cancel"]))
        assert out["role"] == "operator"
        assert out["execute"] == "ok" and out["cancel"] == "ok"
        with d.client() as c:
            assert c.state().safety == "armed"  # the operator's `arm` ran
    finally:
        d.close()


def test_a_peer_in_neither_list_may_only_say_hello_and_ping() -> None:
    d = _daemon('[access]\noperators = ["daemon"]\nobservers = ["bin"]')
    try:
        out = _as_nobody(_calls(d.socket, ["ping", "state", "stats", "execute"]))
        assert out["role"] == "none"
        assert out["ping"] == "ok"
        for m in ("state", "stats", "execute"):
            assert out[m][0] == "forbidden", (m, out[m])
    finally:
        d.close()


# --------------------------------------------------------------------------- limits


def test_a_frame_over_the_limit_closes_only_that_connection(d: Bbd) -> None:
    with d.client() as c:
        raw = RawConn(d.socket)
        raw.send_bytes((65537).to_bytes(4, "big") + b"\x80" * 100)
        err = raw.recv()
        assert err["id"] is None and err["error"]["kind"] == "frame_too_large"
        assert err["error"]["data"] == {"size": 65537, "limit": 65536}
        with pytest.raises(EOFError):
            raw.recv()
        raw.close()
        c.ping()


def test_a_frame_at_the_limit_is_read_and_answered(d: Bbd) -> None:
    raw = RawConn(d.socket)
    pad = 65536
    for _ in range(3):  # the str header's size depends on the length
        body = schema.encode({"id": 1, "method": "ping", "params": {}, "pad": "x" * pad})
        pad += 65536 - len(body)
    assert len(body) == 65536
    raw.send_bytes(encode_frame(body))
    assert raw.response(1) == {"id": 1, "result": {}}
    raw.close()


@pytest.mark.parametrize("depth", [2_000, 60_000])
def test_deeply_nested_requests_are_bad_requests_and_the_connection_stays(
        d: Bbd, depth: int) -> None:
    """Nesting past the decoder's recursion limit is one bad frame (the
    daemon used to drop the connection without an answer)."""
    raw = RawConn(d.socket)
    raw.send_bytes(encode_frame(b"\x83\xa2id\x07\xa6method\xa4ping\xa6params"
                                + b"\x91" * depth + b"\xc0"))
    err = raw.recv()
    assert err["error"]["kind"] in ("bad_request", "invalid_params"), err
    assert raw.call(2, "ping") == {"id": 2, "result": {}}
    raw.close()


@pytest.mark.parametrize(("args", "argument", "reason"), [
    ({"x": "1"}, "x", "expected an integer"),
    ({"x": True}, "x", "expected an integer"),
    ({"x": 1.5}, "x", "expected an integer"),
    ({}, "x", "required"),
    ({"x": 1, "pos": [1]}, "pos", "expected a map"),
    ({"x": 1, "handler": "os:system"}, "handler", "unknown argument"),
    ({"x": 1, "__class__": {}}, "__class__", "unknown argument"),
])
def test_arguments_are_checked_against_the_robot_file(d: Bbd, args: dict[str, Any],
                                                      argument: str, reason: str) -> None:
    raw = RawConn(d.socket)
    reply = raw.call(1, "execute", {"command": "echo", "args": args, "wait": True})
    err = reply["error"]
    assert err["kind"] == "invalid_argument", reply
    assert err["data"]["argument"] == argument and reason in err["data"]["reason"], err
    raw.close()


def test_too_many_requests_in_flight_is_busy_for_that_connection_only(d: Bbd) -> None:
    with d.client() as c:
        eid = c.execute("hold")
        raw = RawConn(d.socket)
        for i in range(8):
            raw.request(i, "await", {"id": eid})
        reply = raw.call(100, "await", {"id": eid})
        assert reply["error"]["kind"] == "busy" and reply["error"]["data"] == {"limit": 8}
        c.ping()  # another connection is not affected
        c.cancel(eid)
        for i in range(8):
            assert raw.response(i)["result"]["error"]["kind"] == "cancelled"
        raw.close()
        settle(c, "in_flight", 0)


# --------------------------------------------------------------------------- code from the wire


def test_nothing_on_the_wire_imports_or_runs_code(tmp_path: Path) -> None:
    """Handlers come only from the robot file: a module path anywhere in a
    request is data (echoed back or refused), never imported."""
    canary = Path("/tmp") / f"bbd-rel-canary-{os.getpid()}"
    canary.unlink(missing_ok=True)
    d = start(robot=robot_file("rel.toml"), env={"BBD_REL_CANARY": str(canary)})
    target = "bbd_rel_canary:touch"
    try:
        raw = RawConn(d.socket)
        replies = [
            raw.call(1, "execute", {"command": target, "wait": True}),
            raw.call(2, "execute", {"command": "echo", "wait": True,
                                    "args": {"x": 1, "pos": {"handler": target,
                                                             "module": "bbd_rel_canary"}}}),
            raw.call(3, "execute", {"command": "echo", "args": {"x": 1, "handler": target}}),
            raw.call(4, target, {"handler": target}),
            raw.call(5, "subscribe", {"topic": ["command"], "types": [target, "Touch"]}),
            raw.call(6, "params.set", {"name": "handler", "value": target}),
            raw.call(7, "execute", {"command": "echo", "wait": True, "handler": target,
                                    "args": {"x": 2, "tags": [target]}}),
            raw.call(8, "hello", {"client": target}),
        ]
        # a msgpack extension value (the kind other libraries map to objects)
        ext = msgspec.msgpack.Ext(1, b"\x80\x04cos\nsystem\n.")
        raw.send_bytes(encode_frame(msgspec.msgpack.encode(
            {"id": 9, "method": "execute",
             "params": {"command": "echo", "wait": True, "args": {"x": 3, "pos": {"p": ext}}}})))
        replies.append(raw.response(9))
        raw.close()
        kinds = [r.get("error", {}).get("kind", "ok") for r in replies]
        assert kinds[0] == "unknown_command"
        assert replies[1]["result"]["value"]["pos"] == {"handler": target,
                                                        "module": "bbd_rel_canary"}
        assert kinds[2] == "invalid_argument"
        assert kinds[3] == "unknown_method"
        assert kinds[5] == "unknown_param"
        assert replies[6]["result"]["value"]["tags"] == [target]
        assert kinds[7] == "ok"
        assert kinds[8] in ("ok", "invalid_argument", "invalid_params", "bad_request")
        assert d.alive()
        assert not canary.exists(), f"the daemon imported or ran wire code: {canary.read_text()}"
    finally:
        d.close()
        canary.unlink(missing_ok=True)
