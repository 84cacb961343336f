"""The MuJoCo plant's faceted surfaces (``plant_proc.mujoco_plant``, docs/plants.md "Curves
from facets"): the ellipse with the tip outside (a convex polygonal double pyramid) and the
circle and the ellipse with the tip inside (a wall of boxes), against the built-in rigid plant
and the exact curves; and the sphere with the tip inside (a tangent plane on a mocap body,
docs/plants.md "The sphere with the tip inside")."""
from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from common import config
from conftest import SCENARIOS
from plant_proc.mujoco_plant import FACET_ERROR_M, MujocoPlant, offset_facets
from plant_proc.plant import ContactPlant

TIP_R = 0.001


def scenario(name: str, **surface) -> config.Scenario:
    """A shipped scenario, its surface table updated with ``surface``."""
    d = config.to_dict(config.load(SCENARIOS / f"{name}.toml"))
    d["surface"].update(surface)
    return msgspec.convert(d, type=config.Scenario)


#: the three faceted cases, each a MuJoCo scenario of the paper arm on its surface
CASES = {
    "ellipse": lambda: scenario("ellipse_mujoco"),
    "circle_inside": lambda: scenario("circle_inside_mujoco"),
    "ellipse_inside": lambda: scenario("ellipse_mujoco", side="inside"),
}


def angle(u, v) -> float:
    """The angle [rad] between two plane vectors (neither needs unit length)."""
    return abs(math.atan2(u[0] * v[1] - u[1] * v[0], u[0] * v[0] + u[1] * v[1]))


def facet_step(surf) -> float:
    """dpsi: the angle between neighbouring facets' normals of the MuJoCo surface."""
    return 2.0 * math.pi / len(offset_facets(surf, (-1.0 if surf.s > 0 else 1.0) * TIP_R)[0])


def contact_at(p, q):
    """(resultant normal, deepest penetration) of the tip's contacts with the arm at rest at q
    under no torque and no gravity, so that the soft contacts' forces come from their
    penetrations only (the wall's push at rest)."""
    p.model.opt.gravity[:] = 0.0
    p.data.qpos[:] = q
    p.data.qvel[:] = 0.0
    p._mj.mj_forward(p.model, p.data)
    f, nrm = p._tip_contact()
    assert f > 0.0
    return nrm, max(-p.data.contact[i].dist for i in range(p.data.ncon))


@pytest.mark.parametrize("case", sorted(CASES))
def test_contact_normal_and_depth_are_the_curves(case):
    """The tip's centre set at 64 points around the curve, ``delta`` = 5 um past it along the
    true normal: MuJoCo's contact (the resultant of the facets the tip touches) has the
    curve's normal within half the facet step dpsi (the worst a single facet can be off; dpsi
    = 2.1 mrad for this ellipse, 2.8 mrad for the circle) plus 5e-5 rad (the mesh's vertices
    are float32: ~7 nm over facets of ~0.3 mm), and the deepest penetration is delta within
    the facet error (1e-7 m) and the float32 rounding (1e-8 m)."""
    sc = CASES[case]()
    p = MujocoPlant.from_scenario(sc)
    surf, arm = p.surf, p.arm
    cx, cy = (surf.h, surf.k) if hasattr(surf, "h") else surf.c
    a, b = (surf.r, surf.r) if hasattr(surf, "r") else (surf.a, surf.b)
    delta = 5e-6
    worst_n, worst_d = 0.0, 0.0
    for t in np.arange(64) * (2.0 * math.pi / 64) + 0.01:
        on = np.array((cx + a * math.cos(t), cy + b * math.sin(t)))
        g = np.array(surf.grad(on))
        nrm, depth = contact_at(p, arm.ik(tuple(on - delta * g), -1))
        worst_n = max(worst_n, angle(nrm, g))
        worst_d = max(worst_d, abs(depth - delta))
    dpsi = facet_step(surf)
    assert worst_n <= 0.5 * dpsi + 5e-5, (worst_n, dpsi)
    assert worst_d <= FACET_ERROR_M + 1e-8, worst_d


