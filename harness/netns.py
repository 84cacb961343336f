"""The real-network run: master in one network namespace, plant + slave in another, joined
by a veth pair, Zenoh over TCP across it (``scripts/netns_run.sh``, docs/netns.md).

    python -m harness.netns [--scenario FILE] [--run-id ID] [--out DIR]
        [--mode lockstep|realtime] [--ticks N] [--rate 10mbit [--burst 32kbit] [--tbf-latency 50ms]]
        [--netem 'delay 10ms 2ms loss 1%'] [--subnet 10.200.0.0/30] [--timeout S] ...

Layout (``N`` = the run id, sanitised; ``H`` = 8 hex digits of its hash)::

    netns tl-N-m                         netns tl-N-s
    master  tcp/10.200.0.1:7447          plant  tcp/10.200.0.2:7448
            veth tlHm 10.200.0.1/30 ==== slave  tcp/10.200.0.2:7449
                                         veth tlHs 10.200.0.2/30

Master <-> plant and master <-> slave traffic crosses the veth pair; plant <-> slave stays
inside ``tl-N-s``.  The veth ends are created directly inside the two namespaces (never in
the caller's namespace) and the addresses exist only there, so nothing leaves them.  The
processes get ``--endpoint`` for all three and ``--allow-remote``: the loopback-only check
of ``common.transport`` is the one relaxation, and only for these addresses.

Channel shaping on the veth (egress of both ends, i.e. both directions):
* ``--rate`` adds a ``tbf`` qdisc (bandwidth limit with its queueing delay);
* ``--netem SPEC`` adds ``tc qdisc ... root netem SPEC`` where the kernel has netem; where it
  does not (``Specified qdisc kind is unknown``) the command stops before starting any
  process, with that reason.  With both, netem is the root and tbf its child.

Everything created is removed at the end, also on failure, Ctrl-C or SIGTERM: the processes
(by PID), the veth pair, the namespaces.  ``--cleanup RUN_ID`` removes what a killed runner
left behind.  Exit status: 0 when all three processes completed, 1 when the run failed,
2 for a bad command line or an environment that cannot do it (not root, no netns, no
netem), 130 when interrupted.
"""
from __future__ import annotations

import argparse
import hashlib
import ipaddress
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

from common.nodes import NAMES

ROOT = Path(__file__).resolve().parent.parent
SIDE = {"master": "m", "plant": "s", "slave": "s"}
#: the links that cross the veth pair (the others stay inside the slave-side namespace)
CROSSING = {"master_command": "master -> slave", "slave_feedback": "slave -> master"}
LOCAL = {"joint_state": "plant -> slave", "joint_command": "slave -> plant"}
DEFAULT_SUBNET = "10.200.0.0/30"
DEFAULT_PORTS = {"master": 7447, "plant": 7448, "slave": 7449}
CMD_TIMEOUT_S = 15.0
NETEM_MISSING_HINT = ("delay, jitter and loss then come from the application-level channel "
                      "emulator ([channel] in the scenario, docs/netns.md)")


class NetnsError(RuntimeError):
    """A namespace/veth/qdisc operation failed; the message names the command and tc/ip's reason."""


# --------------------------------------------------------------------------- commands

def _tool(name: str) -> str:
    path = shutil.which(name) or next((p for p in (f"/usr/sbin/{name}", f"/sbin/{name}")
                                       if os.access(p, os.X_OK)), None)
    if path is None:
        raise NetnsError(f"the '{name}' command (iproute2) is not installed")
    return path


