"""The in-process reference run: all three cores on the multi-process tick schedule.

Schedule of tick k (docs/model.md, "Tick schedule"):
  1. plant publishes q[k] (encoder reading of its state)        -- no feedthrough
  2. master publishes its command MC[k] (function of its state)  -- no feedthrough
  3. slave: q[k - d_ps], MC[k - d_ms]  ->  tau[k], FB[k]
  4. plant: tau[k - d_sp] held over [t_k, t_k+1)  ->  state k+1
  5. master: FB[k - d_sm]  ->  state k+1
Because plant and master outputs depend on their state only, no delay combination can
form an algebraic loop.  A link of delay d delivers the initial message (``System.
initial_messages``) during its first d ticks.  The order of the nodes within a tick here
(plant, master, slave) is one valid serialisation of that schedule.
"""
from __future__ import annotations

import json
import time
from pathlib import Path


from common import config
from common.channel import ChannelModel, LinkReceiver
from common.nodes import LINKS
from common.record import Recorder, read_table, write_merged
from master_proc.node import MasterNode
from plant_proc.node import PlantNode
from slave_proc.node import SlaveNode


class _DelayLine:
    """LinkReceiver's result for messages offered in stamp order without a channel model
    (the reference run's in-memory links): the message stamped ``stamp`` if it was sent
    (a node in a safe state may send nothing), else the last one, with its age."""

    def __init__(self, initial):
        self.initial = self.last = tuple(initial)
        self.last_stamp = -1
        self.buf = {}

    def offer(self, stamp, values):
        self.buf[stamp] = values

    def select(self, k, stamp):
        if stamp < 0:
            return self.initial, 0
        v = self.buf.pop(stamp, None)
        if v is not None:
            self.last, self.last_stamp = v, stamp
        return self.last, stamp - self.last_stamp


def _virtual_can_links(sc, keep: list) -> dict:
    """Joint state and joint command sent as the DBC's frames over an in-process python-can
    ``virtual`` bus (the plant's and the slave's CanJointBus) and decoded back: the reference
    run through the very encoding of a CAN run, frame by frame."""
    from common import schema
    from common.canio import CanJointBus, params_from_scenario
    params = params_from_scenario(sc)
    chan = f"teleop-ref-{id(keep)}"
    buses = {r: CanJointBus(r, "reference", interface="virtual", channel=chan, params=params)
             for r in ("plant", "slave")}
    keep.extend(buses.values())
    out = {}
    for link, key, mt, src, dst in (("joint_state", "plant/joint_state", schema.JOINT_STATE, "plant", "slave"),
                                    ("joint_command", "slave/joint_command", schema.JOINT_COMMAND, "slave", "plant")):
        codec = schema.Codec(mt, "reference")
        pub = buses[src].publisher(key)
        sub = buses[dst].subscriber(key, mode="fifo", depth=64)
        state = {"k": 0}

        def through(vals, codec=codec, pub=pub, sub=sub, state=state):
            pub(codec.encode(state["k"], state["k"], 0, vals))
            state["k"] += 1
            got = None
            for _ in range(1000):
                raws = sub.drain()
                if raws:
                    got = codec.decode(raws[-1]).values
                    break
                __import__("time").sleep(0.0001)
            if got is None:
                raise RuntimeError("a joint I/O message was lost on the virtual CAN bus")
            return got
        out[link] = through
    return out


def run_reference(sc, out_dir: str | Path, progress: bool = True, ticks: int | None = None,
                  joint_io: str = "zenoh") -> dict:
    """Run the three processes' nodes in one process on the schedule above, with
    in-memory links that go through the same receiving end (``channel.LinkReceiver``:
    delays, emulated channel, latest-value semantics) as the multi-process runtime."""
    if ticks is not None:
        sc = config.with_ticks(sc, ticks)
    if joint_io != "zenoh":          # the CAN frames carry 2 joints
        from common.schema import check_wire
        check_wire(sc, joint_io)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.json").write_text(json.dumps(config.to_dict(sc), indent=1))
    nodes = [PlantNode(sc), MasterNode(sc), SlaveNode(sc)]   # order within a tick
    rx = {}
    for n in nodes:
        for spec in n.inputs:
            attr = LINKS[spec.link][2]
            model = ChannelModel(getattr(sc.channel, attr), spec.link, sc.run.period_s)
            # fed in stamp order, without loss: a plain delay line gives LinkReceiver's result
            rx[spec.link] = (LinkReceiver(spec.offset, spec.delay, spec.initial, model) if model.active
                             else _DelayLine(spec.initial))
    quant = {}
    can_buses = []
    if joint_io == "can":        # the CAN frames' quantisation of the joint I/O (common.canio)
        from common.canio import JointIo, params_from_scenario
        jio = JointIo(params_from_scenario(sc))
        quant = {"joint_state": jio.quantise_state, "joint_command": jio.quantise_command}
    elif joint_io == "virtual":  # every joint I/O message as CAN frames on python-can's virtual bus
        quant = _virtual_can_links(sc, can_buses)
    elif joint_io != "zenoh":
        raise ValueError(f"joint_io must be zenoh, can or virtual, got {joint_io!r}")
    n_ticks = sc.run.ticks
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_ticks, unit="tick", desc="teleop sim", mininterval=0.5)
    # in one process the batches can be larger (a flush costs ~0.5 ms whatever its size);
    # the merged record.arrows is written in batches of run.flush_ticks as usual
    recs = [Recorder(out / f"record_{n.name}.arrows", n.columns(), max(sc.run.flush_ticks, 1000),
                     {"mode": "reference", "process": n.name, "run": sc.run.name}) for n in nodes]
    t0, c0 = time.perf_counter(), time.process_time()
    plan = [(n.tick, n.needed, rec.append, n.last) for n, rec in zip(nodes, recs)]
    offer = {link: r.offer for link, r in rx.items()}
    if quant:
        for link, q in quant.items():
            offer[link] = (lambda o, q: lambda k, v: o(k, tuple(q(v))))(offer[link], q)
    try:
        for k in range(n_ticks + 1):
            for tick, needed, append, last in plan:
                if k > last:
                    continue
                inputs, ages = {}, {}
                for link, stamp in needed(k).items():
                    inputs[link], ages[link] = rx[link].select(k, stamp)
                outs, row = tick(k, inputs, ages)
                for link, vals in outs.items():
                    offer[link](k, vals)
                if row is not None:
                    append(row)
            if bar is not None and k % 250 == 249:
                bar.update(250)
    finally:
        for rec in recs:
            rec.close()
        for b in can_buses:
            b.close()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if bar is not None:
        bar.update(n_ticks - bar.n)
        bar.close()
    tabs = [read_table(out / f"record_{n.name}.arrows")[0] for n in nodes]
    write_merged(out / "record.arrows", tabs, sc.run.flush_ticks, {"mode": "reference", "run": sc.run.name})
    for n in nodes:
        (out / f"record_{n.name}.arrows").unlink()
    info = {"mode": "reference", "ticks": n_ticks, "wall_time_s": wall,
            "sim_time_s": n_ticks * sc.run.period_s, "realtime_factor": n_ticks * sc.run.period_s / wall,
            "cpu_time_s": cpu,             # process CPU time of the loop (less noisy than wall)
            "faults": {n.name: n.fault for n in nodes if n.fault}}
    (out / "run.json").write_text(json.dumps(info, indent=1))
    return info
