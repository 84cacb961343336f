"""Authentication and access control (common.security) on real Zenoh 1.10.2 sessions.

Three in-process sessions (plant, slave, master) form the run's mesh over loopback with
per-run credentials; rogue sessions try to publish joint torques on
``teleop/<run>/slave/joint_command``.  The plant-side subscriber must receive every
message of the legitimate slave and none of the rogues'.

No assertion on time.  Negative checks ("never connects", "never arrives") are made after
an in-band barrier where one exists (a liveliness query on the same link is answered only
after the plant has processed everything sent before it on that link); otherwise after a
bounded wait.  Every Bus is closed and every secret deleted (temporary directories).
"""
from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import uuid
from pathlib import Path

import pytest

from common import security
from common.rtclock import monotonic_ns, sleep_until_ns
from common.transport import Bus, free_tcp_port, mesh_endpoints, redact
from conftest import ROOT

N = 40                     # messages per sender
WAIT_S = 10.0              # hang guard for positive waits (never asserted on)
NEGATIVE_WAIT_S = 1.0      # how long a refused session is given to (not) connect
PROCS = list(security.PROCESSES)
HAVE_OPENSSL = shutil.which("openssl") is not None


def _run_id(tag: str) -> str:
    return f"ac{tag}{uuid.uuid4().hex[:8]}"


@pytest.fixture
def short_tmp():
    """A short directory (unix socket paths must fit in 107 bytes); removed afterwards."""
    d = tempfile.mkdtemp(prefix="tac-", dir="/tmp" if os.path.isdir("/tmp") else None)
    try:
        yield Path(d)
    finally:
        shutil.rmtree(d, ignore_errors=True)


class Sessions:
    """Every Bus a test opened; all closed at teardown."""

    def __init__(self):
        self.buses: list[Bus] = []

    def add(self, bus: Bus) -> Bus:
        self.buses.append(bus)
        return bus

    def close(self):
        for b in reversed(self.buses):
            b.close()


@pytest.fixture
def sessions():
    s = Sessions()
    try:
        yield s
    finally:
        s.close()


def _until(cond, timeout_s=WAIT_S, step_ns=2_000_000) -> bool:
    end = monotonic_ns() + int(timeout_s * 1e9)
    while not cond():
        if monotonic_ns() >= end:
            return False
        sleep_until_ns(monotonic_ns() + step_ns)
    return True


def _pause(seconds: float) -> None:
    sleep_until_ns(monotonic_ns() + int(seconds * 1e9))


def _barrier(bus: Bus) -> int:
    """A liveliness query from ``bus`` to its peers; returns when every peer has answered
    (or after 2 s).  Messages sent before it on a link are processed by then."""
    replies = bus.session.liveliness().get(f"{bus.prefix}/alive/**", timeout=2.0)
    return sum(1 for _ in replies)


def _mesh(sessions: Sessions, sec: security.RunSecurity, eps: dict, names=PROCS) -> dict:
    return {n: sessions.add(Bus.mesh(sec.run_id, n, PROCS, endpoints=eps, **sec.mesh_kwargs(n)))
            for n in names}


def _tokens(buses: dict):
    return [b.session.liveliness().declare_token(b.key(f"alive/{n}")) for n, b in buses.items()]


def _payloads(sub) -> list[bytes]:
    return sub.drain()


def _rogue(sessions, sec, eps, target="plant", user="master", *, zid=None, password=None,
           security_cfg=None, authenticated=True) -> Bus:
    """A session that connects to ``target`` only, authenticated as ``user`` (with a fresh
    Zenoh id unless ``zid``), without access control of its own (a rogue ignores policy)."""
    if not authenticated:
        cfg = security_cfg
    else:
        cfg = security_cfg or sec.process_config(user, acl=False,
                                                 zid=zid or security.random_zid())
        if password is not None:
            cfg["transport"]["auth"]["usrpwd"]["password"] = password
    return sessions.add(Bus(sec.run_id, role="connect", endpoints=[eps[target]],
                            security=cfg or None))


