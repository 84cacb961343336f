"""The wire schema (common/schema.py): every message type round-trips, rejects malformed
messages with the reason the receiver counts, and the typed records (MasterCommand,
SlaveFeedback) map one to one onto their wire fields."""
from __future__ import annotations

import json
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import schema
from common.nodes import LINKS

RUN = "schema-test-run"
CODECS = [schema.Codec(t, RUN) for t in schema.TYPES.values()]
CODEC_IDS = [c.t.name for c in CODECS]


def _values(t, frac=0.5):
    return tuple(b * frac * (-1) ** i for i, b in enumerate(t.bounds))


def _raw(codec, values, version=schema.SCHEMA_VERSION, code=None, run=None, tick=7, seq=3, send_ns=11):
    """Pack a message by hand (bypassing encode's checks)."""
    return codec.st.pack(version, codec.t.code if code is None else code, 0,
                         codec.run if run is None else run, tick, seq, send_ns, *values)


def test_schema_message_types_are_distinct():
    assert len({t.code for t in schema.TYPES.values()}) == len(schema.TYPES)
    assert {mt for _, mt, _ in LINKS.values()} <= set(schema.TYPES.values())
    for t in schema.TYPES.values():
        assert len(t.fields) == len(t.bounds) == len(set(t.fields))


@pytest.mark.parametrize("codec", CODECS, ids=CODEC_IDS)
def test_schema_round_trip(codec):
    vals = _values(codec.t)
    buf = codec.encode(123456, 2**32 + 5, 987654321, vals)
    assert len(buf) == codec.size == schema.HEADER_SIZE + 8 * len(codec.t.fields)
    d = codec.decode(buf)
    assert d == schema.Decoded(123456, 5, 987654321, vals)     # seq wraps at 32 bits
    # the bounds themselves are accepted
    edge = tuple(codec.t.bounds)
    assert codec.decode(codec.encode(0, 0, 0, edge)).values == edge
    neg = tuple(-b for b in codec.t.bounds)
    assert codec.decode(codec.encode(-1, 0, -5, neg)).values == neg


@pytest.mark.parametrize("codec", CODECS, ids=CODEC_IDS)
@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_schema_round_trip_random_values(codec, data):
    vals = tuple(data.draw(st.floats(-b, b, allow_nan=False, allow_infinity=False))
                 for b in codec.t.bounds)
    tick = data.draw(st.integers(-2**63, 2**63 - 1))
    seq = data.draw(st.integers(0, 2**32 - 1))
    ns = data.draw(st.integers(-2**63, 2**63 - 1))
    assert codec.decode(codec.encode(tick, seq, ns, vals)) == schema.Decoded(tick, seq, ns, vals)


def _reason(codec, buf):
    with pytest.raises(schema.DecodeError) as e:
        codec.decode(buf)
    assert e.value.reason in schema.REASONS
    return e.value.reason


@pytest.mark.parametrize("codec", CODECS, ids=CODEC_IDS)
def test_schema_rejections_name_the_reason(codec):
    t, vals = codec.t, _values(codec.t)
    good = codec.encode(1, 1, 1, vals)
    assert _reason(codec, good[:-1]) == "size"
    assert _reason(codec, good + b"\0") == "size"
    assert _reason(codec, b"") == "size"
    assert _reason(codec, good[:schema.HEADER_SIZE]) == "size"
    assert _reason(codec, _raw(codec, vals, version=schema.SCHEMA_VERSION + 1)) == "version"
    assert _reason(codec, _raw(codec, vals, version=0)) == "version"
    for other in schema.TYPES:
        if other != t.code:
            assert _reason(codec, _raw(codec, vals, code=other)) == "type"
    assert _reason(codec, _raw(codec, vals, code=255)) == "type"
    assert _reason(codec, _raw(codec, vals, run=schema.run_hash(RUN + "-other"))) == "run_id"
    assert _reason(schema.Codec(t, RUN + "-other"), good) == "run_id"
    # a message of another type with the same size is a type error, not garbage
    for o in CODECS:
        if o.t.code != t.code and o.size == codec.size:
            assert _reason(codec, o.encode(1, 1, 1, _values(o.t))) == "type"
    for i, b in enumerate(t.bounds):
        for bad, why in ((math.nan, "non_finite"), (math.inf, "non_finite"), (-math.inf, "non_finite"),
                         (b * 1.5, "range"), (-b * 1.5, "range"), (math.nextafter(b, math.inf), "range"),
                         (1e308, "range")):
            v = list(vals)
            v[i] = bad
            assert _reason(codec, _raw(codec, v)) == why, (t.fields[i], bad)
    # the checks come in a fixed order: size, version, type, run, values
    assert _reason(codec, _raw(codec, [math.nan] * len(vals), version=9, code=255, run=1)) == "version"
    assert _reason(codec, _raw(codec, [math.nan] * len(vals), code=255, run=1)) == "type"
    assert _reason(codec, _raw(codec, [math.nan] * len(vals), run=1)) == "run_id"


