"""``teleop sweep``: any scenario key(s) over values, every cell one in-process reference run.

    teleop sweep --set links.master_to_slave+links.slave_to_master=0,5,10 \\
                 --set scheme.kind=paper,direct --seeds 2 --out DIR [--jobs N]

``--set KEY=V1,V2,...`` sweeps one dotted scenario key (``[links] master_to_slave`` is
``links.master_to_slave``); ``KEY1+KEY2=...`` ties keys, which take the same value in each
cell.  Values are read as TOML values (``5``, ``0.1``, ``true``, ``"wave"`` or bare
``wave``).  The grid is the product of the ``--set`` options and ``--seeds N`` (seed s sets
``channel.<link>.seed`` of every link to s: it matters only with an emulated channel).  Every
cell's scenario is built and validated before anything runs, so a bad key or value fails at
once, naming it.  Each cell is ``harness.cellrun.run_one`` (the study's metrics, checks and
status) in ``DIR/cells/<id>/``; a cell whose ``result.json`` exists is skipped, so an
interrupted sweep resumes where it stopped; a finished cell that is not the one asked for
now (its scenario, kept in ``cell.json``, differs, e.g. another ``--ticks``, or it ran in
another ``--mode``) is refused before anything runs, naming the cell and the keys, so a
directory never mixes two grids.  ``run_cells`` is that machinery for any list of cells:
``teleop study delay|loss`` is a preset of the sweep, its runs the explicit cells of
``harness.study.study_cells``.  The results: ``DIR/sweep.json``,
``DIR/sweep.csv`` and ``DIR/sweep.md`` (one row per cell).  ``--jobs N`` runs N cells at once
in local worker processes; ``--cluster tcp://HOST:PORT`` runs them as tasks on an existing
Dask distributed cluster instead (the ``cluster`` extra; harness/cluster.py), with the same
cell directories, resuming and tables.  ``--mode lockstep`` runs every cell as the three
processes in lock-step (``teleop start --mode lockstep``: equal to the reference run bit for
bit, and much slower; it exercises the multi-process path), its scenario kept as
``cells/<id>/scenario_in.json``; ``--mode realtime`` as the three processes at 1 kHz, one cell
at a time (no ``--jobs`` or ``--cluster``: cells side by side would measure each other), and
the table gains each run's verdict and timing (lowest fresh-input rate and its link, overruns,
missed cycles, host stalls).  The table is also written as ``sweep.parquet``, and
``sweep.png`` plots the headline errors against the first swept key (one line per value of
the others, the mean over seeds with their range, a cross for a cell that did not hold
contact).
"""
from __future__ import annotations

import csv
import hashlib
import itertools
import json
import sys
import time
from pathlib import Path

from common.config import DEFAULT_SCENARIO

from . import cluster as _cluster
from .cellrun import MODES, TIMING_KEYS, add_run_options, default_jobs

COLUMNS = ("status", "stable", "force_err_rms_n", "transparency_err_rms_n", "pos_err_rms_mm",
           "channel_energy_min_j")
# --mode realtime adds the run's verdict and its timing (cellrun.timing_quality)
REALTIME_COLUMNS = TIMING_KEYS
CHANNEL_LINKS = ("plant_to_slave", "slave_to_plant", "master_to_slave", "slave_to_master")


class SweepError(ValueError):
    """A bad --set, key or value; the message names it."""


def add_arguments(p) -> None:
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY[+KEY...]=V1,V2,...",
                   help="a scenario key (dotted) and its values; KEY1+KEY2 ties keys (repeatable)")
    p.add_argument("--seeds", type=int, default=1, help="channel seeds 1..N per cell (default 1)")
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    p.add_argument("--ticks", type=int, help="shorten every run to this many ticks")
    p.add_argument("--out", help="sweep directory (default runs/sweep); resumed when it exists")
    add_run_options(p, "cells")
    p.add_argument("--no-figures", action="store_true", help="no sweep.png")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _value(text: str, where: str):
    import msgspec
    t = text.strip()
    if not t:
        raise SweepError(f"--set {where}: an empty value")
    try:
        return msgspec.toml.decode(f"v = {t}".encode())["v"]
    except msgspec.DecodeError:
        return t                       # a bare word: a string


