"""A streaming histogram of delays (measurement age, set-point age, link delay) [s].

Fixed log-spaced bins, ``PER_DECADE`` per decade from ``LO`` to ``HI`` seconds, so an hour's run
costs the same few hundred counters as a second's; a quantile is the upper edge of its bin (at
most 10^(1/PER_DECADE) - 1 = 12 % high), the maximum is exact. Wall-clock only: no law reads it.
"""

from __future__ import annotations

import math

LO, HI = 1e-6, 1e3  # [s] range of the bins; values below LO land in the first, above HI in the last
PER_DECADE = 20


class Lag:
    """Counts of delays [s] in log-spaced bins, their maximum and number."""

    def __init__(self) -> None:
        self.bins = [0] * (PER_DECADE * round(math.log10(HI / LO)) + 1)
        self.n, self.max = 0, 0.0

    def add(self, dt: float) -> None:
        """One delay ``dt`` [s] (negative ones, from clock round-off, count as 0)."""
        dt = max(dt, 0.0)
        i = 0 if dt <= LO else min(math.ceil(PER_DECADE * math.log10(dt / LO)), len(self.bins) - 1)
        self.bins[i] += 1
        self.n += 1
        self.max = max(self.max, dt)

    def quantile(self, q: float) -> float | None:
        """The q-quantile [s] (upper edge of its bin, never above the maximum); None when empty."""
        if not self.n:
            return None
        rank, seen = q * self.n, 0
        for i, c in enumerate(self.bins):
            seen += c
            if seen >= rank and c:
                return min(LO * 10 ** (i / PER_DECADE), self.max)
        return self.max

    def report(self) -> dict:
        """{n, p50, p99, max} [s] (None when empty), for a role's counters."""
        r = lambda x: None if x is None else round(x, 6)
        return dict(
            n=self.n, p50=r(self.quantile(0.5)), p99=r(self.quantile(0.99)), max=r(self.max) if self.n else None
        )
