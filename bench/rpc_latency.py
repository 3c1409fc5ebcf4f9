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

One lean client (same loop type, one request in flight) measures them all
round robin (one sample of each in turn, after a warm-up, so load from other
users of the machine hits all alike); p50/p99/max in µs and the ratio of each
p50 to the floor's p50; also the 1st percentile and its ratio, which a
shared machine's scheduling noise disturbs least. The daemon runs the bench
robot ``bench/robots/noop.toml`` at its default log level (info).
Goal: execute+wait p50 within 3x of the floor.

    python bench/rpc_latency.py              # ~30 s: 10000 samples each, both loops
    python bench/rpc_latency.py --quick      # ~10 s
    python bench/rpc_latency.py -n 20000 --loop uvloop
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

from benchlib import (
    Daemon,
    Dist,
    EchoServer,
    RawClient,
    header,
    load_avg,
    loops_available,
    robot_file,
    run,
    table,
    workdir,
)

NOOP = {"command": "noop", "wait": True}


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=10000, help="samples per measurement and loop")
    ap.add_argument("--quick", action="store_true", help="~10 s: 2000 samples")
    ap.add_argument("--loop", choices=["both", "uvloop", "asyncio"], default="both")
    ap.add_argument("--log-level", default="info", help="the daemon's (default: info)")
    a = ap.parse_args(argv)
    n = 2000 if a.quick else a.n
    loops = loops_available() if a.loop == "both" else [a.loop]
    header("RPC latency vs the floor", __doc__.split("\n\n")[1] + "\n" +
           __doc__.split("\n\n")[2], ", ".join(loops) + " (daemon, floor and client alike, "
           "per row)")
    rows: list[list[Any]] = []
    verdicts: list[str] = []
    for loop in loops:
        d = workdir()
        robot = robot_file("noop.toml", d)
        with EchoServer.start(loop) as floor, \
                Daemon.start(robot, loop=loop, directory=d, log_level=a.log_level) as daemon:
            t0 = time.monotonic()
            low: dict[str, float] = {}
            res = run(measure(daemon.socket, floor.socket, n, low), loop)
            took = time.monotonic() - t0
        base = res["floor"].p50
        for name in ("floor", "ping", "execute+wait", "execute, await", "execute, yield poll"):
            r = res[name]
            rows.append([loop, name, f"{low[name]:.0f}", f"{r.p50:.0f}", f"{r.p99:.0f}",
                         f"{r.max:.0f}", f"{r.p50 / base:.2f}x",
                         f"{low[name] / low['floor']:.2f}x", load_avg()])
        ratio = res["execute+wait"].p50 / base
        verdicts.append(f"{loop}: execute+wait p50 = {ratio:.2f}x the floor "
                        f"({'MET' if ratio <= 3 else 'NOT MET'}: goal <= 3x); "
                        f"yield polls per outcome {res['_polls'].p50:.2f}; {took:.1f} s")
    print(table(["loop", "round trip", "p1 us", "p50 us", "p99 us", "max us", "p50 / floor",
                 "p1 / floor", "load"], rows))
    print()
    for v in verdicts:
        print(v)
    return 0


if __name__ == "__main__":
    sys.exit(main())
