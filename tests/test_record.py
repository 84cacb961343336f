"""Tests of common.record (Arrow IPC stream records) and of the partial-run handling of
harness.report.

Truncated files are made by cutting a finished record at byte offsets measured while it was
written (the file size after each flushed batch), so a cut "in the middle of the last batch"
is known to leave exactly the earlier batches intact.
"""
from __future__ import annotations

import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pytest

from common import config
from common.record import Recorder, merge_on_tick, read_table, to_arrays
from harness import report, sim
from conftest import PAPER


def rows(n: int, start: int = 0):
    for k in range(start, start + n):
        yield (k, k * 1e-3, np.sin(0.1 * k), float(k) ** 0.5, -1.0 / (k + 1))


def write(path, n: int, flush: int, cols=("a", "b", "c"), start: int = 0):
    """Write n rows; return the file size after every flushed batch and at the end."""
    sizes = []
    with Recorder(path, list(cols), flush, {"mode": "test"}) as rec:
        for r in rows(n, start):
            before = rec.rows_written
            rec.append(r)
            if rec.rows_written != before:
                sizes.append(os.path.getsize(path))
    return sizes, os.path.getsize(path)


def truncate(src, dst, size: int):
    dst.write_bytes(src.read_bytes()[:size])


# --------------------------------------------------------------------------- round trip
def test_round_trip(tmp_path):
    p = tmp_path / "r.arrows"
    sizes, _ = write(p, 53, 10)
    assert len(sizes) == 5                                  # 5 full batches, 3 rows at close
    t, complete = read_table(p)
    assert complete
    assert t.column_names == ["tick", "t_s", "a", "b", "c"]
    assert t.schema.field("tick").type == pa.int64()
    assert all(t.schema.field(c).type == pa.float64() for c in t.column_names[1:])
    assert t.schema.metadata == {b"mode": b"test"}
    a = to_arrays(t)
    expected = np.array(list(rows(53)))
    np.testing.assert_array_equal(a["tick"], np.arange(53))
    for i, c in enumerate(t.column_names):
        np.testing.assert_array_equal(a[c], expected[:, i])     # bit-exact float64
    # readable by plain pyarrow as the module docstring promises
    with pa.OSFile(str(p), "rb") as f:
        assert ipc.open_stream(f).read_all().equals(t)


def test_batches_are_on_disk_before_close(tmp_path):
    """A reader can open a run that is still being written: after each flush the batches so
    far are readable."""
    p = tmp_path / "live.arrows"
    rec = Recorder(p, ["a", "b", "c"], 10)
    for r in rows(25):
        rec.append(r)
    t, _ = read_table(p)
    assert t.num_rows == 20
    rec.close()
    t, complete = read_table(p)
    assert complete and t.num_rows == 25
    rec.close()                                             # idempotent


def test_file_cut_in_the_last_batch_keeps_the_complete_batches(tmp_path):
    p = tmp_path / "r.arrows"
    sizes, full = write(p, 35, 10)                          # batches 10, 10, 10, then 5 at close
    assert len(sizes) == 3
    for cut in (sizes[2] + 1, (sizes[2] + full) // 2, full - 20):
        q = tmp_path / f"cut{cut}.arrows"
        truncate(p, q, cut)
        t, complete = read_table(q)
        assert not complete
        assert t.num_rows == 30
        np.testing.assert_array_equal(to_arrays(t)["tick"], np.arange(30))
        np.testing.assert_array_equal(to_arrays(t)["a"], np.array(list(rows(30)))[:, 2])
    # cut inside the first batch: schema only, no rows, incomplete
    q = tmp_path / "cut_first.arrows"
    truncate(p, q, sizes[0] - 7)
    t, complete = read_table(q)
    assert not complete and t.num_rows == 0 and t.column_names[:2] == ["tick", "t_s"]


def test_not_a_record_is_rejected(tmp_path):
    q = tmp_path / "junk.arrows"
    q.write_bytes(b"this is not arrow")
    with pytest.raises(ValueError, match="not an Arrow IPC stream"):
        read_table(q)
    q.write_bytes(b"")
    with pytest.raises(ValueError):
        read_table(q)


def test_file_cut_at_a_batch_boundary_is_incomplete(tmp_path):
    p = tmp_path / "r.arrows"
    sizes, full = write(p, 35, 10)
    q = tmp_path / "cut.arrows"
    truncate(p, q, sizes[2])
    t, complete = read_table(q)
    assert t.num_rows == 30
    assert not complete


def test_duplicate_column_names_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="duplicate") as ei:
        Recorder(tmp_path / "d.arrows", ["a", "b", "a", "c", "c"])
    assert "'a'" in str(ei.value) and "'c'" in str(ei.value)


