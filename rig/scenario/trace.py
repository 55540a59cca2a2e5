"""The trace of a scenario run: decoded frames by message, and the named quantities read from them.

The named quantities (``nh``, ``pi_t``, ``wf_cmd``...) are the profile's
(:attr:`rig.profile.Profile.signals`): a message and signal, scaled to % change from a design
value (:attr:`rig.profile.Profile.design_values`), guarded by a validity signal.
"""

from __future__ import annotations

import math
from typing import Any
from collections.abc import Mapping

import can

from rig import profile
from rig.dbc import Codec
from rig.errors import UsageError
from rig.profile import SignalRef


def validity_of(signals: Mapping[str, SignalRef]) -> dict[tuple[str, str], str]:
    """(message, signal) -> the validity bit that must be 1 for a sample of it to count."""
    return {(q.message, q.signal): q.validity for q in signals.values() if q.validity}


def member_ids(cfg) -> tuple[int, ...]:
    return tuple(n.node_id for n in cfg.nodes.values() if n.node_id)


def design_values(cfg: Any) -> dict[str, float]:
    """Design values of the named quantities (the profile's, from the configuration)."""
    return profile.load().design_values(cfg)


class Trace:
    """Decoded frames of a run, by message name, with times relative to the run's start.

    Only frames of the ``decode_buses`` are decoded (the DCS bus: the harness is raw counts at
    4,000 frames/s and is kept in the recording file); frames that do not decode are counted.
    """

    def __init__(self, codecs: dict[str, Codec], design: dict[str, float], decode_buses=("dcs",),
                 member_ids: tuple[int, ...] = (), signals: Mapping[str, SignalRef] | None = None):
        self.codecs = codecs
        self.design = design
        #: The named quantities (default: the installed profile's).
        self.signals = dict(profile.load().signals if signals is None else signals)
        #: (message, signal) -> the validity bit that must be 1 for a sample to count
        self.validity = validity_of(self.signals)
        #: node ids of the scheduled nodes (for the membership check)
        self.member_ids = tuple(member_ids)
        self.decode_buses = set(decode_buses)
        self.t0: float | None = None
        self.series: dict[str, tuple[list[float], list[dict]]] = {}
        self.frames = 0
        self.bad = 0
        self.events: list[tuple[float, str, str]] = []

    def on_frame(self, bus: str, t: float, msg: can.Message) -> None:
        self.frames += 1
        if self.t0 is None or bus not in self.decode_buses or t < self.t0:
            return
        d = self.codecs[bus].decode(msg)
        if d.status not in ("ok", "auth", "replay", "stale"):
            self.bad += 1
            return
        ts, vs = self.series.setdefault(d.name, ([], []))
        ts.append(t - self.t0)
        vs.append(d.signals)

    def event(self, t: float, kind: str, text: str) -> None:
        self.events.append((t - (self.t0 or t), kind, text))

    def signal(self, ref: str):
        """``(t, v)`` numpy arrays of a named quantity or ``MESSAGE.SIGNAL``."""
        import numpy as np

        if ref in self.signals:
            q = self.signals[ref]
            msg, sig, dkey = q.message, q.signal, q.design
        elif "." in ref:
            msg, _, sig = ref.partition(".")
            dkey = None
        else:
            raise UsageError(f"signal {ref!r}: expected one of {', '.join(self.signals)} or MESSAGE.SIGNAL")
        ts, vs = self.series.get(msg, ([], []))
        valid = self.validity.get((msg, sig))
        if valid is not None:  # a sample its DAQ node flagged invalid is not a measurement
            keep = [i for i, s in enumerate(vs) if s.get(valid, 1)]
            ts, vs = [ts[i] for i in keep], [vs[i] for i in keep]
        t = np.asarray(ts, dtype=float)
        v = np.asarray([s.get(sig, math.nan) for s in vs], dtype=float)
        if dkey is not None:
            v = (v / self.design[dkey] - 1.0) * 100.0
        return t, v


def smooth(t, v, window_s: float):
    """A moving mean of ``v`` over ``window_s`` (the ends kept as they are)."""
    import numpy as np

    if window_s <= 0 or len(v) < 2:
        return v
    dt = float(np.median(np.diff(t))) if len(t) > 1 else window_s
    n = max(1, int(round(window_s / dt)))
    if n <= 1:
        return v
    k = np.ones(n) / n
    out = np.convolve(v, k, mode="same")
    out[: n // 2] = v[: n // 2]
    out[len(v) - n // 2:] = v[len(v) - n // 2:]
    return out


def window_mean(t, v, a: float, b: float) -> float:
    """The mean of ``v`` over ``a <= t < b`` (nan when there is no sample)."""
    import numpy as np

    m = (t >= a) & (t < b)
    return float(np.mean(v[m])) if m.any() else math.nan


__all__ = ["Trace", "design_values", "member_ids", "smooth", "validity_of", "window_mean"]
