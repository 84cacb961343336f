"""Property-based fuzzing of the inputs a process takes from outside: the scenario loader
(random bytes, random values at every key, unknown keys) and the CAN frame decoder (any
id, any payload).  Each either succeeds or fails with its own error type naming the
problem; nothing else may escape.  (The message codecs are fuzzed in test_multiprocess.)"""
import math
import re
from pathlib import Path

from hypothesis import HealthCheck, given, settings, strategies as st

from common import config
from common.canio import FrameError, JointIo

PAPER_TEXT = (Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml").read_text()
LINES = PAPER_TEXT.splitlines()
VALUE_LINES = [i for i, l in enumerate(LINES) if re.match(r"^[A-Za-z_]\w*\s*=", l)]

toml_scalars = st.one_of(
    st.integers(-10**12, 10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda f: "nan" if math.isnan(f) else ("inf" if f == math.inf else ("-inf" if f == -math.inf else repr(f)))),
    st.text(alphabet="abcdefgh _-", max_size=8).map(lambda s: '"' + s + '"'),
    st.booleans().map(lambda b: "true" if b else "false"),
)
toml_values = st.one_of(toml_scalars, st.lists(toml_scalars, max_size=4).map(lambda v: "[" + ", ".join(v) + "]"),
                        st.text(max_size=12))        # also plain garbage after the '='


def loads_or_scenario_error(text: str):
    try:
        return config.loads(text, "fuzz.toml")
    except config.ScenarioError as e:
        assert str(e).startswith("fuzz.toml:")
        return None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_random_bytes_never_escape_as_anything_but_scenario_error(data):
    try:
        config.loads(data, "fuzz.toml")
    except config.ScenarioError:
        pass


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(VALUE_LINES), toml_values)
def test_any_value_at_any_key_loads_or_names_the_problem(i, value):
    key = LINES[i].split("=", 1)[0].strip()
    lines = list(LINES)
    lines[i] = f"{key} = {value}"
    sc = loads_or_scenario_error("\n".join(lines))
    if sc is not None:        # accepted: then it is a usable scenario
        assert sc.run.ticks >= 1 and sc.n == 2


@settings(max_examples=100, deadline=None)
@given(st.sampled_from([i for i, l in enumerate(LINES) if l.startswith("[")]),
       st.from_regex(r"[a-z][a-z_]{0,12}", fullmatch=True))
def test_unknown_keys_are_rejected_by_name(i, name):
    lines = list(LINES)
    lines.insert(i + 1, f"{name}_zz = 1")
    try:
        config.loads("\n".join(lines), "fuzz.toml")
    except config.ScenarioError as e:
        assert f"{name}_zz" in str(e) or "unknown field" in str(e)
    else:
        raise AssertionError("an unknown key was accepted")


JIO = JointIo()


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_can_decoder_accepts_or_rejects_with_a_reason(frame_id, data):
    try:
        kind, joint, value, tick, counter = JIO.decode(frame_id, data)
    except FrameError as e:
        assert e.reason in ("unknown_id", "length", "range", "counter")
    else:
        assert math.isfinite(value) and joint in (0, 1) and 0 <= tick < 65536
