"""The remote CAN stand-in's server and the CAN command line (serve, rtt, load).

python-can-remote hosts a python-can virtual bus on loopback for the processes' remote CAN
buses; the codec and the bus themselves are in ``common.canio``.

CLI::

    python -m harness.canserver serve --port P --channel NAME     # remote stand-in server
    python -m harness.canserver rtt [--ticks N] [--frame-time]    # tick round trip via the server
    python -m harness.canserver load [--bitrate B] [--joints 2] [--rate-hz 1000]
"""
from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from common import rtclock, schema
from common.canio import KEY_COMMAND, KEY_STATE, CanJointBus, CanParams, bus_load
from common.rtclock import monotonic_ns, sleep_until_ns

__all__ = ["free_port", "remote_url", "serve", "make_server", "start_server_thread",
           "start_server_process", "stop_process", "main"]


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def remote_url(port: int, host: str = "127.0.0.1") -> str:
    return f"ws://{host}:{int(port)}/"


def _check_host(host: str):
    if host not in ("127.0.0.1", "localhost", "::1") and not host.startswith("127."):
        raise ValueError(f"the remote CAN server must bind a loopback address, not {host!r}")


def serve(port: int, channel: str, host: str = "127.0.0.1", *, ready=None,
          parent_pid: int | None = None, rt: str = "off", prio: int | None = None) -> dict:
    """Host a python-can virtual bus ``channel`` for remote clients on ``host:port``
    (loopback only; timestamps preserved).  Blocks until interrupted (SIGINT/SIGTERM) or,
    with ``parent_pid``, until that process is gone.  ``ready(port, sched)`` is called once
    listening (port 0 picks a free one).  ``rt``: the real-time policy (``rtclock.apply_rt``,
    role ``can_server``, priority ``prio`` or ``RT_PRIORITY["can_server"]``) applied before
    the server's threads exist, so that every relay thread inherits it: in a real-time run
    the nodes are SCHED_FIFO and would otherwise preempt the relay of their own frames."""
    sched = rtclock.apply_rt(rt, "can_server", prio)
    server = make_server(port, channel, host)
    if parent_pid:
        def _watch_parent():
            if os.getppid() != parent_pid:
                raise KeyboardInterrupt
        server.service_actions = _watch_parent     # called by serve_forever every poll
    try:
        if ready is not None:
            ready(server.server_port, sched)
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return sched


def make_server(port: int, channel: str, host: str = "127.0.0.1"):
    """An unstarted ``can_remote.RemoteServer`` hosting virtual bus ``channel``."""
    _check_host(host)
    from can_remote import RemoteServer
    return RemoteServer(host, int(port), interface="virtual", channel=channel,
                        preserve_timestamps=True, receive_own_messages=False)


def start_server_thread(port: int = 0, channel: str = "teleop-joint-io", host: str = "127.0.0.1"):
    """(server, thread, url): the remote server in a daemon thread of this process (for
    tests); stop with ``server.shutdown(); server.server_close()``."""
    server = make_server(port, channel, host)
    t = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                         daemon=True, name="can-remote-server")
    t.start()
    return server, t, remote_url(server.server_port, host)


def start_server_process(port: int = 0, channel: str = "teleop-joint-io", *,
                         python: str = sys.executable, cwd: str | None = None,
                         timeout_s: float = 20.0, log=None, rt: str = "off",
                         prio: int | None = None) -> tuple[subprocess.Popen, str]:
    """Start ``python -m harness.canserver serve`` and wait until it listens.  Returns (process,
    ws URL).  ``port=0``: the server picks a free port and reports it.  ``rt``/``prio``: its
    real-time policy (:func:`serve`; a real-time run passes its ``--rt``).  Stop it with
    :func:`stop_process`."""
    cwd = cwd or str(Path(__file__).resolve().parent.parent)
    extra = ["--rt", rt] + (["--sched-fifo", str(prio)] if prio else [])
    proc = subprocess.Popen([python, "-m", "harness.canserver", "serve", "--port", str(port),
                             "--channel", channel, "--parent-pid", str(os.getpid())] + extra,
                            cwd=cwd, stdout=subprocess.PIPE,
                            stderr=log if log is not None else subprocess.DEVNULL, text=True)
    line = _readline_timeout(proc, timeout_s)
    if not line.startswith("ready "):
        stop_process(proc)
        raise RuntimeError(f"CAN remote server did not start (said {line!r})")
    return proc, line.split()[1]


