"""The linearised model of direct force reflection (harness/stability.py, docs/schemes.md):
the loop assembly against hand-computed matrices, its RK4 map and the scheme master's step
against RK4 (the latter of the master's laws written with matrices), each block
against the code it linearises (differences of two runs of the real laws with a small
perturbation), the spectral radius at a known-stable and a known-unstable delay, and the
model's verdicts against short in-process reference runs."""
from __future__ import annotations

import math
import warnings

import msgspec
import numpy as np
import pytest

from conftest import PAPER
from common import config
from harness import stability as st

BASE = config.load(PAPER)


def _direct(force="measured", **scheme):
    return config.replace(BASE, scheme=config.Scheme(kind="direct", force=force, **scheme))


# ----------------------------------------------------------------------- assembly
def _scalar(a, b, c, d=0.0):
    return st.LinearNode(np.array([[a]]), np.array([[b]]), np.array([[c]]), np.array([[d]]),
                         {"u": 1}, {"y": 1})


def _gain(k):
    return st.LinearNode(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[k]]),
                         {"u": 1}, {"y": 1})


def test_close_loop_one_state_by_hand():
    a, b, c, k = 0.9, 0.5, 2.0, 0.3
    nodes = {"p": _scalar(a, b, c), "k": _gain(-k)}
    A, _ = st.close_loop(nodes, [("p", "y", "k", "u", 0), ("k", "y", "p", "u", 0)])
    assert A.shape == (1, 1) and A[0, 0] == pytest.approx(a - b * k * c, abs=1e-15)
    # one tick on the way back: X = (x, u[k-1] buffered); x' = a x + b buf, buf' = -k c x
    A1, lay = st.close_loop(nodes, [("p", "y", "k", "u", 0), ("k", "y", "p", "u", 1)])
    np.testing.assert_allclose(A1, [[a, b], [-k * c, 0.0]], atol=1e-15)
    # two ticks out: X = (x, y[k-1], y[k-2]); u = -k y[k-2]
    A2, _ = st.close_loop(nodes, [("p", "y", "k", "u", 2), ("k", "y", "p", "u", 0)])
    np.testing.assert_allclose(A2, [[a, 0.0, -b * k], [c, 0.0, 0.0], [0.0, 1.0, 0.0]], atol=1e-15)
    assert st.spectral_radius(A2) == pytest.approx(max(abs(np.roots([1.0, -a, 0.0, b * k * c]))))


def test_close_loop_refuses_algebraic_loops_and_open_inputs():
    with pytest.raises(ValueError, match="algebraic loop"):
        st.close_loop({"a": _gain(1.0), "b": _gain(1.0)}, [("a", "y", "b", "u", 0), ("b", "y", "a", "u", 0)])
    with pytest.raises(ValueError, match="not linked"):
        st.close_loop({"p": _scalar(0.5, 1.0, 1.0)}, [])


def test_open_inputs_give_the_transfer_function():
    a, b, c, k = 0.9, 0.5, 2.0, 0.3
    A, B, C, D, _ = st.close_loop({"p": _scalar(a, b, c), "k": _gain(-k)}, [("p", "y", "k", "u", 0)],
                                  inputs=[("p", "u")], outputs=[("k", "y")])
    G = st.frequency_response(A, B, C, D, 50.0, 1e-3)[0, 0]
    z = np.exp(2j * math.pi * 50.0 * 1e-3)
    assert G == pytest.approx(-k * c * b / (z - a), rel=1e-12)


def _rk4(acc, x0: np.ndarray, dt: float, substeps: int):
    """Classical RK4 of the second-order system qdd = acc(s, q, qd) over [0, dt], the state
    x = (q, qd): the reference both rk4_map and the scheme master's step are checked against."""
    h = dt / substeps
    x = np.array(x0, dtype=float)
    n = len(x) // 2

    def f(s, x):
        return np.concatenate([x[n:], acc(s, x[:n], x[n:])])
    for i in range(substeps):
        s = i * h
        k1 = f(s, x)
        k2 = f(s + h / 2, x + h / 2 * k1)
        k3 = f(s + h / 2, x + h / 2 * k2)
        k4 = f(s + h, x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_rk4_map_is_rk4():
    """``rk4_map`` on a linear ODE with the input held equals RK4, for one and for several
    substeps (the scheme master's step is RK4: the next test)."""
    Ac = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0], [-900.0, 50.0, -30.0, 2.0],
                   [40.0, -1500.0, 1.0, -45.0]])
    Bc = np.array([[0.0], [0.0], [3.0], [-2.0]])
    u = 0.7
    x0 = np.array([0.01, -0.02, 0.3, 0.1])
    for sub in (1, 3):
        x = _rk4(lambda s, q, qd: Ac[2:] @ np.concatenate([q, qd]) + Bc[2:, 0] * u, x0, 1e-3, sub)
        Phi, Gam = st.rk4_map(Ac, Bc, 1e-3, sub)
        np.testing.assert_allclose(Phi @ x0 + Gam[:, 0] * u, x, rtol=1e-12, atol=1e-15)


