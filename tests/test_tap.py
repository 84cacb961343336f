"""docs/wire.md is enough to decode a live run, and ``teleop tap`` prints it.

The decoder here is built from the tables of docs/wire.md alone (parsed from the page; the
header numbers are also stated below and must be exactly what the page says); it subscribes
with a Zenoh configuration written from the page, to the endpoints of the run's
``endpoints.json``.  The run is a short lock-step ``teleop start`` with the plant held back
(``--except plant``) until the test's session and two ``teleop tap`` are connected, so that
every tick is seen.  ``tests/test_tap.py::test_wire_doc_matches_schema`` checks the page
against ``common/schema.py``.  Every process started here (and every process of the test's
run id) is killed by process group in a ``finally``.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shlex
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from conftest import ROOT, sigint_default

WIRE = ROOT / "docs" / "wire.md"
TELEOP = [sys.executable, "-m", "harness.cli"]
TICKS = 600           # every message of the run is decoded and tapped: the wire, not the run's length

# what docs/wire.md states about the header (asserted against the page below)
HEADER_ROWS = [(0, 2, "H", "version"), (2, 1, "B", "type"), (3, 1, "B", "flags"),
               (4, 8, "Q", "run_hash"), (12, 8, "q", "tick"), (20, 4, "I", "seq"),
               (24, 8, "q", "send_ns")]
HEADER_SIZE = 32


# --------------------------------------------------------------------------- the page


def _rows(block: str) -> list[list[str]]:
    out = []
    for line in block.splitlines():
        if not line.startswith("|") or set(line) <= set("|-: "):
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        out.append([c.replace("\\|", "|") for c in cells])
    return out


def _section(text: str, title: str) -> str:
    m = re.search(rf"^### {re.escape(title)}\n(.*?)(?=^##)", text, re.S | re.M)
    assert m, f"docs/wire.md has no section '### {title}'"
    return m.group(1)


def parse_wire(text: str) -> dict:
    """The layout as docs/wire.md states it."""
    head = _section(text, "Header")
    rows = [r for r in _rows(head) if r[0].isdigit()]
    header = [(int(r[0]), int(r[1]), r[2].strip("`"), r[3]) for r in rows]
    size = int(re.search(r"Header size: (\d+) bytes", head).group(1))
    version = int(re.search(r"schema version, (\d+)", head).group(1))
    msgs = {}
    for m in re.finditer(r"^### `(\w+)`\n\nType code (\d+), (\d+) bytes, key `teleop/<run-id>/([\w/]+)`"
                         r"(.*?)(?=^###|^## )", text, re.S | re.M):
        name, code, nbytes, key, body = m.group(1), int(m.group(2)), int(m.group(3)), m.group(4), m.group(5)
        fields = []
        for r in _rows(body):
            if not r[0].isdigit():
                continue
            off, sz, fmt, field, unit, rng = int(r[0]), int(r[1]), r[2].strip("`"), r[3], r[4], r[5]
            bound = float(re.search(r"≤\s*([0-9.eE+-]+)", rng).group(1))
            fields.append({"offset": off, "size": sz, "format": fmt, "name": field, "unit": unit,
                           "bound": bound})
        msgs[key] = {"name": name, "code": code, "size": nbytes, "fields": fields}
    ctl = re.search(r"^## Control messages\n(.*?)(?=^## )", text, re.S | re.M).group(1)
    kinds = {}
    for r in _rows(ctl):
        if len(r) == 3 and r[0].startswith("`") and r[0] not in ("`v`", "`kind`", "`from`", "`run`"):
            kinds[r[0].strip("`")] = re.findall(r"`(\w+)`:", r[1])
    common = [r[0].strip("`") for r in _rows(ctl) if r[0] in ("`v`", "`kind`", "`from`", "`run`")]
    return {"header": header, "header_size": size, "version": version, "messages": msgs,
            "control_kinds": kinds, "control_common": common}


@pytest.fixture(scope="module")
def wire():
    return parse_wire(WIRE.read_text())


def run_hash(run_id: str) -> int:
    # docs/wire.md: the first 8 bytes of BLAKE2b (digest size 8) of the UTF-8 run id, little-endian
    return int.from_bytes(hashlib.blake2b(run_id.encode("utf-8"), digest_size=8).digest(), "little")


class DocDecoder:
    """Decodes one key's messages with the offsets and formats of docs/wire.md."""

    def __init__(self, wire: dict, run_id: str, key: str):
        self.w, self.m, self.run = wire, wire["messages"][key], run_hash(run_id)

    def decode(self, buf: bytes) -> dict:
        assert len(buf) == self.m["size"], (self.m["name"], len(buf))
        h = {name: struct.unpack_from("<" + fmt, buf, off)[0] for off, _sz, fmt, name in self.w["header"]}
        vals = {f["name"]: struct.unpack_from("<" + f["format"], buf, f["offset"])[0] for f in self.m["fields"]}
        return {**h, "values": vals}


