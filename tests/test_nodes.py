"""Each process's node, one tick at a time: the safety logic of plant_proc/node.py (brake
latch, torque clamp), slave_proc/node.py (state lost, hold and ramp, protective stop, torque
clamp) and master_proc/node.py (feedback lost), driven by hand with chosen input ages."""
from __future__ import annotations

import pytest

from common import config
from common.initial import initial_conditions
from master_proc.node import MasterNode
from plant_proc.node import PlantNode
from slave_proc.node import SlaveNode
from conftest import PAPER


@pytest.fixture(scope="module")
def sc():
    return config.load(PAPER)


def _col(node, row, name):
    """A value of a record row: (tick, t_s) and then the node's columns."""
    assert len(row) == 2 + len(node.columns())
    return row[2 + node.columns().index(name)]


# --------------------------------------------------------------------------- plant

def test_plant_brake_latches_on_the_command_watchdog(sc):
    n = PlantNode(sc)
    tmo = sc.safety.plant_command_timeout_ticks
    outs, row = n.tick(0, {}, {})
    assert row is None and outs["joint_state"][-1] == 0.0 and n.watchdogs() == {"joint_command": tmo}
    _, row = n.tick(1, {"joint_command": (0.0, 0.0)}, {"joint_command": tmo - 1})
    assert not n.safe and _col(n, row, "plant_safe_state") == 0.0
    outs, row = n.tick(2, {"joint_command": (0.0, 0.0)}, {"joint_command": tmo})
    assert n.safe and n.safe_since == 1 and n.in_safe_state()
    assert _col(n, row, "plant_safe_state") == 1.0 and outs["joint_state"][-1] == 1.0
    assert n.watchdogs() == {}
    # a fresh command does not release it: the brake is latched (tau = -B qd, here at rest: 0)
    outs, row = n.tick(3, {"joint_command": (5.0, 5.0)}, {"joint_command": 0})
    assert n.safe and outs["joint_state"][-1] == 1.0
    assert (_col(n, row, "tau_applied_nm_0"), _col(n, row, "tau_applied_nm_1")) == (0.0, 0.0)


def test_plant_clamps_the_torque_to_the_drive_limit(sc):
    n = PlantNode(sc)
    m0, m1 = sc.safety.tau_max_nm
    n.tick(0, {}, {})
    _, row = n.tick(1, {"joint_command": (1e4, -1e4)}, {"joint_command": 0})
    assert (_col(n, row, "tau_applied_nm_0"), _col(n, row, "tau_applied_nm_1")) == (m0, -m1)
    _, row = n.tick(2, {"joint_command": (0.5, -0.25)}, {"joint_command": 0})
    assert (_col(n, row, "tau_applied_nm_0"), _col(n, row, "tau_applied_nm_1")) == (0.5, -0.25)


def test_plant_publishes_until_the_last_tick(sc):
    n = PlantNode(config.with_ticks(sc, 3))
    assert [bool(n.tick(k, {"joint_command": (0.0, 0.0)}, {"joint_command": 0})[0]) for k in range(4)] \
        == [True, True, True, False]


# --------------------------------------------------------------------------- slave

def _slave_inputs(sc, braked=0.0):
    ic = initial_conditions(sc)
    return {"joint_state": tuple(ic.joint_state) + (braked,), "master_command": ic.master_command.values()}


def test_slave_stops_commanding_without_joint_state(sc):
    n = SlaveNode(sc)
    tmo = sc.safety.slave_state_timeout_ticks
    outs, row = n.tick(0, _slave_inputs(sc), {"joint_state": tmo, "master_command": 0})
    assert "joint_command" not in outs and "slave_feedback" in outs
    assert _col(n, row, "slave_no_state") == 1.0
    outs, row = n.tick(1, _slave_inputs(sc), {"joint_state": 0, "master_command": 0})
    assert "joint_command" in outs and _col(n, row, "slave_no_state") == 0.0


def test_slave_holds_and_ramps_the_force_when_the_master_is_silent(sc):
    n = SlaveNode(sc)
    tmo, ramp, dt = sc.safety.slave_master_timeout_ticks, sc.safety.slave_force_ramp_s, sc.run.period_s
    inp = _slave_inputs(sc)
    f0 = inp["master_command"][4]
    _, row = n.tick(10, inp, {"joint_state": 0, "master_command": tmo})
    assert n.hold is not None and n.in_safe_state() and _col(n, row, "slave_hold") == 1.0
    assert _col(n, row, "lambda_sd_cmd_n") == f0                          # ramp starts at f0
    half = int(round(ramp / 2 / dt))
    _, row = n.tick(10 + half, inp, {"joint_state": 0, "master_command": tmo + half})
    assert _col(n, row, "lambda_sd_cmd_n") == pytest.approx(f0 / 2, rel=1e-12)
    _, row = n.tick(10 + 3 * half, inp, {"joint_state": 0, "master_command": tmo + 3 * half})
    assert _col(n, row, "lambda_sd_cmd_n") == 0.0                         # ramped to zero
    _, row = n.tick(11 + 3 * half, inp, {"joint_state": 0, "master_command": 0})
    assert n.hold is None and _col(n, row, "slave_hold") == 0.0           # released


def _with_step(n, **changes):
    """The node's controller step with its feedback or torque replaced."""
    step = n.c.step

    def patched(st, q, mc):
        st, tau, fb, diag = step(st, q, mc)
        return st, changes.get("tau", tau), fb._replace(**changes.get("fb", {})), diag
    n.c.step = patched


def test_slave_protective_stop_latches_on_the_force_estimate(sc):
    n = SlaveNode(sc)
    ok = {"joint_state": 0, "master_command": 0}
    _with_step(n, fb={"lambda_hat": sc.safety.contact_force_max_n + 1.0})
    outs, row = n.tick(0, _slave_inputs(sc), ok)
    assert n.stopped.startswith("contact force estimate") and "joint_command" not in outs
    assert _col(n, row, "slave_protective_stop") == 1.0
    outs, row = n.tick(1, _slave_inputs(sc), ok)                         # then frozen, latched
    assert "joint_command" not in outs and outs["slave_feedback"][-1] == 1.0
    assert n.frozen_since == 1 and _col(n, row, "slave_frozen") == 1.0


def test_slave_clamps_the_torque(sc):
    n = SlaveNode(sc)
    m0, m1 = sc.safety.tau_max_nm
    _with_step(n, tau=(-1e4, 1e4))
    outs, _ = n.tick(0, _slave_inputs(sc), {"joint_state": 0, "master_command": 0})
    assert outs["joint_command"] == (-m0, m1)


# --------------------------------------------------------------------------- master

def test_master_stops_rendering_while_the_feedback_is_lost(sc):
    n = MasterNode(sc)
    tmo = sc.safety.master_feedback_timeout_ticks
    fb = initial_conditions(sc).slave_feedback.values()
    outs, row = n.tick(0, {}, {})
    assert row is None and len(outs["master_command"]) == 5 and not n.in_safe_state()
    _, row = n.tick(1, {"slave_feedback": fb}, {"slave_feedback": tmo})
    assert _col(n, row, "master_feedback_lost") == 1.0 and n.in_safe_state()
    _, row = n.tick(2, {"slave_feedback": fb}, {"slave_feedback": 0})
    assert _col(n, row, "master_feedback_lost") == 0.0 and not n.in_safe_state()
