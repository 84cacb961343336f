"""CAN joint I/O (common/canio.py, common/joint_io.dbc): DBC round trips, rejections,
the bus_like through python-can's virtual bus, the python-can-remote stand-in across
processes, bus timing.  SocketCAN tests run on vcan0 here, or in the vcan guest, or skip
(tests/_vcan.py)."""
from __future__ import annotations

import contextlib
import math
import os
import random
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from common import canio, schema
from common.rtclock import monotonic_ns
from harness import canserver
from conftest import ROOT
from tests import _vcan
from tests._vcan import _vcan_config, socketcan  # noqa: F401  (_vcan_config: a fixture)

SOCKETCAN_OK, SOCKETCAN_WHY = canio.socketcan_available("vcan0")


def _chan():
    return f"test-{uuid.uuid4().hex[:10]}"


def _pair(params=canio.CanParams(), run="r1", **kw):
    ch = _chan()
    p = canio.CanJointBus("plant", run, interface="virtual", channel=ch, params=params, **kw)
    s = canio.CanJointBus("slave", run, interface="virtual", channel=ch, params=params, **kw)
    return p, s, ch


def _match(*buses, n=2000):
    for _ in range(n):
        if all([b.matching() for b in buses]):     # no short circuit: every bus is serviced
            return True
        time.sleep(0.001)
    return False


@pytest.fixture
def pair():
    p, s, ch = _pair()
    yield p, s, ch
    p.close()
    s.close()


# ---------------------------------------------------------------- the DBC

def test_dbc_layout():
    io = canio.JointIo()
    assert io.n_joints == 2
    assert io.node_ids == {"Controller": 127, "Drive_J0": 1, "Drive_J1": 2}
    assert io.status.ids == [0x181, 0x182] and io.command.ids == [0x201, 0x202]
    assert sorted(io.hb_ids) == [0x701, 0x702, 0x77F]
    for m in io.db.messages:
        assert m.length == 8
    from common.nodes import LINKS
    assert LINKS["joint_state"][0] == canio.KEY_STATE
    assert LINKS["joint_command"][0] == canio.KEY_COMMAND


@pytest.mark.parametrize("cpr,lsb", [(1 << 19, 1e-3), (4096, 0.01), (1 << 24, 2.5e-4)])
def test_scale_and_range_patched_from_parameters(cpr, lsb):
    io = canio.JointIo(canio.CanParams(counts_per_rev=cpr, torque_lsb_nm=lsb, torque_max_nm=50.0))
    for s in io.status.signals:
        assert s.scale == 2 * math.pi / cpr
        assert s.maximum <= 1000.0 and s.minimum >= -1000.0
        # range ends are representable: an integer number of counts, inside int32
        for end in (s.minimum, s.maximum):
            r = end / s.scale
            assert abs(r - round(r)) < 1e-6 and -2 ** 31 <= round(r) < 2 ** 31
        assert 0 <= min(1000.0, (2 ** 31 - 1) * s.scale) - s.maximum < s.scale   # int32 caps 2^24
    for s in io.command.signals:
        assert s.scale == lsb
        assert s.maximum <= 50.0 and 50.0 - s.maximum < lsb


def test_round_trip_equals_quantised_value():
    rng = random.Random(5)
    for params in (canio.CanParams(), canio.CanParams(counts_per_rev=4096, torque_lsb_nm=0.05)):
        io = canio.JointIo(params)
        for _ in range(300):
            q = rng.uniform(-10, 10)
            tau = rng.uniform(-90, 90)
            j = rng.randrange(2)
            for kind, v in (("status", q), ("command", tau)):
                data, sat = io.encode(kind, j, v, 7, 3)
                assert not sat and len(data) == 8
                k2, j2, dec, lo, ctr = io.decode(io.kind(kind).ids[j], data)
                assert (k2, j2, lo, ctr) == (kind, j, 7, 3)
                expect = io.quantise(kind, [v, v])[j]
                assert dec == expect
                lsb = io.kind(kind).signals[j].scale
                assert abs(dec - v) <= lsb / 2 * (1 + 1e-9)
                assert dec == round(v / lsb) * lsb or abs(dec - round(v / lsb) * lsb) < 1e-12


def test_quantisation_matches_plant_encoder():
    """The CAN position equals the plant's own encoder rounding for the same counts/rev."""
    cpr = 1 << 19
    io = canio.JointIo(canio.CanParams(counts_per_rev=cpr))
    lsb = 2.0 * math.pi / cpr
    rng = random.Random(1)
    for _ in range(500):
        q = rng.uniform(-3.5, 3.5)
        plant = round(q / lsb) * lsb                  # plant_proc.plant.ContactPlant.measure
        assert io.quantise_state([q, q])[0] == plant
        # an already quantised value passes unchanged
        assert io.quantise_state([plant, plant])[0] == plant


