"""CAN joint I/O: the slave <-> plant link carried as DBC-defined CAN frames (python-can).

The joint I/O of a real slave robot is a field bus; here the links ``joint_state`` (plant ->
slave, key ``plant/joint_state``) and ``joint_command`` (slave -> plant, key
``slave/joint_command``) can run over CAN instead of Zenoh.  :class:`CanJointBus` is the
``bus_like`` object ``common.runtime.ProcessRunner`` takes in ``link_buses``: its
publisher turns one schema message (``common.schema`` bytes) into the frames of one tick, its
subscriber assembles the frames of a tick back into a schema message, so the runtime decodes
it unchanged.

Frames (``common/joint_io.dbc``; see docs/can.md)
-------------------------------------------------
* ``Status_Jn``  0x180 + node (drive -> controller): ``Position`` int32 = encoder counts,
  scale 2 pi / counts_per_rev [rad]; ``Tick`` u16; ``Counter`` u8; ``DriveState`` u8 (0 operational, 1 safe state: the plant_safe flag of the joint state).
* ``Command_Jn`` 0x200 + node (controller -> drive): ``Torque`` int32, scale = torque LSB
  [Nm]; ``Tick`` u16; ``Counter`` u8; ``Reserved`` u8.
* ``Heartbeat_*`` 0x700 + node: presence during start-up only (``State``, ``RunTag``).
  Node ids: drives 1, 2 (joints 0, 1; attribute ``NodeId``), controller 127.

Decisions
---------
* **Tick**: no per-tick SYNC frame.  Every data frame carries the low 16 bits of the tick;
  the receiver unwraps them against the newest tick it has seen (unambiguous while a gap is
  shorter than 32768 ticks = 32.8 s at 1 kHz, longer than any peer timeout).  This keeps the
  paper scenario at 4 frames per tick (2 status + 2 command) instead of 6.
* **Counter**: an alive counter per identifier (+1 per frame, mod 256), independent of the
  tick.  A frame whose counter is not the expected one is counted (``counter``) and not
  applied; the expectation then re-synchronises on it, so one lost frame costs that tick
  and the next one of that joint.
* **Scale and range** come from the DBC, patched in memory (:func:`load_database`) from the
  parameters: ``Position`` scale = 2 pi / counts_per_rev, range +-min(q_max_rad, int32
  limit); ``Torque`` scale = torque LSB, range +-torque_max_nm.  The range ends are snapped
  to exactly representable values (a multiple of the scale inside the range), so that
  saturation yields exactly the DBC minimum / maximum and a saturated frame is never
  rejected by the receiver.  Quantisation = cantools' own conversion (``round(v / scale)``,
  then ``raw * scale``); :meth:`JointIo.quantise` applies exactly the same to a value, for
  an in-process reference run with the same quantisation.
* **Sender time**: the frames of a tick carry the schema message's send time in
  ``can.Message.timestamp`` (monotonic seconds).  The python-can ``virtual`` bus keeps it
  with ``preserve_timestamps=True``, and so does the remote server started here; so
  ``send_ns`` of the delivered message is the sender's publish time and the runtime's link
  latency is end to end.  A receive timestamp on the wall clock (SocketCAN's kernel
  timestamp, or a remote server without ``preserve_timestamps``) is converted to the
  monotonic clock; then the latency is only kernel -> application.
* **Presence** (``publisher(...).matching``): nodes exchange heartbeats (searching ->
  peer seen -> established, three-way) while any of them has not confirmed the other;
  ``matching`` is True once every peer node of this run (same ``RunTag``) was heard.  No
  heartbeat is sent once both sides are established, so the run's bus load is data frames
  only.  Heartbeats are sent from the calling thread when the bus is serviced (``matching``,
  ``recv``, ``try_recv``, ``drain``): no background thread.
* **Rejections** (counted per reason in :attr:`CanJointBus.counts`, never applied):
  ``unknown_id`` (id not in the DBC, extended or remote frame), ``length`` (DLC differs
  from the DBC), ``counter`` (alive counter jump), ``range`` (value outside the DBC
  range), ``stale`` (tick older than the last delivered), ``duplicate`` (joint already
  present for that tick), ``error_frame``; per tick ``incomplete`` (a newer tick completed
  first, or the pending buffer overflowed): an incomplete tick is never delivered.
* **Bus time**: :func:`frame_bits` (exact, with CRC-15 and bit stuffing) and
  :func:`bus_load`; ``emulate_frame_time=True`` delivers a tick no earlier than the
  modelled end of its last frame on a wire of ``bitrate_bps``.  Each node models the whole
  bus: the frames it sends (at their send time) and the frames it receives (at the
  sender's time stamp) queue first come, first served behind each other (arbitration by
  identifier is not modelled), so a saturated bus shows up as growing latency.  The model
  only delays: when the real transport is slower than the modelled wire, the real latency
  stands.

Interfaces: ``virtual`` (python-can, one process), ``socketcan`` (``vcan0``), ``remote``
(python-can-remote: :func:`serve` hosts a virtual bus on 127.0.0.1:PORT, clients
``can.Bus(interface='remote', channel='ws://127.0.0.1:PORT/')``).  Never ``udp_multicast``.

The remote stand-in's server and the command line (serve, rtt, load) are in
``harness.canserver``.
"""
from __future__ import annotations

import math
import os
import socket
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import can
import cantools

from . import schema
from .rtclock import monotonic_ns, sleep_until_ns

