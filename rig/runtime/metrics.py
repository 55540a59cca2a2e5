"""The runtime's own figures for one node: counters, timing windows, lost slots, and a limiter
that logs a kind of problem at most once a second (inside the loop nothing raises per frame)."""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import Any
from collections.abc import Iterable

from rig.metrics import BlockMax, Rolling
from rig.runtime.frames import LostSlot
from rig.runtime.tracemark import TraceMarks

log = logging.getLogger("rig.runtime")

#: Lost slots kept (time, window, lateness) for the metrics' ``lost_recent``.
LOST_RECENT_MAX = 32

#: The counters of the metrics' ``counts``, in the order they are written.
COUNT_KEYS = (
    "lost_slots", "guardian_refusals", "late_steps", "overruns", "empty_slots",
    "silenced_slots", "steps", "step_errors", "tx_frames", "tx_errors", "ref_missing",
    "ref_sent", "late_refs", "late_handovers", "takeovers", "yields", "dual_master_refs", "foreign_refs",
    "bad_refs", "event_overflow", "events_sent", "babble_frames", "babble_backoffs", "input_overflow",
    "metrics_dropped", "unknown_frames", "filtered_frames", "cmd_refused", "bus_reconnects",
)

#: timing windows of the metrics: (key in the metrics, attribute of :class:`ShellMetrics`)
WINDOWS = (("slot_offset_us", "slot_offset"), ("ref_jitter_us", "ref_jitter"), ("tet_us", "tet"),
           ("bus_offset_us", "bus_offset"), ("wake_error_us", "wake_error"), ("spin_us", "spin"),
           ("loop_busy_us", "loop_busy"), ("metrics_write_us", "metrics_write"), ("gc_us", "gc_time"),
           ("sleep_late_us", "sleep_late"))

#: the windows whose raw samples a benchmark dump holds
SAMPLE_WINDOWS = ("slot_offset", "bus_offset", "wake_error", "spin", "tet", "ref_jitter", "sleep_late")


class Limiter:
    """Log a kind of problem at most once per ``every_s`` seconds (of the caller's clock)."""

    def __init__(self, every_s: float = 1.0):
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    def __call__(self, key: str, now: float, msg: str, *args: Any, level: int = logging.WARNING) -> None:
        last = self._last.get(key)
        if last is not None and now - last < self.every_s:
            self.suppressed[key] = self.suppressed.get(key, 0) + 1
            return
        n = self.suppressed.pop(key, 0)
        self._last[key] = now
        log.log(level, msg + (f" (+{n} more since)" if n else ""), *args)


class ShellMetrics:
    """Counters and timing windows of one node's runtime (seconds in, microseconds out)."""

    def __init__(self, rate_hz: float, buses: Iterable[str]):
        self.slot_offset = Rolling(60.0, 16384)
        self.bus_offset = Rolling(60.0, 16384)
        #: real time only: how late the OS woke the runner before a Tx trigger's spin, and how long
        #: it then spun
        self.wake_error = Rolling(60.0, 16384)
        self.spin = Rolling(60.0, 16384)
        #: real time only: work between two waits of the runner's loop, and metrics writes
        self.loop_busy = Rolling(60.0, 16384)
        self.metrics_write = Rolling(60.0, 1024)
        self.gc_time = Rolling(60.0, 4096)
        self.sleep_late = Rolling(60.0, 16384)
        self.ref_jitter = Rolling(60.0, 8192)
        self.tet = Rolling(60.0, min(16384, max(1024, int(rate_hz * 60) + 16)))
        self.tet_block = BlockMax(1.0)
        self.counts: dict[str, int] = {k: 0 for k in COUNT_KEYS}
        self.tx_by_bus: dict[str, int] = {b: 0 for b in buses}
        self.lost_recent: deque[LostSlot] = deque(maxlen=LOST_RECENT_MAX)
        self._summary_cache: dict[str, dict[str, Any]] = {}
        self._summary_t: dict[str, float] = {}
        #: the node's trace marks (off until ``rig trace`` runs; the shell names them)
        self.marks = TraceMarks("", None)

    def count(self, key: str, n: int = 1) -> None:
        self.counts[key] += n

    def lost(self, t: float, window: str, late_s: float, *, cc: int, enable_s: float, served: bool = True) -> None:
        """A slot was lost: its trigger at ``t`` was served ``late_s`` late (``served`` False:
        never served, the next cycle opened ``late_s`` after it), beyond its Tx enable."""
        self.counts["lost_slots"] += 1
        self.lost_recent.append(LostSlot(t, window, late_s if served else None))
        if self.marks.on:
            self.marks.mark("lost", win=window, cc=cc, planned=t, late_us=round(late_s * 1e6),
                            enable_us=round(enable_s * 1e6))

    def sent(self, bus: str) -> None:
        self.counts["tx_frames"] += 1
        self.tx_by_bus[bus] = self.tx_by_bus.get(bus, 0) + 1

    def rt_metrics(self) -> dict[str, float]:
        """The figures a node receives through its ``rt_metrics`` hook (see :class:`rig.node.Node`)."""
        return {"overruns": self.counts["overruns"], "tet_max_us": self.tet_block.value * 1e6}

    def summaries(self, now: float, budget: int | None = None) -> dict[str, dict[str, Any]]:
        """p50/p99/max of every timing window. With ``budget``, only that many windows (those
        summarised longest ago) are recomputed and the others repeat their last figures, so
        that one metrics write stays short (the real-time runner writes between Tx triggers)."""
        cache = self._summary_cache
        order = sorted(WINDOWS, key=lambda kw: self._summary_t.get(kw[0], -math.inf))
        for i, (key, attr) in enumerate(order):
            if budget is not None and i >= budget and key in cache:
                continue
            cache[key] = getattr(self, attr).summary(now, 1e6)
            self._summary_t[key] = now
        return cache

    def timing(self, now: float, budget: int | None = None) -> dict[str, dict[str, Any]]:
        """The timing windows as the metrics file holds them (``tet_us`` without ``n``)."""
        sums = self.summaries(now, budget)
        out = {key: dict(sums[key]) for key, _ in WINDOWS}
        out["tet_us"] = {k: v for k, v in sums["tet_us"].items() if k != "n"}
        return out

    def samples(self) -> dict[str, Any]:
        """Raw samples of the timing windows (``t``, seconds) and the counters, for benchmarks."""
        out: dict[str, Any] = {}
        for key in SAMPLE_WINDOWS:
            t, v = getattr(self, key).items()
            out[key] = {"t": t.tolist(), "v": v.tolist()}
        out["counts"] = dict(self.counts)
        return out