def test_cylinder_inside_contact_normal_and_depth():
    """The Panda at its rest pose inside a cylinder (radius 0.15 m, axis (1, 2, 0)) placed at
    8 angles around the tip so that the tip's centre is 5 um beyond the wall: the ring of
    boxes in the cylinder's frame pushes along the true normal (towards the axis) within
    dpsi/2 (1.15 mrad; seen 0.43) and the deepest penetration is 5 um within the facet error."""
    from common.surface import make_surface
    from plant_proc.mujoco_plant import urdf_model
    sc = config.load(SCENARIOS / "panda_mujoco.toml")
    arm, q = sc.arm.build(), np.array(sc.arm.rest())
    x = np.array(arm.dyn(q, np.zeros(len(q)))[2])
    a = np.array((1.0, 2.0, 0.0)) / math.sqrt(5.0)
    e1, e2 = np.array((0.0, 0.0, 1.0)), np.cross(a, (0.0, 0.0, 1.0))
    R, delta, args = 0.15, 5e-6, (sc.run.period_s, 0.002, 1.0, TIP_R)
    dpsi = facet_step(make_surface("circle", center_m=(0.0, 0.0), radius_m=R, side="inside"))
    for th in np.arange(8) * (2.0 * math.pi / 8) + 0.01:
        out = math.cos(th) * e1 + math.sin(th) * e2            # from the axis to the tip
        surf = make_surface("cylinder", center_m=tuple(x - (R + delta) * out), axis=tuple(a),
                            radius_m=R, side="inside")
        p = MujocoPlant(arm, surf, *args, 0, urdf_model(sc.arm, surf, *args))
        nrm, depth = contact_at(p, q)
        np.testing.assert_allclose(p.data.site_xpos[p._site], x, atol=1e-12)
        cos = float(nrm @ -out) / float(np.linalg.norm(nrm))
        assert math.acos(min(1.0, cos)) <= 0.5 * dpsi + 5e-5
        assert abs(depth - delta) <= FACET_ERROR_M + 1e-8


def push_torque(arm, x0, n0, f=20.0, k_t=2000.0, d_t=60.0):
    """The joint torque J(q)^T (-f n0 - (k_t s + d_t s') t0), s = (x - x0).t0: a push of f
    newtons against the surface normal n0 at x0 and a damped spring along the tangent t0
    that holds the tip near where it started (a frictionless push on a convex surface from
    outside is an unstable rest; on the MuJoCo surface's facets the tip would slide to where
    a facet's normal is the push's).  The rigid plant stays at x0, where the spring is zero;
    MuJoCo's tip rests within f e / k_t ~ 15 um of x0 (e: its normal's error, below)."""
    t0 = np.array((-n0[1], n0[0]))

    def tau(q, qd):
        J = np.array(arm.jacobian(q))
        s = float(t0 @ (np.array(arm.fk(q)) - x0))
        sd = float(t0 @ (J @ np.asarray(qd)))
        return tuple(J.T @ (-f * n0 - (k_t * s + d_t * sd) * t0))
    return tau


@pytest.mark.parametrize("case", sorted(CASES))
def test_static_contact_force_equals_the_builtin_plants(case):
    """A 20 N push along the true normal at the paper's start point for 0.3 s: the rigid
    plant holds the tip with lambda = 20 N; MuJoCo's contact settles to the same force.  At
    rest the contact's resultant balances the push and the tangential spring, so lambda
    differs from 20 N by f (1 - cos e) + |spring| sin e, e the angle between MuJoCo's normal
    and the true one (<= dpsi/2 ~ 1.4 mrad: 2e-5 N, and the spring's force is f e); the
    tolerance is 1e-3 N, as for the plane in tests/test_arms.py."""
    sc = CASES[case]()
    m = MujocoPlant.from_scenario(sc)
    b = ContactPlant(m.arm, m.surf, sc.run.period_s, 1)
    q0 = m.arm.ik(tuple(sc.human.path.start_m), -1)
    x0 = np.array(m.arm.fk(q0))
    n0 = np.array(m.surf.grad(x0))
    law = push_torque(m.arm, x0, n0)
    sb, sm = b.initial(q0), m.initial(q0)
    assert sb.contact and sm.contact
    for _ in range(300):
        sb, tb = b.step(sb, law(sb.q, sb.qd))
        sm, tm = m.step(sm, law(sm.q, sm.qd))
    assert tb[6] == pytest.approx(20.0, abs=1e-6)
    assert tm[6] == pytest.approx(tb[6], abs=1e-3)
    assert -1e-5 < tm[7] < 0.0                              # penetrates by micrometres
    assert angle(tm[9:11], n0) <= 0.5 * facet_step(m.surf) + 5e-5
    assert tm[8] == 1.0


