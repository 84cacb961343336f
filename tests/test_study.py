"""A small delay study (harness/study.py): two delays, short runs, both masters, with loss;
study.json has the expected structure and delay_study.png is written; the argument parsing
of ``teleop study delay``."""
from __future__ import annotations

import argparse
import json

import pytest

from harness import cellrun, study

TICKS = 1200


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    p = argparse.ArgumentParser()
    study.add_arguments(p)
    args = p.parse_args(["--delays", "20,0", "--master", "ideal,physical,literal", "--loss", "0.05",
                         "--ticks", str(TICKS), "--out", str(out), "--quiet"])
    assert study.main(args) == 0
    return out, json.loads((out / "study.json").read_text())


def test_study_json_structure(result):
    out, s = result
    assert s["study"] == "delay" and s["mode"] == "reference"
    assert "bit for bit" in s["note"]
    assert s["delays_ticks"] == [0, 20] and s["masters"] == ["ideal", "physical", "literal"]
    assert s["ticks"] == TICKS and s["period_s"] == 0.001
    assert s["loss"] == {"kind": "bernoulli", "p": 0.05, "seed": 1,
                         "links": ["master_to_slave", "slave_to_master"]}
    assert set(s["bounds"]) == {"pos_err_rms_mm", "force_err_rms_n", "transparency_err_rms_n"}
    assert len(s["runs"]) == 6
    for r in s["runs"]:
        assert set(r) >= {"master", "delay_ticks", "delay_s", "round_trip_s", "status", "reason",
                          "metrics", "checks", "wall_time_s", "run_dir"}
        assert r["status"] in ("ok", "degraded", "lost_contact", "diverged")
        assert r["round_trip_s"] == pytest.approx(2 * r["delay_s"])
        d = out / r["run_dir"]
        assert (d / "metrics.json").exists() and (d / "scenario.json").exists()
        assert not (d / "record.arrows").exists()                 # dropped unless --keep-records
        sc = json.loads((d / "scenario.json").read_text())
        assert sc["master"]["kind"] == r["master"]
        assert sc["links"]["master_to_slave"] == sc["links"]["slave_to_master"] == r["delay_ticks"]
        assert sc["channel"]["master_to_slave"]["loss"] == {**sc["channel"]["master_to_slave"]["loss"],
                                                            "kind": "bernoulli", "p": 0.05}
    for mk in s["masters"]:
        assert set(s["summary"][mk]) == {"ok_up_to_ticks", "first_degraded_ticks",
                                         "first_lost_contact_ticks", "first_diverged_ticks",
                                         "stops_working_ticks"}
    assert (out / "delay_study.png").stat().st_size > 10000


def test_study_statuses(result):
    _, s = result
    by = {(r["master"], r["delay_ticks"]): r for r in s["runs"]}
    for mk in ("ideal", "physical"):
        for d in (0, 20):
            r = by[(mk, d)]
            assert r["status"] in ("ok", "degraded"), r["reason"]
            assert r["checks"]["finite"] and r["metrics"]["contact_lost_ticks"] == 0
            assert r["metrics"]["force_err_rms_n"] < 2.0
        # delay adds lag: the same-tick position error grows, the received-command one less
        assert by[(mk, 20)]["metrics"]["pos_err_rms_mm"] > by[(mk, 0)]["metrics"]["pos_err_rms_mm"]
    for d in (0, 20):
        assert by[("literal", d)]["status"] == "diverged"
    assert s["summary"]["literal"]["first_diverged_ticks"] == 0
    assert s["summary"]["ideal"]["first_diverged_ticks"] is None


def test_classify():
    ok_checks = {"finite": True, "protective_stop": False, "first_contact_lost_tick": None}
    good = {"force_err_max_n": 2.0, "contact_lost_ticks": 0, "pos_err_rms_mm": 0.05,
            "force_err_rms_n": 0.2, "transparency_err_rms_n": 0.1}
    assert cellrun.classify(good, ok_checks, None)[0] == "ok"
    assert cellrun.classify({**good, "force_err_rms_n": 0.6}, ok_checks, None)[0] == "degraded"
    assert cellrun.classify({**good, "contact_lost_ticks": 3}, ok_checks, None)[0] == "lost_contact"
    assert cellrun.classify({**good, "force_err_max_n": 500.0}, ok_checks, None)[0] == "diverged"
    assert cellrun.classify(good, {**ok_checks, "finite": False, "first_nonfinite_tick": 9}, None)[0] == "diverged"
    assert cellrun.classify(None, None, "ValueError: math domain error")[0] == "diverged"


def test_argument_parsing():
    assert study.parse_delays("0,5, 10,5") == [0, 5, 10]
    assert study.parse_masters("all") == ["ideal", "physical", "literal"]
    for bad in ("", "-1", "a,b"):
        with pytest.raises(ValueError, match="--delays"):
            study.parse_delays(bad)
    with pytest.raises(ValueError, match="--master"):
        study.parse_masters("ideal,hydraulic")
    # main() accepts a namespace with only some of the arguments (the rest default)
    ns = argparse.Namespace(what="other")
    assert study.main(ns) == 2


