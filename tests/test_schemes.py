"""The non-paper bilateral schemes (docs/schemes.md): configuration errors, the per-tick
channel laws against hand-computed values, passivity of the wave and TDPA channels over
closed-loop runs with delay, jitter and loss (and the direct channel's lack of it), direct
force reflection's steady state against the hand-derived one, and the study's rows."""
from __future__ import annotations

import math
import random
import warnings

import msgspec
import numpy as np
import pytest

from conftest import PAPER
from common import config
from common import schemes as ch
from harness import sim, study
from harness.report import load_run

BASE = config.load(PAPER)


def _scenario(ticks, delay=0, channel=None, human=None, **scheme):
    links = msgspec.structs.replace(BASE.links, master_to_slave=delay, slave_to_master=delay)
    kw = dict(scheme=config.Scheme(**scheme), links=links)
    if channel is not None:
        kw["channel"] = channel
    if human is not None:
        kw["human"] = human
    return config.with_ticks(config.replace(BASE, **kw), ticks)


def _run(sc, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sim.run_reference(sc, tmp_path, progress=False)
    return load_run(tmp_path)[0]


# ------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("text, key", [
    ('[scheme]\nkind = "bogus"', "scheme.kind"),
    ('[scheme]\nkind = "wave"\nwave_impedance_ns_m = -1.0', "scheme.wave_impedance_ns_m"),
    ('[scheme]\nkind = "direct"\nforce = "sensor"', "scheme.force"),
    ('[scheme]\nkp_n_m = 5.0', "kp_n_m"),                       # not used by the paper's scheme
    ('[scheme]\nkind = "tdpa"\nwave_impedance_ns_m = 5.0', "wave_impedance_ns_m"),
    ('[scheme]\nkind = "direct"\nstiffness = 1.0', "stiffness"),
])
def test_config_errors_name_the_key(text, key):
    with pytest.raises(config.ScenarioError, match=key.replace(".", r"\.")):
        config.loads(PAPER.read_text() + "\n" + text)


def test_config_default_is_the_paper_scheme():
    assert BASE.scheme.kind == "paper"
    sc = config.loads(PAPER.read_text() + '\n[scheme]\nkind = "wave"\nwave_impedance_ns_m = 50.0')
    assert sc.scheme.kind == "wave" and sc.scheme.wave_impedance_ns_m == 50.0


# ------------------------------------------------------------------ per-tick channel laws
def test_wave_transforms_conserve_power_per_tick():
    rng = random.Random(3)
    for _ in range(200):
        b = rng.uniform(1.0, 300.0)
        xd = (rng.uniform(-1, 1), rng.uniform(-1, 1))
        v = (rng.uniform(-5, 5), rng.uniform(-5, 5))
        F, u = ch.wave_master(xd, v, b)
        assert ch.dot(F, xd) == pytest.approx(0.5 * (ch.dot(u, u) - ch.dot(v, v)), abs=1e-12)
        Fe = (rng.uniform(-50, 50), rng.uniform(-50, 50))
        xs = (rng.uniform(-1, 1), rng.uniform(-1, 1))
        xsd, vs, Fs = ch.wave_slave(u, Fe, b, xs)
        assert ch.dot(Fs, xsd) == pytest.approx(0.5 * (ch.dot(u, u) - ch.dot(vs, vs)), abs=1e-12)
        # F_s = -F_env + b (xd_sd - xd_s), and xd_sd = (sqrt(2b) u - F_s) / b
        assert Fs[0] == pytest.approx(-Fe[0] + b * (xsd[0] - xs[0]))
        assert xsd[1] == pytest.approx((math.sqrt(2 * b) * u[1] - Fs[1]) / b)


def test_wave_static_force_is_transmitted():
    """At rest the wave channel hands the environment force over unchanged (hand-derived:
    u = -v = -F_env / sqrt(2b))."""
    b, Fe = 20.0, (3.0, -4.0)
    r = math.sqrt(2 * b)
    u = (-Fe[0] / r, -Fe[1] / r)
    xsd, vs, Fs = ch.wave_slave(u, Fe, b, (0.0, 0.0))
    assert xsd == pytest.approx((0.0, 0.0), abs=1e-12)          # the slave stays
    assert Fs == pytest.approx((-Fe[0], -Fe[1])) and vs == pytest.approx((Fe[0] / r, Fe[1] / r))
    F, u2 = ch.wave_master((0.0, 0.0), vs, b)
    assert F == pytest.approx((-Fe[0], -Fe[1]))          # rendered on the hand: -F_m = F_env
    assert u2 == pytest.approx((-Fe[0] / r, -Fe[1] / r))