@pytest.mark.parametrize("name,ticks", [("ellipse_mujoco", 1500), ("circle_inside_mujoco", 1500),
                                        ("panda_trough_mujoco", 1100)])
def test_reference_run_keeps_contact_and_tracks_the_builtin_plant(name, ticks, tmp_path):
    """1500 ticks (the Panda: 1100) of the shipped scenario, in-process, on MuJoCo and (the
    same scenario with the built-in engine) on the rigid plant: the tip stays on the surface from tick 1 (at
    tick 0 it touches the facets, which lie within 0.1 um of the curve, without force) and
    penetrates by micrometres; over t >= 1 s (the metrics' window) the force error
    lambda_s - lambda_sd is the rigid plant's within 0.05 N rms and lambda_s stays within
    0.3 N of the rigid plant's (seen: 0.009 N and 0.13 N for the ellipse, where the tip
    crosses a facet's edge every 0.25 to 0.4 mm; 0.002 N and 0.04 N inside the circle;
    0.0005 N and 0.0006 N in the Panda's trough)."""
    from harness import metrics, sim
    from harness.report import load_run
    sc = config.load(SCENARIOS / f"{name}.toml")
    d = config.to_dict(sc)
    d["plant"] = {"engine": "builtin", "encoder_counts_per_rev": sc.plant.encoder_counts_per_rev}
    runs, mets = {}, {}
    for tag, s in (("mujoco", sc), ("builtin", msgspec.convert(d, type=config.Scenario))):
        sim.run_reference(s, tmp_path / tag, progress=False, ticks=ticks)
        runs[tag] = load_run(tmp_path / tag)[0]
        mets[tag] = metrics.compute(runs[tag], sc.run.period_s)
    a, r = runs["mujoco"], runs["builtin"]
    assert mets["mujoco"]["contact_lost_ticks"] == 0
    assert a["contact"][1:].min() == 1.0     # tick 0: touching the facets, no force yet
    assert np.abs(a["phi_m"]).max() < 5e-5   # seen: 24 um under the start-up's 67 N peak
    assert mets["mujoco"]["force_err_rms_n"] == pytest.approx(mets["builtin"]["force_err_rms_n"], abs=0.05)
    assert np.abs(a["lambda_s_n"] - r["lambda_s_n"])[1000:].max() < 0.3


# --------------------------------------------------------------------- the sphere, tip inside
def test_the_sphere_inside_is_accepted_and_other_invalid_plants_refused():
    """The bowl on MuJoCo is a scenario (its surface a plane on a mocap body, the proxy);
    what the MuJoCo plant cannot take is still refused naming the key."""
    import mujoco
    sc = config.load(SCENARIOS / "panda_bowl_mujoco.toml")
    assert (sc.plant.engine, sc.surface.kind, sc.surface.side) == ("mujoco", "sphere", "inside")
    p = MujocoPlant.from_scenario(sc)
    gid = mujoco.mj_name2id(p.model, mujoco.mjtObj.mjOBJ_GEOM, "surface")
    assert int(p.model.geom_type[gid]) == int(mujoco.mjtGeom.mjGEOM_PLANE)
    assert p.model.body_mocapid[p.model.geom_bodyid[gid]] >= 0 and p.model.ngeom == 2
    d = config.to_dict(sc)
    for key, change in (("plant.contact_timeconst_s", {"contact_timeconst_s": 0.001}),
                        ("substeps", {"substeps": 2}),
                        ("plant.tip_radius_m", {"tip_radius_m": 0.3})):
        d2 = config.to_dict(sc)
        d2["plant"].update(change)
        if key == "plant.tip_radius_m":            # a tip as large as the sphere: outside only
            d2["surface"]["side"] = "outside"
            d2["surface"]["center_m"] = [0.5, 0.0, 0.05]
        with pytest.raises((msgspec.ValidationError, ValueError)) as e:
            msgspec.convert(d2, type=config.Scenario)
        assert key in str(e.value), (key, str(e.value))
    d["plant"]["tip_radius_m"] = 0.3                 # inside, the parallel sphere R + r exists
    msgspec.convert(d, type=config.Scenario)


