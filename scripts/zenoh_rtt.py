#!/usr/bin/env python3
"""Round-trip time of common.transport between two processes on this machine.

    .venv/bin/python scripts/zenoh_rtt.py [--n 1000] [--size 128] [--cpu 0] \
        [--transports unixsock,tcp] [--recv blocking,timed]

For each transport (unix socket, tcp/127.0.0.1) and receive style (``recv(None)``, which
blocks inside Zenoh, and ``recv(timeout)``, which polls with short sleeps) the parent pings
a child echo process ``--n`` times and prints median / p99 / max round trip in µs.  Figures
are printed, never asserted.  Bounded: every ping waits at most 1 s, every transport at
most ``--budget-s``; the child is killed in a ``finally`` and exits by itself if its parent
disappears.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common import rtclock  # noqa: E402
from common.transport import Bus, default_endpoint, free_tcp_port  # noqa: E402


def _apply_rt(args) -> None:
    # before zenoh.open, so Zenoh's threads inherit the settings
    if args.cpu is not None:
        rtclock.set_cpu_affinity([args.cpu])
    if args.slack_ns is not None:
        rtclock.set_timer_slack_ns(args.slack_ns)


def _recv(sub, style: str):
    return sub.recv(None) if style == "blocking" else sub.recv(1.0)


def run_echo(args) -> int:
    parent = os.getppid()

    def watchdog():
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(2)

    threading.Thread(target=watchdog, daemon=True).start()
    _apply_rt(args)
    with Bus(args.run_id, role="connect", endpoints=[args.endpoint]) as bus:
        pong = bus.publisher("pong")
        if not bus.wait_matching("pong", 10.0):
            return 3
        ping = bus.subscriber("ping", mode="fifo", poll_us=args.poll_us)
        idle_since = time.monotonic()
        while True:
            msg = _recv(ping, args.style)
            if msg is None:
                if time.monotonic() - idle_since > 10.0:
                    return 4
                continue
            if msg == b"quit":
                return 0
            pong(msg)
            idle_since = time.monotonic()


def _percentile(sorted_vals, q):
    if not sorted_vals:
        return float("nan")
    i = min(len(sorted_vals) - 1, int(round(q * (len(sorted_vals) - 1))))
    return sorted_vals[i]


def measure(args, transport: str, style: str, tmpdir: str) -> str:
    run_id = f"rtt{uuid.uuid4().hex[:8]}"
    if transport == "unixsock":
        ep = default_endpoint(tmpdir, run_id)
    else:
        ep = default_endpoint(None, run_id, transport="tcp", port=free_tcp_port())
    with Bus(run_id, role="listen", endpoints=[ep]) as bus:
        pongs = bus.subscriber("pong", mode="fifo", poll_us=args.poll_us)
        cmd = [sys.executable, __file__, "--echo", "--run-id", run_id, "--endpoint", ep,
               "--style", style, "--poll-us", str(args.poll_us)]
        if args.cpu is not None:
            cmd += ["--cpu", str(args.cpu)]
        if args.slack_ns is not None:
            cmd += ["--slack-ns", str(args.slack_ns)]
        child = subprocess.Popen(cmd)
        try:
            if not bus.wait_matching("ping", 15.0):
                return f"{transport:8s} {style:8s}: echo process never subscribed"
            ping = bus.publisher("ping")
            payload = bytearray(max(8, args.size))
            rtts = []
            lost = 0
            budget_end = time.monotonic() + args.budget_s
            period = args.gap_us * 1000
            # recv(None) cannot time out: a watchdog closes the Bus if no reply comes for
            # 2 s, which unblocks it (returns None) and ends the measurement.
            progress = [time.monotonic()]
            stop = threading.Event()
            aborted = threading.Event()

            def watchdog():
                while not stop.wait(0.25):
                    if time.monotonic() - progress[0] > 2.0:
                        aborted.set()
                        bus.close()
                        return

            wd = threading.Thread(target=watchdog, daemon=True)
            wd.start()
            try:
                for i in range(args.warmup + args.n):
                    if time.monotonic() > budget_end or aborted.is_set():
                        break
                    payload[:8] = i.to_bytes(8, "little")
                    t0 = time.perf_counter_ns()
                    ping(bytes(payload))
                    while True:
                        msg = _recv(pongs, style)
                        if msg is None or int.from_bytes(msg[:8], "little") == i:
                            break  # timeout, or our reply (skip late replies to lost pings)
                    t1 = time.perf_counter_ns()
                    progress[0] = time.monotonic()
                    if msg is None:
                        lost += 1
                    elif i >= args.warmup:
                        rtts.append((t1 - t0) / 1000.0)
                    if period:
                        rtclock.sleep_until_ns(rtclock.monotonic_ns() + period)
            finally:
                stop.set()
                wd.join()
            if not aborted.is_set():
                ping(b"quit")
            try:
                child.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        finally:
            if child.poll() is None:
                child.kill()
            child.wait()
    rtts.sort()
    note = " (aborted: no reply for 2 s)" if aborted.is_set() else ""
    return (f"{transport:8s} {style:8s}: n={len(rtts):4d} lost={lost}{note} "
            f"median {_percentile(rtts, 0.5):7.1f} us  p99 {_percentile(rtts, 0.99):7.1f} us  "
            f"max {rtts[-1] if rtts else float('nan'):8.1f} us")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--n", type=int, default=1000, help="pings per measurement (default 1000)")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--size", type=int, default=128, help="payload bytes (default 128)")
    ap.add_argument("--gap-us", type=int, default=500, help="pause between pings (µs)")
    ap.add_argument("--transports", default="unixsock,tcp")
    ap.add_argument("--recv", default="blocking,timed",
                    help="receive styles: blocking = recv(None), timed = recv(timeout)")
    ap.add_argument("--poll-us", type=int, default=20, help="poll step of the timed style")
    ap.add_argument("--cpu", type=int, default=None, help="pin both processes to this CPU")
    ap.add_argument("--slack-ns", type=int, default=1, help="timer slack for both (ns)")
    ap.add_argument("--budget-s", type=float, default=30.0, help="time cap per measurement")
    ap.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--run-id", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--style", default="blocking", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo:
        return run_echo(args)
    _apply_rt(args)
    import zenoh  # noqa: F401  (version print only)
    from importlib.metadata import version

    sched = rtclock.describe_scheduling()
    print(f"eclipse-zenoh {version('eclipse-zenoh')}, {args.n} pings of {args.size} B, "
          f"gap {args.gap_us} us, poll {args.poll_us} us, cpu={args.cpu if args.cpu is not None else 'unpinned'}, "
          f"timer slack {sched['timer_slack_ns']} ns, policy {sched['policy']}")
    with tempfile.TemporaryDirectory(prefix="rtt-", dir="/tmp") as tmpdir:
        for transport in [t for t in args.transports.split(",") if t]:
            for style in [s for s in args.recv.split(",") if s]:
                print(measure(args, transport, style, tmpdir), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
