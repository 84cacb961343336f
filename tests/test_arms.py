"""Tests of the n-joint path (issue 13): URDF arms through Pinocchio, surfaces in 3-D, and
the n-joint observer, estimator, slave law, plant and master.

References: the hand-written planar model (``common.arm.PlanarArm``) against a URDF of the
same arm, central finite differences for the surfaces, single ticks against values worked
out by hand on a stub arm with constant H, N and J, and the 2-link fast path for the
n-joint forms (which must reduce to it).
"""
from __future__ import annotations

import copy
import math

import msgspec
import numpy as np
import pytest

from common import config
from common.arm import PlanarArm
from common.pinarm import PinArm, load_urdf_arm, model_from_urdf
from common.schema import MasterCommand, check_wire
from common.surface import make_surface
from conftest import PAPER, SCENARIOS
from plant_proc.plant import ContactPlant, ContactPlantN
from slave_proc.controller import SlaveControllerN
from slave_proc.estimator import GradientEstimator, GradientEstimatorN
from slave_proc.observer import GPIObserver, GPIObserverN

PAPER_L, PAPER_M = (0.38, 0.38), (3.9473, 0.6232)
G0 = 9.81


def planar_urdf(lengths, masses, com_fractions, inertias) -> str:
    """URDF text of a planar chain of revolute z joints, link a along its x axis."""
    parts = ['<robot name="planar"><link name="base"/>']
    parent, offset = "base", 0.0
    for a, (l, m, f, I) in enumerate(zip(lengths, masses, com_fractions, inertias)):
        parts.append(
            f'<joint name="j{a}" type="revolute"><parent link="{parent}"/><child link="l{a}"/>'
            f'<origin xyz="{offset!r} 0 0"/><axis xyz="0 0 1"/>'
            '<limit effort="100" velocity="10" lower="-10" upper="10"/></joint>'
            f'<link name="l{a}"><inertial><origin xyz="{f * l!r} 0 0"/><mass value="{m!r}"/>'
            f'<inertia ixx="0.001" iyy="{I!r}" izz="{I!r}" ixy="0" ixz="0" iyz="0"/></inertial></link>')
        parent, offset = f"l{a}", l
    parts.append(f'<joint name="tip_joint" type="fixed"><parent link="{parent}"/><child link="tip"/>'
                 f'<origin xyz="{offset!r} 0 0"/></joint><link name="tip"/></robot>')
    return "".join(parts)


def urdf_twin(arm: PlanarArm) -> PinArm:
    xml = planar_urdf(arm.l, arm.m, [c / l for c, l in zip(arm.c, arm.l)], arm.I)
    return PinArm(model_from_urdf(xml=xml), "tip", friction=arm.d, gravity_vector=(0.0, -arm.g0, 0.0))


# --------------------------------------------------------------------------- Pinocchio arms
@pytest.mark.parametrize("arm", [PlanarArm(PAPER_L, PAPER_M, friction=(1.2, 1.2), gravity=G0),
                                 PlanarArm((0.3, 0.25, 0.2), (3.0, 1.5, 1.0), (0.4, 0.5, 0.6),
                                           (0.02, 0.01, 0.004), (1.2, 0.7, 0.3), G0)],
                         ids=["paper2link", "planar3"])
def test_urdf_arm_equals_the_hand_written_model(arm):
    """H, N = C qd + D qd + g, x, J and Jdot qd of the URDF (Pinocchio) equal the planar
    model's to 1e-12 at random states."""
    twin = urdf_twin(arm)
    assert twin.n == arm.n
    rng = np.random.default_rng(13)
    for _ in range(20):
        q = tuple(rng.uniform(-math.pi, math.pi, arm.n))
        qd = tuple(rng.uniform(-3.0, 3.0, arm.n))
        H, N, x, J, jdq = (np.array(v) for v in arm.terms(q, qd))
        Hp, Np, xp, Jp, jdqp = twin.dyn(q, qd)
        np.testing.assert_allclose(Hp, H, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Np, N, rtol=0, atol=1e-12)
        np.testing.assert_allclose(xp[:2], x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Jp[:2], J, rtol=0, atol=1e-12)
        np.testing.assert_allclose(jdqp[:2], jdq, rtol=0, atol=1e-12)
        assert abs(xp[2]) < 1e-15 and np.abs(Jp[2]).max() < 1e-15      # stays in its plane


def test_panda_from_example_robot_data():
    arm = load_urdf_arm(model="panda", tip_frame="panda_hand_tcp",
                        locked=("panda_finger_joint1", "panda_finger_joint2"), gravity=G0)
    assert arm.n == 7 and arm.dim == 3
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
    H, N, x, J, _ = arm.dyn(q, np.zeros(7))
    np.testing.assert_allclose(H, H.T, atol=1e-14)
    assert np.linalg.eigvalsh(H).min() > 0
    np.testing.assert_allclose(N, arm.gravity(q), atol=1e-12)     # at rest N = g(q)
    h = 1e-6                                                        # J against central differences
    fd = np.column_stack([(np.array(arm.fk(q + h * e)) - np.array(arm.fk(q - h * e))) / (2 * h)
                          for e in np.eye(7)])
    np.testing.assert_allclose(J, fd, atol=1e-8)


def test_tip_offset_moves_the_tip_point_and_its_jacobian():
    arm = PlanarArm(PAPER_L, PAPER_M)
    xml = planar_urdf(arm.l, arm.m, (0.5, 0.5), arm.I)
    base = PinArm(model_from_urdf(xml=xml), "tip")
    off = PinArm(model_from_urdf(xml=xml), "tip", tip_offset=(0.05, 0.02, 0.0))
    q, qd = np.array([0.3, -0.7]), np.array([1.1, -0.4])
    th = q.sum()
    x0 = base.fk(q)
    want = np.array(x0) + np.array([0.05 * math.cos(th) - 0.02 * math.sin(th),
                                    0.05 * math.sin(th) + 0.02 * math.cos(th), 0.0])
    np.testing.assert_allclose(off.fk(q), want, atol=1e-14)
    _, _, _, J, jdq = off.dyn(q, qd)
    h = 1e-6
    for i, e in enumerate(np.eye(2)):
        fd = (np.array(off.fk(q + h * e)) - np.array(off.fk(q - h * e))) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, atol=1e-8)
    # Jdot qd = d/dt (J qd) along q + t qd at fixed qd
    fd = (off.fkj(q + h * qd)[1] @ qd - off.fkj(q - h * qd)[1] @ qd) / (2 * h)
    np.testing.assert_allclose(jdq, fd, atol=1e-7)