def bowl_plants():
    """The MuJoCo plant of scenarios/panda_bowl_mujoco.toml and the rigid plant of
    panda_bowl.toml, and the scenario's initial joints (the tip at the bowl's lowest point)."""
    from common.initial import initial_conditions
    from plant_proc.engine import make_plant
    sc = config.load(SCENARIOS / "panda_bowl_mujoco.toml")
    return (MujocoPlant.from_scenario(sc), make_plant(config.load(SCENARIOS / "panda_bowl.toml")),
            np.array(initial_conditions(sc).q0, dtype=float))


def inward(surf, x) -> np.ndarray:
    """The sphere's unit normal at x towards its centre (the free side, tip inside)."""
    u = surf.c - np.asarray(x, dtype=float)
    return u / np.linalg.norm(u)


def test_bowl_contact_normal_and_depth_are_the_spheres():
    """The Panda at its start pose, the bowl's centre moved so that the tip's centre is 5 um
    beyond the sphere in 8 directions: the proxy's contact has the sphere's inward normal
    at the tip to 1e-12 rad and the penetration 5 um to 1e-12 m (seen: 1.3e-15 and 4e-16;
    the proxy's plane is tangent to the parallel sphere at the radial line through the tip,
    MuJoCo's sphere-plane collider is exact in float64)."""
    from common.surface import make_surface
    from plant_proc.mujoco_plant import urdf_model
    m, _, q = bowl_plants()
    sc = config.load(SCENARIOS / "panda_bowl_mujoco.toml")
    x = np.array(m.arm.fk(q))
    R, delta, args = 0.3, 5e-6, (sc.run.period_s, 0.002, 1.0, TIP_R)
    for k in range(8):
        th, el = 2.0 * math.pi * k / 8 + 0.01, -0.3 + 0.15 * k      # around and up the bowl
        out = np.array((math.cos(el) * math.cos(th), math.cos(el) * math.sin(th), math.sin(el)))
        surf = make_surface("sphere", center_m=tuple(x - (R + delta) * out), radius_m=R, side="inside")
        p = MujocoPlant(m.arm, surf, *args, 0, urdf_model(sc.arm, surf, *args))
        p.model.opt.gravity[:] = 0.0
        p.data.qpos[:], p.data.qvel[:] = q, 0.0
        p._place_proxy()
        p._mj.mj_forward(p.model, p.data)
        f, nrm = p._tip_contact()
        assert f > 0.0 and p.data.ncon == 1
        assert float(np.linalg.norm(nrm + out)) < 1e-12, (k, nrm, -out)
        assert abs(-p.data.contact[0].dist - delta) < 1e-12
        assert surf.phi(p.data.site_xpos[p._site]) == pytest.approx(-delta, abs=1e-15)


