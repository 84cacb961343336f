"""``teleop compare RUN_A RUN_B [--atol X] [--window START:END]``: are two runs the same?

Two records are **identical** only when they have the same ticks, the same columns, the
same period (``run.period_s`` of ``scenario.json``, else the spacing of the ``t_s``
column) and every value of every common column agrees within ``atol`` (NaN equals NaN; NaN
against a number is a difference), and neither is a partial run (a record file cut short,
fewer ticks than its scenario asks for, or a process that reported an error).

The first line of the output is the verdict, ``IDENTICAL: ...`` or ``DIFFERENT: <every
reason>`` (e.g. ``ticks differ: A has 10000 ticks (0..9999), B has 3000 (0..2999); 7000
missing in B``, ``columns only in A: ...``, ``B is a partial run (...)``, ``period mismatch:
0.001 s vs 0.0005 s``, ``3 signals above atol = 0``); then one line per common signal,
worst first (ties by name), with its largest absolute difference and the tick where it
occurs; then a summary line.

``--window START:END`` compares the ticks START <= tick < END only (either side may be
left out: it then defaults to the first / one past the last tick the two records have in
common).  Within the window both records must have every tick; ticks outside it, and a
partial run, no longer count as differences (a partial run is still named on the second
line).  Columns and period must match as without a window.

Exit status:
  0  identical (within atol);
  1  different (values, ticks, columns, period, partial run);
  2  bad usage, or a run that cannot be read (or nothing to compare in the window).

``diff_runs`` is the lenient primitive some tests and tools use: the largest difference per
common column over the ticks both records have (it does not judge; its callers check the
tick count themselves).
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .report import load_run

EXIT_IDENTICAL, EXIT_DIFFERENT, EXIT_USAGE = 0, 1, 2
PERIOD_RTOL = 1e-9


# --------------------------------------------------------------------------- reading a run
@dataclass
class Run:
    """One side of a comparison."""
    path: Path
    arrays: dict
    ticks: np.ndarray
    period_s: float | None
    period_from: str            # "scenario.json" or "t_s"
    partial: str | None         # why the record is not the whole run, None when complete


def _period(a: dict, sc) -> tuple[float | None, str]:
    if sc is not None:
        return float(sc.run.period_s), "scenario.json"
    k, t = a.get("tick"), a.get("t_s")
    if k is None or t is None or len(k) < 2 or k[-1] == k[0]:
        return None, "t_s"
    return float((t[-1] - t[0]) / (k[-1] - k[0])), "t_s"


def _partial_reason(d: Path, n: int, complete: bool, sc) -> str | None:
    why = []
    if not complete:
        why.append("record file cut short")
    if sc is not None and n < sc.run.ticks:
        why.append(f"{n} of {sc.run.ticks} ticks recorded")
    errors = {}
    for p in sorted(d.glob("meta_*.json")):
        try:
            e = json.loads(p.read_text()).get("error")
        except (OSError, ValueError, AttributeError):
            continue
        if e:
            errors[p.stem[len("meta_"):]] = e
    if errors:
        why.append("failed: " + "; ".join(f"{p}: {e}" for p, e in errors.items()))
    return ", ".join(why) or None


def read_run(run_dir) -> Run:
    """Read a run directory (``report.load_run``); raises FileNotFoundError / ValueError
    when it cannot be read."""
    d = Path(run_dir)
    a, complete, sc = load_run(d)
    if "tick" not in a:
        raise ValueError(f"{d}: the record has no tick column")
    ticks = np.asarray(a["tick"], dtype=np.int64)
    period, src = _period(a, sc)
    return Run(d, a, ticks, period, src, _partial_reason(d, len(ticks), complete, sc))


# --------------------------------------------------------------------------- helpers
def _ranges(ticks, limit: int = 4) -> str:
    """``0..2999, 3001..9999`` for sorted unique ints (at most ``limit`` ranges shown)."""
    t = np.asarray(ticks, dtype=np.int64)
    if len(t) == 0:
        return "none"
    cut = np.flatnonzero(np.diff(t) != 1) + 1
    starts = np.concatenate(([0], cut))
    ends = np.concatenate((cut - 1, [len(t) - 1]))
    parts = [f"{t[s]}" if s == e else f"{t[s]}..{t[e]}" for s, e in zip(starts, ends)]
    more = len(parts) - limit
    return ", ".join(parts[:limit]) + (f", ... ({more} more ranges)" if more > 0 else "")


def _ticks_text(label: str, t: np.ndarray, first: bool) -> str:
    n = len(t)
    if first:
        return f"{label} has {n} ticks ({_ranges(t, 2)})"
    return f"{label} has {n} ({_ranges(t, 2)})"


def _signal_diff(x: np.ndarray, y: np.ndarray) -> tuple[float, int | None]:
    """Largest |x - y| (NaN == NaN is 0, NaN vs a number is inf, an infinity equals itself
    and differs by inf from anything else) and its index."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(x) == 0:
        return 0.0, None
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.abs(x - y)
    nx, ny = np.isnan(x), np.isnan(y)
    d = np.where(nx & ny, 0.0, d)
    d = np.where(nx ^ ny, np.inf, d)
    d = np.where(np.isnan(d), np.inf, d)          # inf - inf
    d = np.where(x == y, 0.0, d)                  # ... unless it is the same infinity
    i = int(np.argmax(d))
    return float(d[i]), i