def test_saturation_at_the_range_ends():
    io = canio.JointIo(canio.CanParams(torque_max_nm=20.0))
    for kind in ("status", "command"):
        s = io.kind(kind).signals[0]
        for v, end in ((1e9, s.maximum), (-1e9, s.minimum), (s.maximum, s.maximum),
                       (s.minimum, s.minimum)):
            data, sat = io.encode(kind, 0, v, 0, 0)
            assert sat == (abs(v) == 1e9)
            assert io.decode(io.kind(kind).ids[0], data)[2] == end
            assert io.quantise(kind, [v, v])[0] == end
    assert io.command.signals[1].maximum == 20.0


def test_counter_and_tick_wrap_through_the_bus():
    p, s, _ = _pair(first_tick=65536 - 150)
    try:
        assert _match(p, s)
        pub, sub = p.publisher(canio.KEY_STATE), s.subscriber(canio.KEY_STATE, depth=4096)
        cs = schema.Codec(schema.JOINT_STATE, "r1")
        ticks = range(65536 - 150, 65536 + 200)          # 350 frames per id: counter wraps too
        for k in ticks:
            pub(cs.encode(k, 0, monotonic_ns(), (0.001 * (k % 100), -1.0, 0.0)))
        got = [cs.decode(r).tick for r in sub.drain()]
        assert got == list(ticks)
        assert s.counts["counter"] == 0 and s.counts["delivered"] == len(ticks)
        assert p._tx_ctr == [350 % 256] * 2
    finally:
        p.close()
        s.close()


# ---------------------------------------------------------------- the bus_like

def test_schema_message_through_virtual_bus_is_the_quantised_original(pair):
    p, s, _ = pair
    assert _match(p, s)
    io = p.io
    ps, sc = p.publisher(canio.KEY_STATE), s.publisher(canio.KEY_COMMAND)
    ssub, psub = s.subscriber(canio.KEY_STATE, depth=4096), p.subscriber(canio.KEY_COMMAND, depth=4096)
    cs, cc = schema.Codec(schema.JOINT_STATE, "r1"), schema.Codec(schema.JOINT_COMMAND, "r1")
    rng = random.Random(3)
    for k in range(200):
        q = (rng.uniform(-3, 3), rng.uniform(-3, 3), float(k % 2))    # + plant_safe (DriveState)
        tau = (rng.uniform(-120, 120), rng.uniform(-30, 30))    # some beyond +-100: saturated
        t_send = monotonic_ns()
        ps(cs.encode(k, 1000 + k, t_send, q))
        d = cs.decode(ssub.recv(5.0))
        assert d.tick == k and d.send_ns == t_send
        assert d.values == io.quantise_state(q)
        lsb = io.status.signals[0].scale
        assert all(v == round(x / lsb) * lsb for v, x in zip(d.values[:2], q[:2]))
        assert d.values[2] == q[2]
        sc(cc.encode(k, k, t_send + 1, tau))
        e = cc.decode(psub.recv(5.0))
        assert e.tick == k and e.send_ns == t_send + 1
        assert e.values == io.quantise_command(tau)
        assert all(abs(v) <= 100.0 for v in e.values)
    assert s.counts["saturated"] > 0
    for b in (p, s):
        assert all(b.counts[r] == 0 for r in canio.REASONS)
    assert p.stats()["tx_bits_per_frame_mean"] is not None


def test_each_rejection_reason_is_counted_and_not_applied(pair):
    p, s, ch = pair
    assert _match(p, s)
    io = s.io
    sub = s.subscriber(canio.KEY_STATE, depth=4096)
    cs = schema.Codec(schema.JOINT_STATE, "r1")
    raw = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    ids = io.status.ids
    now = time.monotonic()

    def send(fid, data, **kw):
        raw.send(can.Message(arbitration_id=fid, data=data, is_extended_id=kw.pop("ext", False),
                             timestamp=now, check=False, **kw))

    def good(k, j, ctr, q=0.5):
        send(ids[j], io.encode("status", j, q, k, ctr)[0])

    def delivered():
        return [cs.decode(r) for r in sub.drain()]

    try:
        good(0, 0, 0)
        good(0, 1, 0)
        assert [d.tick for d in delivered()] == [0]
        send(0x123, bytes(8))                                        # unknown id
        send(0x181, bytes(8), ext=True)                              # extended id
        send(0x655, bytes(8))
        send(ids[0], io.encode("status", 0, 0.5, 1, 1)[0][:7])       # wrong length
        send(ids[0], io.encode("status", 0, 0.5, 1, 1)[0] + b"\0")   # (9 bytes: not classic)
        send(0, b"", is_error_frame=True)                            # error frame
        s.matching()
        c = s.counts
        assert c["unknown_id"] == 3 and c["length"] == 2 and c["error_frame"] == 1
        # counter jump: joint 0 expects 1, gets 5 -> rejected; then 6 accepted (resync)
        good(1, 0, 5)
        good(1, 1, 1)
        assert delivered() == [] and c["counter"] == 1
        good(2, 0, 6, q=1.0)
        good(2, 1, 2, q=1.0)
        got = delivered()
        assert [d.tick for d in got] == [2] and got[0].values == io.quantise_state((1.0, 1.0, 0.0))
        assert c["incomplete"] == 1                                   # tick 1 never completed
        # out of range: a raw value beyond the DBC maximum
        big = int(io.status.signals[0].maximum / io.status.signals[0].scale) + 10
        send(ids[0], io.encode_raw("status", 0, big, 3, 7))
        send(ids[1], io.encode("status", 1, 0.1, 3, 3)[0])
        assert delivered() == [] and c["range"] == 1
        # stale: tick 2 again (counters continuing), after tick 2 was delivered
        good(2, 0, 8)
        s.matching()                                                  # services the bus
        assert c["stale"] == 1
        # duplicate: joint 1 twice for tick 4 (counter consistent)
        good(4, 1, 4)
        good(4, 1, 5)
        s.matching()
        assert c["duplicate"] == 1
        good(4, 0, 9)
        assert [d.tick for d in delivered()] == [4]
        assert c["incomplete"] == 2                                   # tick 3 (joint 0 rejected)
        # frames of this node's own direction and heartbeats of another run are ignored
        send(0x201, io.encode("command", 0, 1.0, 5, 0)[0])
        send(0x701, io.encode_heartbeat(io.hb_drives[0], 0, 12345, 0))
        s.matching()
        assert c["ignored"] == 1 and c["foreign_run"] == 1
        assert c["delivered"] == 3
    finally:
        raw.shutdown()


