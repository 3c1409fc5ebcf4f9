"""What the async and the blocking client share: errors, the socket path,
typed result decoding. Imports no event loop, so `bbctl` starts fast.

Example::

    try:
        client.run("move_to", {"positions": {"shoulder_pan": 0.3}})
    except RpcError as e:
        print(e.kind, e.message, e.data)    # not_allowed ... {'current_state': ...}
"""

from __future__ import annotations

import os
from typing import Any, TypeVar

import msgspec

from bbd.rpc import schema
from bbd.rpc.schema import (
    ErrorBody,
    Event,
    Incoming,
    Outcome,
)

T = TypeVar("T")


class ClientError(Exception):
    """Base of every error the client raises."""


class RpcError(ClientError):
    """The daemon refused a request: `kind` is the protocol's error kind
    (``not_allowed``, ``timeout``...), `data` its facts.

    Example::

        except RpcError as e:
            if e.kind == "timeout":
                still_running = e.data["id"]
    """

    def __init__(self, kind: str, message: str = "", data: dict[str, Any] | None = None) -> None:
        self.kind = kind
        self.message = message or kind
        self.data: dict[str, Any] = data or {}
        super().__init__(self.message)

    @classmethod
    def from_body(cls, body: ErrorBody) -> RpcError:
        return cls(body.kind, body.message, dict(body.data))

    def __repr__(self) -> str:
        return f"RpcError({self.kind!r}, {self.message!r}, {self.data!r})"


class CommandFailed(ClientError):
    """A command finished with ``ok: false`` (raised by `run`); `outcome` has
    the error's kind, message and data."""

    def __init__(self, outcome: Outcome) -> None:
        self.outcome = outcome
        err = outcome.error or ErrorBody(kind="failed")
        self.kind = err.kind
        self.message = err.message or err.kind
        self.data: dict[str, Any] = dict(err.data)
        super().__init__(f"{outcome.command} ({outcome.id}) failed: {err.kind}: {self.message}")


class ConnectError(ClientError):
    """Nothing answers on the socket (daemon not running, wrong path, no access)."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"cannot connect to bbd at {path}: {reason}")


class ConnectionLost(ClientError):
    """The daemon closed the connection while a request or subscription was open."""


def socket_path(path: str | None = None) -> str:
    """`path`, else ``$BBD_SOCKET``, else ``/run/bbd/bbd.sock`` (or, when that
    does not exist, the per-user socket of a daemon started without root)."""
    chosen = path or os.environ.get(schema.SOCKET_ENV)
    if chosen:
        return chosen
    if not os.path.exists(schema.DEFAULT_SOCKET):
        mine = schema.user_socket()
        if os.path.exists(mine):
            return mine
    return schema.DEFAULT_SOCKET


def connect_error(path: str, e: OSError) -> ConnectError:
    if isinstance(e, FileNotFoundError):
        return ConnectError(path, "no such socket (is bbd running? set BBD_SOCKET or --socket)")
    if isinstance(e, ConnectionRefusedError):
        return ConnectError(path, "connection refused (bbd is not running)")
    if isinstance(e, PermissionError):
        return ConnectError(path, "permission denied (join the socket's group, e.g. bbd)")
    return ConnectError(path, e.strerror or str(e))


_decoders: dict[Any, msgspec.msgpack.Decoder[Any]] = {}


def decode_as(raw: msgspec.Raw | msgspec.UnsetType, typ: type[T]) -> T:
    """Decode a raw result into `typ` with a cached, reused decoder."""
    result: T = decode_value(raw, typ)
    return result


def decode_value(raw: msgspec.Raw | msgspec.UnsetType, typ: Any) -> Any:
    """`decode_as` for any type expression (``Outcome | None``, ``Any``)."""
    dec = _decoders.get(typ)
    if dec is None:
        dec = _decoders[typ] = msgspec.msgpack.Decoder(typ)
    if isinstance(raw, msgspec.UnsetType):
        raw = msgspec.Raw(b"\xc0")  # a response without `result` reads as null
    return dec.decode(raw)


def to_event(msg: Incoming) -> Event:
    """An `Incoming` event frame as an `Event` with its payload as a dict."""
    payload = schema.ANY_DECODER.decode(msg.payload) if isinstance(msg.payload, msgspec.Raw) else {}
    return Event(
        sub=msg.sub or 0,
        topic=msg.topic,
        type=msg.type,
        ts=msg.ts,
        payload=payload,
        dropped=msg.dropped,
    )


def execute_params(
    command: str, args: dict[str, Any] | None, wait: bool, timeout: float | None
) -> dict[str, Any]:
    p: dict[str, Any] = {"command": command, "args": args or {}}
    if wait:
        p["wait"] = True
    if timeout is not None:
        p["timeout"] = timeout
    return p


def cancel_params(
    exec_id: str | None, category: str | None, all: bool
) -> dict[str, Any]:
    if sum((exec_id is not None, category is not None, all)) != 1:
        raise ValueError("cancel takes exactly one of: exec_id, category, all=True")
    if exec_id is not None:
        return {"id": exec_id}
    if category is not None:
        return {"category": category}
    return {"all": True}


def subscribe_params(
    topic: list[str] | tuple[str, ...], types: list[str] | None, max_rate: float | None
) -> dict[str, Any]:
    p: dict[str, Any] = {"topic": list(topic)}
    if types:
        p["types"] = list(types)
    if max_rate is not None:
        p["max_rate"] = max_rate
    return p
