"""Statistics of the benchmark: percentiles, the merge of sub-windows, counter deltas, goals.

Pure functions of the samples and counters they are given; nothing here opens a file or a bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any
from collections.abc import Iterable, Sequence

import numpy as np

#: The goals the bench checks: the schedule issue's (slot offset p99 <= 150 us and <= 1.5x the bare
#: loop's p99 in the same run, sensor-to-demand latency p99 <= 5 ms, the whole rig <= 35 % of one
#: core; until 2026-12-22 the bench checked the earlier 300 us, 2x and 60 %) and the campaign
#: issue's lockstep speed.
GOAL_SLOT_P99_US = 150.0
GOAL_RATIO_P99 = 1.5
GOAL_LATENCY_P99_MS = 5.0
GOAL_CPU_PCT = 35.0
GOAL_LOCKSTEP_X = 20.0
#: The overrun goal is over this many seconds (10 min): only a soak this long checks it.
GOAL_OVERRUN_WINDOW_S = 600.0

#: The figures of no samples.
NO_SAMPLES: dict[str, Any] = {"p50": None, "p99": None, "max": None, "n": 0}


def rounded(x: Any, nd: int = 1) -> float | None:
    """``x`` rounded to ``nd`` decimals; None for None and for a value that is not finite."""
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def pct(values: Any, scale: float = 1.0) -> dict[str, Any]:
    """``{"p50", "p99", "max", "n"}`` of ``values`` times ``scale`` (None without samples).

    Examples
    --------
    >>> pct([1.0, 2.0, 3.0, 4.0, 100.0])["max"], pct([])["p99"]
    (100.0, None)
    """
    v = np.asarray(values, dtype=float).ravel() * scale
    v = v[np.isfinite(v)]
    if v.size == 0:
        return dict(NO_SAMPLES)
    p50, p99 = np.percentile(v, (50, 99))
    return {"p50": rounded(p50), "p99": rounded(p99), "max": rounded(v.max()), "n": int(v.size)}


def ratio(num: float | None, den: float | None, nd: int = 2) -> float | None:
    """``num / den`` rounded (None when either is missing or ``den`` is zero)."""
    return rounded(num / den, nd) if num is not None and den else None


def merge_windows(exact: Any, covered: bool, windows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Figures of a whole measurement window from raw samples and, where those do not reach
    back to its start, window summaries.

    Parameters
    ----------
    exact : array_like
        The raw samples inside the window that are still available.
    covered : bool
        The raw samples reach back to the start of the window: their percentiles are exact.
    windows : sequence of dict
        ``{"p50", "p99", "max", "n"}`` summaries of sub-windows lying inside the window (the
        nodes' metrics files), used when ``covered`` is false.

    Returns
    -------
    dict
        ``p50``, ``p99``, ``max``, ``n`` (raw samples used) and ``exact``. Not covered: ``max``
        is the largest of all, ``p99`` the largest p99 (for a mixture of sub-windows each with at
        most 1 % of its samples above its p99, at most 1 % of all samples lie above the largest:
        an upper bound), ``p50`` the median of the p50s; ``windows`` says how many were merged.
        Not covered and no windows: the figures of the raw samples there are (the end of the
        window), ``exact`` false.
    """
    ex = pct(exact)
    ws = [w for w in windows if w and w.get("p99") is not None] if not covered else []
    if not ws:
        return {**ex, "exact": bool(covered), "windows": 0}
    if ex["n"]:
        ws = ws + [ex]
    return {"p50": rounded(float(np.median([w["p50"] for w in ws]))), "p99": rounded(max(w["p99"] for w in ws)),
            "max": rounded(max(w["max"] for w in ws)), "n": ex["n"], "exact": False, "windows": len(ws)}


# --------------------------------------------------------------------------- counters
def counter(m: dict[str, Any] | None, key: str) -> int | None:
    """The counter ``key`` of one metrics reading (top level, else under ``counts``)."""
    if not m:
        return None
    v = m.get(key)
    if v is None:
        v = (m.get("counts") or {}).get(key)
    return int(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def delta(a: dict[str, Any] | None, b: dict[str, Any] | None, key: str) -> int | None:
    """How much the counter ``key`` grew from reading ``a`` to ``b`` (None: a restart between)."""
    x, y = counter(a, key), counter(b, key)
    if x is None or y is None or (a or {}).get("pid") != (b or {}).get("pid"):
        return None
    return y - x


def total(xs: Iterable[int | None]) -> int | None:
    """The sum, or None when any term is unknown."""
    xs = list(xs)
    return None if any(x is None for x in xs) else int(sum(xs))


# --------------------------------------------------------------------------- raw samples
@dataclass(frozen=True)
class Samples:
    """Raw samples of one kind inside a window, in microseconds."""

    values_us: np.ndarray
    #: The samples reach back to the start of the window.
    covered: bool
    #: Seconds between the first and the last sample inside the window.
    span_s: float


def window_samples(dump: dict[str, Any] | None, key: str, t0: float, t1: float) -> Samples:
    """Raw samples of ``key`` of a node's sample dump in [t0, t1], scaled to microseconds."""
    if not dump or key not in dump:
        return Samples(np.zeros(0), False, 0.0)
    t = np.asarray(dump[key]["t"], dtype=float)
    v = np.asarray(dump[key]["v"], dtype=float)
    sel = (t >= t0) & (t <= t1)
    covered = bool(t.size) and float(t.min()) < t0
    span = float(t[sel].max() - t[sel].min()) if sel.any() else 0.0
    return Samples(v[sel] * 1e6, covered, span)


# --------------------------------------------------------------------------- goals
def goal(value: Any, limit: float, le: bool = True, checkable: bool = True) -> dict[str, Any]:
    """``{"value", "goal", "met"}``: met is None when not checkable or without a value."""
    if not checkable:
        return {"value": value, "goal": limit, "met": None}
    met = None if value is None else (value <= limit if le else value >= limit)
    return {"value": value, "goal": limit, "met": met}


def goals(res: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each goal of issue 9 with its value and whether it is met (None: not checked)."""
    window = res.get("window_s") or 0.0
    return {
        "slot_p99_us": goal(res["slot_offset_us"]["p99"], GOAL_SLOT_P99_US),
        "ratio_p99": goal(res["ratio_p99"], GOAL_RATIO_P99),
        "latency_p99_ms": goal(res["latency_ms"]["p99"], GOAL_LATENCY_P99_MS),
        "cpu_total_pct": goal(res["cpu_pct"].get("total"), GOAL_CPU_PCT),
        "lockstep_x_realtime": goal(res["lockstep_x_realtime"], GOAL_LOCKSTEP_X, le=False),
        "plant_overruns_10min": goal(res["plant_overruns"], 0, checkable=window >= GOAL_OVERRUN_WINDOW_S - 1.0),
    }
