"""The in-process reference run: all three cores on the multi-process tick schedule.

Schedule of tick k (docs/model.md, "Tick schedule"):
  1. plant publishes q[k] (encoder reading of its state)        -- no feedthrough
  2. master publishes its command MC[k] (function of its state)  -- no feedthrough
  3. slave: q[k - d_ps], MC[k - d_ms]  ->  tau[k], FB[k]
  4. plant: tau[k - d_sp] held over [t_k, t_k+1)  ->  state k+1
  5. master: FB[k - d_sm]  ->  state k+1
Because plant and master outputs depend on their state only, no delay combination can
form an algebraic loop.  A link of delay d delivers the initial message (``System.
initial_messages``) during its first d ticks.
"""
from __future__ import annotations

import json
import time
from collections import deque
from pathlib import Path

from . import config
from .record import Recorder
from .system import build


class DelayLine:
    """A link of fixed delay d ticks: ``pass_through(msg_k)`` returns msg_{k-d}."""

    def __init__(self, delay: int, initial):
        self.buf = deque([initial] * delay)

    def pass_through(self, msg):
        self.buf.append(msg)
        return self.buf.popleft()


def run_reference(sc, out_dir: str | Path, progress: bool = True, ticks: int | None = None) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.json").write_text(json.dumps(config.to_dict(sc), indent=1))
    sys_ = build(sc)
    plant, slave, master = sys_.plant, sys_.slave, sys_.master
    ps, ss, ms = sys_.initial_states()
    q_i, mc_i, tau_i, fb_i = sys_.initial_messages()
    L = sc.links
    l_ps, l_ms = DelayLine(L.plant_to_slave, q_i), DelayLine(L.master_to_slave, mc_i)
    l_sp, l_sm = DelayLine(L.slave_to_plant, tau_i), DelayLine(L.slave_to_master, fb_i)
    cols = sys_.plant_columns() + slave.diag_columns() + master.diag_columns()
    n_ticks = sc.run.ticks if ticks is None else ticks
    dt = sc.run.period_s
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_ticks, unit="tick", desc="teleop sim", mininterval=0.5)
    t0 = time.perf_counter()
    with Recorder(out / "record.arrows", cols, sc.run.flush_ticks,
                  {"mode": "reference", "run": sc.run.name}) as rec:
        for k in range(n_ticks):
            y = plant.measure(ps)
            mc = master.output(ms, k)
            ss, tau, fb, sdiag = slave.step(ss, l_ps.pass_through(y), l_ms.pass_through(mc))
            tau_in = l_sp.pass_through(tau)
            ps, truth = plant.step(ps, tau_in)
            ms, mdiag = master.step(ms, l_sm.pass_through(fb), k)
            rec.append((k, k * dt) + truth + tau_in + sdiag + mdiag)
            if bar is not None and k % 250 == 249:
                bar.update(250)
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.update(n_ticks - bar.n)
        bar.close()
    info = {"mode": "reference", "ticks": n_ticks, "wall_time_s": wall,
            "sim_time_s": n_ticks * dt, "realtime_factor": n_ticks * dt / wall}
    (out / "run.json").write_text(json.dumps(info, indent=1))
    return info