# --------------------------------------------------------------------------- surfaces
SHAPES = [("plane3", dict(point_m=(0.5, 0.0, 0.35), normal=(0.2, -0.1, 1.0)), (0.4, 0.1, 0.37)),
          ("sphere", dict(center_m=(0.4, 0.1, 0.2), radius_m=0.15), (0.5, 0.2, 0.3)),
          ("sphere", dict(center_m=(0.4, 0.1, 0.2), radius_m=0.15, side="inside"), (0.45, 0.12, 0.25)),
          ("cylinder", dict(center_m=(0.4, 0.0, 0.3), axis=(0.0, 1.0, 0.3), radius_m=0.1), (0.52, 0.1, 0.33)),
          ("circle", dict(center_m=(0.4, 0.0), radius_m=0.1), (0.33, 0.05)),
          ("ellipse", dict(center_m=(0.4, 0.0), semi_axes_m=(0.12, 0.08)), (0.33, 0.06))]


@pytest.mark.parametrize("kind,params,x", SHAPES, ids=[s[0] + str(i) for i, s in enumerate(SHAPES)])
def test_surface_gradient_and_hessian_match_finite_differences(kind, params, x):
    s = make_surface(kind, **params)
    x = np.array(x)
    phi, g, Hs = s.evaln(x)
    h = 1e-5
    E = np.eye(len(x))
    fd_g = np.array([(s.evaln(x + h * e)[0] - s.evaln(x - h * e)[0]) / (2 * h) for e in E])
    fd_H = np.column_stack([(s.evaln(x + h * e)[1] - s.evaln(x - h * e)[1]) / (2 * h) for e in E])
    tol = 1e-4 if kind == "ellipse" else 1e-8          # the ellipse's own derivatives are differences
    np.testing.assert_allclose(g, fd_g, atol=tol)
    np.testing.assert_allclose(Hs, fd_H, atol=1e-3 if kind == "ellipse" else 1e-5)
    assert phi == pytest.approx(s.phi(tuple(x)), abs=1e-15)
    if kind != "ellipse":
        p = np.array(s.closest_point(tuple(x)))
        assert abs(s.evaln(p)[0]) < 1e-12                                     # on the surface
        assert np.linalg.norm(s.evaln(p)[1]) == pytest.approx(1.0, abs=1e-12)  # unit gradient


# --------------------------------------------------------------------------- configuration
@pytest.fixture
def panda_dict():
    return config.to_dict(config.load(SCENARIOS / "panda_plane.toml"))


def rejects(d) -> str:
    with pytest.raises((msgspec.ValidationError, ValueError)) as e:
        msgspec.convert(d, type=config.Scenario)
    return str(e.value)


def test_shipped_scenarios_load():
    for name, n, dim in (("planar3", 3, 2), ("panda_plane", 7, 3), ("panda_sphere", 7, 3),
                         ("panda_mujoco", 7, 3)):
        sc = config.load(SCENARIOS / f"{name}.toml")
        assert (sc.n, sc.arm.dim, sc.is_paper_arm) == (n, dim, False)
    assert config.load(PAPER).is_paper_arm


@pytest.mark.parametrize("edit,key", [
    (lambda d: d["arm"].update(model="nosuch"), "model"),
    (lambda d: d["arm"].update(model=None, urdf="no/such.urdf"), "urdf"),
    (lambda d: d["arm"].update(urdf="x.urdf"), "urdf"),                     # both urdf and model
    (lambda d: d["arm"].update(tip_frame="panda_nose"), "tip_frame"),
    (lambda d: d["arm"].update(locked_joints=["panda_joint9"]), "locked_joints"),
    (lambda d: d["arm"].update(rest_rad=[0.0] * 6), "rest_rad"),
    (lambda d: d["arm"].update(friction_nms=[0.5] * 9), "friction_nms"),
    (lambda d: d["arm"].update(lengths_m=[0.3, 0.3]), "lengths_m"),
    (lambda d: d["surface"].update(point_m=[0.5, 0.0]), "normal"),          # 2 and 3 entries
    (lambda d: d["surface"].update(point_m=[0.5, 0.0], normal=[0.0, 1.0]), "surface.kind"),  # 2-D, 3-D arm
    (lambda d: d["surface"].update(normal=[0.0, 0.0]), "normal"),
    (lambda d: d["surface"].update(kind="sphere"), "center_m"),
    (lambda d: d["surface"].update(kind="cylinder", point_m=None, normal=None,
                                   center_m=[0.5, 0.0, 0.0], radius_m=0.35), "axis"),
    (lambda d: d["surface"].update(axis=[0.0, 0.0, 1.0]), "axis"),          # not used by a plane
    (lambda d: d["slave"]["estimator"].update(initial_gradient=[0.0, 1.0]), "initial_gradient"),
    (lambda d: d["slave"]["controller"].update(K_ps=[1.0] * 6), "slave.controller.K_ps"),
    (lambda d: d["master"].update(kind="hydraulic"), "master.kind"),
    (lambda d: d["master"].update(kind="physical", arm=dict(lengths_m=[0.4, 0.4], masses_kg=[1.0, 1.0])),
     "master.arm"),                                   # the n-joint device is the slave arm
    (lambda d: d["human"]["path"].update(kind="arc", center_m=[0.5, 0.0, 0.35]), "kind"),
])
def test_bad_urdf_and_surface_keys_are_named(panda_dict, edit, key):
    d = copy.deepcopy(panda_dict)
    edit(d)
    msg = rejects(d)
    *parents, leaf = key.split(".")
    assert leaf in msg, msg
    if parents:
        assert ".".join(parents) in msg or f"`$.{'.'.join(parents)}" in msg, msg