def parse_set(text: str) -> tuple[tuple[str, ...], list]:
    """``KEY[+KEY...]=V1,V2,...`` -> (keys, values)."""
    if "=" not in text:
        raise SweepError(f"--set {text!r}: expected KEY=V1,V2,...")
    lhs, rhs = text.split("=", 1)
    keys = tuple(k.strip() for k in lhs.split("+"))
    if not all(keys):
        raise SweepError(f"--set {text!r}: an empty key")
    vals = [_value(v, lhs) for v in rhs.split(",")]
    if not vals:
        raise SweepError(f"--set {text!r}: no values")
    return keys, vals


def _set_key(d: dict, key: str, value) -> None:
    parts = key.split(".")
    node = d
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            raise SweepError(f"--set: unknown scenario key {key!r} (no {'.'.join(parts[:i + 1])!r})")
        if i == len(parts) - 1:
            if isinstance(node[part], dict):
                raise SweepError(f"--set: {key!r} is a section, not a value")
            node[part] = value
        else:
            node = node[part]


def grid(base, sets: list[str], seeds: int = 1) -> list[dict]:
    """Every cell: {"params": {key: value}, "seed": s, "scenario": dict}, each validated
    (a SweepError naming the key or the value otherwise)."""
    import msgspec

    from common import config
    if seeds < 1:
        raise SweepError(f"--seeds: at least 1, got {seeds}")
    axes = [parse_set(t) for t in sets]
    seen = [k for keys, _ in axes for k in keys]
    dup = sorted({k for k in seen if seen.count(k) > 1})
    if dup:
        raise SweepError(f"--set: {', '.join(dup)} given twice")
    base_d = config.to_dict(base)
    cells = []
    for combo in itertools.product(*[vals for _, vals in axes], range(1, seeds + 1)):
        *values, seed = combo
        d = json.loads(json.dumps(base_d))
        params = {}
        for (keys, _), v in zip(axes, values):
            for k in keys:
                _set_key(d, k, v)
                params[k] = v
        for link in CHANNEL_LINKS:
            d["channel"][link]["seed"] = seed
        try:
            msgspec.convert(d, type=config.Scenario)
        except (msgspec.ValidationError, ValueError) as e:
            shown = ", ".join(f"{k}={v!r}" for k, v in params.items())
            raise SweepError(f"--set: the cell {shown} is not a valid scenario: {e}") from None
        cells.append({"params": params, "seed": seed, "scenario": d})
    return cells


def cell_id(i: int, cell: dict) -> str:
    """``c<i>-<hash of the params and the seed>``, or ``<name>-<hash>`` for a cell that has a
    ``name`` (a preset's cell: its directory does not depend on its place in the list, so a
    preset run again with more values reuses the cells it already ran)."""
    h = hashlib.blake2b(json.dumps([cell["params"], cell["seed"]], sort_keys=True).encode(),
                        digest_size=4).hexdigest()
    return f"{cell['name']}-{h}" if cell.get("name") else f"c{i:04d}-{h}"


