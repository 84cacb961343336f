"""The package layout (harness/layout_check.py): the library imports no process package and
not the harness, a process package imports only the library, no circle between packages."""
from __future__ import annotations

import ast
import shutil
import subprocess
import sys

import pytest

from harness import layout_check
from conftest import ROOT

_TREES: dict[str, ast.AST] = {}


@pytest.fixture(autouse=True)
def _parse_each_text_once(monkeypatch):
    """The copies below hold the tree's own files but the one a test breaks: each source
    text is parsed once for the module (layout_check only walks the trees, it does not
    change them); a changed file is a new text, parsed anew.  The check itself runs in
    full on every copy."""
    parse = ast.parse

    def parse_once(source, filename="<unknown>", *args, **kw):
        if args or kw or not isinstance(source, str):
            return parse(source, filename, *args, **kw)
        if source not in _TREES:
            _TREES[source] = parse(source, filename)
        return _TREES[source]
    monkeypatch.setattr(layout_check.ast, "parse", parse_once)


def test_the_tree_keeps_the_layout():
    r = subprocess.run([sys.executable, "-m", "harness.layout_check"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("layout ok")


@pytest.fixture
def tree(tmp_path):
    """A copy of the packages to break on purpose."""
    for pkg in layout_check.PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


@pytest.mark.parametrize("where, line, what", [
    ("common/viz.py", "from harness import report", "the library imports harness"),
    ("common/record.py", "    from slave_proc.node import SlaveNode", "the library imports slave_proc"),
    ("common/ring.py", '__import__("plant_proc.plant")', "the library imports plant_proc"),
    ("master_proc/master.py", "from slave_proc import controller", "process package master_proc imports slave_proc"),
    ("plant_proc/plant.py", "from harness.report import load_run", "process package plant_proc imports harness"),
])
def test_a_forbidden_import_is_found(tree, where, line, what):
    f = tree / where
    f.write_text(f.read_text() + f"\n\ndef _added():\n    {line.strip()}\n")
    bad = layout_check.violations(tree)
    assert any(what in b and where in b for b in bad), bad
    assert layout_check.main([str(tree)]) == 1


def test_a_circle_between_packages_is_found(tree):
    (tree / "harness" / "x.py").write_text("import common.x\n")
    (tree / "common" / "x.py").write_text("from ..harness import x\n")   # relative, resolved
    assert any("circle" in b and "common -> harness -> common" in b
               for b in layout_check.violations(tree))


def test_a_circle_between_modules_is_found(tree):
    """Module level too: the bench imported the soak that builds on it (a lazy import inside
    a function counts), which made harness.bench <-> harness.soak a circle until the CLI
    passed the soak section in."""
    assert not layout_check.module_circles(tree)
    f = tree / "harness" / "bench.py"
    f.write_text(f.read_text() + "\n\ndef _added():\n    from . import soak\n")
    assert layout_check.module_circles(tree) == [["harness.bench", "harness.soak"]]
    assert any("import circle between modules: harness.bench <-> harness.soak" in b
               for b in layout_check.violations(tree))