def test_loss_study_rows_agree_with_the_delay_study(result, tmp_path):
    """`teleop study loss` at the delay study's delay and loss gives the same run (same
    scenario, same channel seed: equal metrics), and loss 0 is a different run; rows carry
    loss_p and the figure is loss_study.png."""
    _, s = result
    p = argparse.ArgumentParser()
    study.add_arguments(p)
    args = p.parse_args(["--delays", "20", "--master", "ideal", "--losses", "0.05,0",
                         "--ticks", str(TICKS), "--out", str(tmp_path), "--quiet"])
    args.what = "loss"
    assert study.main(args) == 0
    ls = json.loads((tmp_path / "study.json").read_text())
    assert ls["study"] == "loss" and ls["x"] == "loss_p" and ls["losses"] == [0.0, 0.05]
    assert (tmp_path / "loss_study.png").stat().st_size > 10_000
    rows = {r["loss_p"]: r for r in ls["rows"]}
    assert set(rows) == {0.0, 0.05} and all(r["delay_ticks"] == 20 for r in rows.values())
    ref = next(r for r in s["runs"] if r["master"] == "ideal" and r["delay_ticks"] == 20)
    got = next(r for r in ls["runs"] if r["loss_p"] == 0.05)
    assert got["metrics"] == ref["metrics"]
    assert rows[0.0]["force_err_rms_n"] != rows[0.05]["force_err_rms_n"]


@pytest.mark.parametrize("argv, key", [
    (["loss", "--losses", "0,1.5"], "--losses"),
    (["loss", "--losses", "0,x"], "--losses"),
    (["loss", "--delays", "0,5"], "--delays"),
    (["delay", "--losses", "0.1"], "--losses"),
    (["loss", "--loss", "0.1"], "--loss"),
])
def test_loss_study_bad_arguments_name_the_option(argv, key, tmp_path):
    p = argparse.ArgumentParser()
    p.add_argument("what")
    study.add_arguments(p)
    args = p.parse_args(argv + ["--out", str(tmp_path), "--quiet", "--ticks", "50"])
    with pytest.raises(ValueError, match=key):
        study.main(args)
    assert not (tmp_path / "study.json").exists()


def test_a_realtime_study_carries_each_runs_verdict_and_timing(tmp_path):
    """--mode realtime: each run as the three processes at 1 kHz; the row's verdict is the
    run's own (metrics.json) and its lowest fresh-input rate the lowest over the processes'
    links (meta_<process>.json)."""
    p = argparse.ArgumentParser()
    study.add_arguments(p)
    args = p.parse_args(["--delays", "3", "--master", "ideal", "--ticks", "300", "--out", str(tmp_path),
                         "--quiet", "--mode", "realtime"])
    assert study.main(args) == 0
    s = json.loads((tmp_path / "study.json").read_text())
    assert s["mode"] == "realtime" and "1 kHz" in s["note"]
    (row,) = s["rows"]
    run = tmp_path / s["runs"][0]["run_dir"]
    metas = [json.loads((run / f"meta_{n}.json").read_text()) for n in ("plant", "slave", "master")]
    assert {m["mode"] for m in metas} == {"realtime"}
    low = min(i["fresh_input_rate"] for m in metas for i in m["timing"]["inputs"].values())
    assert row["lowest_fresh_input_rate"] == low and row["delay_ticks"] == 3
    assert row["verdict"] == json.loads((run / "metrics.json").read_text())["verdict"]
    with pytest.raises(ValueError, match="drop --jobs 2"):
        study.main(p.parse_args(["--mode", "realtime", "--jobs", "2", "--out", str(tmp_path / "x")]))


# ------------------------------------------------------------------ a preset of the sweep
SHORT = 400


def _short_study(out, **kw):
    from common import config
    from conftest import PAPER
    kw = {"ticks": SHORT, "progress": False, **kw}
    return study.study_delay(config.load(PAPER), kw.pop("delays", [0, 4]), kw.pop("masters", ["ideal"]),
                             out, **kw)


