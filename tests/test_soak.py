"""``teleop soak`` (harness.soak): a short real soak beside one CPU burner (outputs, the
table read back against each run's metrics.json/run.json, the burners gone afterwards),
Ctrl-C in the middle, the tabulation of runs with and without the newer metrics fields,
and argument checks.  No assertion on a timing figure: only that the table holds the
numbers the runs wrote."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness import soak
from conftest import ROOT, sigint_default

TIMEOUT_S = 300          # only there so that a broken soak cannot hang the suite


def _cmdline(pid) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _is_burner(pid) -> bool:
    """A live burner (bench.py's burn child) under this pid; a zombie or a recycled pid is not."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z" and "--child burn" in _cmdline(pid)


def _processes_naming(text: str) -> list[int]:
    return [int(d) for d in os.listdir("/proc") if d.isdigit() and int(d) != os.getpid()
            and text in _cmdline(d)]


def _soak(out: Path, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "harness.cli", "soak", "--out", str(out), *args],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, preexec_fn=sigint_default)


def _kill_leftovers(p: subprocess.Popen, out: Path):
    """Test hygiene: whatever this test's soak left (none expected), by process group."""
    for pid in [p.pid] + _processes_naming(str(out)):
        try:
            os.killpg(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _md_table(md: str, heading: str) -> list[dict]:
    """The rows of the first markdown table after ``## heading`` as {column: cell}."""
    lines = md.split(f"## {heading}\n", 1)[1].splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    block = []
    for ln in lines[start:]:
        if not ln.startswith("|"):
            break
        block.append([c.strip() for c in ln.strip().strip("|").split("|")])
    head, body = block[0], block[2:]
    return [dict(zip(head, r)) for r in body]


def _f(v, spec):
    return "n/a" if v is None else format(v, spec)


@pytest.fixture(scope="module")
def short_soak(tmp_path_factory):
    out = tmp_path_factory.mktemp("soak")
    p = _soak(out, "--runs", "2", "--ticks", "500", "--load", "1", "--floor-s", "0.5")
    try:
        stdout, _ = p.communicate(timeout=TIMEOUT_S)
    finally:
        _kill_leftovers(p, out)
    return out, p.returncode, stdout


def test_soak_writes_md_json_png_with_one_row_per_run(short_soak):
    out, rc, stdout = short_soak
    assert rc in (0, 1), stdout
    for f in ("soak.md", "soak.json", "soak.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, (f, stdout)
    s = json.loads((out / "soak.json").read_text())
    assert [r["run"] for r in s["runs"]] == ["run-01", "run-02"]
    assert s["config"]["runs"] == 2 and s["config"]["load"] == 1 and s["config"]["ticks"] == 500
    md = (out / "soak.md").read_text()
    assert [r["run"] for r in _md_table(md, "Runs")] == ["run-01", "run-02"]
    assert {"idle", "load"} <= set(s["floors"]) and s["floors"]["load"]["lateness"]["n"] == 500
    # one progress line per run, with its verdict
    lines = [ln for ln in stdout.splitlines() if ln.startswith("[")]
    assert [ln.split()[0] for ln in lines] == ["[1/2]", "[2/2]"] and all("verdict" in ln for ln in lines)
    # the exit status is the runs' verdicts, nothing else
    assert rc == (0 if all(r["ok"] for r in s["runs"]) else 1)
    assert s["exit_code"] == rc


def test_soak_burners_and_runs_are_gone_afterwards(short_soak):
    out, rc, stdout = short_soak
    s = json.loads((out / "soak.json").read_text())
    assert len(s["burner_pids"]) == 1
    assert not any(_is_burner(p) for p in s["burner_pids"]), s["burner_pids"]
    assert _processes_naming(str(out)) == []


def test_soak_table_equals_each_runs_metrics(short_soak):
    """Every number of soak.json and of soak.md's tables, read back from the run's own
    metrics.json (timing objects also against run.json)."""
    out, rc, stdout = short_soak
    s = json.loads((out / "soak.json").read_text())
    md = (out / "soak.md").read_text()
    runs_md = {r["run"]: r for r in _md_table(md, "Runs")}
    proc_md = {(r["run"], r["process"]): r for r in _md_table(md, "Timing per process")}
    floor_p99 = s["floors"]["load"]["lateness"]["p99_us"]
    for row in s["runs"]:
        d = out / row["dir"]
        m = json.loads((d / "metrics.json").read_text())
        info = json.loads((d / "run.json").read_text())
        assert row["verdict"] == m.get("verdict")
        if "exit_status" in m:
            assert row["exit_code"] == m["exit_status"]
        for k in ("force_err_rms_n", "pos_err_rms_mm"):
            assert row[k] == m.get(k)
            assert runs_md[row["run"]][k] == _f(m.get(k), ".4g")
        assert runs_md[row["run"]]["verdict"].split()[0] == (m.get("verdict") or "n/a")
        assert runs_md[row["run"]]["exit"] == str(row["exit_code"])
        assert set(row["processes"]) == set(m["timing"]) == set(info["timing"])
        fresh = {}
        for p, t in m["timing"].items():
            assert t == info["timing"][p]
            r, c = row["processes"][p], proc_md[(row["run"], p)]
            for key, col, pk in (("lateness_p50_us", "lateness p50 µs", "p50"), ("lateness_p99_us", "p99 µs", "p99"),
                                 ("lateness_max_us", "max µs", "max")):
                assert r[key] == t["lateness_us"][pk]
                assert c[col] == _f(t["lateness_us"][pk], ".1f")
            for key, col in (("overruns", "overruns"), ("missed_cycles", "missed cycles"),
                             ("host_stalls", "host stalls")):
                assert r[key] == t.get(key)
                assert c[col] == _f(t.get(key), "d")
            assert c["p99 / floor p99"] == _f(t["lateness_us"]["p99"] / floor_p99, ".3g")
            for link, i in t["inputs"].items():
                fresh[link] = i["fresh_input_rate"]
                assert row["links"][link]["fresh_input_rate"] == i["fresh_input_rate"]
                assert runs_md[row["run"]][f"fresh {link}"] == _f(i["fresh_input_rate"], ".4f")
        low = min(fresh, key=lambda k: fresh[k])
        assert row["lowest_fresh_input_rate"] == fresh[low]
        assert runs_md[row["run"]]["lowest fresh (link)"].split()[0] == _f(fresh[low], ".4f")
    # the aggregate over the runs, from the same read-back values
    p99s = [json.loads((out / r["dir"] / "metrics.json").read_text())["timing"]["slave"]["lateness_us"]["p99"]
            for r in s["runs"]]
    agg = s["aggregate"]["slave lateness p99 µs"]
    assert (agg["min"], agg["max"], agg["n"]) == (min(p99s), max(p99s), 2)
    assert agg["median"] == pytest.approx(sum(p99s) / 2)


def test_soak_interrupted_stops_burners_and_the_run(tmp_path):
    """SIGINT (Ctrl-C) during the first run: exit 130, the burner and the run's processes
    are gone, soak.json says interrupted."""
    p = _soak(tmp_path, "--runs", "3", "--ticks", "20000", "--load", "1", "--floor-s", "0.5")
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while not list(tmp_path.glob("run-01/record_plant.arrows")):
            assert p.poll() is None and time.monotonic() < deadline, p.stdout.read() if p.poll() is not None else ""
            time.sleep(0.2)
        os.kill(p.pid, signal.SIGINT)
        stdout, _ = p.communicate(timeout=TIMEOUT_S)
    finally:
        _kill_leftovers(p, tmp_path)
    assert p.returncode == 130, stdout
    s = json.loads((tmp_path / "soak.json").read_text())
    assert s["interrupted"] and s["exit_code"] == 130
    assert len(s["burner_pids"]) == 1 and not any(_is_burner(b) for b in s["burner_pids"])
    deadline = time.monotonic() + 30
    while _processes_naming(str(tmp_path)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _processes_naming(str(tmp_path)) == []
    assert "Interrupted" in (tmp_path / "soak.md").read_text()


def _fake_run(d: Path, *, new_fields: bool, rc: int, p99=(100.0, 200.0, 300.0), partial=False):
    d.mkdir(parents=True)
    timing = {}
    for p, v, link in zip(("master", "plant", "slave"), p99, ("slave_feedback", "joint_command", "joint_state")):
        t = {"lateness_us": {"p50": v / 4, "p99": v, "p999": v * 2, "max": v * 3}, "overruns": int(v // 100),
             "inputs": {link: {"fresh_input_rate": 1.0 - v / 1e5}}}
        if new_fields:
            t.update(missed_cycles=1, host_stalls=0)
        timing[p] = t
    m = {"force_err_rms_n": 0.25, "pos_err_rms_mm": 0.03, "partial": partial, "timing": timing}
    if new_fields:
        m.update(verdict="ok" if rc == 0 else "degraded", verdict_reasons=[] if rc == 0 else ["slave: overruns"],
                 events=[{"tick": 5, "t_s": 0.005, "process": "slave", "kind": "missed_cycles", "cause": "x"}])
    (d / "metrics.json").write_text(json.dumps(m))
    (d / "run.json").write_text(json.dumps({"mode": "realtime", "timing": timing}))
    if new_fields:                  # the tick account of the processes' own summaries
        for i, p in enumerate(timing):
            acct = {"queued": {"p50": 10.0 * i}, "overruns_host": i, "overruns_queued": 2 * i,
                    "overruns_carried": 3, "overruns_own": 0}
            (d / f"meta_{p}.json").write_text(json.dumps({"timing": {"tick_account_us": acct}}))


def test_tabulation_with_and_without_the_newer_fields(tmp_path):
    _fake_run(tmp_path / "run-01", new_fields=False, rc=0)
    _fake_run(tmp_path / "run-02", new_fields=True, rc=5, p99=(400.0, 200.0, 300.0))
    _fake_run(tmp_path / "run-03", new_fields=False, rc=0, partial=True)
    rows = [soak.summarize_run(tmp_path / f"run-0{i}", rc, floor_p99_us=100.0)
            for i, rc in ((1, 0), (2, 5), (3, 0))]
    old, new, part = rows
    assert old["verdict"] is None and old["ok"] and "no verdict" in old["judged_by"]
    assert old["processes"]["slave"]["missed_cycles"] is None and old["missed_cycles"] is None
    assert not part["ok"]                                    # no verdict: a partial record is not ok
    assert new["verdict"] == "degraded" and not new["ok"] and new["events"] == 1
    assert new["missed_cycles"] == 3 and new["host_stalls"] == 0
    assert new["processes"]["master"]["p99_vs_floor_p99"] == 4.0
    assert old["lowest_fresh_input_rate"] == 1.0 - 300.0 / 1e5 and old["lowest_fresh_link"] == "joint_state"
    agg = soak.aggregate(rows)
    assert agg["master lateness p99 µs"] == {"median": 100.0, "min": 100.0, "max": 400.0, "n": 3}
    assert agg["slave missed cycles"]["n"] == 1
    assert soak.worst_run(rows) == 1                         # not ok, and the largest lateness
    s = {"started": "-", "config": {"runs": 3, "ticks": 500, "scenario": "paper.toml", "extra": [], "load": 0,
                                    "floor_s": 1.0},
         "machine": {"cpu_count": 2, "loadavg_start": None}, "floors": {"idle": {}}, "floor_condition": "idle",
         "runs": rows, "aggregate": agg, "all_ok": False, "exit_code": 1, "worst_run": 1}
    md = soak.render_markdown(s, None)
    runs = {r["run"]: r for r in _md_table(md, "Runs")}
    assert runs["run-01"]["verdict"] == "n/a" and runs["run-01"]["missed cycles"] == "n/a"
    assert runs["run-02"]["verdict"] == "degraded (not ok)" and runs["run-02"]["missed cycles"] == "3"
    per = {(r["run"], r["process"]): r for r in _md_table(md, "Timing per process")}
    assert per[("run-01", "slave")]["host stalls"] == "n/a" and per[("run-02", "slave")]["host stalls"] == "0"
    # overruns by cause (host / queued / carried / own) from meta_<process>.json, n/a without it
    assert per[("run-02", "slave")]["host / queued / carried / own"] == "2 / 4 / 3 / 0"
    assert per[("run-02", "slave")]["queued p50 µs"] == soak.fmt(20.0, "us")
    assert per[("run-01", "slave")]["host / queued / carried / own"] == "n/a"
    assert new["processes"]["plant"]["overruns_by_cause"] == {"host": 1, "queued": 2, "carried": 3, "own": 0}
    assert "- run-02: degraded (exit 5): slave: overruns" in md


def test_bad_arguments_exit_2(tmp_path):
    from harness.cli import main
    with pytest.raises(SystemExit) as e:
        main(["soak", "--load", "3", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert main(["soak", "--runs", "0", "--out", str(tmp_path)]) == 2
    assert main(["soak", "--runs", "1", "--out", str(tmp_path), "--", "--mode", "lockstep"]) == 2
    assert main(["soak", "--runs", "1", "--out", str(tmp_path), "--", "--out=elsewhere"]) == 2
    assert list(tmp_path.iterdir()) == []                  # nothing was started or written


def test_bench_section_from_a_soak(short_soak):
    """What `teleop bench` keeps of a soak and prints in bench.md, from the same soak.json."""
    out, rc, stdout = short_soak
    s = json.loads((out / "soak.json").read_text())
    sec = soak.bench_summary(s, out)
    assert [r["run"] for r in sec["runs"]] == ["run-01", "run-02"] and sec["exit_code"] == rc
    md = soak.bench_markdown(sec)
    assert md.startswith("\n## Soak (2 real-time runs, 500 ticks, 1 CPU burner(s))")
    agg = {r["figure"]: r for r in _md_table(md, "Soak (2 real-time runs, 500 ticks, 1 CPU burner(s))")}
    a = s["aggregate"]["plant lateness max µs"]
    assert agg["plant lateness max µs"]["max"] == _f(a["max"], ".1f")
    assert soak.bench_markdown({"error": "boom"}).strip().endswith("boom")
