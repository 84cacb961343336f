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
* Unix sockets of a default run live in a directory only the OS user who started it can
  enter (:func:`socket_dir`: ``$XDG_RUNTIME_DIR/teleop/<run-id>`` or
  ``<tmp>/teleop-<uid>/<run-id>``, mode 0700, created and checked by :class:`Bus` before it
  listens - a symlink, someone else's directory or one open to others is refused - and
  removed by the last :class:`Bus` to close, and by ``teleop start`` after the run:
  :func:`remove_socket_dir`).  Loopback TCP is reachable by every local user.  Each run
  writes ``endpoints.json`` (:func:`write_endpoints_file`, docs/wire.md).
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
import secrets
import socket
import stat
import tempfile
import time
from typing import Iterable, Mapping, Sequence, Protocol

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
    "run_endpoints",
    "private_root",
    "socket_dir",
    "socket_dir_info",
    "check_private_dir",
    "ensure_private_dir",
    "remove_stale_socket",
    "remove_socket_dir",
    "sweep_stale_socket_dirs",
    "ENDPOINTS_FILE",
    "endpoints_document",
    "write_endpoints_file",
    "read_endpoints_file",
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
_SAFE_RUN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._=@:+-]*")
_SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,18}")
#: bytes a socket directory must leave in ``sun_path`` for ``/<name>.sock`` (a process
#: name of up to 19 bytes; longer names are hashed to ``n-<12 hex>.sock``)
_NAME_ROOM = 1 + 19 + len(".sock")
PRIVATE_SUBDIR = "teleop"