def test_bowl_static_contact_force_equals_the_builtin_plants():
    """A 20 N push into the bowl's wall at its lowest point for 0.3 s, the Panda's gravity
    compensated, a damped spring holding the tip's tangential motion and a damped spring
    holding the null space: the rigid plant holds the tip with lambda = 20 N.  At rest the
    contact's force balances the push and the spring, J^T (lambda n - f n0 - s) = 0, and on
    the proxy n is the sphere's radial normal at the tip, which is n0 on the line along
    which the tip penetrates: the spring is zero at rest and MuJoCo's lambda is the rigid
    20 N but for the penetration's tilt of the push, O(delta / l) ~ 1e-5 (as for the plane
    in tests/test_arms.py): the tolerance is 1e-3 N.  The reported normal is the sphere's
    inward normal at the tip to 1e-9 (seen: 1e-16), and 0.1 mrad of n0."""
    m, b, q0 = bowl_plants()
    arm = m.arm
    x0 = np.array(arm.fk(q0))
    n0 = inward(m.surf, x0)
    P = np.eye(3) - np.outer(n0, n0)
    f, k_t, d_t, k_n, d_n = 20.0, 2000.0, 60.0, 20.0, 2.0

    def law(q, qd):
        q, qd = np.asarray(q), np.asarray(qd)
        J = np.array(arm.jacobian(q))
        N = np.eye(len(q)) - np.linalg.pinv(J) @ J            # the null space's projector
        push = -f * n0 - P @ (k_t * (np.array(arm.fk(q)) - x0) + d_t * (J @ qd))
        return tuple(J.T @ push + np.asarray(arm.gravity(q)) + N @ (-k_n * (q - q0) - d_n * qd))
    sb, sm = b.initial(q0), m.initial(q0)
    assert sb.contact
    L, X, C, NRM = 17, slice(14, 17), 19, slice(20, 23)      # truth columns of the 7-joint arm
    for k in range(300):
        sb, tb = b.step(sb, law(sb.q, sb.qd))
        sm, tm = m.step(sm, law(sm.q, sm.qd))
        if k > 0:
            assert tm[C] == 1.0
            assert float(np.linalg.norm(np.array(tm[NRM]) - inward(m.surf, tm[X]))) < 1e-9
    assert tb[L] == pytest.approx(20.0, abs=1e-6)
    assert tm[L] == pytest.approx(tb[L], abs=1e-3)
    assert -1e-5 < tm[L + 1] < 0.0                          # penetrates by micrometres
    assert float(np.linalg.norm(np.array(tm[NRM]) - n0)) < 1e-4


def test_bowl_closed_loop_keeps_contact_and_tracks_the_builtin_plant(tmp_path):
    """400 ticks of scenarios/panda_bowl_mujoco.toml and panda_bowl.toml, in-process: the
    MuJoCo tip keeps contact from tick 1 (tick 0: on the surface without force), penetrates
    by micrometres, its normal is the sphere's inward normal at the tip to 1e-9 every tick,
    and its lambda_s stays within 0.3 N of the rigid plant's after the start-up (200 ms)."""
    from harness import sim
    from harness.report import load_run
    runs = {}
    for tag in ("panda_bowl_mujoco", "panda_bowl"):
        sim.run_reference(config.load(SCENARIOS / f"{tag}.toml"), tmp_path / tag, progress=False, ticks=400)
        runs[tag] = load_run(tmp_path / tag)[0]
    a, r = runs["panda_bowl_mujoco"], runs["panda_bowl"]
    assert a["contact"][1:].min() == 1.0
    assert np.abs(a["phi_m"]).max() < 5e-5
    surf = config.load(SCENARIOS / "panda_bowl.toml").surface.build()
    x = np.c_[a["x_s_m_0"], a["x_s_m_1"], a["x_s_m_2"]]             # the true tip
    nrm = np.c_[a["n_true_0"], a["n_true_1"], a["n_true_2"]]
    np.testing.assert_allclose(a["phi_m"], [surf.phi(v) for v in x], rtol=0, atol=1e-15)
    assert np.linalg.norm(nrm - [inward(surf, v) for v in x], axis=1)[1:].max() < 1e-9
    assert np.abs(a["lambda_s_n"] - r["lambda_s_n"])[200:].max() < 0.3


def test_tip_larger_than_the_curvature_is_rejected():
    """The ellipse outside is the inner parallel curve at the tip radius: it exists (and is
    convex) only while the tip radius is below the smallest radius of curvature b^2/a."""
    d = config.to_dict(config.load(SCENARIOS / "ellipse_mujoco.toml"))
    d["plant"]["tip_radius_m"] = 0.06
    with pytest.raises((msgspec.ValidationError, ValueError)) as e:
        msgspec.convert(d, type=config.Scenario)
    assert "tip_radius_m" in str(e.value) and "curvature" in str(e.value)
