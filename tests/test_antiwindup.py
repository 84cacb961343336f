"""Anti-windup: once the plant reports its brake (``plant_safe`` in the joint state), the
slave freezes observer, estimator and integrators instead of integrating against an arm that
no longer obeys it, so a braked run stays finite and ends in a defined state."""

import numpy as np

from common import config
from common.initial import initial_conditions
from common.record import read_table, to_arrays
from harness import faults, sim
from master_proc.node import MasterNode
from slave_proc.node import SlaveNode
from conftest import PAPER


def test_slave_freezes_when_the_plant_brakes_and_stays_finite_for_5_s(tmp_path):
    sc = config.load(PAPER)
    # joint commands lost from tick 1000 for 200 ticks: the plant brakes at row 1019 (tick
    # 1020), latched; its joint state stamped 1020 carries plant_safe = 1
    faults.watchdog_fault(sc, "slave_to_plant", "plant_safe_state", "plant_command_timeout_ticks",
                          tmp_path, start=1000, length=200, ticks=6100)
    a = to_arrays(read_table(tmp_path / "watchdog-slave_to_plant" / "record.arrows")[0])
    frozen = a["slave_frozen"] > 0.5
    first = int(np.argmax(frozen))
    assert first == 1020 and frozen[first:].all() and not frozen[:first].any()
    # held, not integrated: every slave signal keeps its value of the last computed tick
    for c in ("lambda_hat_n", "qhat_rad_0", "q2hat_rad_s_1", "jhat_0", "tau_s_nm_0", "zhat1_0"):
        assert np.all(a[c][first:] == a[c][first - 1]), c
    # more than 5 s braked, every recorded value finite
    assert len(a["tick"]) - first > 5000
    for c, v in a.items():
        assert np.all(np.isfinite(v)), c


def test_single_tick_freeze_on_the_plant_flag_and_resume():
    """One node, hand-driven: a joint state with plant_safe = 1 freezes the next tick (same
    state, same feedback, no joint command); a fresh state with the flag clear resumes."""
    sc = config.load(PAPER)
    n = SlaveNode(sc)
    ic = initial_conditions(sc)
    q0, mc = ic.joint_state, ic.master_command.values()
    ok = {"joint_state": 0, "master_command": 0}
    outs, _ = n.tick(0, {"joint_state": tuple(q0) + (0.0,), "master_command": mc}, ok)
    assert "joint_command" in outs
    st = n.state
    outs1, row1 = n.tick(1, {"joint_state": tuple(q0) + (1.0,), "master_command": mc}, ok)
    assert "joint_command" not in outs1
    # the last feedback repeated, flagged slave_safe (the master stops rendering on it)
    assert outs1["slave_feedback"][:-1] == outs["slave_feedback"][:-1]
    assert outs["slave_feedback"][-1] == 0.0 and outs1["slave_feedback"][-1] == 1.0
    assert n.state is st and row1[-1] == 1.0 and n.frozen_since == 1
    outs2, row2 = n.tick(2, {"joint_state": tuple(q0) + (0.0,), "master_command": mc}, ok)
    assert "joint_command" in outs2 and n.state is not st and row2[-1] == 0.0


def test_diverging_slave_freezes_after_its_protective_stop(tmp_path):
    """Absurd gains: the speed estimate trips the protective stop at tick 1; from tick 2 the
    slave is frozen, so it never computes a non-finite value (before: it went on integrating
    and its feedback turned non-finite, a fault)."""
    text = PAPER.read_text().replace("K_ps = [2000.0, 2000.0]", "K_ps = [2.0e7, 2.0e7]")
    p = tmp_path / "unstable.toml"
    p.write_text(text)
    info = sim.run_reference(config.load(p), tmp_path / "run", progress=False, ticks=3000)
    a = to_arrays(read_table(tmp_path / "run" / "record.arrows")[0])
    assert int(np.argmax(a["slave_frozen"] > 0.5)) == 2 and np.all(a["slave_frozen"][2:] == 1.0)
    assert not info.get("faults")
    for c, v in a.items():
        assert np.all(np.isfinite(v)), c


def test_master_stops_rendering_on_the_slave_safe_flag():
    """One master tick with fresh feedback flagged slave_safe: force rendering stops, its
    record flag set to 2 (the slave's safe state; 1 is a lost feedback); unflagged, it renders."""
    sc = config.load(PAPER)
    vals = initial_conditions(sc).slave_feedback.values()[:-1]
    rows = {}
    for safe in (0.0, 1.0):
        m = MasterNode(sc)
        m.tick(0, {}, {})
        _, row = m.tick(1, {"slave_feedback": vals + (safe,)}, {"slave_feedback": 0})
        rows[safe] = row[-2]                  # master_feedback_lost
    assert rows == {0.0: 0.0, 1.0: 2.0}
