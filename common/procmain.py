"""Command line of one emulator process: ``python -m plant_proc|slave_proc|master_proc``.

Each process package's ``__main__`` calls :func:`main` with its node class (the node
owns the process's maths and safety logic; this module only wires it to the runtime).

    python -m slave_proc --scenario scenarios/paper.toml --run-id demo --out runs/demo \\
        [--mode lockstep|realtime] [--transport unixsock|tcp] [--endpoint NAME=ENDPOINT ...]
        [--peer-timeout S] [--join-timeout S] [--sched-fifo PRIO] [--cpu N[,M]]

Exit status: 0 on a complete run, 2 on a bad scenario or command line, 3 when the run
failed (the message names the cause, e.g. the peer that disappeared).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from . import config, rtclock
from .config import DEFAULT_SCENARIO, positive_int


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options a process and ``teleop start`` (which passes them on) share, defined once."""
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="scenario TOML file")
    p.add_argument("--transport", choices=["unixsock", "tcp"], default="unixsock",
                   help="Zenoh link between the processes (tcp: 127.0.0.1)")
    p.add_argument("--secure", nargs="?", const="usrpwd", choices=["usrpwd", "tls"], default=None,
                   help="Zenoh authentication and access control (docs/security.md): only the "
                        "slave may publish joint torques, only the master master commands, ...")
    p.add_argument("--joint-io", choices=["zenoh", "can", "socketcan", "remote"], default="zenoh",
                   help="transport of the slave<->plant joint I/O: Zenoh, or CAN frames from the DBC "
                        "(docs/can.md; can: SocketCAN vcan0 where it exists, else the "
                        "python-can-remote stand-in)")
    p.add_argument("--can-channel", help="socketcan: interface (default vcan0); remote: ws://127.0.0.1:PORT/")
    p.add_argument("--peer-timeout", type=float, default=30.0,
                   help="lock-step: seconds a process waits for a silent peer before the run ends "
                        "naming it (0: forever; --except implies 0)")
    p.add_argument("--join-timeout", type=float, default=60.0,
                   help="seconds to wait for the processes to join (0: forever)")
    p.add_argument("--rt", choices=["auto", "require", "off"], default="auto",
                   help="real-time policy of --mode realtime (docs/realtime.md; lock-step always runs "
                        "with the default policy): auto = SCHED_FIFO (plant 52, slave 51, master 50) "
                        "and mlockall where permitted, else one warning and the default policy; "
                        "require = fail at start-up instead; off = default policy")
    p.add_argument("--host-stall", choices=["pause", "fail"], default="pause",
                   help="real time: what a stall of the whole host does (all three processes late "
                        "together): pause = emulated time pauses for it (an event, the run goes on); "
                        "fail = the run ends with verdict host_stall (docs/realtime.md)")
    p.add_argument("--tick-account", action="store_true",
                   help="record where each tick's time went (own CPU, queued, unaccounted) and the "
                        "overruns by cause (docs/realtime.md, Tick account); off by default: its two "
                        "syscalls a tick measurably lowered the fresh-input rates on a 2-vCPU VM")


def parse(name: str, argv=None):
    p = argparse.ArgumentParser(prog=f"python -m {name}_proc",
                                description=f"The {name} process of the teleoperation emulator.")
    p.add_argument("--run-id", required=True, help="run id shared by the three processes")
    p.add_argument("--out", help="run directory (default runs/<run-id>)")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--endpoint", action="append", default=[], metavar="NAME=ENDPOINT",
                   help="listen endpoint of a process (repeat for each); default: derived from the run id")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow non-loopback endpoints (cross-host runs; see README)")
    add_run_arguments(p)
    p.add_argument("--sched-fifo", type=int, default=0, metavar="PRIO",
                   help="SCHED_FIFO at this priority instead of the process's default (implies "
                        "--rt require unless --rt off)")
    p.add_argument("--cpu", default="", help="pin to these CPUs, e.g. 1 or 0,1; off by default")
    p.add_argument("--ticks", type=positive_int, help="override the number of ticks (shortened runs)")
    p.add_argument("--viewer", nargs="?", const="rerun+http://127.0.0.1:9876/proxy", default=None,
                   metavar="URL", help="stream to a running rerun viewer (default URL: the local "
                   "viewer's); without it the process writes <name>.rrd after the run")
    p.add_argument("--no-rerun", action="store_true",
                   help="no <name>.rrd after the run (the records alone: a faster wrap-up)")
    return p.parse_args(argv)


