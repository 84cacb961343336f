"""Every message the processes exchange, defined once, and its one encode/decode pair.

Wire format (little-endian, fixed size per message type):

    header  u16 schema version | u8 message type | u8 flags | u64 run-id hash |
            i64 tick | u32 sequence number | i64 sender's monotonic send time [ns]
    payload float64 fields, in the order listed by the message's ``fields`` (units in names)

``Codec.decode`` rejects, with a reason that the receiver counts (never applies): wrong
size, unknown schema version, wrong message type, another run's id, non-finite numbers and
values outside each field's physical range.  Control messages (hello / start / done /
status) are small JSON documents on their own keys and carry no tick.
"""
from __future__ import annotations

import functools
import hashlib
import json
import math
import struct
from typing import NamedTuple

SCHEMA_VERSION = 2
_HEADER = "<HBBQqIq"
HEADER_SIZE = struct.calcsize(_HEADER)
_isfinite = math.isfinite


class DecodeError(ValueError):
    """A rejected message; ``reason`` is one of REASONS."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


REASONS = ("size", "version", "type", "run_id", "non_finite", "range", "stale", "duplicate",
           "future")


def run_hash(run_id: str) -> int:
    return int.from_bytes(hashlib.blake2b(run_id.encode(), digest_size=8).digest(), "little")


class MessageType(NamedTuple):
    code: int
    name: str
    fields: tuple[str, ...]
    bounds: tuple[float, ...]          # |value| <= bound for each field


def _mt(code, name, spec):
    return MessageType(code, name, tuple(f for f, _ in spec), tuple(float(b) for _, b in spec))


# Physical ranges are generous: they catch garbage and unit errors, not control limits.
# plant_safe: 1.0 while the plant is in its latched safe state (brake), else 0.0 - what a
# robot reports as its mode next to the encoders (the slave freezes on it: anti-windup)
JOINT_STATE = _mt(1, "joint_state", [("q_rad_0", 1e3), ("q_rad_1", 1e3), ("plant_safe", 1.0)])
JOINT_COMMAND = _mt(2, "joint_command", [("tau_nm_0", 1e5), ("tau_nm_1", 1e5)])
MASTER_COMMAND = _mt(3, "master_command", [("x_m_m_0", 100.0), ("x_m_m_1", 100.0),
                                           ("xd_m_m_s_0", 1e3), ("xd_m_m_s_1", 1e3),
                                           ("lambda_sd_n", 1e5)])
SLAVE_FEEDBACK = _mt(4, "slave_feedback", [("lambda_hat_n", 1e6), ("jhat_0", 1.0 + 1e-9),
                                           ("jhat_1", 1.0 + 1e-9), ("x_s_m_0", 100.0),
                                           ("x_s_m_1", 100.0), ("xd_s_m_s_0", 1e3),
                                           ("xd_s_m_s_1", 1e3), ("slave_safe", 1.0)])
# slave_safe: 1.0 while the slave is frozen in its safe state (plant braked, joint state lost,
# protective stop): the values are its last ones, and the master stops rendering force


class MasterCommand(NamedTuple):
    """master -> slave (wire: MASTER_COMMAND, fields x_m_m_*, xd_m_m_s_*, lambda_sd_n)."""
    x_m: tuple[float, float]   # master tip position [m] (the slave's desired position)
    xd_m: tuple[float, float]  # master tip velocity [m/s]
    lambda_sd: float           # desired contact force [N]

    def values(self) -> tuple[float, ...]:
        """The payload, in the order of ``MASTER_COMMAND.fields``."""
        return self.x_m + self.xd_m + (self.lambda_sd,)

    @classmethod
    def from_values(cls, v) -> MasterCommand:
        if len(v) == 5:
            return cls((v[0], v[1]), (v[2], v[3]), v[4])
        m = (len(v) - 1) // 2          # the n-joint path's 3-D task space (in-process only)
        return cls(tuple(v[:m]), tuple(v[m:2 * m]), v[2 * m])


class SlaveFeedback(NamedTuple):
    """slave -> master (wire: SLAVE_FEEDBACK, fields lambda_hat_n, jhat_*, x_s_m_*,
    xd_s_m_s_*, slave_safe)."""
    lambda_hat: float          # estimated contact force [N]
    jhat: tuple[float, float]  # estimated unit surface normal
    x_s: tuple[float, float]   # slave tip position from the measured q [m]
    xd_s: tuple[float, float]  # slave tip velocity from the observer [m/s]
    slave_safe: float = 0.0    # 1.0 while the slave is in its safe state (see above)

    def values(self) -> tuple[float, ...]:
        """The payload, in the order of ``SLAVE_FEEDBACK.fields``."""
        return (self.lambda_hat,) + self.jhat + self.x_s + self.xd_s + (self.slave_safe,)

    @classmethod
    def from_values(cls, v) -> SlaveFeedback:
        if len(v) == 8:
            return cls(v[0], (v[1], v[2]), (v[3], v[4]), (v[5], v[6]), v[7])
        m = (len(v) - 2) // 3          # the n-joint path's 3-D task space (in-process only)
        return cls(v[0], tuple(v[1:1 + m]), tuple(v[1 + m:1 + 2 * m]), tuple(v[1 + 2 * m:1 + 3 * m]),
                   v[1 + 3 * m])

GROUND_TRUTH = _mt(5, "ground_truth", [("q_rad_0", 1e3), ("q_rad_1", 1e3), ("qd_rad_s_0", 1e5),
                                       ("qd_rad_s_1", 1e5), ("lambda_s_n", 1e7), ("phi_m", 1e3),
                                       ("contact", 1.0)])
# The non-paper schemes (``[scheme] kind``, docs/schemes.md) use their own two messages on
# their own keys, so the paper scheme's wire format above is unchanged.  wave_*: wave
# variables u (master -> slave) and v (slave -> master) [sqrt(W)]; energy_in_j: the energy
# the sender's port has put into the channel since t = 0 (TDPA's passivity observers).
SCHEME_COMMAND = _mt(6, "scheme_command", [("x_m_m_0", 100.0), ("x_m_m_1", 100.0),
                                           ("xd_m_m_s_0", 1e3), ("xd_m_m_s_1", 1e3),
                                           ("lambda_sd_n", 1e5), ("wave_u_0", 1e5), ("wave_u_1", 1e5),
                                           ("energy_in_j", 1e7)])
SCHEME_FEEDBACK = _mt(7, "scheme_feedback", [("lambda_hat_n", 1e6), ("f_fb_n_0", 1e6), ("f_fb_n_1", 1e6),
                                             ("jhat_0", 1.0 + 1e-9), ("jhat_1", 1.0 + 1e-9),
                                             ("x_s_m_0", 100.0), ("x_s_m_1", 100.0),
                                             ("xd_s_m_s_0", 1e3), ("xd_s_m_s_1", 1e3),
                                             ("wave_v_0", 1e5), ("wave_v_1", 1e5),
                                             ("energy_in_j", 1e7), ("slave_safe", 1.0)])
# plant -> slave with ``[scheme] force = "measured"``: the contact force on the tip, lambda_s
# times the true normal, at the start of the previous tick (a force sensor) [N]
FORCE_SENSOR = _mt(8, "force_sensor", [("f_n_0", 1e7), ("f_n_1", 1e7)])


class SchemeCommand(NamedTuple):
    """master -> slave of a non-paper scheme (wire: SCHEME_COMMAND)."""
    x_m: tuple[float, float]   # master tip position [m]
    xd_m: tuple[float, float]  # master tip velocity [m/s]
    lambda_sd: float           # desired contact force [N] (recorded; the slave does not use it)
    wave: tuple[float, float] = (0.0, 0.0)   # wave variable u_m [sqrt(W)]
    energy_in: float = 0.0     # energy into the channel at the master port since t = 0 [J]

    def values(self) -> tuple[float, ...]:
        return self.x_m + self.xd_m + (self.lambda_sd,) + self.wave + (self.energy_in,)

    @classmethod
    def from_values(cls, v) -> SchemeCommand:
        return cls((v[0], v[1]), (v[2], v[3]), v[4], (v[5], v[6]), v[7])


class SchemeFeedback(NamedTuple):
    """slave -> master of a non-paper scheme (wire: SCHEME_FEEDBACK)."""
    lambda_hat: float          # the observer's contact force estimate (18) [N]
    f: tuple[float, float]     # the force fed back: environment force on the slave tip [N]
    jhat: tuple[float, float]  # estimated unit surface normal (19)
    x_s: tuple[float, float]   # slave tip position [m]
    xd_s: tuple[float, float]  # slave tip velocity from the observer [m/s]
    wave: tuple[float, float] = (0.0, 0.0)   # wave variable v_s [sqrt(W)]
    energy_in: float = 0.0     # energy into the channel at the slave port since t = 0 [J]
    slave_safe: float = 0.0

    def values(self) -> tuple[float, ...]:
        return ((self.lambda_hat,) + self.f + self.jhat + self.x_s + self.xd_s + self.wave
                + (self.energy_in, self.slave_safe))

    @classmethod
    def from_values(cls, v) -> SchemeFeedback:
        return cls(v[0], (v[1], v[2]), (v[3], v[4]), (v[5], v[6]), (v[7], v[8]), (v[9], v[10]),
                   v[11], v[12])


TYPES = {t.code: t for t in (JOINT_STATE, JOINT_COMMAND, MASTER_COMMAND, SLAVE_FEEDBACK, GROUND_TRUTH,
                             SCHEME_COMMAND, SCHEME_FEEDBACK, FORCE_SENSOR)}
BY_NAME = {t.name: t for t in TYPES.values()}


def _fields(mt: MessageType, n: int, dim: int) -> MessageType:
    """``mt`` for an arm of n joints and a dim-D task space: each vector field (``name_0``,
    ``name_1``) repeated over the joints (``q``, ``qd``, ``tau``) or the task space (the
    rest), the scalars as they are; n = dim = 2 gives ``mt`` itself."""
    spec, seen = [], set()
    for f, b in zip(mt.fields, mt.bounds):
        stem, _, idx = f.rpartition("_")
        if not idx.isdigit():
            spec.append((f, b))
        elif stem not in seen:
            seen.add(stem)
            m = n if stem.split("_")[0] in ("q", "qd", "tau") else dim
            spec += [(f"{stem}_{i}", b) for i in range(m)]
    return _mt(mt.code, mt.name, spec)


def message_types(n: int = 2, dim: int = 2) -> dict[str, MessageType]:
    """{message name: its type} for an arm of ``n`` joints in a ``dim``-D task space (the
    three-process path of the n-joint arms, docs/wire.md): the same codes and order, the
    vectors sized to the arm.  A receiver checks the size, so processes of two different
    arms cannot talk (the run id already keeps them apart)."""
    if (n, dim) == (2, 2):
        return dict(BY_NAME)
    return {name: _fields(t, n, dim) for name, t in BY_NAME.items()}


def scenario_types(sc) -> dict[str, MessageType]:
    """``message_types`` of a scenario's arm."""
    return message_types(sc.n, sc.arm.dim)