def _differences(a, b, where: str = "") -> list[str]:
    """The dotted keys at which two scenario dictionaries differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [k for key in sorted(set(a) | set(b), key=str)
                for k in _differences(a.get(key), b.get(key), f"{where}.{key}" if where else str(key))]
    return [] if a == b else [where or "the scenario"]


def _check_finished(out: Path, ids: list[str], cells: list[dict], mode: str) -> None:
    """A finished cell in ``out`` must be the one asked for now (the same scenario, run in the
    same mode): a SweepError naming the cell and what differs otherwise, before anything runs,
    so a directory never mixes the results of two different grids."""
    for cid, c in zip(ids, cells):
        d = out / "cells" / cid
        if not (d / "result.json").exists():
            continue
        try:
            had = json.loads((d / "cell.json").read_text())
            ran = json.loads((d / "result.json").read_text()).get("mode", "reference")
        except (OSError, ValueError):
            raise SweepError(f"{d}: an unreadable cell.json or result.json; delete the cell "
                             "to run it again") from None
        why = []
        if "scenario" in had:          # a cell.json of an older sweep has none: not checked
            diff = _differences(had["scenario"], json.loads(json.dumps(c["scenario"])))
            if diff:
                why.append("its scenario differs at " + ", ".join(diff[:6]) + (" ..." if len(diff) > 6 else ""))
        if ran != mode:
            why.append(f"it ran in --mode {ran}, not {mode}")
        if why:
            raise SweepError(f"--out {out}: the finished cell {cid} is not the one asked for now "
                             f"({'; '.join(why)}): give a new --out, or delete {d} to run it again")


def sweep(base, sets: list[str], out, seeds: int = 1, ticks: int | None = None, jobs: int = 1,
          progress: bool = True, cluster: str | None = None, mode: str = "reference",
          figures: bool = True) -> dict:
    """Run (or resume) the sweep in ``out``, on the Dask scheduler at ``cluster`` if given;
    returns the sweep dictionary."""
    from common import config
    if ticks is not None:
        base = config.with_ticks(base, ticks)
    check_mode(mode, jobs, cluster)
    cells = grid(base, sets, seeds)              # everything validated before any run
    res = run_cells(cells, out, {"sets": list(sets), "seeds": seeds, "ticks": base.run.ticks},
                    jobs=jobs, progress=progress, cluster=cluster, mode=mode)
    if figures:
        plot(res, Path(out) / "sweep.png")
    return res


def check_mode(mode: str, jobs: int, cluster: str | None = None, what: str = "cell") -> None:
    """--mode realtime runs one cell at a time (a SweepError naming the option otherwise)."""
    if mode not in MODES:
        raise SweepError(f"--mode: one of {', '.join(MODES)}, got {mode!r}")
    if mode == "realtime" and (jobs > 1 or cluster):
        # cells side by side would share the CPUs and measure each other, not the scheme
        raise SweepError(f"--mode realtime runs one {what} at a time on this machine: drop "
                         f"{'--cluster' if cluster else f'--jobs {jobs}'}")


def run_cells(cells: list[dict], out, meta: dict, jobs: int = 1, progress: bool = True,
              cluster: str | None = None, mode: str = "reference", keep_records: bool = False,
              desc: str = "teleop sweep", describe=None) -> dict:
    """The sweep's machinery for any list of cells ({"params": {column: value}, "seed": s,
    "scenario": dict, optional "name"}, e.g. ``grid``'s, or a preset's explicit cells): each
    cell ``cellrun.run_one`` in ``out/cells/<id>/`` unless its ``result.json`` is there (a
    finished cell that is not the one asked for now: a SweepError before anything runs),
    locally in ``jobs`` processes or on the Dask scheduler at ``cluster``; then
    ``sweep.json`` (``meta`` under "sweep", with the keys and the mode), ``sweep.csv``,
    ``sweep.md`` and ``sweep.parquet``, one row per cell in the order of ``cells``.
    ``describe(cell, result)``: a line to print above the progress bar as each cell ends."""
    from .cellrun import run_many
    out = Path(out)
    ids = [cell_id(i, c) for i, c in enumerate(cells)]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise SweepError(f"the cells {', '.join(dup[:5])} are given twice")
    if out.exists():
        _check_finished(out, ids, cells, mode)
    client = _cluster.connect(cluster) if cluster else None     # a bad address: before any write
    out.mkdir(parents=True, exist_ok=True)
    todo = []
    for cid, c in zip(ids, cells):
        d = out / "cells" / cid
        if not (d / "result.json").exists():
            d.mkdir(parents=True, exist_ok=True)
            (d / "cell.json").write_text(json.dumps({"params": c["params"], "seed": c["seed"],
                                                     "scenario": c["scenario"]}, indent=1))
            todo.append((cid, c))
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(cells), initial=len(cells) - len(todo), unit="cell", desc=desc,
                   file=sys.stderr)

    def done(i, res):
        cid, c = todo[i]
        (out / "cells" / cid / "result.json").write_text(json.dumps(res, indent=1))
        (out / "cells" / cid / "error.txt").unlink(missing_ok=True)     # a failed earlier try
        if bar is not None:
            if describe is not None:
                bar.write(describe(c, res), file=sys.stderr)
            bar.update(1)

    failures = []

    def failed(i, message, detail):
        cid, _ = todo[i]
        (out / "cells" / cid / "error.txt").write_text(detail)
        failures.append(f"{cid}: {message}")

    runs = [(c["scenario"], str(out / "cells" / cid / "run")) for cid, c in todo]
    try:
        if client is None:
            run_many(runs, jobs, done, keep_records, mode)
        else:
            try:
                _cluster.run_many(client, [(cid, *r) for (cid, _), r in zip(todo, runs)], done, failed,
                                  keep_records, mode)
            finally:
                client.close()
    finally:
        if bar is not None:
            bar.close()
    if failures:
        more = f"; and {len(failures) - 10} more" if len(failures) > 10 else ""
        raise _cluster.ClusterError(
            f"{len(failures)} of {len(todo)} cells failed on the cluster {cluster} (tracebacks in "
            f"their cells/<id>/error.txt; a resumed sweep runs them again): "
            + "; ".join(failures[:10]) + more)
    extra = REALTIME_COLUMNS if mode == "realtime" else ()
    rows, results = [], []
    for cid, c in zip(ids, cells):
        r = json.loads((out / "cells" / cid / "result.json").read_text())
        results.append(r)
        m = r["metrics"]
        row = {"cell": cid, **c["params"], "seed": c["seed"], "status": r["status"],
               "stable": r["status"] in ("ok", "degraded")}
        row.update({k: m.get(k) for k in COLUMNS + extra if k not in row})
        rows.append(row)
    keys = list(dict.fromkeys(k for c in cells for k in c["params"]))
    res = {"sweep": {**meta, "keys": keys, "mode": mode},
           "cells": len(cells), "ran": len(todo), "skipped": len(cells) - len(todo),
           "wall_time_s": time.perf_counter() - t0, "rows": rows}
    (out / "sweep.json").write_text(json.dumps(res, indent=1))
    write_tables(rows, ["cell"] + keys + ["seed"] + list(COLUMNS + extra), out)
    res["ids"], res["results"] = ids, results        # for a preset: not in sweep.json
    return res


def write_tables(rows: list[dict], cols: list[str], out: Path) -> None:
    """``sweep.csv``, ``sweep.md`` and ``sweep.parquet`` in ``out``."""
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in cols})
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)   # noqa: E731
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(fmt(r.get(k)) for k in cols) + " |" for r in rows]
    (out / "sweep.md").write_text("\n".join(md) + "\n")
    write_parquet(rows, cols, out / "sweep.parquet")


def write_parquet(rows: list[dict], cols: list[str], path) -> None:
    """The table as parquet: a column of numbers stays numeric (bool as bool), any other as
    text (a key swept over strings and numbers)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    arrays = {}
    for c in cols:
        vals = [r.get(c) for r in rows]
        kinds = {type(v) for v in vals if v is not None}
        if kinds <= {bool}:
            arrays[c] = pa.array(vals, type=pa.bool_())
        elif kinds <= {int}:
            arrays[c] = pa.array(vals, type=pa.int64())
        elif kinds <= {int, float}:
            arrays[c] = pa.array([None if v is None else float(v) for v in vals], type=pa.float64())
        else:
            arrays[c] = pa.array([None if v is None else str(v) for v in vals], type=pa.string())
    pq.write_table(pa.table(arrays), path)


