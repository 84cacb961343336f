"""A thin Zenoh layer for the emulator's processes: bytes in, bytes out.

Message schemas live elsewhere; this module only moves ``bytes`` between processes on one
machine, under keys ``teleop/<run_id>/<name>``.

Topology (measured with eclipse-zenoh 1.10.2, gossip and multicast scouting disabled)
-----------------------------------------------------------------------------------
Two peers that both *connect* to a third peer's listener do **not** hear each other: a peer
does not route between the peers connected to it, and without gossip they never learn about
(or connect to) each other.  The listener itself hears both.  So "master and slave connect
to the plant" only works for plant<->master and plant<->slave traffic.

The loopback-only topology that works is a full mesh: every process listens on its own unix
socket and connects to every other process's socket (:func:`mesh_endpoints`,
:func:`mesh_config`, :meth:`Bus.mesh`).  Start order does not matter: a connect endpoint
that is not listening yet is retried in the background (``connect.retry`` below), and the
two connections a pair then opens are merged by Zenoh into one session (no duplicates).

Choices, and why
----------------
* ``mode: peer``, ``scouting.multicast.enabled = false``, ``scouting.gossip.enabled =
  false``, explicit ``listen``/``connect`` endpoints; ``listen.endpoints`` is *always*
  written, even when empty: Zenoh's peer default is ``tcp/[::]:0`` (all interfaces).
* ``transport.unicast.lowlatency = true`` with ``qos.enabled = false`` (the two are
  incompatible).  Every process builds its config here, so both ends of every link agree.
  In 1.10.2 a mismatched pair still connects, so agreement is not enforced by Zenoh.
* Publishers are ``express=True`` (no batching) with an explicit congestion control and
  priority.  Default congestion control is **DROP**: a 1 kHz stream of state/commands is
  worthless once stale, and the sending control loop must not wait for a slow receiver.
  ``"block"`` is available for streams that must not lose samples (events, logs).
  Caveat measured on 1.10.2: the lowlatency transport has no tx queue, so congestion
  control has no effect there - ``put`` writes straight to the socket and blocks when the
  socket buffer is full, DROP or BLOCK.  The receiver therefore must never stop draining
  its socket: subscribers here use a ``RingChannel`` (drops the oldest sample, never blocks
  Zenoh's rx thread) unless ``backpressure=True`` is asked for.  A *frozen* receiving
  process (SIGSTOP, debugger) still stalls its senders once the socket buffers fill:
  measured, a flood of 128 B puts blocked after ~280 samples for as long as the receiver
  was stopped (3 s).  ``lowlatency=False`` (qos on, tx queue) restores isolation - the same
  test never blocked a put for more than ~8 ms with DROP - at ~20-40 us more round trip.
* Priority defaults to ``REAL_TIME``; with qos disabled there is a single lane, so it is
  recorded in the message but does not reorder anything.
* Subscribers never run Python callbacks on Zenoh's threads (no GIL on the rx path): data
  goes into Zenoh's Rust channel and is pulled by :meth:`Subscription.try_recv` /
  :meth:`Subscription.recv`.  zenoh-python has no timed ``recv``; ``recv(None)`` blocks in
  Rust (lowest latency), ``recv(timeout_s)`` polls ``try_recv`` with short absolute sleeps
  (``poll_us``, 20 us by default, for the first ms; then 200 us; 1 ms after 10 ms) - never
  a busy loop.  Measured: the timed path costs ~30-70 us more per round trip than
  ``recv(None)``; a Python-callback handler (GIL on Zenoh's thread) was no better.
* Authentication and access control are off by default; ``security=`` (from
  :mod:`common.security`) adds per-process users or certificates and ACL rules to a
  config, and ``Bus.config`` then holds a redacted copy.  See docs/security.md.
"""
from __future__ import annotations

import hashlib
import ipaddress
import json
import os
import re
import socket
import stat
import tempfile
from typing import Iterable, Mapping, Sequence

