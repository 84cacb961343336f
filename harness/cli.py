"""``teleop``: the teleoperation emulator's command line.

commands: sim (in-process reference run), start (the three processes: what
scripts/start_all.sh runs), report, compare, soak, tap, bench, faults, study, sweep, netns.
Exit status of sim, start and report: the run's verdict (0 ok; docs/realtime.md)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.config import DEFAULT_SCENARIO, positive_int
from common.procmain import add_run_arguments


def _atol(text: str) -> float:
    from .compare import check_atol
    try:
        return check_atol(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _window(text: str):
    from .compare import parse_window
    try:
        return parse_window(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _pin(text: str) -> dict:
    from .startall import parse_pin_layout
    try:
        return parse_pin_layout(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _scenario(path):
    from common import config
    return config.load(path)


def cmd_sim(args) -> int:
    from . import report, sim
    sc = _scenario(args.scenario)
    out = Path(args.out or f"runs/{sc.run.name}-reference")
    info = sim.run_reference(sc, out, progress=not args.quiet, ticks=args.ticks, joint_io=args.joint_io)
    m = report.report(out, figs=not args.no_figures)
    if not args.no_figures:
        from common.viz import export_reference
        export_reference(out, out.name, sc)
    print(f"run directory: {out}")
    for name, fault in info.get("faults", {}).items():
        print(f"FAULT in {name}: {fault}")
    print(f"{info['ticks']} ticks in {info['wall_time_s']:.2f} s wall "
          f"({info['realtime_factor']:.1f}x real time; {info['cpu_time_s']:.2f} s CPU)")
    _print_metrics(m)
    return m["exit_status"]


def _print_metrics(m):
    from .report import print_metrics     # lazily: report brings matplotlib
    print_metrics(m)


def cmd_report(args) -> int:
    from . import report
    m = report.report(args.run_dir, figs=not args.no_figures)
    print(f"wrote {Path(args.run_dir) / 'metrics.json'}" + ("" if args.no_figures else " and figures/"))
    _print_metrics(m)
    return m["exit_status"]


def cmd_compare(args) -> int:
    from .compare import compare_runs
    return compare_runs(args.run_a, args.run_b, args.atol, args.window)


def cmd_bench(args) -> int:
    if args.what == "compute":
        from .bench_compute import main as bench_main
        return bench_main(args)
    from . import soak
    from .bench import main as bench_main
    return bench_main(args, soak_section=soak)


def entry() -> int:
    """The ``teleop`` console command: ``main`` with the default SIGPIPE action, so that
    ``teleop compare A B | head`` ends quietly (not set by ``main`` itself: a caller in the
    same process, e.g. a test runner, keeps its own)."""
    import signal
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    return main()


def main(argv=None) -> int:
    p = build_parser()
    args, extra = p.parse_known_args(argv)
    if extra and args.cmd == "tap" and not any(e.startswith("-") for e in extra):
        args.keys += extra           # `teleop tap RUN --count 5 KEY`: keys after options
    elif extra:
        p.error(f"unrecognized arguments: {' '.join(extra)}")
    from common.config import ScenarioError
    try:
        return args.fn(args)
    except (ScenarioError, FileNotFoundError, ValueError) as e:
        print(f"teleop {args.cmd}: error: {e}", file=sys.stderr)
        return 2


def build_parser() -> argparse.ArgumentParser:
    """The ``teleop`` parser with every subcommand (``main`` parses with it)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        ver = version("teleop-emulator")
    except PackageNotFoundError:
        ver = "unknown (not installed)"
    p = argparse.ArgumentParser(prog="teleop", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"teleop-emulator {ver}")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sim", help="in-process reference run of a scenario")
    s.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    s.add_argument("--out", help="run directory (default runs/<name>-reference)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--ticks", type=positive_int, help="shorten the run to this many ticks")
    s.add_argument("--no-figures", action="store_true")
    s.add_argument("--joint-io", choices=["zenoh", "can", "virtual"], default="zenoh",
                   help="can: quantise the joint I/O as the CAN frames do (the reference of a CAN "
                        "run); virtual: send it as those frames over python-can's in-process bus")
    s.set_defaults(fn=cmd_sim)
    r = sub.add_parser("report", help="metrics.json and figures from a run directory")
    r.add_argument("run_dir")
    r.add_argument("--no-figures", action="store_true")
    r.set_defaults(fn=cmd_report)
    c = sub.add_parser("compare", help="are two runs identical? (ticks, columns, period, values)",
                       description="Identical only with the same ticks, columns and period and every "
                       "value within atol (NaN == NaN); the first line says why not, then the "
                       "signals, worst first.",
                       epilog="exit status: 0 identical (within atol), 1 different, "
                       "2 bad usage or a run that cannot be read")
    c.add_argument("run_a")
    c.add_argument("run_b")
    c.add_argument("--atol", type=_atol, default=0.0,
                   help="absolute tolerance per value, non-negative (default 0: bit for bit)")
    c.add_argument("--window", type=_window, metavar="START:END",
                   help="compare only ticks START <= tick < END (either side optional: defaults to "
                        "the common first / last tick); both runs must have every tick in it")
    c.set_defaults(fn=cmd_compare)
    st = sub.add_parser("start", help="start plant, slave and master (what scripts/start_all.sh runs)",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                        epilog="exit status: the run's verdict: 0 ok, 3 fault, 4 safety_stop, "
                        "5 degraded, 6 host_stall, 130 interrupted; 2 bad scenario or arguments")
    add_run_arguments(st)          # the options the processes share (common.procmain)
    st.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime",
                    help="real time (1 kHz deadlines) or lock-step (deterministic, equals the reference)")
    st.add_argument("--out", help="run directory (default runs/<run-id>)")
    st.add_argument("--run-id", help="run id shared by the three processes (default: time and pid)")
    st.add_argument("--except", dest="except_", action="append", metavar="NAME",
                    help="do not start this process (start it by hand, e.g. in a debugger)")
    st.add_argument("--viewer", action="store_true", help="show the rerun viewer live")
    st.add_argument("--ticks", type=positive_int, help="shorten the run to this many ticks")
    st.add_argument("--keep-awake", choices=["auto", "on", "off"], default="off",
                    help="real time: keep every CPU from halting while the run lasts (one SCHED_IDLE "
                         "spinner per CPU, preempted by everything else); default off; auto = on in a "
                         "virtual machine whose idle CPUs halt (docs/realtime.md)")
    st.add_argument("--sched-fifo", type=int, default=0, metavar="PRIO",
                    help="one SCHED_FIFO priority for all three processes instead of the defaults")
    st.add_argument("--pin", nargs="?", const="plant=0,slave=0,master=1", default=None, metavar="LAYOUT",
                    type=_pin,
                    help="pin each process (and its Zenoh threads) to a CPU; without LAYOUT plant and "
                         "slave share CPU 0 and the master gets CPU 1; LAYOUT names each process, e.g. "
                         "plant=0,slave=1,master=1; off by default (docs/realtime.md)")
    st.add_argument("--no-figures", action="store_true", help="metrics only, no PNG figures")
    st.add_argument("--no-rerun", action="store_true",
                    help="no rerun recording (<process>.rrd, recording.rrd) after the run: a faster wrap-up")
    st.set_defaults(fn=lambda a: __import__("harness.startall", fromlist=["main"]).main(a))
    f = sub.add_parser("faults", help="inject faults (killed processes, bad messages, lost links) and report")
    f.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    f.add_argument("--out", help="output directory (default runs/faults-<time>)")
    f.set_defaults(fn=lambda a: __import__("harness.faults", fromlist=["main"]).main(a))
    nn = sub.add_parser("netns", help="run across two network namespaces joined by a veth pair (root)")
    from .netns import add_arguments, dispatch
    add_arguments(nn)
    nn.set_defaults(fn=dispatch)
    sd = sub.add_parser("study", help="studies (delay: sweep the master<->slave delay; loss: the loss "
                                      "on both master links at one delay; transparency: Z_t against "
                                      "Z_e over frequency; reference runs; boundary: the linearised "
                                      "stability boundary of direct reflection, both forces, no runs)")
    sd.add_argument("what", choices=["delay", "loss", "transparency", "boundary"])
    from .study import add_arguments as study_args
    study_args(sd)
    studies = {"transparency": "harness.transparency", "boundary": "harness.stability"}

    def run_study(a):
        if a.what in studies and a.mode != "reference":
            raise ValueError(f"--mode {a.mode}: only for teleop study delay and loss (the {a.what} "
                             f"study {'runs in one process' if a.what == 'transparency' else 'runs nothing'})")
        if a.what in studies and a.cluster:
            raise ValueError(f"--cluster: only for teleop study delay and loss (not the {a.what} study)")
        return __import__(studies.get(a.what, "harness.study"), fromlist=["main"]).main(a)
    sd.set_defaults(fn=run_study)
    sw = sub.add_parser("sweep", help="scenario keys over values, one reference run per cell (resumable)",
                        description=__import__("harness.sweep", fromlist=["__doc__"]).__doc__,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    from .sweep import add_arguments as sweep_args
    sweep_args(sw)
    sw.set_defaults(fn=lambda a: __import__("harness.sweep", fromlist=["main"]).main(a))
    b = sub.add_parser("bench", help="latency/jitter harness (floors + emulator); "
                       "`bench compute`: per-component cost per tick")
    b.add_argument("what", nargs="?", choices=["compute"], default=None)
    b.add_argument("--quick", action="store_true", help="the short set (under a minute)")
    b.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    b.add_argument("--repeat", type=int, default=3)
    b.add_argument("--out", help="output directory (default runs/bench-<time>); `bench compute`: "
                                 "directory for bench_compute.json")
    b.set_defaults(fn=cmd_bench)
    sk = sub.add_parser("soak", help="N real-time runs of `teleop start` (optionally beside CPU "
                        "burners) tabulated with the bare-loop floor: soak.md, soak.json, soak.png",
                        epilog="exit status: 0 every run's verdict ok, 1 otherwise, 2 bad arguments, "
                        "130 interrupted")
    from .soak import add_arguments as soak_args
    soak_args(sk)
    sk.set_defaults(fn=lambda a: __import__("harness.soak", fromlist=["main"]).main(a))
    tp = sub.add_parser("tap", help="print a live run's messages decoded, or their rates/latencies "
                        "(like ros2 topic echo/hz; docs/wire.md)")
    from .tap import add_arguments as tap_args
    tap_args(tp)
    tp.set_defaults(fn=lambda a: __import__("harness.tap", fromlist=["main"]).main(a))
    return p


if __name__ == "__main__":
    sys.exit(entry())
