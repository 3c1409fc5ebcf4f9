"""Who may do what: a peer's role from its credentials (PROTOCOL.md "Access").

Its own module so the e-stop guardian process can check roles without the
asyncio server.
"""

from __future__ import annotations

import contextlib
import grp
import os
import pwd
from dataclasses import dataclass, field

from bbd.rpc.schema import Role


@dataclass
class AccessPolicy:
    """Roles from peer credentials (PROTOCOL.md "Access", config ``[access]``).

    uid 0 and the daemon's own uid are always operators. `operators` and
    `observers` list user names and ``@group`` names. With `operators` empty,
    members of `default_group` are operators. With `observers` empty, every
    other peer is an observer; with `observers` set, a peer in neither list gets
    role `none` (only `hello` and `ping`).

    Example::

        policy = AccessPolicy(operators=["alice", "@robotics"])
        policy.role_for(uid=1000, gid=1000)     # Role.OPERATOR if alice or in robotics
    """

    operators: list[str] = field(default_factory=list)
    observers: list[str] = field(default_factory=list)
    default_group: str = "bbd"
    daemon_uid: int = field(default_factory=os.getuid)
    _cache: dict[tuple[int, int], Role] = field(default_factory=dict, repr=False)

    def role_for(self, uid: int, gid: int) -> Role:
        """The role of a peer. Name and group lookups are cached per (uid, gid):
        NSS may be slow and connections are frequent."""
        if uid in (0, self.daemon_uid):
            return Role.OPERATOR
        key = (uid, gid)
        cached = self._cache.get(key)
        if cached is None:
            cached = self._compute(uid, gid)
            self._cache[key] = cached
        return cached

    def _compute(self, uid: int, gid: int) -> Role:
        names = _principals(uid, gid)
        operators = self.operators or [f"@{self.default_group}"]
        if names & set(operators):
            return Role.OPERATOR
        if not self.observers or names & set(self.observers):
            return Role.OBSERVER
        return Role.NONE


def _principals(uid: int, gid: int) -> set[str]:
    """The user's name and ``@group`` for each group the user is in."""
    out: set[str] = set()
    try:
        user = pwd.getpwuid(uid).pw_name
    except KeyError:
        user = None
    gids = {gid}
    if user is not None:
        out.add(user)
        with contextlib.suppress(KeyError, OSError):
            gids.update(os.getgrouplist(user, gid))
    for g in gids:
        with contextlib.suppress(KeyError):
            out.add("@" + grp.getgrgid(g).gr_name)
    return out