import zenoh

from .rtclock import monotonic_ns, sleep_until_ns

__all__ = [
    "KEY_ROOT",
    "SUN_PATH_MAX",
    "validate_endpoint",
    "is_loopback_endpoint",
    "config_dict",
    "zenoh_config",
    "mesh_config",
    "default_endpoint",
    "tcp_endpoint",
    "free_tcp_port",
    "mesh_endpoints",
    "remove_stale_socket",
    "redact",
    "Bus",
    "Publication",
    "Subscription",
]

KEY_ROOT = "teleop"
#: ``sizeof(sockaddr_un.sun_path)`` is 108 on Linux, including the terminating NUL.
SUN_PATH_MAX = 107
_UNIX_PROTOS = ("unixsock-stream", "unixpipe")
_HOST_PROTOS = ("tcp", "udp", "tls", "quic", "ws")

# --------------------------------------------------------------------------- endpoints


def _split_endpoint(endpoint: str) -> tuple[str, str]:
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"endpoint {endpoint!r} is not of the form <proto>/<address>")
    proto, address = endpoint.split("/", 1)
    # strip Zenoh's ?metadata and #config suffixes
    address = address.split("#", 1)[0].split("?", 1)[0]
    return proto, address


def _host_of(address: str) -> str:
    if address.startswith("["):
        end = address.find("]")
        if end < 0:
            raise ValueError(f"bad address {address!r}")
        return address[1:end]
    host, sep, _port = address.rpartition(":")
    return host if sep else address


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for unix sockets and for 127.0.0.0/8, ::1 and ``localhost`` host endpoints."""
    try:
        proto, address = _split_endpoint(endpoint)
    except ValueError:
        return False
    if proto in _UNIX_PROTOS:
        return bool(address)
    if proto not in _HOST_PROTOS:
        return False
    try:
        host = _host_of(address)
    except ValueError:
        return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def validate_endpoint(endpoint: str, allow_remote: bool = False) -> str:
    """Return ``endpoint`` if it stays on this machine; raise ValueError naming it if not.

    Loopback means ``unixsock-stream/<path>``, ``unixpipe/<name>``, or a host endpoint
    (tcp, udp, tls, quic, ws) on 127.0.0.0/8, ``[::1]`` or ``localhost``.  Wildcards such as
    ``0.0.0.0`` or ``[::]`` are not loopback.  ``allow_remote=True`` skips the check (the
    form ``<proto>/<address>`` is still required).
    """
    proto, address = _split_endpoint(endpoint)
    if not address:
        raise ValueError(f"endpoint {endpoint!r} has an empty address")
    if proto in _UNIX_PROTOS:
        if proto == "unixsock-stream" and len(os.fsencode(address)) > SUN_PATH_MAX:
            raise ValueError(
                f"endpoint {endpoint!r}: unix socket path is longer than {SUN_PATH_MAX} bytes"
            )
        return endpoint
    if not allow_remote and not is_loopback_endpoint(endpoint):
        raise ValueError(
            f"endpoint {endpoint!r} is not loopback (allowed: unixsock-stream/<path>, "
            f"127.0.0.0/8, [::1], localhost); pass allow_remote=True to permit it"
        )
    return endpoint


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """``tcp/127.0.0.1:<port>`` (IPv6 hosts are bracketed)."""
    port = int(port)
    if not 0 <= port <= 65535:
        raise ValueError(f"bad TCP port {port}")
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"tcp/{host}:{port}"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (racy; for tests and scripts)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


_SAFE = re.compile(r"[^A-Za-z0-9._-]")


def default_endpoint(
    run_dir_or_tmp: str | os.PathLike | None,
    run_id: str,
    name: str = "plant",
    *,
    transport: str = "unixsock",
    port: int | None = None,
) -> str:
    """The endpoint process ``name`` of run ``run_id`` listens on.

    ``transport="unixsock"`` (default): ``unixsock-stream/<dir>/teleop-<run_id>-<name>.sock``
    with ``<dir>`` the run directory, or the temp directory (``/tmp``) when
    ``run_dir_or_tmp`` is None; the run id is in the name either way, so a shared directory
    is safe.  If that path does not fit ``sun_path`` (107 bytes) a short,
    deterministic ``<tmp>/tz-<hash>.sock`` is used instead, so every process computes the
    same path.  ``transport="tcp"``: ``tcp/127.0.0.1:<port>``; without ``port`` one is
    derived deterministically from (run_id, name) in [20000, 30000).  ``transport="tls"``:
    the same address as ``tcp`` with the ``tls/`` protocol (for :mod:`common.security`'s
    TLS mode; Zenoh has no TLS over unix sockets).
    """
    run_id = str(run_id)
    if transport in ("tcp", "tls"):
        if port is None:
            h = hashlib.sha1(f"{run_id}/{name}".encode()).digest()
            port = 20000 + int.from_bytes(h[:4], "big") % 10000
        ep = tcp_endpoint(port)
        return ep if transport == "tcp" else "tls/" + ep.split("/", 1)[1]
    if transport != "unixsock":
        raise ValueError(f"unknown transport {transport!r} (use 'unixsock', 'tcp' or 'tls')")
    safe_run, safe_name = _SAFE.sub("_", run_id), _SAFE.sub("_", name)
    base = os.fspath(run_dir_or_tmp) if run_dir_or_tmp else tempfile.gettempdir()
    base = os.path.abspath(base)
    path = os.path.join(base, f"teleop-{safe_run}-{safe_name}.sock")
    if len(os.fsencode(path)) > SUN_PATH_MAX:
        digest = hashlib.sha1(f"{base}\0{run_id}\0{name}".encode()).hexdigest()[:16]
        path = os.path.join(tempfile.gettempdir(), f"tz-{digest}.sock")
        if len(os.fsencode(path)) > SUN_PATH_MAX:
            path = f"/tmp/tz-{digest}.sock"
    return f"unixsock-stream/{path}"


def mesh_endpoints(
    run_dir_or_tmp: str | os.PathLike | None,
    run_id: str,
    names: Iterable[str],
    *,
    transport: str = "unixsock",
) -> dict[str, str]:
    """``{name: endpoint}`` for a full mesh of processes (see :func:`default_endpoint`)."""
    return {n: default_endpoint(run_dir_or_tmp, run_id, n, transport=transport) for n in names}


def remove_stale_socket(endpoint: str) -> bool:
    """Before listening on a unix socket endpoint, remove a socket file left by a dead process.

    Returns True if a stale file was removed.  Raises FileExistsError if the path is not a
    socket, and RuntimeError if something is still accepting connections on it.  Other
    endpoints are ignored (False).
    """
    proto, path = _split_endpoint(endpoint)
    if proto != "unixsock-stream":
        return False
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if not stat.S_ISSOCK(st.st_mode):
        raise FileExistsError(f"endpoint {endpoint!r}: {path} exists and is not a socket")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.2)
        probe.connect(path)
    except (ConnectionRefusedError, FileNotFoundError):
        pass  # nobody listening: stale
    except OSError:
        pass  # e.g. timeout on a wedged listener; treat as stale like zenoh would fail anyway
    else:
        raise RuntimeError(f"endpoint {endpoint!r} is in use by a live listener")
    finally:
        probe.close()
    try:
        os.unlink(path)
    except FileNotFoundError:
        return False
    return True


# --------------------------------------------------------------------------- configuration


def config_dict(
    role: str,
    endpoints: Sequence[str],
    *,
    connect: Sequence[str] = (),
    allow_remote: bool = False,
    lowlatency: bool = True,
    lease_ms: int | None = None,
    security: Mapping | None = None,
) -> dict:
    """The configuration :func:`zenoh_config` loads, as a plain dict.

    ``role="listen"``: listen on ``endpoints`` and also connect to ``connect`` (a process can
    do both; that is how the mesh is built).  ``role="connect"``: connect to ``endpoints``
    (plus ``connect``) and listen nowhere.

    ``security``: optional configuration additions from :mod:`common.security` (``id``,
    ``transport.auth``, ``transport.link.tls``, ``access_control``), deep-merged into the
    result; they may not touch ``mode``, ``scouting``, ``listen`` or ``connect``.  The
    result then holds a password: record :func:`redact` of it, never the dict itself.
    With TLS settings in ``security`` every endpoint must be ``tls/`` (a non-TLS link
    carries no certificate name, so the access control would deny everything on it).
    """
    if isinstance(endpoints, str):
        endpoints = [endpoints]
    if isinstance(connect, str):
        connect = [connect]
    endpoints, connect = list(endpoints), list(connect)
    if role == "listen":
        listen_eps, connect_eps = endpoints, connect
        if not listen_eps:
            raise ValueError("role 'listen' needs at least one endpoint")
    elif role == "connect":
        listen_eps, connect_eps = [], endpoints + [e for e in connect if e not in endpoints]
        if not connect_eps:
            raise ValueError("role 'connect' needs at least one endpoint")
    else:
        raise ValueError(f"role must be 'listen' or 'connect', got {role!r}")
    for ep in listen_eps + connect_eps:
        validate_endpoint(ep, allow_remote=allow_remote)
    connect_eps = [e for e in connect_eps if e not in listen_eps]
    unicast: dict = {"lowlatency": bool(lowlatency), "qos": {"enabled": not lowlatency}}
    cfg: dict = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": listen_eps},
        "connect": {
            "endpoints": connect_eps,
            # default retry starts at 1 s and backs off to 4 s: too slow for mesh start-up
            "retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2},
        },
        "transport": {"unicast": unicast},
    }
    if lease_ms is not None:
        cfg["transport"]["link"] = {"tx": {"lease": int(lease_ms)}}
    if security:
        bad = sorted(set(security) & {"mode", "scouting", "listen", "connect"})
        if bad:
            raise ValueError(f"security additions may not set {bad}")
        if (security.get("transport") or {}).get("link", {}).get("tls"):
            plain = [e for e in listen_eps + connect_eps if not e.startswith("tls/")]
            if plain:
                raise ValueError(f"TLS security needs tls/ endpoints, got {plain}")
        _deep_merge(cfg, security)
    return cfg


def _deep_merge(dst: dict, src: Mapping) -> dict:
    for k, v in src.items():
        if isinstance(v, Mapping) and isinstance(dst.get(k), dict):
            _deep_merge(dst[k], v)
        else:
            dst[k] = json.loads(json.dumps(v))  # a copy, and JSON-serialisable
    return dst


def redact(cfg: Mapping) -> dict:
    """A copy of a :func:`config_dict` result without secrets (for logs and run metadata):
    the user/password password is ``"***"``; the access control is summarised."""
    out = json.loads(json.dumps(cfg))
    pw = out.get("transport", {}).get("auth", {}).get("usrpwd", {})
    if pw.get("password") is not None:
        pw["password"] = "***"
    if "id" in out:
        out["id"] = "***"
    acl = out.get("access_control")
    if isinstance(acl, dict):
        out["access_control"] = {
            "enabled": acl.get("enabled", False),
            "default_permission": acl.get("default_permission"),
            "rules": len(acl.get("rules", [])),
            "subjects": sorted({s.get("id", "") for s in acl.get("subjects", [])}),
        }
    return out


def zenoh_config(
    role: str,
    endpoints: Sequence[str],
    *,
    connect: Sequence[str] = (),
    allow_remote: bool = False,
    lowlatency: bool = True,
    lease_ms: int | None = None,
    security: Mapping | None = None,
) -> zenoh.Config:
    """A loopback-only peer :class:`zenoh.Config` (JSON5 built from :func:`config_dict`).

    Raises ValueError naming the first endpoint that is not loopback, unless
    ``allow_remote=True``.  Remember that two processes which only *connect* to the same
    listener cannot hear each other; use :func:`mesh_config` for more than two processes.
    """
    cfg = config_dict(role, endpoints, connect=connect, allow_remote=allow_remote,
                      lowlatency=lowlatency, lease_ms=lease_ms, security=security)
    return zenoh.Config.from_json5(json.dumps(cfg))


def mesh_config(own_endpoint: str, peer_endpoints: Iterable[str], **kw) -> zenoh.Config:
    """Listen on ``own_endpoint`` and connect to every one of ``peer_endpoints``."""
    peers = [e for e in peer_endpoints if e != own_endpoint]
    return zenoh_config("listen", [own_endpoint], connect=peers, **kw)


# --------------------------------------------------------------------------- bus

_CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}
_PRIORITY = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-=@:+]+$")


def _check_chunks(what: str, text: str) -> None:
    if not text or any(not _CHUNK.match(c) for c in text.split("/")):
        raise ValueError(
            f"{what} {text!r}: use non-empty '/'-separated chunks of [A-Za-z0-9_.-=@:+]"
        )


class Publication:
    """``pub(payload: bytes)`` publishes one sample.  Returned by :meth:`Bus.publisher`."""

    __slots__ = ("key", "_pub", "_put")

    def __init__(self, key: str, pub: zenoh.Publisher):
        self.key = key
        self._pub = pub
        self._put = pub.put

    def __call__(self, payload: bytes) -> None:
        self._put(payload)

    put = __call__

    @property
    def matching(self) -> bool:
        """True when at least one subscriber (remote or in this session) matches the key."""
        return bool(self._pub.matching_status.matching)

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:
            pass


class Subscription:
    """Samples for one key, pulled by the caller.  Returned by :meth:`Bus.subscriber`.

    ``mode="fifo"``: every sample in arrival order; at most ``depth`` are buffered and, if
    the caller falls further behind, the oldest are dropped (``RingChannel``) - unless the
    subscription was made with ``backpressure=True`` (``FifoChannel``: no loss, but a full
    queue stalls Zenoh's rx thread and, with lowlatency, the remote publishers).
    ``mode="latest"``: :meth:`try_recv`/:meth:`recv` return the newest sample buffered and
    discard older ones.
    """

    __slots__ = ("key", "mode", "depth", "poll_ns", "_sub", "_try", "_recv", "closed")

    def __init__(self, key: str, sub: zenoh.Subscriber, mode: str, depth: int, poll_ns: int):
        self.key, self.mode, self.depth, self.poll_ns = key, mode, depth, poll_ns
        self._sub = sub
        self._try = sub.try_recv
        self._recv = sub.recv
        self.closed = False

    def _newest(self, sample):
        tr = self._try
        while True:
            nxt = tr()
            if nxt is None:
                return sample
            sample = nxt

    def try_recv(self) -> bytes | None:
        """The next sample (fifo) or the newest one (latest), or None; never blocks."""
        if self.closed:
            return None
        s = self._try()
        if s is None:
            return None
        if self.mode == "latest":
            s = self._newest(s)
        return s.payload.to_bytes()

    def recv(self, timeout_s: float | None) -> bytes | None:
        """Like :meth:`try_recv`, waiting up to ``timeout_s`` seconds; None on timeout.

        ``timeout_s=None`` blocks inside Zenoh (fastest wake-up) until a sample arrives or
        the Bus is closed (then None); note that closing only this subscription does *not*
        wake a thread blocked here (zenoh 1.10.2), closing the Bus does.  A finite timeout polls
        ``try_recv`` between absolute sleeps: ``poll_us`` apart during the first
        millisecond, 200 us apart until 10 ms, then 1 ms apart - never a busy loop.
        """
        if self.closed:
            return None
        s = self._try()
        if s is None:
            if timeout_s is None:
                try:
                    s = self._recv()
                except Exception:  # channel closed (session closed or undeclared)
                    return None
            else:
                s = self._poll(timeout_s)
                if s is None:
                    return None
        if self.mode == "latest":
            s = self._newest(s)
        return s.payload.to_bytes()

    def _poll(self, timeout_s: float):
        tr = self._try
        start = monotonic_ns()
        end = start + int(timeout_s * 1e9)
        fast_until = start + 1_000_000
        slow_after = start + 10_000_000
        t = start
        while True:
            if t >= end:
                return tr()
            if t < fast_until:
                step = self.poll_ns
            elif t < slow_after:
                step = 200_000
            else:
                step = 1_000_000
            t = min(t + step, end)
            sleep_until_ns(t)
            s = tr()
            if s is not None:
                return s
            t = monotonic_ns()

    def drain(self) -> list[bytes]:
        """Every sample buffered now, oldest first (also in latest mode)."""
        out = []
        tr = self._try
        while not self.closed and (s := tr()) is not None:
            out.append(s.payload.to_bytes())
        return out

    def close(self) -> None:
        """Undeclare; later calls return None (see :meth:`recv` about blocked threads)."""
        if self.closed:
            return
        self.closed = True
        try:
            self._sub.undeclare()
        except Exception:
            pass


class Bus:
    """One Zenoh session for one process of run ``run_id``; keys are ``teleop/<run_id>/<name>``.

    >>> with Bus("r1", role="listen", endpoints=[default_endpoint(None, "r1")]) as bus:
    ...     pub = bus.publisher("plant/state")
    ...     sub = bus.subscriber("master/cmd", mode="latest")

    Listening unix sockets left over by a dead process are removed before opening
    (:func:`remove_stale_socket`).  For three or more processes use :meth:`Bus.mesh`.
    """

    def __init__(
        self,
        run_id: str,
        *,
        role: str = "connect",
        endpoints: Sequence[str] = (),
        connect: Sequence[str] = (),
        allow_remote: bool = False,
        lowlatency: bool = True,
        lease_ms: int | None = None,
        security: Mapping | None = None,
    ):
        run_id = str(run_id)
        _check_chunks("run_id", run_id)
        if "/" in run_id:
            raise ValueError(f"run_id {run_id!r} must not contain '/'")
        self.run_id = run_id
        self.prefix = f"{KEY_ROOT}/{run_id}"
        full = config_dict(role, endpoints, connect=connect, allow_remote=allow_remote,
                           lowlatency=lowlatency, lease_ms=lease_ms, security=security)
        #: the configuration without secrets (:func:`redact`); safe to log or record
        self.config = redact(full) if security else full
        self.secure = bool(security)
        for ep in full["listen"]["endpoints"]:
            remove_stale_socket(ep)
        self._session = zenoh.open(zenoh.Config.from_json5(json.dumps(full)))
        del full
        self._pubs: dict[str, Publication] = {}
        self._subs: list[Subscription] = []
        self._closed = False

    @classmethod
    def mesh(
        cls,
        run_id: str,
        me: str,
        names: Iterable[str],
        run_dir_or_tmp: str | os.PathLike | None = None,
        *,
        transport: str = "unixsock",
        endpoints: Mapping[str, str] | None = None,
        connect_to: Iterable[str] | None = None,
        **kw,
    ) -> "Bus":
        """Process ``me`` of a full mesh over ``names``: listen on its own endpoint, connect to
        all others (endpoints from :func:`mesh_endpoints` unless given).

        ``connect_to``: connect only to these of ``names`` (default: all others; names not
        in ``names`` are ignored).  The others must
        then connect to ``me``; :mod:`common.security` uses this so that the plant only
        *accepts* connections (user/password authentication identifies the connecting side
        only).  ``security=`` (see :func:`config_dict`) is passed on to :class:`Bus`.
        """
        names = list(names)
        if me not in names:
            names.append(me)
        eps = dict(endpoints) if endpoints is not None else mesh_endpoints(
            run_dir_or_tmp, run_id, names, transport=transport)
        targets = [n for n in names if n != me] if connect_to is None else \
            [n for n in connect_to if n in names and n != me]
        others = [eps[n] for n in targets]
        return cls(run_id, role="listen", endpoints=[eps[me]], connect=others, **kw)

    # -- keys -------------------------------------------------------------------------
    def key(self, name: str) -> str:
        """``teleop/<run_id>/<name>``; ``name`` may have '/' but no wildcards."""
        _check_chunks("key name", name)
        return f"{self.prefix}/{name}"

    @property
    def session(self) -> zenoh.Session:
        return self._session

    # -- publish ----------------------------------------------------------------------
    def publisher(self, name: str, *, congestion: str = "drop",
                  priority: str = "real_time") -> Publication:
        """An express publisher for ``name``; call it with ``bytes``.

        ``congestion``: ``"drop"`` (default, for periodic state/commands: never wait on a
        slow receiver) or ``"block"`` (for samples that must not be lost).  ``priority``:
        one of ``real_time`` (default) ... ``background``.  The same name returns the same
        publisher.
        """
        if name in self._pubs:
            return self._pubs[name]
        try:
            cc = _CONGESTION[congestion]
            prio = _PRIORITY[priority]
        except KeyError as exc:
            raise ValueError(f"unknown congestion/priority {exc.args[0]!r}") from None
        key = self.key(name)
        pub = self._session.declare_publisher(key, express=True, congestion_control=cc,
                                              priority=prio)
        p = Publication(key, pub)
        self._pubs[name] = p
        return p

    def wait_matching(self, name: str, timeout_s: float) -> bool:
        """Wait until a subscriber to ``name`` exists (publisher matching status); True if so.

        Uses (and creates if needed) this Bus's publisher for ``name``.  A subscriber in this
        same session also counts.  Polls every millisecond.
        """
        pub = self.publisher(name)
        end = monotonic_ns() + int(timeout_s * 1e9)
        while True:
            if pub.matching:
                return True
            now = monotonic_ns()
            if now >= end:
                return False
            sleep_until_ns(min(now + 1_000_000, end))

    def wait_peers(self, n: int, timeout_s: float) -> bool:
        """Wait until this session has at least ``n`` connected peers; True if so."""
        end = monotonic_ns() + int(timeout_s * 1e9)
        while True:
            if len(self._session.info.peers_zid()) >= n:
                return True
            now = monotonic_ns()
            if now >= end:
                return False
            sleep_until_ns(min(now + 2_000_000, end))

    # -- subscribe --------------------------------------------------------------------
    def subscriber(self, name: str, mode: str = "fifo", depth: int | None = None, *,
                   backpressure: bool = False, poll_us: int = 20) -> Subscription:
        """A pull subscription to ``name`` (see :class:`Subscription`).

        ``depth`` defaults to 1024 for ``fifo`` and 1 for ``latest``.
        """
        if mode not in ("fifo", "latest"):
            raise ValueError(f"mode must be 'fifo' or 'latest', got {mode!r}")
        if depth is None:
            depth = 1024 if mode == "fifo" else 1
        depth = int(depth)
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        if backpressure and mode == "latest":
            raise ValueError("backpressure=True only makes sense with mode='fifo'")
        handler = (zenoh.handlers.FifoChannel(depth) if backpressure
                   else zenoh.handlers.RingChannel(depth))
        key = self.key(name)
        sub = self._session.declare_subscriber(key, handler)
        s = Subscription(key, sub, mode, depth, max(1, int(poll_us)) * 1000)
        self._subs.append(s)
        return s

    # -- life cycle -------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for p in self._pubs.values():
            p.close()
        for s in self._subs:
            s.close()
        self._pubs.clear()
        self._subs.clear()
        try:
            self._session.close()
        except Exception:
            pass

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # best effort; explicit close() is the rule
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass
