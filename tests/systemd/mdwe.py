"""Run a command under the seccomp filter MemoryDenyWriteExecute=yes installs.

systemd 252 implements MemoryDenyWriteExecute= as a seccomp filter that fails
with EPERM: mmap() with both PROT_WRITE and PROT_EXEC, mprotect() and
pkey_mprotect() with PROT_EXEC, shmat() with SHM_EXEC. This launcher installs
the same rules (x86-64 only) and execs the command, so a test can show that
the interpreter and every extension bbd loads survive them, without starting
systemd. The filter survives exec (no_new_privs is set first, as systemd does
with NoNewPrivileges=yes).

    python tests/systemd/mdwe.py python -m bbd --check-config ...
"""

from __future__ import annotations

import ctypes
import os
import platform
import struct
import sys

PR_SET_NO_NEW_PRIVS = 38
PR_SET_SECCOMP = 22
SECCOMP_MODE_FILTER = 2
AUDIT_ARCH_X86_64 = 0xC000003E
NR_MMAP, NR_MPROTECT, NR_SHMAT, NR_PKEY_MPROTECT = 9, 10, 30, 329
PROT_WRITE, PROT_EXEC = 0x2, 0x4
SHM_EXEC = 0o100000
RET_ALLOW = 0x7FFF0000
RET_EPERM = 0x00050000 | 1
LD_ABS, JEQ, AND, RET = 0x20, 0x15, 0x54, 0x06
OFF_NR, OFF_ARCH, OFF_ARG2 = 0, 4, 16 + 2 * 8  # struct seccomp_data, little-endian low word


def _filter() -> list[tuple[int, int, int, int]]:
    # Labels are resolved by hand: jt/jf count instructions to skip.
    return [
        (LD_ABS, 0, 0, OFF_ARCH),
        (JEQ, 1, 0, AUDIT_ARCH_X86_64),
        (RET, 0, 0, RET_ALLOW),
        (LD_ABS, 0, 0, OFF_NR),
        (JEQ, 4, 0, NR_MMAP),             # -> mmap check (index 9)
        (JEQ, 8, 0, NR_MPROTECT),         # -> mprotect check (index 14)
        (JEQ, 7, 0, NR_PKEY_MPROTECT),    # -> mprotect check
        (JEQ, 11, 0, NR_SHMAT),           # -> shmat check (index 19)
        (RET, 0, 0, RET_ALLOW),
        # 9: mmap: deny W|X together
        (LD_ABS, 0, 0, OFF_ARG2),
        (AND, 0, 0, PROT_WRITE | PROT_EXEC),
        (JEQ, 1, 0, PROT_WRITE | PROT_EXEC),
        (RET, 0, 0, RET_ALLOW),
        (RET, 0, 0, RET_EPERM),
        # 14: mprotect/pkey_mprotect: deny any PROT_EXEC
        (LD_ABS, 0, 0, OFF_ARG2),
        (AND, 0, 0, PROT_EXEC),
        (JEQ, 1, 0, PROT_EXEC),
        (RET, 0, 0, RET_ALLOW),
        (RET, 0, 0, RET_EPERM),
        # 19: shmat: deny SHM_EXEC
        (LD_ABS, 0, 0, OFF_ARG2),
        (AND, 0, 0, SHM_EXEC),
        (JEQ, 1, 0, SHM_EXEC),
        (RET, 0, 0, RET_ALLOW),
        (RET, 0, 0, RET_EPERM),
    ]


def install() -> None:
    """Install the filter on this process (and everything it execs)."""
    if platform.machine() != "x86_64":
        raise OSError("the MemoryDenyWriteExecute emulation is written for x86-64")
    insns = _filter()
    raw = b"".join(struct.pack("HBBI", *i) for i in insns)
    buf = ctypes.create_string_buffer(raw, len(raw))

    class SockFprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]

    prog = SockFprog(len(insns), ctypes.addressof(buf))
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "PR_SET_NO_NEW_PRIVS")
    if libc.prctl(PR_SET_SECCOMP, SECCOMP_MODE_FILTER, ctypes.byref(prog), 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "PR_SET_SECCOMP")


if __name__ == "__main__":
    install()
    os.execvp(sys.argv[1], sys.argv[1:])
