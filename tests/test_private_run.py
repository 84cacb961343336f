"""A default run is private to the OS user who started it, and leaves no socket files.

* the socket directory: where it goes (``$XDG_RUNTIME_DIR`` or a per-user temp directory,
  shortened under the 108-byte ``sun_path`` limit), created 0700, and refused when it is a
  symlink, someone else's or open to others;
* a session of another OS user (a throwaway user made with ``useradd``; the child drops to
  it with ``setgid``/``setuid`` after its imports, since the interpreter lives in a
  directory only root can read) can neither connect to a live default run's sockets nor
  receive anything, while a session of the run's own user does;
* after a run, also one in which a process was SIGKILLed, the directory is gone; a run over
  the stale sockets of a dead run of the same id cleans them; old dead directories are
  swept.

Every process started here (and every process whose command line names the test's run id)
is killed by process group in a ``finally``.
"""
from __future__ import annotations

import json
import os
import pwd
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from common import transport as tp
from common.nodes import NAMES
from conftest import ROOT

TELEOP = [sys.executable, "-m", "harness.cli"]


def _run_id(tag):
    return f"pr{tag}{uuid.uuid4().hex[:8]}"


@pytest.fixture
def xdg(monkeypatch):
    """A private XDG_RUNTIME_DIR of this test (short: under /tmp; mkdtemp makes it 0700)."""
    d = Path(tempfile.mkdtemp(prefix="xdg-", dir="/tmp" if os.path.isdir("/tmp") else None))
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(d))
    yield d
    shutil.rmtree(d, ignore_errors=True)


# --------------------------------------------------------------------------- the directory


def test_socket_directory_is_private_and_fits(xdg):
    run = _run_id("a")
    root, src = tp.private_root()
    assert root == str(xdg / "teleop") and src == "XDG_RUNTIME_DIR"
    eps = tp.mesh_endpoints(None, run, NAMES)
    d = tp.socket_dir(run)
    assert d == str(xdg / "teleop" / run)
    for n, ep in eps.items():
        assert ep == f"unixsock-stream/{d}/{n}.sock"
        tp.validate_endpoint(ep)
    assert tp.ensure_private_dir(d) == d
    for p in (root, d):
        st = os.lstat(p)
        assert stat.S_ISDIR(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.getuid()
    # a run id too long for sun_path: a short directory, said so, deterministic
    long_id = "L" * 100
    info = tp.socket_dir_info(long_id)
    assert info["shortened"] and "path limit" in info["note"] and info["dir"] in info["note"]
    assert info["dir"] == tp.socket_dir(long_id) != tp.socket_dir("L" * 99)
    for ep in tp.mesh_endpoints(None, long_id, NAMES + ("observer",)).values():
        assert len(ep.split("/", 1)[1].encode()) <= tp.SUN_PATH_MAX
    # not a plain file name: hashed as well (never a path outside the root)
    for odd in ("..", ".", ".hidden"):
        assert os.path.dirname(tp.socket_dir(odd)) == root
    # endpoints are the same whoever derives them
    assert tp.run_endpoints(run, NAMES) == eps


def test_unusable_xdg_falls_back_to_a_per_user_temp_dir(xdg, monkeypatch):
    os.chmod(xdg, 0o755)                         # not private: not used
    root, src = tp.private_root()
    assert root != str(xdg / "teleop") and root.endswith(f"teleop-{os.getuid()}") and "temp" in src
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert tp.private_root()[0] == root


def test_private_dir_refuses_symlink_foreign_and_open_directories(xdg, tmp_path):
    root = xdg / "teleop"
    tp.ensure_private_dir(root / "ok")
    # a symlink where the run's directory should be
    target = tmp_path / "elsewhere"
    target.mkdir(mode=0o700)
    (root / "link").symlink_to(target)
    with pytest.raises(PermissionError, match="symbolic link"):
        tp.ensure_private_dir(root / "link")
    # a directory open to others
    (root / "open").mkdir()
    os.chmod(root / "open", 0o755)
    with pytest.raises(PermissionError, match="group/others"):
        tp.ensure_private_dir(root / "open")
    assert stat.S_IMODE(os.stat(root / "open").st_mode) == 0o755     # not changed
    # a regular file
    (root / "file").write_text("x")
    with pytest.raises(PermissionError, match="not a directory"):
        tp.ensure_private_dir(root / "file")
    # the root itself open to others
    os.chmod(root, 0o711)
    with pytest.raises(PermissionError, match="group/others"):
        tp.ensure_private_dir(root / "ok")
    os.chmod(root, 0o700)
    if os.geteuid() == 0:                          # someone else's directory
        (root / "theirs").mkdir(mode=0o700)
        os.chown(root / "theirs", 65534, 65534)
        with pytest.raises(PermissionError, match="owned by uid 65534"):
            tp.ensure_private_dir(root / "theirs")
    # and a Bus refuses to listen there
    with pytest.raises(PermissionError):
        tp.Bus("x", role="listen", endpoints=[f"unixsock-stream/{root / 'open' / 'plant.sock'}"])


def _stale_socket(path: str) -> None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)
    s.close()                                   # bound, nobody listening: what a SIGKILL leaves
    Path(path + ".lock").write_text("")


