"""Recording events: ``rig KIND key=value ...`` lines, stamped in time, and the fault intervals
they describe (see :mod:`rig.recorder`)."""

from __future__ import annotations

import json
import math
import shlex
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Mapping, Sequence

EVENT_PREFIX = "rig "


@dataclass
class Event:
    """One stamped event.

    Attributes
    ----------
    t : float
        Time in seconds, on the same clock as the frames of the recording.
    kind : str
        ``fault-inject``, ``fault-clear``, ``gap``, ...
    fields : dict of str -> str
    """

    t: float
    kind: str
    fields: dict[str, str] = field(default_factory=dict)

    def text(self) -> str:
        return format_event(self.kind, self.fields)

    def get_float(self, key: str, default: float | None = None) -> float | None:
        try:
            return float(self.fields[key])
        except (KeyError, ValueError):
            return default


def format_event(kind: str, fields: Mapping[str, Any] | None = None) -> str:
    """``rig KIND k=v ...``; values with spaces or quotes are shell-quoted."""
    parts = [EVENT_PREFIX + kind]
    for k, v in (fields or {}).items():
        if v is None:
            continue
        if isinstance(v, float):
            v = f"{v:.6g}"
        parts.append(f"{k}={shlex.quote(str(v))}")
    return " ".join(parts)


def parse_event(text: str, t: float) -> Event | None:
    """The event in ``text`` (``rig KIND k=v ...``), or None when the text is not a rig event."""
    text = text.strip()
    if not text.startswith(EVENT_PREFIX):
        return None
    try:
        words = shlex.split(text[len(EVENT_PREFIX):])
    except ValueError:
        return None
    if not words:
        return None
    fields = {}
    for w in words[1:]:
        k, sep, v = w.partition("=")
        if sep:
            fields[k] = v
    return Event(t, words[0], fields)


def event_json(ev: Event) -> str:
    """One line of an events file: ``{"t": 1797623147.260486, "kind": "fault-inject", "fields":
    {"fault": "loe", ...}}`` (``t`` in seconds on the frames' clock, to the microsecond)."""
    return json.dumps({"t": round(ev.t, 6), "kind": ev.kind, "fields": dict(ev.fields)}, separators=(", ", ": "))


def parse_event_json(line: str) -> Event | None:
    """The event of one events-file line, or None for a line that is not one (torn, foreign)."""
    try:
        obj = json.loads(line)
    except ValueError:
        return None
    if not isinstance(obj, dict):
        return None
    t, kind, fields = obj.get("t"), obj.get("kind"), obj.get("fields", {})
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        return None
    if not isinstance(kind, str) or not kind or not isinstance(fields, dict):
        return None
    return Event(float(t), kind, {str(k): str(v) for k, v in fields.items()})


# --------------------------------------------------------------------------- fault intervals


@dataclass
class FaultInterval:
    """A fault in effect from ``t0`` to ``t1`` (seconds, the recording's clock)."""

    t0: float
    t1: float
    fault: str
    target: str
    label: str
    intermittent: bool = False
    open_end: bool = False


def fault_intervals(events: Sequence[Event], t_end: float) -> list[FaultInterval]:
    """Fault intervals from stamped events: an inject opens one, a matching clear (or clear-all,
    or its ``duration_ms``) closes it; one still open at the end runs to ``t_end``.

    Refused or unauthenticated injections (``auth`` other than ok/unchecked) open nothing.
    """
    open_: dict[tuple[str, str], FaultInterval] = {}
    out: list[FaultInterval] = []

    def close(key, t):
        iv = open_.pop(key)
        iv.t1 = max(min(iv.t1, t), iv.t0)
        iv.open_end = False
        out.append(iv)

    for ev in sorted(events, key=lambda e: e.t):
        # expire timed faults before this event
        for key in [k for k, iv in open_.items() if not iv.open_end and iv.t1 <= ev.t]:
            out.append(open_.pop(key))
        if ev.kind == "fault-inject":
            if ev.fields.get("auth", "unchecked") not in ("ok", "unchecked"):
                continue
            key = (ev.fields.get("fault", "?"), ev.fields.get("target", "?"))
            if key in open_:
                close(key, ev.t)
            dur = ev.get_float("duration_ms", 0.0) or 0.0
            label = f"{key[0]} {key[1]}"
            if "value" in ev.fields:
                label += f" {ev.fields['value']}"
            iv = FaultInterval(ev.t, ev.t + dur / 1000.0 if dur else t_end, key[0], key[1], label,
                               intermittent="on_ms" in ev.fields, open_end=not dur)
            open_[key] = iv
        elif ev.kind == "fault-clear":
            key = (ev.fields.get("fault", "?"), ev.fields.get("target", "?"))
            if key in open_:
                close(key, ev.t)
        elif ev.kind == "fault-clear-all":
            for key in list(open_):
                close(key, ev.t)
    for key in list(open_):
        iv = open_.pop(key)
        iv.t1 = min(iv.t1, t_end) if not iv.open_end else t_end
        out.append(iv)
    return sorted(out, key=lambda iv: iv.t0)
