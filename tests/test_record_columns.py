"""Record batches are built without pandas (``record.arrow_columns``): the same Arrow columns
as ``pa.array`` would give, and no pandas import in a recording process."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest

from common.record import arrow_columns
from conftest import ROOT


def test_columns_equal_pa_array_bit_for_bit():
    rows = np.array([[0, 0.0, 1.5, np.nan], [1, 1e-3, -np.inf, 2.0 ** -1074],
                     [2 ** 52, 2e-3, 0.0, -0.0]])
    mt = np.ascontiguousarray(rows.T)
    got = arrow_columns(mt)
    want = [pa.array(mt[0].astype(np.int64))] + [pa.array(mt[i]) for i in range(1, 4)]
    assert [c.type for c in got] == [pa.int64()] + [pa.float64()] * 3
    for g, w in zip(got, want):
        assert g.null_count == 0 and len(g) == 3
        # the bytes, so that NaN, -0.0 and the subnormal compare exactly
        assert g.buffers()[1].to_pybytes() == w.buffers()[1].to_pybytes()
    assert got[0].to_pylist() == [0, 1, 2 ** 52]


@pytest.mark.skipif(importlib.util.find_spec("pandas") is None, reason="pandas is not installed: "
                    "nothing for pa.array to import")
@pytest.mark.parametrize("kind, processes", [("Recorder", 1), ("RingRecorder", 2)])
def test_a_recording_process_does_not_import_pandas(tmp_path, kind, processes):
    """pa.array imports pandas on its first call (0.5 s of CPU); the record writers used to
    pay that during the run.  Python's import log (PYTHONPROFILEIMPORTTIME, inherited by the
    ring's writer process, whose stderr is ours) must show pyarrow imported by every
    recording process and pandas by none."""
    path = tmp_path / "r.arrows"
    code = f"""
from common.record import Recorder, read_table
from common.ring import RingRecorder
r = {kind}({str(path)!r}, ["a", "b"], 10)
for k in range(35):
    r.append((k, k * 1e-3, float(k), -float(k)))
r.close()
t, complete = read_table({str(path)!r})
assert complete and t.num_rows == 35, (complete, t.num_rows)
"""
    env = {**os.environ, "PYTHONPROFILEIMPORTTIME": "1"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    imported = [line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines()
                if line.startswith("import time:")]
    assert imported.count("pyarrow") == processes
    assert not [m for m in imported if m == "pandas" or m.startswith("pandas.")]
