"""Throughput of the real daemon: commands per second and subscription fan-out.

1. Commands: completed no-op commands per second (``execute`` with ``wait``,
   each answered with its Outcome) with 1, 4 and 16 clients, each client one
   connection pipelining `--depth` requests (default 16; the daemon's
   per-connection limit is 64). Robot ``bench/robots/noop.toml``: the no-op
   is in a category with a concurrency limit of 100000, so it is never full.
   Each client count runs on a fresh daemon. The clients run in a separate
   process (spawned, uvloop) so they do not share the daemon's interpreter;
   the daemon's CPU over the same window is read from /proc (100 % = one
   core). "per daemon CPU-second" = commands/s / daemon CPU: what one core
   would do, a figure that holds even when other users of a shared machine
   take part of the daemon's core.
2. Sustained: 16 clients on one daemon for `--sustained` windows in a row,
   with the default ``result_ttl`` (300 s: every Outcome stays retained) and
   with 1 s: commands/s, RSS and retained outcomes after each window, and the
   daemon's garbage-collection pauses (every collection timed by a
   ``gc.callbacks`` hook, installed through a ``sitecustomize`` in the
   daemon's directory: the daemon's code is untouched).
3. Fan-out: joint-state events per second delivered to 1, 10 and 50
   subscribers (one connection each, subscribed to ``["sensor"]``), without
   and with ``max_rate``. The source is the bench rig: six emulated STS3215
   servos on a pty in this process, the daemon's Feetech bus polling them at
   `--rate` Hz (default 500), so the daemon publishes `--rate` JointState
   messages a second. Delivered = events counted by the clients; the
   daemon's own per-event `dropped` counts are summed too.

Goal: at least 20,000 commands/s with 16 clients on this 2-core machine.
With ``--profile`` the 16-client run is repeated with the daemon under
cProfile and the functions that take the time are printed.

    python bench/throughput.py               # ~60 s
    python bench/throughput.py --quick       # ~20 s
    python bench/throughput.py --profile --window 5
"""

from __future__ import annotations

import argparse
import io
import pstats
import sys
from typing import Any

from benchlib import (
    Daemon,
    FeetechRig,
    header,
    in_client_process,
    load_avg,
    robot_file,
    table,
    workdir,
)


def commands(loop: str, clients: list[int], depth: int, warmup: float, window: float,
             log_level: str) -> tuple[list[list[Any]], dict[int, tuple[float, float]]]:
    """One fresh daemon per client count: finished outcomes are retained for
    `result_ttl` (300 s), and a daemon that already holds many runs slower
    (see `sustained`), which would penalise whichever step runs last."""
    rows: list[list[Any]] = []
    rates: dict[int, tuple[float, float]] = {}
    for n in clients:
        d = workdir()
        with Daemon.start(robot_file("noop.toml", d), loop=loop, directory=d,
                          log_level=log_level) as daemon:
            w = in_client_process("commands", daemon.pid, path=daemon.socket, clients=n,
                                  depth=depth, warmup=warmup, window=window)
        r = w.result
        rate = r["completed"] / r["seconds"]
        rates[n] = (rate, rate / w.daemon_cpu if w.daemon_cpu > 0 else float("nan"))
        rows.append([loop, n, depth, f"{rate:,.0f}",
                     f"{rate / w.daemon_cpu:,.0f}" if w.daemon_cpu > 0 else "-",
                     f"{r['rtt_p50'] / 1e3:.2f} / {r['rtt_p99'] / 1e3:.2f}",
                     f"{w.daemon_cpu * 100:.0f} %",
                     f"{r['client_cpu_s'] / r['seconds'] * 100:.0f} %",
                     ", ".join(f"{k} {v}" for k, v in r["errors"].items()) or "none",
                     load_avg()])
    return rows, rates


def sustained(windows: int, depth: int, window: float, log_level: str, gc: str = "trace"
              ) -> tuple[list[list[Any]], list[list[Any]]]:
    """16 clients on one daemon for several windows in a row: throughput, RSS
    and retained outcomes, with the default `result_ttl` (300 s) and with 1 s;
    and the daemon's garbage-collection pauses over each run."""
    from benchlib import call_once, rss_mb

    rows: list[list[Any]] = []
    gc_rows: list[list[Any]] = []
    for ttl in (None, 1.0):
        d = workdir()
        config = None if ttl is None else f"result_ttl = {ttl}\n"
        name = "300 s (default)" if ttl is None else f"{ttl:g} s"
        with Daemon.start(robot_file("noop.toml", d), directory=d, log_level=log_level,
                          config=config, gc=gc) as daemon:
            rss0 = rss_mb(daemon.pid)
            for i in range(windows):
                w = in_client_process("commands", daemon.pid, path=daemon.socket, clients=16,
                                      depth=depth, warmup=0.2, window=window)
                r = w.result
                st = call_once(daemon.socket, "stats")
                rate = r["completed"] / r["seconds"]
                rows.append([name, i + 1, f"{rate:,.0f}",
                             f"{rate / w.daemon_cpu:,.0f}" if w.daemon_cpu > 0 else "-",
                             f"{rss0:.0f}", f"{rss_mb(daemon.pid):.0f}",
                             st["runtime"]["retained_outcomes"], load_avg()])
            daemon.stop()  # the trace is written at exit
            for gen, dist in daemon.gc_pauses().items():
                if dist.n:
                    gc_rows.append([name, gen, dist.n, f"{dist.mean * dist.n:.0f}",
                                    f"{dist.p50:.2f}", f"{dist.p99:.1f}", f"{dist.max:.1f}"])
    return rows, gc_rows


