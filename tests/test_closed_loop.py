"""Closed-loop tests of the in-process reference run (harness.sim.run_reference).

The full 10 s paper scenario (Section 4) must reach the tracking, estimation and
transparency levels the paper reports; runs are deterministic to the bit; every link of the
tick schedule delivers message k - d at tick k and the initial message before that; and
``teleop compare`` tells identical runs from different ones.
"""
from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from common import config
from common.record import read_table, to_arrays
from harness import report, sim
from harness.compare import compare_runs
from harness.system import build
from conftest import PAPER

SHORT = 500


@pytest.fixture(scope="module")
def sc():
    return config.load(PAPER)


@pytest.fixture(scope="module")
def full_run(sc, tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    info = sim.run_reference(sc, d, progress=False)
    m = report.report(d, figs=False)
    return d, info, m


def _short(sc, tmp_path_factory, name, **links):
    d = tmp_path_factory.mktemp(name)
    s = config.replace(sc, links=config.Links(**links)) if links else sc
    sim.run_reference(s, d, progress=False, ticks=SHORT)
    return d


@pytest.fixture(scope="module")
def short_a(sc, tmp_path_factory):
    return _short(sc, tmp_path_factory, "a")


@pytest.fixture(scope="module")
def short_b(sc, tmp_path_factory):
    return _short(sc, tmp_path_factory, "b")


@pytest.fixture(scope="module")
def delayed(sc, tmp_path_factory):
    return _short(sc, tmp_path_factory, "sm5", slave_to_master=5)


def arrays(run_dir) -> dict[str, np.ndarray]:
    t, complete = read_table(pathlib.Path(run_dir) / "record.arrows")
    assert complete
    return to_arrays(t)


# --------------------------------------------------------------------------- the paper run
def test_paper_run_meets_the_papers_performance(full_run):
    d, info, m = full_run
    assert info["ticks"] == 10000 and m["ticks"] == 10000
    assert m["partial"] is False
    assert m["pos_err_rms_mm"] < 0.1
    assert m["force_err_rms_n"] < 0.5
    assert m["force_est_err_rms_n"] < 0.5
    assert m["transparency_err_rms_n"] < 0.5
    for t in ("1", "2", "10"):
        assert m["grad_angle_err_deg"][t] is not None and m["grad_angle_err_deg"][t] < 2.0
    assert m["grad_angle_err_max_after_settle_deg"] < 2.0
    assert m["contact_lost_ticks"] == 0
    assert m["constraint_violation_max_mm"] < 1e-3
    assert m["contact_force_min_n"] > 0.0


def test_paper_run_metrics_agree_with_the_record(full_run):
    """Recompute a few metrics from the raw record, independently of harness.metrics."""
    d, _, m = full_run
    a = arrays(d)
    t = a["t_s"]
    np.testing.assert_array_equal(a["tick"], np.arange(10000))
    settle = t >= 1.0 - 1e-12
    pos = np.hypot(a["x_s_m_0"] - a["x_m_m_0"], a["x_s_m_1"] - a["x_m_m_1"])[settle] * 1e3
    assert m["pos_err_rms_mm"] == pytest.approx(math.sqrt(np.mean(pos ** 2)), rel=1e-12)
    # desired force is (87)
    tf = 10.0
    s = np.minimum(t, tf) / tf
    lsd = 20.0 + 40.0 * np.cos(0.8 * np.pi * s) * np.sin(1.6 * np.pi * s)
    np.testing.assert_allclose(a["lambda_sd_n"], lsd, atol=1e-12)
    ferr = np.abs(a["lambda_s_n"] - lsd)[settle]
    assert m["force_err_rms_n"] == pytest.approx(math.sqrt(np.mean(ferr ** 2)), rel=1e-9)
    # the slave tip stays on the true circle, the master's desired path ends at (0.48, 0.06)
    np.testing.assert_allclose(np.hypot(a["x_s_m_0"] - 0.4, a["x_s_m_1"]), 0.1, atol=1e-9)
    assert (a["x_d_m_0"][-1], a["x_d_m_1"][-1]) == pytest.approx((0.48, 0.06), abs=1e-9)
    assert np.hypot(a["x_s_m_0"][-1] - 0.48, a["x_s_m_1"][-1] - 0.06) < 1e-3
    # the estimated normal starts 36.87 deg off and the true one at the start is (-0.8, 0.6)
    assert (a["n_true_0"][0], a["n_true_1"][0]) == pytest.approx((-0.8, 0.6), abs=1e-12)
    ang0 = math.degrees(math.acos(-0.8 * a["jhat_0"][0] + 0.6 * a["jhat_1"][0]))
    assert ang0 == pytest.approx(36.8699, abs=1e-3)


def test_short_run_is_a_prefix_of_the_full_run(full_run, short_a):
    full, short = arrays(full_run[0]), arrays(short_a)
    for c in short:
        np.testing.assert_array_equal(short[c], full[c][:SHORT], err_msg=c)


# --------------------------------------------------------------------------- determinism
def test_two_runs_are_bit_identical(short_a, short_b, capsys):
    ta, _ = read_table(short_a / "record.arrows")
    tb, _ = read_table(short_b / "record.arrows")
    assert ta.num_rows == SHORT
    assert ta.equals(tb)
    a, b = to_arrays(ta), to_arrays(tb)
    for c in a:
        assert a[c].tobytes() == b[c].tobytes(), c
    assert compare_runs(short_a, short_b) == 0
    assert compare_runs(short_a, short_a) == 0
    out = capsys.readouterr().out
    assert f"{SHORT} common ticks" in out and "0 above atol" in out


# --------------------------------------------------------------------------- the tick schedule
def test_slave_to_master_delay_is_honoured(sc, short_a, delayed, capsys):
    a0, a5 = arrays(short_a), arrays(delayed)
    system = build(sc)
    jhat0 = tuple(sc.slave.estimator.initial_gradient)
    x_s0 = system.plant.arm.fk(system.q0)
    # the first 5 ticks the master sees the initial feedback (0 N, jhat0, x_s(q0))
    np.testing.assert_array_equal(a5["lambda_hat_fb_n"][:5], 0.0)
    np.testing.assert_array_equal(a5["jhat_fb_0"][:5], jhat0[0])
    np.testing.assert_array_equal(a5["jhat_fb_1"][:5], jhat0[1])
    np.testing.assert_allclose(a5["x_s_fb_m_0"][:5], x_s0[0], atol=1e-15)
    np.testing.assert_allclose(a5["x_s_fb_m_1"][:5], x_s0[1], atol=1e-15)
    # afterwards it sees the slave's feedback of tick k - 5
    np.testing.assert_array_equal(a5["lambda_hat_fb_n"][5:], a5["lambda_hat_n"][:-5])
    np.testing.assert_array_equal(a5["jhat_fb_0"][5:], a5["jhat_0"][:-5])
    np.testing.assert_allclose(a5["x_s_fb_m_0"][5:], a5["x_s_m_0"][:-5], rtol=0, atol=1e-15)
    # without delay the master sees the feedback of the same tick, which differs early on
    np.testing.assert_array_equal(a0["lambda_hat_fb_n"], a0["lambda_hat_n"])
    np.testing.assert_allclose(a0["x_s_fb_m_0"], a0["x_s_m_0"], rtol=0, atol=1e-15)
    assert np.any(a0["x_s_fb_m_0"][1:5] != x_s0[0])
    assert np.any(a0["lambda_hat_fb_n"][1:5] != 0.0)
    # the two runs differ, and teleop compare says so
    assert not np.array_equal(a0["lambda_s_n"], a5["lambda_s_n"])
    assert compare_runs(short_a, delayed) == 1
    capsys.readouterr()


@pytest.mark.parametrize("link", ["plant_to_slave", "slave_to_plant", "master_to_slave"])
def test_every_link_delivers_message_k_minus_d(link, sc, tmp_path_factory):
    d = 3
    a = arrays(_short(sc, tmp_path_factory, link, **{link: d}))
    system = build(sc)
    if link == "plant_to_slave":          # encoder q -> slave
        for i in range(2):
            np.testing.assert_array_equal(a[f"q_meas_rad_{i}"][:d], system.q0[i])
            np.testing.assert_array_equal(a[f"q_meas_rad_{i}"][d:], a[f"q_s_rad_{i}"][:-d])
    elif link == "slave_to_plant":        # torque -> plant, zero before the first one
        for i in range(2):
            np.testing.assert_array_equal(a[f"tau_applied_nm_{i}"][:d], 0.0)
            np.testing.assert_array_equal(a[f"tau_applied_nm_{i}"][d:], a[f"tau_s_nm_{i}"][:-d])
        # nothing moves while no torque has arrived
        for i in range(2):
            np.testing.assert_array_equal(a[f"q_s_rad_{i}"][:d + 1], system.q0[i])
    else:                                 # master command -> slave
        for i in range(2):
            np.testing.assert_array_equal(a[f"x_m_cmd_m_{i}"][:d], system.x0[i])
            np.testing.assert_array_equal(a[f"xd_m_cmd_m_s_{i}"][:d], 0.0)
            np.testing.assert_allclose(a[f"x_m_cmd_m_{i}"][d:], a[f"x_m_m_{i}"][:-d],
                                       rtol=0, atol=1e-15)
        np.testing.assert_array_equal(a["lambda_sd_cmd_n"][d:], a["lambda_sd_n"][:-d])
    assert a["contact"].min() == 1.0


def test_zero_delay_schedule_has_no_feedthrough_lag(short_a):
    """With all delays 0 every consumer sees the message of the same tick."""
    a = arrays(short_a)
    for i in range(2):
        np.testing.assert_array_equal(a[f"q_meas_rad_{i}"], a[f"q_s_rad_{i}"])
        np.testing.assert_array_equal(a[f"tau_applied_nm_{i}"], a[f"tau_s_nm_{i}"])
        np.testing.assert_allclose(a[f"x_m_cmd_m_{i}"], a[f"x_m_m_{i}"], rtol=0, atol=1e-15)