def test_tdpa_controllers_spend_exactly_the_energy_available():
    dt = 1e-3
    # master port: output energy -F.xd dt = 2e-3 J, only 5e-4 J available
    F, xd = (-2.0, 0.0), (1.0, 0.0)
    F2, alpha = ch.tdpa_force(F, xd, e_in_remote=1.5e-3, e_out=1.0e-3, dt=dt)
    assert alpha == pytest.approx(1.5)
    assert -ch.dot(F2, xd) * dt == pytest.approx(5e-4)
    assert ch.tdpa_force(F, xd, 1.0, 0.0, dt) == (F, 0.0)          # enough energy: untouched
    # slave port: output F.xd dt = 3e-3 J, 1e-3 J available
    xd2, beta = ch.tdpa_velocity((0.0, 1.0), (0.0, 3.0), e_in_remote=2e-3, e_out=1e-3, dt=dt)
    assert ch.dot((0.0, 3.0), xd2) * dt == pytest.approx(1e-3)
    assert beta == pytest.approx(2e-3 / (9.0 * dt))
    assert ch.split_energy(1.0, 2.0, 3.0, dt) == (1.0 + 3e-3, 2.0)
    assert ch.split_energy(1.0, 2.0, -3.0, dt) == (1.0, 2.0 + 3e-3)


# --------------------------------------------------------------- closed-loop passivity
def _lossy_channel():
    lossy = config.Channel(seed=7, jitter=config.Jitter(kind="exponential", mean_s=0.002),
                           loss=config.Loss(kind="bernoulli", p=0.1))
    return msgspec.structs.replace(BASE.channel, master_to_slave=lossy,
                                   slave_to_master=msgspec.structs.replace(lossy, seed=8))


@pytest.mark.parametrize("kind, force, delay", [("wave", "measured", 5), ("wave", "estimated", 20),
                                               ("tdpa", "estimated", 20), ("tdpa", "measured", 5)])
def test_channel_is_passive_under_delay_jitter_and_loss(kind, force, delay, tmp_path):
    """Over a run with a delay each way, exponential jitter and 10 % loss on both master
    links, the energy the channel has absorbed never goes below rounding, whatever the
    loop does (it may well diverge, docs/schemes.md).  Each case fails on a wrong channel:
    reusing held waves (wave, measured, 5) or no passivity controller (tdpa, estimated, 20)
    drive it below zero."""
    a = _run(_scenario(1500, delay=delay, channel=_lossy_channel(), kind=kind, force=force), tmp_path)
    E = ch.channel_energy(a, BASE.run.period_s)
    pm = np.abs(a["p_chan_m_w"]).sum() * BASE.run.period_s
    assert pm > 1e-3                      # energy did flow through the master port
    assert E.min() >= -1e-9, E.min()


def test_direct_channel_generates_energy_under_delay(tmp_path):
    """The same observer on direct force reflection at 20 ticks each way (measured force)
    sees the channel give out energy it never received: the classical active delay line."""
    a = _run(_scenario(1500, delay=20, kind="direct", force="measured"), tmp_path)
    assert ch.channel_energy(a, BASE.run.period_s).min() < -1e-2


# ----------------------------------------------------------- direct: the steady state
def test_direct_reflection_steady_state(tmp_path):
    """Zero delay, measured force, task PD kp, a still operator pushing lambda_sd = 10 N.
    Hand-derived equilibrium: the operator's force integral settles where the felt force
    equals lambda_sd; the felt force is the slave's contact force (one tick later); the
    slave at rest on the surface carries it with its PD spring only, lambda_s = kp d with
    d the depth of x_sd = x_m under the slave tip along the normal; the master tip, held at
    x_d tangentially, is pushed in by d = lambda_sd / kp = 5 mm."""
    kp, lam = 2000.0, 10.0
    h = msgspec.structs.replace(BASE.human, force=config.Force(kind="constant", base_n=lam),
                                path=msgspec.structs.replace(BASE.human.path, end_m=BASE.human.path.start_m))
    a = _run(_scenario(2500, human=h, kind="direct", force="measured", slave_pd="task", kp_n_m=kp,
                       kd_ns_m=20.0), tmp_path)
    k = -1
    n = np.array([a["n_true_0"][k], a["n_true_1"][k]])
    xs = np.array([a["x_s_m_0"][k], a["x_s_m_1"][k]])
    xm = np.array([a["x_m_m_0"][k], a["x_m_m_1"][k]])
    xd = np.array([a["x_d_m_0"][k], a["x_d_m_1"][k]])
    assert a["contact"][-500:].min() == 1.0
    assert a["lambda_s_n"][k] == pytest.approx(lam, rel=2e-3)
    assert a["lambda_v_n"][k] == pytest.approx(lam, rel=2e-3)
    assert kp * float(n @ (xs - xm)) == pytest.approx(a["lambda_s_n"][k], rel=2e-3)
    assert float(np.linalg.norm(xm - xd)) == pytest.approx(lam / kp, rel=5e-3)
    assert float(np.linalg.norm(xs - xd)) < 1e-5          # the slave tip stays at x_d