def test_urdf_file_loads_from_the_scenario(tmp_path, panda_dict):
    arm = PlanarArm(PAPER_L, PAPER_M)
    f = tmp_path / "planar2.urdf"
    f.write_text(planar_urdf(arm.l, arm.m, (0.5, 0.5), arm.I))
    d = copy.deepcopy(panda_dict)
    d["arm"] = dict(kind="urdf", urdf=str(f), tip_frame="tip", rest_rad=[0.3, 1.0],
                    gravity_mps2=0.0)
    msg = rejects(d)                    # 2 joints for a 3-D task space: named, not a crash
    assert "2 joints cannot move the tip in a 3-D task space" in msg


def test_the_can_joint_io_refuses_other_arms_naming_the_key():
    for jio in ("can", "virtual", "socketcan"):
        with pytest.raises(config.ScenarioError, match=f"arm: the CAN joint I/O \\(--joint-io {jio}\\) carries 2 joints"):
            check_wire(config.load(SCENARIOS / "planar3.toml"), jio)
    check_wire(config.load(SCENARIOS / "planar3.toml"))          # Zenoh carries any arm
    check_wire(config.load(PAPER), "can")


def test_message_types_are_sized_to_the_arm():
    from common import schema
    assert schema.message_types(2, 2) == schema.BY_NAME             # the paper's wire, unchanged
    t = schema.message_types(7, 3)
    assert t["joint_state"].fields == tuple(f"q_rad_{i}" for i in range(7)) + ("plant_safe",)
    assert t["joint_command"].fields == tuple(f"tau_nm_{i}" for i in range(7))
    assert t["master_command"].fields == ("x_m_m_0", "x_m_m_1", "x_m_m_2", "xd_m_m_s_0", "xd_m_m_s_1",
                                          "xd_m_m_s_2", "lambda_sd_n")
    assert len(t["slave_feedback"].fields) == 1 + 3 * 3 + 1
    assert all(t[k].code == schema.BY_NAME[k].code for k in t)
    # a receiver of one arm's message rejects another arm's by its size
    a = schema.Codec(t["joint_state"], "r")
    b = schema.Codec(schema.message_types(3, 2)["joint_state"], "r")
    with pytest.raises(schema.DecodeError) as e:
        a.decode(b.encode(1, 0, 0, (0.1, 0.2, 0.3, 0.0)))
    assert e.value.reason == "size"


@pytest.mark.parametrize("name, ticks", [("planar3", 80), ("panda_plane", 40), ("planar3_physical", 80)])
def test_lockstep_three_processes_equal_the_reference_for_other_arms(name, ticks, tmp_path):
    """`teleop start --mode lockstep` of an n-joint arm (3 joints planar; 7 joints, 3-D task
    space) equals the in-process reference bit for bit, with nothing rejected."""
    import json
    import subprocess
    import sys

    from harness import sim
    from harness.compare import diff_runs
    scen = SCENARIOS / f"{name}.toml"
    run = tmp_path / "mp"
    r = subprocess.run([sys.executable, "-m", "harness.cli", "start", "--mode", "lockstep", "--ticks",
                        str(ticks), "--out", str(run), "--no-figures", "--scenario", str(scen)],
                       capture_output=True, text=True, timeout=300, start_new_session=True)
    assert r.returncode == 0, r.stderr[-3000:]
    sim.run_reference(config.load(scen), tmp_path / "ref", progress=False, ticks=ticks)
    d, n, only = diff_runs(tmp_path / "ref", run)
    assert n == ticks and only == [] and len(d) > 50
    assert {k: v for k, v in d.items() if v != 0.0} == {}
    assert (run / "recording.rrd").stat().st_size > 0        # the default: a rerun recording
    for p in ("plant", "slave", "master"):
        meta = json.loads((run / f"meta_{p}.json").read_text())
        assert all(not v["rejected"] for v in meta["timing"]["inputs"].values()), meta["timing"]["inputs"]


# --------------------------------------------------------------------------- n-joint cores
class StubArm:
    """A 3-joint arm with constant H = diag(2, 4, 8), N = (1, 2, 3), x = A q, J = A (2 x 3):
    everything a tick computes is then worked out by hand."""

    n, dim = 3, 2
    A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

    def dyn(self, q, qd, jdq=True):
        q = np.asarray(q, float)
        return np.diag([2.0, 4.0, 8.0]), np.array([1.0, 2.0, 3.0]), self.A @ q, self.A, np.zeros(2)

    def fkj(self, q):
        return self.A @ np.asarray(q, float), self.A

    def fk(self, q):
        return tuple(self.A @ np.asarray(q, float))


def test_n_joint_observer_single_tick_by_hand():
    dt = 1e-3
    lam = (1.0e6, 2.0e4, 300.0, 50.0)          # lambda_0..3 (p = 2)
    obs = GPIObserverN(StubArm(), lam, dt)
    from slave_proc.observer import ObserverState
    st = ObserverState(np.array([0.1, 0.2, 0.3]), np.array([1.0, -1.0, 0.5]),
                       (np.array([0.5, 0.25, 0.0]), np.array([-1.0, 2.0, 4.0])))
    q = np.array([0.1 + 1e-4, 0.2, 0.3 - 2e-4])
    tau = np.array([3.0, 2.0, 11.0])
    new = obs.step(st, q, tau)
    e = np.array([1e-4, 0.0, -2e-4])
    acc = np.array([(3 - 1) / 2, (2 - 2) / 4, (11 - 3) / 8])                      # H^-1 (tau - N)
    np.testing.assert_allclose(new.qhat, st.qhat + dt * (st.q2hat + 50.0 * e), atol=1e-15)   # (13)
    np.testing.assert_allclose(new.q2hat, st.q2hat + dt * (acc + st.z[0] + 300.0 * e), atol=1e-15)  # (14)
    np.testing.assert_allclose(new.z[0], st.z[0] + dt * (st.z[1] + 2.0e4 * e), atol=1e-15)  # (15)
    np.testing.assert_allclose(new.z[1], st.z[1] + dt * 1.0e6 * e, atol=1e-15)             # (17)
    # with these numbers: q2hat_0 = 1 + 1e-3 (1 + 0.5 + 0.03) = 1.00153
    assert new.q2hat[0] == pytest.approx(1.00153, abs=1e-15)


