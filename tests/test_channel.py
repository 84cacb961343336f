"""Channel emulation: statistics match the configuration, fates are deterministic per
(seed, link, stamp), the receiving end keeps latest-value semantics and names its
rejections, and a lock-step run over delayed, lossy channels is reproducible to the bit."""
import json
import math
import os
import subprocess
import sys

import msgspec
import numpy as np
import pytest

from common import config
from common.channel import ChannelModel, LinkReceiver
from harness import sim
from harness.compare import diff_runs
from conftest import PAPER

N = 200_000


def model(**cfg):
    return ChannelModel(msgspec.convert(cfg, type=config.Channel), "joint_state", 1e-3)


def fates(m, n=N):
    return [m.fate(s) for s in range(n)]


def test_bernoulli_loss_rate():
    f = fates(model(seed=3, loss={"kind": "bernoulli", "p": 0.05}))
    lost = np.mean([len(x) == 0 for x in f])
    # binomial standard error sqrt(p(1-p)/N) = 4.9e-4: 5 sigma
    assert abs(lost - 0.05) < 5 * math.sqrt(0.05 * 0.95 / N)


def test_gilbert_elliott_rate_and_burst_lengths():
    g2b, b2g = 0.01, 0.25
    f = fates(model(seed=5, loss={"kind": "gilbert_elliott", "p_good_to_bad": g2b,
                                  "p_bad_to_good": b2g, "loss_bad": 1.0}))
    lost = np.array([len(x) == 0 for x in f])
    pi_bad = g2b / (g2b + b2g)
    assert abs(lost.mean() - pi_bad) < 0.1 * pi_bad
    bursts, n = [], 0
    for x in lost:
        if x:
            n += 1
        elif n:
            bursts.append(n)
            n = 0
    bursts = np.array(bursts)
    # the bad state lasts a geometric number of messages with mean 1/b2g = 4
    assert abs(bursts.mean() - 1 / b2g) < 0.1 / b2g
    assert abs(np.mean(bursts == 1) - b2g) < 0.03          # P(burst = 1) = p_bad_to_good


@pytest.mark.parametrize("jit,mean_ticks", [
    ({"kind": "uniform", "max_s": 0.004}, None),
    ({"kind": "exponential", "mean_s": 0.002}, 1 / (1 - math.exp(-0.5))),   # E[ceil(Exp(2))]
])
def test_jitter_distribution(jit, mean_ticks):
    f = fates(model(seed=11, jitter=jit), 100_000)
    j = np.array([x[0] for x in f])
    assert j.min() >= 0
    if jit["kind"] == "uniform":          # ceil(U(0, 4)) is 1..4, uniformly
        counts = np.bincount(j, minlength=5)[1:]
        assert j.max() == 4 and np.all(np.abs(counts / len(j) - 0.25) < 0.01)
    else:
        assert abs(j.mean() - mean_ticks) < 0.02 * mean_ticks


def test_duplication_and_fifo():
    f = fates(model(seed=2, duplicate_p=0.1, jitter={"kind": "exponential", "mean_s": 0.003},
                    reorder=False), 50_000)
    assert abs(np.mean([len(x) == 2 for x in f]) - 0.1) < 0.01
    avail = [s + x[0] for s, x in enumerate(f)]
    assert all(b >= a for a, b in zip(avail, avail[1:])), "reorder = false is a FIFO channel"


def test_fates_are_deterministic_per_seed_and_link():
    a = fates(model(seed=7, loss={"kind": "bernoulli", "p": 0.2}, jitter={"kind": "uniform", "max_s": 0.005}), 5000)
    b = fates(model(seed=7, loss={"kind": "bernoulli", "p": 0.2}, jitter={"kind": "uniform", "max_s": 0.005}), 5000)
    c = fates(model(seed=8, loss={"kind": "bernoulli", "p": 0.2}, jitter={"kind": "uniform", "max_s": 0.005}), 5000)
    assert a == b and a != c


def test_receiver_latest_value_and_rejection_reasons():
    rx = LinkReceiver(offset=0, delay=0, initial=(0.0,))
    assert rx.select(0, -1) == ((0.0,), 0)           # before the start: the initial value
    assert rx.offer(0, (1.0,)) is None
    assert rx.select(0, 0) == ((1.0,), 0)
    assert rx.offer(0, (9.0,)) == "duplicate"
    assert rx.select(3, 3) == ((1.0,), 3)            # nothing new: last value, age 3
    assert rx.offer(5, (5.0,)) is None
    assert rx.offer(4, (4.0,)) is None               # out of order, not yet used
    assert rx.select(5, 5) == ((5.0,), 0)            # the newest usable wins
    assert rx.offer(4, (4.0,)) == "stale"
    # with jitter a message becomes usable only at its fated tick; the newest usable wins
    cfg = dict(seed=1, jitter={"kind": "uniform", "max_s": 0.003})
    rx = LinkReceiver(0, 2, (0.0,), model(**cfg))
    ref = model(**cfg)
    avail = {s: s + 2 + ref.fate(s)[0] for s in range(50)}
    for s in range(50):
        rx.offer(s, (float(s),))
    last, ages = -1, []
    for k in range(2, 52):
        v, age = rx.select(k, k - 2)
        usable = [s for s in range(50) if avail[s] <= k and s > last]
        if usable:
            last = max(usable)
        assert v == ((float(last),) if last >= 0 else (0.0,))
        assert age == (k - 2) - last
        ages.append(age)
    # ceil(U(0, 3 ms)) is 1..3 extra ticks: every input is 1 to 3 ticks old
    assert min(ages[3:]) >= 1 and max(ages) <= 3 and len(set(ages[3:])) > 1


