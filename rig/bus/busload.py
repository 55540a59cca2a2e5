"""Bus-load history of the broker: busy time in 10 ms bins, the last 2 s kept (time as input)."""

from __future__ import annotations

#: Bins of the bus-load history: 10 ms each, 2 s kept.
BIN_S = 0.01
NBINS = 200
#: Longest window a ``stats`` request may ask for.
MAX_WINDOW_S = BIN_S * (NBINS - 1)


class LoadHistory:
    """Busy seconds per 10 ms bin of wall time, in a ring of :data:`NBINS` bins.

    >>> h = LoadHistory()
    >>> h.add(100.005, 0.002)
    >>> round(h.load_pct(100.01, 0.02), 6)
    20.0
    """

    def __init__(self) -> None:
        self.bins = [0.0] * NBINS
        self.bin_ids = [-1] * NBINS

    def add(self, t_end: float, dur_s: float) -> None:
        """Count ``dur_s`` busy seconds in the bin of ``t_end``."""
        b = int(t_end / BIN_S)
        j = b % NBINS
        if self.bin_ids[j] != b:
            self.bin_ids[j] = b
            self.bins[j] = 0.0
        self.bins[j] += dur_s

    def load_pct(self, now: float, window_s: float = 1.0) -> float:
        """Per cent of the last ``window_s`` seconds the bus was busy (10 ms resolution)."""
        b_now = int(now / BIN_S)
        nb = max(1, int(round(window_s / BIN_S)))
        first = b_now - nb + 1
        busy = 0.0
        for j in range(NBINS):
            if first <= self.bin_ids[j] <= b_now:
                busy += self.bins[j]
        span = now - first * BIN_S
        return 100.0 * busy / span if span > 0 else 0.0


__all__ = ["BIN_S", "LoadHistory", "MAX_WINDOW_S", "NBINS"]
