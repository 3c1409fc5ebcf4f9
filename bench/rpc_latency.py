"""RPC round-trip latency of the real daemon, as ratios to the physical floor.

For each loop type (uvloop and asyncio by default), in the same run:

1. floor: a bare length-prefixed msgpack echo server on a Unix socket, in its
   own process, on the same loop type: each request frame goes back as it
   came, and the client matches it by its id (``bench/benchlib.py``
   `_EchoProtocol`);
2. daemon ``ping``;
3. ``execute`` with ``wait`` of a no-op command (``bbd.commands:Noop``): one
   round trip to a finished Outcome;
4. ``execute`` then ``await``: two round trips;
5. ``execute`` then ``yield`` polling (timeout 0) until the Outcome is there.

Client, floor and daemon are pinned to CPUs (``--cpu``): ``same`` (all on
one CPU: no cross-CPU wake-ups) and ``cross`` (servers on the other CPU).
On this VM a cross-CPU wake-up alone costs ~70 us, so an unpinned run
flips between the two and its ratios mean little. One lean client (same
loop type, one request in flight) measures them all round robin (one
sample of each in turn, after a warm-up, so load from other users of the
machine hits all alike); p50/p99/max in µs and the ratio of each
p50 to the floor's p50; also the 1st percentile and its ratio, which a
shared machine's scheduling noise disturbs least. The daemon runs the bench
robot ``bench/robots/noop.toml`` at its default log level (info).
Goal: execute+wait p50 within 3x of the floor.

    python bench/rpc_latency.py              # ~30 s: 5000 samples each, 2 loops x 2 CPU placements
    python bench/rpc_latency.py --quick      # ~10 s
    python bench/rpc_latency.py -n 20000 --loop uvloop --cpu free --armed
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

from benchlib import (
    Daemon,
    Dist,
    EchoServer,
    RawClient,
    call_once,
    header,
    load_avg,
    loops_available,
    robot_file,
    run,
    table,
    workdir,
)

NOOP = {"command": "noop", "wait": True}
PLACEMENTS = ("same", "cross", "free")


async def measure(daemon_sock: str, floor_sock: str, n: int, low: dict[str, float]
                  ) -> dict[str, Dist]:
    """Latency distributions by name; `low` receives each one's 1st percentile."""
    floor = await RawClient.connect(floor_sock)
    d = await RawClient.connect(daemon_sock)
    await d.call("hello", {"client": "bench"})

    async def execute_then_await() -> None:
        sub = await d.call("execute", {"command": "noop"})
        await d.call("await", {"id": sub["id"]})

    polls = [0]

    async def execute_then_yield() -> None:
        sub = await d.call("execute", {"command": "noop"})
        while True:
            polls[0] += 1
            if await d.call("yield", {"id": sub["id"]}) is not None:
                return

    kinds: dict[str, Callable[[], Awaitable[Any]]] = {
        "floor": lambda: floor.call("ping"),
        "ping": lambda: d.call("ping"),
        "execute+wait": lambda: d.call("execute", NOOP),
        "execute, await": execute_then_await,
        "execute, yield poll": execute_then_yield,
    }
    for fn in kinds.values():  # warm-up
        for _ in range(50):
            await fn()
    polls[0] = 0
    # round robin, one sample of each in turn: a load spike from the other
    # users of this machine hits every measurement alike, so the ratios hold
    samples: dict[str, list[float]] = {k: [] for k in kinds}
    clock = time.perf_counter_ns
    for _ in range(n):
        for name, fn in kinds.items():
            t0 = clock()
            await fn()
            samples[name].append((clock() - t0) / 1e3)
    out = {k: Dist.of(v) for k, v in samples.items()}
    for k, v in samples.items():
        low[k] = sorted(v)[len(v) // 100]
    out["_polls"] = Dist.of([polls[0] / n])
    floor.close()
    d.close()
    return out


def place(placement: str, client_cpu: int, server_pids: list[int]) -> None:
    """Pin this process (the client) and every thread of the servers: ``same``
    puts all on `client_cpu`, ``cross`` the servers on another CPU, ``free``
    leaves it to the scheduler (all CPUs)."""
    cpus = sorted(os.sched_getaffinity(0) | set(range(os.cpu_count() or 1)))
    other = next((c for c in cpus if c != client_cpu), client_cpu)
    mine = set(cpus) if placement == "free" else {client_cpu}
    theirs = set(cpus) if placement == "free" else {client_cpu if placement == "same"
                                                    else other}
    os.sched_setaffinity(0, mine)
    for pid in server_pids:
        for task in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(int(task), theirs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=5000, help="samples per measurement, loop, placement")
    ap.add_argument("--quick", action="store_true", help="~10 s: 1000 samples")
    ap.add_argument("--loop", choices=["both", "uvloop", "asyncio"], default="both")
    ap.add_argument("--cpu", nargs="+", choices=PLACEMENTS, default=["same", "cross"],
                    help="placements: client and servers on the same CPU, on different "
                    "CPUs, or free (the scheduler's choice)")
    ap.add_argument("--log-level", default="info", help="the daemon's (default: info)")
    ap.add_argument("--armed", action="store_true",
                    help="arm the robot first (commands then run in `idle`, as on a robot in "
                    "use; the daemon's STATUS= then follows every command)")
    a = ap.parse_args(argv)
    n = 1000 if a.quick else a.n
    loops = loops_available() if a.loop == "both" else [a.loop]
    header("RPC latency vs the floor", "\n".join(__doc__.split("\n\n")[1:4]),
           ", ".join(loops) + " (daemon, floor and client alike, "
           "per row)")
    rows: list[list[Any]] = []
    verdicts: list[str] = []
    all_cpus = os.sched_getaffinity(0)
    for loop in loops:
        d = workdir()
        robot = robot_file("noop.toml", d)
        with EchoServer.start(loop) as floor, \
                Daemon.start(robot, loop=loop, directory=d, log_level=a.log_level) as daemon:
            if a.armed:
                out = call_once(daemon.socket, "execute", {"command": "arm", "wait": True})
                assert out["ok"], out
            for placement in a.cpu:
                place(placement, min(all_cpus), [floor.pid, daemon.pid])
                t0 = time.monotonic()
                n_notify = len(daemon.notify.messages)
                low: dict[str, float] = {}
                try:
                    res = run(measure(daemon.socket, floor.socket, n, low), loop)
                finally:
                    place("free", min(all_cpus), [floor.pid, daemon.pid])
                took = time.monotonic() - t0
                n_notify = len(daemon.notify.messages) - n_notify
                base = res["floor"].p50
                for name in ("floor", "ping", "execute+wait", "execute, await",
                             "execute, yield poll"):
                    r = res[name]
                    rows.append([loop, placement, name, f"{low[name]:.0f}", f"{r.p50:.0f}",
                                 f"{r.p99:.0f}", f"{r.max:.0f}", f"{r.p50 / base:.2f}x",
                                 f"{low[name] / low['floor']:.2f}x", load_avg()])
                ratio = res["execute+wait"].p50 / base
                verdicts.append(
                    f"{loop}, {placement} CPU: execute+wait p50 = {ratio:.2f}x the floor "
                    f"({'MET' if ratio <= 3 else 'NOT MET'}: goal <= 3x); yield polls per "
                    f"outcome {res['_polls'].p50:.2f}; {took:.1f} s; {n_notify} sd_notify "
                    f"datagrams from the daemon meanwhile ({'armed' if a.armed else 'disarmed'})")
    print(table(["loop", "CPU", "round trip", "p1 us", "p50 us", "p99 us", "max us",
                 "p50 / floor", "p1 / floor", "load"], rows))
    print()
    for v in verdicts:
        print(v)
    return 0


if __name__ == "__main__":
    sys.exit(main())