def test_n_joint_slave_law_single_tick_by_hand():
    """One tick of (18), (21)-(25) on the stub arm, x_m = x(q) so that e_s = 0:
    tau = -K_vs (q2hat - qd_sd) - Qhat_s K_is int e_s - Jhat_s^T lambda_sd + Jhat_s^+ k_Fis dFbar."""
    dt = 1e-3
    c = SlaveControllerN(StubArm(), (1.0, 1.0, 1.0, 1.0), 10.0, 1e-4, (1.0, 1.0, 1.0),
                         (10.0, 20.0, 30.0), (100.0, 200.0, 300.0), 0.5, dt,
                         q_rest=(0.1, 0.2, 0.3), null_space_gain=0.0)
    q = np.array([0.1, 0.2, 0.3])
    st = c.initial(q, (0.0, 1.0))
    from slave_proc.observer import ObserverState
    st = st._replace(obs=ObserverState(q.copy(), np.array([0.3, 0.1, -0.2]),
                                       (np.array([1.0, 0.5, 0.25]), np.zeros(3))),
                     int_e=np.array([0.01, 0.02, 0.03]), dFbar=2.0)
    cmd = MasterCommand((0.1, 0.2), (0.1, 0.2), 5.0)
    new, tau, fb, _ = c.step(st, q, cmd)
    # qd_sd = A^+ xd_m = (0.1, 0.2, 0); Jhat_s = (0, 1) A = (0, 1, 0) = Jhat_s^+
    # -K_vs (q2hat - qd_sd) = (-2, 2, 6); K_is int e = (1, 4, 9), Qhat_s of it (1, 0, 9)
    # -Jhat_s^T 5 = (0, -5, 0); Jhat_s^+ 0.5 * 2 = (0, 1, 0)
    np.testing.assert_allclose(tau, (-3.0, -2.0, -3.0), atol=1e-9)
    # (18): H zhat_1 = (2, 2, 2), f = (J J^T)^-1 J H zhat_1 = (2, 2), lambda_hat = 2 sqrt 2
    assert fb.lambda_hat == pytest.approx(2.0 * math.sqrt(2.0), abs=1e-12)
    assert new.dFbar == pytest.approx(2.0 + dt * (2.0 * math.sqrt(2.0) - 5.0), abs=1e-15)
    np.testing.assert_allclose(new.int_e, st.int_e, atol=1e-12)        # e_s = 0
    np.testing.assert_allclose(fb.xd_s, (0.3, 0.1), atol=1e-15)        # J q2hat


def test_n_joint_estimator_turns_in_the_plane_of_jhat_and_f():
    est = GradientEstimatorN(10.0, 1e-4, 1e-3)
    j = est.step(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 3.0]), 3.0)
    c = 10.0 * 3.0 / (3.0 + 1e-4)
    a1 = 2.0 * math.atan(math.tan(math.pi / 4) * math.exp(-c * 1e-3))
    np.testing.assert_allclose(j, (math.sin(a1), 0.0, math.cos(a1)), atol=1e-15)
    # in 2-D it is the planar estimator's map
    planar = GradientEstimator(10.0, 1e-4, 1e-3)
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = rng.uniform(-math.pi, math.pi, 2)
        jh = np.array([math.cos(a), math.sin(a)])
        f = 7.0 * np.array([math.cos(b), math.sin(b)])
        np.testing.assert_allclose(est.step(jh, f, 7.0), planar.step(tuple(jh), tuple(f), 7.0), atol=1e-13)


