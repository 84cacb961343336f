"""The command line tells the truth about itself: every subcommand is listed in `teleop
--help`, `--version` prints the installed version, every option of `teleop start` has help
text, and figures of a lock-step run raise no matplotlib warning."""
from __future__ import annotations

import argparse
import warnings

import numpy as np
import pytest

from harness import cli


def _parser_actions(argv):
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as e:
        cli.main(argv)
    return e.value.code, buf.getvalue()


def test_help_lists_every_command_and_version_prints():
    code, out = _parser_actions(["--help"])
    assert code == 0
    for c in ("sim", "start", "report", "compare", "soak", "tap", "bench", "faults", "study", "netns"):
        assert c in out.split("positional arguments")[0], c
    code, out = _parser_actions(["--version"])
    from importlib.metadata import version
    assert code == 0 and out.strip() == f"teleop-emulator {version('teleop-emulator')}"


def test_every_start_option_has_help_and_defaults_are_shown():
    code, out = _parser_actions(["start", "--help"])
    assert code == 0
    opts = [l for l in out.splitlines() if l.strip().startswith("--")]
    assert len(opts) >= 15
    # an option line without text on it or on the following line would have no help
    lines = out.splitlines()
    for i, l in enumerate(lines):
        s = l.strip()
        if s.startswith("--") and "  " not in s:
            nxt = lines[i + 1].strip() if i + 1 < len(lines) else ""
            assert nxt and not nxt.startswith("-"), f"no help for {s}"
    assert "(default: 30.0)" in out and "exit status" in out


def test_timing_figure_of_a_lockstep_run_raises_no_warning(tmp_path):
    from harness import figures
    t = {"plant": {"compute_us": np.full(50, 20.0), "lateness_us": np.zeros(50),
                   "age_ticks_joint_command": np.zeros(50)}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        figures.timing_figure(t, tmp_path / "timing.png", mode="lockstep")
    assert (tmp_path / "timing.png").exists()


def test_timing_figure_stacks_the_tick_account_when_the_record_has_it(tmp_path):
    """The fourth panel: bars of own CPU + queued + unaccounted per process; the bar of a
    process ends at the sum of its parts' means (here 300 + 100 + 10 us)."""
    from harness import figures
    n = 40
    t = {"plant": {"compute_us": np.full(n, 20.0), "lateness_us": np.zeros(n), "cpu_us": np.full(n, 300.0),
                   "queued_us": np.full(n, 100.0), "unaccounted_us": np.full(n, 10.0)}}
    import matplotlib.pyplot as plt
    captured = {}
    orig = plt.Figure.savefig

    def keep(self, *a, **k):
        captured["fig"] = self
        return orig(self, *a, **k)
    plt.Figure.savefig = keep
    try:
        figures.timing_figure(t, tmp_path / "timing.png", mode="realtime")
    finally:
        plt.Figure.savefig = orig
    ax = captured["fig"].axes[3]
    ends = sorted(round(p.get_x() + p.get_width(), 6) for p in ax.patches)
    assert ends[-2:] == [410.0, 410.0] and ax.get_title() == "where a tick's time went"
    # a record without the columns (older runs, lock-step before the account): a note, no bars
    t2 = {"plant": {"compute_us": np.full(n, 20.0), "lateness_us": np.zeros(n)}}
    figures.timing_figure(t2, tmp_path / "t2.png", mode="lockstep")
    assert (tmp_path / "t2.png").exists()