@pytest.mark.parametrize("codec", CODECS, ids=CODEC_IDS)
def test_schema_encode_refuses_bad_values(codec):
    vals = list(_values(codec.t))
    for bad in (math.nan, math.inf, -math.inf):
        v = list(vals)
        v[-1] = bad
        with pytest.raises(ValueError, match="non-finite"):
            codec.encode(0, 0, 0, v)
    with pytest.raises(ValueError):
        codec.encode(0, 0, 0, vals + [0.0])
    with pytest.raises(ValueError):
        codec.encode(0, 0, 0, vals[:-1])


def test_schema_control_messages():
    for kind, kw in [("hello", {"mode": "lockstep"}), ("start", {"epoch_ns": 123, "mode": "realtime"}),
                     ("status", {"tick": 5, "ticks": 10, "rtf": 1.5, "worst_late_us": 3.0}),
                     ("done", {"ok": False, "error": "x", "tick": 4})]:
        d = schema.decode_control(schema.encode_control(kind, "slave", RUN, **kw), RUN)
        assert d == {"v": schema.SCHEMA_VERSION, "kind": kind, "from": "slave", "run": RUN, **kw}

    def reason(buf, run=RUN):
        with pytest.raises(schema.DecodeError) as e:
            schema.decode_control(buf, run)
        return e.value.reason

    hello = schema.encode_control("hello", "plant", RUN, mode="lockstep")
    assert reason(hello, RUN + "x") == "run_id"
    assert reason(schema.encode_control("hello", "plant", RUN + "x"), RUN) == "run_id"
    assert reason(b"not json") == "size"
    assert reason(b"\xff\xfe\x00") == "size"
    assert reason(b"") == "size"
    assert reason(b"[1, 2]") == "version"
    assert reason(b"42") == "version"
    assert reason(json.dumps({"v": schema.SCHEMA_VERSION + 1, "kind": "hello", "from": "p", "run": RUN}).encode()) == "version"
    assert reason(json.dumps({"kind": "hello", "from": "p", "run": RUN}).encode()) == "version"
    assert reason(json.dumps({"v": schema.SCHEMA_VERSION, "from": "p", "run": RUN}).encode()) == "type"
    assert reason(json.dumps({"v": schema.SCHEMA_VERSION, "kind": 3, "from": "p", "run": RUN}).encode()) == "type"
    assert reason(json.dumps({"v": schema.SCHEMA_VERSION, "kind": "hello", "run": RUN}).encode()) == "type"


def _decode_any(f, *a):
    try:
        f(*a)
    except schema.DecodeError as e:
        assert e.reason in schema.REASONS


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_schema_random_bytes_decode_or_raise_decode_error(buf):
    for c in CODECS:
        _decode_any(c.decode, buf)
    _decode_any(schema.decode_control, buf, RUN)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(CODECS), st.data())
