"""Cross-check of the 1 kHz tick-driven components against the independent continuous-time
model of the same closed loop (``harness.continuous``, one ODE integrated by solve_ivp).

With zero link delays the only differences between the two are the discretisation of the
1 kHz run (zero-order-held torque, Euler observer / integrals / master, per-tick gradient
step).  They are first order in the period: halving the period halves every difference
(``test_discretisation_error_is_first_order``), which is what identifies them as
discretisation rather than a modelling disagreement.

Observed on the paper scenario cut to 3 s, t >= 1 s, period 1 ms (LSODA, rtol 1e-8):

    signal                         observed     tolerance
    |x_s| (tip position)           0.0098 mm    0.025 mm
    |x_m| (master tip)             0.00033 mm   0.001 mm
    lambda_s   (true force)        0.108 N      0.25 N
    lambda_hat (estimated force)   0.196 N      0.5 N
    lambda_v   (virtual force)     0.176 N      0.45 N
    angle(Jhat)                    0.0111 deg   0.03 deg
    angle(true normal at x_s)      0.0056 deg   0.015 deg
    lambda_sd  (same function)     0            1e-9 N

At a 0.5 ms period every one of these falls to 0.47-0.50 of its 1 ms value (0.25 ms:
0.23-0.25), asserted as a ratio in [0.4, 0.6].
"""
from __future__ import annotations

import pathlib
import time

import numpy as np
import pytest

from common import config
from common.record import read_table, to_arrays
from harness.continuous import OUTPUT_COLUMNS, simulate_continuous
from harness.sim import run_reference
from conftest import ROOT

T_END = 3.0          # s, the paper scenario shortened (its path and force run over 10 s)
T_CHECK = 1.0        # s, compare after the initial transient

# max |continuous - 1 kHz| for t >= 1 s: about 2.5x the observed values (module docstring)
TOL = {
    "x_s_mm": 0.025,
    "x_m_mm": 0.001,
    "lambda_s_n": 0.25,
    "lambda_hat_n": 0.5,
    "lambda_v_n": 0.45,
    "lambda_sd_n": 1e-9,
    "jhat_deg": 0.03,
    "n_true_deg": 0.015,
}


def _scenario(period_s: float = 0.001):
    sc = config.load(ROOT / "scenarios" / "paper.toml")
    return config.replace(sc, run=config.Run(name="continuous-check", period_s=period_s,
                                             duration_s=T_END, flush_ticks=1000))


def _reference(tmp: pathlib.Path, period_s: float) -> dict:
    sc = _scenario(period_s)
    run_reference(sc, tmp, progress=False)
    table, complete = read_table(tmp / "record.arrows")
    assert complete
    rec = to_arrays(table)
    step = int(round(0.001 / period_s))          # sample at the 1 ms tick times
    return {k: v[::step] for k, v in rec.items()}


def _angle_deg(a0, a1, b0, b1):
    return np.degrees(np.abs(np.arctan2(a0 * b1 - a1 * b0, a0 * b0 + a1 * b1)))


def _differences(c: dict, r: dict) -> dict:
    K = len(c["t_s"])
    r = {k: v[:K] for k, v in r.items()}
    assert np.allclose(r["t_s"], c["t_s"], rtol=0, atol=1e-12)
    m = c["t_s"] >= T_CHECK - 1e-12
    d = {
        "x_s_mm": 1e3 * np.hypot(c["x_s_m_0"] - r["x_s_m_0"], c["x_s_m_1"] - r["x_s_m_1"])[m].max(),
        "x_m_mm": 1e3 * np.hypot(c["x_m_m_0"] - r["x_m_m_0"], c["x_m_m_1"] - r["x_m_m_1"])[m].max(),
        "jhat_deg": _angle_deg(c["jhat_0"], c["jhat_1"], r["jhat_0"], r["jhat_1"])[m].max(),
        "n_true_deg": _angle_deg(c["n_true_0"], c["n_true_1"], r["n_true_0"], r["n_true_1"])[m].max(),
    }
    for k in ("lambda_s_n", "lambda_hat_n", "lambda_v_n", "lambda_sd_n"):
        d[k] = np.abs(c[k] - r[k])[m].max()
    return d


@pytest.fixture(scope="module")
def cont():
    t0 = time.perf_counter()
    c = simulate_continuous(_scenario(), T_END, extra=True)
    print(f"\ncontinuous run: {c['_info']}, total {time.perf_counter() - t0:.2f} s")
    return c


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    return _reference(tmp_path_factory.mktemp("ref_1ms"), 0.001)


def test_output_columns(cont):
    K = int(round(T_END / 0.001))
    for c in OUTPUT_COLUMNS:
        assert cont[c].shape == (K,), c
        assert np.all(np.isfinite(cont[c])), c
    np.testing.assert_allclose(cont["t_s"], np.arange(K) * 0.001, rtol=0, atol=1e-15)


