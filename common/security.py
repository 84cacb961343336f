"""Per-run authentication and access control for the emulator's Zenoh sessions (opt-in).

Nothing here is used unless asked for: the default configuration (:mod:`common.transport`)
has no authentication and no access control, on loopback endpoints only.

What it does
------------
:func:`create` (or the race-safe :func:`ensure`) makes a run's secrets in
``<run dir>/secrets/`` (directory 0700, every file 0600, plus a ``.gitignore`` of ``*``
so they are never committed), and :meth:`RunSecurity.process_config` returns the Zenoh
configuration additions of one process, to pass as ``Bus(..., security=...)`` or, with the
right ``connect_to``, through :meth:`RunSecurity.mesh_kwargs` to ``Bus.mesh``.  Every
process has its own identity (user ``plant``, ``slave``, ``master``, ``observer``) and the
same access-control policy (``default_permission: deny``):

* only ``slave`` may *put* on ``<run>/slave/joint_command`` and ``<run>/slave/feedback``,
  only ``master`` on ``<run>/master/command``, only ``plant`` on ``<run>/plant/joint_state``;
  the three processes may put on ``<run>/ctl/events``; the observer may put nothing;
* each process may declare only its own liveliness token ``<run>/alive/<name>``;
* a process may subscribe to (and is sent) only what it needs - its inputs and
  ``ctl/events`` - and the observer only ``ctl/events`` and ``status/**``; everybody may
  watch ``alive/**``;
* everything else (other keys, other users, queries, deletes, other runs) is denied.

Two authentication modes (``auth=``), measured with eclipse-zenoh 1.10.2:

``"usrpwd"`` (default; unix sockets as usual)
    Random per-run passwords in a Zenoh dictionary file (``transport.auth.usrpwd``).  In
    1.10.2 user/password authentication is **one-way**: the accepting side learns and
    checks the connecting side's user name, the connecting side learns nothing (its
    transport has no user name, so ACL subjects by user name never match it).  Hence:

    - the plant only *accepts* connections (``connect_to`` is empty for it; slave, master
      and observer connect to it): every message the plant receives comes over a link whose
      user name it checked - the torque path is password-authenticated;
    - on the links a process *opened* (slave and master to the plant and to each other,
      the observer to everybody) the peer is identified by its Zenoh id, random per run and
      pinned in the ACL (subject ``zids``).  A Zenoh id is **not** authenticated: an
      authenticated peer (any user of the dictionary) that presents the id of a process
      not connected at that moment is taken for it on a *listening* slave or master.  The
      plant has no such subjects and is not affected.  Use ``"tls"`` where this matters.

    Unauthenticated sessions and wrong passwords are refused at connection time (the
    session opens, but never gets a link to the run's processes).

``"tls"`` (``tls/127.0.0.1:<port>`` endpoints, see ``transport.default_endpoint``)
    A per-run CA (its key is deleted once the certificates are issued) and per-user
    certificates with ``CN=<user>``, mutual TLS (``enable_mtls``), ACL subjects
    ``cert_common_names``.  Both ends of every link know the other's name, so the mesh
    needs no id pinning.  Certificates are made with the ``openssl`` command.

Trust model: the secrets protect a run from other OS users and from processes that cannot
read the run directory, and they stop an honest-but-wrong process (a misconfigured master
publishing joint commands, a tool of another run).  They do not stop a hostile process of
the same OS user, which can read the secrets.  See docs/security.md.
"""
from __future__ import annotations

import json
import os
import secrets as _secrets
import shutil
import stat
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from .nodes import NAMES

__all__ = [
    "PROCESSES",
    "OBSERVER",
    "USERS",
    "STREAMS",
    "AUTH_MODES",
    "RunSecurity",
    "create",
    "load",
    "ensure",
    "process_config",
    "acl_config",
    "connect_to",
    "random_zid",
]

