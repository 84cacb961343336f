"""``teleop sweep`` (harness/sweep.py): the grid parser's errors name the key or the value
before anything runs, tied keys, seeds, and a resumed sweep skips its finished cells."""
from __future__ import annotations

import csv
import json

import pytest

from conftest import PAPER
from common import config
from harness import sweep

BASE = config.load(PAPER)


@pytest.mark.parametrize("sets, match", [
    (["links.master_to_slav=1"], "unknown scenario key 'links.master_to_slav'"),
    (["links.master_to_slave=-1"], r"links.master_to_slave=-1 .*\$\.links\.master_to_slave"),
    (["scheme.kind=paper,bogus"], r"scheme.kind='bogus' .*\$\.scheme\.kind"),
    (["links=3"], "'links' is a section"),
    (["nokey"], "expected KEY=V1,V2"),
    (["links.master_to_slave=1", "links.master_to_slave+links.slave_to_master=2"], "given twice"),
    (["links.master_to_slave=1,"], "empty value"),
])
def test_grid_errors_name_the_key_or_value(sets, match, tmp_path):
    with pytest.raises(sweep.SweepError, match=match):
        sweep.sweep(BASE, sets, tmp_path / "s", progress=False)
    assert not (tmp_path / "s").exists()            # failed before anything ran


def test_grid_ties_keys_and_multiplies_seeds():
    cells = sweep.grid(BASE, ["links.master_to_slave+links.slave_to_master=0,5",
                              "scheme.kind=paper,wave", "scheme.force=estimated"], seeds=2)
    assert len(cells) == 2 * 2 * 2
    for c in cells:
        links = c["scenario"]["links"]
        assert links["master_to_slave"] == links["slave_to_master"] == c["params"]["links.master_to_slave"]
        assert {c["scenario"]["channel"][ln]["seed"] for ln in sweep.CHANNEL_LINKS} == {c["seed"]}
    assert [c["params"]["scheme.kind"] for c in cells[:4]] == ["paper", "paper", "wave", "wave"]
    assert sweep.parse_set('scheme.kind="tdpa",direct') == (("scheme.kind",), ["tdpa", "direct"])
    assert sweep.parse_set("plant.project=true")[1] == [True]


def test_resume_skips_finished_cells(tmp_path):
    out = tmp_path / "sw"
    a = sweep.sweep(BASE, ["links.master_to_slave=0,3"], out, ticks=1100, progress=False)
    assert (a["cells"], a["ran"]) == (2, 2)
    first = {r["cell"]: r for r in a["rows"]}
    b = sweep.sweep(BASE, ["links.master_to_slave=0,3"], out, ticks=1100, progress=False)
    assert (b["ran"], b["skipped"]) == (0, 2) and b["rows"] == a["rows"]
    c = sweep.sweep(BASE, ["links.master_to_slave=0,3,6"], out, ticks=1100, progress=False)
    assert (c["ran"], c["skipped"]) == (1, 2)
    assert all(first[r["cell"]] == r for r in c["rows"] if r["cell"] in first)
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [r["links.master_to_slave"] for r in rows] == ["0", "3", "6"]
    assert all(r["status"] in ("ok", "degraded") for r in rows)
    assert json.loads((out / "sweep.json").read_text())["cells"] == 3
    assert (out / "sweep.md").read_text().count("\n") == 2 + 3
