"""Watchdogs (exact transition ticks in the deterministic schedule), bad input injected
into a lock-step run (never applied: the run stays bit-identical), and a killed process in
real time (survivors reach their safe states and exit naming it)."""

import numpy as np
import pytest

from common import config
from common.record import read_table, to_arrays
from harness import faults, verdict
from conftest import PAPER


@pytest.fixture(scope="module")
def sc():
    return config.load(PAPER)


# (link, record column, expected first flagged row for messages lost from tick 1000)
# plant: tick k uses the command stamped k-1 for row k-1; the age reaches 20 at row 1019.
# slave: row k uses the state / master command stamped k; ages 10 / 100 at rows 1009 / 1099.
# master: row k-1 uses the feedback stamped k-1; age 100 at row 1099.
CASES = [("slave_to_plant", "plant_safe_state", "plant_command_timeout_ticks", 1019),
         ("plant_to_slave", "slave_no_state", "slave_state_timeout_ticks", 1009),
         ("master_to_slave", "slave_hold", "slave_master_timeout_ticks", 1099),
         ("slave_to_master", "master_feedback_lost", "master_feedback_timeout_ticks", 1099)]


@pytest.mark.parametrize("link,column,attr,first", CASES)
def test_watchdog_transition_tick_is_exact(sc, tmp_path, link, column, attr, first):
    row = faults.watchdog_fault(sc, link, column, attr, tmp_path, start=1000, length=200, ticks=1600)
    assert row["detail"]["first_flagged_tick"] == first
    assert row["records_complete"]
    from common.record import read_table, to_arrays
    a = to_arrays(read_table(tmp_path / f"watchdog-{link}" / "record.arrows")[0])
    flag = a[column] > 0.5
    assert not flag[:first].any()
    if column == "plant_safe_state":
        assert flag[first:].all(), "the brake is latched until re-armed"
        # braking: zero torque command replaced by -B qd, the arm comes to rest
        assert abs(a["qd_s_rad_s_0"][-1]) < 1e-4 and abs(a["qd_s_rad_s_1"][-1]) < 1e-4
        np.testing.assert_allclose(a["tau_applied_nm_0"][first + 5],
                                   -sc.safety.plant_brake_damping_nms * a["qd_s_rad_s_0"][first + 5])
    else:
        assert flag[first:1200].all()
        assert not flag[1250:].any(), "recovers when the messages come back"
    if column == "slave_hold":
        # the force set-point ramps from its last value to zero over slave_force_ramp_s
        f = a["lambda_sd_cmd_n"]
        ramp = int(sc.safety.slave_force_ramp_s / sc.run.period_s)
        assert f[first] > 10.0
        for j in (1, 50, 100):          # the hold lasts until the messages return at 1200
            assert f[first + j] == pytest.approx((1.0 - j / ramp) * f[first], rel=1e-12)
        # the held pose is the slave's pose at the transition
        assert a["x_m_cmd_m_0"][first + 50] == a["x_m_cmd_m_0"][first]


def test_bad_messages_are_rejected_and_never_applied(tmp_path):
    row = faults.bad_input_fault(PAPER, tmp_path, ticks=4000)
    d = row["detail"]
    assert sum(d["sent"].values()) == 200
    assert d["identical_to_reference"], "a rejected message changed the run"
    assert row["messages_applied"] == 0
    for reason in ("size", "version", "type", "run_id", "non_finite", "range", "stale", "future"):
        assert d["rejected_by_reason"].get(reason, 0) == d["sent"][reason], reason
    assert row["records_complete"]


# the flag each survivor's watchdog must have set by the end of its own record
END_FLAGS = {"slave": {"plant": "plant_safe_state", "master": "master_feedback_lost"},
             "plant": {"slave": "slave_no_state", "master": "master_feedback_lost"},
             "master": {"plant": "plant_safe_state", "slave": "slave_hold"}}
