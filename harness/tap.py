"""``teleop tap RUN_DIR|RUN_ID [KEY ...]``: watch a live run from outside, like ``ros2 topic echo``.

A foreign-style Zenoh session: peer mode, multicast and gossip scouting off, listening
nowhere, connecting only to the endpoints the run published in ``<run dir>/endpoints.json``
(docs/wire.md) - or, given a run id without a run directory, to the endpoints derived from
the run id.  It subscribes to ``teleop/<run-id>/<KEY>`` (default: everything of the run),
decodes every sample with ``common.schema`` and prints it:

* default: one block per message - key, type, tick, sequence number, send time, every
  payload field by name (control messages: their JSON fields);
* ``--rate``: per key, messages per second (every second, and a summary at the end);
* ``--latency``: per key, receive time minus send time (same host, ``CLOCK_MONOTONIC``)
  percentiles.  The receive time is taken when the tap's thread gets the sample from
  Zenoh, so the figures include the tap's own scheduling: an upper bound.

It stops by itself: after ``--count`` messages, after ``--duration`` seconds (default 10;
0: no limit), when the run ends (every process gone), on Ctrl-C; and it fails with a clear
message when ``endpoints.json`` is missing (exit 2) or the run is not live (exit 1).
The subscriber never blocks Zenoh's receive thread (a ring buffer; samples it cannot keep
up with are dropped and show as missing ticks), so a slow terminal cannot stall the run.

``--secure`` runs: the tap authenticates as the run's ``observer`` user (credentials from
``<run dir>/secrets/``, readable only by the OS user who started the run; a fresh Zenoh id,
so that it does not collide with ``teleop start``'s own observer session).  The observer
may only read ``ctl/events`` (hello/start/status/done) and ``status/**``: the data streams
are denied to it by the run's access control, and the tap says so.
"""
from __future__ import annotations

import collections
import math
import os
import sys
import threading
import time
from pathlib import Path

DEFAULT_DURATION_S = 10.0
DEFAULT_WAIT_S = 5.0
OBSERVER_KEYS = ("ctl/events", "status/**")


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN_DIR|RUN_ID",
                   help="a run directory (with endpoints.json) or a run id (runs/<id>/endpoints.json "
                        "if it exists, else the endpoints derived from the id)")
    p.add_argument("keys", nargs="*", metavar="KEY",
                   help="key expressions under teleop/<run-id>/, e.g. plant/joint_state, 'slave/*' "
                        "(default: '**', everything of the run)")
    p.add_argument("--rate", action="store_true", help="print per-key message rates instead of messages")
    p.add_argument("--latency", action="store_true",
                   help="print per-key receive-minus-send latency percentiles instead of messages")
    p.add_argument("--count", type=int, default=0, metavar="N", help="stop after N messages (0: no limit)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
                   help=f"stop after S seconds (default {DEFAULT_DURATION_S:g}; 0: no limit)")
    p.add_argument("--wait", type=float, default=DEFAULT_WAIT_S, metavar="S",
                   help=f"how long to wait for the run's processes to answer (default {DEFAULT_WAIT_S:g} s)")
    p.add_argument("--compact", action="store_true", help="one line per message")
    p.add_argument("--transport", choices=["unixsock", "tcp"], default="unixsock",
                   help="for a run id without endpoints.json: the transport the run uses")
    p.add_argument("--allow-remote", action="store_true",
                   help="accept non-loopback endpoints in endpoints.json (cross-host runs)")


class TapError(Exception):
    def __init__(self, msg: str, status: int):
        super().__init__(msg)
        self.status = status


def resolve(target: str, transport: str = "unixsock", allow_remote: bool = False) -> dict:
    """Where to connect: ``{"run_id", "run_dir", "endpoints" {name: ep}, "secure", "source"}``."""
    from common.nodes import NAMES
    from common.transport import ENDPOINTS_FILE, _check_chunks, read_endpoints_file, run_endpoints
    p = Path(target)
    if p.is_dir() or p.name == ENDPOINTS_FILE:
        run_dir = p if p.is_dir() else p.parent
        try:
            doc = read_endpoints_file(run_dir, allow_remote=allow_remote)
        except FileNotFoundError:
            raise TapError(f"{run_dir / ENDPOINTS_FILE} does not exist: {run_dir} is not the directory of "
                           f"a run started by this version (`teleop start` and each process write it "
                           f"before listening); give the run id instead to use the endpoints derived "
                           f"from it", 2) from None
        except ValueError as e:
            raise TapError(str(e), 2) from None
        source = str(run_dir / ENDPOINTS_FILE)
    else:
        run_id = target
        try:
            _check_chunks("run id", run_id)
        except ValueError as e:
            raise TapError(f"{target!r} is neither a run directory nor a run id ({e})", 2) from None
        run_dir = Path("runs") / run_id
        try:
            doc = read_endpoints_file(run_dir, allow_remote=allow_remote)
            source = str(run_dir / ENDPOINTS_FILE)
        except FileNotFoundError:
            eps = run_endpoints(run_id, NAMES, transport=transport)
            return {"run_id": run_id, "run_dir": None, "endpoints": eps, "secure": None,
                    "source": f"derived from the run id ({transport}; no {run_dir / ENDPOINTS_FILE})"}
        except ValueError as e:
            raise TapError(str(e), 2) from None
    eps = {n: e for n, proc in doc["processes"].items() for e in proc.get("listen", [])[:1]}
    return {"run_id": doc["run_id"], "run_dir": run_dir, "endpoints": eps, "secure": doc.get("secure"),
            "source": source}


