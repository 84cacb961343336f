"""The rerun recording of a run holds every signal group, the forces together, the
gradient and the 2D scene, on the run's recording id."""

from common import config, viz
from harness import sim
from conftest import PAPER


def test_reference_recording_has_signals_and_scene(tmp_path):
    sc = config.load(PAPER)
    sim.run_reference(sc, tmp_path, progress=False, ticks=300)
    rrd = viz.export_reference(tmp_path, "viz-test", sc)
    from rerun.chunk import RrdReader
    paths, rows = set(), {}
    for ch in RrdReader(str(rrd)).stream().to_chunks():
        p = str(ch.entity_path)
        paths.add(p)
        rows[p] = rows.get(p, 0) + ch.to_record_batch().num_rows
    for p in ("/force/desired", "/force/real", "/force/estimated", "/force/virtual", "/gradient/true",
              "/gradient/estimate", "/reference/q_s_rad", "/reference/tau_s_nm", "/scene/surface",
              "/scene/slave_arm", "/scene/master_arm", "/scene/estimated_normal", "/scene/contact_force",
              "/scene/virtual_surface"):
        assert p in paths, p
    assert rows["/force/real"] == 300                    # one row per tick
    assert rows["/scene/slave_arm"] == 300 // viz.SCENE_EVERY