def test_wire_doc_states_the_header_and_contiguous_layouts(wire):
    assert wire["header"] == HEADER_ROWS
    assert wire["header_size"] == HEADER_SIZE == sum(r[1] for r in HEADER_ROWS)
    assert "".join(r[2] for r in HEADER_ROWS) == "HBBQqIq"
    assert struct.calcsize("<HBBQqIq") == HEADER_SIZE
    text = WIRE.read_text()
    assert "BLAKE2b (digest size 8) of the UTF-8 run id, read as a little-endian u64" in text
    assert "Little-endian, no padding" in text
    assert set(wire["messages"]) == {"plant/joint_state", "slave/joint_command", "master/command",
                                     "slave/feedback", "master/scheme_command",
                                     "slave/scheme_feedback", "plant/force_sensor"}
    for key, m in wire["messages"].items():
        assert m["fields"], key
        for i, f in enumerate(m["fields"]):
            assert (f["offset"], f["size"], f["format"]) == (HEADER_SIZE + 8 * i, 8, "d"), (key, f)
            assert f["bound"] > 0 and f["unit"]
        assert m["size"] == HEADER_SIZE + 8 * len(m["fields"]), key
    assert wire["control_common"] == ["v", "kind", "from", "run"]
    assert {"hello", "start", "status", "done"} <= set(wire["control_kinds"])


def test_wire_doc_matches_schema(wire):
    """The page against the code (fails when a field is added to schema.py and not here)."""
    from common import schema
    from common.nodes import LINKS
    assert schema._HEADER == "<HBBQqIq" and schema.HEADER_SIZE == wire["header_size"]
    assert wire["version"] == schema.SCHEMA_VERSION
    for key, mt, _delay in LINKS.values():
        m = wire["messages"][key]
        assert (m["name"], m["code"]) == (mt.name, mt.code)
        assert [f["name"] for f in m["fields"]] == list(mt.fields), key
        assert [f["bound"] for f in m["fields"]] == list(mt.bounds), key
        assert m["size"] == schema.Codec(mt, "x").size
    assert len(wire["messages"]) == len(LINKS)
    text = WIRE.read_text()
    assert f"`v` | int | schema version ({schema.SCHEMA_VERSION})" in text
    assert f"if version != {schema.SCHEMA_VERSION} " in text   # the struct example


def test_wire_doc_struct_example_decodes_what_the_code_sends():
    code = re.search(r"### Decoding with `struct`\n\n```python\n(.*?)```", WIRE.read_text(), re.S).group(1)
    ns: dict = {}
    exec(code, ns)
    from common import schema
    from common.nodes import LINKS
    for key, mt, _delay in LINKS.values():
        vals = tuple(0.5 * b if b < 10 else 0.25 for b in mt.bounds)
        buf = schema.Codec(mt, "run-x").encode(41, 41, 1234, vals)
        d = ns["decode"]("run-x", key, buf)
        assert (d["tick"], d["seq"], d["send_ns"]) == (41, 41, 1234)
        assert tuple(d[f] for f in mt.fields) == vals
        with pytest.raises(ValueError):
            ns["decode"]("run-y", key, buf)
        with pytest.raises(ValueError):
            ns["decode"]("run-x", key, buf[:-1])


