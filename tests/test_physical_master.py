"""Tests of the physical master (master_proc/physical.py, docs/master.md).

* kind = "physical" (light device, implicit update of (30)) is stable on the shortened paper
  scenario at zero delay: finite, in contact, errors bounded and next to the ideal master's;
* kind = "literal" ((31) with the estimated acceleration, one iteration of (30) per tick,
  the paper's gains) diverges, at the rate the linearised normal-direction update predicts;
* the linearised update: its eigenvalues (implicit: the Baumgarte pair, the force filter
  (66), the human's pole -k_Fh/k_Fv; literal: outside the unit circle for every mass);
* interface, configuration, and a lock-step three-process run equal to the reference.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import uuid

import msgspec
import numpy as np
import pytest

from common import config
from harness import report, sim
from harness.compare import diff_runs
from harness.report import load_run
from harness.system import build
from master_proc.master import IdealMaster
from master_proc.physical import (HAPTIC_DEVICE, PhysicalMaster, linear_update_matrix,
                                  normal_mode, spectral_radius, variant_matrix)
from slave_proc.controller import MasterCommand, SlaveFeedback
from conftest import PAPER, ROOT

TICKS = 3000            # 3 s: metrics over t in [1, 3] s
KEYS = ("pos_err_rms_mm", "force_err_rms_n", "transparency_err_rms_n", "force_err_max_n")


@pytest.fixture(scope="module")
def sc():
    return config.load(PAPER)


def with_master(sc, **kw):
    return config.replace(sc, master=msgspec.structs.replace(sc.master, **kw))


def _run(s, d, ticks):
    sim.run_reference(s, d, progress=False, ticks=ticks)
    m = report.report(d, figs=False)
    a, _, _ = load_run(d)
    return m, a


@pytest.fixture(scope="module")
def runs(sc, tmp_path_factory):
    out = {}
    for kind in ("ideal", "physical"):
        out[kind] = _run(with_master(sc, kind=kind), tmp_path_factory.mktemp(kind), TICKS)
    return out


# --------------------------------------------------------------------------- closed loop
def test_physical_master_is_stable_at_zero_delay(runs):
    (mi, _), (mp, a) = runs["ideal"], runs["physical"]
    print("\nshortened paper scenario, t in [1, 3] s:   ideal      physical")
    for k in KEYS:
        print(f"  {k:28s} {mi[k]:9.4f} {mp[k]:11.4f}")
    cols = [c for c in a if c.startswith(("q_m_rad", "x_m_m", "lambda_v", "tau_m", "qd_m"))]
    assert all(np.isfinite(a[c]).all() for c in cols)
    assert mp["contact_lost_ticks"] == 0
    assert mp["pos_err_rms_mm"] < 0.1 and mp["force_err_rms_n"] < 1.0
    assert mp["transparency_err_rms_n"] < 1.0 and mp["force_err_max_n"] < 5.0
    # a realisation of the ideal master: the same errors to within a few per cent
    for k in KEYS:
        assert abs(mp[k] - mi[k]) <= 0.05 * mi[k] + 1e-3, (k, mp[k], mi[k])
    settled = a["t_s"] >= 1.0
    assert np.max(np.abs(a["phi_v_m"][settled])) < 1e-5          # on its virtual surface (10 um)
    # the device torque stays that of a haptic device
    assert np.max(np.abs(a["tau_m_nm_0"])) < 1.0 and np.max(np.abs(a["tau_m_nm_1"])) < 1.0


def _window(lv, k0, n=41):
    """Detrended lambda_v over ticks k0 .. k0+n-1: (envelope growth per tick, dominant
    angular frequency per tick)."""
    t = np.arange(n)
    x = lv[k0:k0 + n] - np.polyval(np.polyfit(t, lv[k0:k0 + n], 2), t)
    h = n // 2
    growth = (np.abs(x[h:]).max() / np.abs(x[:h]).max()) ** (1.0 / h)
    f = np.abs(np.fft.rfft(x * np.hanning(n), 1024))
    return growth, float(np.argmax(f) * 2.0 * np.pi / 1024)


@pytest.mark.parametrize("device", ["paper arm", "light device"])
def test_literal_variant_diverges_as_the_linear_analysis_predicts(sc, tmp_path, device):
    kw = {} if device == "paper arm" else {"arm": config.Arm(**HAPTIC_DEVICE)}
    s = with_master(sc, kind="literal", **kw)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m, a = _run(s, tmp_path, 400)
    lv = a["lambda_v_n"]
    # it diverges - or the safety chain cuts it first: the slave's protective stop freezes
    # it (anti-windup), its feedback says so, and the master stops rendering
    stopped = (a["slave_protective_stop"] > 0.5) & (a["master_feedback_lost"] > 0.5)
    bad = ~np.isfinite(lv) | (np.abs(lv) > 1e4) | stopped
    assert bad.any(), "the literal variant should diverge (or be stopped) within 400 ticks"
    k_bad = int(np.flatnonzero(bad)[0])
    assert k_bad > 60, "the growth windows below need ticks 0..60 before the stop"
    assert m["verdict"] != "ok"
    assert m["contact_lost_ticks"] > 0 or m["force_err_rms_n"] is None or m["force_err_rms_n"] > 10 \
        or stopped.any()
    # The unstable mode of the closed loop is the one of the linearised normal update at the
    # apparent normal mass of the moment: same frequency (to 5 %), growing.
    master = build(s).master
    for k0 in (0, 20, 40):
        km = k0 + 20
        m_n, d_n = normal_mode(master.arm, (a["q_m_rad_0"][km], a["q_m_rad_1"][km]),
                               (a["jhat_fb_0"][km], a["jhat_fb_1"][km]))
        ev = np.linalg.eigvals(variant_matrix(master, m_n, d=d_n))
        z = ev[np.argmax(np.abs(ev))]
        growth, w = _window(lv, k0)
        print(f"\nliteral on the {device}, ticks {k0}-{k0 + 40}: m_n = {m_n:.3f} kg, predicted "
              f"|z| = {abs(z):.4f}, angle {abs(np.angle(z)):.3f} rad/tick; measured growth "
              f"{growth:.4f}, angle {w:.3f} rad/tick (non-finite or > 1e4 N from tick {k_bad})", end="")
        assert abs(z) > 1.01
        assert abs(w - abs(np.angle(z))) < 0.05 * abs(np.angle(z))
        assert growth > 1.0


def test_literal_master_alone_grows_at_the_predicted_rate(sc):
    """The literal master against a frozen slave (constant feedback, constant normal): the
    full nonlinear step's lambda_v grows at the dominant eigenvalue of the linearised update."""
    s = with_master(sc, kind="literal")
    sy = build(s)
    m = sy.master
    jh = (-1.0, 0.0)
    fb = SlaveFeedback(20.0, jh, sy.x0, (0.0, 0.0))
    st = m.initial(sy.q0, sy.x0)
    lv = []
    for k in range(240):
        st, _ = m.step(st, fb, k)
        lv.append(st.lam_v)
    d2 = np.abs(np.diff(np.array(lv), 2))
    env = [d2[k:k + 40].max() for k in (40, 200)]
    growth = (env[1] / env[0]) ** (1.0 / 160)
    m_n, d_n = normal_mode(m.arm, sy.q0, jh)
    rho = spectral_radius(variant_matrix(m, m_n, d=d_n))
    print(f"\nliteral master alone: m_n = {m_n:.3f} kg, d_n = {d_n:.2f} N s/m: predicted "
          f"{rho:.4f}/tick, measured {growth:.4f}/tick")
    assert rho > 1.01 and abs(growth - rho) < 0.005