@pytest.mark.parametrize("reserved", ["tick", "t_s"])
def test_reserved_column_names_are_rejected(reserved, tmp_path):
    with pytest.raises(ValueError):
        Recorder(tmp_path / "d.arrows", [reserved, "x"])


def test_row_of_wrong_length_is_rejected(tmp_path):
    rec = Recorder(tmp_path / "w.arrows", ["a", "b"], 2)
    rec.append((0, 0.0, 1.0, 2.0))
    with pytest.raises(ValueError, match="4"):
        rec.append((1, 0.001, 1.0))


def test_merge_on_tick_is_an_inner_join(tmp_path):
    pa_, pb = tmp_path / "a.arrows", tmp_path / "b.arrows"
    write(pa_, 30, 7, cols=("x0", "x1", "x2"))
    write(pb, 30, 7, cols=("y0", "y1", "y2"), start=5)
    ta, _ = read_table(pa_)
    tb, _ = read_table(pb)
    m = to_arrays(merge_on_tick([ta, tb]))
    np.testing.assert_array_equal(m["tick"], np.arange(5, 30))
    np.testing.assert_array_equal(m["x0"], m["y0"])         # same generator, same tick
    np.testing.assert_array_equal(m["t_s"], np.arange(5, 30) * 1e-3)


# --------------------------------------------------------------------------- partial runs in report
@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """300 ticks of the paper scenario (flushed every 100 ticks), stopped early: its
    scenario.json is the full 10 s scenario, as a run that died after 300 ticks leaves."""
    import json as _json
    d = tmp_path_factory.mktemp("short")
    sc = config.load(PAPER)
    sim.run_reference(sc, d, progress=False, ticks=300)
    (d / "scenario.json").write_text(_json.dumps(config.to_dict(sc)))
    return d


def test_report_marks_a_truncated_record_partial(short_run, tmp_path):
    d = tmp_path / "cut"
    d.mkdir()
    for name in ("scenario.json", "run.json"):
        (d / name).write_bytes((short_run / name).read_bytes())
    src = short_run / "record.arrows"
    t_full, complete = read_table(src)
    assert complete and t_full.num_rows == 300
    data = src.read_bytes()
    probe = d / "probe.arrows"

    def rows_at(size):
        probe.write_bytes(data[:size])
        return read_table(probe)[0].num_rows

    def first_size_with(n_rows):                              # binary search on the cut
        lo, hi = 0, len(data)
        while lo < hi:
            mid = (lo + hi) // 2
            if rows_at(mid) >= n_rows:
                hi = mid
            else:
                lo = mid + 1
        return lo

    end2, end3 = first_size_with(200), first_size_with(300)   # ends of batches 2 and 3
    assert rows_at(end2 - 1) == 100 and rows_at(end3 - 1) == 200
    probe.unlink()
    (d / "record.arrows").write_bytes(data[:(end2 + end3) // 2])
    m = report.report(d, figs=False)
    assert m["partial"] is True
    assert m["partial_reason"] == "record file cut short"
    assert m["ticks"] == 200
    assert json.loads((d / "metrics.json").read_text())["partial"] is True


def test_report_marks_a_short_complete_record_partial(short_run):
    m = report.report(short_run, figs=False)
    assert m["partial"] is True
    assert m["ticks"] == 300
    assert m["partial_reason"] == "300 of 10000 ticks recorded"


def test_report_merges_per_process_records_and_flags_a_cut_part(short_run, tmp_path):
    """Per-process records (record_*.arrows) are merged on tick; one part cut short makes
    the run partial and the merge keeps only the ticks every part holds."""
    t, _ = read_table(short_run / "record.arrows")
    a = to_arrays(t)
    names = t.column_names[2:]
    half = len(names) // 2
    d = tmp_path / "multi"
    d.mkdir()
    (d / "scenario.json").write_bytes((short_run / "scenario.json").read_bytes())
    parts = {"record_plant.arrows": names[:half], "record_slave.arrows": names[half:]}
    sizes = {}
    for fname, cols in parts.items():
        with Recorder(d / fname, list(cols), 100) as rec:
            for k in range(300):
                rec.append((int(a["tick"][k]), float(a["t_s"][k])) + tuple(float(a[c][k]) for c in cols))
                if k == 199:
                    sizes[fname] = os.path.getsize(d / fname)
    arrays, complete, _ = report.load_run(d)
    assert complete and len(arrays["tick"]) == 300
    for c in names:
        np.testing.assert_array_equal(arrays[c], a[c])
    full = (d / "record_slave.arrows").read_bytes()
    cut = sizes["record_slave.arrows"] + (len(full) - sizes["record_slave.arrows"]) // 2
    (d / "record_slave.arrows").write_bytes(full[:cut])
    arrays, complete, _ = report.load_run(d)
    assert not complete and len(arrays["tick"]) == 200
    m = report.report(d, figs=False)
    assert m["partial"] and m["partial_reason"] == "record file cut short"
