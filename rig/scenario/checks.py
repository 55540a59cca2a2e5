"""Scenario checks and figures: each ``[[checks]]`` entry evaluated on a run's trace and metrics.

``figures.steady_state_pct`` is, for each of the profile's steady-state quantities
(:attr:`rig.profile.Profile.steady_keys`), the mean over the run's last second minus the mean
over the second before the first setpoint command, in % of design.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from rig import profile
from rig.errors import UsageError
from rig.scenario.spec import CHECK_KINDS, Check, Scenario
from rig.scenario.trace import Trace, smooth, window_mean


@dataclass
class CheckResult:
    name: str
    kind: str
    passed: bool
    value: Any
    limit: str
    detail: str = ""



def first_setpoint_s(sc: Scenario) -> float | None:
    ts = [a.at_s for a in sc.actions if a.setpoint is not None]
    return min(ts) if ts else None


def compute_figures(trace: Trace, sc: Scenario) -> dict[str, Any]:
    d = sc.scenario.duration_s
    t_sp = first_setpoint_s(sc)
    steady: dict[str, float | None] = {}
    base_win = (t_sp - 1.0, t_sp) if t_sp is not None else (0.0, 1.0)
    for k in profile.load().steady_keys:
        t, v = trace.signal(k)
        a = window_mean(t, v, *base_win)
        b = window_mean(t, v, d - 1.0, d + 1.0)
        steady[k] = None if math.isnan(a) or math.isnan(b) else round(b - a, 4)
    fig: dict[str, Any] = {"steady_state_pct": steady, "frames": trace.frames, "bad_frames": trace.bad}
    if t_sp is not None:
        t, v = trace.signal("pi_t")
        step = next(a.setpoint.get("pi_t_pct", 0.0) for a in sc.actions if a.at_s == t_sp and a.setpoint)
        if step:
            # with the smoothing of the scenario's own settle check on pi_t (sensor noise alone
            # can poke out of a 5 % band), so that the figure and the check agree
            smooth_s = next((c.smooth_s for c in sc.checks if c.kind == "settle" and c.signal == "pi_t"), 0.0)
            fig["pi_t_settling_time_s"] = settling_time(t, smooth(t, v, smooth_s), t_sp, step, 0.05)
    return fig


def settling_time(t, v, t_step: float, step: float, tol_frac: float) -> float | None:
    """The last time after ``t_step`` at which ``v`` is outside ``tol_frac`` x ``|step|`` of its baseline
    (the mean over the second before ``t_step``) plus ``step``, from ``t_step``; 0 when it never
    leaves the band, None when it is still outside at the end (or there are no samples)."""
    import numpy as np

    base = window_mean(t, v, t_step - 1.0, t_step)
    if math.isnan(base):
        return None
    m = t >= t_step
    if not m.any():
        return None
    err = np.abs(v[m] - (base + step)) > tol_frac * abs(step)
    tt = t[m]
    if not err.any():
        return 0.0
    last_out = tt[np.nonzero(err)[0][-1]]
    if last_out >= tt[-1]:
        return None  # never settled
    return round(float(last_out - t_step), 4)


def evaluate(c: Check, trace: Trace, sc: Scenario, m0: dict, m1: dict) -> CheckResult:
    import numpy as np

    d = sc.scenario.duration_s
    if c.kind in ("band", "span"):
        # the signal's extremes over [from_s, to_s]: inside [lo, hi] (band), or moving by at most
        # max_span (span)
        t, v = trace.signal(c.signal)
        v = smooth(t, v, c.smooth_s)
        to = c.to_s or d + 1.0
        m = (t >= c.from_s) & (t <= to)
        lim = (f"[{c.lo:g}, {c.hi:g}]" if c.kind == "band" else f"max - min <= {c.max_span:g}") \
            + f" from {c.from_s:g} s" + (f" to {c.to_s:g} s" if c.to_s else "")
        if not m.any():
            return CheckResult(c.title, c.kind, False, None, lim, "no samples in the interval")
        lo, hi = float(np.nanmin(v[m])), float(np.nanmax(v[m]))
        if c.kind == "band":
            return CheckResult(c.title, c.kind, lo >= c.lo and hi <= c.hi, {"min": round(lo, 5), "max": round(hi, 5)}, lim)
        return CheckResult(c.title, c.kind, hi - lo <= c.max_span,
                           {"span": round(hi - lo, 5), "min": round(lo, 5), "max": round(hi, 5)}, lim)
    if c.kind == "settle":
        t, v = trace.signal(c.signal)
        v = smooth(t, v, c.smooth_s)
        st = settling_time(t, v, c.step_at_s, c.step, c.tol_frac)
        base = window_mean(t, v, c.step_at_s - 1.0, c.step_at_s)
        m = t >= c.step_at_s + c.by_s
        err = float(np.nanmax(np.abs(v[m] - (base + c.step)))) if m.any() else math.nan
        ok = st is not None and st <= c.by_s and err <= c.tol_frac * abs(c.step)
        return CheckResult(c.title, c.kind, ok, {"settling_time_s": st, "max_error_after": round(err, 5)},
                           f"within {c.tol_frac * 100:g} % of the {c.step:g} step by {c.by_s:g} s")
    if c.kind == "steady_state":
        val = compute_figures(trace, sc)["steady_state_pct"][c.signal]
        ok = val is not None and abs(val - c.expected) <= c.tol
        return CheckResult(c.title, c.kind, ok, val, f"{c.expected:g} ± {c.tol:g} %")
    if c.kind == "no_lost_slots":
        lost = {n: (m1.get(n, {}).get("lost_slots") or 0) - (m0.get(n, {}).get("lost_slots") or 0) for n in m1}
        total = sum(lost.values())
        if not c.max_frac:
            return CheckResult(c.title, c.kind, total == 0, {"lost_slots": total, **{k: v for k, v in lost.items() if v}}, "0")
        # scheduled slots in the run: one per member per REF seen
        slots = len(trace.series.get("REF", ([], []))[0]) * max(1, len(trace.member_ids))
        frac = total / slots if slots else math.inf
        return CheckResult(c.title, c.kind, frac <= c.max_frac,
                           {"lost_slots": total, "of": slots, "pct": round(100 * frac, 3) if slots else None,
                            **{k: v for k, v in lost.items() if v}}, f"<= {100 * c.max_frac:g} % of the slots")
    if c.kind == "full_membership":
        ts, vs = trace.series.get("REF", ([], []))
        want = sum(1 << i for i in trace.member_ids)
        bad = [t for t, s in zip(ts, vs) if t >= c.from_s and (int(s.get("MEMBERSHIP", 0)) & want) != want]
        if not c.max_frac:
            return CheckResult(c.title, c.kind, bool(ts) and not bad, {"refs": len(ts), "incomplete": len(bad)},
                               f"every REF from {c.from_s:g} s")
        n = sum(1 for t in ts if t >= c.from_s)
        frac = len(bad) / n if n else math.inf
        return CheckResult(c.title, c.kind, bool(n) and frac <= c.max_frac,
                           {"refs": len(ts), "incomplete": len(bad), "pct": round(100 * frac, 3) if n else None},
                           f"<= {100 * c.max_frac:g} % of the REFs from {c.from_s:g} s incomplete")
    if c.kind == "no_refused_commands":
        ts, vs = trace.series.get("CORE_STATUS", ([], []))
        if not vs:
            return CheckResult(c.title, c.kind, False, None, "0", "no CORE_STATUS frames")
        first, last = int(vs[0].get("REFUSALS", 0)), int(vs[-1].get("REFUSALS", 0))
        n = (last - first) % 256
        return CheckResult(c.title, c.kind, n == 0, n, "0")
    raise UsageError(f"check kind {c.kind!r}: expected one of {', '.join(CHECK_KINDS)}")


__all__ = ["CheckResult", "compute_figures", "evaluate", "first_setpoint_s", "settling_time"]