def test_schema_random_bytes_of_the_right_size(codec, data):
    # right size, then right header with random payload: reaches the value checks
    _decode_any(codec.decode, data.draw(st.binary(min_size=codec.size, max_size=codec.size)))
    payload = data.draw(st.binary(min_size=codec.size - schema.HEADER_SIZE,
                                  max_size=codec.size - schema.HEADER_SIZE))
    hdr = struct.pack(schema._HEADER, schema.SCHEMA_VERSION, codec.t.code, 0, codec.run, 1, 1, 1)
    _decode_any(codec.decode, hdr + payload)


_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                     lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids,
                                                                               max_size=4),
                     max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "kind", "from", "run", "x"]), _json | st.just(RUN) | st.just(1),
                       max_size=5) | _json)
def test_schema_random_json_control_decode_or_raise_decode_error(doc):
    _decode_any(schema.decode_control, json.dumps(doc).encode(), RUN)


@pytest.mark.parametrize("buf", [b"[" * 100_000, b'{"a":' * 100_000], ids=["array", "object"])
def test_schema_deeply_nested_control_is_a_decode_error(buf):
    with pytest.raises(schema.DecodeError):
        schema.decode_control(buf, RUN)


# --------------------------------------------------------------------------- typed records

def test_records_match_their_wire_fields():
    mc = schema.MasterCommand((0.1, 0.2), (-0.3, 0.4), 20.5)
    assert len(mc.values()) == len(schema.MASTER_COMMAND.fields)
    assert mc.values() == (0.1, 0.2, -0.3, 0.4, 20.5)
    assert schema.MasterCommand.from_values(mc.values()) == mc
    fb = schema.SlaveFeedback(12.0, (0.6, -0.8), (0.5, 0.1), (0.01, -0.02))
    assert fb.slave_safe == 0.0
    assert len(fb.values()) == len(schema.SLAVE_FEEDBACK.fields)
    assert fb.values() == (12.0, 0.6, -0.8, 0.5, 0.1, 0.01, -0.02, 0.0)
    assert schema.SlaveFeedback.from_values(fb._replace(slave_safe=1.0).values()).slave_safe == 1.0
    assert schema.SlaveFeedback.from_values(fb.values()) == fb


@pytest.mark.parametrize("rec, mt", [(schema.MasterCommand, schema.MASTER_COMMAND),
                                     (schema.SlaveFeedback, schema.SLAVE_FEEDBACK)])
def test_records_round_trip_through_the_codec(rec, mt):
    codec = schema.Codec(mt, RUN)
    vals = _values(mt, 0.25)
    got = codec.decode(codec.encode(5, 5, 0, rec.from_values(vals).values()))
    assert got.values == vals and rec.from_values(got.values).values() == vals


_wire_floats = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [0.0, -0.0, 1.0 + 1e-9, 1.0 + 2e-9, 100.0, 100.00000000000001, 1e3, 1e5, 1e6, 1e7])


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(CODECS), st.data())
def test_schema_decode_accepts_exactly_the_values_within_every_bound(codec, data):
    """The value checks (done for all fields at once) against the rule field by field: a
    message is accepted iff every value is within +-its bound, else rejected with the first
    failing field's reason; encode refuses exactly the messages with a non-finite value."""
    t = codec.t
    vals = tuple(data.draw(_wire_floats) for _ in t.fields)
    bad = [(f, v) for f, v, b in zip(t.fields, vals, t.bounds) if not -b <= v <= b]
    buf = _raw(codec, vals)
    if not bad:
        assert codec.decode(buf) == schema.Decoded(7, 3, 11, vals)
        assert codec.unpack(buf)[7:] == vals
    else:
        with pytest.raises(schema.DecodeError) as e:
            codec.decode(buf)
        f, v = bad[0]
        assert e.value.reason == ("range" if math.isfinite(v) else "non_finite")
        assert f"{t.name}.{f} " in str(e.value)
    if all(math.isfinite(v) for v in vals):
        assert codec.encode(7, 3, 11, vals) == buf
    else:
        with pytest.raises(ValueError, match="non-finite"):
            codec.encode(7, 3, 11, vals)
