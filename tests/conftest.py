"""Paths and helpers shared by the test files (``from conftest import PAPER, ROOT``)."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]          # the repository
SCENARIOS = ROOT / "scenarios"
PAPER = SCENARIOS / "paper.toml"                     # the paper's scenario (the default one)
