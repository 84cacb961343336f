"""``teleop sweep`` (harness/sweep.py): the grid parser's errors name the key or the value
before anything runs, tied keys, seeds, and a resumed sweep skips its finished cells."""
from __future__ import annotations

import csv
import json

import pytest

from conftest import PAPER
from common import config
from harness import sweep

BASE = config.load(PAPER)


@pytest.mark.parametrize("sets, match", [
    (["links.master_to_slav=1"], "unknown scenario key 'links.master_to_slav'"),
    (["links.master_to_slave=-1"], r"links.master_to_slave=-1 .*\$\.links\.master_to_slave"),
    (["scheme.kind=paper,bogus"], r"scheme.kind='bogus' .*\$\.scheme\.kind"),
    (["links=3"], "'links' is a section"),
    (["nokey"], "expected KEY=V1,V2"),
    (["links.master_to_slave=1", "links.master_to_slave+links.slave_to_master=2"], "given twice"),
    (["links.master_to_slave=1,"], "empty value"),
])
def test_grid_errors_name_the_key_or_value(sets, match, tmp_path):
    with pytest.raises(sweep.SweepError, match=match):
        sweep.sweep(BASE, sets, tmp_path / "s", progress=False)
    assert not (tmp_path / "s").exists()            # failed before anything ran


def test_grid_ties_keys_and_multiplies_seeds():
    cells = sweep.grid(BASE, ["links.master_to_slave+links.slave_to_master=0,5",
                              "scheme.kind=paper,wave", "scheme.force=estimated"], seeds=2)
    assert len(cells) == 2 * 2 * 2
    for c in cells:
        links = c["scenario"]["links"]
        assert links["master_to_slave"] == links["slave_to_master"] == c["params"]["links.master_to_slave"]
        assert {c["scenario"]["channel"][ln]["seed"] for ln in sweep.CHANNEL_LINKS} == {c["seed"]}
    assert [c["params"]["scheme.kind"] for c in cells[:4]] == ["paper", "paper", "wave", "wave"]
    assert sweep.parse_set('scheme.kind="tdpa",direct') == (("scheme.kind",), ["tdpa", "direct"])
    assert sweep.parse_set("plant.project=true")[1] == [True]


def test_resume_skips_finished_cells(tmp_path):
    out = tmp_path / "sw"
    a = sweep.sweep(BASE, ["links.master_to_slave=0,3"], out, ticks=1100, progress=False)
    assert (a["cells"], a["ran"]) == (2, 2)
    first = {r["cell"]: r for r in a["rows"]}
    b = sweep.sweep(BASE, ["links.master_to_slave=0,3"], out, ticks=1100, progress=False)
    assert (b["ran"], b["skipped"]) == (0, 2) and b["rows"] == a["rows"]
    c = sweep.sweep(BASE, ["links.master_to_slave=0,3,6"], out, ticks=1100, progress=False)
    assert (c["ran"], c["skipped"]) == (1, 2)
    assert all(first[r["cell"]] == r for r in c["rows"] if r["cell"] in first)
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [r["links.master_to_slave"] for r in rows] == ["0", "3", "6"]
    assert all(r["status"] in ("ok", "degraded") for r in rows)
    assert json.loads((out / "sweep.json").read_text())["cells"] == 3
    assert (out / "sweep.md").read_text().count("\n") == 2 + 3
    # the same grid on another base (or in another mode) into it: refused before any cell runs
    with pytest.raises(sweep.SweepError, match=r"not the one asked for now \(its scenario differs at "
                                               r"run.duration_s\).*new --out"):
        sweep.sweep(BASE, ["links.master_to_slave=0,3,6"], out, ticks=1200, progress=False)
    with pytest.raises(sweep.SweepError, match="ran in --mode reference, not lockstep"):
        sweep.sweep(BASE, ["links.master_to_slave=0"], out, ticks=1100, progress=False, mode="lockstep")
    assert json.loads((out / "sweep.json").read_text())["cells"] == 3


def test_lockstep_cells_equal_the_reference_cells_and_the_outputs(tmp_path):
    """--mode lockstep runs each cell as three processes; its metrics equal the reference
    cell's exactly (TDPA with delays: the lock-step equality of the nodes themselves is
    tests/test_multiprocess.py's); the parquet table holds what the CSV does, typed; the
    figure is written."""
    import pyarrow.parquet as pq
    sets = ["scheme.kind=tdpa"]
    base = config.replace(BASE, links=config.Links(master_to_slave=4, slave_to_master=3))
    ref = sweep.sweep(base, sets, tmp_path / "ref", ticks=300, progress=False, figures=False)
    ls = sweep.sweep(base, sets, tmp_path / "ls", ticks=300, progress=False, mode="lockstep")
    assert ls["sweep"]["mode"] == "lockstep" and ls["cells"] == 1
    for a, b in zip(ref["rows"], ls["rows"]):
        assert a == b, (a, b)
    for cid in (r["cell"] for r in ls["rows"]):
        run = tmp_path / "ls" / "cells" / cid / "run"
        assert {p.name for p in run.glob("meta_*.json")} == {"meta_plant.json", "meta_slave.json",
                                                                "meta_master.json"}
        assert not list(run.glob("*.rrd"))                       # --no-rerun: no recording
        res = json.loads((run.parent / "result.json").read_text())
        assert res["mode"] == "lockstep"
        assert config.load(run.parent / "scenario_in.json").run.ticks == 300
    t = pq.read_table(tmp_path / "ls" / "sweep.parquet").to_pylist()
    assert [r["cell"] for r in t] == [r["cell"] for r in ls["rows"]]
    assert t[0]["scheme.kind"] == "tdpa" and t[0]["seed"] == 1
    assert t[0]["force_err_rms_n"] == ls["rows"][0]["force_err_rms_n"] and isinstance(t[0]["stable"], bool)
    assert (tmp_path / "ls" / "sweep.png").stat().st_size > 10_000
    assert not (tmp_path / "ref" / "sweep.png").exists()