__all__ = [
    "DBC_PATH", "KEY_STATE", "KEY_COMMAND", "REASONS", "JOINT_IO_CHOICES",
    "CanParams", "params_from_scenario", "load_database", "JointIo", "FrameError",
    "crc15", "frame_bits", "frame_bits_bounds", "bus_load",
    "CanJointBus", "CanPublication", "CanSubscription",
    "socketcan_available", "resolve_joint_io", "open_can_bus", "open_joint_bus",
]

DBC_PATH = Path(__file__).with_name("joint_io.dbc")
KEY_STATE = "plant/joint_state"          # == common.nodes.LINKS["joint_state"][0]
KEY_COMMAND = "slave/joint_command"      # == common.nodes.LINKS["joint_command"][0]
#: frame-level rejection reasons, then the tick-level one
REASONS = ("unknown_id", "length", "counter", "range", "stale", "duplicate", "error_frame",
           "incomplete")
JOINT_IO_CHOICES = ("zenoh", "can", "socketcan", "remote", "virtual")

ST_SEARCHING, ST_SEEN, ST_ESTABLISHED, ST_STOPPED = 0, 1, 2, 3
_SLICE_S = 0.02          # a blocked recv re-checks ``closed`` / ``wake`` this often
_MAX_PENDING = 64        # ticks being assembled at once
_MAX_BATCH = 1 << 16     # frames processed per service call at most (a flood cannot pin us)
_BITS_SAMPLE = 16        # exact frame length of every 16th sent frame (stats)


# =========================================================================== parameters

