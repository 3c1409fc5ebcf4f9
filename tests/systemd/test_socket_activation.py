"""Socket activation with real inherited fds, and with systemd-socket-activate."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bbd.systemd import is_socket_unix, listen_fds, listen_fds_with_names

PYTHON = sys.executable

# The child reports what it received, then serves one connection on it.
CHILD = r"""
import json, os, socket, sys
from bbd.systemd import listen_fds_with_names, SocketActivationError
try:
    got = listen_fds_with_names()
except SocketActivationError as e:
    print(json.dumps({"error": e.kind_name, "data": e.data, "message": e.message}), flush=True)
    sys.exit(3)
left = sorted(k for k in os.environ if k.startswith("LISTEN_"))
report = [{"name": n, "fd": s.fileno(), "family": int(s.family), "type": int(s.type),
           "addr": s.getsockname(), "inheritable": s.get_inheritable()} for n, s in got]
print(json.dumps({"socks": report, "env_left": left, "pid": os.getpid()}), flush=True)
if got and len(sys.argv) > 1 and sys.argv[1] == "serve":
    conn, _ = got[0][1].accept()
    conn.sendall(b"hello from %d" % os.getpid())
    conn.close()
"""


# What systemd does between fork and exec: move the fd to 3, export LISTEN_PID
# with the pid that exec keeps.
LAUNCHER = r"""
import os, sys
fd, pid = int(sys.argv[1]), sys.argv[2]
if fd != 3:
    os.dup2(fd, 3)
    os.close(fd)
os.environ["LISTEN_PID"] = str(os.getpid()) if pid == "self" else pid
os.execv(sys.executable, [sys.executable, *sys.argv[3:]])
"""


def spawn_activated(sock_fd: int, env: dict[str, str], names: str | None = "bbd",
                    pid: str = "self", *args: str) -> subprocess.Popen[str]:
    """Start CHILD the way systemd would: the fd at 3, LISTEN_PID = the child's own pid."""
    env = dict(env, LISTEN_FDS="1")
    if names is not None:
        env["LISTEN_FDNAMES"] = names
    return subprocess.Popen(
        [PYTHON, "-c", LAUNCHER, str(sock_fd), pid, "-c", CHILD, *args],
        env=env, pass_fds=(sock_fd,), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )


@pytest.fixture
def unix_listener(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "bbd.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)
    s.listen()
    yield s, path
    s.close()


def test_child_receives_the_listening_socket_and_serves_on_it(
    unix_listener: tuple[socket.socket, str], child_env: dict[str, str]
) -> None:
    sock, path = unix_listener
    proc = spawn_activated(sock.fileno(), child_env, "bbd", "self", "serve")
    assert proc.stdout is not None and proc.stderr is not None
    line = proc.stdout.readline()
    assert line, proc.stderr.read()
    report = json.loads(line)
    assert report["socks"] == [{"name": "bbd", "fd": 3, "family": int(socket.AF_UNIX),
                                "type": int(socket.SOCK_STREAM), "addr": path,
                                "inheritable": False}]
    assert report["env_left"] == []
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.settimeout(10)
        c.connect(path)
        assert c.recv(100) == b"hello from %d" % report["pid"]
    assert proc.wait(10) == 0
    # The daemon never unlinks a socket it did not create.
    assert Path(path).exists()


def test_missing_fdnames_defaults_to_unknown(
    unix_listener: tuple[socket.socket, str], child_env: dict[str, str]
) -> None:
    proc = spawn_activated(unix_listener[0].fileno(), child_env, None)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert json.loads(out)["socks"][0]["name"] == "unknown"


def test_listen_pid_of_another_process_is_ignored_and_unset(
    unix_listener: tuple[socket.socket, str], child_env: dict[str, str]
) -> None:
    proc = spawn_activated(unix_listener[0].fileno(), child_env, "bbd", "1")
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert json.loads(out) | {"pid": 0} == {"socks": [], "env_left": [], "pid": 0}


@pytest.mark.parametrize("kind", ["dgram", "not_listening", "pipe", "inet"])
def test_wrong_kind_of_fd_is_refused(
    kind: str, tmp_path: Path, child_env: dict[str, str]
) -> None:
    keep: list[object] = []
    if kind == "dgram":
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        s.bind(str(tmp_path / "d.sock"))
        keep.append(s)
        fd, expected = s.fileno(), "SOCK_DGRAM"
    elif kind == "not_listening":
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        keep.append(s)
        fd, expected = s.fileno(), "not listening"
    elif kind == "inet":
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)  # never bound: no traffic
        keep.append(s)
        fd, expected = s.fileno(), "AF_INET"
    else:
        r, w = os.pipe()
        keep.extend([r, w])
        fd, expected = r, "not a socket"
    try:
        proc = spawn_activated(fd, child_env)
        out, err = proc.communicate(timeout=10)
    finally:
        for k in keep:
            k.close() if isinstance(k, socket.socket) else os.close(k)  # type: ignore[arg-type]
    assert proc.returncode == 3, err
    report = json.loads(out)
    assert report["error"] == "invalid_argument"
    assert report["data"]["fd"] == 3 and report["data"]["name"] == "bbd"
    assert expected in report["data"]["found"]