def profile(loop: str, clients: int, depth: int, warmup: float, window: float,
            log_level: str, top: int = 30) -> str:
    d = workdir()
    prof = d / "bbd.prof"
    with Daemon.start(robot_file("noop.toml", d), loop=loop, directory=d, log_level=log_level,
                      python_args=["-m", "cProfile", "-o", str(prof)]) as daemon:
        w = in_client_process("commands", daemon.pid, path=daemon.socket, clients=clients,
                              depth=depth, warmup=warmup, window=window)
        daemon.stop()
        r = w.result
        rate = r["completed"] / r["seconds"]
        out = io.StringIO()
        st = pstats.Stats(str(prof), stream=out)
        st.strip_dirs().sort_stats("tottime").print_stats(top)
        head = (f"profile of the daemon's event loop thread (cProfile, {loop}, {clients} "
                f"clients x {depth}): {rate:,.0f} commands/s under the profiler, "
                f"{r['completed']} in {r['seconds']:.1f} s\n")
        text = out.getvalue()
        # the header lines of pstats are noise here; keep the table
        text = text[text.find("   ncalls"):] if "   ncalls" in text else text
        return head + text


def fanout(loop: str, rate_hz: float, subs: list[int], max_rate: float, warmup: float,
           window: float) -> list[list[Any]]:
    rows: list[list[Any]] = []
    with FeetechRig.start(rate_hz=rate_hz) as rig, \
            Daemon.start(rig.robot, loop=loop) as daemon:
        for n in subs:
            for mr in (None, max_rate):
                w = in_client_process("subs", daemon.pid, path=daemon.socket, subs=n,
                                      max_rate=mr, warmup=warmup, window=window)
                r = w.result
                total = sum(r["events"]) / r["seconds"]
                per = [e / r["seconds"] for e in r["events"]]
                rows.append([loop, f"{rate_hz:g} Hz", n, f"{mr:g} Hz" if mr else "none",
                             f"{total:,.0f}", f"{min(per):.0f} / {max(per):.0f}",
                             sum(r["dropped"]), f"{w.daemon_cpu * 100:.0f} %", load_avg()])
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="~20 s: 1 s windows, uvloop only")
    ap.add_argument("--loop", choices=["both", "uvloop", "asyncio"], default="both")
    ap.add_argument("--depth", type=int, default=16, help="requests in flight per client")
    ap.add_argument("--window", type=float, default=2.5, help="seconds counted per figure")
    ap.add_argument("--rate", type=float, default=500.0, help="bus rate of the fan-out source")
    ap.add_argument("--max-rate", type=float, default=50.0, help="subscribers' max_rate (Hz)")
    ap.add_argument("--log-level", default="info", help="the daemon's (default: info)")
    ap.add_argument("--profile", action="store_true",
                    help="also profile the daemon under 16 clients (cProfile)")
    ap.add_argument("--no-fanout", action="store_true")
    ap.add_argument("--fanout-both", action="store_true",
                    help="fan-out on asyncio too (default: the first loop only)")
    ap.add_argument("--sustained", type=int, default=3, metavar="N",
                    help="windows of sustained 16-client load per result_ttl (0: skip)")
    a = ap.parse_args(argv)
    window, warmup = (1.0, 0.3) if a.quick else (a.window, 1.0)
    n_sustained = min(a.sustained, 2) if a.quick else a.sustained
    loops = ["uvloop", "asyncio"] if a.loop == "both" and not a.quick else \
        ["uvloop" if a.loop == "both" else a.loop]
    header("Throughput", __doc__.split("\n\n")[1] + "\n" + __doc__.split("\n\n")[2],
           f"daemon: {', '.join(loops)} (per row); clients: uvloop")

    rows: list[list[Any]] = []
    verdicts: list[str] = []
    for loop in loops:
        r, rates = commands(loop, [1, 4, 16], a.depth, warmup, window, a.log_level)
        rows += r
        best, per_cpu = rates[16]
        verdicts.append(f"{loop}: {best:,.0f} commands/s with 16 clients, "
                        f"{per_cpu:,.0f} per daemon CPU-second "
                        f"({'MET' if best >= 20_000 else 'NOT MET'}: goal >= 20,000)")
    print("## Commands (execute+wait of a no-op)\n")
    print(table(["loop", "clients", "depth", "commands/s", "per daemon CPU-second",
                 "round trip p50/p99 ms",
                 "daemon CPU", "client CPU", "errors", "load"], rows))
    print()
    for v in verdicts:
        print(v)
    print()

    if n_sustained:
        print("## Sustained load: 16 clients, one daemon, windows in a row\n")
        srows, gc_rows = sustained(n_sustained, a.depth, window, a.log_level)
        print(table(["result_ttl", "window", "commands/s", "per daemon CPU-s",
                     "RSS MiB at start",
                     "RSS MiB after", "retained outcomes", "load"],
                    srows))
        print()
        print("Garbage collection in the daemon over each sustained run (a gc.callbacks "
              "hook installed by a sitecustomize in the daemon's directory):\n")
        print(table(["result_ttl", "generation", "collections", "total ms", "p50 ms",
                     "p99 ms", "max ms"], gc_rows))
        print()

    if not a.no_fanout:
        frows: list[list[Any]] = []
        for loop in loops if a.fanout_both else loops[:1]:
            frows += fanout(loop, a.rate, [1, 10, 50], a.max_rate, warmup, window)
        print("## Fan-out (JointState events from the bus to subscribers)\n")
        print(table(["loop", "source", "subscribers", "max_rate", "events/s delivered",
                     "per sub min / max", "dropped", "daemon CPU", "load"], frows))
        print()

    if a.profile:
        print("## Profile\n")
        print(profile("uvloop", 16, a.depth, warmup, window, a.log_level))
    return 0


if __name__ == "__main__":
    sys.exit(main())
