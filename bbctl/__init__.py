"""bbctl: the command line and client library of bbd.

`bbctl.client` has the asyncio `Client` and the blocking `SyncClient`. This
package imports nothing of the daemon beyond `bbd.rpc.framing` and
`bbd.rpc.schema`, and nothing at all until a name is used, so the CLI starts fast.

Example::

    from bbctl import SyncClient
    print(SyncClient().state().state)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bbctl.base import CommandFailed, ConnectError, ConnectionLost, RpcError
    from bbctl.client import Client, Subscription
    from bbctl.sync import SyncClient, SyncSubscription

__all__ = [
    "Client",
    "CommandFailed",
    "ConnectError",
    "ConnectionLost",
    "RpcError",
    "Subscription",
    "SyncClient",
    "SyncSubscription",
]

_WHERE = {
    "Client": "bbctl.client",
    "Subscription": "bbctl.client",
    "SyncClient": "bbctl.sync",
    "SyncSubscription": "bbctl.sync",
    "RpcError": "bbctl.base",
    "CommandFailed": "bbctl.base",
    "ConnectError": "bbctl.base",
    "ConnectionLost": "bbctl.base",
}


def __getattr__(name: str) -> Any:
    # lazy: `import bbctl` must not pay for asyncio when only the CLI runs
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'bbctl' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(mod), name)