# ------------------------------------------------------------------------------ study
def test_study_rows_and_the_paper_rows_unchanged(tmp_path):
    a = study.study_delay(BASE, [0], ["ideal"], tmp_path / "a", ticks=1100, progress=False)
    b = study.study_delay(BASE, [0], ["ideal"], tmp_path / "b", ticks=1100, progress=False,
                          schemes=["paper", "tdpa"])
    assert [r["scheme"] for r in b["rows"]] == ["paper", "tdpa"]
    for r in b["rows"]:
        assert set(r) >= {"scheme", "delay_ticks", "stable", "force_err_rms_n",
                          "transparency_err_rms_n", "channel_energy_min_j"}
        assert isinstance(r["stable"], bool)
    pa, pb = a["runs"][0], b["runs"][0]
    assert pa["metrics"] == pb["metrics"] and pa["status"] == pb["status"]
    assert pb["master"] == "ideal" and pb["run_dir"] == pa["run_dir"].replace("a/", "b/", 0)
    assert b["runs"][1]["master"] is None and b["runs"][1]["label"] == "tdpa"
    assert study.parse_schemes("all") == list(study.SCHEMES)
    with pytest.raises(ValueError, match="--schemes"):
        study.parse_schemes("paper,bilateral")


def test_a_non_paper_scheme_on_another_arm_is_refused_naming_the_key():
    """The scheme laws are written for the 2-link planar arm; a URDF arm with them is a
    clear error at load time, not a crash in the first tick."""
    from conftest import SCENARIOS
    text = (SCENARIOS / "panda_plane.toml").read_text() + '\n[scheme]\nkind = "wave"\n'
    with pytest.raises(config.ScenarioError, match=r"scheme\.kind"):
        config.loads(text)


# ------------------------------------------------------- the operator at a singularity
def test_dls_inverse_is_the_inverse_when_undamped_and_finite_at_a_singularity():
    from master_proc.schemes import dls_inverse
    J = np.array([[0.3, -0.2], [0.5, 0.7]])
    assert np.allclose(np.array(dls_inverse(*J.ravel(), 0.0)).reshape(2, 2), np.linalg.inv(J),
                       rtol=1e-13, atol=1e-13)
    S = np.array([[0.0, 0.0], [0.76, 0.38]])                 # the stretched arm: rank 1
    mu2 = 0.04 ** 2
    P = np.array(dls_inverse(*S.ravel(), mu2)).reshape(2, 2)
    assert np.allclose(P, np.linalg.solve(S.T @ S + mu2 * np.eye(2), S.T), rtol=1e-12, atol=1e-12)
    # along the reachable direction it still inverts: S P y ~ y for y = (0, 1) up to mu
    y = np.array([0.0, 1.0])
    assert abs(float((S @ P @ y)[1]) - 1.0) < 1e-2


def test_scheme_master_stays_finite_with_the_device_stretched(sc=BASE):
    """A device at its workspace boundary (q_1 = 0: det J_m = 0) with the operator pushing: the
    operator's task law divided by det J_m (a ZeroDivisionError, or inf); with the damped
    inverse one tick stays finite and the device's speed bounded."""
    from common.schema import SchemeFeedback
    from master_proc.schemes import SchemeMaster
    m = SchemeMaster.from_scenario(config.replace(BASE, scheme=config.Scheme(kind="direct")))
    st = m.initial((0.0, 0.0), (0.5, 0.3))._replace(q=(0.2, 0.0), qd=(0.0, 0.0))
    fb = SchemeFeedback(12.0, (5.0, 3.0), (0.8, 0.6), (0.7, 0.2), (0.0, 0.0))
    for k in range(1, 50):
        st, diag = m.step(st, fb, k)
    assert all(math.isfinite(v) for v in diag)
    assert max(abs(v) for v in st.qd) < 50.0, st.qd


def test_direct_reflection_with_half_a_second_of_delay_ends_in_a_clean_safety_stop(tmp_path):
    """500 ticks each way, the observer's force: the slave's protective stop (its estimate
    diverges) reaches the master half a second later, while the operator, feeling nothing,
    has pushed the device to its workspace boundary. Before the damped inverse the master's
    state went non-finite at tick 1025 (a `fault`); now every recorded value is finite."""
    sc = _scenario(1300, delay=500, kind="direct")
    a = _run(sc, tmp_path)
    from harness.report import report
    m = report(tmp_path, figs=False)
    assert m["verdict"] == "safety_stop", m.get("reasons")
    for c in ("q_m_rad_0", "q_m_rad_1", "qd_m_rad_s_0", "qd_m_rad_s_1", "tau_h_nm_0", "tau_h_nm_1"):
        assert np.isfinite(a[c]).all(), c
    causes = {e["kind"]: e["cause"] for e in m["events"] if e["process"] == "master"}
    assert causes.get("feedback_lost", "").startswith("the slave reports its safe state"), causes