# the survivor that only loses its input when the other survivor exits (its grace ends)
CASCADE = {"plant": "master", "master": "plant"}


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("victim", ["slave", "plant", "master"])
def test_killed_process(tmp_path, victim, mode):
    """kill -9 of one process mid-run under ``teleop start``: the others notice, are not
    stopped by start but tick on to their safe states (each one's flag set on the last row
    of its own record, read back here) and exit by themselves naming it; records survive.
    8000 ticks: killed 2 s into the run (ticks / 4 of 1 ms, at most 3 s), thousands of ticks
    before its end; no rerun recording (not looked at here)."""
    row = faults.kill_fault(PAPER, victim, mode, tmp_path, ticks=8000, extra=("--no-rerun",))
    d = row["detail"]
    assert d["killed"], d
    assert d["ended_by_themselves"], d["errors"]          # not SIGTERMed by start
    assert not any("interrupted" in (e or "") for e in d["errors"].values()), d["errors"]
    assert d["start_exit_code"] not in (0, None)
    assert row["records_complete"], d
    run = tmp_path / f"kill-{victim}-{mode}"
    last = {}
    for n, col in END_FLAGS[victim].items():
        a = to_arrays(read_table(run / f"record_{n}.arrows")[0])
        last[n] = a[col][-1]
        assert d["safe_states"][n]["flags"][col] == last[n]
    # every survivor, also the last of a chain of exits (the runtime restarts a survivor's
    # grace when a further peer goes, so its own watchdog gets its time)
    for n, col in END_FLAGS[victim].items():
        if d["start_exit_code"] == verdict.EXIT["host_stall"]:
            # a host stall can brake the plant before the victim's loss reaches a survivor's
            # own watchdog (the slave then freezes: also its safe state, not its hold); the
            # run says host_stall, and every survivor must still end in a safe state
            assert d["safe_states"][n]["safe"], (n, d)
        elif col == "master_feedback_lost":
            # 1: its feedback timed out; 2: the slave, in its own safe state, said so first
            assert last[n] in (1.0, 2.0), (n, col, d)
        else:
            assert last[n] == 1.0, (n, col, d)
    assert row["safe_state_reached"], d


def _write_record(path, columns, rows):
    from common.record import Recorder
    with Recorder(path, columns, flush_ticks=10) as r:
        for k, vals in enumerate(rows):
            r.append((k, k * 1e-3) + tuple(vals))


@pytest.mark.parametrize("master_end,slave_cols,expect", [
    (1.0, (0.0, 1.0, 0.0), True),             # master lost feedback; slave without joint state
    (0.0, (0.0, 1.0, 0.0), False),            # master still rendering at its last row
    (1.0, (0.0, 0.0, 0.0), False),            # slave in none of its three safe states
    (1.0, (0.0, 0.0, 1.0), True),             # protective stop counts
    (None, (1.0, 0.0, 0.0), False),           # no master record at all
])
def test_survivor_safety_check_reads_each_survivors_own_record(tmp_path, master_end, slave_cols, expect):
    """Synthetic records of a run whose plant was killed: the row is safe only when every
    survivor's own record ends with one of its safe-state flags set (a flag set earlier in
    the run and cleared again does not count)."""
    n = 30
    _write_record(tmp_path / "record_plant.arrows", ["plant_safe_state"], [(0.0,)] * 10)
    _write_record(tmp_path / "record_slave.arrows", ["slave_hold", "slave_no_state", "slave_protective_stop"],
                  [(0.0, 0.0, 0.0)] * (n - 1) + [slave_cols])
    if master_end is not None:
        _write_record(tmp_path / "record_master.arrows", ["master_feedback_lost", "age_slave_feedback_ticks"],
                      [(0.0, 0.0)] * 10 + [(1.0, 100.0)] * 10 + [(0.0, 0.0)] * (n - 21) + [(master_end, 0.0)])
    ok, states = faults.survivors_safe(tmp_path, "plant")
    assert ok is expect
    assert set(states) == {"slave", "master"}                  # the victim's record is not consulted
    assert states["slave"]["last_tick"] == n - 1
    assert states["slave"]["safe"] is (max(slave_cols) == 1.0)
    assert states["master"]["safe"] is (master_end == 1.0)
    unsafe = faults.unsafe_survivors(states)
    assert (len(unsafe) == 0) is expect
    if master_end == 0.0:
        assert unsafe == [f"master (master_feedback_lost=0 at its last tick {n - 1})"]
    # the plant killed: its (unbraked) record does not make the row unsafe; the plant as a
    # survivor of a killed slave does
    ok_slave_killed, st = faults.survivors_safe(tmp_path, "slave")
    assert not ok_slave_killed and not st["plant"]["safe"]


