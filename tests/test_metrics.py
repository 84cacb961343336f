"""Metrics of short and real-time-like records (harness/metrics.py) and the validation of
``--ticks`` in ``teleop start``, ``teleop sim`` and the process command lines."""
from __future__ import annotations

import numpy as np
import pytest

from common import procmain
from harness import cli, metrics

PERIOD = 0.001


def _record(n: int) -> dict:
    """A synthetic record in steady contact: 20 N on a circle, tracking errors of 10 um
    and 0.1 N, the estimated normal 1 degree off."""
    k = np.arange(n)
    t = k * PERIOD
    ang = 0.2 * t
    n0, n1 = -np.cos(ang), np.sin(ang)
    a = {"tick": k, "t_s": t, "x_s_m_0": 0.4 + 0.1 * np.cos(ang), "x_s_m_1": 0.1 * np.sin(ang),
         "lambda_s_n": np.full(n, 20.0), "lambda_sd_n": np.full(n, 20.1), "lambda_hat_n": np.full(n, 19.9),
         "lambda_v_n": np.full(n, 20.05), "contact": np.ones(n), "phi_m": np.full(n, 1e-10),
         "n_true_0": n0, "n_true_1": n1}
    a["x_m_m_0"], a["x_m_m_1"] = a["x_s_m_0"] + 1e-5, a["x_s_m_1"].copy()
    d = np.radians(1.0)
    a["jhat_0"] = n0 * np.cos(d) - n1 * np.sin(d)
    a["jhat_1"] = n0 * np.sin(d) + n1 * np.cos(d)
    return a


def test_steady_record_metrics():
    m = metrics.compute(_record(2000), PERIOD)
    assert m["pos_err_rms_mm"] == pytest.approx(0.01)
    assert m["force_err_rms_n"] == pytest.approx(0.1)
    assert m["grad_angle_err_max_after_settle_deg"] == pytest.approx(1.0)
    assert m["contact_force_min_n"] == 20.0 and m["contact_lost_ticks"] == 0
    assert m["contact_lost_ticks_total"] == 0 and "metrics_note" not in m


def test_zero_force_at_tick_0_only_gives_consistent_contact_metrics():
    """A real-time record: at tick 0 the plant has no command yet (zero torque), so the tip
    is on the surface with lambda_s = -0.  The minimum contact force and the lost count are
    taken over the same ticks (t >= 1 s): a positive minimum and no lost tick."""
    a = _record(2000)
    a["lambda_s_n"][0] = -0.0
    m = metrics.compute(a, PERIOD)
    assert m["contact_force_min_n"] == 20.0
    assert m["contact_lost_ticks"] == 0 and m["contact_lost_ticks_total"] == 0


def test_contact_metrics_share_the_window():
    a = _record(2000)
    a["contact"][100] = 0.0            # off the surface in the transient
    a["lambda_s_n"][100] = 0.0
    a["contact"][1500] = 0.0           # and once after the settle time
    a["lambda_s_n"][1500] = 0.0
    a["lambda_s_n"][1600] = 3.0        # a weak push after the settle time
    a["phi_m"][50] = 1e-3              # a violation in the transient only
    m = metrics.compute(a, PERIOD)
    assert m["contact_lost_ticks"] == 1 and m["contact_lost_ticks_total"] == 2
    assert m["contact_force_min_n"] == 3.0
    assert m["constraint_violation_max_mm"] == pytest.approx(1e-7)


def test_run_shorter_than_the_settle_time_says_why(capsys):
    m = metrics.compute(_record(500), PERIOD)
    assert m["pos_err_rms_mm"] is None and m["force_err_rms_n"] is None
    assert m["contact_force_min_n"] is None and m["constraint_violation_max_mm"] is None
    note = m["metrics_note"]
    assert "0.5 s" in note and "shorter than the 1 s settle time" in note and "t >= 1 s" in note
    cli._print_metrics(m)
    assert f"NOTE: {note}" in capsys.readouterr().out


@pytest.mark.parametrize("value", ["-5", "0", "x"])
def test_ticks_must_be_a_positive_int_in_teleop_start_and_sim(value, monkeypatch, capsys):
    called = []
    monkeypatch.setattr("harness.startall.main", lambda a: called.append(a) or 0)
    monkeypatch.setattr(cli, "cmd_sim", lambda a: called.append(a) or 0)
    for cmd in ("start", "sim"):
        with pytest.raises(SystemExit) as e:
            cli.main([cmd, "--ticks", value])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "argument --ticks" in err and "positive integer" in err, err
    assert called == []


def test_ticks_accepted_when_positive(monkeypatch):
    called = []
    monkeypatch.setattr("harness.startall.main", lambda a: called.append(("start", a.ticks)) or 0)
    monkeypatch.setattr(cli, "cmd_sim", lambda a: called.append(("sim", a.ticks)) or 0)
    assert cli.main(["start", "--ticks", "5"]) == 0
    assert cli.main(["sim", "--ticks", "7"]) == 0
    assert called == [("start", 5), ("sim", 7)]


@pytest.mark.parametrize("name", ["plant", "slave", "master"])
def test_ticks_must_be_a_positive_int_in_the_process_cli(name, capsys):
    for value in ("-5", "0"):
        with pytest.raises(SystemExit) as e:
            procmain.parse(name, ["--run-id", "x", "--ticks", value])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "argument --ticks" in err and "positive integer" in err, err
    assert procmain.parse(name, ["--run-id", "x", "--ticks", "3"]).ticks == 3