def parse_window(text: str) -> tuple[int | None, int | None]:
    """``START:END`` -> (start, end); either may be empty.  ValueError when malformed."""
    if text.count(":") != 1:
        raise ValueError(f"expected START:END (e.g. 0:3000, 1000:, :3000), got {text!r}")
    lo_s, hi_s = (s.strip() for s in text.split(":"))
    try:
        lo = int(lo_s) if lo_s else None
        hi = int(hi_s) if hi_s else None
    except ValueError:
        raise ValueError(f"START and END must be integers (ticks), got {text!r}") from None
    if (lo is not None and lo < 0) or (hi is not None and hi < 0):
        raise ValueError(f"ticks are non-negative, got {text!r}")
    if lo is not None and hi is not None and hi <= lo:
        raise ValueError(f"END must be greater than START (END is exclusive), got {text!r}")
    return lo, hi


def check_atol(atol) -> float:
    try:
        v = float(atol)
    except (TypeError, ValueError):
        raise ValueError(f"atol must be a non-negative finite number, got {atol!r}") from None
    if not math.isfinite(v) or v < 0.0:
        raise ValueError(f"atol must be a non-negative finite number, got {atol!r}")
    return v


# --------------------------------------------------------------------------- the comparison
@dataclass
class Comparison:
    identical: bool
    reasons: list[str]                       # why not identical (empty when identical)
    notes: list[str]                         # information that is not a difference
    diffs: dict[str, tuple[float, int | None]] = field(default_factory=dict)  # col -> (max, tick)
    ticks_compared: int = 0
    atol: float = 0.0
    window: tuple[int, int] | None = None

    def above(self) -> list[str]:
        return [c for c, (d, _) in self.diffs.items() if not d <= self.atol]

    def sorted_diffs(self) -> list[tuple[str, float, int | None]]:
        return sorted(((c, d, k) for c, (d, k) in self.diffs.items()), key=lambda r: (-r[1], r[0]))


def compare(a: Run, b: Run, atol: float = 0.0, window: tuple[int | None, int | None] | None = None
            ) -> Comparison:
    """Judge run ``b`` against run ``a`` (module docstring).  ValueError when the window
    holds nothing to compare."""
    atol = check_atol(atol)
    reasons, notes = [], []
    ta, tb = a.ticks, b.ticks
    ua, ub = np.unique(ta), np.unique(tb)
    for lab, t, u in (("A", ta, ua), ("B", tb, ub)):
        if len(u) != len(t):
            reasons.append(f"{lab} has {len(t) - len(u)} duplicated tick rows")
    if len(ua) == 0 and len(ub) == 0:
        raise ValueError("neither record holds a tick: nothing to compare")
    win = None
    if window is None:
        if not np.array_equal(ua, ub):
            miss_b, miss_a = np.setdiff1d(ua, ub), np.setdiff1d(ub, ua)
            txt = f"ticks differ: {_ticks_text('A', ua, True)}, {_ticks_text('B', ub, False)}"
            if len(miss_b):
                txt += f"; {len(miss_b)} missing in B ({_ranges(miss_b, 3)})"
            if len(miss_a):
                txt += f"; {len(miss_a)} missing in A ({_ranges(miss_a, 3)})"
            reasons.append(txt)
        for lab, r in (("A", a), ("B", b)):
            if r.partial:
                reasons.append(f"{lab} is a partial run ({r.partial})")
        common = np.intersect1d(ua, ub)
    else:
        lo, hi = window
        if lo is None:
            lo = int(max(ua[0], ub[0])) if len(ua) and len(ub) else 0
        if hi is None:
            hi = int(min(ua[-1], ub[-1])) + 1 if len(ua) and len(ub) else 0
        if hi <= lo:
            raise ValueError(f"the window {window[0] if window[0] is not None else ''}:"
                             f"{window[1] if window[1] is not None else ''} holds no tick the two "
                             f"runs have in common (A: {_ranges(ua, 2)}, B: {_ranges(ub, 2)})")
        win = (lo, hi)
        want = np.arange(lo, hi, dtype=np.int64)
        if not np.isin(want, ua).any() and not np.isin(want, ub).any():
            raise ValueError(f"the window {lo}:{hi} holds no tick of either run "
                             f"(A: {_ranges(ua, 2)}, B: {_ranges(ub, 2)})")
        for lab, u in (("A", ua), ("B", ub)):
            miss = np.setdiff1d(want, u)
            if len(miss):
                reasons.append(f"ticks differ in the window {lo}..{hi - 1}: {lab} lacks {len(miss)} "
                               f"of the window's {len(want)} ticks ({_ranges(miss, 3)})")
        for lab, r in (("A", a), ("B", b)):
            if r.partial:
                notes.append(f"{lab} is a partial run ({r.partial}); only the window is compared")
        common = np.intersect1d(np.intersect1d(ua, ub), want)
    cols_a = [c for c in a.arrays if c != "tick"]
    cols_b = [c for c in b.arrays if c != "tick"]
    only_a = sorted(set(cols_a) - set(cols_b))
    only_b = sorted(set(cols_b) - set(cols_a))
    if only_a:
        reasons.append(f"columns only in A: {_names(only_a)}")
    if only_b:
        reasons.append(f"columns only in B: {_names(only_b)}")
    pa_, pb_ = a.period_s, b.period_s
    period_ok = True
    if pa_ is not None and pb_ is not None:
        if not math.isclose(pa_, pb_, rel_tol=PERIOD_RTOL, abs_tol=0.0):
            period_ok = False
            reasons.append(f"period mismatch: {pa_:g} s vs {pb_:g} s (A from {a.period_from}, "
                           f"B from {b.period_from}); ticks do not line up in time, values not compared")
    else:
        notes.append("period unknown for " + " and ".join(
            lab for lab, p in (("A", pa_), ("B", pb_)) if p is None) + " (no scenario.json, fewer than 2 ticks)")
    diffs = {}
    if period_ok:
        ia = _first_index(ta, common)
        ib = _first_index(tb, common)
        for c in (c for c in cols_a if c in b.arrays):
            d, i = _signal_diff(a.arrays[c][ia], b.arrays[c][ib])
            diffs[c] = (d, int(common[i]) if i is not None and d > 0.0 else None)
    res = Comparison(False, reasons, notes, diffs, len(common) if period_ok else 0, atol, win)
    bad = res.above()
    if bad:
        worst = res.sorted_diffs()[0]
        reasons.append(f"{len(bad)} signal{'s' if len(bad) != 1 else ''} above atol = {atol:g} "
                       f"(worst {worst[0]}: {worst[1]:.3e} at tick {worst[2]})")
    res.identical = not reasons
    return res