PLOT_METRICS = (("force_err_rms_n", "force error rms [N]"),
                ("transparency_err_rms_n", "transparency error rms [N]"),
                ("pos_err_rms_mm", "position error rms [mm]"),
                ("channel_energy_min_j", "channel energy min [J]"))


def plot(res: dict, path) -> None:
    """The headline errors against the first swept key: one line per combination of the
    other keys, the mean over seeds with its min-max range shaded; a cross at the panel's
    top for a cell that did not hold contact (its errors describe a failed run)."""
    import math

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    # one axis per --set (tied keys take the same value: the first names them)
    keys = [parse_set(t)[0][0] for t in res["sweep"]["sets"]]
    rows = res["rows"]
    if not keys or not rows:
        return
    xk, others = keys[0], keys[1:]
    xs = list(dict.fromkeys(r[xk] for r in rows))
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs)
    xs = sorted(xs) if numeric else xs
    pos = {v: (v if numeric else i) for i, v in enumerate(xs)}
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in others), []).append(r)
    fig, axes = plt.subplots(1, len(PLOT_METRICS), figsize=(4.6 * len(PLOT_METRICS), 4.4),
                             constrained_layout=True)
    cmap = plt.get_cmap("tab10")
    for ax, (m, title) in zip(axes, PLOT_METRICS):
        for gi, (g, rs) in enumerate(groups.items()):
            c = cmap(gi % 10)
            line_x, mean, lo, hi, bad = [], [], [], [], []
            for v in xs:
                cell = [r for r in rs if r[xk] == v]
                if not cell:
                    continue
                if any(not r["stable"] for r in cell):
                    bad.append(pos[v])
                vals = [r[m] for r in cell if r["stable"] and isinstance(r.get(m), (int, float))
                        and math.isfinite(r[m])]
                if vals:
                    line_x.append(pos[v])
                    mean.append(sum(vals) / len(vals))
                    lo.append(min(vals))
                    hi.append(max(vals))
            label = ", ".join(f"{k} = {x}" for k, x in zip(others, g)) or "all cells"
            ax.plot(line_x, mean, "o-", color=c, ms=4, label=label)
            if res["sweep"]["seeds"] > 1 and line_x:
                ax.fill_between(line_x, lo, hi, color=c, alpha=0.2)
            if bad:
                ax.plot(bad, [1.0] * len(bad), "X", color=c, ms=9, mec="k",
                        transform=ax.get_xaxis_transform(), clip_on=False)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(" + ".join(parse_set(res["sweep"]["sets"][0])[0]))
        if not numeric:
            ax.set_xticks(range(len(xs)))
            ax.set_xticklabels([str(v) for v in xs], fontsize=8)
        ax.grid(True, alpha=0.3)
    if len(groups) > 1:
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center",
                   ncol=min(4, len(groups)), fontsize=8, frameon=False)
    fig.suptitle(f"teleop sweep: {len(rows)} cells, {res['sweep']['seeds']} seed(s), "
                 f"{res['sweep']['ticks']} ticks, {res['sweep']['mode']} runs (x: contact not held)",
                 fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(args) -> int:
    from common import config
    sc = config.load(args.scenario)
    out = Path(args.out or "runs/sweep")
    try:
        mode = getattr(args, "mode", "reference")
        jobs = args.jobs if args.jobs is not None else default_jobs(mode)
        res = sweep(sc, args.sets, out, seeds=args.seeds, ticks=args.ticks, jobs=jobs,
                    progress=not args.quiet, cluster=args.cluster, mode=mode,
                    figures=not getattr(args, "no_figures", False))
    except (SweepError, _cluster.ClusterError) as e:
        print(f"teleop sweep: error: {e}", file=sys.stderr)
        return 2
    print((out / "sweep.md").read_text(), end="")
    print(f"{res['cells']} cells ({res['ran']} run, {res['skipped']} already done) in "
          f"{res['wall_time_s']:.1f} s: {out / 'sweep.csv'}, {out / 'sweep.md'}, {out / 'sweep.json'}, "
          f"{out / 'sweep.parquet'}" + ("" if getattr(args, "no_figures", False) else f", {out / 'sweep.png'}"))
    return 0