def test_latest_mode_depth_timeout_wake_and_close(pair):
    p, s, _ = pair
    assert _match(p, s)
    pub = p.publisher(canio.KEY_STATE)
    cs = schema.Codec(schema.JOINT_STATE, "r1")
    sub = s.subscriber(canio.KEY_STATE, mode="latest")
    assert sub.depth == 1 and sub.try_recv() is None
    assert sub.recv(0.01) is None                                      # timeout
    for k in range(5):
        pub(cs.encode(k, k, monotonic_ns(), (0.1 * k, 0.0, 0.0)))
    assert cs.decode(sub.recv(1.0)).tick == 4
    assert s.counts["overflow"] == 4
    # wake from another thread returns b"" (the runtime's watchdog wake-up)
    threading.Timer(0.05, sub.wake).start()
    assert sub.recv(None) == b""
    # close from another thread ends a blocked recv with None
    threading.Timer(0.05, s.close).start()
    assert sub.recv(None) is None
    assert sub.try_recv() is None and sub.drain() == []


def test_presence_and_stopped():
    ch = _chan()
    p = canio.CanJointBus("plant", "rp", interface="virtual", channel=ch)
    try:
        pub = p.publisher(canio.KEY_STATE)
        assert not pub.matching
        other = canio.CanJointBus("slave", "another-run", interface="virtual", channel=ch)
        s = canio.CanJointBus("slave", "rp", interface="virtual", channel=ch)
        assert _match(p, s)
        assert not other.matching()
        assert other.counts["foreign_run"] > 0
        for _ in range(50):                       # let the three-way handshake finish
            p.matching(), s.matching()
            time.sleep(0.002)
        assert p.established and s.established
        n = p.counts["heartbeats_tx"]
        for _ in range(20):
            p.matching(), s.matching()
            time.sleep(0.002)
        assert p.counts["heartbeats_tx"] == n     # no heartbeats once established
        s.close()
        for _ in range(100):
            if not pub.matching:
                break
            time.sleep(0.002)
        assert not pub.matching                   # the slave said Stopped
        other.close()
    finally:
        p.close()


def test_api_checks():
    p, s, _ = _pair()
    try:
        with pytest.raises(ValueError):
            p.publisher(canio.KEY_COMMAND)
        with pytest.raises(ValueError):
            p.subscriber(canio.KEY_STATE)
        with pytest.raises(ValueError):
            s.subscriber(canio.KEY_STATE, mode="newest")
        with pytest.raises(ValueError):
            p.publisher(canio.KEY_STATE)(b"garbage")
    finally:
        p.close()
        s.close()
    with pytest.raises(ValueError):
        canio.CanJointBus("master", "r")
    with pytest.raises(ValueError):
        canio.open_can_bus("udp_multicast", "239.0.0.1")
    with pytest.raises(ValueError):
        canio.open_can_bus("remote", "ws://10.0.0.1:1234/")
    with pytest.raises(ValueError):
        canserver.make_server(0, "x", host="0.0.0.0")
    with pytest.raises(ValueError):
        canio.CanParams(counts_per_rev=0)
    assert canio.resolve_joint_io("can") == ("socketcan" if SOCKETCAN_OK else "remote")
    assert canio.resolve_joint_io("virtual") == "virtual"


