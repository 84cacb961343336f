"""``teleop compare``: identical only with the same ticks, columns, period and values within
atol; the first line says why not; distinct exit codes (harness/compare.py)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import msgspec
import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pytest

from common import config
from harness.cli import main as teleop
from harness.compare import compare_runs, diff_runs
from conftest import PAPER

N = 10000                                  # the paper scenario's ticks (10 s at 1 ms)
SIGNALS = ("lambda_s_n", "lambda_hat_n", "x_s_m_0", "x_s_m_1", "q_s_rad_0")


def _arrays(n=N, period=0.001):
    k = np.arange(n, dtype=np.int64)
    t = k * period
    rng = np.random.default_rng(1)
    a = {"tick": k, "t_s": t}
    for i, c in enumerate(SIGNALS):
        a[c] = np.sin(t * (i + 1)) + rng.normal(0.0, 1e-3, n)
    return a


def _write(d: Path, a: dict, period=0.001, ticks=N, scenario=True) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    table = pa.table({c: pa.array(v) for c, v in a.items()})
    with pa.OSFile(str(d / "record.arrows"), "wb") as f, ipc.new_stream(f, table.schema) as w:
        w.write_table(table, max_chunksize=100)
    if scenario:
        sc = config.load(PAPER)
        sc = config.replace(sc, run=msgspec.structs.replace(sc.run, period_s=period,
                                                            duration_s=ticks * period))
        (d / "scenario.json").write_text(json.dumps(config.to_dict(sc)))
    return d


def _cut(a: dict, keep) -> dict:
    return {c: v[keep] for c, v in a.items()}


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("cmp") / "ref", _arrays())


def _run(capsys, *argv):
    """``teleop compare ...`` in-process: (exit status, stdout lines, stderr)."""
    capsys.readouterr()
    try:
        rc = teleop(["compare", *map(str, argv)])
    except SystemExit as e:                  # argparse errors
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out.splitlines(), out.err


def test_truncated_record_is_different_and_says_ticks_differ(ref, tmp_path, capsys):
    """The first 3000 ticks of the 10000-tick reference (its scenario.json still asks for
    10000): exit 1, and the first line names the missing ticks and the partial run."""
    b = _write(tmp_path / "b", _cut(_arrays(), slice(0, 3000)))
    rc, lines, _ = _run(capsys, ref, b)
    assert rc == 1
    assert lines[0].startswith("DIFFERENT: ticks differ: A has 10000 ticks (0..9999), "
                               "B has 3000 (0..2999); 7000 missing in B (3000..9999)"), lines[0]
    assert "B is a partial run (3000 of 10000 ticks recorded)" in lines[0]
    # the other way round, A is the short one
    rc, lines, _ = _run(capsys, b, ref)
    assert rc == 1 and "7000 missing in A" in lines[0] and "A is a partial run" in lines[0]


def test_partial_run_named_from_meta_error(ref, tmp_path, capsys):
    """Same ticks as the reference, but a process reported an error: still different."""
    b = _write(tmp_path / "b", _arrays())
    (b / "meta_slave.json").write_text(json.dumps({"error": "peer(s) ['plant'] gone"}))
    rc, lines, _ = _run(capsys, ref, b)
    assert rc == 1 and lines[0] == "DIFFERENT: B is a partial run (failed: slave: peer(s) ['plant'] gone)"


def test_dropped_tick_row_in_the_middle(ref, tmp_path, capsys):
    keep = np.ones(N, dtype=bool)
    keep[5000] = False
    b = _write(tmp_path / "b", _cut(_arrays(), keep))
    rc, lines, _ = _run(capsys, ref, b)
    assert rc == 1
    assert lines[0].startswith("DIFFERENT: ticks differ: A has 10000 ticks (0..9999), "
                               "B has 9999 (0..4999, 5001..9999); 1 missing in B (5000)"), lines[0]
    # the values on the common ticks are equal, and listed
    assert any(ln.startswith("lambda_s_n ") for ln in lines)
    assert lines[-1].startswith("9999 common ticks")


def test_dropped_column(ref, tmp_path, capsys):
    a = _arrays()
    del a["lambda_hat_n"]
    b = _write(tmp_path / "b", a)
    rc, lines, _ = _run(capsys, ref, b)
    assert rc == 1 and lines[0] == "DIFFERENT: columns only in A: lambda_hat_n"
    rc, lines, _ = _run(capsys, b, ref)
    assert rc == 1 and lines[0] == "DIFFERENT: columns only in B: lambda_hat_n"


def test_period_mismatch_from_scenario_and_from_t_s(ref, tmp_path, capsys):
    b = _write(tmp_path / "b", _arrays(period=0.0005), period=0.0005)
    rc, lines, _ = _run(capsys, ref, b)
    assert rc == 1 and lines[0].startswith("DIFFERENT: period mismatch: 0.001 s vs 0.0005 s"), lines[0]
    # without scenario.json the period is the t_s spacing
    c = _write(tmp_path / "c", _arrays(period=0.0005), scenario=False)
    rc, lines, _ = _run(capsys, ref, c)
    assert rc == 1 and lines[0].startswith("DIFFERENT: period mismatch: 0.001 s vs 0.0005 s"), lines[0]
    assert "B from t_s" in lines[0]


def test_identical_copies_exit_0(ref, tmp_path, capsys):
    b = tmp_path / "copy"
    shutil.copytree(ref, b)
    rc, lines, _ = _run(capsys, ref, b)
    assert rc == 0
    assert lines[0] == f"IDENTICAL: {N} ticks, {len(SIGNALS) + 1} signals, all within atol = 0"
    assert lines[-1] == f"{N} common ticks, {len(SIGNALS) + 1} signals, 0 above atol = 0"
    # the same directory against itself, and the library call
    assert compare_runs(ref, ref) == 0
    diffs, n, only = diff_runs(ref, b)
    assert n == N and only == [] and set(diffs.values()) == {0.0}


def test_tiny_perturbation_within_atol_and_listed_first(ref, tmp_path, capsys):
    a = _arrays()
    a["x_s_m_1"] = a["x_s_m_1"].copy()
    a["x_s_m_1"][4321] += 1e-9
    b = _write(tmp_path / "b", a)
    rc, lines, _ = _run(capsys, ref, b, "--atol", "1e-6")
    assert rc == 0 and lines[0].startswith("IDENTICAL: 10000 ticks"), lines[0]
    assert lines[1].split()[0] == "x_s_m_1" and "at tick 4321" in lines[1]
    rc, lines, _ = _run(capsys, ref, b)
    assert rc == 1
    assert lines[0].startswith("DIFFERENT: 1 signal above atol = 0 (worst x_s_m_1: "), lines[0]
    assert lines[1].split()[0] == "x_s_m_1" and lines[1].endswith("at tick 4321  > atol")
    # the rest are 0, sorted by name
    rest = [ln.split()[0] for ln in lines[2:-1]]
    assert rest == sorted(rest) and len(rest) == len(SIGNALS)


def test_signals_sorted_worst_first_ties_by_name(ref, tmp_path, capsys):
    a = _arrays()
    for c, d in (("x_s_m_0", 1e-3), ("q_s_rad_0", 1e-3), ("lambda_s_n", 0.5)):
        a[c] = a[c] + d
    b = _write(tmp_path / "b", a)
    rc, lines, _ = _run(capsys, ref, b)
    assert rc == 1 and "3 signals above atol" in lines[0]
    names = [ln.split()[0] for ln in lines[1:-1]]
    assert names[:3] == ["lambda_s_n", "q_s_rad_0", "x_s_m_0"]


def test_nan_equals_nan_but_not_a_number(ref, tmp_path, capsys):
    a = _arrays()
    a["lambda_hat_n"] = a["lambda_hat_n"].copy()
    a["lambda_hat_n"][10] = np.nan
    r1 = _write(tmp_path / "r1", a)
    r2 = _write(tmp_path / "r2", {c: v.copy() for c, v in a.items()})
    rc, lines, _ = _run(capsys, r1, r2)
    assert rc == 0, lines
    rc, lines, _ = _run(capsys, ref, r2, "--atol", "1e3")
    assert rc == 1 and "worst lambda_hat_n: inf at tick 10" in lines[0], lines[0]


def test_bad_atol_is_an_argparse_error(ref, capsys):
    for bad in ("-1", "nan", "inf", "x"):
        rc, _, err = _run(capsys, ref, ref, "--atol", bad)
        assert rc == 2 and "argument --atol" in err, err
    assert compare_runs(ref, ref, atol=-1.0) == 2


def test_window_on_a_truncated_run(ref, tmp_path, capsys):
    b = _write(tmp_path / "b", _cut(_arrays(), slice(0, 3000)))
    for w in ("0:3000", ":3000", "1000:2000", ":", "1000:"):
        rc, lines, _ = _run(capsys, ref, b, "--window", w)
        assert rc == 0, (w, lines[:2])
        assert lines[0].startswith("IDENTICAL: "), lines[0]
        assert "B is a partial run" in lines[1]
    rc, lines, _ = _run(capsys, ref, b, "--window", "0:3000")
    assert lines[0] == f"IDENTICAL: 3000 ticks in the window 0..2999, {len(SIGNALS) + 1} signals, all within atol = 0"
    # a window past the end of B: B lacks those ticks
    rc, lines, _ = _run(capsys, ref, b, "--window", "2000:4000")
    assert rc == 1 and lines[0].startswith("DIFFERENT: ticks differ in the window 2000..3999: B lacks 1000"), lines[0]
    # a gap inside the window is a difference too
    keep = np.ones(3000, dtype=bool)
    keep[1500] = False
    g = _write(tmp_path / "g", _cut(_arrays(), np.flatnonzero(keep)))
    rc, lines, _ = _run(capsys, ref, g, "--window", ":3000")
    assert rc == 1 and "B lacks 1 of the window's 3000 ticks (1500)" in lines[0]
    # a window without common ticks cannot be compared; a malformed one is a usage error
    rc, _, err = _run(capsys, ref, b, "--window", "20000:30000")
    assert rc == 2 and "holds no tick" in err
    for bad in ("3000:1000", "a:b", "5", "-1:"):
        rc, _, err = _run(capsys, ref, b, "--window", bad)
        assert rc == 2 and "argument --window" in err, (bad, err)


def test_parse_window():
    from harness.compare import parse_window
    assert parse_window("10:20") == (10, 20)
    assert parse_window(":20") == (None, 20)
    assert parse_window("10:") == (10, None)
    assert parse_window(":") == (None, None)


def test_unreadable_run_exits_2(ref, tmp_path, capsys):
    rc, _, err = _run(capsys, ref, tmp_path / "nope")
    assert rc == 2 and "cannot read run B" in err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "record.arrows").write_bytes(b"not arrow")
    rc, _, err = _run(capsys, bad, ref)
    assert rc == 2 and "cannot read run A" in err


def test_real_reference_record(tmp_path, capsys):
    """A short in-process reference run against a copy and against its first 150 ticks."""
    from harness import sim
    ref = tmp_path / "ref"
    sim.run_reference(config.load(PAPER), ref, progress=False, ticks=300)
    cp = tmp_path / "cp"
    shutil.copytree(ref, cp)
    rc, lines, _ = _run(capsys, ref, cp)
    assert rc == 0 and lines[0].startswith("IDENTICAL: 300 ticks"), lines[0]
    t = ipc.open_stream(str(ref / "record.arrows")).read_all().slice(0, 150)
    cut = tmp_path / "cut"
    cut.mkdir()
    shutil.copy(ref / "scenario.json", cut / "scenario.json")
    with pa.OSFile(str(cut / "record.arrows"), "wb") as f, ipc.new_stream(f, t.schema) as w:
        w.write_table(t)
    rc, lines, _ = _run(capsys, ref, cut)
    assert rc == 1 and lines[0].startswith("DIFFERENT: ticks differ: A has 300 ticks (0..299), "
                                           "B has 150 (0..149); 150 missing in B"), lines[0]
    rc, lines, _ = _run(capsys, ref, cut, "--window", ":150")
    assert rc == 0, lines[:2]


def test_an_infinity_equals_itself_but_nothing_else(ref, tmp_path, capsys):
    """A diverged run compared with itself is identical: -inf == -inf (inf - inf is NaN, which
    must not count as a difference); +inf against -inf or against a number differs by inf."""
    a = _arrays()
    a["lambda_hat_n"] = a["lambda_hat_n"].copy()
    a["lambda_hat_n"][10] = -np.inf
    a["lambda_hat_n"][11] = np.inf
    r1 = _write(tmp_path / "r1", a)
    r2 = _write(tmp_path / "r2", {c: v.copy() for c, v in a.items()})
    rc, lines, _ = _run(capsys, r1, r2)
    assert rc == 0 and lines[0].startswith("IDENTICAL"), lines
    b = {c: v.copy() for c, v in a.items()}
    b["lambda_hat_n"][11] = -np.inf
    rc, lines, _ = _run(capsys, r1, _write(tmp_path / "r3", b), "--atol", "1e3")
    assert rc == 1 and "worst lambda_hat_n: inf at tick 11" in lines[0], lines[0]
    rc, lines, _ = _run(capsys, ref, r2, "--atol", "1e3")
    assert rc == 1 and "worst lambda_hat_n: inf at tick 10" in lines[0], lines[0]