def _operator_acc(m, fb, st_, k, render):
    """The scheme master's device (1) with the operator of docs/schemes.md, written with the
    general ``Arm.terms`` and matrices: qdd(s, q, qd) over tick k, and the push direction n."""
    arm, dt = m.arm, m.dt
    x_d, v_d = (np.array(v) for v in m.path(k * dt))
    F = np.array(fb.f) if render else np.zeros(2)    # direct: the hand feels -F_m = F_env
    g = F + 1.0 * np.array(fb.jhat)
    n = g / np.linalg.norm(g)
    J0 = np.array(arm.terms(st_.q, st_.qd).J)
    tau_m = J0.T @ F
    lam_sd = m.force(k * dt)
    lam_r = lam_sd * min(1.0, k * dt / m.ramp)
    fpush = (lam_r + (0.0 if m.kh else m.ki * st_.int_f)) if render else 0.0
    bh, kh = (m.bh, m.kh) if render else (0.0, 0.0)
    Q = np.eye(2) - np.outer(n, n)
    Kp, Kv, Ki = (np.diag(v) for v in (m.Kp, m.Kv, m.Ki))
    eps2 = m.sigma_min2

    def acc(s, q, qd):
        T = arm.terms(tuple(q), tuple(qd))
        H, N, x, J = (np.array(v) for v in (T.H, T.N, T.x, T.J))
        dx = x - x_d - v_d * s
        s2 = np.linalg.svd(J, compute_uv=False)[-1] ** 2
        P = (np.linalg.inv(J) if s2 >= eps2 else
             np.linalg.solve(J.T @ J + (1.0 - s2 / eps2) * eps2 * np.eye(2), J.T))
        r = Kp @ P @ Q @ dx + Kv @ P @ Q @ (J @ qd - v_d) + Ki @ np.array(st_.int_e)
        F_hand = Q @ P.T @ r + (fpush + bh * n @ J @ qd + kh * n @ dx) * n
        return np.linalg.solve(H, tau_m - J.T @ F_hand - N)
    return acc, n


@pytest.mark.parametrize("case", ["regular", "substeps", "impedance", "no render", "singular"])
def test_scheme_master_step_is_rk4_of_its_laws(case):
    """One step of SchemeMaster (its stages in one loop, the plain-float terms written out)
    equals RK4 of the device and operator laws written with matrices, in the regular
    region and near the singularity (damped least squares)."""
    from common.schema import SchemeFeedback
    from master_proc.schemes import SchemeMaster
    kw = {"impedance": dict(operator="impedance")}.get(case, {})
    sc = _direct(**kw)
    if case == "substeps":
        sc = config.replace(sc, master=msgspec.structs.replace(sc.master, kind="physical",
                                                               device_substeps=3))
    m = SchemeMaster.from_scenario(sc)
    s0 = m.initial((0.0, 0.0), (0.5, 0.3))
    q = (0.2, 0.25) if case == "singular" else s0.q
    s0 = s0._replace(q=q, qd=(0.3, -0.4), int_e=(0.01, -0.02), int_f=0.5)
    fb = SchemeFeedback(12.0, (1.0, -15.0), (0.1, -0.99), (0.5, 0.3), (0.0, 0.0))
    render = case != "no render"
    k = 700
    new, _ = m.step(s0, fb, k, render=render)
    acc, _ = _operator_acc(m, fb, s0, k, render)
    x = _rk4(acc, np.array(s0.q + s0.qd), m.dt, m.substeps)
    np.testing.assert_allclose(new.q + new.qd, x, rtol=1e-9, atol=1e-12)
    if case == "singular":              # the damped inverse was in use
        _, _, J00, J01, J10, J11 = m.arm.fkj2(*q)
        assert np.linalg.svd(np.array([[J00, J01], [J10, J11]]), compute_uv=False)[-1] ** 2 < m.sigma_min2