def test_physical_master_alone_settles_on_its_surface_at_the_predicted_rate(sc):
    """The physical master against a frozen slave, kicked off its virtual surface along the
    normal: phi_v rings down with the Baumgarte pair of the linearised implicit update."""
    s = with_master(sc, kind="physical")
    sy = build(s)
    m = sy.master
    jh = (-0.8, 0.6)
    fb = SlaveFeedback(20.0, jh, sy.x0, (0.0, 0.0))
    st = m.initial(sy.q0, sy.x0)
    for _ in range(5):
        st, _ = m.step(st, fb, 0)
    (J00, J01), (J10, J11) = m.arm.jacobian(st.q)
    det = J00 * J11 - J01 * J10
    vx, vy = 0.01 * jh[0], 0.01 * jh[1]                         # 10 mm/s along the normal
    st = st._replace(qd=(st.qd[0] + (J11 * vx - J01 * vy) / det, st.qd[1] + (J00 * vy - J10 * vx) / det))
    i_phi = m.diag_columns().index("phi_v_m")
    phi = []
    for _ in range(288):
        st, row = m.step(st, fb, 0)
        phi.append(row[i_phi])
    phi = np.array(phi)
    env = [np.abs(phi[k:k + 32]).max() for k in (64, 224)]
    decay = (env[1] / env[0]) ** (1.0 / 160)
    f = np.abs(np.fft.rfft(phi[:128] * np.hanning(128), 2048))
    w = float(np.argmax(f) * 2.0 * np.pi / 2048)
    m_n, d_n = normal_mode(m.arm, st.q, jh)
    ev = np.linalg.eigvals(variant_matrix(m, m_n, d=d_n))
    pair = ev[np.argmax(np.abs(ev.imag))]
    print(f"\nphysical master alone: predicted |z| = {abs(pair):.4f}, angle {abs(np.angle(pair)):.3f}; "
          f"measured {decay:.4f}, {w:.3f}")
    assert decay < 1.0 and abs(decay - abs(pair)) < 0.003
    assert abs(w - abs(np.angle(pair))) < 0.05 * abs(np.angle(pair))
    assert np.all(np.isfinite(phi)) and abs(phi[-1]) < 1e-6


