"""``teleop sweep --cluster`` (harness/cluster.py) on a real local Dask cluster: a scheduler
and two worker processes, all on 127.0.0.1, no dashboard.  The cells compute what the local
path computes, a resumed sweep skips its finished cells, a cell that raised or whose worker
died is named, and a bad address or a missing Dask fails at once with one clear line."""
from __future__ import annotations

import json
import logging
import os
import sys

import pytest

from conftest import PAPER
from common import config
from harness import cli, cluster, sweep

BASE = config.load(PAPER)
TICKS = 1100
SETS = ["links.master_to_slave=0,2,4,6"]                  # 4 cells of the paper scheme


@pytest.fixture(scope="module")
def dask_cluster():
    """A LocalCluster on loopback (scheduler in this process, two spawned workers); closed,
    and any child it left behind killed by its pid, however the tests end."""
    import dask
    import psutil
    from distributed import LocalCluster
    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    listening = _listening(me)
    # allowed-failures 0: a task whose worker died is failed at once (KilledWorker), not retried.
    # No dashboard; the scheduler's HTTP server (health routes, always started) on loopback too.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        lc = LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                          silence_logs=logging.CRITICAL)
    try:
        assert lc.scheduler_address.startswith("tcp://127.0.0.1:")
        workers = [p for p in me.children(recursive=True) if p.pid not in before]
        ours = (_listening(me) - listening) | {a for p in workers for a in _listening(p)}
        assert len(ours) >= 5 and {ip for ip, _ in ours} == {"127.0.0.1"}, ours
        yield lc
    finally:
        lc.close()
        left = [p for p in me.children(recursive=True) if p.pid not in before]
        _, alive = psutil.wait_procs(left, timeout=5)
        for p in alive:
            p.kill()


def _listening(proc) -> set[tuple[str, int]]:
    """The (address, port) pairs that ``proc`` listens on (TCP)."""
    import psutil
    return {(c.laddr.ip, c.laddr.port) for c in proc.net_connections("tcp") if c.status == psutil.CONN_LISTEN}


def _results(out) -> dict:
    """cell id -> its result.json without the wall time, and the files of its run dir."""
    res = {}
    for d in sorted((out / "cells").iterdir()):
        r = json.loads((d / "result.json").read_text())
        r.pop("wall_time_s")
        res[d.name] = (r, sorted(p.name for p in (d / "run").iterdir()))
    return res


def test_cluster_cells_equal_local_and_resume(dask_cluster, tmp_path, capsys):
    addr = dask_cluster.scheduler_address
    local = sweep.sweep(BASE, SETS, tmp_path / "local", ticks=TICKS, progress=False)
    dist = sweep.sweep(BASE, SETS, tmp_path / "dist", ticks=TICKS, progress=False, cluster=addr)
    assert (dist["cells"], dist["ran"]) == (4, 4)
    assert dist["rows"] == local["rows"]
    assert _results(tmp_path / "dist") == _results(tmp_path / "local")
    assert all(r["status"] in ("ok", "degraded") for r in dist["rows"])
    for name in ("sweep.csv", "sweep.md"):
        assert (tmp_path / "dist" / name).read_text() == (tmp_path / "local" / name).read_text()
    # resumed through the CLI, one delay more: only its cell runs, on the cluster
    argv = ["sweep", "--scenario", str(PAPER), "--ticks", str(TICKS), "--quiet", "--cluster", addr,
            "--out", str(tmp_path / "dist"), "--set", "links.master_to_slave=0,2,4,6,8"]
    assert cli.main(argv) == 0
    assert "5 cells (1 run, 4 already done)" in capsys.readouterr().out
    again = json.loads((tmp_path / "dist" / "sweep.json").read_text())
    assert again["rows"][:4] == local["rows"]