def _zid(bus: Bus) -> str:
    return str(bus.session.info.zid())


def _peers(bus: Bus) -> set[str]:
    return {str(z) for z in bus.session.info.peers_zid()}


# --------------------------------------------------------------------------- policy & files


def test_stream_table_matches_the_nodes():
    from common.nodes import LINKS, NAMES, PEERS
    assert tuple(security.PROCESSES) == tuple(NAMES)
    assert {key: PEERS[link] for link, (key, _mt, _a) in LINKS.items()} == \
        {k: owner for k, (owner, _r) in security.STREAMS.items()}


def test_secrets_are_private_and_not_committed(short_tmp):
    run = _run_id("f")
    sec = security.create(run, short_tmp / "run")
    d = sec.directory
    assert d == (short_tmp / "run" / "secrets").resolve()
    assert stat.S_IMODE(os.stat(d).st_mode) == 0o700
    for f in d.iterdir():
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o600, f
    assert (d / ".gitignore").read_text().strip() == "*"
    pws = {u: sec.password(u) for u in security.USERS}
    assert len(set(pws.values())) == len(pws) and all(len(p) >= 24 for p in pws.values())
    manifest = (d / "manifest.json").read_text()
    assert not any(p in manifest for p in pws.values())
    # a Bus records a redacted configuration
    cfg = sec.process_config("plant")
    assert pws["plant"] in json.dumps(cfg)
    red = json.dumps(redact({"transport": cfg["transport"], "id": cfg["id"],
                             "access_control": cfg["access_control"]}))
    assert not any(p in red for p in pws.values()) and cfg["id"] not in red
    # refuses secrets that others can read
    os.chmod(d / "passwords", 0o644)
    with pytest.raises(PermissionError):
        sec.password("plant")
    os.chmod(d / "passwords", 0o600)
    with pytest.raises(FileExistsError):
        security.create(run, short_tmp / "run")
    with pytest.raises(ValueError, match="secrets of run"):
        security.load(d, "another-run")