def test_push_blend_is_the_masters():
    from master_proc import schemes
    assert st.PUSH_BLEND_N == schemes.PUSH_BLEND_N


# ----------------------------------------------------------------------- blocks vs code
def _lin_response(node, inputs, x0=None):
    x = np.zeros(node.A.shape[0]) if x0 is None else x0
    ys = []
    for u in inputs:
        ys.append(node.C @ x + node.D @ u)
        x = node.A @ x + node.B @ u
    return np.array(ys)


def test_master_block_is_the_scheme_master_linearised():
    """Two runs of SchemeMaster at the equilibrium (at its depth under the start point),
    fed the static force lambda* n and the same plus a small random force: their difference
    in the command (x_m, xd_m) per newton is the block's response (a constant desired
    force, no lean-in ramp)."""
    from common.initial import initial_conditions
    from common.schema import SchemeFeedback
    from master_proc.schemes import SchemeMaster
    h = msgspec.structs.replace(BASE.human, force=config.Force(kind="constant", base_n=20.0))
    sc = config.replace(_direct(human_force_ramp_s=0.0), human=h)
    op = st.operating_point(sc)
    node = st.master_block(sc, op)
    m = SchemeMaster.from_scenario(sc)
    ic = initial_conditions(sc)
    rng = np.random.default_rng(3)
    N, eps = 80, 1e-3
    du = rng.normal(size=(N, 2))
    F0 = op.lam * op.n
    outs = []
    for e in (0.0, eps):
        s = m.initial(ic.q0, ic.x0)._replace(q=tuple(op.q_m))
        y = []
        for k in range(N):
            c = m.output(s, k)
            y.append(list(c.x_m) + list(c.xd_m))
            f = tuple(F0 + e * du[k])
            s, _ = m.step(s, SchemeFeedback(op.lam, f, tuple(op.n), tuple(op.x), (0.0, 0.0)), k)
        outs.append(np.array(y))
    real = (outs[1] - outs[0]) / eps
    lin = _lin_response(node, du)
    scale = np.abs(real).max(axis=0)
    assert np.all(scale > 0)
    # 0.5 %: the baseline is not quite at rest (the master's depth is not exactly along n,
    # so the human's tangential PID pulls it 0.1 mm in 80 ticks); a wrong term is O(1)
    assert np.all(np.abs(lin - real) <= 1e-2 * scale)


@pytest.mark.parametrize("force", ["measured", "estimated"])
def test_slave_block_is_the_scheme_slave_linearised(force):
    """SchemeSlave (joint PD, observer, force fed back) at its static equilibrium (the
    master's command at its depth, the slave's joints on the surface, the observer's
    disturbance state at the contact's) against the same with small random joint, command
    and sensor inputs: torque and feedback."""
    from common.initial import initial_conditions
    from common.schema import SchemeCommand
    from slave_proc.observer import ObserverState
    from slave_proc.schemes import SchemeSlave, SchemeSlaveState
    sc = _direct(force)
    op = st.operating_point(sc)
    node = st.slave_block(sc, op, force)
    sl = SchemeSlave.from_scenario(sc)
    ic = initial_conditions(sc)
    H = st._HJD(sc.arm.build(), op.q)[0]
    z1 = tuple(-np.linalg.solve(H, op.tau))
    s0 = SchemeSlaveState(ObserverState(tuple(op.q), (0.0, 0.0), (z1, (0.0, 0.0))), ic.jhat0,
                          tuple(op.x_m), tuple(op.q_m), 0.0, 0.0, -1, 0)
    rng = np.random.default_rng(5)
    N, eps = 60, 1e-8
    du = rng.normal(size=(N, 10))
    du[:, 8:] = 0.0                                   # qd: the code's PD uses the observer's
    outs = []
    for e in (0.0, eps):
        s = s0
        y = []
        for k in range(N):
            u = e * du[k]
            q = (op.q[0] + u[0], op.q[1] + u[1])
            cmd = SchemeCommand((op.x_m[0] + u[2], op.x_m[1] + u[3]), (u[4], u[5]), 20.0)
            F0 = op.lam * op.n
            fm = (F0[0] + u[6], F0[1] + u[7]) if force == "measured" else None
            s, tau, fb, _ = sl.step(s, q, cmd, k, fm)
            y.append(list(tau) + list(fb.f))
        outs.append(np.array(y))
    # at rest: the torque is tau*, the force fed back lambda* n
    np.testing.assert_allclose(outs[0][-1], list(op.tau) + list(op.lam * op.n), rtol=1e-9, atol=1e-9)
    real = (outs[1] - outs[0]) / eps
    lin = _lin_response(node, du)
    for j in range(4):
        np.testing.assert_allclose(lin[:, j], real[:, j], atol=1e-5 * np.abs(real[:, j]).max() + 1e-9)