def test_the_study_is_a_preset_of_the_sweep_its_rows_those_of_run_one(tmp_path):
    """Each run is a sweep cell (cells/<id>/result.json, one row of sweep.csv); every row's
    values are those of ``run_one`` on the study's scenario, run here directly."""
    import csv

    from common import config
    from conftest import PAPER
    s = _short_study(tmp_path / "s", schemes=["paper", "direct"], force="measured", loss=0.1)
    assert (s["cells"], s["ran"], s["skipped"]) == (4, 4, 0)
    table = list(csv.DictReader(open(tmp_path / "s" / "sweep.csv")))
    assert [(r["scheme"], r["delay_ticks"]) for r in table] == [("paper", "0"), ("paper", "4"),
                                                                ("direct", "0"), ("direct", "4")]
    base = config.with_ticks(config.load(PAPER), SHORT)
    for row, run, t in zip(s["rows"], s["runs"], table):
        sch = row["scheme"]
        sc = study.scenario_for(base, "ideal" if sch == "paper" else base.master.kind, row["delay_ticks"],
                                0.1, 1, sch, "measured")
        direct = cellrun.run_one(config.to_dict(sc), str(tmp_path / "direct" / f"{sch}{row['delay_ticks']}"))
        m = direct["metrics"]
        assert row == {"scheme": sch, "master": "ideal" if sch == "paper" else None,
                       "label": None if sch == "paper" else "direct-measured",
                       "force": None if sch == "paper" else "measured", "delay_ticks": row["delay_ticks"],
                       "loss_p": 0.1, "stable": direct["status"] in ("ok", "degraded"),
                       "status": direct["status"], **{k: m.get(k) for k in study.ROW_METRICS}}
        assert run["checks"] == direct["checks"] and run["reason"] == direct["reason"]
        cell = tmp_path / "s" / run["run_dir"]
        assert cell.parent.name == t["cell"] and (cell.parent / "result.json").exists()
        assert t["status"] == row["status"]


def test_a_study_run_again_skips_its_finished_runs(tmp_path, monkeypatch):
    out = tmp_path / "s"
    a = _short_study(out, delays=[0, 3, 6])
    ran = []
    real = cellrun.run_one
    monkeypatch.setattr(cellrun, "run_one", lambda sc, d, *a, **k: ran.append(d) or real(sc, d, *a, **k))
    b = _short_study(out, delays=[0, 3, 6])
    assert ran == [] and (b["ran"], b["skipped"]) == (0, 3) and b["rows"] == a["rows"]
    gone = out / a["runs"][1]["run_dir"]
    (gone.parent / "result.json").unlink()
    c = _short_study(out, delays=[0, 3, 6])
    assert ran == [str(gone)] and (c["ran"], c["skipped"]) == (1, 2) and c["rows"] == a["rows"]
    # another delay: the cells of the others are reused (a cell is keyed by its parameters)
    d = _short_study(out, delays=[0, 3, 6, 9])
    assert len(ran) == 2 and ran[-1].endswith("run") and "_d00009-" in ran[-1]
    assert d["rows"][:3] == a["rows"] and d["rows"][3]["delay_ticks"] == 9


def test_an_interrupted_study_resumes(tmp_path, monkeypatch):
    """A run that kills the study (here: run_one raising; a killed worker or ^C alike) leaves the
    finished cells; the study run again runs the rest only and writes the same study."""
    out = tmp_path / "s"
    real, ran = cellrun.run_one, []

    def dies_second(sc, d, *a, **k):
        ran.append(d)
        if len(ran) == 2:
            raise RuntimeError("the second run was killed")
        return real(sc, d, *a, **k)
    monkeypatch.setattr(cellrun, "run_one", dies_second)
    with pytest.raises(RuntimeError, match="killed"):
        _short_study(out, delays=[0, 3, 6])
    assert not (out / "study.json").exists()
    assert len(list(out.glob("cells/*/result.json"))) == 1
    b = _short_study(out, delays=[0, 3, 6])
    assert (b["ran"], b["skipped"]) == (2, 1) and len(ran) == 4
    fresh = _short_study(tmp_path / "fresh", delays=[0, 3, 6])
    assert b["rows"] == fresh["rows"]


@pytest.mark.parametrize("change, words", [
    ({"ticks": SHORT + 100}, "differs at run.duration_s"),
    ({"mode": "lockstep"}, "ran in --mode reference, not lockstep"),
])
def test_a_changed_study_into_a_finished_directory_is_refused(tmp_path, monkeypatch, change, words):
    out = tmp_path / "s"
    _short_study(out, delays=[2])
    before = {p: p.read_text() for p in out.rglob("*.json")}
    monkeypatch.setattr(cellrun, "run_one", lambda *a, **k: pytest.fail("ran a cell"))
    with pytest.raises(ValueError, match=f"--out .*not the one asked for now .*{words}.*new --out"):
        _short_study(out, delays=[2], **change)
    assert {p: p.read_text() for p in out.rglob("*.json")} == before


@pytest.mark.parametrize("argv, key", [
    (["delay", "--schemes", "paper,bogus"], "--schemes"),
    (["delay", "--master", "hydraulic"], "--master"),
    (["delay", "--delays", "-3"], "--delays"),
    (["delay", "--loss", "2"], "--loss"),
    (["delay", "--mode", "realtime", "--jobs", "2"], "drop --jobs 2"),
])
def test_bad_study_arguments_fail_before_anything_runs(argv, key, tmp_path, monkeypatch):
    p = argparse.ArgumentParser()
    p.add_argument("what")
    study.add_arguments(p)
    monkeypatch.setattr(cellrun, "run_one", lambda *a, **k: pytest.fail("ran a cell"))
    with pytest.raises(ValueError, match=key):
        study.main(p.parse_args(argv + ["--out", str(tmp_path / "s"), "--quiet", "--ticks", "50"]))
    assert not (tmp_path / "s").exists()