def test_remove_and_sweep_keep_live_sockets(xdg):
    run = _run_id("r")
    d = tp.ensure_private_dir(tp.socket_dir(run))
    _stale_socket(os.path.join(d, "plant.sock"))
    live = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    live.bind(os.path.join(d, "slave.sock"))
    live.listen(1)
    try:
        left = tp.remove_socket_dir(run)
        assert left == [os.path.join(d, "slave.sock")]
        assert not os.path.exists(os.path.join(d, "plant.sock.lock"))
    finally:
        live.close()
    assert tp.remove_socket_dir(run) == [] and not os.path.exists(d)
    assert tp.remove_socket_dir(run) == []               # nothing there: fine
    # sweep: an old dead run goes, a fresh one and a live one stay
    old, fresh, busy = (tp.ensure_private_dir(tp.socket_dir(_run_id(t))) for t in "ofb")
    for x in (old, fresh, busy):
        _stale_socket(os.path.join(x, "plant.sock"))
    lis = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    os.unlink(os.path.join(busy, "plant.sock"))
    lis.bind(os.path.join(busy, "plant.sock"))
    lis.listen(1)
    try:
        t = time.time() - 3600
        for x in (old, busy):
            for f in os.listdir(x):
                os.utime(os.path.join(x, f), (t, t))
            os.utime(x, (t, t))
        assert tp.sweep_stale_socket_dirs(600) == [old]
        assert not os.path.exists(old) and os.path.exists(fresh) and os.path.exists(busy)
    finally:
        lis.close()


# --------------------------------------------------------------------------- live runs