KEY_ROOT = "teleop"
PROCESSES = NAMES
OBSERVER = "observer"
USERS = PROCESSES + (OBSERVER,)
AUTH_MODES = ("usrpwd", "tls")
CTL_KEY = "ctl/events"
ALIVE = "alive"
#: key (under ``teleop/<run>/``) -> (the only user that may put on it, users that read it).
#: Must match ``common.nodes.LINKS`` / ``PEERS`` (tests/test_access_control.py checks it).
STREAMS: dict[str, tuple[str, tuple[str, ...]]] = {
    "plant/joint_state": ("plant", ("slave",)),
    "slave/joint_command": ("slave", ("plant",)),
    "master/command": ("master", ("slave",)),
    "slave/feedback": ("slave", ("master",)),
    "master/scheme_command": ("master", ("slave",)),
    "slave/scheme_feedback": ("slave", ("master",)),
    "plant/force_sensor": ("plant", ("slave",)),
}
OBSERVER_SUBSCRIBES = (CTL_KEY, "status/**")
#: usrpwd mode: processes that never connect (they only accept, so they always know the
#: user name of the other side)
ACCEPT_ONLY = ("plant",)

SECRETS_DIR = "secrets"
MANIFEST = "manifest.json"
PASSWORDS = "passwords"          # the Zenoh user:password dictionary
CERT_DAYS = 30

_LIVELINESS_WATCH = ["declare_liveliness_subscriber", "liveliness_query"]
_DECLARATIONS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query",
                 "liveliness_token"]


# --------------------------------------------------------------------------- policy


def random_zid() -> str:
    """A random Zenoh id: 32 lowercase hex digits without a leading zero (Zenoh refuses those)."""
    z = _secrets.token_hex(16)
    return ("1" + z[1:]) if z[0] == "0" else z


def connect_to(name: str, auth: str = "usrpwd", processes: Sequence[str] = PROCESSES) -> list[str] | None:
    """The peers process ``name`` connects to (for ``Bus.mesh(connect_to=...)``); None: all.

    usrpwd: the plant connects to nobody (it accepts), the others to every other process,
    the observer (or any other user) to every process.  tls: the full mesh (None).
    """
    if auth == "tls":
        return None
    if name in ACCEPT_ONLY:
        return []
    return [p for p in processes if p != name]


def _subscribable(user: str, strict: bool) -> list[str]:
    if user == OBSERVER:
        return list(OBSERVER_SUBSCRIBES)
    if user not in PROCESSES:
        return []
    if not strict:
        return ["**"]
    return [k for k, (_pub, readers) in STREAMS.items() if user in readers] + [CTL_KEY]