def check_wire(sc, joint_io: str = "zenoh") -> None:
    """Raise ``ScenarioError`` when a scenario's messages do not fit the joint I/O: Zenoh
    carries any arm (``message_types``); the CAN frames of docs/can.md carry 2 joints, so the
    CAN joint I/O (``can``, ``virtual``, ``socketcan``) runs the 2-link planar arm only."""
    if joint_io != "zenoh" and not sc.is_paper_arm:
        from .config import ScenarioError
        raise ScenarioError(
            f"arm: the CAN joint I/O (--joint-io {joint_io}) carries 2 joints and a 2-D task "
            f"space (docs/can.md); this arm has {sc.n} joints and a {sc.arm.dim}-D task space: "
            "use the Zenoh joint I/O")


class Decoded(NamedTuple):
    tick: int
    seq: int
    send_ns: int
    values: tuple[float, ...]


class Codec:
    """Encoder/decoder of one message type for one run.

    Both run once per message at 1 kHz on the tick thread: the header's constant part is
    packed by a bound ``partial``, a message is unpacked in one call, and only one that
    fails a check is examined again (to name the reason and the field)."""

    def __init__(self, mtype: MessageType, run_id: str):
        self.t = mtype
        self.run = run_hash(run_id)
        n = len(mtype.fields)
        self.st = struct.Struct(_HEADER + "d" * n)
        self.size = self.st.size
        self._n = n
        # the header's constant part is bound once: pack(tick, seq, send_ns, *values)
        self._pack = functools.partial(self.st.pack, SCHEMA_VERSION, mtype.code, 0, self.run)
        self._unpack = self.st.unpack_from
        self._code, self._bounds = mtype.code, mtype.bounds

    def encode(self, tick: int, seq: int, send_ns: int, values) -> bytes:
        if len(values) != self._n or not all(map(_isfinite, values)):
            self._refuse(values)
        return self._pack(tick, seq & 0xFFFFFFFF, send_ns, *values)

    def _refuse(self, values):
        if len(values) != len(self.t.fields):
            raise ValueError(f"{self.t.name}: {len(values)} values for {len(self.t.fields)} fields")
        for v, f in zip(values, self.t.fields):
            if not math.isfinite(v):
                raise ValueError(f"{self.t.name}.{f}: refusing to send non-finite value {v!r}")

    def decode(self, buf: bytes) -> Decoded:
        m = self.unpack(buf)
        return Decoded(m[4], m[5], m[6], m[7:])

    def unpack(self, buf: bytes) -> tuple:
        """``decode`` without the named tuple (the receiver's hot path): the checked message
        as one flat tuple, the header's fields in wire order (version, type, flags, run
        hash, tick, sequence number, send time) then the values (``[7:]``)."""
        if len(buf) != self.size:
            raise DecodeError("size", f"{self.t.name}: {len(buf)} bytes, expected {self.size}")
        m = self._unpack(buf)                      # header and values in one call
        if m[0] != SCHEMA_VERSION or m[1] != self._code or m[3] != self.run:
            self._reject(m)
        for v, b in zip(m[7:], self._bounds):
            if not -b <= v <= b:                   # also false for NaN
                self._reject(m)
        return m

    def _reject(self, m):
        """Raise the ``DecodeError`` of an unpacked message that failed a check."""
        ver, code, _flags, run = m[:4]
        if ver != SCHEMA_VERSION:
            raise DecodeError("version", f"{self.t.name}: schema version {ver}, expected {SCHEMA_VERSION}")
        if code != self.t.code:
            raise DecodeError("type", f"message type {code} on a {self.t.name} link")
        if run != self.run:
            raise DecodeError("run_id", f"{self.t.name}: message of another run")
        for v, b, f in zip(m[7:], self.t.bounds, self.t.fields):
            if not -b <= v <= b:          # also false for NaN
                if math.isfinite(v):
                    raise DecodeError("range", f"{self.t.name}.{f} = {v!r} outside +-{b:g}")
                raise DecodeError("non_finite", f"{self.t.name}.{f} = {v!r}")


def encode_control(kind: str, sender: str, run_id: str, **fields) -> bytes:
    return json.dumps({"v": SCHEMA_VERSION, "kind": kind, "from": sender, "run": run_id, **fields}).encode()


def decode_control(buf: bytes, run_id: str) -> dict:
    if len(buf) > 65536:
        raise DecodeError("size", f"control message of {len(buf)} bytes")
    try:
        d = json.loads(buf)
    except (ValueError, UnicodeDecodeError, RecursionError):
        raise DecodeError("size", "control message is not JSON") from None
    if not isinstance(d, dict) or d.get("v") != SCHEMA_VERSION:
        raise DecodeError("version", f"control message version {d.get('v') if isinstance(d, dict) else '?'}")
    if d.get("run") != run_id:
        raise DecodeError("run_id", "control message of another run")
    if not isinstance(d.get("kind"), str) or not isinstance(d.get("from"), str):
        raise DecodeError("type", "control message without kind/from")
    return d