def test_receiver_uses_a_message_that_arrived_after_its_tick():
    """Real time over a transport slower than the schedule's phase (the CAN stand-in): the
    message of stamp s arrives after tick s was computed.  Without a channel model it is
    still the newest usable one at the next tick (age 1), as with a model and as the runtime
    documents: it must not be skipped until a message arrives in time (which then never
    happens, and the consumer's watchdog trips with every message received)."""
    plain = LinkReceiver(offset=0, delay=0, initial=(0.0,))
    modelled = LinkReceiver(0, 0, (0.0,), model(seed=1, jitter={"kind": "uniform", "max_s": 0.0}))
    for rx in (plain, modelled):
        assert rx.select(0, 0) == ((0.0,), 1)             # stamp 0 not there yet: initial
        for k in range(1, 40):
            assert rx.offer(k - 1, (float(k - 1),)) is None   # arrives one tick late
            assert rx.select(k, k) == ((float(k - 1),), 1), (rx.model, k)
        # two late ones at once: the newest wins, the older is gone; a future one waits
        assert rx.offer(39, (39.0,)) is None and rx.offer(40, (40.0,)) is None
        assert rx.offer(45, (45.0,)) is None
        assert rx.select(41, 41) == ((40.0,), 1)
        assert 39 not in rx.pending and 45 in rx.pending
        assert rx.select(45, 45) == ((45.0,), 0)


def test_reference_with_channel_is_deterministic(tmp_path):
    sc = config.load(PAPER)
    ch = msgspec.convert({"seed": 4, "loss": {"kind": "gilbert_elliott", "p_good_to_bad": 0.02,
                                              "p_bad_to_good": 0.3}, "jitter": {"kind": "exponential",
                                                                                "mean_s": 0.002}},
                         type=config.Channel)
    sc = config.replace(sc, channel=msgspec.structs.replace(sc.channel, master_to_slave=ch, slave_to_master=ch))
    sim.run_reference(sc, tmp_path / "a", progress=False, ticks=1500)
    sim.run_reference(sc, tmp_path / "b", progress=False, ticks=1500)
    d, n, _ = diff_runs(tmp_path / "a", tmp_path / "b")
    assert n == 1500 and all(v == 0.0 for v in d.values())
    sc0 = config.load(PAPER)
    sim.run_reference(sc0, tmp_path / "c", progress=False, ticks=1500)
    d2, _, _ = diff_runs(tmp_path / "a", tmp_path / "c")
    assert d2["x_m_cmd_m_0"] > 0.0, "the channel changed what the slave received"


def test_lockstep_10ms_delays_and_lossy_channel_reproducible_to_the_bit(tmp_path):
    """Three processes, 10 ticks of delay both ways between master and slave, a Gilbert-
    Elliott channel with jitter: equal to the in-process reference run, bit for bit."""
    text = PAPER.read_text().replace("master_to_slave = 0", "master_to_slave = 10").replace(
        "slave_to_master = 0", "slave_to_master = 10")
    text += ('\n[channel.master_to_slave]\nseed = 7\nloss = { kind = "gilbert_elliott", '
             'p_good_to_bad = 0.01, p_bad_to_good = 0.3 }\njitter = { kind = "exponential", mean_s = 0.002 }\n'
             '\n[channel.slave_to_master]\nseed = 8\nloss = { kind = "bernoulli", p = 0.05 }\nduplicate_p = 0.02\n')
    scp = tmp_path / "chan.toml"
    scp.write_text(text)
    ticks = 1500          # the seeded channel loses (asserted below) and duplicates well within it
    sim.run_reference(config.load(scp), tmp_path / "ref", progress=False, ticks=ticks)
    run_id = f"ch{os.getpid()}"
    out = tmp_path / "mp"
    procs = [subprocess.Popen([sys.executable, "-m", f"{n}_proc", "--scenario", str(scp), "--run-id", run_id,
                               "--out", str(out), "--ticks", str(ticks), "--mode", "lockstep", "--no-rerun"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
             for n in ("plant", "slave", "master")]
    try:
        for p in procs:
            assert p.wait(180) == 0
    finally:
        from common.procutil import stop_groups
        stop_groups(procs, grace_s=2.0)
    d, n, _ = diff_runs(tmp_path / "ref", out)
    assert n == ticks and all(v == 0.0 for v in d.values())
    meta = json.loads((out / "meta_slave.json").read_text())
    ch = meta["timing"]["inputs"]["master_command"]["channel"]
    assert ch["lost"] > 0, "the emulated channel lost messages"