def acl_config(
    run_id: str,
    me: str,
    *,
    auth: str = "usrpwd",
    zids: Mapping[str, str] | None = None,
    users: Sequence[str] = USERS,
    strict_subscriptions: bool = True,
) -> dict:
    """The ``access_control`` section of process ``me``'s configuration.

    Subjects: in ``usrpwd`` mode a user ``U`` is matched by its user name (links ``me``
    accepted) and, if ``me`` connects to ``U`` (:func:`connect_to`), by its Zenoh id
    ``zids[U]`` (links ``me`` opened, which carry no user name); in ``tls`` mode by the
    certificate common name.  Users not in ``users`` (and unauthenticated links, which
    cannot exist in either mode) match no subject: everything is denied to them.
    ``strict_subscriptions=False`` lets the three processes subscribe to anything of the
    run (publications stay restricted).
    """
    if auth not in AUTH_MODES:
        raise ValueError(f"auth must be one of {AUTH_MODES}, got {auth!r}")
    p = f"{KEY_ROOT}/{run_id}"
    pinned = set()
    if auth == "usrpwd":
        targets = connect_to(me, auth)
        pinned = set(users if targets is None else targets) & set(users)
        pinned.discard(me)
        missing = sorted(u for u in pinned if not (zids or {}).get(u))
        if missing:
            raise ValueError(f"usrpwd mode needs the Zenoh ids of {missing}")
    rules: list[dict] = [
        {"id": "watch-liveliness", "permission": "allow", "flows": ["ingress"],
         "messages": list(_LIVELINESS_WATCH), "key_exprs": [f"{p}/{ALIVE}/**"]},
        {"id": "send-declarations", "permission": "allow", "flows": ["egress"],
         "messages": list(_DECLARATIONS), "key_exprs": [f"{p}/**"]},
    ]
    subjects: list[dict] = []
    policies: list[dict] = []
    for u in users:
        mine = ["watch-liveliness", "send-declarations"]
        pubs = [k for k, (owner, _r) in STREAMS.items() if owner == u]
        if u in PROCESSES:
            pubs.append(CTL_KEY)
            rules.append({"id": f"{u}:token", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": [f"{p}/{ALIVE}/{u}"]})
            mine.append(f"{u}:token")
        if pubs:
            rules.append({"id": f"{u}:put", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put"], "key_exprs": [f"{p}/{k}" for k in pubs]})
            mine.append(f"{u}:put")
        subs = _subscribable(u, strict_subscriptions)
        if subs:
            keys = [f"{p}/{k}" for k in subs]
            rules.append({"id": f"{u}:subscribe", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_subscriber"], "key_exprs": keys})
            rules.append({"id": f"{u}:receive", "permission": "allow", "flows": ["egress"],
                          "messages": ["put"], "key_exprs": keys})
            mine += [f"{u}:subscribe", f"{u}:receive"]
        ids = []
        if auth == "usrpwd":
            subjects.append({"id": u, "usernames": [u]})
            ids.append(u)
            if u in pinned:
                subjects.append({"id": f"{u}@zid", "zids": [zids[u]]})
                ids.append(f"{u}@zid")
        else:
            subjects.append({"id": u, "cert_common_names": [u]})
            ids.append(u)
        policies.append({"id": f"policy:{u}", "rules": mine, "subjects": ids})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------- files


def _write_private(path: Path, data: str | bytes) -> None:
    """Write ``path`` with mode 0600 from the start (never readable by others)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data.encode() if isinstance(data, str) else data)
    finally:
        os.close(fd)


def _check_private(path: Path) -> None:
    st = os.stat(path)
    if st.st_uid != os.getuid():
        raise PermissionError(f"{path} is not owned by this user")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise PermissionError(f"{path} is accessible by group/others "
                              f"(mode {stat.S_IMODE(st.st_mode):o}); refusing to use it")


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise RuntimeError("TLS mode needs the openssl command (not found on PATH)")
    r = subprocess.run([exe, *args], cwd=cwd, stdin=subprocess.DEVNULL,
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=60)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {r.stderr.decode(errors='replace')[-400:]}")


def _san(hosts: Iterable[str]) -> str:
    import ipaddress
    out = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            out.append(f"DNS:{h}")
    return ",".join(out)


def _make_pki(d: Path, run_id: str, users: Sequence[str], hosts: Sequence[str]) -> None:
    """CA + one EC P-256 key/certificate per user (CN=user, SAN=hosts); the CA key is
    deleted afterwards.  Every file is 0600 (openssl runs with umask 077)."""
    old = os.umask(0o077)
    try:
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256",
                 "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", str(CERT_DAYS),
                 "-subj", f"/CN=teleop-{run_id}-ca", cwd=d)
        ext = ("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
               f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={_san(hosts)}\n")
        _write_private(d / "leaf.ext", ext)
        for u in users:
            _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                     "-keyout", f"{u}.key", "-out", f"{u}.csr", "-subj", f"/CN={u}", cwd=d)
            _openssl("x509", "-req", "-in", f"{u}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                     "-set_serial", str(int.from_bytes(_secrets.token_bytes(8), "big")),
                     "-out", f"{u}.pem", "-days", str(CERT_DAYS), "-extfile", "leaf.ext", cwd=d)
            (d / f"{u}.csr").unlink()
    finally:
        os.umask(old)
        for f in ("ca.key", "leaf.ext", "ca.srl"):
            try:
                (d / f).unlink()
            except FileNotFoundError:
                pass
    for f in d.iterdir():
        os.chmod(f, 0o600)


# --------------------------------------------------------------------------- the run's secrets


@dataclass(frozen=True)
class RunSecurity:
    """The secrets of one run (see the module docstring); made by :func:`create`/:func:`ensure`."""

    run_id: str
    directory: Path                 # the secrets directory itself (0700)
    auth: str
    users: tuple[str, ...]          # users with permissions (policy subjects)
    extra_users: tuple[str, ...]    # users with credentials but no permission (tests, tools)
    zids: dict[str, str] = field(default_factory=dict)
    strict_subscriptions: bool = True

    # -- what a process needs --------------------------------------------------------
    @property
    def endpoint_transport(self) -> str:
        """The ``transport=`` for ``transport.mesh_endpoints``/``Bus.mesh``: ``"tls"`` in
        TLS mode; in usrpwd mode ``"unixsock"`` (``"tcp"`` works as well)."""
        return "tls" if self.auth == "tls" else "unixsock"

    def _all_users(self) -> tuple[str, ...]:
        return self.users + self.extra_users

    def password(self, user: str) -> str:
        """``user``'s password (usrpwd mode), read from the dictionary file."""
        path = self.directory / PASSWORDS
        _check_private(path)
        for line in path.read_text().splitlines():
            u, sep, pw = line.partition(":")
            if sep and u.strip() == user:
                return pw.strip()
        raise KeyError(f"no password for user {user!r} in run {self.run_id}")

    def acl(self, me: str) -> dict:
        return acl_config(self.run_id, me, auth=self.auth, zids=self.zids, users=self.users,
                          strict_subscriptions=self.strict_subscriptions)

    def connect_to(self, name: str) -> list[str] | None:
        return connect_to(name, self.auth)

    def process_config(self, name: str, *, acl: bool = True, zid: str | None = None) -> dict:
        """The configuration additions of the session of user ``name``
        (``Bus(..., security=...)`` / ``transport.config_dict(security=...)``).

        ``acl=False`` leaves the access control out (authentication only: e.g. a rogue
        session in a test).  ``zid`` overrides the Zenoh id (usrpwd mode pins ids; a
        second session with the same id as a running one is refused by Zenoh).
        """
        if name not in self._all_users():
            raise KeyError(f"unknown user {name!r} (users: {', '.join(self._all_users())})")
        d = self.directory
        if self.auth == "usrpwd":
            cfg: dict = {"transport": {"auth": {"usrpwd": {
                "user": name, "password": self.password(name),
                "dictionary_file": str(d / PASSWORDS)}}}}
            z = zid or self.zids.get(name)
            if z:
                cfg["id"] = z
        else:
            for f in ("ca.pem", f"{name}.pem", f"{name}.key"):
                _check_private(d / f)
            cfg = {"transport": {"link": {"tls": {
                "root_ca_certificate": str(d / "ca.pem"),
                "listen_private_key": str(d / f"{name}.key"),
                "listen_certificate": str(d / f"{name}.pem"),
                "connect_private_key": str(d / f"{name}.key"),
                "connect_certificate": str(d / f"{name}.pem"),
                "enable_mtls": True,
                "verify_name_on_connect": True,
            }}}}
            if zid:
                cfg["id"] = zid
        if acl:
            cfg["access_control"] = self.acl(name)
        return cfg

    def mesh_kwargs(self, name: str) -> dict:
        """Keyword arguments for ``Bus.mesh(run_id, name, names, ..., **mesh_kwargs)``:
        ``security`` and ``connect_to``.  (Endpoints: use :attr:`endpoint_transport`.)"""
        return {"security": self.process_config(name), "connect_to": self.connect_to(name)}

    def remove(self) -> None:
        """Delete the secrets directory (e.g. at the end of a run)."""
        shutil.rmtree(self.directory, ignore_errors=True)

    def manifest(self) -> dict:
        return {"version": 1, "run_id": self.run_id, "auth": self.auth, "users": list(self.users),
                "extra_users": list(self.extra_users), "zids": dict(self.zids),
                "strict_subscriptions": self.strict_subscriptions}


def _secrets_dir(run_dir: str | os.PathLike | None, run_id: str) -> Path:
    if run_dir is None:
        return Path(tempfile.mkdtemp(prefix=f"teleop-{run_id}-secrets-"))
    return Path(run_dir).resolve() / SECRETS_DIR


def create(
    run_id: str,
    run_dir: str | os.PathLike | None = None,
    *,
    auth: str = "usrpwd",
    users: Sequence[str] = USERS,
    extra_users: Sequence[str] = (),
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    strict_subscriptions: bool = True,
    _dir: Path | None = None,
) -> RunSecurity:
    """Make the secrets of run ``run_id`` in ``<run_dir>/secrets/`` (a new temporary
    directory when ``run_dir`` is None); raise FileExistsError if they exist.

    ``extra_users`` get credentials but no permission (a "rogue" for tests).  ``hosts``:
    the subject alternative names of the TLS certificates (add the hosts' names or
    addresses for cross-host runs).
    """
    if auth not in AUTH_MODES:
        raise ValueError(f"auth must be one of {AUTH_MODES}, got {auth!r}")
    users, extra_users = tuple(users), tuple(extra_users)
    for u in users + extra_users:
        if not u or ":" in u or "/" in u or u.strip() != u or not u.isprintable():
            raise ValueError(f"bad user name {u!r}")
    if len(set(users + extra_users)) != len(users + extra_users):
        raise ValueError("duplicate user names")
    if _dir is None:
        d = _secrets_dir(run_dir, run_id)
        if run_dir is not None:
            d.parent.mkdir(parents=True, exist_ok=True)
            os.mkdir(d, 0o700)          # FileExistsError if present
    else:
        d = _dir
    os.chmod(d, 0o700)
    _write_private(d / ".gitignore", "*\n")
    zids = {}
    if auth == "usrpwd":
        zids = {u: random_zid() for u in users}
        _write_private(d / PASSWORDS, "".join(f"{u}:{_secrets.token_urlsafe(24)}\n"
                                              for u in users + extra_users))
    else:
        _make_pki(d, run_id, users + extra_users, hosts)
    sec = RunSecurity(str(run_id), d, auth, users, extra_users, zids, strict_subscriptions)
    tmp = d / (MANIFEST + ".tmp")
    _write_private(tmp, json.dumps(sec.manifest(), indent=1))
    os.replace(tmp, d / MANIFEST)       # atomic: its presence means "complete"
    return sec


def load(secrets_dir: str | os.PathLike, run_id: str | None = None) -> RunSecurity:
    """The secrets in ``secrets_dir`` (as made by :func:`create`); checks modes and run id."""
    d = Path(secrets_dir).resolve()
    st = os.stat(d)
    if st.st_uid != os.getuid() or st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise PermissionError(f"{d} must be a directory of this user with mode 0700")
    m = d / MANIFEST
    _check_private(m)
    man = json.loads(m.read_text())
    if run_id is not None and man["run_id"] != str(run_id):
        raise ValueError(f"{d} holds the secrets of run {man['run_id']!r}, not {run_id!r}")
    return RunSecurity(man["run_id"], d, man["auth"], tuple(man["users"]),
                       tuple(man.get("extra_users", ())), dict(man.get("zids", {})),
                       bool(man.get("strict_subscriptions", True)))


def ensure(run_id: str, run_dir: str | os.PathLike, *, auth: str = "usrpwd",
           timeout_s: float = 10.0, **kw) -> RunSecurity:
    """Load the run's secrets from ``<run_dir>/secrets/``, creating them if absent.

    Safe when the three processes start at once: the one whose ``mkdir`` succeeds writes
    the secrets, the others wait (up to ``timeout_s``) for its manifest.  Raises
    ValueError if existing secrets are of another run or another ``auth`` mode.
    """
    d = _secrets_dir(run_dir, run_id)
    d.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.mkdir(d, 0o700)
    except FileExistsError:
        end = time.monotonic() + timeout_s
        while not (d / MANIFEST).exists():
            if time.monotonic() > end:
                raise TimeoutError(f"{d} exists but has no {MANIFEST} after {timeout_s:g} s "
                                   f"(a creator died?); delete it and start again") from None
            time.sleep(0.02)
        sec = load(d, run_id)
        if sec.auth != auth:
            raise ValueError(f"run {run_id} secrets are for auth {sec.auth!r}, not {auth!r}")
        return sec
    try:
        return create(run_id, run_dir, auth=auth, _dir=d, **kw)
    except BaseException:
        shutil.rmtree(d, ignore_errors=True)
        raise


def process_config(run_id: str, name: str, run_dir: str | os.PathLike, *,
                   auth: str = "usrpwd") -> dict:
    """Shortcut: ``ensure(run_id, run_dir, auth=auth).process_config(name)``."""
    return ensure(run_id, run_dir, auth=auth).process_config(name)
