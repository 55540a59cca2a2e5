"""Campaign metrics: the figures of one cell, computed on its run's trace (:class:`rig.scenario.Trace`).

The signals are the profile's named quantities or ``MESSAGE.SIGNAL`` of the DBC, as in a
scenario's checks; the campaign file says which (see :class:`rig.campaign.spec.Metric`).

>>> import numpy as np
>>> iae(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 1.0]), np.array([0.0, 2.0]), np.array([0.0, 0.0]), 0.0, 2.0)
1.5
"""

from __future__ import annotations

import math

import numpy as np

from rig.campaign.spec import Metric
from rig.scenario.checks import settling_time
from rig.scenario.trace import Trace, smooth


def _window(t, v, a: float, b: float):
    m = (t >= a) & (t <= b)
    return t[m], v[m]


def held(t_ref, v_ref, t):
    """The reference as a zero-order hold at times ``t`` (its last value at or before each; the
    first value before it starts)."""
    if not len(t_ref):
        return np.zeros_like(t)
    i = np.searchsorted(t_ref, t, side="right") - 1
    return v_ref[np.clip(i, 0, len(v_ref) - 1)]


def iae(t, v, t_ref, v_ref, a: float, b: float) -> float:
    """Integral of ``|v - ref|`` over ``[a, b]`` (trapezoidal; ``ref`` held between its samples)."""
    t, v = _window(t, v, a, b)
    if len(t) < 2:
        return math.nan
    e = np.abs(v - held(t_ref, v_ref, t))
    return float(np.sum((e[1:] + e[:-1]) * np.diff(t)) / 2.0)


def time_at_limit(series: list[tuple[np.ndarray, np.ndarray]], limit: float, a: float, b: float) -> float:
    """Seconds in ``[a, b]`` during which any of the series has ``|value| >= limit`` (each sample
    holds until the next)."""
    edges: list[tuple[float, float]] = []
    for t, v in series:
        t, v = _window(t, v, a, b)
        if len(t) < 2:
            continue
        at = np.abs(v[:-1]) >= limit
        edges += [(float(s), float(e)) for s, e in zip(t[:-1][at], t[1:][at])]
    total, end = 0.0, -math.inf
    for s, e in sorted(edges):  # the union of the intervals
        if e <= end:
            continue
        total += e - max(s, end)
        end = e
    return total


def compute(m: Metric, trace: Trace, duration_s: float) -> float | None:
    """The value of one metric (None: no value, e.g. a settling that never comes)."""
    a, b = m.from_s, (m.to_s or duration_s + 1.0)
    if m.kind == "time_at_limit":
        names = list(m.signals) or [m.signal]
        return round(time_at_limit([trace.signal(s) for s in names], m.limit, a, b), 6)
    t, v = trace.signal(m.signal)
    v = smooth(t, v, m.smooth_s)
    if m.kind == "iae":
        if isinstance(m.reference, str):
            tr, vr = trace.signal(m.reference)
        else:
            tr, vr = np.array([0.0]), np.array([float(m.reference)])
        out = iae(t, v, tr, vr, a, b)
    elif m.kind == "settling_time":
        out = settling_time(t, v, m.step_at_s, m.step, m.tol_frac)
    else:  # peak
        _, w = _window(t, v, a, b)
        out = float(np.nanmax(np.abs(w - m.about))) if len(w) else math.nan
    if out is None or math.isnan(out):
        return None
    return round(float(out), 6)


def within(m: Metric, value: float | None) -> bool:
    """The metric obeys its limit (a missing value obeys only no limit)."""
    if math.isinf(m.max):
        return True
    return value is not None and value <= m.max


__all__ = ["compute", "held", "iae", "time_at_limit", "within"]