# --------------------------------------------------------------------------- linear analysis
MASSES = np.logspace(-2, 2, 17)           # 0.01 .. 100 kg apparent mass along the normal


def test_literal_update_is_unstable_for_every_device_mass():
    for m in MASSES:
        A = linear_update_matrix(m, update="explicit", c_H=1.0, d=1.2)
        assert spectral_radius(A) > 1.01, m
        # without the inertia term it is stable only near alpha k_Fv / m = 1 (0.06-0.16 kg)
        rho0 = spectral_radius(linear_update_matrix(m, update="explicit", c_H=0.0))
        assert (rho0 < 1.0) == (0.05 <= m <= 0.17), (m, rho0)


def test_literal_core_loop_is_a_double_integrator_on_the_unit_circle():
    # lambda and the acceleration integrate each other (no position terms): roots of
    # z^2 - (2 - g) z + 1 with g = alpha (k_Fv + k_Fh) / m, |z| = 1
    m = 0.3
    A = linear_update_matrix(m, update="explicit", c_H=1.0, xi=0.0, wn=0.0, k_Fiv=0.0, k_Fih=0.0)
    g = 1.0 * 0.11 / m
    z = np.roots([1.0, -(2.0 - g), 1.0])
    ev = np.linalg.eigvals(A)
    for r in z:
        assert np.min(np.abs(ev - r)) < 1e-9
    assert np.allclose(np.abs(z), 1.0)


def test_implicit_update_eigenvalues():
    dt, xi, wn = 1e-3, 0.1, 200.0
    # the Baumgarte target phidd = -2 xi wn phid - wn^2 phi held over a tick
    M = np.array([[1 - wn ** 2 * dt ** 2 / 2, dt - xi * wn * dt ** 2], [-wn ** 2 * dt, 1 - 2 * xi * wn * dt]])
    pair = np.linalg.eigvals(M)
    for m in MASSES:
        ev = np.linalg.eigvals(linear_update_matrix(m))
        assert spectral_radius(linear_update_matrix(m)) < 1.0
        for p in pair:                                        # the constraint's poles
            assert np.min(np.abs(ev - p)) < 5e-3
        filt = 1.0 - dt * (0.1 + 0.1) / (0.1 + 0.01)          # (66): the ideal master's 0.55 s
        assert np.min(np.abs(ev - filt)) < 1e-9
        assert np.min(np.abs(ev - (-0.01 / 0.1))) < 5e-3      # the human's pole -k_Fh/k_Fv
        # with the same device model the pair and the filter do not depend on the mass
    ev0 = np.sort_complex(np.linalg.eigvals(linear_update_matrix(0.03)))
    ev1 = np.sort_complex(np.linalg.eigvals(linear_update_matrix(30.0)))
    assert np.allclose(ev0, ev1, atol=1e-9)
    # the human's pole leaves the unit circle when k_Fh >= k_Fv
    assert spectral_radius(linear_update_matrix(0.3, k_Fh=0.05)) < 1.0
    assert spectral_radius(linear_update_matrix(0.3, k_Fh=0.15)) > 1.0
    # robustness to the device model's inertia: stable for 0.65 .. 1.75 x the true mass
    for r, stable in ((0.5, False), (0.7, True), (1.5, True), (2.0, False)):
        assert (spectral_radius(linear_update_matrix(0.3, m_model=0.3 * r)) < 1.0) == stable, r


def test_iterated_update_needs_alpha_g_below_two():
    # one iteration per tick on the prediction contracts by 1 - alpha k_Fv / m
    assert spectral_radius(linear_update_matrix(0.1, update="iterated")) < 1.0     # alpha g = 1
    assert spectral_radius(linear_update_matrix(0.03, update="iterated")) > 1.0    # alpha g = 3.3
    # a heavy device needs many iterations
    assert spectral_radius(linear_update_matrix(3.0, update="iterated", iterations=5)) > 1.0
    assert spectral_radius(linear_update_matrix(3.0, update="iterated", iterations=200)) < 1.0


def test_tangential_update_and_inertia_compensation():
    Kp, Kv = 100.0, 1.0
    for m in (0.03, 0.3):
        A = linear_update_matrix(m, constraint=False, K_p=Kp, K_v=Kv)
        ev = np.linalg.eigvals(A)
        for s in np.roots([m, Kv, Kp]):              # the human's PD on the device mass
            assert np.min(np.abs(ev - np.exp(s * 1e-3))) < 1e-9
        assert spectral_radius(A) < 1.0
        # full inertia compensation with last tick's acceleration: an integrator
        assert spectral_radius(linear_update_matrix(m, constraint=False, K_p=Kp, K_v=Kv, c_H=1.0)) > 1.0


