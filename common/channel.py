"""Seeded channel emulation for one link: constant delay, jitter, loss, duplication,
reordering.  Pure and deterministic: the fate of the message stamped ``s`` depends only on
(seed, link, s), so a lock-step run with the same seed is the same run, bit for bit, and a
real-time run applies the same fates on top of the real latency.

A message stamped ``s`` becomes usable at the consumer's tick ``s + offset + delay + j(s)``
where ``j(s) >= 0`` is the jitter in ticks (a draw from the configured distribution, in
seconds, rounded up to whole periods); it is lost with the loss model's probability
(Bernoulli, or the two-state Gilbert-Elliott chain for bursts), and duplicated with
probability ``duplicate_p`` (the copy gets its own jitter).  With ``reorder = false`` the
channel is FIFO: a message is never usable before an earlier one.  The receiver keeps
latest-value semantics: the newest usable stamp wins, older ones arriving later are stale.
"""
from __future__ import annotations

import math

_MASK = (1 << 64) - 1


def _splitmix(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


class ChannelModel:
    """Fates of the messages of one link; ``cfg`` is a ``config.Channel``."""

    def __init__(self, cfg, link: str, period_s: float):
        self.cfg = cfg
        self.period = period_s
        self.key = _splitmix((cfg.seed & _MASK) ^ _splitmix(sum(ord(c) << (i % 56) for i, c in enumerate(link))))
        self.ge_bad = False
        self.ge_next = 0                 # next stamp the Gilbert-Elliott chain will evaluate
        self.ge_lost: dict[int, bool] = {}
        self.last_avail = -1
        self.active = cfg.active()

    def u(self, stamp: int, salt: int) -> float:
        """Uniform in [0, 1) for (stamp, salt)."""
        return (_splitmix(self.key ^ ((stamp & 0xFFFFFFFFFF) << 8 | salt)) >> 11) / float(1 << 53)

    def _jitter_ticks(self, stamp: int, salt: int) -> int:
        j = self.cfg.jitter
        if j.kind == "none":
            return 0
        u = self.u(stamp, salt)
        if j.kind == "uniform":
            x = j.max_s * u
        elif j.kind == "exponential":
            x = -j.mean_s * math.log(1.0 - u)
        else:  # normal, truncated at 0 (Box-Muller with a second uniform)
            u2 = self.u(stamp, salt + 1)
            x = max(0.0, j.mean_s + j.std_s * math.sqrt(-2.0 * math.log(1.0 - u)) * math.cos(2 * math.pi * u2))
        return int(math.ceil(x / self.period - 1e-9))

    def _lost(self, stamp: int) -> bool:
        L = self.cfg.loss
        if L.kind == "none":
            return False
        if L.kind == "bernoulli":
            return self.u(stamp, 1) < L.p
        if L.kind == "window":
            return L.from_tick <= stamp < L.to_tick
        # Gilbert-Elliott: the chain is advanced in stamp order, once per stamp
        while self.ge_next <= stamp:
            s = self.ge_next
            if self.ge_bad:
                self.ge_bad = self.u(s, 2) >= L.p_bad_to_good
            else:
                self.ge_bad = self.u(s, 2) < L.p_good_to_bad
            self.ge_lost[s] = self.u(s, 3) < (L.loss_bad if self.ge_bad else L.loss_good)
            self.ge_next += 1
        return self.ge_lost.pop(stamp, False)

    def fate(self, stamp: int) -> list[int]:
        """Extra ticks after the nominal delay at which copies of message ``stamp`` become
        usable (empty: lost)."""
        if not self.active:
            return [0]
        if self._lost(stamp):
            return []
        out = [self._jitter_ticks(stamp, 4)]
        if self.cfg.duplicate_p and self.u(stamp, 6) < self.cfg.duplicate_p:
            out.append(self._jitter_ticks(stamp, 8))
        if not self.cfg.reorder:
            nominal = stamp + out[0]
            nominal = max(nominal, self.last_avail)
            self.last_avail = nominal
            out[0] = nominal - stamp
        return out


class LinkReceiver:
    """The receiving end of one link, transport-free: latest-value semantics over the
    channel model.  ``offer`` a message as it arrives; ``select(k, stamp)`` returns the
    input of the consumer's tick k, where the schedule asks for the message ``stamp``:
    the newest message usable by tick k, else the last one used (or the initial value).
    Returns (values, age in ticks); age 0 means the schedule's own message."""

    def __init__(self, offset: int, delay: int, initial: tuple, model: ChannelModel | None = None):
        self.offset, self.delay = offset, delay
        self.model = model if (model is not None and model.active) else None
        self.pending: dict[int, tuple] = {}      # stamp -> (values, usable at tick)
        self.last_stamp = -1
        self.last_values = tuple(initial)
        self.initial = tuple(initial)
        self.max_seen = -1
        self.lost = 0          # dropped by the emulated channel
        self.duplicated = 0    # extra copies made by the emulated channel
        self.superseded = 0    # usable too late: a newer message had been used already

    def offer(self, stamp: int, values: tuple) -> str | None:
        """Take one received message; returns a rejection reason or None."""
        if stamp <= self.last_stamp:
            return "duplicate" if stamp == self.last_stamp else "stale"
        if stamp in self.pending:
            return "duplicate"
        if stamp > self.max_seen:
            self.max_seen = stamp
        base = stamp + self.offset + self.delay
        if self.model is None:
            self.pending[stamp] = (values, base)
            return None
        fates = self.model.fate(stamp)
        if not fates:
            self.lost += 1
            return None
        if len(fates) > 1:
            self.duplicated += 1
        self.pending[stamp] = (values, base + min(fates))
        return None

    def select(self, k: int, stamp: int) -> tuple[tuple, int]:
        if stamp < 0:
            return self.initial, 0
        p = self.pending
        if self.model is None:
            # plain delay line: the message the schedule asks for is usable exactly now, and
            # an older one that arrived after its own tick (real time, a transport slower
            # than the schedule's phase) has been usable since: the newest of those wins
            used = stamp
            v = p.pop(stamp, None)
            if v is None and p:
                used = max((s for s in p if s < stamp), default=-1)
                if used >= 0:
                    v = p.pop(used)
            if v is not None:
                self.last_values, self.last_stamp = v[0], used
                if p:
                    for s in [s for s in p if s < used]:
                        del p[s]
            return self.last_values, stamp - self.last_stamp
        if p:
            best = -1
            for s, (_, avail) in p.items():
                if avail <= k and s > best:
                    best = s
            if best >= 0:
                self.last_values = p[best][0]
                self.last_stamp = best
                for s in [s for s in p if s <= best]:
                    if s != best and p[s][1] > k:
                        self.superseded += 1
                    del p[s]
        return self.last_values, stamp - self.last_stamp