def test_a_study_on_the_cluster_equals_the_local_study(dask_cluster, tmp_path, capsys):
    """``teleop study delay --cluster``: the study's cells as tasks; the same rows as the local
    study; run again, nothing runs."""
    argv = ["study", "delay", "--scenario", str(PAPER), "--ticks", "400", "--quiet", "--delays", "0,3",
            "--schemes", "paper,direct"]
    assert cli.main(argv + ["--out", str(tmp_path / "local")]) == 0
    for _ in range(2):
        assert cli.main(argv + ["--out", str(tmp_path / "dist"), "--cluster", dask_cluster.scheduler_address]) == 0
    local, dist = (json.loads((tmp_path / d / "study.json").read_text()) for d in ("local", "dist"))
    assert dist["rows"] == local["rows"] and len(dist["rows"]) == 4
    assert (dist["ran"], dist["skipped"]) == (0, 4)
    assert (tmp_path / "dist" / "sweep.csv").read_text() == (tmp_path / "local" / "sweep.csv").read_text()
    capsys.readouterr()
    assert cli.main(["study", "transparency", "--cluster", dask_cluster.scheduler_address,
                     "--out", str(tmp_path / "t")]) == 2
    assert "--cluster: only for teleop study delay and loss" in capsys.readouterr().err


def _boom(sc_dict: dict, keep_records: bool = False, mode: str = "reference"):
    """A task that raises for the cells of delay 3 (runs on a worker)."""
    if sc_dict["links"]["master_to_slave"] == 3:
        raise RuntimeError("boom in the cell")
    from harness.cluster import run_cell
    return run_cell(sc_dict, keep_records, mode)


def _die(sc_dict: dict, keep_records: bool = False, mode: str = "reference"):
    """A task that kills its worker process."""
    os._exit(3)


def test_failed_cells_are_named_and_run_again(dask_cluster, tmp_path, monkeypatch):
    addr, out = dask_cluster.scheduler_address, tmp_path / "s"
    sets = ["links.master_to_slave=0,3"]
    ids = [sweep.cell_id(i, c) for i, c in enumerate(sweep.grid(BASE, sets))]
    monkeypatch.setattr(cluster, "run_cell", _boom)
    with pytest.raises(cluster.ClusterError, match=rf"1 of 2 cells .*{ids[1]}: RuntimeError: boom in the cell"):
        sweep.sweep(BASE, sets, out, ticks=TICKS, progress=False, cluster=addr)
    assert (out / "cells" / ids[0] / "result.json").exists()
    assert not (out / "cells" / ids[1] / "result.json").exists()
    assert "boom in the cell" in (out / "cells" / ids[1] / "error.txt").read_text()
    monkeypatch.undo()
    res = sweep.sweep(BASE, sets, out, ticks=TICKS, progress=False, cluster=addr)
    assert (res["ran"], res["skipped"]) == (1, 1)
    assert not (out / "cells" / ids[1] / "error.txt").exists()
    # a worker that dies under its cell: Dask's KilledWorker, named by the cell
    monkeypatch.setattr(cluster, "run_cell", _die)
    dead = sweep.cell_id(0, sweep.grid(BASE, ["links.master_to_slave=9"])[0])
    with pytest.raises(cluster.ClusterError, match=rf"{dead}: KilledWorker"):
        sweep.sweep(BASE, ["links.master_to_slave=9"], tmp_path / "k", ticks=TICKS, progress=False,
                    cluster=addr)


def test_bad_address_and_no_dask_fail_at_once(tmp_path, monkeypatch):
    with pytest.raises(cluster.ClusterError, match=r"--cluster tcp://127.0.0.1:1: no Dask scheduler "
                                                   r"answered within 1 s"):
        cluster.connect("tcp://127.0.0.1:1", timeout=1)
    with pytest.raises(cluster.ClusterError, match="--cluster 127.0.0.1: .*missing port"):
        sweep.sweep(BASE, ["links.master_to_slave=0"], tmp_path / "a", progress=False, cluster="127.0.0.1")
    monkeypatch.setitem(sys.modules, "distributed", None)              # as if not installed
    with pytest.raises(cluster.ClusterError, match=r"install the project's `cluster` extra"):
        sweep.sweep(BASE, ["links.master_to_slave=0"], tmp_path / "b", progress=False,
                    cluster="tcp://127.0.0.1:8786")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
