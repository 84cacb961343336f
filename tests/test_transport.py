"""Tests of common.transport (Zenoh 1.10.2 over loopback only).

No assertion on latency: only delivery, order, isolation and configuration facts.
Every child process is killed in a ``finally``; every Bus is closed.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from common import transport as tp
from common.transport import Bus, default_endpoint, zenoh_config
from conftest import ROOT


def _run_id(tag: str) -> str:
    return f"t{tag}{uuid.uuid4().hex[:8]}"


@pytest.fixture
def short_tmp():
    """A short directory for unix sockets (pytest's tmp_path can exceed sun_path)."""
    import shutil
    import tempfile

    d = tempfile.mkdtemp(prefix="tpt-", dir="/tmp" if os.path.isdir("/tmp") else None)
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


# --------------------------------------------------------------------------- validation


def test_loopback_validation_rejects_remote_and_names_it():
    with pytest.raises(ValueError, match="tcp/10.0.0.1:7447"):
        zenoh_config("connect", ["tcp/10.0.0.1:7447"])
    with pytest.raises(ValueError, match="tcp/10.0.0.1:7447"):
        zenoh_config("listen", ["unixsock-stream//tmp/x.sock"], connect=["tcp/10.0.0.1:7447"])
    with pytest.raises(ValueError, match=r"tcp/0\.0\.0\.0:7447"):
        zenoh_config("listen", ["tcp/0.0.0.0:7447"])
    with pytest.raises(ValueError, match=r"\[::\]"):
        zenoh_config("listen", ["tcp/[::]:7447"])
    with pytest.raises(ValueError, match="example.com"):
        tp.validate_endpoint("tcp/example.com:7447")


@pytest.mark.parametrize("ep", [
    "unixsock-stream//tmp/teleop.sock",
    "tcp/127.0.0.1:7447",
    "tcp/127.1.2.3:7447",
    "tcp/[::1]:7447",
    "tcp/localhost:7447",
    "udp/127.0.0.1:7447",
    "tcp/127.0.0.1:7447#iface=lo",
])
def test_loopback_validation_accepts(ep):
    assert tp.validate_endpoint(ep) == ep
    assert tp.is_loopback_endpoint(ep)


def test_allow_remote():
    cfg = tp.config_dict("connect", ["tcp/10.0.0.1:7447"], allow_remote=True)
    assert cfg["connect"]["endpoints"] == ["tcp/10.0.0.1:7447"]
    zenoh_config("connect", ["tcp/10.0.0.1:7447"], allow_remote=True)
    with pytest.raises(ValueError):
        tp.validate_endpoint("no-slash", allow_remote=True)


def test_bad_role_and_empty_endpoints():
    with pytest.raises(ValueError):
        tp.config_dict("router", ["tcp/127.0.0.1:7447"])
    with pytest.raises(ValueError):
        tp.config_dict("listen", [])
    with pytest.raises(ValueError):
        tp.config_dict("connect", [])


# --------------------------------------------------------------------------- config


def _get(cfg, key):
    return json.loads(cfg.get_json(key))


def test_config_disables_multicast_and_gossip():
    ep = "unixsock-stream//tmp/teleop-cfg.sock"
    for role in ("listen", "connect"):
        cfg = zenoh_config(role, [ep])
        assert _get(cfg, "mode") == "peer"
        assert _get(cfg, "scouting/multicast/enabled") is False
        assert _get(cfg, "scouting/gossip/enabled") is False
        assert _get(cfg, "transport/unicast/lowlatency") is True
        assert _get(cfg, "transport/unicast/qos/enabled") is False
    listen = zenoh_config("listen", [ep], connect=["tcp/127.0.0.1:7000"])
    assert _get(listen, "listen/endpoints") == [ep]
    assert _get(listen, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    connect = zenoh_config("connect", [ep])
    # explicit empty list: the peer default would listen on tcp/[::]:0 (all interfaces)
    assert _get(connect, "listen/endpoints") == []
    assert _get(connect, "connect/endpoints") == [ep]


def test_mesh_config_listens_on_own_and_connects_to_others():
    eps = tp.mesh_endpoints(None, "meshcfg", ["plant", "master", "slave"])
    cfg = tp.mesh_config(eps["master"], eps.values())
    assert _get(cfg, "listen/endpoints") == [eps["master"]]
    assert sorted(_get(cfg, "connect/endpoints")) == sorted([eps["plant"], eps["slave"]])


def test_default_endpoint_shapes(short_tmp):
    ep = default_endpoint(short_tmp, "run1")
    assert ep == f"unixsock-stream/{short_tmp}/teleop-run1-plant.sock"
    assert default_endpoint(short_tmp, "run2") != ep
    # no directory: the run's private socket directory (tests/test_private_run.py)
    assert default_endpoint(None, "run1", "slave") == f"unixsock-stream/{tp.socket_dir('run1')}/slave.sock"
    assert os.path.dirname(tp.socket_dir("run1")) == tp.private_root()[0]
    long_dir = "/tmp/" + "d" * 150
    ep2 = default_endpoint(long_dir, "run1", "plant")
    path = ep2.split("/", 1)[1]
    assert len(path.encode()) <= tp.SUN_PATH_MAX
    assert os.path.dirname(os.path.dirname(path)) == tp.private_root()[0]   # private, not /tmp
    assert ep2 == default_endpoint(long_dir, "run1", "plant")  # deterministic
    assert ep2 != default_endpoint(long_dir, "run2", "plant")
    tcp = default_endpoint(None, "run1", transport="tcp", port=7447)
    assert tcp == "tcp/127.0.0.1:7447"
    auto = default_endpoint(None, "run1", transport="tcp")
    assert auto.startswith("tcp/127.0.0.1:") and tp.is_loopback_endpoint(auto)
    for e in (ep, ep2, tcp, auto):
        tp.validate_endpoint(e)


def test_stale_socket_is_removed(short_tmp):
    import socket

    path = os.path.join(short_tmp, "stale.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)
    s.close()  # bound but nobody listening: a stale file
    assert os.path.exists(path)
    assert tp.remove_stale_socket(f"unixsock-stream/{path}") is True
    assert not os.path.exists(path)
    # a regular file is never deleted
    reg = os.path.join(short_tmp, "regular.sock")
    Path(reg).write_text("x")
    with pytest.raises(FileExistsError):
        tp.remove_stale_socket(f"unixsock-stream/{reg}")
    assert os.path.exists(reg)


def test_bus_listens_over_stale_socket(short_tmp):
    import socket

    ep = default_endpoint(short_tmp, "stale")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(ep.split("/", 1)[1])
    s.close()
    with Bus("stale", role="listen", endpoints=[ep]) as a, \
            Bus("stale", role="connect", endpoints=[ep]) as b:
        sub = a.subscriber("x")
        assert b.wait_matching("x", 5.0)
        with pytest.raises(RuntimeError):  # the live listener is not removed
            tp.remove_stale_socket(ep)


def test_bus_makes_and_removes_the_private_socket_dir(monkeypatch):
    import shutil
    import stat
    import tempfile
    xdg = tempfile.mkdtemp(prefix="xdg-", dir="/tmp")
    monkeypatch.setenv("XDG_RUNTIME_DIR", xdg)
    try:
        run = _run_id("pd")
        eps = tp.mesh_endpoints(None, run, ["a", "b"])
        d = tp.socket_dir(run)
        assert d.startswith(xdg) and not os.path.exists(d)
        a = Bus.mesh(run, "a", ["a", "b"], endpoints=eps)
        b = Bus.mesh(run, "b", ["a", "b"], endpoints=eps)
        try:
            st = os.lstat(d)
            assert stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.getuid()
            assert sorted(f for f in os.listdir(d) if f.endswith(".sock")) == ["a.sock", "b.sock"]
            sub = b.subscriber("x")
            assert a.wait_matching("x", 10.0)
            a.publisher("x")(b"hello")
            assert sub.recv(5.0) == b"hello"
            a.close()
            assert os.path.isdir(d)            # b still listens there
        finally:
            a.close()
            b.close()
        assert not os.path.exists(d)           # the last one out removes it
    finally:
        shutil.rmtree(xdg, ignore_errors=True)


def test_endpoints_file_round_trip(tmp_path):
    run = _run_id("ej")
    names = ["plant", "slave", "master"]
    eps = tp.run_endpoints(run, names)
    doc = tp.endpoints_document(run, eps)
    assert tp.write_endpoints_file(tmp_path, doc, writer="test") is True
    got = tp.read_endpoints_file(tmp_path)
    assert got["written_by"] == "test" and got["key_prefix"] == f"teleop/{run}"
    assert {n: p["listen"] for n, p in got["processes"].items()} == {n: [e] for n, e in eps.items()}
    assert got["processes"]["plant"]["connects_to"] == ["slave", "master"]
    assert got["socket_dir"] == tp.socket_dir(run)
    # the same run again: left alone; another transport: replaced (atomically)
    assert tp.write_endpoints_file(tmp_path, doc, writer="plant") is False
    tcp = tp.endpoints_document(run, tp.run_endpoints(run, names, transport="tcp"), transport="tcp")
    assert tp.write_endpoints_file(tmp_path, tcp) is True
    got = tp.read_endpoints_file(tmp_path / tp.ENDPOINTS_FILE)
    assert got["transport"] == "tcp" and got["socket_dir"] is None
    assert [f for f in os.listdir(tmp_path)] == [tp.ENDPOINTS_FILE]        # no temporary left
    # secure user/password: the plant only accepts
    sec = tp.endpoints_document(run, eps, secure="usrpwd")
    assert sec["processes"]["plant"]["connects_to"] == [] and sec["secure"] == "usrpwd"
    assert tp.run_endpoints(run, names, secure="tls")["plant"].startswith("tls/127.0.0.1:")
    # a remote endpoint is refused when read back
    bad = dict(doc, processes={"plant": {"listen": ["tcp/10.1.2.3:7447"], "connects_to": []}})
    tp.write_endpoints_file(tmp_path, bad)
    with pytest.raises(ValueError, match="10.1.2.3"):
        tp.read_endpoints_file(tmp_path)
    assert tp.read_endpoints_file(tmp_path, allow_remote=True)["processes"]["plant"]
    with pytest.raises(FileNotFoundError, match="endpoints.json"):
        tp.read_endpoints_file(tmp_path / "nowhere")


def test_retry_period_is_configurable():
    cfg = tp.config_dict("connect", ["tcp/127.0.0.1:7447"], retry_max_ms=100)
    assert cfg["connect"]["retry"] == {"period_init_ms": 100, "period_max_ms": 100, "period_increase_factor": 2}
    assert tp.config_dict("connect", ["tcp/127.0.0.1:7447"])["connect"]["retry"]["period_max_ms"] == 1000


def test_key_namespacing():
    with Bus("ns1", role="connect", endpoints=["unixsock-stream//tmp/teleop-none.sock"]) as b:
        assert b.key("plant/state") == "teleop/ns1/plant/state"
        for bad in ("", "a/*", "a//b", "**", "a$b", "/a"):
            with pytest.raises(ValueError):
                b.key(bad)
    with pytest.raises(ValueError):
        Bus("a/b", role="connect", endpoints=["unixsock-stream//tmp/teleop-none.sock"])


# --------------------------------------------------------------------------- delivery

CHILD_ECHO = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, sys.argv[1])
    from common.transport import Bus
    run_id, ep, n = sys.argv[2], sys.argv[3], int(sys.argv[4])
    with Bus(run_id, role="connect", endpoints=[ep]) as bus:
        pong = bus.publisher("pong", congestion="block")
        if not bus.wait_matching("pong", 10.0):
            sys.exit(3)
        ping = bus.subscriber("ping", mode="fifo")  # declared last: parent waits on it
        for _ in range(n):
            msg = ping.recv(10.0)
            if msg is None:
                sys.exit(4)
            pong(msg)
        # let the last samples leave before the session closes
        bus.wait_matching("pong", 1.0)
        import time; time.sleep(0.2)
    """
)


def _spawn_echo(run_id: str, ep: str, n: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", CHILD_ECHO, str(ROOT), run_id, ep, str(n)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    try:
        proc.communicate(timeout=5)
    except Exception:
        pass


@pytest.mark.parametrize("kind", ["unixsock", "tcp"])
def test_two_process_round_trip_in_order(short_tmp, kind):
    n = 100
    run_id = _run_id("rt")
    if kind == "unixsock":
        ep = default_endpoint(short_tmp, run_id)
    else:
        ep = default_endpoint(None, run_id, transport="tcp", port=tp.free_tcp_port())
    with Bus(run_id, role="listen", endpoints=[ep]) as bus:
        pongs = bus.subscriber("pong", mode="fifo")
        child = _spawn_echo(run_id, ep, n)
        try:
            assert bus.wait_matching("ping", 15.0), "child subscriber never appeared"
            ping = bus.publisher("ping", congestion="block")
            for i in range(n):
                ping(i.to_bytes(4, "little") + b"payload")
            got = []
            deadline = time.monotonic() + 15.0
            while len(got) < n and time.monotonic() < deadline:
                msg = pongs.recv(1.0)
                if msg is not None:
                    got.append(msg)
            assert [int.from_bytes(m[:4], "little") for m in got] == list(range(n))
            assert all(m[4:] == b"payload" for m in got)
            assert child.wait(timeout=10) == 0
        finally:
            _kill(child)


def test_run_id_isolation(short_tmp):
    """Sessions wired to the same listener but with different run ids never hear each other;
    and a second pair on its own default endpoint is isolated too."""
    r1, r2 = _run_id("a"), _run_id("b")
    ep1 = default_endpoint(short_tmp, r1)
    ep2 = default_endpoint(short_tmp, r2)
    assert ep1 != ep2
    with Bus(r1, role="listen", endpoints=[ep1]) as a1, \
            Bus(r1, role="connect", endpoints=[ep1]) as b1, \
            Bus(r2, role="connect", endpoints=[ep1]) as intruder, \
            Bus(r2, role="listen", endpoints=[ep2]) as a2, \
            Bus(r2, role="connect", endpoints=[ep2]) as b2:
        s1 = a1.subscriber("state")
        s2 = a2.subscriber("state")
        assert b1.wait_matching("state", 5.0)
        assert b2.wait_matching("state", 5.0)
        assert not intruder.wait_matching("state", 0.5)  # r2's key has no r1 subscriber
        for i in range(20):
            b1.publisher("state")(b"r1-%d" % i)
            b2.publisher("state")(b"r2-%d" % i)
            intruder.publisher("state")(b"intruder")
        got1, got2 = [], []
        deadline = time.monotonic() + 5.0
        while (len(got1) < 20 or len(got2) < 20) and time.monotonic() < deadline:
            m = s1.recv(0.05)
            if m is not None:
                got1.append(m)
            m = s2.recv(0.05)
            if m is not None:
                got2.append(m)
        time.sleep(0.1)
        got1 += s1.drain()
        got2 += s2.drain()
        assert got1 == [b"r1-%d" % i for i in range(20)]
        assert got2 == [b"r2-%d" % i for i in range(20)]


def test_latest_mode_keeps_newest_and_timeout(short_tmp):
    run_id = _run_id("l")
    ep = default_endpoint(short_tmp, run_id)
    with Bus(run_id, role="listen", endpoints=[ep]) as a, \
            Bus(run_id, role="connect", endpoints=[ep]) as b:
        latest = a.subscriber("cmd", mode="latest")
        fifo = a.subscriber("cmd", mode="fifo", depth=8)
        pub = b.publisher("cmd")
        assert b.wait_matching("cmd", 5.0)
        for i in range(10):
            pub(bytes([i]))
        deadline = time.monotonic() + 5.0
        seen = []
        while time.monotonic() < deadline:
            m = latest.recv(0.05)
            if m is not None:
                seen.append(m)
                if m == bytes([9]):
                    break
        assert seen and seen[-1] == bytes([9])
        assert latest.try_recv() is None
        assert latest.recv(0.02) is None  # timeout returns None
        time.sleep(0.1)
        buffered = fifo.drain()
        # depth 8 ring: at most 8 kept, the newest ones, in order
        assert 1 <= len(buffered) <= 8
        assert buffered == [bytes([i]) for i in range(10 - len(buffered), 10)]


def test_star_connectors_cannot_hear_each_other_but_mesh_can(short_tmp):
    """Characterises zenoh 1.10.2 with gossip off: two peers connected only to a common
    listener are not routed to each other; the full mesh of Bus.mesh is."""
    run_id = _run_id("s")
    hub = default_endpoint(short_tmp, run_id, "hub")
    with Bus(run_id, role="listen", endpoints=[hub]) as plant, \
            Bus(run_id, role="connect", endpoints=[hub]) as master, \
            Bus(run_id, role="connect", endpoints=[hub]) as slave:
        slave.subscriber("m2s")
        plant_sub = plant.subscriber("p")
        assert master.wait_matching("p", 5.0)  # master <-> plant works
        assert plant_sub is not None
        assert not master.wait_matching("m2s", 1.0)  # master -/-> slave

    run_id = _run_id("m")
    names = ["plant", "master", "slave"]
    buses = [Bus.mesh(run_id, n, names, short_tmp) for n in names]
    try:
        plant, master, slave = buses
        s_sub = slave.subscriber("m2s")
        p_sub = plant.subscriber("m2s")
        assert master.wait_matching("m2s", 10.0)
        # both subscribers must be known before publishing
        assert master.wait_peers(2, 10.0)
        time.sleep(0.2)
        master.publisher("m2s")(b"hello")
        assert s_sub.recv(5.0) == b"hello"
        assert p_sub.recv(5.0) == b"hello"
        assert s_sub.recv(0.2) is None  # no duplicate over the two connections
    finally:
        for b in buses:
            b.close()


def test_close_unblocks_blocking_recv(short_tmp):
    import threading

    run_id = _run_id("c")
    ep = default_endpoint(short_tmp, run_id)
    bus = Bus(run_id, role="listen", endpoints=[ep])
    try:
        sub = bus.subscriber("x")
        other = bus.subscriber("y")
        other.close()
        assert other.try_recv() is None and other.recv(0.01) is None and other.recv(None) is None
        out = []
        th = threading.Thread(target=lambda: out.append(sub.recv(None)), daemon=True)
        th.start()
        time.sleep(0.1)
    finally:
        bus.close()
    th.join(5.0)
    assert not th.is_alive()
    assert out == [None]
    assert bus.closed
    assert not os.path.exists(ep.split("/", 1)[1])  # zenoh removes its socket file
