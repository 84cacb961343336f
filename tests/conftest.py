"""Paths and helpers shared by the test files (``from conftest import PAPER, ROOT``)."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]          # the repository
SCENARIOS = ROOT / "scenarios"
PAPER = SCENARIOS / "paper.toml"                     # the paper's scenario (the default one)


def sigint_default():
    """``preexec_fn`` of a child that a test interrupts with SIGINT: a shell's background job
    (``cmd &`` in a script, as a CI runner may start the suite) hands its processes SIGINT
    *ignored*, an ignored signal stays ignored across exec, and Python then never installs
    its Ctrl-C handler - the child would sit out the test's SIGINT."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_DFL)


REPORT_ENV = "TELEOP_TEST_REPORT"   # lines the xdist workers leave for the controller's summary


def pytest_configure(config):
    """On the controller (or a plain run): a file for the workers' report lines (the vcan
    guest's outcome and times, tests/_vcan.py); workers inherit its name in the environment."""
    import os
    import tempfile
    if not hasattr(config, "workerinput") and REPORT_ENV not in os.environ:
        fd, path = tempfile.mkstemp(prefix="teleop-test-report-", suffix=".txt")
        os.close(fd)
        os.environ[REPORT_ENV] = path
        config._teleop_report = path


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    import os
    path = getattr(config, "_teleop_report", None)
    if not path:
        return
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    finally:
        os.unlink(path)
        os.environ.pop(REPORT_ENV, None)
    for ln in lines:
        terminalreporter.write_line(ln)
