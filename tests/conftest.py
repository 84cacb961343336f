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