def test_n_joint_observer_and_plant_reduce_to_the_2_link_fast_path():
    arm = PlanarArm(PAPER_L, PAPER_M, friction=(1.2, 1.2), gravity=G0)
    lam = config.load(PAPER).slave.observer.lambdas()
    o2, on = GPIObserver(arm, lam, 1e-3), GPIObserverN(arm, lam, 1e-3)
    q0 = arm.ik((0.32, 0.06), -1)
    s2, sn = o2.initial(q0), on.initial(q0)
    surf = make_surface("circle", center_m=(0.4, 0.0), radius_m=0.1)
    p2, pn = ContactPlant(arm, surf, 1e-3, 1), ContactPlantN(arm, surf, 1e-3, 1)
    ps2, psn = p2.initial(q0), pn.initial(q0)
    for k in range(50):
        tau = (3.0 * math.sin(0.1 * k) - 4.0, 2.0 + math.cos(0.05 * k))
        ps2, t2 = p2.step(ps2, tau)
        psn, tn = pn.step(psn, tau)
        np.testing.assert_allclose(tn, t2, rtol=0, atol=1e-9)
        q = p2.measure(ps2)
        s2, sn = o2.step(s2, q, tau), on.step(sn, q, tau)
        np.testing.assert_allclose(sn.q2hat, s2.q2hat, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(sn.z[1], s2.z[1], rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("name,ticks", [("planar3", 250), ("panda_plane", 150)])
def test_n_joint_closed_loop_keeps_contact_and_is_reproducible(name, ticks, tmp_path):
    from harness import sim
    from harness.report import load_run
    sc = config.load(SCENARIOS / f"{name}.toml")
    runs = []
    for i in range(2 if name == "planar3" else 1):
        info = sim.run_reference(sc, tmp_path / f"r{i}", progress=False, ticks=ticks)
        assert not info["faults"]
        runs.append(load_run(tmp_path / f"r{i}")[0])
    a = runs[0]
    assert a["contact"].min() == 1.0                               # never left the surface
    assert np.abs(a["phi_m"]).max() < 1e-9
    late = a["t_s"] >= 0.1
    err = np.abs(a["lambda_s_n"] - a["lambda_sd_n"])[late]
    assert err.max() < 8.0 and err[-1] < 4.0                         # the force loop has closed
    if len(runs) == 2:
        for k in a:
            np.testing.assert_array_equal(runs[1][k], a[k], err_msg=k)


# --------------------------------------------------------------------------- MuJoCo plant
def _paper_push(surface, f=20.0):
    """The paper arm at its start point and the joint torque -f J_phi^T that pushes the tip
    along the surface's inward normal with f newtons."""
    arm = PlanarArm(PAPER_L, PAPER_M, friction=(1.2, 1.2))
    q0 = arm.ik((0.32, 0.06), -1)
    n, J = surface.grad(arm.fk(q0)), arm.jacobian(q0)
    return arm, q0, tuple(-f * (n[0] * J[0][j] + n[1] * J[1][j]) for j in range(2))


def test_mujoco_model_has_the_arms_inertia():
    import mujoco
    from plant_proc.mujoco_plant import MujocoPlant
    arm = PlanarArm((0.3, 0.25, 0.2), (3.0, 1.5, 1.0), (0.4, 0.5, 0.6), (0.02, 0.01, 0.004), (1.2, 0.7, 0.3))
    p = MujocoPlant(arm, make_surface("circle", center_m=(0.4, 0.0), radius_m=0.1), 1e-3)
    q = (0.3, -0.6, 0.9)
    p.data.qpos[:] = q
    mujoco.mj_forward(p.model, p.data)
    M = np.zeros((3, 3))
    mujoco.mj_fullM(p.model, p.data, M)            # MuJoCo 4: (model, data, dst)
    np.testing.assert_allclose(M, np.array(arm.inertia(q)), atol=1e-12)
    np.testing.assert_allclose(p.data.site_xpos[0][:2], arm.fk(q), atol=1e-12)
    np.testing.assert_allclose(p.model.dof_damping, arm.d)


def test_mujoco_static_contact_force_equals_the_builtin_plants():
    """A constant push of 20 N along the normal of a plane: after 0.3 s both plants hold the
    tip with lambda = 20 N.  At rest the soft contact's force solves the same balance
    J_phi H^-1 (tau - N + J_phi^T lambda) = 0 as the rigid one; what remains is the soft
    contact's penetration delta (~4 um for solref (2 ms, 1)), which moves the tip and tilts
    the push by O(delta / l) ~ 1e-5, i.e. ~2e-4 N of 20 N: the tolerance is 1e-3 N."""
    from plant_proc.mujoco_plant import MujocoPlant
    surf = make_surface("plane", point_m=(0.32, 0.0), normal=(-1.0, 0.0))
    arm, q0, tau = _paper_push(surf)
    b, m = ContactPlant(arm, surf, 1e-3, 1), MujocoPlant(arm, surf, 1e-3, 0.002, 1.0, 0.001)
    sb, sm = b.initial(q0), m.initial(q0)
    for _ in range(300):
        sb, tb = b.step(sb, tau)
        sm, tm = m.step(sm, tau)
    assert tb[6] == pytest.approx(20.0, abs=1e-9)
    assert tm[6] == pytest.approx(tb[6], abs=1e-3)
    assert -1e-5 < tm[7] < 0.0                              # penetrates by micrometres
    np.testing.assert_allclose(tm[9:11], (-1.0, 0.0), atol=1e-12)   # MuJoCo's contact normal
    assert tm[8] == 1.0


def test_mujoco_paper_scenario_keeps_contact(tmp_path):
    from harness import sim
    from harness.report import load_run
    sc = config.load(SCENARIOS / "paper_mujoco.toml")
    sim.run_reference(sc, tmp_path, progress=False, ticks=300)
    a = load_run(tmp_path)[0]
    assert a["contact"].min() == 1.0
    assert np.abs(a["phi_m"]).max() < 2e-5
    assert np.abs(a["lambda_s_n"] - a["lambda_sd_n"])[100:].max() < 8.0


@pytest.mark.parametrize("edit,key", [
    (lambda d: d["plant"].update(contact_timeconst_s=0.001), "plant.contact_timeconst_s"),
    (lambda d: d["surface"].update(kind="ellipse", semi_axes_m=[0.1, 0.002], radius_m=None),
     "plant.tip_radius_m"),                  # tests/test_mujoco_surfaces.py: the surfaces
    (lambda d: d["plant"].update(substeps=4), "substeps"),
    (lambda d: d["plant"].update(engine="builtin"), "contact_timeconst_s"),
])
def test_mujoco_plant_config_errors_name_the_key(edit, key):
    d = config.to_dict(config.load(SCENARIOS / "paper_mujoco.toml"))
    edit(d)
    msg = rejects(d)
    assert key.split(".")[-1] in msg, msg


def test_n_joint_cores_reproduce_the_paper_fast_path_in_closed_loop():
    """The paper scenario for 300 ticks through the n-joint plant, slave and master (numpy,
    numerical IK) against the 2-link fast path: with a square Jacobian the IK has one
    solution on the branch of the seed and no null space, so both compute the same closed
    loop; they differ by rounding and the IK's damping (mu^2 = 1e-12)."""
    from common.trajectory import DesiredForce, make_path
    from harness.system import build
    from master_proc.master import IdealMasterN
    sc = config.load(PAPER)
    fast = build(sc)
    arm, dt, h, m, s = sc.arm.build(), sc.run.period_s, sc.human, sc.master, sc.slave
    c = s.controller
    plant = ContactPlantN.from_scenario(sc)
    slave = SlaveControllerN(arm, s.observer.lambdas(), s.estimator.gamma, s.estimator.epsilon_n,
                             c.K_ps, c.K_vs, c.K_is, c.k_Fis, dt, fast.q0, null_space_gain=0.0)
    master = IdealMasterN(arm, h.K_ph, h.K_vh, h.K_ih, h.k_Fh, h.k_Fih, m.k_Fv, m.k_Fiv, m.eta_per_s,
                          make_path(h.path), DesiredForce(h.force), dt, fast.q0, null_space_gain=0.0)
    jhat0 = tuple(s.estimator.initial_gradient)
    fs = fast.initial_states()
    ns = (plant.initial(fast.q0), slave.initial(fast.q0, jhat0), master.initial(fast.q0, fast.x0))
    worst = 0.0
    for k in range(300):
        rows = []
        for (p, sl, ma), (ps, ss, ms) in (((fast.plant, fast.slave, fast.master), fs), ((plant, slave, master), ns)):
            mc = ma.output(ms, k)
            ss, tau, fb, _ = sl.step(ss, p.measure(ps), mc)
            ps, truth = p.step(ps, tau)
            ms, _ = ma.step(ms, fb, k)
            rows.append((ps, ss, ms, np.array(truth), np.array(tau)))
        fs, ns = rows[0][:3], rows[1][:3]
        np.testing.assert_allclose(rows[1][4], rows[0][4], rtol=0, atol=1e-6, err_msg=f"tau, tick {k}")
        worst = max(worst, float(np.abs(rows[1][3] - rows[0][3]).max()))
    assert worst < 1e-7, worst          # seen: 1.3e-8 (lambda_s ~ 40 N: 3e-10 relative)


def test_mujoco_model_of_the_urdf_arm_is_pinocchios():
    """The Panda's MuJoCo model (from the same URDF, fingers locked) has Pinocchio's H, N and
    tip position at a random state, and a 3-D plane, sphere and cylinder as its surface."""
    import mujoco
    from plant_proc.engine import make_plant
    sc = config.load(SCENARIOS / "panda_mujoco.toml")
    p = make_plant(sc)
    arm = sc.arm.build()
    rng = np.random.default_rng(7)
    q = np.array(sc.arm.rest()) + rng.uniform(-0.3, 0.3, 7)
    qd = rng.uniform(-1.0, 1.0, 7)
    p.data.qpos[:], p.data.qvel[:] = q, qd
    mujoco.mj_forward(p.model, p.data)
    M = np.zeros((7, 7))
    mujoco.mj_fullM(p.model, p.data, M)
    H, N, x, _, _ = arm.dyn(q, qd)
    np.testing.assert_allclose(M, H, atol=1e-12)
    np.testing.assert_allclose(p.data.qfrc_bias + p.model.dof_damping * qd, N, atol=1e-10)
    np.testing.assert_allclose(p.data.site_xpos[0], x, atol=1e-12)
    d = config.to_dict(sc)
    G = mujoco.mjtGeom
    tilt = np.array([0.3, 0.0, 1.0]) / math.hypot(0.3, 1.0)
    for surf, want, zaxis in (
            ({"kind": "sphere", "center_m": [0.45, -0.1, 0.05], "radius_m": 0.3}, G.mjGEOM_SPHERE, None),
            ({"kind": "cylinder", "center_m": [0.45, -0.1, 0.2], "axis": [0.0, 2.0, 0.0],
              "radius_m": 0.15}, G.mjGEOM_CYLINDER, (0.0, 1.0, 0.0)),
            ({"kind": "plane", "point_m": [0.45, -0.1, 0.35], "normal": [0.3, 0.0, 1.0]}, G.mjGEOM_PLANE, tilt)):
        d2 = copy.deepcopy(d)
        d2["surface"] = surf
        ps = make_plant(msgspec.convert(d2, type=config.Scenario))
        gid = mujoco.mj_name2id(ps.model, mujoco.mjtObj.mjOBJ_GEOM, "surface")
        assert ps.model.ngeom == 2 and int(ps.model.geom_type[gid]) == int(want)
        if "radius_m" in surf:
            assert ps.model.geom_size[gid][0] == pytest.approx(surf["radius_m"] - 0.001)   # less the tip
        if zaxis is not None:              # the geom's z axis: the cylinder's axis, the plane's normal
            mujoco.mj_forward(ps.model, ps.data)
            z = ps.data.geom_xmat[gid].reshape(3, 3)[:, 2]
            assert abs(float(z @ np.asarray(zaxis))) == pytest.approx(1.0, abs=1e-12)


# --------------------------------------------------------------------------- n-joint hot path
def _panda():
    return load_urdf_arm(model="panda", tip_frame="panda_hand_tcp",
                         locked=("panda_finger_joint1", "panda_finger_joint2"),
                         friction=(0.5, 0.5, 0.5, 0.5, 0.2, 0.2, 0.2), gravity=G0)


def test_pinocchio_contact_step_equals_the_solve_on_dyn():
    """The plant's Pinocchio path (``contact_terms``: computeAllTerms; ``contact_accel``: the
    KKT solve in C++) gives dyn's x, J and Jdot qd and the qdd, lambda of the constrained
    dynamics H qdd + N = tau + J_phi^T lambda, J_phi qdd = -drift solved on dyn's H and N,
    to 1e-12 at random states."""
    arm = _panda()
    rng = np.random.default_rng(17)
    for _ in range(10):
        q, qd = rng.uniform(-2.0, 2.0, 7), rng.uniform(-2.0, 2.0, 7)
        tau, drift = rng.uniform(-20.0, 20.0, 7), float(rng.uniform(-1.0, 1.0))
        g = rng.normal(size=3)
        g /= np.linalg.norm(g)
        x, J, jdq = (v.copy() for v in arm.contact_terms(q, qd))
        H, N, x0, J0, jdq0 = arm.dyn(q, qd)
        np.testing.assert_array_equal(x, x0)
        np.testing.assert_array_equal(J, J0)
        np.testing.assert_array_equal(jdq, jdq0)
        jphi = g @ J
        arm.contact_terms(q, qd)
        a, lam = arm.contact_accel(qd, tau, jphi, drift)
        kkt = np.block([[H, -jphi[:, None]], [jphi[None], np.zeros((1, 1))]])
        want = np.linalg.solve(kkt, np.concatenate((tau - N, [-drift])))
        scale = max(1.0, float(np.abs(want).max()))
        np.testing.assert_allclose(a, want[:7], rtol=0, atol=1e-12 * scale)
        assert abs(lam - want[7]) <= 1e-12 * scale


def test_master_closed_form_step_equals_the_n_by_n_solve():
    """``tangent_normal_velocity`` solves (Q K_vh + P) u = Q r + Jhat_v^+ v_n as
    numpy.linalg.solve does, to 1e-12."""
    from master_proc.master import tangent_normal_velocity
    rng = np.random.default_rng(5)
    for n in (3, 7):
        for _ in range(10):
            jv, r = rng.normal(size=n), rng.normal(size=n)
            Kv, v_n = rng.uniform(0.5, 5.0, n), float(rng.normal())
            jj = float(jv @ jv)
            P = np.outer(jv, jv) / jj
            Q = np.eye(n) - P
            want = np.linalg.solve(Q * Kv + P, Q @ r + jv * (v_n / jj))
            got = tangent_normal_velocity(jv, jj, Kv, r, v_n)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()))