def _readline_timeout(proc: subprocess.Popen, timeout_s: float) -> str:
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout_s)
    return out[0].strip() if out else ""


def stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> int | None:
    """Terminate one child we started (by its handle / PID) and reap it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    for f in (proc.stdout, proc.stdin, proc.stderr):
        if f is not None:
            try:
                f.close()
            except Exception:
                pass
    return proc.returncode


# =========================================================================== CLI

def _percentiles(us: list) -> str:
    v = sorted(us)
    q = lambda p: v[min(len(v) - 1, int(p / 100 * len(v)))]  # noqa: E731
    return f"median {q(50):.0f} us, p90 {q(90):.0f} us, p99 {q(99):.0f} us, max {v[-1]:.0f} us"


def _echo_main(url: str, run_id: str, ticks: int, params: CanParams, warmup: int = 0):
    """The slave side of ``rtt``: echo every state tick as a command tick (values = q)."""
    b = CanJointBus("slave", run_id, interface="remote", channel=url, params=params)
    sub = b.subscriber(KEY_STATE, depth=4096)
    pub = b.publisher(KEY_COMMAND)
    codec = schema.Codec(schema.JOINT_STATE, run_id)
    out = schema.Codec(schema.JOINT_COMMAND, run_id)
    one_way = []
    try:
        while not pub.matching:
            sleep_until_ns(monotonic_ns() + 1_000_000)
        for _ in range(ticks):
            raw = sub.recv(30.0)
            if raw is None:
                return 3
            d = codec.decode(raw)
            one_way.append((monotonic_ns() - d.send_ns) / 1e3)
            pub(out.encode(d.tick, d.seq, d.send_ns, (d.values[0] * 1e-3, d.values[1] * 1e-3)))
        if warmup < len(one_way):
            print(f"one way (2 status frames, send -> assembled in the echo, {len(one_way) - warmup} "
                  f"ticks): {_percentiles(one_way[warmup:])}", flush=True)
        return 0
    finally:
        b.close()


def _rtt_main(args) -> int:
    params = CanParams(emulate_frame_time=args.frame_time, bitrate_bps=args.bitrate)
    run_id = f"rtt{os.getpid()}"
    server, url = start_server_process(args.port, f"rtt-{run_id}", rt=args.rt)
    echo = subprocess.Popen([sys.executable, "-m", "harness.canserver", "_echo", "--url", url,
                             "--run-id", run_id, "--ticks", str(args.ticks + args.warmup),
                             "--bitrate", str(args.bitrate), "--rt", args.rt,
                             "--warmup", str(args.warmup)]
                            + (["--frame-time"] if args.frame_time else []),
                            cwd=str(Path(__file__).resolve().parent.parent))
    # the two ends as the runtime's nodes (plant 52, slave 51), the relay above them
    sched = rtclock.apply_rt(args.rt, "plant")
    b = None
    try:
        b = CanJointBus("plant", run_id, interface="remote", channel=url, params=params)
        pub, sub = b.publisher(KEY_STATE), b.subscriber(KEY_COMMAND, depth=4096)
        st = schema.Codec(schema.JOINT_STATE, run_id)
        end = time.monotonic() + 20
        while not pub.matching:
            if time.monotonic() > end:
                print("echo process did not join", file=sys.stderr)
                return 3
            sleep_until_ns(monotonic_ns() + 1_000_000)
        rtts, lat = [], []
        cmd = schema.Codec(schema.JOINT_COMMAND, run_id)
        for k in range(args.ticks + args.warmup):
            t0 = monotonic_ns()
            pub(st.encode(k, k, t0, (0.1 + 1e-4 * k, -0.2, 0.0)))
            raw = sub.recv(5.0)
            t1 = monotonic_ns()
            if raw is None:
                print(f"no reply for tick {k}", file=sys.stderr)
                return 3
            d = cmd.decode(raw)
            if d.tick != k:
                print(f"reply for tick {d.tick}, expected {k}", file=sys.stderr)
                return 3
            if k >= args.warmup:
                rtts.append((t1 - t0) / 1e3)
            if args.period_us:
                sleep_until_ns(t0 + args.period_us * 1000)
        print(f"CAN tick round trip via python-can-remote ({url}, 2 status + 2 command frames, "
              f"{len(rtts)} ticks{', emulated frame time at %d bit/s' % args.bitrate if args.frame_time else ''}): "
              f"{_percentiles(rtts)}")
        print(f"counts: { {k: v for k, v in b.counts.items() if v} }; rt {args.rt}: "
              f"{'SCHED_FIFO' if sched.get('sched_fifo') else 'default policy'}")
        return 0
    finally:
        if b is not None:
            b.close()
        try:
            echo.wait(10)
        except subprocess.TimeoutExpired:
            stop_process(echo)
        stop_process(server)


def _load_main(args) -> int:
    r = bus_load(2 * args.joints, 1.0 / args.rate_hz, args.bitrate)
    print(f"{2 * args.joints} frames per tick at {args.rate_hz:g} Hz = {r['frames_per_s']:.0f} frames/s; "
          f"at {args.bitrate / 1e3:g} kbit/s: load {100 * r['load']['best']:.1f} % (111 bits/frame) to "
          f"{100 * r['load']['worst']:.1f} % (135 bits/frame); one tick's frames occupy "
          f"{r['tick_wire_time_us']['best']:.0f}-{r['tick_wire_time_us']['worst']:.0f} us")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m harness.canserver", description=__doc__.split("\n")[0])
    sp = p.add_subparsers(dest="cmd", required=True)
    s = sp.add_parser("serve", help="host a python-can virtual bus for remote clients (loopback)")
    s.add_argument("--port", type=int, default=0, help="TCP port (0: pick a free one; printed)")
    s.add_argument("--channel", default="teleop-joint-io", help="virtual bus channel name")
    s.add_argument("--host", default="127.0.0.1", help="loopback address to bind")
    s.add_argument("--parent-pid", type=int, default=0,
                   help="exit when this process (the one that started the server) is gone")
    s.add_argument("--rt", choices=("auto", "require", "off"), default="off",
                   help="real-time policy of the relay threads (auto: SCHED_FIFO %d where "
                        "permitted)" % rtclock.RT_PRIORITY["can_server"])
    s.add_argument("--sched-fifo", type=int, default=0, help="SCHED_FIFO priority (with --rt)")
    r = sp.add_parser("rtt", help="tick round trip through a remote server subprocess")
    r.add_argument("--port", type=int, default=0)
    r.add_argument("--ticks", type=int, default=2000)
    r.add_argument("--warmup", type=int, default=100)
    r.add_argument("--period-us", type=int, default=1000, help="pace ticks (0: back to back)")
    r.add_argument("--bitrate", type=int, default=1_000_000)
    r.add_argument("--frame-time", action="store_true", help="emulate the frame time")
    r.add_argument("--rt", choices=("auto", "require", "off"), default="off",
                   help="real-time policy of the server and both ends, as in a real-time run")
    e = sp.add_parser("_echo")
    e.add_argument("--url", required=True)
    e.add_argument("--run-id", required=True)
    e.add_argument("--ticks", type=int, required=True)
    e.add_argument("--bitrate", type=int, default=1_000_000)
    e.add_argument("--frame-time", action="store_true")
    e.add_argument("--rt", choices=("auto", "require", "off"), default="off")
    e.add_argument("--warmup", type=int, default=0)
    lo = sp.add_parser("load", help="bus load of the joint I/O")
    lo.add_argument("--bitrate", type=int, default=1_000_000)
    lo.add_argument("--joints", type=int, default=2)
    lo.add_argument("--rate-hz", type=float, default=1000.0)
    args = p.parse_args(argv)
    if args.cmd == "serve":
        import signal
        signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
        def ready(port, sched):
            fifo = sched.get("sched_fifo")
            why = f" ({sched['warning']})" if sched.get("warning") else ""
            print(f"ready {remote_url(port, args.host)} pid {os.getpid()} "
                  f"sched {'SCHED_FIFO %d' % fifo if fifo else 'default'}{why}", flush=True)
        try:
            serve(args.port, args.channel, args.host, parent_pid=args.parent_pid or None,
                  ready=ready, rt=args.rt, prio=args.sched_fifo or None)
        except rtclock.RtError as exc:
            print(f"error: {exc}", flush=True)
            return 2
        except (ValueError, OSError) as exc:
            print(f"error: {exc}", flush=True)
            return 2
        return 0
    if args.cmd == "_echo":
        rtclock.apply_rt(args.rt, "slave")
        return _echo_main(args.url, args.run_id, args.ticks,
                          CanParams(emulate_frame_time=args.frame_time, bitrate_bps=args.bitrate),
                          args.warmup)
    if args.cmd == "rtt":
        return _rtt_main(args)
    return _load_main(args)


if __name__ == "__main__":
    sys.exit(main())
