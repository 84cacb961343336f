"""``teleop compare RUN_A RUN_B``: the largest absolute difference per common signal."""
from __future__ import annotations

import numpy as np

from .report import load_run


def diff_runs(run_a, run_b) -> tuple[dict[str, float], int, list[str]]:
    a, _, _ = load_run(run_a)
    b, _, _ = load_run(run_b)
    ka, kb = a["tick"], b["tick"]
    common_ticks, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    cols = [c for c in a if c in b and c != "tick"]
    only = sorted(set(a) ^ set(b))
    out = {}
    for c in cols:
        x, y = a[c][ia], b[c][ib]
        both_nan = np.isnan(x) & np.isnan(y)
        d = np.where(both_nan, 0.0, np.abs(x - y))
        out[c] = float(np.max(d)) if len(d) else 0.0
        if np.isnan(out[c]):
            out[c] = float("inf")
    return out, len(common_ticks), only


def compare_runs(run_a, run_b, atol: float = 0.0) -> int:
    diffs, n, only = diff_runs(run_a, run_b)
    if n == 0:
        print("no common ticks: the runs cannot be compared")
        return 1
    width = max(len(c) for c in diffs)
    bad = 0
    for c, d in sorted(diffs.items(), key=lambda kv: -kv[1]):
        flag = "" if d <= atol else "  > atol"
        bad += d > atol
        print(f"{c:{width}s} {d:.3e}{flag}")
    print(f"{n} common ticks, {len(diffs)} signals, {bad} above atol = {atol:g}")
    if only:
        print(f"signals in only one run (ignored): {', '.join(only[:12])}{' ...' if len(only) > 12 else ''}")
    return 0 if bad == 0 else 1