def test_continuous_invariants(cont):
    """The continuous run keeps its constraints: the tip on the surface (Baumgarte), the
    master on its virtual surface, and ||Jhat|| = 1 as (20) says."""
    assert np.abs(cont["phi_m"]).max() < 1e-9
    assert np.abs(cont["phi_v_m"]).max() < 1e-9
    assert np.abs(np.hypot(cont["jhat_0"], cont["jhat_1"]) - 1.0).max() < 1e-9
    assert np.all(cont["lambda_s_n"] > 0.0)                         # never loses contact


def test_agrees_with_1khz_reference(cont, ref):
    d = _differences(cont, ref)
    report = ", ".join(f"{k} {v:.4g} (tol {TOL[k]:.3g})" for k, v in d.items())
    print(f"\nmax |continuous - 1 kHz| for t >= {T_CHECK} s: {report}")
    bad = {k: v for k, v in d.items() if not v <= TOL[k]}
    assert not bad, f"continuous and 1 kHz runs disagree: {bad}; all: {report}"


def test_discretisation_error_is_first_order(cont, ref, tmp_path_factory):
    """Halving the period of the tick-driven run halves its distance to the continuous
    model in every signal: the differences are O(dt) discretisation, not a modelling
    disagreement (which would not shrink)."""
    d1 = _differences(cont, ref)
    d2 = _differences(cont, _reference(tmp_path_factory.mktemp("ref_05ms"), 0.0005))
    ratios = {k: d2[k] / d1[k] for k in d1 if k != "lambda_sd_n"}
    print("\ndifference ratio 0.5 ms / 1 ms: " + ", ".join(f"{k} {v:.3f}" for k, v in ratios.items()))
    bad = {k: v for k, v in ratios.items() if not 0.4 <= v <= 0.6}
    assert not bad, f"differences not first order in the period: {bad}"


def test_solver_independent(cont):
    """A second, explicit integrator (DOP853) gives the same trajectory as LSODA.  Observed:
    positions 1e-9 m, Jhat 2e-9, lambda_hat / lambda_v 5e-7 N, lambda_s 1.5e-4 N (one
    dense-output sample at t = 37 ms; 1e-6 N after 1 s)."""
    # the explicit solver is this test's cost: over the transient and 0.5 s past T_CHECK
    # (the largest difference, lambda_s at t = 37 ms, is inside), not all of T_END
    c2 = simulate_continuous(_scenario(), T_CHECK + 0.5, method="DOP853")
    K = len(c2["t_s"])
    assert K == int(round((T_CHECK + 0.5) / 0.001)) and np.array_equal(c2["t_s"], cont["t_s"][:K])
    d = {k: float(np.abs(c2[k] - cont[k][:K]).max()) for k in OUTPUT_COLUMNS}
    print(f"\nDOP853 vs LSODA max diffs: {d}; DOP853 info {c2['_info']}")
    for k in ("x_s_m_0", "x_s_m_1", "x_m_m_0", "x_m_m_1", "jhat_0", "jhat_1"):
        assert d[k] < 1e-8, (k, d[k])
    for k in ("lambda_s_n", "lambda_hat_n", "lambda_v_n"):
        assert d[k] < 1e-3, (k, d[k])


def test_continuous_meets_paper_claims(cont):
    """Section 4 / Theorem 2 on the continuous loop, t >= 1 s: force tracking
    lambda_s ~ lambda_sd, estimation lambda_hat ~ lambda_s, transparency lambda_v ~ lambda_sd,
    the gradient estimate near the true normal, and the slave tip following the master.
    Observed: 1.67 N, 1.07 N, 2.39 N, 0.81 N, 1.37 deg, 0.133 mm (lambda_sd 20 .. 50 N)."""
    c = cont
    m = c["t_s"] >= T_CHECK
    f_err = np.abs(c["lambda_s_n"] - c["lambda_sd_n"])[m].max()
    est_err = np.abs(c["lambda_hat_n"] - c["lambda_s_n"])[m].max()
    transp = np.abs(c["lambda_v_n"] - c["lambda_sd_n"])[m].max()
    v_vs_s = np.abs(c["lambda_v_n"] - c["lambda_s_n"])[m].max()
    grad = _angle_deg(c["jhat_0"], c["jhat_1"], c["n_true_0"], c["n_true_1"])[m].max()
    track = 1e3 * np.hypot(c["x_s_m_0"] - c["x_m_m_0"], c["x_s_m_1"] - c["x_m_m_1"])[m].max()
    print(f"\ncontinuous, t >= {T_CHECK} s: |lambda_s - lambda_sd| {f_err:.3f} N, "
          f"|lambda_hat - lambda_s| {est_err:.3f} N, |lambda_v - lambda_sd| {transp:.3f} N, "
          f"|lambda_v - lambda_s| {v_vs_s:.3f} N, angle(Jhat, n) {grad:.3f} deg, "
          f"|x_s - x_m| {track:.4f} mm")
    assert f_err < 3.0
    assert est_err < 2.0
    assert transp < 4.0
    assert v_vs_s < 2.0
    assert grad < 3.0
    assert track < 0.3
    # the initial 36.9 deg gradient error is removed within the first second (Figure 9)
    first = _angle_deg(c["jhat_0"][0], c["jhat_1"][0], c["n_true_0"][0], c["n_true_1"][0])
    assert first > 30.0