def _pids_of_run(run_id: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if run_id.encode() in cmd:
            pids.append(int(d.name))
    return pids


def _killpg(pid):
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


@pytest.fixture
def cleanup():
    procs, run_ids = [], []
    yield procs, run_ids
    for p in procs:
        if p.poll() is None:
            _killpg(p.pid)
    for rid in run_ids:
        for pid in _pids_of_run(rid):
            _killpg(pid)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            pass
    for rid in run_ids:                         # whatever a failed test left
        try:
            tp.remove_socket_dir(rid)
        except OSError:
            pass


def _start(procs, run_ids, run_id, out: Path, ticks: int, env=None) -> subprocess.Popen:
    run_ids.append(run_id)
    log = open(out.parent / f"start-{run_id}.log", "w")
    p = subprocess.Popen(TELEOP + ["start", "--mode", "lockstep", "--ticks", str(ticks), "--run-id", run_id,
                                   "--out", str(out), "--no-figures", "--no-rerun"],
                         stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT,
                         start_new_session=True, env=env)
    log.close()
    procs.append(p)
    return p


def _log(out: Path, run_id: str) -> str:
    return (out.parent / f"start-{run_id}.log").read_text()


FOREIGN = textwrap.dedent(r'''
    import errno, json, os, socket, sys, threading, time
    import zenoh
    uid, gid = int(sys.argv[1]), int(sys.argv[2])
    run_id, sock_dir, eps = sys.argv[3], sys.argv[4], json.loads(sys.argv[5])
    os.setgroups([]); os.setgid(gid); os.setuid(uid)
    assert (os.getuid(), os.geteuid(), os.getgid()) == (uid, uid, gid)
    cfg = {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
           "listen": {"endpoints": []},
           "connect": {"endpoints": eps, "retry": {"period_init_ms": 100, "period_max_ms": 100,
                                                   "period_increase_factor": 1}},
           "transport": {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}}
    s = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
    got = []
    sub = s.declare_subscriber(f"teleop/{run_id}/**", zenoh.handlers.RingChannel(1 << 16))
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    res = {"uid": os.getuid(), "connect_ok": 0, "errors": {}, "peers_max": 0, "listdir": None}
    print("ready", flush=True)
    end = time.monotonic() + 120
    while not stop.is_set() and time.monotonic() < end:
        for ep in eps:
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                c.connect(ep.split("/", 1)[1])
                res["connect_ok"] += 1
            except OSError as e:
                n = errno.errorcode.get(e.errno, str(e.errno))
                res["errors"][n] = res["errors"].get(n, 0) + 1
            finally:
                c.close()
        try:
            os.listdir(sock_dir)
            res["listdir"] = "ok"
        except OSError as e:
            res["listdir"] = res["listdir"] if res["listdir"] == "ok" else type(e).__name__
        res["peers_max"] = max(res["peers_max"], len(s.info.peers_zid()))
        while sub.try_recv() is not None:
            got.append(1)
        time.sleep(0.02)
    while sub.try_recv() is not None:
        got.append(1)
    res["samples"] = len(got)
    s.close()
    print(json.dumps(res), flush=True)
''')


@pytest.fixture
def other_user():
    if os.geteuid() != 0:
        pytest.skip("needs root to create a throwaway OS user")
    if not (shutil.which("useradd") and shutil.which("userdel")):
        pytest.skip("needs useradd/userdel")
    name = f"tpx{uuid.uuid4().hex[:8]}"
    for _ in range(20):                       # /etc/passwd may be locked by a concurrent useradd
        r = subprocess.run(["useradd", "-M", "-N", "-s", "/usr/sbin/nologin", name],
                           capture_output=True, text=True)
        if r.returncode == 0:
            break
        time.sleep(0.5)
    else:
        pytest.skip(f"useradd failed: {r.stderr.strip()}")
    try:
        pw = pwd.getpwnam(name)
        assert pw.pw_uid != 0
        yield pw
    finally:
        for _ in range(20):
            if subprocess.run(["userdel", name], capture_output=True).returncode in (0, 6):
                break
            time.sleep(0.5)


def test_another_os_user_cannot_reach_a_default_run(other_user, cleanup, tmp_path, monkeypatch):
    """The issue's case: a session of another user connected to a default run and received
    every stream.  Now its connections are refused (EACCES) and it receives nothing, while a
    session of the run's own user receives the run; afterwards no socket directory is left."""
    procs, run_ids = cleanup
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)     # the plain default
    run_id = _run_id("u")
    eps = tp.run_endpoints(run_id, NAMES)
    d = tp.socket_dir(run_id)
    foreign = subprocess.Popen([sys.executable, "-c", FOREIGN, str(other_user.pw_uid), str(other_user.pw_gid),
                                run_id, d, json.dumps(list(eps.values()))],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, cwd="/", start_new_session=True)
    procs.append(foreign)
    assert foreign.stdout.readline().strip() == "ready", foreign.stderr.read()
    own = tp.Bus(run_id, role="connect", endpoints=list(eps.values()), retry_max_ms=100)
    try:
        import zenoh
        mine = own.session.declare_subscriber(f"teleop/{run_id}/**", zenoh.handlers.RingChannel(1 << 16))
        out = tmp_path / "run"
        env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"}
        # 800 ticks: four streams a tick, well over the 1000 samples asserted below, and the
        # foreign session tries its connections all the while the sockets exist
        p = _start(procs, run_ids, run_id, out, 800, env=env)
        p.wait(180)                # (its verdict is not the point here: who could listen is)
        received = 0
        while mine.try_recv() is not None:
            received += 1
    finally:
        own.close()
    res_text, err = foreign.communicate("stop\n", timeout=60)
    res = json.loads(res_text.strip().splitlines()[-1])
    assert res["uid"] == other_user.pw_uid
    assert received > 1000, ("the run's own user should have received the run", _log(out, run_id))
    assert res["connect_ok"] == 0 and res["peers_max"] == 0 and res["samples"] == 0, res
    assert res["errors"].get("EACCES", 0) > 0, res         # it tried while the sockets existed
    assert res["listdir"] == "PermissionError", res
    doc = json.loads((out / "endpoints.json").read_text())
    assert doc["socket_dir"] == d and os.path.dirname(d) == tp.private_root()[0]
    assert not os.path.exists(d), os.listdir(d)


def test_killed_process_and_stale_sockets_leave_nothing(xdg, cleanup, tmp_path):
    procs, run_ids = cleanup
    run_id = _run_id("k")
    d = tp.socket_dir(run_id)
    assert d.startswith(str(xdg))
    out = tmp_path / "run"
    p = _start(procs, run_ids, run_id, out, 60000)
    # SIGKILL the plant once the three are running (its socket and lock stay behind)
    pid = None
    end = time.monotonic() + 120
    while time.monotonic() < end and pid is None:
        if "running" in _log(out, run_id):
            for line in (out / "plant.log").read_text().splitlines():
                if line.startswith("plant: pid "):
                    pid = int(line.split()[2].rstrip(","))
        time.sleep(0.05)
    assert pid, _log(out, run_id)
    assert os.path.exists(os.path.join(d, "plant.sock"))
    os.kill(pid, signal.SIGKILL)
    assert p.wait(180) != 0
    assert "plant" in _log(out, run_id)
    assert not os.path.exists(d), (os.listdir(d), _log(out, run_id))
    # a dead run of the same id (teleop start SIGKILLed too: stale sockets and locks stay)
    tp.ensure_private_dir(d)
    for n in NAMES:
        _stale_socket(os.path.join(d, f"{n}.sock"))
    out2 = tmp_path / "run2"
    p = _start(procs, run_ids, run_id, out2, 100)         # it only has to listen over them
    p.wait(180)
    assert "all three processes ready" in _log(out2, run_id), _log(out2, run_id)   # listened over them
    for n in NAMES:
        assert "Unable to acquire lock" not in (out2 / f"{n}.log").read_text()
    assert not os.path.exists(d)
