"""Tests of harness.bench (``teleop bench``).

Only structure and arithmetic are asserted, never a timing: the percentile object against
numpy within HDR precision, the ratios, the bench.json schema on synthetic input, the
cyclictest parser, and one bounded real run of the floors with very small counts.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from harness import bench
from harness.bench import LATENCY_KEYS

HDR_REL = 2e-3        # 3 significant digits: a reported value is within 1/1000 above the sample


def _rank(vals, p):
    """The sample at rank round(p % of n) (HDR's target count), from numpy's sort."""
    v = np.sort(np.asarray(vals, dtype=float))
    return float(v[max(1, int(p / 100.0 * len(v) + 0.5)) - 1])


def _close(hdr_value, exact):
    return exact <= hdr_value + 1e-3 and hdr_value <= exact * (1 + HDR_REL) + 1e-3


def test_latency_summary_known_list():
    vals = np.arange(1, 1001, dtype=float)          # 1..1000 µs
    s = bench.latency_summary(vals)
    assert set(s) == set(LATENCY_KEYS)
    assert s["n"] == 1000
    for key, p in (("p50_us", 50), ("p90_us", 90), ("p99_us", 99), ("p999_us", 99.9)):
        exact = _rank(vals, p)
        assert _close(s[key], exact), (key, s[key], exact)
        # and numpy's own percentile, within one sample of rank and HDR precision
        assert abs(s[key] - np.percentile(vals, p)) <= 1.0 + HDR_REL * exact
    assert _close(s["max_us"], 1000.0)


def test_latency_summary_matches_numpy_on_random_values():
    rng = np.random.default_rng(1)
    vals = rng.lognormal(mean=4.0, sigma=1.2, size=20_000)   # ~ 50 µs median, long tail
    s = bench.latency_summary(vals)
    assert s["n"] == len(vals)
    for key, p in (("p50_us", 50), ("p90_us", 90), ("p99_us", 99), ("p999_us", 99.9)):
        exact = _rank(np.rint(vals * 1000) / 1000, p)
        assert _close(s[key], exact), (key, s[key], exact)
        near = np.percentile(vals, p)          # numpy's interpolated percentile
        assert abs(s[key] - near) <= 2 * HDR_REL * near + 0.01 * near, (key, s[key], near)
    assert _close(s["max_us"], float(np.rint(vals.max() * 1000) / 1000))
    assert s["p50_us"] <= s["p90_us"] <= s["p99_us"] <= s["p999_us"] <= s["max_us"]


def test_latency_summary_edge_cases():
    e = bench.latency_summary([])
    assert e["n"] == 0 and all(e[k] is None for k in LATENCY_KEYS[:-1])
    s = bench.latency_summary([float("nan"), -5.0, 0.0, 3.0, float("inf")])
    assert s["n"] == 3                     # non-finite skipped, negative counted as 0
    assert s["p50_us"] == 0.0
    assert _close(s["max_us"], 3.0)
    big = bench.latency_summary([1e9])     # 1000 s: clamped to the 60 s histogram range
    assert big["n"] == 1 and big["max_us"] <= 60e6 * (1 + HDR_REL)


def test_summary_from_meta_marks_missing_percentiles():
    s = bench.summary_from_meta({"p50": 10.0, "p99": 20.0, "max": 30.0}, 7, "x")
    assert bench.is_latency(s)
    assert (s["p50_us"], s["p99_us"], s["max_us"], s["n"]) == (10.0, 20.0, 30.0, 7)
    assert s["p90_us"] is None and s["p999_us"] is None and s["source"] == "x"
    assert bench.summary_from_meta(None, None, "y")["n"] == 0


def test_ratio():
    assert bench.ratio(3, 1.5) == 2.0
    assert bench.ratio(0, 2) == 0.0
    for a, b in ((None, 1), (1, None), (1, 0), (1, -1), (float("nan"), 1), (1, float("inf")), ("x", 1)):
        assert bench.ratio(a, b) is None


def _lat(p50, p99, mx=None, n=100):
    return {"p50_us": p50, "p90_us": None, "p99_us": p99, "p999_us": None, "max_us": mx or p99, "n": n}


def test_compute_ratios():
    floors = {"loop_1": {"lateness": _lat(50, 200)}, "loop_3": {"lateness": _lat(60, 400, 1000)},
              "af_unix_rtt": {"rtt": _lat(20, 50)},
              "zenoh_rtt": {"unixsock": {"rtt": _lat(100, 300), "one_way_est": _lat(50, 150)},
                            "tcp": {"rtt": _lat(150, 400), "one_way_est": _lat(75, 200)}},
              "cyclictest": {"available": False, "reason": "absent"}}
    run = {"processes": {"plant": {"lateness": _lat(100, 800, 2000)}},
           "links": {"joint_state": {"latency": _lat(75, 300)}},
           "loop_latency": {"estimate": _lat(250, 900)}}
    em = {"realtime_idle": run, "realtime_load": {"error": "failed"},
          "lockstep": {"processes": {"plant": {"lateness": _lat(0, 0)}}, "links": {},
                       "loop_latency": {"estimate": _lat(300, 600)}, "wall_per_tick_us": 500.0}}
    r = bench.compute_ratios(floors, em)
    lat = r["realtime_idle"]["lateness"]["plant"]
    assert lat["p50_vs_bare_loop_p50"] == 2.0
    assert lat["p99_vs_bare_loop_p99"] == 4.0
    assert lat["p99_vs_three_loops_p99"] == 2.0
    assert lat["max_vs_three_loops_max"] == 2.0
    link = r["realtime_idle"]["link_latency"]["joint_state"]
    assert link["p50_vs_zenoh_one_way_p50"] == 1.5 and link["p99_vs_zenoh_one_way_p99"] == 2.0
    assert r["realtime_idle"]["loop_latency"]["p50_vs_zenoh_rtt_p50"] == 2.5
    assert r["realtime_idle"]["loop_latency"]["p99_vs_zenoh_rtt_p99"] == 3.0
    assert "realtime_load" not in r                    # a failed run has no ratios
    assert r["lockstep"]["wall_per_tick_vs_zenoh_rtt_p50"] == 5.0
    assert r["lockstep"]["loop_latency"]["p50_vs_zenoh_rtt_p50"] == 3.0
    assert "lateness" not in r["lockstep"]            # no wake-ups in lock-step
    assert r["floors"]["three_loops_p99_vs_one_loop_p99"] == 2.0
    assert r["floors"]["zenoh_unixsock_rtt_p50_vs_af_unix_rtt_p50"] == 5.0
    assert r["floors"]["zenoh_tcp_rtt_p50_vs_unixsock_rtt_p50"] == 1.5
    assert r["floors"]["bare_loop_p99_vs_cyclictest_p99"] is None
    assert bench.compute_ratios({}, {})["floors"]["three_loops_p99_vs_one_loop_p99"] is None


CYCLICTEST_OUT = """\
# /dev/cpu_dma_latency set to 0us
000000 000000
000001 000000
000002 000010
000003 000070
000004 000015
000005 000004
# Total: 000000100
# Min Latencies: 00002
# Avg Latencies: 00003
# Max Latencies: 00120
# Histogram Overflows: 00001
# Histogram Overflow at cycle number:
# Thread 0: 00042
"""


def test_parse_cyclictest():
    r = bench.parse_cyclictest(CYCLICTEST_OUT)
    lat = r["latency"]
    assert bench.is_latency(lat) and lat["n"] == 100
    assert _close(lat["p50_us"], 3.0) and _close(lat["p90_us"], 4.0)
    assert _close(lat["p99_us"], 5.0) and _close(lat["p999_us"], 120.0)
    assert lat["max_us"] == 120.0
    assert (r["min_us"], r["avg_us"], r["max_us"], r["histogram_overflows"]) == (2, 3, 120, 1)


def _write_run(d: Path, n=300, seed=0):
    """A synthetic real-time run directory: timing_<name>.arrows and meta_<name>.json."""
    from common.record import Recorder
    rng = np.random.default_rng(seed)
    inputs = {"plant": ["joint_command"], "slave": ["joint_state", "master_command"],
              "master": ["slave_feedback"]}
    for name, links in inputs.items():
        cols = ["lateness_us", "wait_us", "compute_us"] + [f"age_ticks_{l}" for l in links]
        with Recorder(d / f"timing_{name}.arrows", cols, 100) as rec:
            for k in range(n):
                late = 1500.0 if k % 50 == 0 else float(rng.uniform(10, 80))
                ages = [float(k % 10 == 0) for _ in links]
                rec.append((k, k * 1e-3, late, float(rng.uniform(5, 20)), float(rng.uniform(50, 100)), *ages))
        meta = {"process": name, "mode": "realtime", "ticks": n, "wall_time_s": n * 1e-3 + 0.01,
                "error": None, "scheduling": {"policy": "SCHED_OTHER", "timer_slack_ns": 1},
                "timing": {"inputs": {l: {"fresh_input_rate": 0.9, "latency_us": {"p50": 400.0, "p99": 900.0,
                                                                                  "max": 2000.0},
                                          "received": n - 1, "rejected": {}} for l in links}}}
        (d / f"meta_{name}.json").write_text(json.dumps(meta))


def test_summarize_run_and_bench_schema(tmp_path):
    run = tmp_path / "emulator" / "realtime_idle"
    run.mkdir(parents=True)
    _write_run(run)
    s = bench.summarize_run(run)
    assert set(s["processes"]) == {"plant", "slave", "master"}
    plant = s["processes"]["plant"]
    assert plant["ticks"] == 300
    assert plant["overruns"] == 6                      # every 50th tick: 1500 + compute > 1000 µs
    assert math.isclose(plant["overrun_rate"], 6 / 300)
    assert set(s["links"]) == {"joint_command", "joint_state", "master_command", "slave_feedback"}
    jc = s["links"]["joint_command"]
    assert jc["receiver"] == "plant" and math.isclose(jc["fresh_input_rate"], 0.9)
    assert jc["latency"]["p50_us"] == 400.0 and jc["latency"]["p90_us"] is None
    ll = s["loop_latency"]
    assert ll["derived"] is True
    comp50 = s["processes"]["slave"]["compute"]["p50_us"]
    assert math.isclose(ll["estimate"]["p50_us"], 800.0 + comp50, abs_tol=1e-3)
    assert math.isclose(s["speed_x_realtime"], 0.3 / 0.31)

    ls = bench.summarize_run(run, mode="lockstep")
    assert ls["processes"]["plant"]["overruns"] == 0 and ls["loop_latency"]["derived"]

    rng = np.random.default_rng(2)
    loop = lambda: {"lateness_ns": rng.integers(10_000, 90_000, 500).tolist(), "skipped_ticks": 0}  # noqa: E731
    raw = {"loop_1": [loop()], "loop_3": [loop(), loop(), loop()],
           "cyclictest": {"available": False, "reason": "not installed"},
           "af_unix": {"rtt_us": rng.uniform(10, 30, 200).tolist(), "lost": 0, "size_bytes": 88},
           "zenoh": {"unixsock": {"rtt_us": rng.uniform(80, 300, 200).tolist(), "lost": 1, "size_bytes": 88},
                     "tcp": {"error": "RuntimeError: x"}}}
    floors = bench.summarize_floors(raw)
    assert floors["loop_3"]["processes"] == 3 and len(floors["loop_3"]["per_process"]) == 3
    assert floors["loop_3"]["lateness"]["n"] == 1500
    assert floors["zenoh_rtt"]["tcp"]["error"] == "RuntimeError: x"
    em = {"realtime_idle": s, "realtime_load": s, "lockstep": ls}
    machine = bench.machine_info()
    machine["run"] = {"quick": True, "started": "now", "runtime_s": 1.0, "notes": [], "errors": []}
    b = bench.build_bench(machine, floors, em)
    assert set(b) == {"machine", "floors", "emulator", "ratios"}
    text = json.dumps(b, default=bench._json_default)
    b2 = json.loads(text)
    lats = list(bench.iter_latencies(b2))
    assert len(lats) > 20
    for path, o in lats:
        assert set(LATENCY_KEYS) <= set(o), path
        assert isinstance(o["n"], int)
        assert set(o) - set(LATENCY_KEYS) <= {"source"}, path
    for key in ("cpu_count", "uname", "python", "packages", "scheduling"):
        assert key in b2["machine"]
    assert set(b2["machine"]["packages"]) >= {"eclipse-zenoh", "numpy", "rerun-sdk", "python-can"}
    assert b2["ratios"]["realtime_idle"]["lateness"]["plant"]["p99_vs_bare_loop_p99"] is not None
    md = bench.render_markdown(b, ["x.png"])
    assert "## Floors" in md and "## Ratios" in md and "joint_state" in md


def test_histograms_written(tmp_path):
    run = tmp_path / "emulator" / "realtime_idle"
    run.mkdir(parents=True)
    _write_run(run, n=200)
    raw = {"loop_1": [{"lateness_ns": list(range(1000, 200_000, 1000))}],
           "af_unix": {"rtt_us": [10.0, 12.0, 15.0]}}
    series, titles = bench.histogram_series(raw, tmp_path)
    files = bench.plot_histograms(tmp_path, series, titles)
    assert "floors_loop_lateness.png" in files and "emulator_lateness.png" in files
    for f in files:
        assert (tmp_path / f).stat().st_size > 1000


def test_bounded_real_floors(tmp_path):
    """One real run of the floors part with very small counts; structure only."""
    cfg = bench.BenchConfig(loop_ticks=200, loop3_ticks=200, cyclictest_loops=200, unix_pings=100,
                            zenoh_pings=100, warmup=10, run_emulator=False)
    b, rc = bench.run_bench(cfg, tmp_path, bench.Progress(quiet=True))
    on_disk = json.loads((tmp_path / "bench.json").read_text())
    assert set(on_disk) == {"machine", "floors", "emulator", "ratios"}
    fl = on_disk["floors"]
    assert fl["loop_1"]["lateness"]["n"] == 200
    assert fl["loop_3"]["lateness"]["n"] == 600
    assert bench.is_latency(fl["af_unix_rtt"]["rtt"])
    assert fl["af_unix_rtt"]["rtt"]["n"] + fl["af_unix_rtt"]["lost"] == 100
    for t in ("unixsock", "tcp"):
        z = fl["zenoh_rtt"][t]
        assert "error" not in z, z
        assert z["rtt"]["n"] + z["lost"] == 100
        assert bench.is_latency(z["one_way_est"])
    ct = fl["cyclictest"]
    assert ("available" in ct) and (ct["available"] or ct["reason"])
    assert rc == 0, on_disk["machine"]["run"]["errors"]
    assert (tmp_path / "bench.md").exists()
    assert (tmp_path / "floors_raw.npz").exists()
