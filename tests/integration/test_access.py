"""Roles from SO_PEERCRED: a real non-root peer (a forked child that drops to
`nobody`) against the real daemon. The tests run as root."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import pytest
from bbd_itest import Daemon, run_as

from bbctl.base import RpcError
from bbctl.sync import SyncClient

NOBODY = 65534

if os.getuid() != 0:
    pytest.skip("role tests drop privileges: they need root", allow_module_level=True)


def _start(factory: Any, access: str = "") -> Daemon:
    # the socket group is nobody's own group, so nobody can open the socket
    # (mode 0660) without being in the operators' group `bbd`
    d: Daemon = factory(config='socket_group = "nogroup"\n' + access)
    os.chmod(d.dir, 0o755)
    return d


def _probe(path: str) -> dict[str, Any]:
    """What a peer may do, by method: "ok" or the error kind."""
    out: dict[str, Any] = {}
    c = SyncClient(path)
    out["role"] = c.connect().role
    calls: dict[str, Callable[[], object]] = {
        "ping": lambda: c.ping(),
        "state": lambda: c.state(),
        "commands": lambda: c.commands(),
        "stats": lambda: c.stats(),
        "subscribe": lambda: c.subscribe(["state_machine"]),
        "execute": lambda: c.execute("echo", {"x": 1}),
        "cancel": lambda: c.cancel(all=True),
        "safety.disarm": lambda: c.disarm("nobody"),
        "params.set": lambda: c.params_set("p", 1),
    }
    for name, fn in calls.items():
        try:
            fn()
            out[name] = "ok"
        except RpcError as e:
            out[name] = e.kind
    c.close()
    return out


def test_other_users_are_observers_by_default(daemon_factory: Any) -> None:
    d = _start(daemon_factory)
    got = run_as(NOBODY, NOBODY, lambda: _probe(d.socket))
    assert got == {
        "role": "observer", "ping": "ok", "state": "ok", "commands": "ok", "stats": "ok",
        "subscribe": "ok", "execute": "forbidden", "cancel": "forbidden",
        "safety.disarm": "forbidden", "params.set": "forbidden",
    }
    # root is still an operator, and the refusals left the daemon alone
    with d.client() as c:
        assert c.hello().role == "operator"
        assert c.run("echo", {"x": 2})["x"] == 2.0


def test_configured_operators(daemon_factory: Any) -> None:
    d = _start(daemon_factory, '[access]\noperators = ["nobody"]\n')
    got = run_as(NOBODY, NOBODY, lambda: _probe(d.socket))
    assert got["role"] == "operator"
    assert got["execute"] == "ok" and got["safety.disarm"] == "ok"


def test_configured_group_operators(daemon_factory: Any) -> None:
    d = _start(daemon_factory, '[access]\noperators = ["@nogroup"]\n')
    assert run_as(NOBODY, NOBODY, lambda: _probe(d.socket))["role"] == "operator"


def test_peers_in_neither_list_get_only_hello_and_ping(daemon_factory: Any) -> None:
    d = _start(daemon_factory, '[access]\nobservers = ["root"]\n')
    got = run_as(NOBODY, NOBODY, lambda: _probe(d.socket))
    assert got["role"] == "none"
    assert got["ping"] == "ok"
    assert got["state"] == "forbidden" and got["subscribe"] == "forbidden"


def test_forbidden_names_the_method_and_role(daemon_factory: Any) -> None:
    d = _start(daemon_factory)

    def attempt() -> dict[str, Any]:
        with SyncClient(d.socket) as c:
            try:
                c.execute("arm")
            except RpcError as e:
                return e.data
        return {}

    assert run_as(NOBODY, NOBODY, attempt) == {"method": "execute", "role": "observer"}