def test_ensure_is_race_free(short_tmp):
    run, out = _run_id("e"), short_tmp / "run"
    got, errors = [], []

    def one():
        try:
            got.append(security.ensure(run, out))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    ts = [threading.Thread(target=one) for _ in range(6)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors
    assert len({json.dumps(s.manifest(), sort_keys=True) for s in got}) == 1
    assert len({s.password("slave") for s in got}) == 1
    with pytest.raises(ValueError, match="auth"):
        security.ensure(run, out, auth="tls")


def test_acl_shape():
    zids = {u: security.random_zid() for u in security.USERS}
    plant = security.acl_config("r", "plant", zids=zids)
    slave = security.acl_config("r", "slave", zids=zids)
    assert plant["default_permission"] == "deny" and plant["enabled"] is True
    # the plant only accepts: it identifies everybody by user name, never by Zenoh id
    assert not any("zids" in s for s in plant["subjects"])
    assert {s["id"] for s in slave["subjects"] if "zids" in s} == {"plant@zid", "master@zid"}
    puts = {r["id"]: r["key_exprs"] for r in plant["rules"] if r["messages"] == ["put"]
            and r["flows"] == ["ingress"]}
    assert [k for k, v in puts.items() if "teleop/r/slave/joint_command" in v] == ["slave:put"]
    assert [k for k, v in puts.items() if "teleop/r/master/command" in v] == ["master:put"]
    assert "observer:put" not in puts
    tls = security.acl_config("r", "slave", auth="tls")
    assert all(set(s) == {"id", "cert_common_names"} for s in tls["subjects"])


# --------------------------------------------------------------------------- user/password


def _scheme_readers(b):
    """Subscribers of the streams the tests do not read themselves (the non-paper schemes'),
    declared by their readers: each stream then has a matching subscriber."""
    paper = ("plant/joint_state", "slave/joint_command", "master/command", "slave/feedback")
    return [b[r[0]].subscriber(k, depth=16) for k, (_o, r) in security.STREAMS.items() if k not in paper]


def test_rogue_publishers_never_reach_the_plant_usrpwd(short_tmp, sessions):
    run = _run_id("u")
    sec = security.create(run, short_tmp, extra_users=("intruder",))
    eps = mesh_endpoints(short_tmp, run, PROCS)
    b = _mesh(sessions, sec, eps)
    assert all(x.wait_peers(2, WAIT_S) for x in b.values())
    assert all(x.secure and "***" in json.dumps(x.config) for x in b.values())
    tokens = _tokens(b)  # noqa: F841 - kept alive (a dropped token is undeclared)
    cmd = b["plant"].subscriber("slave/joint_command", depth=4096)
    state = b["slave"].subscriber("plant/joint_state", depth=4096)
    mcmd = b["slave"].subscriber("master/command", depth=4096)
    fb = b["master"].subscriber("slave/feedback", depth=4096)
    extra = _scheme_readers(b)  # noqa: F841 - the other schemes' streams are allowed too
    legit = {k: b[o].publisher(k) for k, (o, _r) in security.STREAMS.items()}
    for k in legit:
        assert b[security.STREAMS[k][0]].wait_matching(k, WAIT_S), k

    rogues = {
        # the real master's own session, publishing where it must not
        "master-session": b["master"],
        # master's credentials stolen, a new session
        "stolen-master": _rogue(sessions, sec, eps, user="master"),
        # the observer's credentials
        "stolen-observer": _rogue(sessions, sec, eps, user="observer"),
    }
    seen_plant = {}
    for who, r in rogues.items():
        if who != "master-session":
            assert r.wait_peers(1, WAIT_S), f"{who} should connect (valid credentials)"
        seen_plant[who] = r.wait_matching("slave/joint_command", WAIT_S)
        pub = r.publisher("slave/joint_command")
        for i in range(N):
            pub(f"rogue {who} {i}".encode())
    for i in range(N):
        legit["slave/joint_command"](f"slave {i}".encode())
        legit["plant/joint_state"](f"plant {i}".encode())
        legit["master/command"](f"master {i}".encode())
        legit["slave/feedback"](f"feedback {i}".encode())
    for who, r in rogues.items():
        assert _barrier(r) >= 1, who
    got = []
    assert _until(lambda: (got.extend(_payloads(cmd)), sum(g.startswith(b"slave") for g in got))[1] >= N)
    got += _payloads(cmd)
    assert [g for g in got if g.startswith(b"slave")] == [f"slave {i}".encode() for i in range(N)]
    assert not [g for g in got if g.startswith(b"rogue")], "a rogue joint command reached the plant"
    # the rogues' sessions did see the plant's subscriber: they really sent their samples
    assert all(seen_plant.values()), seen_plant
    # the other three streams flow in their legitimate direction
    for sub, tag in ((state, b"plant"), (mcmd, b"master"), (fb, b"feedback")):
        rx = []
        assert _until(lambda: (rx.extend(sub.drain()), len(rx))[1] >= N), tag
        assert rx == [f"{tag.decode()} {i}".encode() for i in range(N)]


def test_refused_sessions_usrpwd(short_tmp, sessions):
    """Unauthenticated or wrong-password sessions open but never get a link; an
    authenticated user without permissions connects but is told nothing and heard nowhere."""
    run = _run_id("r")
    sec = security.create(run, short_tmp, extra_users=("intruder",))
    eps = mesh_endpoints(short_tmp, run, PROCS)
    b = _mesh(sessions, sec, eps, names=["plant"])
    cmd = b["plant"].subscriber("slave/joint_command", depth=4096)
    token = b["plant"].session.liveliness().declare_token(b["plant"].key("alive/plant"))  # noqa: F841
    unauth = _rogue(sessions, sec, eps, authenticated=False)        # no credentials at all
    wrong = _rogue(sessions, sec, eps, user="slave", password="not-the-password")
    intruder = _rogue(sessions, sec, eps, user="intruder")
    assert intruder.wait_peers(1, WAIT_S)
    assert _zid(intruder) in _peers(b["plant"])
    _pause(NEGATIVE_WAIT_S)             # the refused ones have had time to (fail to) connect
    for r in (unauth, wrong):
        assert not _peers(r)
        assert _zid(r) not in _peers(b["plant"])
    for r in (unauth, wrong, intruder):
        # the plant declares nothing to them: their publisher never matches
        assert not r.publisher("slave/joint_command").matching
        pub = r.publisher("slave/joint_command")
        for i in range(N):
            pub(b"rogue %d" % i)
        assert _barrier(r) == 0        # nothing answers them either
    assert cmd.drain() == []


def test_zid_pinning_plant_is_immune_usrpwd(short_tmp, sessions):
    """A rogue with valid credentials of another user that copies the slave's Zenoh id,
    before the slave is up: the plant (accept-only, user names only) still refuses it."""
    run = _run_id("z")
    sec = security.create(run, short_tmp, extra_users=("intruder",))
    eps = mesh_endpoints(short_tmp, run, PROCS)
    b = _mesh(sessions, sec, eps, names=["plant"])
    cmd = b["plant"].subscriber("slave/joint_command", depth=4096)
    token = b["plant"].session.liveliness().declare_token(b["plant"].key("alive/plant"))  # noqa: F841
    for user in ("intruder", "master"):
        r = _rogue(sessions, sec, eps, user=user, zid=sec.zids["slave"])
        assert r.wait_peers(1, WAIT_S)
        # as "master" it is told of the plant's subscriber, so it really sends
        assert r.wait_matching("slave/joint_command", WAIT_S if user == "master" else 0.2) \
            == (user == "master")
        pub = r.publisher("slave/joint_command")
        for i in range(N):
            pub(b"rogue %d" % i)
        _barrier(r)
        assert cmd.drain() == []
        r.close()


def test_zid_pinning_limitation_on_a_listening_slave_usrpwd(short_tmp, sessions):
    """Documents the usrpwd limitation of zenoh 1.10.2 (docs/security.md): the slave
    identifies the plant by its (unauthenticated) Zenoh id on the link the slave opened;
    an authenticated peer that presents the plant's id while the plant is not connected
    is taken for the plant.  TLS mode has no such hole (next tests)."""
    run = _run_id("l")
    sec = security.create(run, short_tmp)
    eps = mesh_endpoints(short_tmp, run, PROCS)
    b = _mesh(sessions, sec, eps, names=["slave"])        # plant and master not running
    state = b["slave"].subscriber("plant/joint_state", depth=4096)
    r = _rogue(sessions, sec, eps, target="slave", user="observer", zid=sec.zids["plant"])
    assert r.wait_peers(1, WAIT_S)
    assert r.wait_matching("plant/joint_state", WAIT_S)
    pub = r.publisher("plant/joint_state")
    for i in range(N):
        pub(b"fake state %d" % i)
    rx = []
    assert _until(lambda: (rx.extend(state.drain()), len(rx))[1] >= N)


def test_observer_only_reads_events_usrpwd(short_tmp, sessions):
    run = _run_id("o")
    sec = security.create(run, short_tmp)
    eps = mesh_endpoints(short_tmp, run, PROCS + ["observer"])
    b = _mesh(sessions, sec, eps)
    obs = sessions.add(Bus.mesh(run, "observer", PROCS + ["observer"], endpoints=eps,
                                **sec.mesh_kwargs("observer")))
    assert obs.wait_peers(3, WAIT_S)
    ev = obs.subscriber("ctl/events", depth=4096)
    js = obs.subscriber("plant/joint_state", depth=4096)
    plant_ev = b["plant"].subscriber("ctl/events", depth=4096)
    assert b["plant"].wait_matching("ctl/events", WAIT_S)
    assert not b["plant"].wait_matching("plant/joint_state", NEGATIVE_WAIT_S)  # nobody allowed
    assert obs.wait_matching("ctl/events", WAIT_S)        # it sees the processes' subscribers
    for i in range(N):
        b["plant"].publisher("ctl/events")(b"status %d" % i)
        b["plant"].publisher("plant/joint_state")(b"state %d" % i)
        obs.publisher("ctl/events")(b"forged start %d" % i)
    rx = []
    assert _until(lambda: (rx.extend(ev.drain()), len(rx))[1] >= N)
    _barrier(obs)
    _barrier(b["plant"])
    assert js.drain() == []
    assert [m for m in plant_ev.drain() if m.startswith(b"forged")] == []


# --------------------------------------------------------------------------- TLS


def _tls_eps(names) -> dict:
    return {n: f"tls/127.0.0.1:{free_tcp_port()}" for n in names}


@pytest.mark.skipif(not HAVE_OPENSSL, reason="TLS mode needs the openssl command")
def test_rogue_publishers_never_reach_the_plant_tls(short_tmp, sessions):
    run = _run_id("t")
    sec = security.create(run, short_tmp / "a", auth="tls", extra_users=("intruder",))
    other = security.create(run, short_tmp / "b", auth="tls")         # another CA
    assert not (sec.directory / "ca.key").exists()
    for f in sec.directory.iterdir():
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o600, f
    eps = _tls_eps(PROCS)
    b = _mesh(sessions, sec, eps)
    assert all(x.wait_peers(2, WAIT_S) for x in b.values())
    tokens = _tokens(b)  # noqa: F841
    cmd = b["plant"].subscriber("slave/joint_command", depth=4096)
    state = b["slave"].subscriber("plant/joint_state", depth=4096)
    mcmd = b["slave"].subscriber("master/command", depth=4096)
    fb = b["master"].subscriber("slave/feedback", depth=4096)
    extra = _scheme_readers(b)  # noqa: F841
    for k, (o, _r) in security.STREAMS.items():
        assert b[o].wait_matching(k, WAIT_S), k
    rogues = {
        "master-session": b["master"],
        "stolen-master-cert": _rogue(sessions, sec, eps, user="master",
                                     security_cfg=sec.process_config("master", acl=False)),
    }
    for who, r in rogues.items():
        assert r.wait_matching("slave/joint_command", WAIT_S), who
        pub = r.publisher("slave/joint_command")
        for i in range(N):
            pub(f"rogue {who} {i}".encode())
    for i in range(N):
        b["slave"].publisher("slave/joint_command")(f"slave {i}".encode())
        b["plant"].publisher("plant/joint_state")(f"plant {i}".encode())
        b["master"].publisher("master/command")(f"master {i}".encode())
        b["slave"].publisher("slave/feedback")(f"feedback {i}".encode())
    for r in rogues.values():
        assert _barrier(r) >= 1
    got = []
    assert _until(lambda: (got.extend(cmd.drain()), sum(g.startswith(b"slave") for g in got))[1] >= N)
    assert [g for g in got if g.startswith(b"slave")] == [f"slave {i}".encode() for i in range(N)]
    assert not [g for g in got if g.startswith(b"rogue")]
    for sub, tag in ((state, "plant"), (mcmd, "master"), (fb, "feedback")):
        rx = []
        assert _until(lambda: (rx.extend(sub.drain()), len(rx))[1] >= N)
        assert rx == [f"{tag} {i}".encode() for i in range(N)]

    # refused at the TLS handshake: no client certificate; a certificate of another CA
    no_cert = {"transport": {"link": {"tls": {"root_ca_certificate": str(sec.directory / "ca.pem")}}}}
    refused = {
        "no-client-cert": _rogue(sessions, sec, eps, authenticated=False, security_cfg=no_cert),
        "other-ca": _rogue(sessions, sec, eps, authenticated=False,
                           security_cfg=other.process_config("slave", acl=False)),
    }
    intruder = _rogue(sessions, sec, eps, authenticated=False,
                      security_cfg=sec.process_config("intruder", acl=False))
    assert intruder.wait_peers(1, WAIT_S)
    _pause(NEGATIVE_WAIT_S)
    for who, r in refused.items():
        assert not _peers(r), who
        assert _zid(r) not in _peers(b["plant"]), who
    for r in list(refused.values()) + [intruder]:
        assert not r.publisher("slave/joint_command").matching
        pub = r.publisher("slave/joint_command")
        for i in range(N):
            pub(b"rogue %d" % i)
    _barrier(b["slave"])
    assert cmd.drain() == []


def test_tls_security_refuses_plain_endpoints(short_tmp):
    if not HAVE_OPENSSL:
        pytest.skip("needs openssl")
    sec = security.create(_run_id("p"), short_tmp, auth="tls")
    with pytest.raises(ValueError, match="tls/ endpoints"):
        Bus(sec.run_id, role="listen", endpoints=[mesh_endpoints(short_tmp, sec.run_id, ["plant"])["plant"]],
            security=sec.process_config("plant"))


# --------------------------------------------------------------------------- a real run


_DRIVER = r"""
import sys
sys.path.insert(0, {root!r})
import importlib
from common import security, transport
_mesh = transport.Bus.mesh.__func__

def mesh(cls, run_id, me, names, run_dir_or_tmp=None, **kw):
    sec = security.ensure(run_id, {out!r})
    kw.update(sec.mesh_kwargs(me))
    bus = _mesh(cls, run_id, me, names, run_dir_or_tmp, **kw)
    print("secure mesh", me, bus.secure, bus.config["access_control"]["default_permission"],
          file=sys.stderr, flush=True)
    return bus

transport.Bus.mesh = classmethod(mesh)
sys.exit(importlib.import_module({name!r} + "_proc.__main__").run({argv!r}))
"""


def test_secure_three_process_run_completes(short_tmp):
    """The three real processes (their ``__main__``, common.procmain) under usrpwd + ACL, wired the way the
    final --secure flag would be (Bus.mesh gets mesh_kwargs): a short lock-step run ends
    normally, so the policy lets the handshake, liveliness and every stream through."""
    run, out = _run_id("p"), short_tmp / "run"
    out.mkdir()
    argv = ["--run-id", run, "--out", str(out), "--ticks", "200", "--peer-timeout", "20",
            "--join-timeout", "20", "--scenario", str(ROOT / "scenarios" / "paper.toml")]
    ps, files = {}, []
    try:
        for n in PROCS:
            code = _DRIVER.format(root=str(ROOT), out=str(out), name=n, argv=argv)
            files.append(open(out / f"{n}.err", "wb"))
            ps[n] = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, start_new_session=True,
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=files[-1])
        for n, p in ps.items():
            rc = p.wait(60)
            err = (out / f"{n}.err").read_text(errors="replace")
            assert rc == 0, f"{n} exited {rc}: {err[-2000:]}"
            assert f"secure mesh {n} True deny" in err
        assert (out / "secrets" / "manifest.json").exists()
        for n in PROCS:
            meta = json.loads((out / f"meta_{n}.json").read_text())
            assert not meta.get("error"), meta.get("error")
    finally:
        for p in ps.values():
            if p.poll() is None:
                os.killpg(p.pid, 9)
                p.wait(10)
        for f in files:
            f.close()
        for ep in mesh_endpoints(None, run, PROCS).values():
            try:
                os.unlink(ep.split("/", 1)[1])
            except OSError:
                pass
