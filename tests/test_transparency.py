"""Transparency over frequency (harness/transparency.py, Lawrence 1993): the analysis on a
synthetic record whose impedances are known in closed form, the multisine excitation, a
short run whose force transmission is known (direct reflection of the measured force), and
the errors of bad excitation settings."""
from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from common import config
from common.trajectory import DesiredForce, multisine_plan
from conftest import PAPER
from harness import study, transparency

DT = 0.001


def _force(**kw):
    return config.Force(kind="multisine", **{"base_n": 20.0, "amplitude_n": 2.0, "f_min_hz": 1.0,
                                             "f_max_hz": 40.0, "n_freqs": 8, "start_s": 0.5, **kw})


def test_multisine_plan_and_signal():
    f = _force()
    freqs, phases = multisine_plan(f)
    assert freqs[0] == 1.0 and freqs[-1] == 40.0 and len(freqs) == 8
    assert all(b > a for a, b in zip(freqs, freqs[1:])) and all(x == int(x) for x in freqs)
    assert phases[0] == 0.0 and phases[1] == pytest.approx(-math.pi * 2 / 8)
    d = DesiredForce(f)
    assert d(0.0) == d(0.4999) == 20.0
    t = np.arange(0.5, 3.5, DT)
    v = np.array([d(x) for x in t])
    assert np.abs(v - 20.0).max() <= 2.0 + 1e-12           # amplitude / n per sine: bounded
    assert np.allclose(v[:1000], v[1000:2000], atol=1e-9)   # periodic in 1 / f_min


def _synthetic(k_t, m_t, k_e, g):
    """A record where the master tip goes into the surface by lambda_v / (k_t - m_t w^2) at
    each frequency, the slave tip by lambda_s / k_e, and lambda_v = g lambda_s."""
    f = _force()
    freqs, phases = multisine_plan(f)
    t = np.arange(0, 4.5, DT)
    s = np.clip(t - f.start_s, 0.0, None)
    on = t >= f.start_s
    lam_s = np.full_like(t, 20.0)
    xm = np.zeros_like(t)
    xs = np.zeros_like(t)
    for fi, ph in zip(freqs, phases):
        w = 2 * math.pi * fi
        c = on * (f.amplitude_n / len(freqs)) * np.sin(w * s + ph)
        lam_s += c
        xm += g * c / (k_t - m_t * w * w)
        xs += c / k_e
    n = np.array([0.6, 0.8])                          # the outward normal; "into" is -n
    x0m, x0s = np.array([0.5, 0.2]), np.array([0.5, 0.21])
    a = {"t_s": t, "lambda_s_n": lam_s, "lambda_v_n": g * lam_s, "n_true_0": np.full_like(t, n[0]),
         "n_true_1": np.full_like(t, n[1])}
    for i in range(2):
        a[f"x_m_m_{i}"] = x0m[i] - xm * n[i]
        a[f"x_s_m_{i}"] = x0s[i] - xs * n[i]
    return a, f, freqs


def test_frequency_response_of_known_impedances():
    k_t, m_t, k_e, g = 2.0e4, 1.5, 5.0e6, 0.8
    a, f, freqs = _synthetic(k_t, m_t, k_e, g)
    r = transparency.frequency_response(a, DT, f)
    w = 2 * np.pi * np.asarray(freqs)
    zt = (k_t - m_t * w * w) / w                    # |lambda / (j w x)|, x = lambda / (k - m w^2)
    assert r["periods"] == 3 and r["environment"] == "compliant"
    assert np.allclose(r["zt_mag_ns_m"], np.abs(zt), rtol=1e-6)
    # a spring below the mass's resonance: -90 degrees; above it (k < m w^2): +90
    assert np.allclose(r["zt_phase_deg"], np.where(k_t > m_t * w * w, -90.0, 90.0), atol=1e-4)
    assert np.allclose(r["ze_mag_ns_m"], k_e / w, rtol=1e-6)
    assert np.allclose(r["gf_mag"], g, rtol=1e-9) and np.allclose(r["gf_phase_deg"], 0.0, atol=1e-6)
    assert r["stiffness_t_n_m"] == pytest.approx(k_t - m_t * w[0] ** 2, rel=1e-6)
    want = np.sqrt(np.mean((20 * np.log10(np.abs(zt) / (k_e / w))) ** 2))
    assert r["transparency_db_rms"] == pytest.approx(want, rel=1e-6)
    assert min(r["snr_db"]) > 60                    # noise-free: the excited bins stand out
    rigid = transparency.frequency_response(a, DT, f, rigid_env=True)
    assert rigid["environment"] == "rigid" and rigid["ze_mag_ns_m"] is None
    assert rigid["transparency_db_rms"] is None


def test_frequency_response_needs_whole_periods():
    a, f, _ = _synthetic(2e4, 0.0, 5e6, 1.0)
    with pytest.raises(ValueError, match="too short"):
        transparency.frequency_response({k: v[:2000] for k, v in a.items()}, DT, f)


def test_direct_reflection_of_the_measured_force_transmits_it(tmp_path):
    """Direct reflection with the force sensor and no delay: the operator feels the measured
    contact force one tick late (|G_f| = 1: a tick's delay changes only the phase), the built-in
    plant's surface is rigid (no Z_e), and the transmitted stiffness is finite: the slave's
    position loop in series with the wall."""
    sc = config.load(PAPER)
    doc = transparency.study(sc, [("direct", None)], [0], tmp_path, force="measured", f_min=2.0,
                             f_max=20.0, n_freqs=5, start_s=1.0, ticks=2600, progress=False)
    (r,) = doc["rows"]
    assert r["status"] != "diverged" and r["environment"] == "rigid" and r["ze_mag_ns_m"] is None
    assert r["freqs_hz"] == [2.0, 4.0, 6.0, 12.0, 20.0] and r["periods"] == 2
    assert np.allclose(r["gf_mag"], 1.0, atol=0.02), r["gf_mag"]
    assert 1e3 < r["stiffness_t_n_m"] < 1e6
    assert (tmp_path / "transparency.png").stat().st_size > 10_000
    assert not list((tmp_path / "runs").glob("*/record*.arrows"))      # removed unless kept


@pytest.mark.parametrize("argv, key", [
    (["--f-min", "0.3"], "--f-min"),                   # 1 / 0.3 s is not a whole number of ticks
    (["--amplitude", "30"], "amplitude_n"),            # more than the base force: the hand would pull
    (["--f-max", "300"], "f_max_hz"),
    (["--f-min", "5", "--f-max", "2"], "f_max_hz"),
])
def test_bad_excitation_names_the_setting(argv, key, tmp_path):
    p = argparse.ArgumentParser()
    p.add_argument("what")
    study.add_arguments(p)
    args = p.parse_args(["transparency", "--out", str(tmp_path / "o"), "--quiet"] + argv)
    with pytest.raises((ValueError, config.ScenarioError), match=key):
        transparency.main(args)
    assert not (tmp_path / "o").exists()
