"""The human operator's intentions: desired tip path and desired contact force.

Both are pure functions of the nominal time ``t = k * period`` (explicit time, no clock).
"""
from __future__ import annotations

import math

from .linalg import Vec


def min_jerk(tau: float) -> tuple[float, float]:
    """Quintic minimum-jerk time law s(tau) on [0, 1] and ds/dtau (held outside)."""
    if tau <= 0.0:
        return 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0
    t2 = tau * tau
    return t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2), 30.0 * t2 * (1.0 - 2.0 * tau + t2)


class ArcPath:
    """Circular arc around ``center`` from ``start`` to ``end`` (short or long way),
    minimum-jerk in the arc angle over ``duration``, then held."""

    def __init__(self, start, end, center, duration: float, arc: str = "short"):
        self.c = (float(center[0]), float(center[1]))
        self.r = math.dist(start, center)
        self.a0 = math.atan2(start[1] - self.c[1], start[0] - self.c[0])
        a1 = math.atan2(end[1] - self.c[1], end[0] - self.c[0])
        d = (a1 - self.a0 + math.pi) % (2.0 * math.pi) - math.pi      # short way, in (-pi, pi]
        if arc == "long":
            d = d - math.copysign(2.0 * math.pi, d)
        self.da = d
        self.T = float(duration)

    def __call__(self, t: float) -> tuple[Vec, Vec]:
        """Position [m] and velocity [m/s] at time t."""
        s, ds = min_jerk(t / self.T)
        a = self.a0 + self.da * s
        w = self.da * ds / self.T
        ca, sa = math.cos(a), math.sin(a)
        return ((self.c[0] + self.r * ca, self.c[1] + self.r * sa), (-self.r * sa * w, self.r * ca * w))


class LinePath:
    """Straight line from ``start`` to ``end`` (2-D or 3-D), minimum-jerk, then held."""

    def __init__(self, start, end, duration: float):
        self.p0 = tuple(float(v) for v in start)
        self.d = tuple(e - s for s, e in zip(start, end))
        self.T = float(duration)

    def __call__(self, t: float) -> tuple[Vec, Vec]:
        s, ds = min_jerk(t / self.T)
        return (tuple(p + d * s for p, d in zip(self.p0, self.d)),
                tuple(d * ds / self.T for d in self.d))


def make_path(cfg):
    if cfg.kind == "arc":
        return ArcPath(cfg.start_m, cfg.end_m, cfg.center_m, cfg.duration_s, cfg.arc)
    return LinePath(cfg.start_m, cfg.end_m, cfg.duration_s)


def multisine_plan(cfg) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The frequencies (integer multiples m_i of f_min, log-spaced, distinct) and Schroeder
    phases of a ``multisine`` force (``config.Force``)."""
    top = max(1, int(cfg.f_max_hz / cfg.f_min_hz + 1e-9))
    n = min(cfg.n_freqs, top)
    ms: list[int] = []
    for i in range(n):
        m = round(top ** (i / (n - 1))) if n > 1 else 1
        m = max(m, ms[-1] + 1 if ms else 1)
        ms.append(m)
    ms = [m for m in ms if m <= top] or [1]
    k = len(ms)
    return (tuple(m * cfg.f_min_hz for m in ms),
            tuple(-math.pi * i * (i - 1) / k for i in range(1, k + 1)))


class DesiredForce:
    """(87): lambda_sd(t) = base + amplitude cos(0.8 pi t/t_f) sin(1.6 pi t/t_f) for
    t <= t_f, its value at t_f afterwards (``kind = "paper"``), or ``base`` (constant)."""

    def __init__(self, cfg):
        self.kind, self.b, self.a, self.tf = cfg.kind, cfg.base_n, cfg.amplitude_n, cfg.t_f_s
        if self.kind == "multisine":
            self.t0 = cfg.start_s
            self.freqs, self.phases = multisine_plan(cfg)
            self.w = tuple(2.0 * math.pi * f for f in self.freqs)
            self.ai = self.a / len(self.freqs)

    def __call__(self, t: float) -> float:
        if self.kind == "constant":
            return self.b
        if self.kind == "multisine":
            if t < self.t0:
                return self.b
            s = t - self.t0
            return self.b + self.ai * sum(math.sin(w * s + p) for w, p in zip(self.w, self.phases))
        s = min(t, self.tf) / self.tf
        return self.b + self.a * math.cos(0.8 * math.pi * s) * math.sin(1.6 * math.pi * s)
