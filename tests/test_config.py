"""Tests of common.config: the paper scenario loads with the paper's values, and malformed
scenarios are rejected with a ScenarioError whose message names the offending key.

Each bad scenario is the paper scenario (read with tomllib) with one change, written back to
TOML by a small writer here, so every case differs from a valid file by exactly one key.
"""
from __future__ import annotations

import copy
import json
import math
import tomllib

import msgspec
import pytest

from common import config
from common.config import ScenarioError
from conftest import PAPER


# --------------------------------------------------------------------------- helpers
def _val(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_val(x) for x in v) + "]"
    raise TypeError(type(v))


def dump_toml(d: dict, prefix: str = "") -> str:
    """A minimal TOML writer for nested tables of scalars and lists (None: key omitted)."""
    d = {k: v for k, v in d.items() if v is not None}
    scal = [f"{k} = {_val(v)}" for k, v in d.items() if not isinstance(v, dict)]
    out = []
    if prefix and (scal or not any(isinstance(v, dict) for v in d.values())):
        out.append(f"[{prefix}]")
    out += scal
    for k, v in d.items():
        if isinstance(v, dict):
            out.append(dump_toml(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(out) + "\n"


@pytest.fixture(scope="module")
def paper_dict() -> dict:
    return tomllib.loads(PAPER.read_text())


def edited(base: dict, path: str, value=None, delete: bool = False) -> str:
    d = copy.deepcopy(base)
    *parents, leaf = path.split(".")
    node = d
    for p in parents:
        node = node.setdefault(p, {})
    if delete:
        del node[leaf]
    else:
        node[leaf] = value
    return dump_toml(d)


def assert_names_key(msg: str, path: str):
    """The message names ``path``: literally (``slave.controller.K_ps``, also inside msgspec's
    ```$.slave.controller.K_ps```), or as msgspec's location of the enclosing table plus the
    key (```foo`` ... at `$.run``)."""
    if path in msg:
        return
    *parents, leaf = path.split(".")
    assert leaf in msg, f"{leaf!r} not named in {msg!r}"
    if parents:
        assert f"`$.{'.'.join(parents)}`" in msg, f"table {'.'.join(parents)!r} not named in {msg!r}"
    else:
        assert "`$." not in msg, msg


def rejects(text: str) -> str:
    with pytest.raises(ScenarioError) as ei:
        config.loads(text)
    return str(ei.value)


# --------------------------------------------------------------------------- the paper scenario
def test_paper_scenario_loads_with_the_papers_values():
    sc = config.load(PAPER)
    assert sc.n == 2
    assert sc.run.period_s == 0.001 and sc.run.ticks == 10000
    assert sc.arm.lengths_m == [0.38, 0.38]
    assert sc.arm.masses_kg == [3.9473, 0.6232]
    assert sc.arm.friction_nms == [1.2, 1.2]
    assert sc.surface.kind == "circle" and sc.surface.center_m == [0.4, 0.0]
    assert sc.surface.radius_m == 0.1
    c = sc.slave.controller
    assert (c.K_ps, c.K_vs, c.K_is, c.k_Fis) == ([2000.0] * 2, [10.0] * 2, [1000.0] * 2, 0.5)
    assert sc.slave.observer.p == 2
    assert sc.slave.observer.lambdas() == (2.56e6, 2.56e5, 9600.0, 160.0)
    assert (sc.slave.estimator.gamma, sc.slave.estimator.epsilon_n) == (10.0, 1e-4)
    assert math.hypot(*sc.slave.estimator.initial_gradient) == pytest.approx(1.0)
    m = sc.master
    assert (m.k_Fv, m.k_Fiv, m.eta_per_s, m.alpha_v, m.xi, m.omega_n_rad_s) == (0.1, 0.1, 500.0, 1.0, 0.1, 200.0)
    h = sc.human
    assert (h.K_ph, h.K_vh, h.K_ih, h.k_Fh, h.k_Fih) == ([100.0] * 2, [1.0] * 2, [0.1] * 2, 0.01, 0.1)
    assert h.path.start_m == [0.32, 0.06] and h.path.end_m == [0.48, 0.06]
    assert (h.force.base_n, h.force.amplitude_n, h.force.t_f_s) == (20.0, 40.0, 10.0)
    assert sc.links == config.Links()


def test_scenario_is_frozen_and_round_trips():
    sc = config.load(PAPER)
    with pytest.raises(AttributeError):
        sc.run.period_s = 0.002
    back = msgspec.convert(config.to_dict(sc), type=config.Scenario)
    assert back == sc
    again = config.loads(dump_toml(config.to_dict(sc)))
    assert again == sc


def test_writer_reproduces_the_paper_file(paper_dict):
    assert config.loads(dump_toml(paper_dict)) == config.load(PAPER)


def test_replace_revalidates():
    sc = config.load(PAPER)
    sc2 = config.replace(sc, links=config.Links(slave_to_master=5))
    assert sc2.links.slave_to_master == 5 and sc2.arm == sc.arm
    bad_arm = config.Arm(lengths_m=[0.3, 0.3, 0.3], masses_kg=[1.0, 1.0, 1.0])
    with pytest.raises((msgspec.ValidationError, ValueError)):
        config.replace(sc, arm=bad_arm)


# --------------------------------------------------------------------------- rejections
UNKNOWN = ["run.foo", "arm.length_m", "surface.centre_m", "plant.substep", "slave.observer.pole",
           "slave.controller.Kp", "slave.estimator.gama", "master.K", "human.K_p",
           "human.path.speed", "human.force.offset_n", "links.plant_to_slav", "bogus"]


@pytest.mark.parametrize("path", UNKNOWN)
def test_unknown_key_is_rejected(path, paper_dict):
    msg = rejects(edited(paper_dict, path, 1.0))
    assert "unknown field" in msg
    assert_names_key(msg, path)


WRONG_TYPE = [("slave.controller.k_Fis", "0.5"), ("slave.controller.K_ps", ["2000", "2000"]),
              ("run.flush_ticks", 1.5), ("plant.project", "yes"), ("human.elbow", 1),
              ("slave.observer.p", 2.5), ("arm.masses_kg", 3.9), ("surface.kind", "square"),
              ("master.kind", "hydraulic"), ("links.slave_to_master", "5")]


@pytest.mark.parametrize("path,value", WRONG_TYPE)
def test_wrong_type_is_rejected(path, value, paper_dict):
    msg = rejects(edited(paper_dict, path, value))
    assert_names_key(msg, path)


MISSING = ["slave.controller.K_ps", "arm.lengths_m", "arm.masses_kg", "human.path.start_m",
           "slave.estimator.initial_gradient", "master.k_Fv", "human.K_vh", "surface", "human"]


@pytest.mark.parametrize("path", MISSING)
def test_missing_required_value_is_rejected(path, paper_dict):
    msg = rejects(edited(paper_dict, path, delete=True))
    assert "missing required field" in msg
    assert_names_key(msg, path)


OUT_OF_RANGE = [("slave.controller.K_vs", [-10.0, 10.0]), ("slave.controller.K_ps", [2000.0, 0.0]),
                ("slave.controller.K_is", [1000.0, -1.0]), ("slave.controller.k_Fis", -0.5),
                ("slave.estimator.gamma", -10.0), ("slave.estimator.epsilon_n", 0.0),
                ("master.k_Fv", -0.1), ("master.eta_per_s", 0.0), ("human.K_vh", [1.0, -1.0]),
                ("run.period_s", 0.0), ("run.period_s", -0.001), ("run.duration_s", 0.0),
                ("run.record_every", 0), ("plant.substeps", 0), ("arm.lengths_m", [0.38, -0.38]),
                ("surface.radius_m", 0.0), ("links.plant_to_slave", -1),
                ("links.slave_to_master", 100001), ("plant.encoder_counts_per_rev", -1)]


@pytest.mark.parametrize("path,value", OUT_OF_RANGE)
def test_out_of_range_value_is_rejected(path, value, paper_dict):
    msg = rejects(edited(paper_dict, path, value))
    assert_names_key(msg, path)


WRONG_LENGTH = [("slave.controller.K_ps", [2000.0]), ("slave.controller.K_is", [1.0, 1.0, 1.0]),
                ("human.K_ih", [0.1]), ("arm.masses_kg", [3.9473]),
                ("arm.friction_nms", [1.2, 1.2, 1.2]), ("surface.center_m", [0.4, 0.0, 0.0]),
                ("slave.estimator.initial_gradient", [-1.0, 0.0, 0.0]),
                ("slave.observer.poles", [-40.0, -40.0, -40.0]), ("human.path.start_m", [0.32])]


@pytest.mark.parametrize("path,value", WRONG_LENGTH)
def test_wrong_vector_length_is_rejected(path, value, paper_dict):
    msg = rejects(edited(paper_dict, path, value))
    assert "entries" in msg
    assert_names_key(msg, path)


def test_start_point_off_the_surface_is_rejected(paper_dict):
    """Start, end and centre of the arc moved 1 cm up together: the path is still a valid
    arc, but its start is 6.3 mm off the circle."""
    d = copy.deepcopy(paper_dict)
    d["human"]["path"].update(start_m=[0.32, 0.07], end_m=[0.48, 0.07], center_m=[0.4, 0.01])
    msg = rejects(dump_toml(d))
    assert_names_key(msg, "human.path.start_m")
    assert "surface" in msg
    # the same path check alone passes: with the surface moved with it, the file loads
    d["surface"]["center_m"] = [0.4, 0.01]
    config.loads(dump_toml(d))


def test_arc_end_not_on_the_arc_is_rejected(paper_dict):
    msg = rejects(edited(paper_dict, "human.path.end_m", [0.48, 0.07]))
    assert_names_key(msg, "human.path.end_m")


def test_point_out_of_reach_is_rejected(paper_dict):
    d = copy.deepcopy(paper_dict)
    d["surface"]["center_m"] = [0.75, 0.0]
    d["human"]["path"].update(start_m=[0.67, 0.06], end_m=[0.83, 0.06], center_m=[0.75, 0.0])
    msg = rejects(dump_toml(d))
    assert_names_key(msg, "human.path.end_m")
    assert "reach" in msg


def test_observer_with_both_poles_and_gains_is_rejected(paper_dict):
    msg = rejects(edited(paper_dict, "slave.observer.gains", [2.56e6, 2.56e5, 9600.0, 160.0]))
    assert_names_key(msg, "slave.observer.poles")
    assert "exactly one" in msg
    msg = rejects(edited(paper_dict, "slave.observer.poles", delete=True))
    assert_names_key(msg, "slave.observer.poles")


def test_unstable_observer_pole_is_rejected(paper_dict):
    msg = rejects(edited(paper_dict, "slave.observer.poles", [-40.0, -40.0, -40.0, 40.0]))
    assert_names_key(msg, "slave.observer.poles")


def test_non_unit_initial_gradient_is_rejected(paper_dict):
    msg = rejects(edited(paper_dict, "slave.estimator.initial_gradient", [-1.0, 0.1]))
    assert_names_key(msg, "slave.estimator.initial_gradient")
    assert "unit" in msg
    msg = rejects(edited(paper_dict, "slave.estimator.initial_gradient", [math.nan, 0.0]))
    assert_names_key(msg, "slave.estimator.initial_gradient")


def test_three_link_arm_needs_a_gain_per_joint(paper_dict):
    """A 3-link arm is valid since issue 13 (the n-joint path), but the paper's 2-entry
    gains are not."""
    d = copy.deepcopy(paper_dict)
    d["arm"].update(lengths_m=[0.3, 0.3, 0.2], masses_kg=[3.0, 1.0, 0.5],
                    com_fractions=[0.5, 0.5, 0.5], friction_nms=[1.2, 1.2, 1.2])
    msg = rejects(dump_toml(d))
    assert_names_key(msg, "slave.controller.K_ps")
    assert "needs 3 entries" in msg


def test_master_arm_with_other_joint_count_is_rejected(paper_dict):
    d = copy.deepcopy(paper_dict)
    d["master"]["arm"] = {"lengths_m": [0.3, 0.3, 0.2], "masses_kg": [1.0, 1.0, 1.0]}
    msg = rejects(dump_toml(d))
    assert_names_key(msg, "master.arm.lengths_m")


def test_non_finite_surface_parameter_is_rejected(paper_dict):
    msg = rejects(edited(paper_dict, "surface.center_m", [math.inf, 0.0]))
    assert_names_key(msg, "surface.center_m")


def test_malformed_toml_is_rejected():
    text = PAPER.read_text().replace("[slave.controller]", "[slave.controller", 1)
    msg = rejects(text)
    assert "not valid TOML" in msg and "line" in msg
    msg = rejects(PAPER.read_text().replace("K_ps = [2000.0, 2000.0]", "K_ps = [2000.0, 2000.0", 1))
    assert "not valid TOML" in msg


def test_load_names_the_file(tmp_path, paper_dict):
    p = tmp_path / "bad.toml"
    p.write_text(edited(paper_dict, "run.period_s", 0.0))
    with pytest.raises(ScenarioError) as ei:
        config.load(p)
    assert str(p) in str(ei.value) and "run.period_s" in str(ei.value)
    with pytest.raises(ScenarioError) as ei:
        config.load(tmp_path / "missing.toml")
    assert "missing.toml" in str(ei.value)
    assert issubclass(ScenarioError, ValueError)


def test_zero_normal_force_balance_gains_are_rejected_at_load(paper_dict):
    d = copy.deepcopy(paper_dict)
    d["master"]["k_Fv"] = 0.0
    d["human"]["k_Fh"] = 0.0
    msg = rejects(dump_toml(d))
    assert "k_Fv" in msg