def _first_index(ticks: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Index of the first row of each wanted tick (``wanted`` sorted, all present)."""
    order = np.argsort(ticks, kind="stable")
    pos = np.searchsorted(ticks[order], wanted)
    return order[pos]


def _names(cols: list[str], limit: int = 12) -> str:
    return ", ".join(cols[:limit]) + (f" ... ({len(cols) - limit} more)" if len(cols) > limit else "")


def diff_runs(run_a, run_b) -> tuple[dict[str, float], int, list[str]]:
    """(largest |a - b| per common column over the common ticks, number of common ticks,
    columns in only one run).  Lenient: callers check the tick count themselves; for a
    verdict use ``compare`` / ``compare_runs``."""
    a, b = read_run(run_a), read_run(run_b)
    common = np.intersect1d(a.ticks, b.ticks)
    ia, ib = _first_index(a.ticks, common), _first_index(b.ticks, common)
    out = {c: _signal_diff(a.arrays[c][ia], b.arrays[c][ib])[0]
           for c in a.arrays if c in b.arrays and c != "tick"}
    return out, len(common), sorted(set(a.arrays) ^ set(b.arrays))


def format_comparison(r: Comparison) -> list[str]:
    n_sig = len(r.diffs)
    win = f" in the window {r.window[0]}..{r.window[1] - 1}" if r.window else ""
    if r.identical:
        lines = [f"IDENTICAL: {r.ticks_compared} ticks{win}, {n_sig} signals, all within atol = {r.atol:g}"]
    else:
        lines = ["DIFFERENT: " + "; ".join(r.reasons)]
    lines += r.notes
    rows = r.sorted_diffs()
    if rows:
        width = max(len(c) for c, _, _ in rows)
        for c, d, k in rows:
            at = f"  at tick {k}" if k is not None else ""
            flag = "" if d <= r.atol else "  > atol"
            lines.append(f"{c:{width}s} {d:.3e}{at}{flag}")
    lines.append(f"{r.ticks_compared} common ticks{win}, {n_sig} signals, "
                 f"{len(r.above())} above atol = {r.atol:g}")
    return lines


def compare_runs(run_a, run_b, atol: float = 0.0, window=None, out=None) -> int:
    """Print the comparison (module docstring) and return the exit status 0 / 1 / 2.
    ``window``: None, a ``"START:END"`` string or a (start, end) pair."""
    out = out or sys.stdout
    err = sys.stderr
    try:
        atol = check_atol(atol)
        if isinstance(window, str):
            window = parse_window(window)
    except ValueError as e:
        print(f"teleop compare: error: {e}", file=err)
        return EXIT_USAGE
    runs = []
    for lab, p in (("A", run_a), ("B", run_b)):
        try:
            runs.append(read_run(p))
        except (OSError, ValueError) as e:
            print(f"teleop compare: error: cannot read run {lab} ({p}): {e}", file=err)
            return EXIT_USAGE
    try:
        r = compare(runs[0], runs[1], atol, window)
    except ValueError as e:
        print(f"teleop compare: error: {e}", file=err)
        return EXIT_USAGE
    for line in format_comparison(r):
        print(line, file=out)
    return EXIT_IDENTICAL if r.identical else EXIT_DIFFERENT