def _run(args: list[str], check: bool = True, timeout: float = CMD_TIMEOUT_S) -> subprocess.CompletedProcess:
    args = [_tool(args[0])] + list(args[1:])
    try:
        r = subprocess.run(args, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise NetnsError(f"`{shlex.join(args)}` did not finish within {timeout:g} s") from None
    if check and r.returncode != 0:
        msg = (r.stderr or r.stdout).strip() or f"exit status {r.returncode}"
        raise NetnsError(f"`{shlex.join(args)}` failed: {msg}")
    return r


def list_netns() -> set[str]:
    r = _run(["ip", "netns", "list"], check=False)
    return {line.split()[0] for line in r.stdout.splitlines() if line.strip()}


def netns_pids(ns: str) -> list[int]:
    """PIDs of the processes in namespace ``ns`` (``ip netns pids``); [] if it does not exist."""
    r = _run(["ip", "netns", "pids", ns], check=False)
    return [int(x) for x in r.stdout.split() if x.isdigit()] if r.returncode == 0 else []


# --------------------------------------------------------------------------- probes

def _scratch_name(tag: str) -> str:
    return f"tl-probe-{tag}-{os.getpid()}-{os.urandom(3).hex()}"


def probe_netns() -> str | None:
    """None when this process may create network namespaces and veth pairs, else the reason."""
    if os.geteuid() != 0:
        return f"not root (euid {os.geteuid()}): network namespaces need CAP_SYS_ADMIN/CAP_NET_ADMIN"
    try:
        _tool("ip")
        _tool("tc")
    except NetnsError as e:
        return str(e)
    ns = _scratch_name("ns")
    try:
        _run(["ip", "netns", "add", ns])
        _run(["ip", "-n", ns, "link", "add", "tlpa", "type", "veth", "peer", "name", "tlpb"])
        return None
    except NetnsError as e:
        return f"cannot create a network namespace with a veth pair: {e}"
    finally:
        _run(["ip", "netns", "del", ns], check=False)


def probe_qdisc(kind: str, params: list[str] | tuple[str, ...] = ()) -> str | None:
    """None when ``tc qdisc add dev <veth> root <kind> <params>`` works here, else tc's message.

    Tried on a veth pair in a scratch namespace that is deleted afterwards.
    """
    why = probe_netns()
    if why:
        return why
    ns = _scratch_name("qd")
    try:
        _run(["ip", "netns", "add", ns])
        _run(["ip", "-n", ns, "link", "add", "tlpa", "type", "veth", "peer", "name", "tlpb"])
        r = _run(["tc", "-n", ns, "qdisc", "add", "dev", "tlpa", "root", kind, *params], check=False)
        if r.returncode != 0:
            return f"tc qdisc add ... {kind}: {(r.stderr or r.stdout).strip()}"
        return None
    except NetnsError as e:
        return str(e)
    finally:
        _run(["ip", "netns", "del", ns], check=False)


def probe_netem() -> str | None:
    """None when the kernel has the netem qdisc, else the reason (here: 'Specified qdisc kind
    is unknown')."""
    return probe_qdisc("netem", ["delay", "1ms"])


# --------------------------------------------------------------------------- the pair

_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


def ns_names(run_id: str) -> tuple[str, str]:
    """(master-side, slave-side) namespace names of run ``run_id``: ``tl-<id>-m``, ``tl-<id>-s``."""
    safe = _SAFE.sub("_", str(run_id))
    if len(safe) > 48:
        safe = safe[:36] + "-" + hashlib.sha1(str(run_id).encode()).hexdigest()[:11]
    return f"tl-{safe}-m", f"tl-{safe}-s"


def veth_names(run_id: str) -> tuple[str, str]:
    h = hashlib.sha1(str(run_id).encode()).hexdigest()[:8]
    return f"tl{h}m", f"tl{h}s"          # 11 characters (IFNAMSIZ allows 15)


def subnet_addresses(subnet: str) -> tuple[str, str, int]:
    """(master-side, slave-side, prefix length): the first two host addresses of ``subnet``,
    which must be a private IPv4 network of at most /30."""
    net = ipaddress.ip_network(subnet, strict=True)
    if net.version != 4 or not net.is_private or net.prefixlen > 30:
        raise ValueError(f"--subnet {subnet!r}: use a private IPv4 network of /30 or larger, "
                         f"e.g. {DEFAULT_SUBNET}")
    hosts = net.hosts()
    return str(next(hosts)), str(next(hosts)), net.prefixlen


@dataclass
class VethPair:
    """Two namespaces joined by a veth pair; :meth:`create` / :meth:`teardown` (idempotent)."""

    run_id: str
    subnet: str = DEFAULT_SUBNET
    ns_m: str = ""
    ns_s: str = ""
    veth_m: str = ""
    veth_s: str = ""
    addr_m: str = ""
    addr_s: str = ""
    prefix: int = 30
    qdiscs: list = field(default_factory=list)
    created: list = field(default_factory=list)

    def __post_init__(self):
        self.ns_m, self.ns_s = ns_names(self.run_id)
        self.veth_m, self.veth_s = veth_names(self.run_id)
        self.addr_m, self.addr_s, self.prefix = subnet_addresses(self.subnet)

    def side(self, which: str) -> tuple[str, str]:
        """(namespace, veth) of side ``m`` or ``s``."""
        return (self.ns_m, self.veth_m) if which == "m" else (self.ns_s, self.veth_s)

    def create(self) -> "VethPair":
        """Create both namespaces, the veth pair inside them, addresses, lo and veths up.
        On failure everything already created is removed and NetnsError raised."""
        existing = list_netns() & {self.ns_m, self.ns_s}
        if existing:
            raise NetnsError(f"namespace(s) {', '.join(sorted(existing))} already exist: another run "
                             f"with run id {self.run_id!r}? (`python -m harness.netns --cleanup "
                             f"{self.run_id}` removes leftovers)")
        try:
            for ns in (self.ns_m, self.ns_s):
                _run(["ip", "netns", "add", ns])
                self.created.append(ns)
            # created directly inside the namespaces: the caller's namespace never sees them
            _run(["ip", "link", "add", self.veth_m, "netns", self.ns_m, "type", "veth",
                  "peer", "name", self.veth_s, "netns", self.ns_s])
            for ns, dev, addr in ((self.ns_m, self.veth_m, self.addr_m), (self.ns_s, self.veth_s, self.addr_s)):
                _run(["ip", "-n", ns, "addr", "add", f"{addr}/{self.prefix}", "dev", dev])
                _run(["ip", "-n", ns, "link", "set", "lo", "up"])
                _run(["ip", "-n", ns, "link", "set", dev, "up"])
        except BaseException:
            self.teardown()
            raise
        return self

    # -- qdiscs ------------------------------------------------------------------------
    def add_qdiscs(self, rate: str | None = None, burst: str = "32kbit", tbf_latency: str = "50ms",
                   netem: str | None = None, sides: str = "ms") -> None:
        """tbf (``rate``) and/or netem (``netem``, the tc parameters) on the egress of the veth
        ends in ``sides`` ("m", "s" or "ms": both directions)."""
        netem_args = shlex.split(netem) if netem else []
        if netem is not None and not netem_args:
            raise ValueError("--netem needs parameters, e.g. 'delay 10ms 2ms loss 1%'")
        tbf_args = ["tbf", "rate", rate, "burst", burst, "latency", tbf_latency] if rate else []
        for which in sides:
            ns, dev = self.side(which)
            base = ["tc", "-n", ns, "qdisc", "add", "dev", dev]
            steps = []
            if netem_args:
                steps.append(base + ["root", "handle", "1:", "netem", *netem_args])
                if tbf_args:
                    steps.append(base + ["parent", "1:1", "handle", "10:", *tbf_args])
            elif tbf_args:
                steps.append(base + ["root", "handle", "1:", *tbf_args])
            for cmd in steps:
                r = _run(cmd, check=False)
                if r.returncode != 0:
                    msg = (r.stderr or r.stdout).strip()
                    if "netem" in cmd and "unknown" in msg.lower():
                        raise NetnsError(f"this kernel has no netem qdisc (`{shlex.join(cmd)}`: {msg}); "
                                         f"{NETEM_MISSING_HINT}")
                    raise NetnsError(f"`{shlex.join(cmd)}` failed: {msg}")
                self.qdiscs.append(shlex.join(cmd))

    def qdisc_stats(self) -> dict[str, str]:
        return {dev: _run(["tc", "-n", ns, "-s", "qdisc", "show", "dev", dev], check=False).stdout.strip()
                for ns, dev in (self.side("m"), self.side("s"))}

    # -- counters ----------------------------------------------------------------------
    def stats(self) -> dict[str, dict[str, int]]:
        """``{veth: {tx_packets, rx_packets, tx_bytes, rx_bytes}}`` read from
        /sys/class/net/<veth>/statistics inside each namespace."""
        out = {}
        for ns, dev in (self.side("m"), self.side("s")):
            keys = ("tx_packets", "rx_packets", "tx_bytes", "rx_bytes")
            paths = [f"/sys/class/net/{dev}/statistics/{k}" for k in keys]
            r = _run(["ip", "netns", "exec", ns, "cat", *paths])
            out[dev] = dict(zip(keys, (int(v) for v in r.stdout.split())))
        return out

    # -- processes ---------------------------------------------------------------------
    def exec_cmd(self, which: str, cmd: list[str]) -> list[str]:
        """``cmd`` run inside the namespace of side ``which`` (``ip netns exec`` execs it: the
        PID of the Popen is the PID of ``cmd``)."""
        return [_tool("ip"), "netns", "exec", self.side(which)[0], *cmd]

    def endpoints(self, ports: dict[str, int] | None = None) -> dict[str, str]:
        ports = {**DEFAULT_PORTS, **(ports or {})}
        addr = {"m": self.addr_m, "s": self.addr_s}
        return {n: f"tcp/{addr[SIDE[n]]}:{int(ports[n])}" for n in NAMES}

    # -- teardown ----------------------------------------------------------------------
    def teardown(self, grace_s: float = 3.0) -> list[str]:
        """Remove everything (idempotent, never raises): processes still inside the two
        namespaces are stopped by PID (SIGTERM, then SIGKILL), the veth pair and the
        namespaces are deleted.  Returns the problems met (empty when all went)."""
        return teardown_names(self.ns_m, self.ns_s, self.veth_m, grace_s)


def teardown_names(ns_m: str, ns_s: str, veth_m: str | None = None, grace_s: float = 3.0) -> list[str]:
    problems = []
    present = list_netns() & {ns_m, ns_s}
    pids = sorted({p for ns in present for p in netns_pids(ns)} - {os.getpid()})
    for sig in (signal.SIGTERM, signal.SIGKILL):
        live = []
        for pid in pids:
            try:
                os.kill(pid, sig)
                live.append(pid)
            except ProcessLookupError:
                pass
        end = time.monotonic() + (grace_s if sig == signal.SIGTERM else 2.0)
        while live and time.monotonic() < end:
            live = [p for p in live if _alive(p)]
            time.sleep(0.05)
        pids = live
        if not pids:
            break
    if pids:
        problems.append(f"processes {pids} did not stop")
    if veth_m and ns_m in present:
        _run(["ip", "-n", ns_m, "link", "del", veth_m], check=False)   # removes both ends
    for ns in (ns_m, ns_s):
        if ns in present:
            r = _run(["ip", "netns", "del", ns], check=False)
            if r.returncode != 0:
                problems.append(f"ip netns del {ns}: {r.stderr.strip()}")
    left = list_netns() & {ns_m, ns_s}
    if left:
        problems.append(f"namespaces still listed: {sorted(left)}")
    return problems


def _alive(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)           # reap our own children
    except ChildProcessError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:                                     # a zombie that is not ours is as good as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def cleanup(run_id: str) -> list[str]:
    """Remove the namespaces (and their processes and veth pair) of run ``run_id``."""
    ns_m, ns_s = ns_names(run_id)
    return teardown_names(ns_m, ns_s, veth_names(run_id)[0])


# --------------------------------------------------------------------------- the run

def process_cmd(name: str, args, run_id: str, out: Path, eps: dict[str, str]) -> list[str]:
    """``teleop start``'s command line of process ``name`` (``startall._cmd``) over TCP on the
    veth pair: ``--allow-remote`` and every process's ``--endpoint``."""
    from .startall import _cmd
    a = SimpleNamespace(**{**vars(args), "transport": "tcp", "viewer": False})
    c = _cmd(name, a, run_id, out, args.peer_timeout, args.join_timeout) + ["--allow-remote"]
    for n in NAMES:
        c += ["--endpoint", f"{n}={eps[n]}"]
    return c


def _stop(procs: dict[str, subprocess.Popen], grace_s: float = 5.0) -> None:
    from common.procutil import stop_groups
    stop_groups(procs.values(), grace_s=grace_s)


def link_latency(out: Path) -> dict[str, dict]:
    """Per link: one-way latency (p50/p99/max in us, same monotonic clock: both namespaces
    share the kernel), whether it crosses the veth, from ``meta_<name>.json``."""
    res = {}
    for name in NAMES:
        f = out / f"meta_{name}.json"
        if not f.exists():
            continue
        for link, v in json.loads(f.read_text())["timing"]["inputs"].items():
            res[link] = {"receiver": name, "crosses_veth": link in CROSSING,
                         "path": CROSSING.get(link) or LOCAL.get(link, "?"),
                         "latency_us": v.get("latency_us"), "received": v.get("received")}
    return res


def run(args) -> int:
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    why = probe_netns()
    if why:
        log(f"netns: cannot run: {why}")
        return 2
    from common import config
    try:
        config.load(args.scenario)
    except config.ScenarioError as e:
        log(f"netns: error: {e}")
        return 2
    run_id = args.run_id or time.strftime("netns-%Y%m%d-%H%M%S") + f"-{os.getpid() % 10000}"
    out = Path(args.out or f"runs/{run_id}").resolve()
    args.scenario = str(Path(args.scenario).resolve())
    try:
        pair = VethPair(run_id, args.subnet)
    except ValueError as e:
        log(f"netns: error: {e}")
        return 2
    eps = pair.endpoints()
    out.mkdir(parents=True, exist_ok=True)
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    info: dict = {"run_id": run_id, "mode": args.mode, "namespaces": {"master": pair.ns_m, "plant": pair.ns_s,
                  "slave": pair.ns_s}, "veth": {pair.veth_m: f"{pair.addr_m}/{pair.prefix} in {pair.ns_m}",
                  pair.veth_s: f"{pair.addr_s}/{pair.prefix} in {pair.ns_s}"}, "endpoints": eps,
                  "qdiscs": [], "rate": args.rate, "netem": args.netem}
    rc, failed, interrupted = 0, None, False
    old = {s: signal.signal(s, _raise_interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        pair.create()
        log(f"netns: {pair.ns_m} ({pair.veth_m} {pair.addr_m}) <-> {pair.ns_s} ({pair.veth_s} {pair.addr_s})")
        if args.rate or args.netem is not None:
            pair.add_qdiscs(args.rate, args.burst, args.tbf_latency, args.netem)
            info["qdiscs"] = pair.qdiscs
            for q in pair.qdiscs:
                log(f"netns: {q}")
        info["veth_stats_before"] = pair.stats()
        for name in NAMES:
            side = SIDE[name]
            cmd = pair.exec_cmd(side, process_cmd(name, args, run_id, out, eps))
            logs[name] = open(out / f"{name}.log", "w")
            procs[name] = subprocess.Popen(cmd, stdout=logs[name], stderr=subprocess.STDOUT, cwd=ROOT,
                                           stdin=subprocess.DEVNULL, start_new_session=True)
            log(f"netns: {name} pid {procs[name].pid} in {pair.side(side)[0]}, listening on {eps[name]}")
        deadline = time.monotonic() + args.timeout if args.timeout else None
        while True:
            for name, p in procs.items():
                code = p.poll()
                if code not in (None, 0) and failed is None:
                    failed = (name, code)
            if failed or all(p.poll() is not None for p in procs.values()):
                break
            if deadline is not None and time.monotonic() > deadline:
                failed = ("runner", f"--timeout {args.timeout:g} s reached")
                break
            time.sleep(0.1)
        _stop(procs)
        info["veth_stats_after"] = pair.stats()
        info["qdisc_stats"] = pair.qdisc_stats()
    except NetnsError as e:
        log(f"netns: error: {e}")
        rc = 2
    except KeyboardInterrupt:
        interrupted = True
        log("netns: interrupted: stopping the processes")
    finally:
        # a second Ctrl-C/SIGTERM must not cut the teardown short (it is bounded: ~10 s)
        old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
        for s in old:
            signal.signal(s, signal.SIG_IGN)
        _stop(procs)
        for f in logs.values():
            f.close()
        problems = pair.teardown()
        for s, h in [*old.items(), (signal.SIGINT, old_int)]:
            signal.signal(s, h)
        info["teardown_problems"] = problems
        for p in problems:
            log(f"netns: teardown: {p}")
        (out / "netns.json").write_text(json.dumps(info, indent=1))
    if rc:
        return rc
    for name, p in procs.items():
        if failed is None and not interrupted and p.returncode not in (0, None):
            failed = (name, p.returncode)
    if interrupted:
        rc = 130
    elif failed:
        name, code = failed
        log(f"netns: process {name!r} failed ({code})")
        lf = out / f"{name}.log"
        if lf.exists():
            for line in lf.read_text(errors="replace").strip().splitlines()[-3:]:
                log(f"  {line}")
        rc = 1
    if procs:
        from .startall import write_run_summary
        write_run_summary(out, args.mode)
        lat = link_latency(out)
        info["link_latency"] = lat
        (out / "netns.json").write_text(json.dumps(info, indent=1))
        if "veth_stats_after" in info:
            for dev, after in info["veth_stats_after"].items():
                before = info["veth_stats_before"][dev]
                print(f"veth {dev}: +{after['tx_packets'] - before['tx_packets']} packets sent, "
                      f"+{after['rx_packets'] - before['rx_packets']} received")
        for link, v in lat.items():
            l = v["latency_us"] or {}
            where = "across the veth" if v["crosses_veth"] else "inside the slave namespace"
            if l.get("p50") is not None:
                print(f"{link:15s} ({v['path']}, {where}): one-way latency p50 {l['p50']:.0f} us, "
                      f"p99 {l['p99']:.0f} us, max {l['max']:.0f} us")
        if not args.no_report and not failed:
            try:
                from . import report
                m = report.report(out, figs=not args.no_figures)
                from .report import print_metrics as _print_metrics
                _print_metrics(m)
            except Exception as e:
                log(f"netns: no report: {e}")
                rc = rc or 1
        print(f"run directory: {out}")
    return rc


def _raise_interrupt(*_):
    raise KeyboardInterrupt()


def add_arguments(p: argparse.ArgumentParser) -> None:
    from common.config import DEFAULT_SCENARIO
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    p.add_argument("--run-id", help="run id (also names the namespaces tl-<id>-m / tl-<id>-s)")
    p.add_argument("--out", help="run directory (default runs/<run-id>)")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--ticks", type=int, help="shorten the run to this many ticks")
    p.add_argument("--rate", help="tbf bandwidth limit on both veth ends, e.g. 10mbit")
    p.add_argument("--burst", default="32kbit", help="tbf burst (default 32kbit)")
    p.add_argument("--tbf-latency", default="50ms", help="tbf queue limit as latency (default 50ms)")
    p.add_argument("--netem", metavar="SPEC", help="tc netem parameters on both veth ends, e.g. "
                   "'delay 10ms 2ms loss 1%%' (needs a kernel with netem; this fails clearly without)")
    p.add_argument("--subnet", default=DEFAULT_SUBNET, help=f"veth subnet (default {DEFAULT_SUBNET})")
    p.add_argument("--peer-timeout", type=float, default=30.0)
    p.add_argument("--join-timeout", type=float, default=60.0)
    p.add_argument("--sched-fifo", type=int, default=0)
    p.add_argument("--timeout", type=float, default=0.0,
                   help="stop the run after this many seconds (0: no limit)")
    p.add_argument("--no-report", action="store_true", help="no metrics.json / figures")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-rerun", action="store_true", help="no rerun recording (as teleop start --no-rerun)")
    p.add_argument("--cleanup", metavar="RUN_ID", help="only remove the namespaces of RUN_ID and exit")
    p.add_argument("--probe", action="store_true",
                   help="only report whether netns, tbf and netem work here and exit")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="scripts/netns_run.sh", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    return dispatch(args)


def dispatch(args) -> int:
    if args.probe:
        ok = True
        for what, why in (("netns + veth", probe_netns()),
                          ("tbf", probe_qdisc("tbf", ["rate", "1mbit", "burst", "32kbit", "latency", "50ms"])),
                          ("netem", probe_netem())):
            print(f"{what:13s} {'ok' if why is None else 'NO: ' + why}")
            ok = ok and why is None
        return 0 if ok else 1
    if args.cleanup:
        problems = cleanup(args.cleanup)
        for pr in problems:
            print(f"netns: cleanup: {pr}", file=sys.stderr)
        return 1 if problems else 0
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
