"""Scaling: latency and throughput as commands, clients and subscriptions grow 10x.

Three axes, a fresh real daemon for each step of the first two and one for
the third, load from a separate client process (spawned, uvloop), `--window`
seconds per step after a warm-up:

1. commands in flight: 1, 10, 100, 1000 ``execute``+wait of a no-op kept in
   flight, spread over as few connections as the daemon's per-connection
   limit (64 in flight) allows, 50 per connection at most;
2. clients: 1, 10, 100, 1000 connections, one request in flight each;
3. subscriptions: 1, 10, 100, 1000 subscriptions to ``["sensor"]`` (10 per
   connection) on the bench rig's Feetech bus at 100 Hz (six emulated STS3215
   on a pty in this process), with a ``ping`` probe on a connection of its own.

For 1 and 2: completed commands/s (and per daemon CPU-second: what one core
would do, steadier than the raw rate on a shared machine) and the round trip
of each (p50/p99).
For 3: events/s delivered and the ping probe's round trip. The daemon's CPU
over each window is read from /proc (100 % = one core), the client process's
from its own process time (when it nears 100 %, the client is the limit).

    python bench/scaling.py                 # ~50 s
    python bench/scaling.py --quick         # ~20 s: up to 100 only, 1 s windows
"""

from __future__ import annotations

import argparse
import math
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


def fmt_us(v: float) -> str:
    return f"{v / 1e3:.2f} ms" if v >= 1000 else f"{v:.0f} us"


def commands_axis(steps: list[int], warmup: float, window: float, clients_axis: bool
                  ) -> list[list[Any]]:
    """One fresh daemon per step: retained outcomes (`result_ttl`) slow a
    daemon down as they pile up, which would penalise the later steps."""
    rows: list[list[Any]] = []
    for n in steps:
        if clients_axis:
            clients, depth = n, 1
        else:
            clients = max(1, math.ceil(n / 50))
            depth = n // clients
        d = workdir()
        with Daemon.start(robot_file("noop.toml", d), directory=d) as daemon:
            w = in_client_process("commands", daemon.pid, path=daemon.socket,
                                  clients=clients, depth=depth, warmup=warmup, window=window)
        r = w.result
        rate = r["completed"] / r["seconds"]
        rows.append(["clients" if clients_axis else "commands in flight", n,
                     f"{clients} x {depth}",
                     f"{rate:,.0f} cmd/s ({rate / max(w.daemon_cpu, 1e-9):,.0f} per CPU-s)",
                     f"{fmt_us(r['rtt_p50'])} / {fmt_us(r['rtt_p99'])}",
                     f"{w.daemon_cpu * 100:.0f} %",
                     f"{r['client_cpu_s'] / r['seconds'] * 100:.0f} %",
                     ", ".join(f"{k} {v}" for k, v in r["errors"].items()) or "none",
                     load_avg()])
    return rows


def subs_axis(steps: list[int], warmup: float, window: float) -> list[list[Any]]:
    rows: list[list[Any]] = []
    with FeetechRig.start(rate_hz=100) as rig, Daemon.start(rig.robot) as daemon:
        for n in steps:
            w = in_client_process("subs", daemon.pid, path=daemon.socket, subs=n,
                                  max_rate=None, warmup=warmup, window=window,
                                  per_conn=min(10, n))
            r = w.result
            total = sum(r["events"]) / r["seconds"]
            rows.append(["subscriptions", n, f"{math.ceil(n / min(10, n))} conns",
                         f"{total:,.0f} ev/s ({total / n:.0f} per sub)",
                         f"{fmt_us(r['ping_p50'])} / {fmt_us(r['ping_p99'])} (ping)",
                         f"{w.daemon_cpu * 100:.0f} %",
                         f"{r['client_cpu_s'] / r['seconds'] * 100:.0f} %",
                         f"dropped {sum(r['dropped'])}", load_avg()])
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="~20 s: steps 1, 10, 100")
    ap.add_argument("--window", type=float, default=2.0, help="seconds per step")
    a = ap.parse_args(argv)
    steps = [1, 10, 100] if a.quick else [1, 10, 100, 1000]
    window, warmup = (1.0, 0.5) if a.quick else (a.window, 1.0)
    header("Scaling", __doc__.split("\n\n")[1] + "\n" + __doc__.split("\n\n")[2],
           "uvloop (daemon and clients)")
    rows = commands_axis(steps, warmup, window, clients_axis=False)
    rows += commands_axis(steps, warmup, window, clients_axis=True)
    rows += subs_axis(steps, warmup, window)
    print(table(["axis", "n", "shape", "throughput", "latency p50 / p99", "daemon CPU",
                 "client CPU", "errors", "load"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