def main(node_class, argv=None) -> int:
    """Run the process of ``node_class`` (a ``common.nodes.Node`` built from the scenario)."""
    name = node_class.name
    args = parse(name, argv)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    try:
        sc = config.load(args.scenario)
        from .schema import check_wire
        check_wire(sc, args.joint_io)
        if args.ticks:
            sc = config.with_ticks(sc, args.ticks)
    except config.ScenarioError as e:
        log(f"{name}: error: {e}")
        return 2
    out = Path(args.out or f"runs/{args.run_id}")
    out.mkdir(parents=True, exist_ok=True)
    if name == "plant":
        (out / "scenario.json").write_text(json.dumps(config.to_dict(sc), indent=1))
    sched = {"timer_slack_1ns": rtclock.set_timer_slack_ns(1), "secure": args.secure or "off"}
    rt_mode = args.rt
    if args.sched_fifo and rt_mode == "auto":
        rt_mode = "require"
    if args.mode == "lockstep":
        # lock-step runs as fast as the machine allows: at real-time priority its three busy
        # processes would starve everything else (the record writers, the user's shell)
        rt_mode = "off"
    def apply_rt() -> bool:
        try:
            sched.update(rtclock.apply_rt(rt_mode, name, args.sched_fifo or None))
        except rtclock.RtError as e:
            log(f"{name}: error: {e}")
            return False
        if sched.get("warning"):
            log(f"WARNING {sched['warning']}")
        return True

    # before the Zenoh session exists: its runtime threads inherit the policy.
    # TELEOP_ZENOH_FIFO=0 (A/B measurements only): after it, so that Zenoh's threads keep
    # the default policy and only the tick thread (and later threads) run SCHED_FIFO
    zenoh_fifo = os.environ.get("TELEOP_ZENOH_FIFO", "1") != "0"
    sched["zenoh_threads_fifo"] = zenoh_fifo and rt_mode != "off"
    if zenoh_fifo and not apply_rt():
        return 2
    if args.cpu:
        sched["cpu_affinity"] = rtclock.set_cpu_affinity([int(c) for c in args.cpu.split(",")])
    from .nodes import NAMES
    from .runtime import ProcessRunner, RunError
    from .transport import Bus, endpoints_document, run_endpoints, write_endpoints_file
    sec = None
    if args.secure:
        from . import security
        try:
            sec = security.ensure(args.run_id, out, auth=args.secure)
        except (ValueError, OSError) as e:
            log(f"{name}: error: cannot set up --secure: {e}")
            return 2
    eps = run_endpoints(args.run_id, NAMES, transport=args.transport, secure=args.secure)
    for item in args.endpoint:
        k, _, v = item.partition("=")
        if k not in NAMES or not v:
            log(f"{name}: error: --endpoint expects NAME=ENDPOINT with NAME in {NAMES}, got {item!r}")
            return 2
        eps[k] = v
    # before listening: endpoints.json (docs/wire.md) for tools such as `teleop tap`
    doc = endpoints_document(args.run_id, eps, transport=args.transport, secure=args.secure)
    if doc["socket_dir_note"]:
        log(f"{name}: {doc['socket_dir_note']}")
    write_endpoints_file(out, doc, writer=name)
    # SIGTERM ends the run like Ctrl-C: records are closed, the summary is written
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    runner = None
    cbus = None
    try:
        link_buses = {}
        if args.joint_io != "zenoh" and name in ("plant", "slave"):
            from .canio import open_joint_bus, params_from_scenario
            cbus = open_joint_bus(args.joint_io, name, args.run_id, args.can_channel, params_from_scenario(sc))
            link_buses = {"joint_state": cbus, "joint_command": cbus}
            sched["joint_io"] = f"{args.joint_io} {args.can_channel or ''}".strip()
        bus = Bus.mesh(args.run_id, name, NAMES, endpoints=eps, allow_remote=args.allow_remote,
                       **(sec.mesh_kwargs(name) if sec else {}))
        if not zenoh_fifo and not apply_rt():
            return 2
        own = sched.get("sched_fifo")
        if zenoh_fifo and isinstance(own, int) and not args.sched_fifo:
            # Zenoh's threads inherited the tick thread's priority (docs/realtime.md: measured
            # better than any lower one). TELEOP_ZENOH_PRIO (A/B measurements only) moves them
            # once the session is open: "49" for every role, or "slave=49" (roles not named
            # keep their own), and puts the tick thread back to its own priority
            zp = own
            env_zp = os.environ.get("TELEOP_ZENOH_PRIO", "")
            if env_zp:
                try:
                    zp = int(dict(i.split("=") for i in env_zp.split(",")).get(name, own)
                             if "=" in env_zp else env_zp)
                except ValueError:
                    log(f"{name}: error: TELEOP_ZENOH_PRIO={env_zp!r}: expected a priority (49) "
                        f"or NAME=PRIO,... (slave=49)")
                    return 2
            if zp != own:
                got = rtclock.set_sched_fifo(zp, all_threads=True)
                back = rtclock.set_sched_fifo(own)
                if not (isinstance(got, int) and back == own):
                    log(f"WARNING {name}: Zenoh threads at SCHED_FIFO {zp}: {got}; tick thread: {back}")
            sched["zenoh_threads_priority"] = zp
        node = node_class(sc)
        runner = ProcessRunner(node, sc, args.run_id, out, args.mode, bus, args.peer_timeout,
                               args.join_timeout, log=log, sched=sched, viewer=args.viewer,
                               rerun=not args.no_rerun, link_buses=link_buses, host_stall=args.host_stall,
                               tick_account=args.tick_account)
        log(f"{name}: pid {os.getpid()}, run {args.run_id}, {args.mode}, listening on {eps[name]}")
        summary = runner.run()
        t = summary["timing"]
        log(f"{name}: done, {summary['ticks']} ticks in {summary['wall_time_s']:.2f} s; "
            f"lateness p99 {t['lateness_us'].get('p99', 0):.0f} us, compute p50 {t['compute_us'].get('p50', 0):.0f} us"
            + (f"; CPU {c['process_us_per_tick']:.0f} us per tick ({c['tick_thread_us_per_tick']:.0f} in the "
               f"tick thread)" if (c := summary.get("cpu")) else ""))
        return 0
    except RunError as e:
        log(f"{name}: error: {e}")
        return 3
    except ValueError as e:
        log(f"{name}: error: {e}")
        return 2
    finally:
        if runner is not None:
            runner.close()
        if cbus is not None:
            try:
                (out / f"can_{name}.json").write_text(json.dumps(
                    {**cbus.stats(), "bus_load": cbus.bus_load(sc.run.period_s)}, indent=1, default=str))
            finally:
                cbus.close()