# --------------------------------------------------------------------------- interface, config
def test_interface_matches_the_ideal_master(sc):
    s = with_master(sc, kind="physical")
    sy = build(s)
    m = sy.master
    assert isinstance(m, PhysicalMaster) and m.update == "implicit" and m.cH == 0.0
    assert m.arm.m == tuple(HAPTIC_DEVICE["masses_kg"])
    ideal_cols = IdealMaster.diag_columns(m)
    assert set(ideal_cols) <= set(m.diag_columns())
    assert len(set(m.diag_columns())) == len(m.diag_columns())
    st = m.initial(sy.q0, sy.x0)
    out = m.output(st, 0)
    assert isinstance(out, MasterCommand) and np.allclose(out.x_m, sy.x0, atol=1e-12)
    fb = SlaveFeedback(20.0, (-0.8, 0.6), sy.x0, (0.0, 0.0))
    for render in (True, False):
        st2, row = m.step(st, fb, 0, render=render)
        assert len(row) == len(m.diag_columns())
        assert all(math.isfinite(v) for v in row)
        st3, row3 = m.step(st2, fb, 1, render=render)
        assert all(math.isfinite(v) for v in row3)
        if not render:
            assert row3[m.diag_columns().index("lambda_v_n")] == 0.0
    lit = build(with_master(sc, kind="literal")).master
    assert lit.update == "explicit" and lit.iterations == 1 and lit.cH == 1.0
    assert lit.arm.m == tuple(sc.arm.masses_kg)               # the paper: both robots alike


def _rejects(sc, key, **kw):
    d = config.to_dict(sc)
    d["master"].update(kw)
    with pytest.raises(msgspec.ValidationError) as e:      # what config.load reports
        msgspec.convert(d, type=config.Scenario)
    assert key in str(e.value), str(e.value)


def test_config_variants(sc):
    for kind in ("literal", "physical"):
        assert config.replace(sc, master=msgspec.structs.replace(sc.master, kind=kind)).master.kind == kind
    ok = with_master(sc, kind="physical", update="iterated", iterations=5, inertia_compensation=0.5,
                     human_normal_damping_ns_m=2.0, accel_filter_hz=100.0, device_substeps=2)
    assert ok.master.iterations == 5
    _rejects(sc, "iterations", iterations=3)                              # kind = ideal
    _rejects(sc, "update", update="implicit")
    _rejects(sc, "human_normal_damping_ns_m", human_normal_damping_ns_m=1.0)
    _rejects(sc, "iterations", kind="physical", iterations=3)            # implicit: no iterations
    _rejects(sc, "inertia_compensation", kind="physical", inertia_compensation=1.5)
    _rejects(sc, "update", kind="physical", update="backward")
    _rejects(sc, "k_Fv", kind="physical", k_Fv=0.0)
    _rejects(sc, "kind", kind="hydraulic")


# --------------------------------------------------------------------------- lock-step
def test_lockstep_physical_master_with_delays_equals_reference(tmp_path):
    """Three processes over Zenoh in lock-step, physical master, delays 7 / 3 ticks."""
    text = PAPER.read_text()
    for old, new in (('kind = "ideal"', 'kind = "physical"'), ("master_to_slave = 0", "master_to_slave = 7"),
                     ("slave_to_master = 0", "slave_to_master = 3")):
        assert text.count(old) == 1
        text = text.replace(old, new)
    scen = tmp_path / "physical.toml"
    scen.write_text(text)
    ticks = 400
    ref = tmp_path / "ref"
    sim.run_reference(config.load(scen), ref, progress=False, ticks=ticks)
    run = tmp_path / "mp"
    log = tmp_path / "start.log"
    with open(log, "wb") as f:
        p = subprocess.Popen([sys.executable, "-m", "harness.cli", "start", "--scenario", str(scen),
                              "--mode", "lockstep", "--ticks", str(ticks), "--out", str(run),
                              "--run-id", f"tmpphys{uuid.uuid4().hex[:8]}", "--no-figures", "--no-rerun"],
                             cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True)
        try:
            rc = p.wait(180)          # only so that a broken run cannot hang the suite
        except subprocess.TimeoutExpired:
            rc = None
        finally:
            if p.poll() is None:      # our own process group only
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(30)
    assert rc == 0, log.read_text(errors="replace")[-3000:]
    diffs, n, only = diff_runs(ref, run)
    assert n == ticks and only == []
    assert {c: v for c, v in diffs.items() if v != 0.0} == {}
    assert "tau_m_nm_0" in diffs