def test_plant_block_is_the_contact_plant_linearised():
    """ContactPlant pressed on the surface with lambda* = 20 N at rest, against the same
    with small random torques: the joints (the slide along the surface) and the force
    sensor's reading (the force of the previous tick).  Without the static force's
    turning with the pose (K of plant_block) the slide is 21 % off after 60 ticks."""
    from plant_proc.plant import ContactPlant
    sc = _direct()
    op = st.operating_point(sc)
    assert op.lam == 20.0
    node = st.plant_block(sc, op)
    pl = ContactPlant.from_scenario(sc)
    arm = sc.arm.build()
    J = np.array(arm.jacobian(tuple(op.q)))
    tau0 = -J.T @ op.n * op.lam
    np.testing.assert_allclose(tau0, op.tau, rtol=1e-12)
    il = pl.truth_columns().index("lambda_s_n")
    rng = np.random.default_rng(7)
    N, eps = 60, 1e-4
    du = rng.normal(size=(N, 2))
    outs = []
    for e in (0.0, eps):
        s = pl.initial(tuple(op.q))
        F = np.zeros(2)
        y = []
        for k in range(N):
            y.append(list(s.q) + list(F))
            s, truth = pl.step(s, tuple(tau0 + e * du[k]))
            F = truth[il] * np.array(truth[-2:])        # lambda times the true normal
        outs.append(np.array(y))
    real = (outs[1] - outs[0]) / eps
    lin = _lin_response(node, du)[:, :4]
    for j in range(4):
        np.testing.assert_allclose(lin[:, j], real[:, j], atol=1e-4 * np.abs(real[:, j]).max())


# ----------------------------------------------------------------------- the loop
def test_spectral_radius_at_a_stable_and_an_unstable_delay():
    sc = _direct()
    rows = {r["delay_ticks"]: r for r in st.spectrum(sc, [2, 10], "measured")}
    assert rows[2]["stable"] and rows[2]["rho"] < 1.0
    assert rows[2]["rho_osc"] < 0.995                 # the oscillatory modes decay
    assert not rows[10]["stable"] and rows[10]["rho"] > 1.01
    assert 8.0 < rows[10]["freq_hz"] < 13.0            # the force loop's ~10 Hz mode
    est = st.spectrum(sc, [0], "estimated")[0]
    assert not est["stable"] and est["rho"] > 1.01      # lambda-hat: unstable without delay


def test_boundary_at_the_start_and_along_the_path():
    sc = _direct()
    assert st.boundary(sc, "measured", 0.0, 20) == 8
    assert st.boundary(sc, "measured", 2.5, 20) == 5
    assert st.boundary(sc, "estimated", 0.0, 5) == 0
    scan = st.path_scan(sc, [4, 5, 6], "measured", times=[1.5, 2.0, 2.5, 3.0, 3.5])
    g4, g5, g6 = scan["growth"]
    assert g4 == 1.0 and 10.0 < g5 < 1e3 and g6 > 1e5


def test_the_one_degree_of_freedom_reduction_misses_the_observer_velocity():
    """A mass-damper master against a delayed spring-damper slave (the first model of
    issue 12) fails from 2 ticks; so does the full model with the slave's damping on the
    true velocity; the full model with the observer's q2hat, as in the code, from 8."""
    sc = _direct()
    p = st.normal_parameters(sc)

    def reduced(d):
        A, _ = st.normal_loop(p["m_master_kg"], p["d_master_ns_m"] + p["b_hand_ns_m"],
                              p["k_contact_n_m"], p["b_contact_ns_m"], 1 + 2 * d)
        return st.spectral_radius(A)
    assert reduced(1) < 1.0 < reduced(2)
    assert st.boundary(sc, "measured", 0.0, 10, velocity="true") == 2
    assert st.boundary(sc, "measured", 0.0, 10) == 8
    # the slave's answer to a commanded depth at the loop's 11 Hz: about half the
    # spring-damper's, with more phase lead
    w = 2 * math.pi * 11.0
    obs = st.wall_response(sc, 11.0)
    sd = p["k_contact_n_m"] + 1j * w * p["b_contact_ns_m"]
    assert 0.3 < abs(obs) / abs(sd) < 0.6
    assert np.angle(obs) > np.angle(sd)


