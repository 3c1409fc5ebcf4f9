"""Run a command under the seccomp rules bbd.service asks systemd for.

systemd 252 implements ``MemoryDenyWriteExecute=``, ``SystemCallFilter=``
(with ``SystemCallErrorNumber=``) and ``RestrictAddressFamilies=`` as seccomp
filters installed just before it execs the service. This launcher reads those
settings from a unit file, builds the same rules and execs the command under
them, so a test can run the real daemon as the unit would confine it, without
starting systemd. x86-64 only; the syscall groups come from
``systemd-analyze syscall-filter``, the numbers from ``asm/unistd_64.h``.

    python tests/systemd/sandbox.py systemd/bbd.service python -m bbd ...

The rules, as systemd 252 applies them:

- MemoryDenyWriteExecute: EPERM for ``mmap`` with PROT_WRITE and PROT_EXEC,
  ``mprotect``/``pkey_mprotect`` with PROT_EXEC, ``shmat`` with SHM_EXEC;
- RestrictAddressFamilies (an allow list): EAFNOSUPPORT for ``socket()`` of
  any other family (``socketpair`` is not filtered);
- SystemCallFilter (an allow list, groups expanded, minus later ``~`` lines,
  plus the calls systemd always permits): any other system call fails with
  SystemCallErrorNumber (the process is killed when none is set).
"""

from __future__ import annotations

import ctypes
import errno
import os
import platform
import re
import shutil
import socket
import struct
import subprocess
import sys
from pathlib import Path

PR_SET_NO_NEW_PRIVS = 38
PR_SET_SECCOMP = 22
SECCOMP_MODE_FILTER = 2
AUDIT_ARCH_X86_64 = 0xC000003E
PROT_WRITE, PROT_EXEC = 0x2, 0x4
SHM_EXEC = 0o100000
RET_ALLOW = 0x7FFF0000
RET_KILL_PROCESS = 0x80000000
RET_ERRNO = 0x00050000
LD_ABS, JEQ, AND, RET = 0x20, 0x15, 0x54, 0x06
OFF_NR, OFF_ARCH = 0, 4
UNISTD = Path("/usr/include/x86_64-linux-gnu/asm/unistd_64.h")
ALWAYS_ALLOWED = ("execve", "exit", "exit_group", "getrlimit", "rt_sigreturn", "sigreturn")


def _arg(n: int) -> int:
    return 16 + 8 * n  # struct seccomp_data.args[n], low word on little-endian


def syscall_numbers() -> dict[str, int]:
    text = UNISTD.read_text()
    return {m[1]: int(m[2]) for m in re.finditer(r"#define __NR_(\w+)\s+(\d+)", text)}


def expand(group: str, seen: set[str] | None = None) -> set[str]:
    """Names in a ``@group`` (recursively), as this systemd defines it."""
    seen = set() if seen is None else seen
    if group in seen:
        return set()
    seen.add(group)
    out = subprocess.run(["systemd-analyze", "syscall-filter", group], capture_output=True,
                         text=True, check=True).stdout
    names: set[str] = set()
    for line in out.splitlines()[1:]:
        item = line.strip()
        if not item or item.startswith("#"):
            continue
        names |= expand(item, seen) if item.startswith("@") else {item}
    return names


def unit_settings(unit: Path) -> dict[str, list[str]]:
    settings: dict[str, list[str]] = {}
    for raw in unit.read_text().splitlines():
        line = raw.strip()
        if "=" in line and not line.startswith(("#", ";", "[")):
            key, _, value = line.partition("=")
            settings.setdefault(key.strip(), []).append(value.strip())
    return settings


