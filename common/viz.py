"""rerun-sdk recordings of a run: time series of every signal and a 2D scene.

Every process logs its own signals under the run's recording id (``rr.init("teleop",
recording_id=run_id)``), on a ``tick`` sequence timeline and a ``time`` timeline, so the
three ``<process>.rrd`` files of a run open as one recording:

    python -m rerun runs/<run>/plant.rrd runs/<run>/slave.rrd runs/<run>/master.rrd

Measured with rerun-sdk 0.41 (``../shared/PLATFORM.md``): one ``rr.log`` call costs
100-500 us, far too much at 1 kHz, and even column batches cost ~0.3 ms per entity, so a
headless process writes its ``.rrd`` from its record *after* the run (nothing on the
tick's critical path), and ``--viewer`` streams each flushed record batch (every
``run.flush_ticks`` ticks) with ``send_columns`` right after the tick's outputs are sent.

Entities: ``<process>/<signal>`` for every record column (vector signals grouped:
``plant/q_s_rad`` holds q_s_rad_0 and q_s_rad_1), ``force/{desired,real,estimated,virtual}``,
``gradient/{true,estimate}``, ``timing/<process>/...`` and the scene ``scene/...``: both
arms, the surface, the estimated normal, the contact force and the virtual surface.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

SCENE_EVERY = 20          # ticks between scene frames (50 Hz)
FORCE_SCALE_M_PER_N = 0.002

_ALIASES = {"lambda_sd_n": "force/desired", "lambda_s_n": "force/real",
            "lambda_hat_n": "force/estimated", "lambda_v_n": "force/virtual"}


def _groups(columns):
    groups: dict[str, list[str]] = {}
    for c in columns:
        if c in ("tick", "t_s"):
            continue
        g = re.sub(r"_\d+$", "", c)
        groups.setdefault(g, []).append(c)
    return groups


class RerunLogger:
    def __init__(self, process: str, run_id: str, sc=None, save_path: str | Path | None = None,
                 connect: str | None = None):
        import rerun as rr
        self.rr = rr
        self.process = process
        self.rec = rr.RecordingStream("teleop", recording_id=run_id)
        if connect:
            self.rec.connect_grpc(connect)
        elif save_path:
            self.rec.save(str(save_path))
        self.sc = sc
        self._static_done = False

    def _send(self, path, ticks, t, columns):
        rr = self.rr
        self.rec.send_columns(path, indexes=[rr.TimeColumn("tick", sequence=ticks),
                                             rr.TimeColumn("time", duration=t)], columns=columns)

    def log_arrays(self, a: dict):
        rr = self.rr
        ticks = a["tick"].astype(np.int64)
        if len(ticks) == 0:
            return
        t = a["t_s"]
        for g, cols in _groups(a).items():
            if g.startswith("age_ticks") or g in ("lateness_us", "wait_us", "compute_us"):
                path = f"timing/{self.process}/{g}"
            else:
                path = _ALIASES.get(g, f"{self.process}/{g}")
            vals = np.column_stack([a[c] for c in cols]).astype(np.float64)
            self._send(path, ticks, t, rr.Scalars.columns(scalars=vals.reshape(-1)).partition(
                [len(cols)] * len(ticks)))
        if "n_true_0" in a:
            self._send("gradient/true", ticks, t, rr.Scalars.columns(
                scalars=np.column_stack([a["n_true_0"], a["n_true_1"]]).reshape(-1)).partition([2] * len(ticks)))
        if "jhat_0" in a:
            self._send("gradient/estimate", ticks, t, rr.Scalars.columns(
                scalars=np.column_stack([a["jhat_0"], a["jhat_1"]]).reshape(-1)).partition([2] * len(ticks)))
        self._scene(a, ticks, t)

    def _arm(self, q0, q1):
        l0, l1 = (self.sc.arm.lengths_m if self.sc is not None else (0.38, 0.38))
        e = np.column_stack([l0 * np.cos(q0), l0 * np.sin(q0)])
        tip = e + np.column_stack([l1 * np.cos(q0 + q1), l1 * np.sin(q0 + q1)])
        return [np.array([[0.0, 0.0], e[i], tip[i]]) for i in range(len(q0))]

    def _scene(self, a, ticks, t):
        rr = self.rr
        if self.sc is not None and not self.sc.is_paper_arm:
            return            # the 2-D scene draws the 2-link planar arm; others: time series only
        if not self._static_done and self.sc is not None and self.process in ("plant", "reference"):
            surf = self.sc.surface
            if surf.kind == "circle":
                th = np.linspace(0, 2 * np.pi, 361)
                pts = np.column_stack([surf.center_m[0] + surf.radius_m * np.cos(th),
                                       surf.center_m[1] + surf.radius_m * np.sin(th)])
                self.rec.log("scene/surface", rr.LineStrips2D([pts], colors=[[120, 120, 120]]), static=True)
            self._static_done = True
        sel = (ticks % SCENE_EVERY) == 0
        if not sel.any():
            return
        tk, ts = ticks[sel], t[sel]
        m = int(sel.sum())
        one = [1] * m
        if "q_s_rad_0" in a:
            strips = self._arm(a["q_s_rad_0"][sel], a["q_s_rad_1"][sel])
            self._send("scene/slave_arm", tk, ts, rr.LineStrips2D.columns(strips=strips).partition(one))
            tip = np.column_stack([a["x_s_m_0"][sel], a["x_s_m_1"][sel]])
            vec = -np.column_stack([a["n_true_0"][sel], a["n_true_1"][sel]]) * (
                a["lambda_s_n"][sel] * FORCE_SCALE_M_PER_N)[:, None]
            self._send("scene/contact_force", tk, ts,
                       rr.Arrows2D.columns(origins=tip - vec, vectors=vec).partition(one))
        if "q2hat_rad_s_0" in a and "jhat_0" in a:
            q = (a["q_meas_rad_0"][sel], a["q_meas_rad_1"][sel])
            strips = self._arm(*q)
            tips = np.array([s[-1] for s in strips])
            n = np.column_stack([a["jhat_0"][sel], a["jhat_1"][sel]]) * 0.03
            self._send("scene/estimated_normal", tk, ts, rr.Arrows2D.columns(origins=tips, vectors=n).partition(one))
        if "q_m_rad_0" in a:
            strips = self._arm(a["q_m_rad_0"][sel], a["q_m_rad_1"][sel])
            self._send("scene/master_arm", tk, ts, rr.LineStrips2D.columns(strips=strips).partition(one))
            c = np.column_stack([a["x_sa_m_0"][sel], a["x_sa_m_1"][sel]])
            tang = np.column_stack([-a["jhat_fb_1"][sel], a["jhat_fb_0"][sel]]) * 0.04
            segs = [np.array([c[i] - tang[i], c[i] + tang[i]]) for i in range(m)]
            self._send("scene/virtual_surface", tk, ts, rr.LineStrips2D.columns(strips=segs).partition(one))
            xd = np.column_stack([a["x_d_m_0"][sel], a["x_d_m_1"][sel]])
            self._send("scene/desired_point", tk, ts, rr.Points2D.columns(positions=xd).partition(one))

    def close(self):
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception:
            pass


def export_process(run_dir: str | Path, process: str, run_id: str, sc=None) -> Path:
    """Write ``<process>.rrd`` from ``record_<process>.arrows`` and ``timing_<process>.arrows``."""
    from .record import read_table, to_arrays
    d = Path(run_dir)
    out = d / f"{process}.rrd"
    lg = RerunLogger(process, run_id, sc, save_path=out)
    for name in (f"record_{process}.arrows", f"timing_{process}.arrows"):
        p = d / name
        if p.exists():
            lg.log_arrays(to_arrays(read_table(p)[0]))
    lg.close()
    return out


def export_reference(run_dir: str | Path, run_id: str, sc=None) -> Path:
    """One ``reference.rrd`` for an in-process reference run."""
    from .record import read_table, to_arrays
    d = Path(run_dir)
    out = d / "reference.rrd"
    lg = RerunLogger("reference", run_id, sc, save_path=out)
    lg.log_arrays(to_arrays(read_table(d / "record.arrows")[0]))
    lg.close()
    return out