def test_diverging_slave_stops_commanding_and_the_plant_brakes(tmp_path):
    """Absurd position gains make the slave's loop blow up at once: its speed estimate trips
    the protective stop at tick 1, it stops commanding, the drives brake on their own speed
    20 ticks after the last command, and the non-finite feedback it later computes is never
    sent (the fault is reported)."""
    from harness import sim
    from common.record import read_table, to_arrays
    text = PAPER.read_text().replace("K_ps = [2000.0, 2000.0]", "K_ps = [2.0e7, 2.0e7]")
    p = tmp_path / "unstable.toml"
    p.write_text(text)
    info = sim.run_reference(config.load(p), tmp_path / "run", progress=False, ticks=3000)
    a = to_arrays(read_table(tmp_path / "run" / "record.arrows")[0])
    stop = a["slave_protective_stop"] > 0.5
    safe = a["plant_safe_state"] > 0.5
    assert int(np.argmax(stop)) == 1 and stop[1:].all()
    assert int(np.argmax(safe)) == 20 and safe[20:].all()      # last command stamped 0
    assert np.all(a["tau_applied_nm_0"][1:20] == a["tau_applied_nm_0"][0])   # held, then braked
    assert abs(a["qd_s_rad_s_0"][-1]) < 1e-6 and abs(a["qd_s_rad_s_1"][-1]) < 1e-6
    assert np.all(np.isfinite(a["q_s_rad_0"]))
    # frozen from tick 2 (anti-windup, tests/test_antiwindup.py): no non-finite value, no fault
    assert not info.get("faults") and np.all(np.isfinite(a["lambda_hat_n"]))


def test_a_slave_frozen_by_the_brake_is_in_its_safe_state(tmp_path):
    """The plant braked (e.g. in a host stall) before the slave's hold watchdog: the slave
    freezes (anti-windup, no torque), which is one of its safe states, as its node says."""
    _write_record(tmp_path / "record_plant.arrows", ["plant_safe_state"], [(0.0,)] * 9 + [(1.0,)])
    cols = ["slave_hold", "slave_no_state", "slave_protective_stop", "slave_frozen"]
    _write_record(tmp_path / "record_slave.arrows", cols, [(0.0,) * 4] * 9 + [(0.0, 0.0, 0.0, 1.0)])
    ok, states = faults.survivors_safe(tmp_path, "master")
    assert ok and states["slave"]["flags"]["slave_frozen"] == 1.0
    _write_record(tmp_path / "record_slave.arrows", cols, [(0.0,) * 4] * 10)
    assert not faults.survivors_safe(tmp_path, "master")[0]


@pytest.mark.parametrize("scenario", ["paper.toml", "planar3.toml", "panda_plane.toml"])
def test_bad_messages_are_each_kind_of_bad_for_the_scenario_arm(scenario):
    """The injected joint states are sized to the scenario's arm, so each is rejected for its
    own reason (a 3- or 7-joint arm used to get every one rejected for its size)."""
    from common import schema
    from conftest import ROOT
    sc = config.load(ROOT / "scenarios" / scenario)
    mt = schema.scenario_types(sc)["joint_state"]
    codec = schema.Codec(mt, "r1")
    msgs = faults._bad_messages("r1", 1000, mt)
    assert {r for r, _ in msgs} == {"size", "version", "type", "run_id", "non_finite", "range",
                                     "stale", "future"}
    for reason, raw in msgs:
        if reason in ("stale", "future"):          # well formed: the receiver's schedule rejects them
            d = codec.decode(raw)
            assert d.tick == (0 if reason == "stale" else 101000)
            assert len(d.values) == len(mt.fields) == sc.n + 1
        else:
            with pytest.raises(schema.DecodeError) as e:
                codec.decode(raw)
            assert e.value.reason == reason, (reason, str(e.value))