@dataclass(frozen=True)
class CanParams:
    """Encoding and bus parameters (the scenario's ``[can]`` table, see docs/can.md)."""

    counts_per_rev: int = 1 << 19        # encoder counts per revolution (Position scale)
    torque_lsb_nm: float = 1e-3          # Torque scale
    torque_max_nm: float = 100.0         # Torque range +-; saturated by the sender
    q_max_rad: float = 1000.0            # Position range +- (capped by int32 counts)
    bitrate_bps: int = 1_000_000
    emulate_frame_time: bool = False
    heartbeat_s: float = 0.02            # start-up presence heartbeat period

    def __post_init__(self):
        if int(self.counts_per_rev) < 1:
            raise ValueError(f"can.counts_per_rev must be >= 1, got {self.counts_per_rev}")
        for name in ("torque_lsb_nm", "torque_max_nm", "q_max_rad", "heartbeat_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"can.{name} must be a positive number, got {v!r}")
        if int(self.bitrate_bps) <= 0:
            raise ValueError(f"can.bitrate_bps must be > 0, got {self.bitrate_bps}")


def params_from_scenario(sc, **overrides) -> CanParams:
    """CanParams from a scenario: its ``can`` table if it has one (fields of CanParams;
    ``counts_per_rev = 0`` or absent means the plant's ``encoder_counts_per_rev``, and
    2^19 when that is 0 too), then ``overrides``."""
    kw = {}
    tab = getattr(sc, "can", None)
    if tab is not None:
        src = tab if isinstance(tab, dict) else {f: getattr(tab, f) for f in
                                                 CanParams.__dataclass_fields__ if hasattr(tab, f)}
        kw.update({k: v for k, v in src.items() if k in CanParams.__dataclass_fields__})
    if not kw.get("counts_per_rev"):
        plant_cpr = getattr(getattr(sc, "plant", None), "encoder_counts_per_rev", 0) or 0
        kw["counts_per_rev"] = int(plant_cpr) or CanParams.counts_per_rev
    kw.update(overrides)
    return CanParams(**kw)


# =========================================================================== the DBC

class FrameError(ValueError):
    """A received frame that is not applied; ``reason`` is one of REASONS."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _snap_range(sig, lo: float, hi: float):
    """Set sig.minimum/maximum to the representable values closest to [lo, hi] inside it
    (also inside the raw bit width)."""
    conv = sig.conversion
    if sig.is_signed:
        rmin, rmax = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        rmin, rmax = 0, (1 << sig.length) - 1
    r_hi = min(round(hi / conv.scale), rmax)
    while conv.raw_to_scaled(r_hi) > hi:
        r_hi -= 1
    r_lo = max(round(lo / conv.scale), rmin)
    while conv.raw_to_scaled(r_lo) < lo:
        r_lo += 1
    sig.minimum, sig.maximum = conv.raw_to_scaled(r_lo), conv.raw_to_scaled(r_hi)


def load_database(params: CanParams = CanParams(), path: str | os.PathLike = DBC_PATH):
    """The joint I/O database, scale and ranges patched in memory from ``params``:
    ``Position`` scale 2 pi / counts_per_rev, range +-min(q_max_rad, int32 counts);
    ``Torque`` scale torque_lsb_nm, range +-torque_max_nm; range ends snapped to exactly
    representable values."""
    db = cantools.database.load_file(str(path), strict=True)
    q_lsb = 2.0 * math.pi / int(params.counts_per_rev)
    for m in db.messages:
        for s in m.signals:
            if s.name == "Position":
                s.scale = q_lsb
                _snap_range(s, -params.q_max_rad, params.q_max_rad)
            elif s.name == "Torque":
                s.scale = float(params.torque_lsb_nm)
                _snap_range(s, -params.torque_max_nm, params.torque_max_nm)
    db.refresh()
    return db


class _Kind:
    """One data direction of the DBC: per joint message, value signal, sender/receiver."""

    def __init__(self, name, msgs, signal):
        self.name, self.msgs, self.signal_name = name, msgs, signal
        self.signals = [m.get_signal_by_name(signal) for m in msgs]
        self.ids = [m.frame_id for m in msgs]


class JointIo:
    """The DBC layer: encode / decode / quantise joint frames with cantools."""

    def __init__(self, params: CanParams = CanParams(), path: str | os.PathLike = DBC_PATH):
        self.params = params
        self.db = db = load_database(params, path)
        nodes = {n.name: n for n in db.nodes}

        def attr(node, name):
            a = node.dbc.attributes.get(name) if node.dbc else None
            return None if a is None else a.value

        drives = sorted((n for n in db.nodes if (attr(n, "JointIndex") is not None
                                                 and attr(n, "JointIndex") >= 0)),
                        key=lambda n: attr(n, "JointIndex"))
        self.n_joints = len(drives)
        self.node_ids = {n.name: attr(n, "NodeId") for n in db.nodes}
        self.joint_nodes = [n.name for n in drives]
        by_sender = {}
        for m in db.messages:
            by_sender.setdefault(m.senders[0], []).append(m)

        def pick(prefix, senders):
            out = []
            for s in senders:
                ms = [m for m in by_sender.get(s, []) if m.name.startswith(prefix)]
                if len(ms) != 1:
                    raise ValueError(f"{path}: expected one {prefix}* message sent by {s}")
                out.append(ms[0])
            return out

        self.status = _Kind("status", pick("Status", self.joint_nodes), "Position")
        # command frames are sent by the controller, one per drive (receiver)
        cmds = sorted((m for m in by_sender.get("Controller", []) if m.name.startswith("Command")),
                      key=lambda m: self.joint_nodes.index(m.signals[0].receivers[0]))
        if len(cmds) != self.n_joints:
            raise ValueError(f"{path}: expected {self.n_joints} Command messages")
        self.command = _Kind("command", cmds, "Torque")
        self.hb_drives = pick("Heartbeat", self.joint_nodes)
        self.hb_ctrl = pick("Heartbeat", ["Controller"])[0]
        self.hb_ids = {m.frame_id: m for m in self.hb_drives + [self.hb_ctrl]}
        self.by_id = {m.frame_id: m for m in db.messages}
        self._rx_index = {}
        for kind in (self.status, self.command):
            for j, (m, s) in enumerate(zip(kind.msgs, kind.signals)):
                self._rx_index[m.frame_id] = (kind, j, m, s)
        assert "Controller" in nodes

    # ------------------------------------------------------------------ values
    def kind(self, name: str) -> _Kind:
        return {"status": self.status, "command": self.command}[name]

    def quantise(self, kind: str, values) -> tuple[float, ...]:
        """What the receiver decodes for ``values`` (saturated to the DBC range, rounded to
        the scale): the same cantools conversion as the wire path."""
        k = self.kind(kind)
        out = []
        for v, s in zip(values, k.signals):
            v = min(max(float(v), s.minimum), s.maximum)
            c = s.conversion
            out.append(c.raw_to_scaled(c.numeric_scaled_to_raw(v)))
        return tuple(out)

    def quantise_state(self, q) -> tuple[float, ...]:
        """Positions as decoded; a value after the positions (the joint-state message's
        ``plant_safe`` flag, carried as the Status frames' DriveState) passes unchanged."""
        n = self.n_joints
        return self.quantise("status", q[:n]) + tuple(float(v) for v in q[n:])

    def quantise_command(self, tau) -> tuple[float, ...]:
        return self.quantise("command", tau)

    # ------------------------------------------------------------------ frames
    def _last_byte(self, kind: str) -> str:
        return "DriveState" if kind == "status" else "Reserved"

    def encode(self, kind: str, joint: int, value: float, tick: int, counter: int,
               state: int = 0) -> tuple[bytes, bool]:
        """-> (8 data bytes, saturated?).  ``value`` is clamped to the DBC range first;
        ``state`` is the Status frames' DriveState (0 operational, 1 safe state)."""
        k = self.kind(kind)
        s = k.signals[joint]
        v = float(value)
        sat = not (s.minimum <= v <= s.maximum)
        if sat:
            v = min(max(v, s.minimum), s.maximum)
        data = k.msgs[joint].encode({k.signal_name: v, "Tick": tick & 0xFFFF,
                                     "Counter": counter & 0xFF,
                                     self._last_byte(kind): state if kind == "status" else 0},
                                    scaling=True, strict=False)
        return data, sat

    def encode_raw(self, kind: str, joint: int, raw: int, tick: int, counter: int) -> bytes:
        """A frame with a raw (unscaled, unchecked) value: for tests of the receiver."""
        k = self.kind(kind)
        return k.msgs[joint].encode({k.signal_name: int(raw), "Tick": tick & 0xFFFF,
                                     "Counter": counter & 0xFF, self._last_byte(kind): 0},
                                    scaling=False, strict=False)

    def decode(self, frame_id: int, data) -> tuple[str, int, float, int, int]:
        """A data frame -> (kind, joint, value, tick low bits, counter); FrameError if it is
        not a data frame of the DBC, has the wrong length or a value outside the range
        (the counter is checked by the receiver, which knows the expected one)."""
        ent = self._rx_index.get(frame_id)
        if ent is None:
            raise FrameError("unknown_id", f"0x{frame_id:x}")
        kind, j, m, s = ent
        if len(data) != m.length:
            raise FrameError("length", f"{m.name}: {len(data)} bytes, expected {m.length}")
        d = m.decode(bytes(data), decode_choices=False, scaling=True)
        return kind.name, j, d[kind.signal_name], d["Tick"], d["Counter"]

    def decode_state(self, frame_id: int, data) -> int:
        """DriveState of a Status frame (0 for other frames)."""
        ent = self._rx_index.get(frame_id)
        if ent is None or ent[0] is not self.status:
            return 0
        return int(ent[2].decode(bytes(data), decode_choices=False, scaling=False)["DriveState"])

    def in_range(self, kind: str, joint: int, value: float) -> bool:
        s = self.kind(kind).signals[joint]
        return s.minimum <= value <= s.maximum

    def encode_heartbeat(self, msg, state: int, run_tag: int, counter: int) -> bytes:
        return msg.encode({"State": state, "Counter": counter & 0xFF, "RunTag": run_tag,
                           "Reserved": 0}, scaling=False, strict=False)

    def describe(self) -> dict:
        def sig(s):
            return {"scale": s.scale, "minimum": s.minimum, "maximum": s.maximum,
                    "bits": s.length, "signed": s.is_signed, "unit": s.unit}
        return {
            "dbc": str(DBC_PATH), "params": asdict(self.params), "node_ids": self.node_ids,
            "status": {m.name: {"id": m.frame_id, "dlc": m.length, "Position": sig(s)}
                       for m, s in zip(self.status.msgs, self.status.signals)},
            "command": {m.name: {"id": m.frame_id, "dlc": m.length, "Torque": sig(s)}
                        for m, s in zip(self.command.msgs, self.command.signals)},
            "heartbeat": {m.name: m.frame_id for m in self.hb_ids.values()},
        }


# =========================================================================== bus time

def _crc15_table():
    t = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ 0x4599) if crc & 0x4000 else (crc << 1)
        t.append(crc & 0x7FFF)
    return t


_CRC15_TABLE = _crc15_table()


def crc15(bits) -> int:
    """CAN CRC-15 (polynomial 0x4599, init 0, no reflection) of a bit sequence, MSB first
    (for "123456789" as bytes: 0x059E)."""
    crc = 0
    for b in bits:
        nxt = int(b) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _crc15_frame(head: int, nhead: int, data: bytes) -> int:
    crc = 0
    for i in range(nhead - 1, -1, -1):          # the 19 header bits, one by one
        nxt = ((head >> i) & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    t = _CRC15_TABLE
    for byte in data:                           # then bytewise
        crc = ((crc << 8) & 0x7FFF) ^ t[((crc >> 7) ^ byte) & 0xFF]
    return crc


def frame_bits(can_id: int, data: bytes, *, rtr: bool = False) -> int:
    """Exact length in bits on the wire of a classic base-format (11-bit id) frame:
    SOF..CRC with the stuff bits the CAN rule inserts (after five equal bits, the stuff bit
    counting towards the next run), then CRC delimiter, ACK slot and delimiter, 7 EOF bits
    and the 3-bit intermission."""
    dlc = len(data)
    if not 0 <= dlc <= 8:
        raise ValueError("classic CAN frames carry 0..8 bytes")
    # SOF(0) id(11) RTR IDE(0) r0(0) DLC(4)
    head = ((can_id & 0x7FF) << 7) | ((1 if rtr else 0) << 6) | dlc
    payload = b"" if rtr else bytes(data)
    crc = _crc15_frame(head, 19, payload)
    n = 19 + 8 * len(payload) + 15
    word = (head << (8 * len(payload) + 15)) | (int.from_bytes(payload, "big") << 15) | crc
    s = format(word, f"0{n}b")
    stuffed = 0
    carry = 0
    for L in map(len, s.replace("01", "0,1").replace("10", "1,0").split(",")):
        if L + carry >= 5:
            e = L + carry
            stuffed += e // 5
            carry = 1 if e % 5 == 0 else 0
        else:
            carry = 0
    return n + stuffed + 13


def frame_bits_bounds(dlc: int = 8) -> tuple[int, int]:
    """(fewest, most) bits of a base-format data frame with ``dlc`` bytes: 47 + 8 dlc,
    plus at most floor((34 + 8 dlc - 1) / 4) stuff bits (111 and 135 for 8 bytes)."""
    n = 34 + 8 * dlc
    return n + 13, n + 13 + (n - 1) // 4


def bus_load(frames_per_tick: int, period_s: float, bitrate_bps: float, dlc: int = 8,
             bits_per_frame: float | None = None) -> dict:
    """Bus load of ``frames_per_tick`` classic frames each ``period_s`` at ``bitrate_bps``.
    Returns frames/s, bits/s and load fraction for the best and worst stuffing case (and
    for ``bits_per_frame`` if given, e.g. a measured mean), plus the frames per second the
    bus could carry at most and the time one tick's frames occupy the wire."""
    best, worst = frame_bits_bounds(dlc)
    fps = frames_per_tick / period_s
    out = {"frames_per_tick": frames_per_tick, "frames_per_s": fps, "bitrate_bps": bitrate_bps,
           "bits_per_frame": {"best": best, "worst": worst},
           "load": {"best": fps * best / bitrate_bps, "worst": fps * worst / bitrate_bps},
           "max_frames_per_s": {"best": bitrate_bps / best, "worst": bitrate_bps / worst},
           "tick_wire_time_us": {"best": frames_per_tick * best / bitrate_bps * 1e6,
                                 "worst": frames_per_tick * worst / bitrate_bps * 1e6}}
    if bits_per_frame is not None:
        out["bits_per_frame"]["given"] = bits_per_frame
        out["load"]["given"] = fps * bits_per_frame / bitrate_bps
    return out


# =========================================================================== the bus_like

class CanPublication:
    """``pub(schema_bytes)`` sends the frames of one tick; ``.matching`` as Zenoh's."""

    __slots__ = ("key", "_bus", "_kind", "_codec", "congestion")

    def __init__(self, bus: "CanJointBus", key: str, kind: str, codec, congestion: str):
        self.key, self._bus, self._kind, self._codec = key, bus, kind, codec
        self.congestion = congestion

    def __call__(self, payload: bytes) -> None:
        try:
            d = self._codec.decode(payload)
        except schema.DecodeError as e:
            raise ValueError(f"CAN {self.key}: not a valid {self._codec.t.name} message: {e}") from None
        self._bus._send_tick(self._kind, d.tick, d.send_ns, d.values, self.congestion)

    put = __call__

    @property
    def matching(self) -> bool:
        """True once every peer node of this run has been heard on the bus."""
        return self._bus.matching()

    def close(self) -> None:
        pass


class CanSubscription:
    """The ticks assembled from the frames of one direction, pulled by the caller; the
    semantics of ``common.transport.Subscription`` (fifo / latest, depth)."""

    def __init__(self, bus: "CanJointBus", key: str, mode: str, depth: int):
        self.key, self.mode, self.depth = key, mode, depth
        self._bus = bus
        self._q: deque = deque()      # (ready_ns, tick, bytes)
        self.closed = False
        self._wake: bytes | None = None

    # called by the bus with its rx lock held
    def _push(self, ready_ns: int, tick: int, raw: bytes):
        self._q.append((ready_ns, tick, raw))
        if len(self._q) > self.depth:
            self._q.popleft()
            self._bus.counts["overflow"] += 1

    def _pop_ready(self, now_ns: int):
        q = self._q
        if not q or q[0][0] > now_ns:
            return None
        if self.mode == "latest":
            item = None
            while q and q[0][0] <= now_ns:
                item = q.popleft()
            return item[2]
        return q.popleft()[2]

    def try_recv(self) -> bytes | None:
        """The next tick (fifo) or the newest one (latest), or None; never blocks."""
        if self.closed:
            return None
        self._bus._pump(0.0)
        return self._pop_ready(monotonic_ns())

    def recv(self, timeout_s: float | None) -> bytes | None:
        """The next complete tick, waiting up to ``timeout_s`` (None: until one arrives or
        the subscription / bus is closed, then None; ``b""`` after :meth:`wake`).  Blocks in
        the CAN interface (no polling) in slices of 20 ms to notice ``close()`` / ``wake()``
        from another thread."""
        if self.closed:
            return None
        deadline = None if timeout_s is None else monotonic_ns() + int(timeout_s * 1e9)
        bus = self._bus
        while True:
            now = monotonic_ns()
            raw = self._pop_ready(now)
            if raw is not None:
                return raw
            if self.closed or bus.closed or bus.broken:
                return None
            if self._wake is not None:
                raw, self._wake = self._wake, None
                return raw
            wait = int(_SLICE_S * 1e9)
            if deadline is not None:
                if now >= deadline:
                    return None
                wait = min(wait, deadline - now)
            if self._q:                       # emulated frame time: head not ready yet
                wait = min(wait, max(0, self._q[0][0] - now))
                if wait < 200_000:
                    sleep_until_ns(self._q[0][0] if deadline is None else min(self._q[0][0], deadline))
                    continue
            bus._pump(wait / 1e9)

    def drain(self) -> list[bytes]:
        """Every complete tick buffered now, oldest first (also in latest mode)."""
        if self.closed:
            return []
        self._bus._pump(0.0)
        now = monotonic_ns()
        out = []
        q = self._q
        while q and q[0][0] <= now:
            out.append(q.popleft()[2])
        return out

    def wake(self, payload: bytes = b"") -> None:
        """Make a blocked (or the next) :meth:`recv` return ``payload`` (within 20 ms): the
        runtime's watchdog wake-up, like its session-local Zenoh put of ``b""``.  Safe from
        another thread."""
        self._wake = bytes(payload)

    def close(self) -> None:
        self.closed = True


class CanJointBus:
    """The joint I/O of one process over one python-can bus.

    ``role="plant"``: the drives - publishes ``plant/joint_state`` as Status frames,
    subscribes ``slave/joint_command`` from Command frames.  ``role="slave"``: the
    controller - the reverse.  ``bus``: an open ``can.BusABC`` (not shut down by
    :meth:`close` unless ``own_bus``), or ``interface`` + ``channel`` (+ ``bus_kwargs``)
    to open one (:func:`open_can_bus`).

    ``counts`` (dict) has the rejection counts per reason (``REASONS``) and ``rx_frames``,
    ``tx_frames``, ``delivered``, ``saturated``, ``tx_dropped``, ``ignored`` (known ids this
    node does not consume), ``foreign_run`` (heartbeats of another run), ``overflow``
    (ticks dropped from a full subscription), ``bus_errors``.
    """

    def __init__(self, role: str, run_id: str, *, bus: can.BusABC | None = None,
                 interface: str = "virtual", channel: str = "teleop-joint-io",
                 params: CanParams = CanParams(), own_bus: bool | None = None,
                 presence: bool = True, first_tick: int = 0, dbc_path=DBC_PATH, **bus_kwargs):
        if role not in ("plant", "slave"):
            raise ValueError(f"role must be 'plant' or 'slave', got {role!r}")
        self.role, self.run_id, self.params = role, str(run_id), params
        self.io = io = JointIo(params, dbc_path)
        if bus is None:
            bus = open_can_bus(interface, channel, **bus_kwargs)
            own_bus = True if own_bus is None else own_bus
        self.can = bus
        self.interface = getattr(bus, "interface", None) or interface
        self.own_bus = bool(own_bus)
        self.presence = presence
        self.counts = {r: 0 for r in REASONS}
        self.counts.update(rx_frames=0, tx_frames=0, delivered=0, saturated=0, tx_dropped=0,
                           ignored=0, foreign_run=0, overflow=0, bus_errors=0, heartbeats_tx=0)
        self._bits_sampled = 0
        self._frames_sampled = 0
        self.closed = False
        self.broken = ""              # why the python-can bus failed (server gone, ...)
        self._rx_lock = threading.RLock()
        self._tx_lock = threading.Lock()
        self._wall_minus_mono = time.time() - time.monotonic()
        # directions
        plant = role == "plant"
        self._tx_kind = "status" if plant else "command"
        self._rx_kind = "command" if plant else "status"
        self._tx_key = KEY_STATE if plant else KEY_COMMAND
        self._rx_key = KEY_COMMAND if plant else KEY_STATE
        self._tx_codec = schema.Codec(schema.JOINT_STATE if plant else schema.JOINT_COMMAND, run_id)
        self._rx_codec = schema.Codec(schema.JOINT_COMMAND if plant else schema.JOINT_STATE, run_id)
        self._rx_ids = set(io.kind(self._rx_kind).ids)
        self._tx_ids = set(io.kind(self._tx_kind).ids)
        self._tx_ctr = [0] * io.n_joints
        self._rx_ctr: list[int | None] = [None] * io.n_joints
        self._pending: dict[int, dict] = {}          # tick -> {joint: value, "ts": ns, "ready": ns}
        self._ref_tick = first_tick - 1              # newest tick seen (unwrap reference)
        self._last_delivered = first_tick - 1
        self._seq = 0
        self._wire_free_ns = 0
        self._bit_ns = 1e9 / params.bitrate_bps
        self._pub: CanPublication | None = None
        self._sub: CanSubscription | None = None
        # presence
        self.run_tag = schema.run_hash(self.run_id) & 0xFFFFFFFF
        self._my_hb = io.hb_drives if plant else [io.hb_ctrl]
        self._peer_hb = {m.frame_id: None for m in ([io.hb_ctrl] if plant else io.hb_drives)}
        self._peer_confirmed = {fid: False for fid in self._peer_hb}
        self._hb_ctr = 0
        self._last_hb_ns = 0
        self._reply_due = False

    # ------------------------------------------------------------------ bus_like API
    def publisher(self, name: str, *, congestion: str = "block", priority: str = "real_time") -> CanPublication:
        if name != self._tx_key:
            raise ValueError(f"CAN joint I/O ({self.role}) publishes {self._tx_key!r}, not {name!r}")
        if congestion not in ("block", "drop"):
            raise ValueError(f"unknown congestion {congestion!r}")
        if self._pub is None:
            self._pub = CanPublication(self, name, self._tx_kind, self._tx_codec, congestion)
        return self._pub

    def subscriber(self, name: str, mode: str = "fifo", depth: int | None = None, **_ignored) -> CanSubscription:
        if name != self._rx_key:
            raise ValueError(f"CAN joint I/O ({self.role}) subscribes {self._rx_key!r}, not {name!r}")
        if mode not in ("fifo", "latest"):
            raise ValueError(f"mode must be 'fifo' or 'latest', got {mode!r}")
        depth = int(depth if depth is not None else (1024 if mode == "fifo" else 1))
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        if self._sub is None or self._sub.closed:
            self._sub = CanSubscription(self, name, mode, depth)
        return self._sub

    def matching(self) -> bool:
        """Every peer node of this run heard (and not stopped); services the bus."""
        self._pump(0.0)
        if not self.presence:
            return True
        return all(s is not None and s != ST_STOPPED for s in self._peer_hb.values())

    @property
    def established(self) -> bool:
        return self.matching() and all(self._peer_confirmed.values())

    def stats(self) -> dict:
        """Counts, bits on the wire and the implied load (for run metadata)."""
        c = dict(self.counts)
        bpf = self._bits_sampled / self._frames_sampled if self._frames_sampled else None
        return {"role": self.role, "interface": str(self.interface),
                "channel": str(getattr(self.can, "channel_info", "")), "counts": c,
                "broken": self.broken or None,
                "tx_bits_per_frame_mean": bpf, "tx_frames_sampled": self._frames_sampled,
                "params": asdict(self.params), "encoding": self.io.describe()}

    def bus_load(self, period_s: float) -> dict:
        """:func:`bus_load` of this joint I/O (2 frames per joint per tick) at the
        configured bitrate, with the measured mean frame length when there is one."""
        bpf = self._bits_sampled / self._frames_sampled if self._frames_sampled else None
        return bus_load(2 * self.io.n_joints, period_s, self.params.bitrate_bps,
                        bits_per_frame=bpf)

    def close(self) -> None:
        """Close the subscription (wakes a blocked recv within 20 ms), send a Stopped
        heartbeat and shut the python-can bus down if this object opened it.  Safe from
        another thread (e.g. the runtime's watchdog); idempotent."""
        if self.closed:
            return
        self.closed = True
        if self._sub is not None:
            self._sub.close()
        with self._rx_lock:
            try:
                if self.presence:
                    self._send_heartbeat(ST_STOPPED)
            except Exception:
                pass
            if self.own_bus:
                try:
                    self.can.shutdown()
                except Exception:
                    # e.g. the remote server is gone: mark the bus shut down anyway, so that
                    # python-can's __del__ does not try again
                    try:
                        can.BusABC.shutdown(self.can)
                    except Exception:
                        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ transmit
    def _send(self, msg: can.Message, congestion: str) -> bool:
        with self._tx_lock:
            deadline = time.monotonic() + 1.0
            while True:
                try:
                    self.can.send(msg, timeout=0.1 if congestion == "block" else 0.0)
                    break
                except can.CanOperationError:
                    if congestion == "drop" or time.monotonic() > deadline:
                        self.counts["tx_dropped"] += 1
                        return False
                    time.sleep(0.0005)
            n = self.counts["tx_frames"]
            self.counts["tx_frames"] = n + 1
            if n % _BITS_SAMPLE == 0:      # exact bits of every 16th frame (it costs ~10 us)
                self._bits_sampled += frame_bits(msg.arbitration_id, msg.data)
                self._frames_sampled += 1
            return True

    def _send_tick(self, kind: str, tick: int, send_ns: int, values, congestion: str):
        if self.closed:
            raise ValueError("CAN joint I/O is closed")
        io = self.io
        n = io.n_joints
        state = 0
        if kind == "status" and len(values) == n + 1:     # joint state + plant_safe flag
            state = 1 if values[n] > 0.5 else 0
            values = values[:n]
        if len(values) != n:
            raise ValueError(f"{len(values)} values for {n} joints")
        ts = send_ns / 1e9
        ids = io.kind(kind).ids
        for j, v in enumerate(values):
            data, sat = io.encode(kind, j, v, tick, self._tx_ctr[j], state)
            self._tx_ctr[j] = (self._tx_ctr[j] + 1) & 0xFF
            if sat:
                self.counts["saturated"] += 1
            self._send(can.Message(arbitration_id=ids[j], data=data, is_extended_id=False,
                                   timestamp=ts, check=False), congestion)
            if self.params.emulate_frame_time:
                self._on_wire(send_ns, ids[j], data)

    def _on_wire(self, t_ns: int, fid: int, data) -> int:
        """Bus model: the frame starts when it was sent and the wire is free; -> its end."""
        start = t_ns if t_ns > self._wire_free_ns else self._wire_free_ns
        self._wire_free_ns = end = start + int(frame_bits(fid, bytes(data[:8])) * self._bit_ns)
        return end

    def _send_heartbeat(self, state: int):
        now = monotonic_ns()
        for m in self._my_hb:
            data = self.io.encode_heartbeat(m, state, self.run_tag, self._hb_ctr)
            self._send(can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False,
                                   timestamp=now / 1e9, check=False), "drop")
            self.counts["heartbeats_tx"] += 1
        self._hb_ctr = (self._hb_ctr + 1) & 0xFF
        self._last_hb_ns = now

    def _my_state(self) -> int:
        seen = all(s is not None and s != ST_STOPPED for s in self._peer_hb.values())
        if not seen:
            return ST_SEARCHING
        return ST_ESTABLISHED if all(self._peer_confirmed.values()) else ST_SEEN

    def _service_presence(self):
        if not self.presence or self.closed:
            return
        st = self._my_state()
        now = monotonic_ns()
        period = int(self.params.heartbeat_s * 1e9)
        if (st != ST_ESTABLISHED and now - self._last_hb_ns >= period) or \
                (self._reply_due and now - self._last_hb_ns >= period // 10):
            self._reply_due = False
            self._send_heartbeat(st)

    # ------------------------------------------------------------------ receive
    def _pump(self, timeout_s: float) -> bool:
        """Read the frames available (waiting up to ``timeout_s`` for the first), process
        them, service the presence handshake.  False when nothing arrived."""
        got = False
        with self._rx_lock:
            if self.closed or self.broken:
                return False
            try:
                msg = self.can.recv(timeout_s)
                n = 0
                while msg is not None:
                    got = True
                    self._on_frame(msg)
                    n += 1
                    if n >= _MAX_BATCH:
                        break
                    msg = self.can.recv(0.0)
            except Exception as e:
                if self.closed:
                    return False
                self.counts["bus_errors"] += 1
                if type(e).__name__ != "RemoteError":   # server-reported error: not fatal
                    self.broken = f"{type(e).__name__}: {e}"
                    if self._sub is not None:
                        self._sub.close()
                    return False
            self._service_presence()
        return got

    def _msg_ns(self, msg) -> int:
        ts = msg.timestamp or 0.0
        if ts > 1e9:        # wall clock (kernel or non-preserving server): -> monotonic
            ts -= self._wall_minus_mono
        return int(round(ts * 1e9))

    def _on_frame(self, msg: can.Message):
        c = self.counts
        c["rx_frames"] += 1
        if msg.is_error_frame:
            c["error_frame"] += 1
            return
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or getattr(msg, "is_fd", False) or fid not in self.io.by_id:
            c["unknown_id"] += 1
            return
        data = msg.data
        wire_end = 0
        if self.params.emulate_frame_time:
            wire_end = self._on_wire(self._msg_ns(msg), fid, data)
        if fid in self._peer_hb:
            self._on_heartbeat(fid, data)
            return
        if fid not in self._rx_ids:
            if fid in self.io.hb_ids or fid in self._tx_ids:
                c["ignored"] += 1
            else:
                c["unknown_id"] += 1
            return
        try:
            kind, j, value, lo, ctr = self.io.decode(fid, data)
        except FrameError as e:
            c[e.reason] += 1
            return
        except Exception:       # cantools could not decode: treat as malformed
            c["length"] += 1
            return
        exp = self._rx_ctr[j]
        self._rx_ctr[j] = (ctr + 1) & 0xFF
        if exp is not None and ctr != exp:
            c["counter"] += 1
            return
        if not self.io.in_range(kind, j, value):
            c["range"] += 1
            return
        ref = self._ref_tick
        d = ((lo - (ref & 0xFFFF) + 0x8000) & 0xFFFF) - 0x8000
        tick = ref + d
        if tick <= self._last_delivered:
            c["stale"] += 1
            return
        if tick > ref:
            self._ref_tick = tick
        t_ns = self._msg_ns(msg)
        ent = self._pending.get(tick)
        if ent is None:
            if len(self._pending) >= _MAX_PENDING:
                oldest = min(self._pending)
                del self._pending[oldest]
                c["incomplete"] += 1
            ent = self._pending[tick] = {"ts": t_ns, "ready": 0, "v": {}}
        if j in ent["v"]:
            c["duplicate"] += 1
            return
        ent["v"][j] = value
        if kind == "status" and self.io.decode_state(fid, data):
            ent["safe"] = 1.0
        ent["ts"] = min(ent["ts"], t_ns)
        if wire_end > ent["ready"]:
            ent["ready"] = wire_end
        if len(ent["v"]) == self.io.n_joints:
            self._deliver(tick, ent)

    def _deliver(self, tick: int, ent: dict):
        for t in [t for t in self._pending if t <= tick]:
            if t != tick:
                self.counts["incomplete"] += 1
            del self._pending[t]
        self._last_delivered = tick
        vals = tuple(ent["v"][j] for j in range(self.io.n_joints))
        if self._rx_kind == "status":                 # the joint state's plant_safe flag
            vals += (ent.get("safe", 0.0),)
        raw = self._rx_codec.encode(tick, self._seq, ent["ts"], vals)
        self._seq += 1
        self.counts["delivered"] += 1
        if self._sub is not None and not self._sub.closed:
            self._sub._push(ent["ready"], tick, raw)

    def _on_heartbeat(self, fid: int, data):
        m = self.io.hb_ids[fid]
        if len(data) != m.length:
            self.counts["length"] += 1
            return
        d = m.decode(bytes(data), decode_choices=False, scaling=False)
        if d["RunTag"] != self.run_tag:
            self.counts["foreign_run"] += 1
            return
        st = d["State"]
        if st > ST_STOPPED:
            self.counts["range"] += 1
            return
        self._peer_hb[fid] = st
        if st == ST_STOPPED:
            self._peer_confirmed[fid] = False
            return
        if st in (ST_SEEN, ST_ESTABLISHED):
            self._peer_confirmed[fid] = True
        if st != ST_ESTABLISHED:
            self._reply_due = True        # the peer still waits for our confirmation


# =========================================================================== opening buses

def socketcan_available(channel: str = "vcan0") -> tuple[bool, str]:
    """(True, "") if a SocketCAN raw socket can be bound to ``channel``; else (False, why)."""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as e:
        return False, f"no SocketCAN in this kernel (socket(AF_CAN): {e})"
    try:
        s.bind((channel,))
    except OSError as e:
        return False, f"CAN interface {channel!r} is not available ({e}); see scripts/setup_vcan.sh"
    finally:
        s.close()
    return True, ""


def resolve_joint_io(joint_io: str, channel: str | None = None) -> str:
    """``can`` -> ``socketcan`` if ``vcan0`` (or the SocketCAN ``channel``) exists, else
    ``remote`` (the cross-process stand-in); other choices unchanged."""
    if joint_io not in JOINT_IO_CHOICES:
        raise ValueError(f"--joint-io must be one of {JOINT_IO_CHOICES}, got {joint_io!r}")
    if joint_io != "can":
        return joint_io
    ch = channel if channel and not channel.startswith("ws") else "vcan0"
    return "socketcan" if socketcan_available(ch)[0] else "remote"


def open_can_bus(interface: str, channel: str, **kw) -> can.BusABC:
    """A python-can bus: ``virtual`` (timestamps preserved), ``socketcan``, ``remote``
    (loopback ``ws://`` URL only; TCP_NODELAY set).  ``udp_multicast`` is refused."""
    if interface == "udp_multicast":
        raise ValueError("the udp_multicast interface is not allowed (it leaves the machine)")
    if interface == "virtual":
        kw.setdefault("preserve_timestamps", True)
        kw.setdefault("receive_own_messages", False)
        return can.Bus(interface="virtual", channel=channel, **kw)
    if interface == "socketcan":
        ok, why = socketcan_available(channel)
        if not ok:
            raise ValueError(f"socketcan: {why}")
        return can.Bus(interface="socketcan", channel=channel, **kw)
    if interface == "remote":
        _check_loopback_url(channel)
        b = can.Bus(interface="remote", channel=channel, **kw)
        try:
            b.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except (AttributeError, OSError):
            pass
        return b
    raise ValueError(f"unsupported CAN interface {interface!r} (virtual, socketcan, remote)")


def open_joint_bus(joint_io: str, role: str, run_id: str, channel: str | None = None,
                   params: CanParams = CanParams(), **kw) -> CanJointBus:
    """The CanJointBus for ``--joint-io`` (``can``, ``socketcan``, ``remote``, ``virtual``)
    and ``--can-channel`` (socketcan: interface name, default vcan0; remote: ws URL,
    required; virtual: channel name, default teleop-<run_id>)."""
    kind = resolve_joint_io(joint_io, channel)
    if kind == "zenoh":
        raise ValueError("joint_io 'zenoh' does not use CAN")
    if kind == "socketcan":
        channel = channel if channel and "://" not in channel else "vcan0"
    elif kind == "remote":
        if not channel or "://" not in channel:
            raise ValueError("--joint-io remote/can needs --can-channel ws://127.0.0.1:PORT/ "
                             "(start the server with: python -m harness.canserver serve --port PORT)")
    else:
        channel = channel or f"teleop-{run_id}"
    return CanJointBus(role, run_id, interface=kind, channel=channel, params=params, **kw)


# =========================================================================== remote stand-in

def _check_loopback_url(url: str):
    from urllib.parse import urlparse
    host = urlparse(url if "://" in url else "ws://" + url).hostname or ""
    if host not in ("127.0.0.1", "localhost", "::1") and not host.startswith("127."):
        raise ValueError(f"remote CAN URL {url!r} is not loopback (use ws://127.0.0.1:PORT/)")