def _h(*parts: str, n: int = 16) -> str:
    return hashlib.blake2b("\0".join(parts).encode(), digest_size=n // 2).hexdigest()


def _fits(directory: str) -> bool:
    return len(os.fsencode(directory)) + _NAME_ROOM <= SUN_PATH_MAX


def _usable_runtime_dir(path: str) -> bool:
    try:
        st = os.stat(path)
    except OSError:
        return False
    return (stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid()
            and not st.st_mode & 0o077 and os.access(path, os.W_OK | os.X_OK))


def private_root() -> tuple[str, str]:
    """``(directory, where from)``: the per-user directory under which the unix sockets of
    default runs live (nothing is created here; see :func:`ensure_private_dir`).

    ``$XDG_RUNTIME_DIR/teleop`` when ``XDG_RUNTIME_DIR`` is set, absolute, a directory of
    this user without group/other access (what systemd-logind provides); otherwise
    ``<tmp>/teleop-<uid>`` with ``<tmp>`` = ``tempfile.gettempdir()``; ``/tmp/teleop-<uid>``
    if that is too long for unix socket paths.
    """
    uid = os.getuid()
    xdg = os.environ.get("XDG_RUNTIME_DIR", "")
    if xdg and os.path.isabs(xdg) and _usable_runtime_dir(xdg):
        root = os.path.join(xdg, PRIVATE_SUBDIR)
        if _fits(os.path.join(root, "h-" + "0" * 16)):
            return root, "XDG_RUNTIME_DIR"
    root = os.path.join(os.path.abspath(tempfile.gettempdir()), f"teleop-{uid}")
    if _fits(os.path.join(root, "h-" + "0" * 16)):
        return root, "temp dir (XDG_RUNTIME_DIR not set or not usable)"
    return f"/tmp/teleop-{uid}", "/tmp (the temp dir's path is too long for unix sockets)"


def socket_dir_info(run_id: str) -> dict:
    """Where run ``run_id``'s default unix sockets go, and why: ``{"dir", "root",
    "root_from", "shortened", "note"}``.  ``dir`` is ``<private root>/<run_id>``, or
    ``<private root>/h-<16 hex of blake2b(run_id)>`` when the run id is not a plain file
    name or the path would not fit the 108-byte ``sun_path`` (``shortened``; ``note`` then
    says so, for the logs)."""
    run_id = str(run_id)
    root, src = private_root()
    d = os.path.join(root, run_id)
    note = ""
    shortened = False
    if not _SAFE_RUN.fullmatch(run_id) or not _fits(d):
        shortened = True
        short = os.path.join(root, "h-" + _h(run_id))
        why = ("not a plain file name" if not _SAFE_RUN.fullmatch(run_id)
               else f"{d}/<name>.sock would exceed the {SUN_PATH_MAX}-byte unix socket path limit")
        note = f"run id {run_id!r}: socket directory shortened to {short} ({why})"
        d = short
    return {"dir": d, "root": root, "root_from": src, "shortened": shortened, "note": note}


def socket_dir(run_id: str) -> str:
    """The private directory of run ``run_id``'s default unix sockets (see :func:`socket_dir_info`)."""
    return socket_dir_info(run_id)["dir"]


def _socket_name(name: str) -> str:
    return f"{name}.sock" if _SAFE_NAME.fullmatch(name) else f"n-{_h(name, n=12)}.sock"


def _private_problem(path: str, st: os.stat_result) -> str:
    if stat.S_ISLNK(st.st_mode):
        return "is a symbolic link"
    if not stat.S_ISDIR(st.st_mode):
        return "is not a directory"
    if st.st_uid != os.getuid():
        return f"is owned by uid {st.st_uid}, not by this user (uid {os.getuid()})"
    if st.st_mode & 0o077:
        return f"is accessible by group/others (mode {stat.S_IMODE(st.st_mode):o})"
    return ""


def check_private_dir(path: str | os.PathLike) -> None:
    """Raise PermissionError unless ``path`` is a real directory (not a symlink) of this
    user with no access for group or others (mode 0700 or stricter)."""
    path = os.fspath(path)
    st = os.lstat(path)
    problem = _private_problem(path, st)
    if problem:
        raise PermissionError(f"socket directory {path} {problem}; refusing to use it "
                              f"(remove it, or set XDG_RUNTIME_DIR to a private directory)")


def ensure_private_dir(path: str | os.PathLike) -> str:
    """Create the socket directory ``path`` and its parent (the private root) with mode 0700
    if missing, and check both (:func:`check_private_dir`): a directory someone else made,
    a symlink or a directory open to group/others is refused, never used or changed.
    Safe when several processes of a run call it at once.  Returns ``path``."""
    path = os.path.abspath(os.fspath(path))
    for d in (os.path.dirname(path), path):
        try:
            os.mkdir(d, 0o700)
        except FileExistsError:
            pass
        else:
            st = os.lstat(d)                    # ours, just made: undo a restrictive umask
            if stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid():
                os.chmod(d, 0o700)
        check_private_dir(d)
    return path


def _managed_dir(path: str) -> bool:
    """True if ``path`` is a socket directory directly under this user's private root."""
    root, _ = private_root()
    return os.path.dirname(os.path.abspath(path)) == root


def default_endpoint(
    run_dir_or_tmp: str | os.PathLike | None,
    run_id: str,
    name: str = "plant",
    *,
    transport: str = "unixsock",
    port: int | None = None,
) -> str:
    """The endpoint process ``name`` of run ``run_id`` listens on.

    ``transport="unixsock"`` (default) and ``run_dir_or_tmp`` None:
    ``unixsock-stream/<socket_dir(run_id)>/<name>.sock`` - a directory private to this OS
    user (mode 0700, see :func:`private_root`, :func:`socket_dir_info`; :class:`Bus` creates
    and checks it before listening).  Every process of the run derives the same path from
    the run id alone.  With a directory ``D``: ``D/teleop-<run_id>-<name>.sock``, the
    caller's directory as given (its permissions are the caller's business); when that does
    not fit ``sun_path`` (107 bytes), ``<private root>/h-<hash>/<name>.sock`` instead.
    ``transport="tcp"``: ``tcp/127.0.0.1:<port>``; without ``port`` one is derived
    deterministically from (run_id, name) in [20000, 30000).  Loopback TCP is reachable by
    every local user (docs/security.md).  ``transport="tls"``: the same address as ``tcp``
    with the ``tls/`` protocol (for :mod:`common.security`'s TLS mode; Zenoh has no TLS over
    unix sockets).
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
    if not run_dir_or_tmp:
        return f"unixsock-stream/{os.path.join(socket_dir(run_id), _socket_name(name))}"
    safe_run, safe_name = _SAFE.sub("_", run_id), _SAFE.sub("_", name)
    base = os.path.abspath(os.fspath(run_dir_or_tmp))
    path = os.path.join(base, f"teleop-{safe_run}-{safe_name}.sock")
    if len(os.fsencode(path)) > SUN_PATH_MAX:
        root, _ = private_root()
        path = os.path.join(root, "h-" + _h(base, run_id), _socket_name(name))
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


def run_endpoints(run_id: str, names: Iterable[str], *, transport: str = "unixsock",
                  secure: str | None = None, overrides: Mapping[str, str] | None = None) -> dict[str, str]:
    """The listen endpoints of a run's processes as ``teleop start`` and the processes
    derive them: :func:`mesh_endpoints` with ``transport`` (``"tls"`` when ``secure`` is
    ``"tls"``), then ``overrides`` (``--endpoint NAME=EP``)."""
    eps = mesh_endpoints(None, run_id, names, transport="tls" if secure == "tls" else transport)
    eps.update(overrides or {})
    return eps


def _probe_socket(path: str) -> str:
    """``"live"`` (something accepts), ``"stale"`` (refused / gone) or ``"unknown"``."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.2)
        probe.connect(path)
    except (ConnectionRefusedError, FileNotFoundError):
        return "stale"
    except OSError:
        return "unknown"
    else:
        return "live"
    finally:
        probe.close()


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
    if _probe_socket(path) == "live":
        # (a wedged listener - timeout - counts as stale, as Zenoh would fail on it anyway)
        raise RuntimeError(f"endpoint {endpoint!r} is in use by a live listener")
    try:
        os.unlink(path)
    except FileNotFoundError:
        return False
    return True


def _clear_socket_dir(d: str, *, strict: bool) -> list[str]:
    """Remove the sockets nobody listens on in ``d`` and their Zenoh ``.lock`` files, then
    ``d`` itself if empty; return what is left.  ``strict``: a socket whose state cannot be
    told (e.g. a stopped listener's full backlog) is kept."""
    check_private_dir(d)
    left = []
    names = sorted(os.listdir(d))
    live = set()
    for n in names:
        p = os.path.join(d, n)
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            continue
        if stat.S_ISSOCK(st.st_mode):
            state = _probe_socket(p)
            if state == "live" or (strict and state == "unknown"):
                live.add(n)
                left.append(p)
                continue
            try:
                os.unlink(p)
            except FileNotFoundError:
                pass
    for n in names:
        p = os.path.join(d, n)
        if n.endswith(".sock.lock") and n[: -len(".lock")] not in live:
            try:
                if stat.S_ISREG(os.lstat(p).st_mode):
                    os.unlink(p)
                    continue
            except FileNotFoundError:
                continue
        if os.path.lexists(p) and p not in left:
            left.append(p)
    if not left:
        try:
            os.rmdir(d)
        except FileNotFoundError:
            pass
        except OSError:
            left = [os.path.join(d, n) for n in os.listdir(d)]
    return left


def remove_socket_dir(run_id: str) -> list[str]:
    """After a run: remove run ``run_id``'s private socket directory - every socket in it
    that nobody listens on, Zenoh's ``.lock`` files, then the directory.  Returns the paths
    left (a live listener's socket, files that are not ours to delete); [] when it is gone
    or never existed.  Raises PermissionError if the directory is not a private one of this
    user (it is then not touched)."""
    d = socket_dir(run_id)
    if not os.path.lexists(d):
        return []
    return _clear_socket_dir(d, strict=False)


def sweep_stale_socket_dirs(min_age_s: float = 600.0) -> list[str]:
    """Remove the socket directories of dead runs under this user's private root (left
    when a whole run was SIGKILLed): directories untouched for ``min_age_s`` in which no
    socket accepts connections.  Returns the directories removed.  Never raises."""
    root, _ = private_root()
    removed = []
    try:
        check_private_dir(root)
        entries = os.listdir(root)
    except OSError:
        return removed
    now = time.time()
    for n in entries:
        d = os.path.join(root, n)
        try:
            st = os.lstat(d)
            if _private_problem(d, st):
                continue
            newest = max([st.st_mtime] + [os.lstat(os.path.join(d, f)).st_mtime for f in os.listdir(d)])
            if now - newest < min_age_s:
                continue
            if not _clear_socket_dir(d, strict=True):
                removed.append(d)
        except OSError:
            continue
    return removed


# --------------------------------------------------------------------------- endpoints.json

ENDPOINTS_FILE = "endpoints.json"
ENDPOINTS_VERSION = 1


def endpoints_document(run_id: str, endpoints: Mapping[str, str], *, transport: str = "unixsock",
                       secure: str | None = None,
                       connects_to: Mapping[str, Sequence[str]] | None = None) -> dict:
    """The content of a run's ``endpoints.json`` (docs/wire.md): per process its Zenoh
    listen endpoints and the processes it connects to, the key prefix, the transport, the
    security mode and the socket directory."""
    run_id = str(run_id)
    names = list(endpoints)
    if connects_to is None:
        if secure == "usrpwd":
            from .security import connect_to as _ct
            targets = {n: _ct(n, "usrpwd") for n in names}
            connects_to = {n: [p for p in (names if t is None else t) if p in names and p != n]
                           for n, t in targets.items()}
        else:
            connects_to = {n: [p for p in names if p != n] for n in names}
    info = socket_dir_info(run_id)
    unix = any(_split_endpoint(e)[0] == "unixsock-stream" for e in endpoints.values())
    return {
        "version": ENDPOINTS_VERSION,
        "run_id": run_id,
        "key_prefix": f"{KEY_ROOT}/{run_id}",
        "transport": "tls" if secure == "tls" else transport,
        "secure": secure or None,
        "socket_dir": info["dir"] if unix else None,
        "socket_dir_note": info["note"] if unix and info["note"] else None,
        "processes": {n: {"listen": [endpoints[n]], "connects_to": list(connects_to.get(n, []))}
                      for n in names},
    }


def _same_run(a: Mapping, b: Mapping) -> bool:
    keys = ("version", "run_id", "key_prefix", "transport", "secure", "processes")
    return all(a.get(k) == b.get(k) for k in keys)


def write_endpoints_file(run_dir: str | os.PathLike, doc: Mapping, *, writer: str = "") -> bool:
    """Write ``<run_dir>/endpoints.json`` atomically (a temporary file renamed over it:
    readers never see a partial file) unless it already describes the same run and
    endpoints.  Returns True if written.  Processes that start at once all compute the
    same document, so a concurrent rewrite replaces it by identical content."""
    run_dir = os.fspath(run_dir)
    path = os.path.join(run_dir, ENDPOINTS_FILE)
    try:
        with open(path) as f:
            if _same_run(json.load(f), doc):
                return False
    except (OSError, ValueError):
        pass
    out = dict(doc)
    if writer:
        out["written_by"] = writer
    tmp = os.path.join(run_dir, f".{ENDPOINTS_FILE}.{os.getpid()}.{secrets.token_hex(4)}")
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)
    return True