def _key_table(run_id: str, run_dir: Path | None = None):
    """{key under the prefix: Codec}: the data streams of common.nodes.LINKS, sized to the
    run's arm when its ``scenario.json`` is there (docs/wire.md), else the paper's."""
    from common.nodes import LINKS
    from common.schema import Codec, message_types, scenario_types
    types = message_types()
    sj = Path(run_dir) / "scenario.json" if run_dir is not None else None
    if sj is not None and sj.exists():
        from common import config
        try:
            types = scenario_types(config.load(sj))
        except config.ScenarioError:
            pass                      # the paper's sizes; a mismatch shows as size rejections
    return {key: Codec(types[mt.name], run_id) for key, mt, _delay in LINKS.values()}


def _fmt(v: float) -> str:
    return repr(float(v))


class _Stats:
    __slots__ = ("n", "win_n", "first_ns", "last_ns", "last_tick", "missing", "reordered",
                 "rejected", "lat_us")

    def __init__(self):
        self.n = self.win_n = 0
        self.first_ns = self.last_ns = 0
        self.last_tick = None
        self.missing = self.reordered = self.rejected = 0
        self.lat_us: list[float] = []


def _percentiles(xs, ps=(50, 90, 99, 99.9)):
    s = sorted(xs)
    out = {}
    for p in ps:
        i = min(len(s) - 1, max(0, int(math.ceil(p / 100 * len(s))) - 1))
        out[p] = s[i]
    return out