def test_params_from_scenario():
    from common import config
    sc = config.load(ROOT / "scenarios" / "paper.toml")
    prm = canio.params_from_scenario(sc)
    cpr = sc.plant.encoder_counts_per_rev
    assert prm.counts_per_rev == (cpr or 1 << 19)
    assert canio.params_from_scenario(sc, torque_lsb_nm=0.01).torque_lsb_nm == 0.01


# ---------------------------------------------------------------- bus timing

def _frame_bits_reference(can_id, data):
    """Bit by bit, straight from the CAN rules (slow)."""
    bits = [0] + [(can_id >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0]
    bits += [(len(data) >> (3 - i)) & 1 for i in range(4)]
    bits += [(b >> (7 - i)) & 1 for b in data for i in range(8)]
    bits += [(canio.crc15(bits) >> (14 - i)) & 1 for i in range(15)]
    out, run, last = [], 0, None
    for b in bits:
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            out.append(1 - b)
            last, run = 1 - b, 1
    return len(out) + 13


def test_frame_bits_exact_and_bounds():
    assert canio.crc15([(c >> (7 - i)) & 1 for c in b"123456789" for i in range(8)]) == 0x059E
    assert canio.frame_bits_bounds(8) == (111, 135)
    assert canio.frame_bits_bounds(0) == (47, 55)
    rng = random.Random(2)
    cases = [(0, bytes(8)), (0x7FF, b"\xff" * 8), (0x181, b"\x0f" * 8), (0x201, b"")]
    cases += [(rng.randrange(0x800), bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
              for _ in range(300)]
    for fid, data in cases:
        n = canio.frame_bits(fid, data)
        assert n == _frame_bits_reference(fid, data)
        lo, hi = canio.frame_bits_bounds(len(data))
        assert lo <= n <= hi


def test_bus_load_paper_scenario():
    fast = canio.bus_load(4, 1e-3, 1_000_000)
    slow = canio.bus_load(4, 1e-3, 500_000)
    assert fast["frames_per_s"] == 4000
    assert fast["load"] == pytest.approx({"best": 0.444, "worst": 0.540})
    assert slow["load"] == pytest.approx({"best": 0.888, "worst": 1.080})
    assert fast["tick_wire_time_us"] == pytest.approx({"best": 444.0, "worst": 540.0})


def test_emulated_frame_time_delays_delivery_by_the_wire_time():
    prm = canio.CanParams(emulate_frame_time=True, bitrate_bps=125_000)
    p, s, _ = _pair(params=prm)
    try:
        assert _match(p, s)
        pub, sub = p.publisher(canio.KEY_STATE), s.subscriber(canio.KEY_STATE)
        cs = schema.Codec(schema.JOINT_STATE, "r1")
        t = monotonic_ns() + 10_000_000_000             # a send time in the future: not yet ready
        pub(cs.encode(0, 0, t, (0.3, 0.4, 0.0)))
        assert sub.try_recv() is None                   # frames arrived, the wire is still busy
        ready, tick, _ = sub._q[0]
        bits = [canio.frame_bits(fid, p.io.encode("status", j, v, 0, 0)[0])
                for j, (fid, v) in enumerate(zip(p.io.status.ids, (0.3, 0.4)))]
        # the two frames of the tick back to back on a 125 kbit/s wire: 8 us per bit
        assert tick == 0 and ready - t == int(bits[0] * 8000.0) + int(bits[1] * 8000.0)
        # the plant's own frames occupy its model of the wire: a command sent at the same
        # time queues behind the two status frames and its own two frames
        cc = schema.Codec(schema.JOINT_COMMAND, "r1")
        s.publisher(canio.KEY_COMMAND)(cc.encode(0, 0, t, (1.0, 2.0)))
        psub = p.subscriber(canio.KEY_COMMAND)
        assert psub.try_recv() is None
        cbits = [canio.frame_bits(fid, s.io.encode("command", j, v, 0, 0)[0])
                 for j, (fid, v) in enumerate(zip(s.io.command.ids, (1.0, 2.0)))]
        assert psub._q[0][0] - t == sum(int(b * 8000.0) for b in bits + cbits)
    finally:
        p.close()
        s.close()


# ---------------------------------------------------------------- the remote stand-in

def _listening_addresses(port):
    out = set()
    for path in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(path).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            f = ln.split()
            addr, st = f[1], f[3]
            if st == "0A" and int(addr.rsplit(":", 1)[1], 16) == port:
                out.add(addr.rsplit(":", 1)[0])
    return out


def test_remote_server_subprocess_two_client_processes():
    """Server process on a free loopback port; the slave side runs in a second process
    (echo: every state tick comes back as a command tick), this process is the plant."""
    run = f"rt{os.getpid()}"
    srv, url = canserver.start_server_process(0, f"teleop-{run}")
    echo = None
    p = None
    try:
        port = int(url.rsplit(":", 1)[1].strip("/"))
        assert _listening_addresses(port) == {"0100007F"}          # 127.0.0.1 only
        n = 100
        echo = subprocess.Popen([sys.executable, "-m", "harness.canserver", "_echo", "--url", url,
                                 "--run-id", run, "--ticks", str(n)], cwd=str(ROOT))
        p = canio.CanJointBus("plant", run, interface="remote", channel=url)
        pub, sub = p.publisher(canio.KEY_STATE), p.subscriber(canio.KEY_COMMAND, depth=4096)
        for _ in range(3000):
            if pub.matching:
                break
            time.sleep(0.005)
        assert pub.matching
        cs, cc = schema.Codec(schema.JOINT_STATE, run), schema.Codec(schema.JOINT_COMMAND, run)
        for k in range(n):
            q = (0.25 + 0.001 * k, -1.5, 0.0)
            t_send = monotonic_ns()
            pub(cs.encode(k, k, t_send, q))
            d = cc.decode(sub.recv(10.0))
            assert d.tick == k and d.send_ns == t_send              # timestamps preserved
            qq = p.io.quantise_state(q)                             # echo: tau = 1e-3 * q(quantised)
            assert d.values == p.io.quantise_command(tuple(1e-3 * v for v in qq))
        assert echo.wait(20) == 0
        assert all(p.counts[r] == 0 for r in canio.REASONS)
        # the server goes away: a blocked recv ends with None, the bus says why
        canserver.stop_process(srv)
        assert sub.recv(10.0) is None and p.broken
    finally:
        if p is not None:
            p.close()
        if echo is not None and echo.poll() is None:
            canserver.stop_process(echo)
        canserver.stop_process(srv)
    assert srv.returncode is not None


def _sched_of_threads(pid: int) -> set:
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):
            out.add((os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority))
    return out


@pytest.mark.skipif(not hasattr(os, "SCHED_FIFO") or not os.path.isdir("/proc/self/task"),
                    reason="needs Linux scheduling policies")
def test_remote_server_relays_at_real_time_priority_in_a_real_time_run():
    """In a real-time run the nodes are SCHED_FIFO: a relay left at the default policy is
    preempted by them and every frame arrives after the tick that needs it (the slave's
    state_lost at tick 9).  The start-up gives the server the run's --rt (lock-step: off),
    and the relay threads made for each client inherit it."""
    from argparse import Namespace
    from common import rtclock
    from harness.startall import can_server_policy
    assert can_server_policy(Namespace(mode="realtime", rt="auto", sched_fifo=0)) == ("auto", None)
    assert can_server_policy(Namespace(mode="realtime", rt="off", sched_fifo=0)) == ("off", None)
    assert can_server_policy(Namespace(mode="realtime", rt="auto", sched_fifo=60)) == ("auto", 60)
    assert can_server_policy(Namespace(mode="lockstep", rt="auto", sched_fifo=60)) == ("off", None)
    permitted, why = rtclock.rt_permission()
    run = f"rtp{os.getpid()}"
    for rt in ("off", "auto"):
        srv, url = canserver.start_server_process(0, f"teleop-{run}-{rt}", rt=rt)
        b = None
        try:
            b = canio.CanJointBus("plant", run, interface="remote", channel=url)
            b.matching()                       # the server now has the relay threads of b
            # no Nagle on our end (python-can-remote's server sets TCP_NODELAY on its own)
            assert b.can.socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
            time.sleep(0.2)
            pols = _sched_of_threads(srv.pid)
            if rt == "auto" and permitted:
                assert pols == {(os.SCHED_FIFO, rtclock.RT_PRIORITY["can_server"])}, pols
            else:
                assert pols == {(os.SCHED_OTHER, 0)}, (pols, why)
        finally:
            if b is not None:
                b.close()
            canserver.stop_process(srv)


def test_remote_server_thread_two_client_objects():
    server, thread, url = canserver.start_server_thread(0, _chan())
    p = s = None
    try:
        p = canio.CanJointBus("plant", "rt2", interface="remote", channel=url)
        s = canio.CanJointBus("slave", "rt2", interface="remote", channel=url)
        assert _match(p, s)
        pub, sub = p.publisher(canio.KEY_STATE), s.subscriber(canio.KEY_STATE)
        cs = schema.Codec(schema.JOINT_STATE, "rt2")
        pub(cs.encode(0, 0, monotonic_ns(), (0.123456, -0.654321, 0.0)))
        d = cs.decode(sub.recv(10.0))
        assert d.tick == 0 and d.values == p.io.quantise_state((0.123456, -0.654321, 0.0))
    finally:
        for b in (p, s):
            if b is not None:
                b.close()
        server.shutdown()
        server.server_close()
        thread.join(5)


# ---------------------------------------------------------------- SocketCAN

# Run on this machine's vcan0 when it is usable, else inside the vcan guest
# (scripts/vcan_guest.sh), else skipped with the reason: tests/_vcan.py.


def _raw_vcan():
    return can.Bus(interface="socketcan", channel="vcan0")


def _recv_id(bus, fid, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = bus.recv(0.2)
        if m is not None and m.arbitration_id == fid:
            return m
    return None


@socketcan
def test_socketcan_dbc_frames_round_trip_through_the_kernel():
    """Every DBC frame type encoded, sent on vcan0 by one socket, received by another through
    the kernel's CAN stack and decoded equals the original (quantised) values."""
    io = canio.JointIo()
    tx, rx = _raw_vcan(), _raw_vcan()
    try:
        rng = random.Random(7)
        for k in range(20):
            for kind in ("status", "command"):
                for j, fid in enumerate(io.kind(kind).ids):
                    v = rng.uniform(-3, 3) if kind == "status" else rng.uniform(-120, 120)
                    data, sat = io.encode(kind, j, v, 65530 + k, 250 + k, state=k % 2)
                    tx.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
                    m = _recv_id(rx, fid)
                    assert m is not None and bytes(m.data) == data and m.dlc == 8
                    assert not (m.is_extended_id or m.is_error_frame or m.is_remote_frame)
                    k2, j2, dec, lo, ctr = io.decode(m.arbitration_id, m.data)
                    assert (k2, j2, lo, ctr) == (kind, j, (65530 + k) & 0xFFFF, (250 + k) & 0xFF)
                    assert dec == io.quantise(kind, [v, v])[j]
                    assert sat == (abs(v) > 100.0)
                    if kind == "status":
                        assert io.decode_state(fid, m.data) == k % 2
            for msg in io.hb_drives + [io.hb_ctrl]:
                data = io.encode_heartbeat(msg, k % 4, 0xDEADBEEF - k, k)
                tx.send(can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False))
                m = _recv_id(rx, msg.frame_id)
                assert m is not None and bytes(m.data) == data
                d = msg.decode(bytes(m.data), decode_choices=False, scaling=False)
                assert (d["State"], d["RunTag"], d["Counter"]) == (k % 4, 0xDEADBEEF - k, k)
    finally:
        tx.shutdown()
        rx.shutdown()


@contextlib.contextmanager
def _vcan_joint_buses(run):
    """Plant and slave joint buses on vcan0, matched: (p, s, state pub, state sub, command
    pub, command sub, state codec, command codec); closed at the end."""
    p = canio.CanJointBus("plant", run, interface="socketcan", channel="vcan0")
    s = canio.CanJointBus("slave", run, interface="socketcan", channel="vcan0")
    try:
        assert _match(p, s)
        yield (p, s, p.publisher(canio.KEY_STATE), s.subscriber(canio.KEY_STATE, depth=4096),
               s.publisher(canio.KEY_COMMAND), p.subscriber(canio.KEY_COMMAND, depth=4096),
               schema.Codec(schema.JOINT_STATE, run), schema.Codec(schema.JOINT_COMMAND, run))
    finally:
        p.close()
        s.close()


@socketcan
def test_socketcan_vcan0_round_trip():
    """The joint buses of plant and slave over vcan0: presence handshake, then both directions
    delivered as the quantised originals (saturated commands clamped), nothing rejected."""
    with _vcan_joint_buses(f"sc{os.getpid()}") as (p, s, pub, sub, cpub, csub, cs, cc):
        for k in range(50):
            q = (0.01 * k, -0.02 * k, float(k % 2))
            t_send = monotonic_ns()
            pub(cs.encode(k, k, t_send, q))
            d = cs.decode(sub.recv(5.0))
            assert d.tick == k and d.values == p.io.quantise_state(q)
            tau = (5.0 * k - 120.0, -0.5 * k)
            cpub(cc.encode(k, k, t_send, tau))
            e = cc.decode(csub.recv(5.0))
            assert e.tick == k and e.values == p.io.quantise_command(tau)
    assert s.counts["saturated"] > 0 and p.counts["delivered"] == s.counts["delivered"] == 50
    for b in (p, s):
        assert all(b.counts[r] == 0 for r in canio.REASONS), b.counts


@socketcan
def test_socketcan_rejects_malformed_and_error_frames():
    """Through the kernel as on the other buses: unknown, extended, remote and short frames,
    error frames, a counter jump, an out-of-range value and another run's heartbeat are
    counted by reason and never delivered; good frames after them are."""
    run = f"sc2{os.getpid()}"
    s = canio.CanJointBus("slave", run, interface="socketcan", channel="vcan0", presence=False)
    sub = s.subscriber(canio.KEY_STATE, depth=4096)
    cs = schema.Codec(schema.JOINT_STATE, run)
    io = s.io
    ids = io.status.ids
    raw = _raw_vcan()

    def send(fid, data=bytes(8), **kw):
        raw.send(can.Message(arbitration_id=fid, data=data, is_extended_id=kw.pop("ext", False), **kw))

    def settle(reason, n):
        for _ in range(400):
            s.matching()
            if s.counts[reason] >= n:
                break
            time.sleep(0.005)
        return s.counts[reason]

    def good(k, ctrs, q=0.5):
        for j in (0, 1):
            send(ids[j], io.encode("status", j, q, k, ctrs[j])[0])

    try:
        good(0, (0, 0))
        assert [cs.decode(sub.recv(5.0)).tick] == [0]
        send(0x123)                                                   # unknown id
        send(0x181, ext=True)                                         # extended id
        send(ids[0], b"", is_remote_frame=True, dlc=8)                # remote frame
        assert settle("unknown_id", 3) == 3
        send(ids[0], io.encode("status", 0, 0.5, 1, 1)[0][:7])        # wrong length
        assert settle("length", 1) == 1
        send(0x20000080, bytes(8), is_error_frame=True, ext=True)     # error frame (bus-off class)
        assert settle("error_frame", 1) == 1
        good(1, (5, 1))                                               # counter jump (expects 1)
        assert settle("counter", 1) == 1
        big = int(io.status.signals[0].maximum / io.status.signals[0].scale) + 10
        send(ids[0], io.encode_raw("status", 0, big, 2, 6))           # beyond the DBC range
        assert settle("range", 1) == 1
        send(0x701, io.encode_heartbeat(io.hb_drives[0], 0, 12345, 0))   # another run
        assert settle("foreign_run", 1) == 1
        assert sub.try_recv() is None
        good(3, (7, 2), q=1.0)
        d = cs.decode(sub.recv(5.0))
        assert d.tick == 3 and d.values == io.quantise_state((1.0, 1.0, 0.0))
        assert s.counts["delivered"] == 2
    finally:
        raw.shutdown()
        s.close()


def _vcan_counters():
    """The kernel's own counters of vcan0 (`ip -s link show vcan0`)."""
    import json
    r = subprocess.run(["ip", "-j", "-s", "link", "show", "vcan0"], capture_output=True, text=True,
                       timeout=30, check=True)
    st = json.loads(r.stdout)[0]["stats64"]
    return {d: (st[d]["packets"], st[d]["bytes"]) for d in ("tx", "rx")}


@socketcan
def test_socketcan_bus_load_agrees_with_the_kernel_counters():
    """A lock-step exchange of 100 ticks over vcan0: the frames and bytes the kernel counted
    are the project's (4 data frames a tick + heartbeats, 8 bytes each), and the bus load
    computed from the kernel's counts is the project's bus-load figure."""
    ticks, period = 100, 1e-3
    before = _vcan_counters()
    with _vcan_joint_buses(f"sc3{os.getpid()}") as (p, s, pub, sub, cpub, csub, cs, cc):
        for k in range(ticks):
            pub(cs.encode(k, k, monotonic_ns(), (0.001 * k, -0.5, 0.0)))
            assert cs.decode(sub.recv(5.0)).tick == k
            cpub(cc.encode(k, k, monotonic_ns(), (0.1, -0.1)))
            assert cc.decode(csub.recv(5.0)).tick == k
    after = _vcan_counters()
    frames = sum(b.counts["tx_frames"] for b in (p, s))
    hb = sum(b.counts["heartbeats_tx"] for b in (p, s))
    assert frames - hb == 4 * ticks
    tx = [a - b for a, b in zip(after["tx"], before["tx"])]
    rx = [a - b for a, b in zip(after["rx"], before["rx"])]
    if _vcan.INSIDE:                               # the guest's vcan0 carries nothing else
        assert tx[0] == frames and rx == tx, (tx, rx, frames)
    else:
        assert tx[0] >= frames
    assert tx[1] == 8 * tx[0]                      # every frame carries 8 bytes
    mine = p.bus_load(period)
    k_frames = (tx[0] if _vcan.INSIDE else frames) - hb        # data frames the kernel carried
    kernel = canio.bus_load(k_frames / ticks, period, p.params.bitrate_bps, dlc=tx[1] // tx[0])
    assert kernel["frames_per_s"] == mine["frames_per_s"] == 4000
    assert kernel["load"]["best"] == mine["load"]["best"] and kernel["load"]["worst"] == mine["load"]["worst"]
    lo, hi = canio.frame_bits_bounds(8)
    assert lo <= mine["bits_per_frame"]["given"] <= hi


@_vcan.socketcan_heavy
def test_socketcan_three_process_lockstep_equals_quantised_reference(tmp_path):
    """`teleop start --joint-io socketcan` in lock-step (three processes, the joint I/O over
    vcan0 through the kernel) equals the in-process reference with the same quantisation
    (`teleop sim --joint-io can`), bit for bit; nothing rejected."""
    import json

    from common import config as _config
    from harness import sim as _sim
    from harness.compare import diff_runs
    paper = ROOT / "scenarios" / "paper.toml"
    ticks = 200
    out = tmp_path / "socketcan"
    cmd = [sys.executable, "-m", "harness.cli", "start", "--mode", "lockstep", "--joint-io", "socketcan",
           "--ticks", str(ticks), "--out", str(out), "--no-figures", "--no-rerun", "--scenario", str(paper)]
    env = dict(os.environ)
    if _vcan.INSIDE:
        # the emulated CPU: generous start-up bounds, and the in-loop recorder (the ring
        # recorder's writer processes do not start within their fixed 30 s there)
        cmd += ["--peer-timeout", "600", "--join-timeout", "600"]
        env["TELEOP_RECORDER"] = "inline"
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1500, start_new_session=True, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    _sim.run_reference(_config.load(paper), tmp_path / "ref", progress=False, ticks=ticks, joint_io="can")
    d, n, _ = diff_runs(tmp_path / "ref", out)
    assert n == ticks and all(v == 0.0 for v in d.values()), {k: v for k, v in d.items() if v}
    for name in ("plant", "slave"):
        stats = json.loads((out / f"can_{name}.json").read_text())
        assert stats["interface"] == "socketcan", stats["interface"]
        assert all(stats["counts"][k] == 0 for k in canio.REASONS), stats["counts"]


def test_vcan_guest_script_says_why_it_cannot(tmp_path):
    """Where the guest cannot be set up (here: no QEMU and no installing), the script exits 3
    with one line saying why: the SocketCAN tests are then skipped with that reason."""
    env = dict(os.environ, VCAN_GUEST_CACHE=str(tmp_path / "cache"), VCAN_GUEST_NO_INSTALL="1",
               VCAN_GUEST_QEMU="no-such-qemu-system")
    r = subprocess.run(["bash", str(_vcan.SCRIPT), "--", "true"], capture_output=True, text=True,
                       timeout=60, env=env, stdin=subprocess.DEVNULL)
    why = [ln for ln in r.stderr.splitlines() if ln.startswith("vcan_guest: cannot set up the guest:")]
    assert r.returncode == 3 and len(why) == 1 and "qemu-system-x86" in why[0], r.stderr


def test_setup_vcan_script_reports():
    r = subprocess.run(["bash", str(ROOT / "scripts" / "setup_vcan.sh"), "--check"],
                       capture_output=True, text=True, timeout=20)
    text = r.stdout + r.stderr
    if SOCKETCAN_OK:
        assert r.returncode == 0 and "vcan0" in text
    else:
        assert r.returncode != 0 and "vcan0" in text


def test_three_process_lockstep_over_the_remote_stand_in_equals_quantised_reference(tmp_path):
    """`teleop start --joint-io can` (here: the python-can-remote stand-in, no SocketCAN)
    in lock-step equals the in-process reference run with the same quantisation, bit for
    bit; every joint I/O message crossed the CAN frames (nothing rejected)."""
    import json
    import subprocess
    import sys
    from pathlib import Path as _P

    from common import config as _config
    from harness import sim as _sim
    from harness.compare import diff_runs
    paper = _P(__file__).resolve().parent.parent / "scenarios" / "paper.toml"
    ticks = 400           # every tick's joint I/O is compared: the frames, not the run's length
    out = tmp_path / "can"
    r = subprocess.run([sys.executable, "-m", "harness.cli", "start", "--mode", "lockstep", "--joint-io", "can",
                        "--ticks", str(ticks), "--out", str(out), "--no-figures", "--no-rerun",
                        "--scenario", str(paper)],
                       capture_output=True, text=True, timeout=240, start_new_session=True)
    assert r.returncode == 0, r.stderr[-2000:]
    _sim.run_reference(_config.load(paper), tmp_path / "ref", progress=False, ticks=ticks, joint_io="can")
    d, n, _ = diff_runs(tmp_path / "ref", out)
    assert n == ticks and all(v == 0.0 for v in d.values()), {k: v for k, v in d.items() if v}
    _sim.run_reference(_config.load(paper), tmp_path / "ref0", progress=False, ticks=ticks)
    d0, _, _ = diff_runs(tmp_path / "ref0", out)
    assert d0["q_meas_rad_0"] > 0.0, "the CAN encoding quantised the joint positions"
    for name in ("plant", "slave"):
        stats = json.loads((out / f"can_{name}.json").read_text())
        assert stats, name
        meta = json.loads((out / f"meta_{name}.json").read_text())
        assert all(not i["rejected"] for i in meta["timing"]["inputs"].values())


def test_in_process_run_over_the_virtual_bus_equals_quantised_reference(tmp_path):
    """The reference run with every joint I/O message encoded into the DBC's frames, sent on
    python-can's in-process virtual bus and decoded (`teleop sim --joint-io virtual`) equals
    the run that only applies the encoding's quantisation, bit for bit."""
    from pathlib import Path as _P

    from common import config as _config
    from harness import sim as _sim
    from harness.compare import diff_runs
    sc = _config.load(_P(__file__).resolve().parent.parent / "scenarios" / "paper.toml")
    _sim.run_reference(sc, tmp_path / "virtual", progress=False, ticks=600, joint_io="virtual")
    _sim.run_reference(sc, tmp_path / "quant", progress=False, ticks=600, joint_io="can")
    d, n, _ = diff_runs(tmp_path / "quant", tmp_path / "virtual")
    assert n == 600 and all(v == 0.0 for v in d.values())