def build_filter(unit: Path) -> list[tuple[int, int, int, int]]:
    s = unit_settings(unit)
    prog: list[tuple[int, int, int, int]] = [
        (LD_ABS, 0, 0, OFF_ARCH),
        (JEQ, 1, 0, AUDIT_ARCH_X86_64),
        (RET, 0, 0, RET_KILL_PROCESS),
        (LD_ABS, 0, 0, OFF_NR),
    ]
    nr = syscall_numbers()

    def arg_check(syscall: str, arg: int, mask: int, value: int, ret: int,
                  negate: bool = False) -> None:
        # if nr == syscall: A = arg & mask; (A == value) xor negate -> ret; reload nr
        prog.extend([
            (JEQ, 0, 5, nr[syscall]),
            (LD_ABS, 0, 0, _arg(arg)),
            (AND, 0, 0, mask),
            (JEQ, 1, 0, value) if negate else (JEQ, 0, 1, value),
            (RET, 0, 0, ret),
            (LD_ABS, 0, 0, OFF_NR),
        ])

    eperm = RET_ERRNO | errno.EPERM
    if s.get("MemoryDenyWriteExecute", ["no"])[-1] == "yes":
        arg_check("mmap", 2, PROT_WRITE | PROT_EXEC, PROT_WRITE | PROT_EXEC, eperm)
        arg_check("mprotect", 2, PROT_EXEC, PROT_EXEC, eperm)
        arg_check("pkey_mprotect", 2, PROT_EXEC, PROT_EXEC, eperm)
        arg_check("shmat", 2, SHM_EXEC, SHM_EXEC, eperm)
    families = " ".join(s.get("RestrictAddressFamilies", [])).split()
    if families and not families[0].startswith("~"):
        allowed = [int(getattr(socket, f)) for f in families]
        assert len(allowed) == 1, "this emulation handles one allowed family"
        arg_check("socket", 0, 0xFFFFFFFF, allowed[0], RET_ERRNO | errno.EAFNOSUPPORT,
                  negate=True)
    allow: list[str] = []
    deny: list[str] = []
    for line in s.get("SystemCallFilter", []):
        # "~a b" removes a and b from the allow list the earlier lines built
        if line.startswith("~"):
            deny += line[1:].split()
        else:
            allow += line.split()
    if allow:
        names: set[str] = set()
        for f in allow:
            names |= expand(f) if f.startswith("@") else {f}
        for f in deny:
            names -= expand(f) if f.startswith("@") else {f}
        names |= set(ALWAYS_ALLOWED)
        for number in sorted(nr[n] for n in names if n in nr):
            prog.extend([(JEQ, 0, 1, number), (RET, 0, 0, RET_ALLOW)])
        err = s.get("SystemCallErrorNumber", [])
        prog.append((RET, 0, 0, RET_ERRNO | getattr(errno, err[-1]) if err
                     else RET_KILL_PROCESS))
    else:
        prog.append((RET, 0, 0, RET_ALLOW))
    return prog


def available() -> str | None:
    """None if this machine can run the emulation, else why not."""
    if platform.machine() != "x86_64":
        return "the seccomp emulation is written for x86-64"
    if not UNISTD.is_file():
        return f"{UNISTD} (syscall numbers) not installed"
    if shutil.which("systemd-analyze") is None:
        return "systemd-analyze (syscall groups) not installed"
    return None


def install(unit: Path) -> None:
    """Install the unit's filter on this process (and everything it execs)."""
    why = available()
    if why is not None:
        raise OSError(why)
    insns = build_filter(unit)
    raw = b"".join(struct.pack("HBBI", *i) for i in insns)
    buf = ctypes.create_string_buffer(raw, len(raw))

    class SockFprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]

    prog = SockFprog(len(insns), ctypes.addressof(buf))
    libc = ctypes.CDLL(None, use_errno=True)
    # NoNewPrivileges=yes, which seccomp without CAP_SYS_ADMIN requires anyway
    if libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "PR_SET_NO_NEW_PRIVS")
    if libc.prctl(PR_SET_SECCOMP, SECCOMP_MODE_FILTER, ctypes.byref(prog), 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "PR_SET_SECCOMP")


if __name__ == "__main__":
    install(Path(sys.argv[1]))
    os.execvp(sys.argv[2], sys.argv[2:])
