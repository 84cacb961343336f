"""``teleop start --pin [LAYOUT]``: the layout parser and the per-process ``--cpu`` it gives."""
from __future__ import annotations

import os

import pytest

from harness import cli
from harness.startall import _cmd, parse_pin_layout


def _start_args(*extra):
    return cli.build_parser().parse_args(["start", *extra])


def test_layout_names_each_process_once():
    assert parse_pin_layout("plant=0,slave=0,master=1") == {"plant": 0, "slave": 0, "master": 1}
    assert parse_pin_layout(" master=1, plant=0 ,slave=1") == {"master": 1, "plant": 0, "slave": 1}


@pytest.mark.parametrize("text, words", [
    ("plant=0,slave=0", "no CPU for master"),
    ("plant=0,slave=0,master=1,plant=1", "plant named twice"),
    ("plant=0,slave=0,mastr=1", "'mastr=1' is not NAME=CPU"),
    ("plant=0,slave=x,master=1", "slave='x': the CPU must be an integer"),
    ("plant0,slave=0,master=1", "'plant0' is not NAME=CPU"),
])
def test_bad_layout_names_the_item(text, words):
    with pytest.raises(ValueError, match=words):
        parse_pin_layout(text)


def test_a_cpu_this_process_may_not_use_is_refused():
    bad = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(ValueError, match=f"master={bad}: CPU {bad} is not one of"):
        parse_pin_layout(f"plant=0,slave=0,master={bad}")


def test_each_process_gets_its_cpu_and_none_without_pin():
    a = _start_args("--pin", "plant=0,slave=1,master=1")
    cpus = {n: _cmd(n, a, "r", "out", 30, 60) for n in ("plant", "slave", "master")}
    for n, want in (("plant", "0"), ("slave", "1"), ("master", "1")):
        c = cpus[n]
        assert c[c.index("--cpu") + 1] == want
    bare = _start_args("--pin")                      # the default layout
    assert bare.pin == {"plant": 0, "slave": 0, "master": 1}
    assert "--cpu" not in _cmd("plant", _start_args(), "r", "out", 30, 60)