def read_endpoints_file(path: str | os.PathLike, *, allow_remote: bool = False) -> dict:
    """``endpoints.json`` of a run (``path``: the file or the run directory), checked: its
    version, a run id, and endpoints that stay on this machine (unless ``allow_remote``).
    FileNotFoundError says which file is missing; ValueError what is wrong in it."""
    path = os.fspath(path)
    if os.path.isdir(path) or not path.endswith(".json"):
        path = os.path.join(path, ENDPOINTS_FILE)
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist (it is written by `teleop start` and by "
                                f"each process before it listens)") from None
    except ValueError as e:
        raise ValueError(f"{path} is not JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("version") != ENDPOINTS_VERSION:
        raise ValueError(f"{path}: unknown endpoints.json version "
                         f"{doc.get('version') if isinstance(doc, dict) else '?'}")
    if not isinstance(doc.get("run_id"), str) or not isinstance(doc.get("processes"), dict):
        raise ValueError(f"{path}: no run_id or processes")
    for name, p in doc["processes"].items():
        for ep in p.get("listen", []):
            validate_endpoint(ep, allow_remote=allow_remote)
    return doc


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
    retry_max_ms: int = 1000,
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
    ``retry_max_ms``: the longest pause between two attempts to reach a ``connect``
    endpoint that is not listening yet (100 ms at first, doubling up to this).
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
            "retry": {"period_init_ms": min(100, int(retry_max_ms)),
                      "period_max_ms": int(retry_max_ms), "period_increase_factor": 2},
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

    __slots__ = ("key", "mode", "depth", "poll_ns", "_sub", "_try", "_recv", "closed", "_session", "_waker")

    def __init__(self, key: str, sub: zenoh.Subscriber, mode: str, depth: int, poll_ns: int,
                 session: zenoh.Session | None = None):
        self.key, self.mode, self.depth, self.poll_ns = key, mode, depth, poll_ns
        self._sub = sub
        self._try = sub.try_recv
        self._recv = sub.recv
        self.closed = False
        self._session = session
        self._waker = None

    def wake(self, payload: bytes = b"") -> None:
        """Make a thread blocked in :meth:`recv` (or the next call) return ``payload``: a
        put on the same key that stays inside this session (``Locality.SESSION_LOCAL``:
        no peer ever sees it).  Safe from another thread.  The CAN subscriptions
        (common.canio) have the same method."""
        if self._waker is None:
            if self._session is None:
                raise RuntimeError(f"subscription {self.key}: no session to wake it through")
            self._waker = self._session.declare_publisher(
                self.key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self._waker.put(payload)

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
        for h in (self._sub, self._waker):
            try:
                if h is not None:
                    h.undeclare()
            except Exception:
                pass


class LinkSubscription(Protocol):
    """What the runtime needs of one input link's receiving end (:class:`Subscription`
    here, ``common.canio.CanSubscription`` for CAN)."""

    def recv(self, timeout_s: float | None) -> bytes | None: ...
    def drain(self) -> list[bytes]: ...
    def wake(self, payload: bytes = b"") -> None: ...
    def close(self) -> None: ...


class LinkBus(Protocol):
    """What the runtime needs of a transport for its data links: :class:`Bus` (Zenoh) and
    ``common.canio.CanJointBus`` (the joint I/O as CAN frames) both provide it."""

    def publisher(self, name: str, *, congestion: str = "drop"): ...
    def subscriber(self, name: str, mode: str = "fifo", depth: int | None = None) -> LinkSubscription: ...


class Liveliness:
    """This process's liveliness token and the watch over its peers' (Zenoh liveliness
    under ``<prefix>/alive/<name>``): ``on_change(name, alive)`` is called from Zenoh's
    thread (keep it short) for every peer that appears or goes, also for those alive
    before (history).  :meth:`drop` withdraws the token at once (the peers learn that this
    process stopped); :meth:`close` also ends the watch."""

    def __init__(self, session: zenoh.Session, prefix: str, name: str, on_change):
        _check_chunks("process name", name)
        self._token = session.liveliness().declare_token(f"{prefix}/alive/{name}")

        def handler(sample):
            peer = str(sample.key_expr).rsplit("/", 1)[-1]
            on_change(peer, sample.kind != zenoh.SampleKind.DELETE)

        self._watch = session.liveliness().declare_subscriber(f"{prefix}/alive/*", handler, history=True)

    @staticmethod
    def _undeclare(entity) -> None:
        if entity is not None:
            try:
                entity.undeclare()
            except Exception:
                pass

    def drop(self) -> None:
        self._undeclare(self._token)
        self._token = None

    def close(self) -> None:
        self.drop()
        self._undeclare(self._watch)
        self._watch = None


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
        retry_max_ms: int = 1000,
    ):
        run_id = str(run_id)
        _check_chunks("run_id", run_id)
        if "/" in run_id:
            raise ValueError(f"run_id {run_id!r} must not contain '/'")
        self.run_id = run_id
        self.prefix = f"{KEY_ROOT}/{run_id}"
        full = config_dict(role, endpoints, connect=connect, allow_remote=allow_remote,
                           lowlatency=lowlatency, lease_ms=lease_ms, security=security,
                           retry_max_ms=retry_max_ms)
        #: the configuration without secrets (:func:`redact`); safe to log or record
        self.config = redact(full) if security else full
        self.secure = bool(security)
        self._closed = True
        #: private socket directories this Bus listens in (removed at close when empty)
        self._own_dirs: list[str] = []
        for ep in full["listen"]["endpoints"]:
            proto, path = _split_endpoint(ep)
            if proto == "unixsock-stream" and _managed_dir(os.path.dirname(path)):
                ensure_private_dir(os.path.dirname(path))
                self._own_dirs.append(os.path.dirname(path))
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
        s = Subscription(key, sub, mode, depth, max(1, int(poll_us)) * 1000, self._session)
        self._subs.append(s)
        return s

    # -- liveliness -------------------------------------------------------------------
    def liveliness(self, name: str, on_change) -> Liveliness:
        """Declare this process alive as ``name`` and watch the run's others
        (:class:`Liveliness`)."""
        return Liveliness(self._session, self.prefix, name, on_change)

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
        for d in self._own_dirs:      # the last process of the run removes the directory
            try:
                os.rmdir(d)
            except OSError:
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