def test_in_process_env_parsing_and_unsetting() -> None:
    env = {"LISTEN_PID": str(os.getpid() + 1), "LISTEN_FDS": "1", "LISTEN_FDNAMES": "bbd",
           "OTHER": "x"}
    assert listen_fds(env) == []
    assert env == {"OTHER": "x"}
    env = {"LISTEN_PID": "nope", "LISTEN_FDS": "1"}
    assert listen_fds(env, unset=False) == [] and "LISTEN_PID" in env
    assert listen_fds({}) == []


def test_is_socket_unix_checks_without_closing(unix_listener: tuple[socket.socket, str],
                                               tmp_path: Path) -> None:
    sock, path = unix_listener
    fd = sock.fileno()
    assert is_socket_unix(fd)
    assert is_socket_unix(fd, path=path)
    assert not is_socket_unix(fd, path=path + ".other")
    assert not is_socket_unix(fd, type=socket.SOCK_DGRAM)
    assert not is_socket_unix(fd, listening=False)
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as d:
        assert not is_socket_unix(d.fileno())
        assert is_socket_unix(d.fileno(), type=None, listening=None)
    os.fstat(fd)  # still open: the check detached, it did not close
    assert not is_socket_unix(10_000)


SOCKET_ACTIVATE = shutil.which("systemd-socket-activate")


@pytest.mark.skipif(SOCKET_ACTIVATE is None, reason="systemd-socket-activate not installed")
def test_under_systemd_socket_activate(tmp_path: Path, child_env: dict[str, str]) -> None:
    assert SOCKET_ACTIVATE is not None
    path = tmp_path / "bbd.sock"
    proc = subprocess.Popen(
        [SOCKET_ACTIVATE, "-l", str(path), "--fdname=bbd", PYTHON, "-c", CHILD, "serve"],
        env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 10
        while True:  # bounded wait for the tool to bind (it prints nothing first)
            try:
                c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                c.settimeout(10)
                c.connect(str(path))
                break
            except (FileNotFoundError, ConnectionRefusedError):
                c.close()
                assert time.monotonic() < deadline, "systemd-socket-activate never listened"
                time.sleep(0.01)
        with c:
            greeting = c.recv(100)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    report = json.loads(out)
    assert report["socks"][0]["name"] == "bbd" and report["socks"][0]["addr"] == str(path)
    assert greeting == b"hello from %d" % report["pid"]  # LISTEN_PID matched the child


def test_listen_fds_with_names_is_what_listen_fds_wraps() -> None:
    assert listen_fds_with_names({"LISTEN_FDS": "0", "LISTEN_PID": str(os.getpid())}) == []