@pytest.mark.parametrize("kw, words", [({"jobs": 2}, "drop --jobs 2"),
                                        ({"cluster": "tcp://127.0.0.1:1"}, "drop --cluster")])
def test_realtime_cells_run_one_at_a_time(tmp_path, kw, words):
    with pytest.raises(sweep.SweepError, match=f"--mode realtime runs one cell at a time.*{words}"):
        sweep.sweep(BASE, ["scheme.kind=paper,direct"], tmp_path / "s", mode="realtime",
                    progress=False, **kw)
    assert not (tmp_path / "s").exists()                # refused before anything ran


def test_a_realtime_cell_reports_its_verdict_and_timing(tmp_path):
    """--mode realtime: three processes at 1 kHz per cell; the row carries the run's own
    verdict (metrics.json) and the lowest fresh-input rate over every process's links
    (meta_<process>.json), with the link it belongs to."""
    res = sweep.sweep(BASE, ["scheme.kind=direct"], tmp_path / "rt", ticks=300, progress=False,
                      mode="realtime", figures=False)
    (row,) = res["rows"]
    run = tmp_path / "rt" / "cells" / row["cell"] / "run"
    metas = {p: json.loads((run / f"meta_{p}.json").read_text()) for p in ("plant", "slave", "master")}
    assert {m["mode"] for m in metas.values()} == {"realtime"}
    rates = {(l, i["fresh_input_rate"]) for m in metas.values() for l, i in m["timing"]["inputs"].items()}
    assert {l for l, _ in rates} == {"joint_state", "joint_command", "scheme_command", "scheme_feedback"}
    low = min(r for _, r in rates)
    assert row["lowest_fresh_input_rate"] == low
    # the link it belongs to (two links may tie: 300 ticks give rates like 299/300)
    assert (row["lowest_fresh_link"], low) in rates
    assert row["overruns_max"] == max(m["timing"]["overruns"] for m in metas.values())
    assert row["verdict"] == json.loads((run / "metrics.json").read_text())["verdict"]
    header = (tmp_path / "rt" / "sweep.csv").read_text().splitlines()[0].split(",")
    assert header[-6:] == list(sweep.REALTIME_COLUMNS)


def test_a_json_scenario_loads_as_its_toml(tmp_path):
    """A run directory's scenario.json runs again as it was; a bad value names its key."""
    p = tmp_path / "s.json"
    p.write_text(json.dumps(config.to_dict(BASE)))
    assert config.load(p) == BASE
    d = config.to_dict(BASE)
    d["links"]["master_to_slave"] = -1
    p.write_text(json.dumps(d))
    with pytest.raises(config.ScenarioError, match="links.master_to_slave"):
        config.load(p)
    p.write_text("{")
    with pytest.raises(config.ScenarioError, match="not valid JSON"):
        config.load(p)


def test_jobs_default_to_one_per_cpu_but_one_in_real_time(monkeypatch, tmp_path):
    """Cells run in parallel on the local CPUs unless --jobs says otherwise; real time one
    at a time (cells side by side would measure each other)."""
    import argparse

    from harness import cellrun
    monkeypatch.setattr(cellrun.os, "sched_getaffinity", lambda pid: {0, 2, 5}, raising=False)
    assert cellrun.default_jobs() == 3 and cellrun.default_jobs("lockstep") == 3
    assert cellrun.default_jobs("realtime") == 1
    seen = []
    done = {"cells": 0, "ran": 0, "skipped": 0, "wall_time_s": 0.0}
    monkeypatch.setattr(sweep, "sweep", lambda *a, **k: seen.append(k["jobs"]) or done)
    p = argparse.ArgumentParser()
    sweep.add_arguments(p)
    for argv, jobs in (([], 3), (["--mode", "lockstep"], 3), (["--mode", "realtime"], 1),
                       (["--jobs", "1"], 1), (["--jobs", "2", "--mode", "lockstep"], 2)):
        (tmp_path / "sweep.md").write_text("")          # what main prints after the sweep
        assert sweep.main(p.parse_args(argv + ["--out", str(tmp_path), "--quiet", "--no-figures"])) == 0
        assert seen[-1] == jobs, argv