def test_observer_estimate_lags_by_tens_of_ticks():
    gain, lag = st.observer_lag(_direct(), 6.6)
    assert 30.0 < lag < 60.0 and 0.8 < gain < 1.3
    assert st.observer_lag(_direct(), 0.01)[0] == pytest.approx(1.0, abs=1e-3)


# ----------------------------------------------------------------------- against runs
def _run(sc, tmp_path, name):
    from harness import sim
    from harness.report import load_run
    d = tmp_path / name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sim.run_reference(sc, d, progress=False)
    return load_run(d)[0]


def _delayed(sc, d, ticks):
    links = msgspec.structs.replace(sc.links, master_to_slave=d, slave_to_master=d)
    return config.with_ticks(config.replace(sc, links=links), ticks)


def test_model_agrees_with_short_reference_runs(tmp_path):
    """Measured force: at 3 ticks (model: stable) the 10 Hz band of the contact force
    decays; at 8 ticks (model: unstable at the start pose, |z| 1.0053 at 11.2 Hz) it grows
    at the model's frequency and about its rate until contact is lost.  Estimated force at
    zero delay (model: unstable): contact is lost within 0.2 s."""
    from scipy import signal
    sc = _direct()
    b, a = signal.butter(4, [6, 16], btype="band", fs=1000)

    def band(lam):
        return signal.filtfilt(b, a, lam)
    r3 = _run(_delayed(sc, 3, 1600), tmp_path, "d3")
    y3 = band(r3["lambda_s_n"])                # after the lean-in's transient (0.5 s ramp)
    assert np.all(r3["contact"] > 0.5)
    assert np.sqrt(np.mean(y3[1300:1500] ** 2)) < 0.2 * np.sqrt(np.mean(y3[800:1000] ** 2))

    r8 = _run(_delayed(sc, 8, 1000), tmp_path, "d8")
    y8 = band(r8["lambda_s_n"])[300:900]
    zc = np.flatnonzero(np.diff(np.sign(y8)) != 0)
    f_sim = (len(zc) - 1) / 2 / ((zc[-1] - zc[0]) * 1e-3)
    env = np.abs(signal.hilbert(y8))[50:-50]
    g_sim = math.exp(np.polyfit(np.arange(len(env)), np.log(env), 1)[0])
    rho, f_mod = st.oscillatory_mode(st.direct_loop(sc, 8, "measured", t=0.6)[0], 1e-3)
    assert f_sim == pytest.approx(f_mod, rel=0.05)
    assert g_sim > 1.002 and math.log(g_sim) == pytest.approx(math.log(rho), rel=0.35)

    re = _run(_delayed(_direct("estimated"), 0, 300), tmp_path, "est0")
    assert np.any(re["contact"][:200] < 0.5)


def test_teleop_study_boundary_prints_both_forces(capsys, tmp_path):
    """``teleop study boundary`` (harness.cli -> harness.stability.main): the table per
    delay at the start pose for both forces (the study's --force does not narrow it), the
    boundary, boundary.json; --no-path of ``python -m harness.stability`` skips the scan."""
    import argparse
    import json
    from harness import cli
    assert cli.main(["study", "boundary", "--delays", "7,8", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "force = measured: spectral radius above 1 from d* = 8 ticks" in out
    assert "force = estimated: spectral radius above 1 from d* = 0 ticks" in out
    assert "along the path" in out
    res = json.loads((tmp_path / "boundary.json").read_text())
    rows = res["forces"]["measured"]["at_operating_point"]
    assert [r["stable"] for r in rows] == [True, False]
    ap = argparse.ArgumentParser()
    st.add_arguments(ap)
    assert st.main(ap.parse_args(["--delays", "2", "--force", "measured", "--no-path"])) == 0
    out = capsys.readouterr().out
    assert "estimated" not in out and "along the path" not in out and "d* = > 2" in out