# --------------------------------------------------------------------------- processes


def _pids_of_run(run_id: str) -> list[int]:
    """Processes whose command line names our (unique) run id."""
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


def _killpg(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


class Procs:
    def __init__(self, tmp: Path, run_id: str):
        self.tmp, self.run_id, self.procs, self.files = tmp, run_id, [], []

    def start(self, tag: str, cmd: list[str]) -> subprocess.Popen:
        out = open(self.tmp / f"{tag}.out", "w")
        err = open(self.tmp / f"{tag}.err", "w")
        self.files += [out, err]
        p = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL, cwd=ROOT,
                             start_new_session=True)
        self.procs.append(p)
        return p

    def text(self, tag: str, stream: str = "out") -> str:
        try:
            return (self.tmp / f"{tag}.{stream}").read_text()
        except OSError:
            return ""

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                _killpg(p.pid)
        for pid in _pids_of_run(self.run_id):
            _killpg(pid)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                pass
        for f in self.files:
            f.close()


@pytest.fixture
def procs(tmp_path):
    made = []

    def make(run_id):
        p = Procs(tmp_path, run_id)
        made.append(p)
        return p
    yield make
    for p in made:
        p.close()


def _until(cond, timeout_s: float, what: str, every_s: float = 0.05):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def _session_from_doc(endpoints: list[str]):
    """The connect-only configuration of docs/wire.md ('Connecting from outside')."""
    import zenoh
    cfg = {"mode": "peer",
           "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
           "listen": {"endpoints": []},
           "connect": {"endpoints": endpoints,
                       "retry": {"period_init_ms": 100, "period_max_ms": 100, "period_increase_factor": 1}},
           "transport": {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


# --------------------------------------------------------------------------- the live run


def test_live_run_decoded_from_the_doc_and_by_teleop_tap(wire, procs, tmp_path):
    import zenoh
    run_id = f"tap{uuid.uuid4().hex[:8]}"
    out = tmp_path / "run"
    pr = procs(run_id)
    start = pr.start("start", TELEOP + ["start", "--mode", "lockstep", "--ticks", str(TICKS), "--run-id", run_id,
                                        "--out", str(out), "--no-figures", "--no-rerun", "--except", "plant"])
    plant_cmd = _until(lambda: re.search(r"not starting plant;.*with:\n  (.+)\n", pr.text("start")),
                       60, "teleop start to print the plant's command").group(1)
    doc = json.loads(_until(lambda: (out / "endpoints.json").exists() and (out / "endpoints.json").read_text(),
                            30, "endpoints.json"))
    assert doc["run_id"] == run_id and doc["key_prefix"] == f"teleop/{run_id}"
    assert doc["transport"] == "unixsock" and doc["secure"] is None
    eps = {n: p["listen"][0] for n, p in doc["processes"].items()}
    assert sorted(eps) == ["master", "plant", "slave"]
    session = _session_from_doc(list(eps.values()))
    try:
        sub = session.declare_subscriber(f"teleop/{run_id}/**", zenoh.handlers.RingChannel(1 << 17))
        pr.start("tap", TELEOP + ["tap", str(out), "--duration", "120"])
        pr.start("taprate", TELEOP + ["tap", run_id, "--rate", "--latency", "--duration", "120"])
        # slave and master are up and waiting for the plant; the listeners are connected
        _until(lambda: len(session.info.peers_zid()) >= 2, 60, "the test's session to reach slave and master")
        _until(lambda: all("connected to 2 of 3" in pr.text(t, "err") for t in ("tap", "taprate")),
               60, "both taps to connect")
        plant = pr.start("plant", shlex.split(plant_cmd))
        # (the run's verdict is not what this test is about: what went over the wire is)
        plant.wait(180)
        start.wait(180)
        for t in ("tap", "taprate"):
            p = pr.procs[["start", "tap", "taprate"].index(t)]
            assert p.wait(60) == 0, pr.text(t, "err")
        raw = []
        while (s := sub.try_recv()) is not None:
            raw.append((str(s.key_expr), s.payload.to_bytes()))
    finally:
        session.close()

    # each process listened where endpoints.json says
    for n, ep in eps.items():
        log = pr.text("plant", "err") if n == "plant" else (out / f"{n}.log").read_text()
        assert f"listening on {ep}" in log, n
    # the private socket directory is gone with the run
    assert doc["socket_dir"] and not os.path.exists(doc["socket_dir"])

    # ---- the decoder from the page
    prefix = f"teleop/{run_id}/"
    by_key: dict[str, list] = {}
    ctl = []
    for key, buf in raw:
        k = key[len(prefix):]
        if k in wire["messages"]:
            by_key.setdefault(k, []).append(DocDecoder(wire, run_id, k).decode(buf))
        elif k == "ctl/events":
            ctl.append(json.loads(buf.decode("utf-8")))
        else:
            pytest.fail(f"a key docs/wire.md does not list: {key}")
    # a run of the paper's scheme carries exactly its four links (the other schemes' keys in
    # the page are for [scheme] runs, docs/schemes.md)
    paper_keys = {"plant/joint_state", "slave/joint_command", "master/command", "slave/feedback"}
    assert set(by_key) == paper_keys <= set(wire["messages"]), pr.text("start") + pr.text("plant", "err")
    for k, msgs in by_key.items():
        m = wire["messages"][k]
        ticks = [d["tick"] for d in msgs]
        assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), f"{k}: ticks not consecutive"
        assert ticks[0] == 0 and ticks[-1] == TICKS - 1, (k, ticks[0], ticks[-1])
        for d in msgs:
            assert d["version"] == wire["version"] and d["type"] == m["code"] and d["flags"] == 0
            assert d["run_hash"] == run_hash(run_id)
            assert d["seq"] == d["tick"] & 0xFFFFFFFF
            for f in m["fields"]:
                v = d["values"][f["name"]]
                assert math.isfinite(v) and abs(v) <= f["bound"], (k, d["tick"], f["name"], v)
        sends = [d["send_ns"] for d in msgs]
        assert sends == sorted(sends) and sends[0] > 0, k
    js = by_key["plant/joint_state"]
    assert {d["values"]["plant_safe"] for d in js} <= {0.0, 1.0}
    assert {d["values"]["slave_safe"] for d in by_key["slave/feedback"]} <= {0.0, 1.0}
    fb = by_key["slave/feedback"]
    assert all(abs(math.hypot(d["values"]["jhat_0"], d["values"]["jhat_1"]) - 1.0) < 1e-6 for d in fb)

    # ---- control messages: the fields the page lists
    kinds = wire["control_kinds"]
    assert {"hello", "start", "done"} <= {c["kind"] for c in ctl}
    for c in ctl:
        assert {"v", "kind", "from", "run"} <= set(c) and c["run"] == run_id and c["v"] == wire["version"]
        assert c["kind"] in kinds, c
        assert set(kinds[c["kind"]]) <= set(c), (c, kinds[c["kind"]])
        assert c["from"] in ("plant", "slave", "master")
    assert sum(c["kind"] == "done" and c["ok"] for c in ctl) == 3

    # ---- teleop tap: messages, decoded with their names
    text = pr.text("tap")
    blocks = [b for b in text.split("---\n") if b.strip()]
    seen: dict[str, list[int]] = {}
    for b in blocks:
        lines = dict(line.split(": ", 1) for line in b.strip().splitlines() if ": " in line)
        k = lines.get("key")
        if k in wire["messages"]:
            for f in wire["messages"][k]["fields"]:
                assert math.isfinite(float(lines[f["name"]])), (k, f["name"])
            assert lines["type"] == wire["messages"][k]["name"]
            seen.setdefault(k, []).append(int(lines["tick"]))
    assert set(seen) == paper_keys, pr.text("tap", "err")
    for k, ticks in seen.items():
        assert ticks == list(range(TICKS)), f"teleop tap, {k}: {ticks[:5]} ... {ticks[-5:]}"
    assert "kind: start" in text and "stopped: the run ended" in pr.text("tap", "err")
    # ---- --rate --latency: a summary per key
    rt = pr.text("taprate")
    for k in sorted(paper_keys):
        row = re.search(rf"^{re.escape(k)}\s+(\d+)\s+([0-9.]+)\s+(\d+)\s+(\d+)\s+(\d+)$", rt, re.M)
        assert row and int(row.group(1)) == TICKS and int(row.group(3)) == 0, (k, rt)
        lat = re.search(rf"^{re.escape(k)}\s+(\d+)\s+([0-9.]+)\s+([0-9.]+)\s+([0-9.]+)", rt[rt.index("latency"):], re.M)
        assert lat and int(lat.group(1)) == TICKS and float(lat.group(2)) > 0, (k, rt)
    assert "rate: " in rt


def test_tap_errors_are_clear(tmp_path):
    """No endpoints.json: exit 2, naming the file; a run that is not live: exit 1, bounded."""
    r = subprocess.run(TELEOP + ["tap", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "endpoints.json does not exist" in r.stderr and str(tmp_path) in r.stderr
    from common.transport import endpoints_document, run_endpoints, write_endpoints_file
    run_id = f"tapdead{uuid.uuid4().hex[:6]}"
    write_endpoints_file(tmp_path, endpoints_document(run_id, run_endpoints(run_id, ["plant", "slave", "master"])))
    t0 = time.monotonic()
    r = subprocess.run(TELEOP + ["tap", str(tmp_path), "--wait", "1"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1, r.stderr
    assert f"run {run_id} is not live" in r.stderr and "no socket files" in r.stderr
    assert time.monotonic() - t0 < 30
    # Ctrl-C while waiting for the run: a clean stop, exit 130
    p = subprocess.Popen(TELEOP + ["tap", str(tmp_path), "--wait", "60", "--duration", "60"], cwd=ROOT,
                         stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
    try:
        # Ctrl-C once it is waiting (its "connecting" line), not at a fixed time: on a loaded
        # machine its start-up (imports, Zenoh's runtime) can take longer than any fixed sleep
        err = []
        reader = threading.Thread(target=lambda: err.extend(p.stderr), daemon=True)
        reader.start()
        deadline = time.monotonic() + 60
        while not any("connecting to" in line for line in err):
            assert p.poll() is None and time.monotonic() < deadline, "".join(err)
            time.sleep(0.05)
        time.sleep(0.5)
        p.send_signal(signal.SIGINT)
        assert p.wait(30) == 130, "".join(err)
        reader.join(5)
        assert "interrupted" in "".join(err)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    (tmp_path / "endpoints.json").write_text("{not json")
    r = subprocess.run(TELEOP + ["tap", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not JSON" in r.stderr


def test_ctrl_c_while_subscribing_still_ends_with_the_summary(tmp_path, monkeypatch):
    """A Ctrl-C between "connecting" and the loop (while the subscribers are declared): exit 130
    with the "stopped" line, not an error about a variable the loop had not set yet."""
    import io
    from common.transport import endpoints_document, run_endpoints, write_endpoints_file
    from harness import tap
    from harness.cli import build_parser
    run_id = f"tapint{uuid.uuid4().hex[:6]}"
    write_endpoints_file(tmp_path, endpoints_document(run_id, run_endpoints(run_id, ["plant", "slave", "master"])))

    class Session:
        def declare_subscriber(self, *a, **k):
            raise KeyboardInterrupt

    class Bus:
        session = Session()
        closed = False

        def close(self):
            Bus.closed = True

    monkeypatch.setattr(tap.Tap, "_open", lambda self, where: Bus())
    args = build_parser().parse_args(["tap", str(tmp_path), "--rate"])
    err = io.StringIO()
    assert tap.Tap(args, out=io.StringIO(), err=err).run() == 130
    assert "stopped: interrupted; 0 messages" in err.getvalue(), err.getvalue()
    assert Bus.closed