def test_ik_seeded_with_its_last_solution_reuses_its_kinematics_exactly():
    """RedundantIK keeps x(q) and J(q) of its last solution for the next call seeded with it
    (the slave's and the human's IK every tick): the same solutions as without that cache."""
    from common.ik import RedundantIK
    rest = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785)
    warm, cold = RedundantIK(_panda(), rest), RedundantIK(_panda(), rest)
    x0 = np.array(warm.arm.fk(rest))
    qw = qc = np.array(rest)
    for k in range(30):
        x = x0 + 1e-3 * np.array([math.sin(0.1 * k), k * 0.01, math.cos(0.2 * k) - 1.0])
        qw = warm.solve(x, qw)
        cold._key = None                       # no cache: every call evaluates its seed
        qc = cold.solve(x, qc.copy())
        np.testing.assert_array_equal(qw, qc)
        np.testing.assert_array_equal(warm.last_J, cold.last_J)


def test_tip_without_offset_takes_the_general_formula_s_numbers_bit_for_bit():
    """``fkj``, ``dyn`` and ``contact_terms`` of a tip without offset read the frame's
    terms directly; the general offset formula (``_tip``, the Jdot qd cross terms) with a
    zero offset gives the same numbers bit for bit, at random states."""
    fast, general = _panda(), _panda()
    general._has_offset = True               # the offset path, with offset (0, 0, 0)
    rng = np.random.default_rng(23)
    for _ in range(20):
        q, qd = rng.uniform(-2.0, 2.0, 7), rng.uniform(-2.0, 2.0, 7)
        for a, b in zip(fast.fkj(q), general.fkj(q)):
            np.testing.assert_array_equal(a, b)
        for a, b in zip(fast.dyn(q, qd), general.dyn(q, qd)):
            np.testing.assert_array_equal(a, b)
        for a, b in zip(fast.contact_terms(q, qd), general.contact_terms(q, qd)):
            np.testing.assert_array_equal(a, b)