class Tap:
    def __init__(self, args, out=sys.stdout, err=sys.stderr):
        self.args, self.out, self.err = args, out, err

    def log(self, msg: str) -> None:
        print(f"tap: {msg}", file=self.err, flush=True)

    # ------------------------------------------------------------------ set-up
    def _open(self, where: dict):
        from common.transport import Bus
        kw = {}
        if where["secure"]:
            from common import security
            d = (where["run_dir"] or Path("runs") / where["run_id"]) / security.SECRETS_DIR
            try:
                sec = security.load(d, where["run_id"])
                kw["security"] = sec.process_config(security.OBSERVER, zid=security.random_zid())
            except FileNotFoundError:
                raise TapError(f"run {where['run_id']} is --secure and {d} has no credentials "
                               f"(the run has ended, or was started elsewhere)", 1) from None
            except (PermissionError, ValueError, KeyError) as e:
                raise TapError(f"run {where['run_id']} is --secure: cannot use its credentials: {e}", 1) from None
        return Bus(where["run_id"], role="connect", endpoints=list(where["endpoints"].values()),
                   allow_remote=self.args.allow_remote, retry_max_ms=100, **kw)

    def _keys(self, where: dict) -> list[str]:
        keys = []
        prefix = f"teleop/{where['run_id']}/"
        for k in self.args.keys or (list(OBSERVER_KEYS) if where["secure"] else ["**"]):
            k = k[len(prefix):] if k.startswith(prefix) else k.strip("/")
            if not k:
                raise TapError("empty key expression", 2)
            keys.append(k)
        if where["secure"]:
            import zenoh
            denied = [k for k in keys if not any(
                zenoh.KeyExpr(prefix + ok).includes(zenoh.KeyExpr(prefix + k)) for ok in OBSERVER_KEYS)]
            if denied:
                self.log(f"run {where['run_id']} is --secure: the observer may read only "
                         f"{', '.join(OBSERVER_KEYS)}; {', '.join(denied)} will be denied by the run's "
                         f"access control (nothing arrives)")
        return keys

    def _not_live(self, where: dict, waited_s: float) -> str:
        from common.transport import _split_endpoint
        missing, denied, present = [], [], []
        for ep in where["endpoints"].values():
            proto, path = _split_endpoint(ep)
            if proto != "unixsock-stream":
                continue
            try:
                os.stat(path)
                present.append(path)
            except PermissionError:
                denied.append(path)
            except FileNotFoundError:
                missing.append(path)
        why = ""
        if denied:
            why = (f": {os.path.dirname(denied[0])} is not accessible to this OS user (uid {os.getuid()}); "
                   f"a default run is private to the user who started it")
        elif missing and not present:
            dirs = sorted({os.path.dirname(p) for p in missing})
            why = (f": no socket files in {', '.join(dirs)} (its processes have not started, or "
                   f"the run has ended)")
        elif missing:
            why = f": missing {', '.join(missing)}"
        return (f"run {where['run_id']} is not live: no process answered within {waited_s:.3g} s "
                f"(endpoints: {where['source']}){why}")

    # ------------------------------------------------------------------ the loop
    def run(self) -> int:
        import zenoh
        from common.schema import DecodeError, decode_control
        a = self.args
        if a.count < 0 or a.duration < 0 or a.wait < 0:
            raise TapError("--count, --duration and --wait must be >= 0", 2)
        if a.latency:
            sys.setswitchinterval(0.0005)     # receive threads get the GIL sooner: fairer times
        where = resolve(a.run, a.transport, a.allow_remote)
        keys = self._keys(where)
        n_proc = len(where["endpoints"])
        self.log(f"run {where['run_id']}: connecting to {n_proc} processes ({where['source']})")
        try:
            bus = self._open(where)
        except ValueError as e:
            raise TapError(str(e), 2) from None
        run_id = where["run_id"]
        prefix = f"teleop/{run_id}/"
        codecs = _key_table(run_id, where["run_dir"])
        q: collections.deque = collections.deque()
        threads, subs = [], []
        stop = threading.Event()
        stats: dict[str, _Stats] = collections.defaultdict(_Stats)
        total = 0
        why = ""
        quiet = a.rate or a.latency     # before the try: a Ctrl-C during set-up reaches the summary

        def pump(sub):
            recv = sub.handler.recv
            now = time.monotonic_ns
            while not stop.is_set():
                try:
                    s = recv()
                except Exception:
                    return
                q.append((str(s.key_expr), s.payload.to_bytes(), now()))

        try:
            for k in keys:
                try:
                    sub = bus.session.declare_subscriber(prefix + k, zenoh.handlers.RingChannel(1 << 16))
                except Exception as e:
                    raise TapError(f"bad key expression {k!r}: {e}", 2) from None
                subs.append(sub)
                t = threading.Thread(target=pump, args=(sub,), daemon=True, name=f"tap-{k}")
                t.start()
                threads.append(t)
            t0 = time.monotonic()
            deadline = t0 + a.duration if a.duration else None
            wait_until = t0 + a.wait
            peers_seen = 0
            peers_n = -1
            gone_since = None
            last_report = time.monotonic()
            out = self.out
            while True:
                now = time.monotonic()
                n = len(bus.session.info.peers_zid())
                if n != peers_n:
                    peers_n = n
                    if n:
                        self.log(f"connected to {n} of {n_proc} processes of run {run_id}")
                    elif peers_seen:
                        self.log("no process connected any more")
                peers_seen = max(peers_seen, n)
                if not peers_seen and now > wait_until:
                    raise TapError(self._not_live(where, now - t0), 1)
                if peers_seen and n == 0:
                    gone_since = gone_since or now
                    if now - gone_since > 0.5 and not q:
                        why = "the run ended (no process left)"
                        break
                else:
                    gone_since = None
                batch = 0
                while q and batch < 5000:
                    full, raw, rx_ns = q.popleft()
                    batch += 1
                    key = full[len(prefix):] if full.startswith(prefix) else full
                    st = stats[key]
                    st.n += 1
                    st.win_n += 1
                    st.last_ns = rx_ns
                    st.first_ns = st.first_ns or rx_ns
                    total += 1
                    codec = codecs.get(key)
                    if codec is not None:
                        try:
                            d = codec.decode(raw)
                        except DecodeError as e:
                            st.rejected += 1
                            if not quiet:
                                out.write(f"key: {key}\nrejected: {e}\n---\n")
                        else:
                            if st.last_tick is not None:
                                if d.tick > st.last_tick + 1:
                                    st.missing += d.tick - st.last_tick - 1
                                elif d.tick <= st.last_tick:
                                    st.reordered += 1
                            st.last_tick = d.tick if st.last_tick is None else max(st.last_tick, d.tick)
                            if a.latency:
                                st.lat_us.append((rx_ns - d.send_ns) / 1e3)
                            if not quiet:
                                self._echo(key, codec.t, d)
                    elif key == "ctl/events" or key.startswith("ctl/"):
                        if not quiet:
                            try:
                                ev = decode_control(raw, run_id)
                            except DecodeError as e:
                                st.rejected += 1
                                out.write(f"key: {key}\nrejected: {e}\n---\n")
                            else:
                                self._echo_control(key, ev)
                    elif not quiet:
                        out.write(f"key: {key}\nbytes: {len(raw)}\nhex: {raw[:64].hex()}"
                                  f"{'...' if len(raw) > 64 else ''}\n---\n")
                    if a.count and total >= a.count:
                        break
                if batch:
                    out.flush()
                if a.count and total >= a.count:
                    why = f"{total} messages"
                    break
                if deadline is not None and now >= deadline:
                    if not peers_seen:
                        raise TapError(self._not_live(where, now - t0), 1)
                    why = f"{a.duration:g} s"
                    break
                if a.rate and now - last_report >= 1.0:
                    self._rate_line(stats, now - last_report)
                    last_report = now
                if not q:
                    time.sleep(0.005)
        except KeyboardInterrupt:
            why = "interrupted"
        finally:
            stop.set()
            for s in subs:
                try:
                    s.undeclare()         # wakes the blocked recv of its thread
                except Exception:
                    pass
            bus.close()
            # a thread still inside Zenoh when the interpreter exits aborts the process
            for t in threads:
                t.join(2.0)
        self.log(f"stopped: {why}; {total} messages")
        if quiet or stats:
            self._summary(stats)
        return 130 if why == "interrupted" else 0

    # ------------------------------------------------------------------ output
    def _echo(self, key, mt, d) -> None:
        if self.args.compact:
            vals = " ".join(f"{f}={v:.9g}" for f, v in zip(mt.fields, d.values))
            self.out.write(f"{key} tick={d.tick} seq={d.seq} {vals}\n")
            return
        lines = [f"key: {key}", f"type: {mt.name}", f"tick: {d.tick}", f"seq: {d.seq}",
                 f"send_ns: {d.send_ns}"]
        lines += [f"{f}: {_fmt(v)}" for f, v in zip(mt.fields, d.values)]
        self.out.write("\n".join(lines) + "\n---\n")

    def _echo_control(self, key, ev: dict) -> None:
        if self.args.compact:
            rest = " ".join(f"{k}={v}" for k, v in ev.items() if k not in ("v", "run"))
            self.out.write(f"{key} {rest}\n")
            return
        lines = [f"key: {key}"] + [f"{k}: {v}" for k, v in ev.items() if k != "run"]
        self.out.write("\n".join(lines) + "\n---\n")

    def _rate_line(self, stats, window_s) -> None:
        parts = [f"{k} {st.win_n / window_s:7.1f}/s" for k, st in sorted(stats.items())]
        for st in stats.values():
            st.win_n = 0
        self.out.write("rate: " + ("  ".join(parts) if parts else "no messages") + "\n")
        self.out.flush()

    def _summary(self, stats) -> None:
        w = self.out
        if not stats:
            w.write("no messages\n")
            w.flush()
            return
        if self.args.rate or not self.args.latency:
            w.write(f"{'key':24s} {'messages':>9s} {'rate/s':>9s} {'missing':>8s} {'reordered':>9s} "
                    f"{'rejected':>8s}\n")
            for k, st in sorted(stats.items()):
                span = (st.last_ns - st.first_ns) / 1e9
                rate = (st.n - 1) / span if span > 0 else float("nan")
                w.write(f"{k:24s} {st.n:9d} {rate:9.1f} {st.missing:8d} {st.reordered:9d} {st.rejected:8d}\n")
        if self.args.latency:
            w.write(f"{'latency [us]':24s} {'n':>7s} {'p50':>8s} {'p90':>8s} {'p99':>8s} {'p99.9':>8s} "
                    f"{'max':>8s}\n")
            for k, st in sorted(stats.items()):
                if not st.lat_us:
                    continue
                p = _percentiles(st.lat_us)
                w.write(f"{k:24s} {len(st.lat_us):7d} {p[50]:8.1f} {p[90]:8.1f} {p[99]:8.1f} "
                        f"{p[99.9]:8.1f} {max(st.lat_us):8.1f}\n")
        w.flush()


def main(args) -> int:
    import signal
    # SIGTERM ends it like Ctrl-C: the summary is printed
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        return Tap(args).run()
    except TapError as e:
        print(f"teleop tap: error: {e}", file=sys.stderr, flush=True)
        return e.status
    except KeyboardInterrupt:             # before the loop (while connecting)
        print("tap: interrupted", file=sys.stderr, flush=True)
        return 130
