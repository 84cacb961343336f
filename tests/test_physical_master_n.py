"""The realisable master for n-joint arms (``master_proc.physical_n.PhysicalMasterN``):
on the 2-link device it computes what the hand-written ``PhysicalMaster`` computes, tick by
tick, for every update of (30); on the 3-link arm and the Panda it closes the loop."""
from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from common import config
from common.schema import SlaveFeedback
from harness import report, sim
from master_proc.master import human_intent
from master_proc.physical import PhysicalMaster
from master_proc.physical_n import PhysicalMasterN
from conftest import PAPER, ROOT


def _pair(update, **kw):
    sc = config.load(PAPER)
    if update != "implicit":
        kw = dict(kw, iterations=3)
    sc = config.replace(sc, master=msgspec.structs.replace(sc.master, kind="physical", update=update, **kw))
    m2 = PhysicalMaster.from_scenario(sc)
    h, m = sc.human, sc.master
    mn = PhysicalMasterN(m2.arm, h.K_ph, h.K_vh, h.K_ih, h.k_Fh, h.k_Fih, m.k_Fv, m.k_Fiv, m.eta_per_s,
                         m.alpha_v, m.xi, m.omega_n_rad_s, m2.path, m2.force, sc.run.period_s,
                         q_rest=(0.0, 0.0), update=m2.update, iterations=m2.iterations,
                         inertia_compensation=m2.cH, human_normal_damping=m2.bh,
                         accel_filter_hz=m.accel_filter_hz, substeps=m2.substeps)
    # the same human on both: the 2-link's closed-form IK (the n-joint one is Newton's)
    elbow = m2.elbow

    def intent(st, k):
        x_d, q_d, v0, v1, lam = human_intent(m2.arm, m2.path, m2.force, elbow, k * mn.dt)
        return tuple(x_d), np.array(q_d), np.array([v0, v1]), lam
    mn._intent = intent
    return sc, m2, mn


@pytest.mark.parametrize("update,kw", [
    ("implicit", {}),
    ("iterated", {}),
    ("explicit", {}),
    ("implicit", dict(inertia_compensation=1.0, human_normal_damping_ns_m=5.0, accel_filter_hz=80.0,
                      device_substeps=3)),
])
def test_on_the_2_link_device_it_equals_the_hand_written_master_tick_by_tick(update, kw):
    sc, m2, mn = _pair(update, **kw)
    from harness.system import build
    sy = build(sc)
    s2, sn = m2.initial(sy.q0, sy.x0), mn.initial(sy.q0, sy.x0)
    worst = 0.0
    # the explicit update (the literal paper) diverges within ~20 ticks at these gains
    # (docs/master.md): its first ticks are compared, before the values explode
    for k in range(6 if update == "explicit" else 150):
        a = 0.3 + 0.002 * k                                   # a feedback that moves
        fb = SlaveFeedback(20.0 + 5.0 * math.sin(0.05 * k), (-math.cos(a), math.sin(a)),
                           (sy.x0[0] + 1e-4 * k, sy.x0[1] - 5e-5 * k), (0.01, -0.02))
        render = not (60 <= k < 70)                           # the watchdog's state for a while
        s2, d2 = m2.step(s2, fb, k, render=render)
        sn, dn = mn.step(sn, fb, k, render=render)
        assert len(d2) == len(dn) == len(mn.diag_columns())
        d2, dn = np.array(d2, dtype=float), np.array(dn, dtype=float)
        worst = max(worst, float(np.max(np.abs(d2 - dn) / (1.0 + np.abs(d2)))))
        for f in ("q", "qd", "int_e", "x_sa", "acc_f", "acc_model"):
            np.testing.assert_allclose(getattr(sn, f), getattr(s2, f), rtol=1e-9, atol=1e-12, err_msg=f"{f} at {k}")
        assert sn.lam_v == pytest.approx(s2.lam_v, rel=1e-9, abs=1e-9)
        o2, on = m2.output(s2, k + 1), mn.output(sn, k + 1)
        np.testing.assert_allclose(on.values(), o2.values(), rtol=1e-10, atol=1e-13)
    assert worst < 1e-9, worst
    assert mn.diag_columns() == m2.diag_columns()


def _n_joint(name, ticks, tmp_path, **master):
    sc = config.load(ROOT / "scenarios" / name)
    sc = config.replace(sc, master=msgspec.structs.replace(sc.master, kind="physical", **master))
    sim.run_reference(sc, tmp_path, progress=False, ticks=ticks)
    return report.report(tmp_path, figs=False)


def test_planar3_closes_the_loop_with_a_physical_master(tmp_path):
    """3 s of the 3-link arm with the device (the arm's own model) as the master: in contact
    throughout, the force tracked, the operator's rendered force close to the remote one."""
    m = _n_joint("planar3.toml", 3000, tmp_path)
    print({k: m[k] for k in ("pos_err_rms_mm", "force_err_rms_n", "transparency_err_rms_n")})
    assert m["contact_lost_ticks"] == 0
    assert m["force_err_rms_n"] < 1.0 and m["pos_err_rms_mm"] < 1.0
    assert m["transparency_err_rms_n"] < 2.0


def test_the_n_joint_master_refuses_a_device_of_its_own():
    sc = config.load(ROOT / "scenarios" / "planar3.toml")
    with pytest.raises(ValueError, match="master.arm: the n-joint master is the slave arm"):
        config.replace(sc, master=msgspec.structs.replace(sc.master, kind="physical",
                                                          arm=config.Arm(lengths_m=[0.4, 0.4], masses_kg=[1.0, 1.0])))