def test_ik_pseudo_inverse_is_the_spd_solve_s_bit_for_bit_and_refuses_a_non_spd_system():
    """``RedundantIK._pinv_times`` (ndarray.dot, LAPACK dposv called directly) equals
    J^T spd_solve(J J^T + mu^2 I, v) written with ``@`` bit for bit; a system that is not
    positive definite raises ZeroDivisionError as ``spd_solve`` does."""
    from common.ik import RedundantIK
    from common.linalg import spd_solve
    ik = RedundantIK(_panda(), (0.0,) * 7)
    rng = np.random.default_rng(29)
    for _ in range(200):
        J, v = rng.normal(size=(3, 7)), rng.normal(size=3)
        want = J.T @ spd_solve(J @ J.T + ik.mu2 * np.eye(3), v)
        np.testing.assert_array_equal(ik._pinv_times(J, v), want)
    ik._mu2I = -np.eye(3)
    with pytest.raises(ZeroDivisionError, match="not positive definite"):
        ik._pinv_times(np.zeros((3, 7)), np.ones(3))


def test_panda_cores_stay_deep_copyable_after_ticks():
    """The runtime's warm-up deep-copies its node (``common.runtime``): the Panda's cores
    hold nothing that cannot be copied (no LAPACK routine kept on the IK) after running,
    and a copy's next tick equals the original's bit for bit."""
    from harness.system import build
    s = build(config.load(SCENARIOS / "panda_plane.toml"))
    ps, ss, ms = s.initial_states()

    def tick(cores, k, ps, ss, ms):
        plant, slave, master = cores
        mc = master.output(ms, k)
        ss, tau, fb, _ = slave.step(ss, plant.measure(ps), mc)
        ps, truth = plant.step(ps, tau)
        ms, diag = master.step(ms, fb, k)
        return ps, ss, ms, tau + truth + diag

    cores = (s.plant, s.slave, s.master)
    for k in range(5):
        ps, ss, ms, _ = tick(cores, k, ps, ss, ms)
    twin = copy.deepcopy(cores)
    assert tick(twin, 5, ps, ss, ms)[3] == tick(cores, 5, ps, ss, ms)[3]


# --------------------------------------------------------------------------- planar float path
ARM3 = PlanarArm((0.3, 0.25, 0.2), (3.0, 1.5, 1.0), (0.4, 0.5, 0.6), (0.02, 0.01, 0.004),
                 (1.2, 0.7, 0.3), G0)


def test_three_link_kernels_written_out_equal_their_loops_bit_for_bit():
    """The planar float path's n = 3 forms (``PlanarArm._dyn3``, ``_kin3``, the 3 x 3
    ``linalg.cho_factor``/``cho_solve``, ``ContactPlantF._accel3``) do the operations of
    the general loops in the same order; both equal the numpy model to rounding."""
    from common import linalg
    from plant_proc.plant import ContactPlantF
    rng = np.random.default_rng(11)
    plants = [ContactPlantF(ARM3, make_surface(k, **p), 1e-3, 1, alpha=3.0, beta=5.0)
              for k, p in (("circle", dict(center_m=(0.4, 0.0), radius_m=0.1)),
                           ("plane", dict(point_m=(0.3, 0.0), normal=(-1.0, 0.2))))]
    for _ in range(300):
        q, v, tau = (tuple(rng.uniform(-3.0, 3.0, 3).tolist()) for _ in range(3))
        for jdq in (True, False):
            assert ARM3._dyn3(q, v, jdq) == ARM3._dynn(q, v, jdq)
        assert ARM3._kin3(q) == ARM3._kinn(q)
        H, N, x, y, jx, jy, ax, ay = ARM3.dynf(q, v)
        L = linalg.cho_factor(H)
        assert L == linalg._cho_factor_n(H)
        assert linalg.cho_solve(L, tau) == linalg._cho_solve_n(L, tau)
        for p in plants:
            for contact in (True, False):
                assert p._accel3(q, v, tau, contact) == p._accel_f(q, v, tau, contact)
        Hn, Nn, xn, Jn, jdn = ARM3.dyn(q, v)
        np.testing.assert_allclose(H, Hn, rtol=0, atol=1e-14)
        np.testing.assert_allclose(N, Nn, rtol=0, atol=1e-12)
        np.testing.assert_allclose((x, y, ax, ay), np.concatenate((xn, jdn)), rtol=0, atol=1e-13)
        assert (jx, jy) == tuple(map(list, ARM3.jacobian(q)))
        np.testing.assert_allclose(linalg.cho_solve(L, tau), np.linalg.solve(Hn, tau), rtol=1e-12)


def test_planar_float_cores_equal_the_numpy_cores_to_rounding():
    """planar3 for 300 ticks through the float cores (what ``make_plant``,
    ``make_slave_controller`` and ``make_master`` give a planar arm) and through the numpy
    n-joint cores: the same closed loop, different only by rounding (numpy's dot products
    are fused multiply-adds)."""
    from common.trajectory import DesiredForce, make_path
    from harness.system import build
    from master_proc.master import IdealMasterF, IdealMasterN
    from plant_proc.plant import ContactPlantF
    from slave_proc.controller import SlaveControllerF
    sc = config.load(SCENARIOS / "planar3.toml")
    fl = build(sc)
    assert (type(fl.plant), type(fl.slave), type(fl.master)) == (ContactPlantF, SlaveControllerF, IdealMasterF)
    h, m = sc.human, sc.master
    cores = (ContactPlantN.from_scenario(sc), SlaveControllerN.from_scenario(sc),
             IdealMasterN(sc.arm.build(), h.K_ph, h.K_vh, h.K_ih, h.k_Fh, h.k_Fih, m.k_Fv, m.k_Fiv,
                          m.eta_per_s, make_path(h.path), DesiredForce(h.force), sc.run.period_s,
                          sc.arm.rest(), h.null_space_gain))
    jhat0 = tuple(sc.slave.estimator.initial_gradient)
    states = [list(fl.initial_states()),
              [cores[0].initial(fl.q0), cores[1].initial(fl.q0, jhat0), cores[2].initial(fl.q0, fl.x0)]]
    worst = 0.0
    for k in range(300):
        rows = []
        for (p, sl, ma), st in (((fl.plant, fl.slave, fl.master), states[0]), (cores, states[1])):
            mc = ma.output(st[2], k)
            st[1], tau, fb, sdiag = sl.step(st[1], p.measure(st[0]), mc)
            st[0], truth = p.step(st[0], tau)
            st[2], mdiag = ma.step(st[2], fb, k)
            rows.append(np.array(truth + tuple(tau) + tuple(sdiag) + tuple(mdiag), dtype=float))
        worst = max(worst, float(np.abs(rows[1] - rows[0]).max()))
    assert worst < 1e-9, worst          # seen: 6e-11


def test_planar_float_plant_leaves_and_retouches_the_surface_as_the_numpy_plant():
    """ContactPlantF's release (lambda would pull) and re-contact (the inelastic impact's
    projection) on planar3: the same mode changes and truth rows as ContactPlantN."""
    from common.initial import initial_conditions
    from plant_proc.plant import ContactPlantF
    sc = config.load(SCENARIOS / "planar3.toml")
    pf, pn = ContactPlantF.from_scenario(sc), ContactPlantN.from_scenario(sc)
    q0 = initial_conditions(sc).q0
    sf, sn = pf.initial(q0), pn.initial(q0)
    arm, modes = pf.arm, []
    for k in range(300):        # pull the tip off along the normal for 0.1 s, then push it back
        n, J = pf.surf.grad(arm.fk(sf.q)), arm.jacobian(sf.q)
        f = 15.0 if 50 <= k < 150 else -15.0
        tau = tuple(f * (n[0] * J[0][j] + n[1] * J[1][j]) - 2.0 * sf.qd[j] for j in range(3))
        sf, tf = pf.step(sf, tau)
        sn, tn = pn.step(sn, tau)
        assert sf.contact == sn.contact, k
        np.testing.assert_allclose(tf, tn, rtol=0, atol=1e-12, err_msg=f"tick {k}")
        modes.append(sf.contact)
    assert modes[49] and not modes[100] and modes[-1]        # left the surface and came back
