"""What an operator types for a fault, parsed and checked against the catalogue.

``rig fault inject`` and the live console (:mod:`rig.console`) both turn the texts of a fault,
a target, a value with its unit, ``--for`` and ``--intermittent`` into a checked
:class:`rig.faults.FaultRequest` here, so a bad input gets the same one line from either.
:func:`catalogue_json` is the catalogue with each parameter's range resolved per target
(``rig fault list --json``, the console's fault form).
"""

from __future__ import annotations

import difflib
import math
import re
from typing import Any

from rig.errors import UsageError

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_NUM_UNIT_RE = re.compile(rf"^\s*({_NUM})\s*([^\d\s].*?)?\s*$")


def _hint(name: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.5)
    return f' (did you mean "{close[0]}"?)' if close else ""


def resolve(cat, fault: str, target: str):
    """(FaultSpec, Target) by name, with double-quoted "did you mean" errors."""
    from rig.faults import FaultRejected

    names = cat.fault_names()
    if fault not in names and not fault.isdigit():
        raise UsageError(f'unknown fault "{fault}"{_hint(fault, names) or "; `rig fault list` shows them"}')
    specs = [f for f in cat.faults() if f.name == fault] if not fault.isdigit() else []
    targets = cat.target_names()
    if target not in targets and not target.isdigit():
        kinds = {k for f in specs for k in f.kinds}
        fits = [t.name for t in cat.targets() if t.kind in kinds]
        hint = _hint(target, fits) or _hint(target, targets)
        raise UsageError(f'unknown target "{target}"{hint or "; `rig fault list` shows them"}')
    try:
        t = cat.target(target)
        if specs and not any(f.applies_to(t) for f in specs):
            kinds = sorted({k for f in specs for k in f.kinds})
            fits = [x.name for x in cat.targets() if x.kind in kinds]
            raise UsageError(f'fault "{fault}" applies to {"/".join(kinds)} targets ({", ".join(fits)}), '
                             f'got "{t.name}" ({t.kind})')
        return cat.fault(fault, t), t
    except FaultRejected as exc:
        raise UsageError(exc.message) from None


def parse_quantity(text: str, what: str, unit: str) -> float:
    """A number, optionally followed by ``unit`` (``5%``, ``20 ms``)."""
    m = _NUM_UNIT_RE.match(str(text))
    if m is None:
        raise UsageError(f'{what}: expected a number{" in " + unit if unit else ""}, got "{text}"')
    v = float(m.group(1))
    suffix = (m.group(2) or "").strip()
    if suffix and suffix.lower() != unit.lower():
        raise UsageError(f'{what}: expected a number{" in " + unit if unit else " without a unit"}, got "{text}"')
    if not math.isfinite(v):
        raise UsageError(f'{what}: expected a finite number, got "{text}"')
    return v


def parse_seconds(text: str, opt: str, *, allow_zero: bool) -> float:
    """``2``, ``2s``, ``500ms`` -> seconds."""
    m = _NUM_UNIT_RE.match(str(text))
    unit = (m.group(2) or "s").strip().lower() if m else ""
    if m is None or unit not in ("s", "ms"):
        raise UsageError(f'{opt}: expected seconds such as 2, 2s or 500ms, got "{text}"')
    v = float(m.group(1)) / (1000.0 if unit == "ms" else 1.0)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise UsageError(f'{opt}: expected seconds {">= 0" if allow_zero else "> 0"}, got "{text}"')
    return v


def parse_intermittent(text: str) -> tuple[float, float]:
    """``100/400`` (or ``100ms/400ms``) -> (on_ms, off_ms)."""
    on, sep, off = str(text).partition("/")
    try:
        if not sep:
            raise ValueError
        vals = []
        for part in (on, off):
            m = _NUM_UNIT_RE.match(part)
            if m is None or (m.group(2) or "ms").strip().lower() != "ms":
                raise ValueError
            vals.append(float(m.group(1)))
    except ValueError:
        raise UsageError(f'--intermittent: expected ON_MS/OFF_MS such as 100/400, got "{text}"') from None
    return vals[0], vals[1]


def build_request(cat, args):
    """The checked FaultRequest of ``rig fault inject`` arguments (``fault``, ``target``, ``value``,
    ``value2``, ``for_s``, ``intermittent``: :func:`request_from`)."""
    return request_from(cat, args.fault, args.target, value=args.value, value2=args.value2, for_s=args.for_s,
                        intermittent=args.intermittent)


def request_from(cat, fault: str, target: str, *, value: str | None = None, value2: str | None = None,
                 for_s: str | None = None, intermittent: str | None = None):
    """The checked FaultRequest of a fault, a target and the texts an operator typed for them
    (``value`` may carry its unit, ``for_s`` is ``2``, ``2s`` or ``500ms``, ``intermittent``
    ``ON/OFF`` in ms); :class:`UsageError` with the one line ``rig fault inject`` prints."""
    spec, tgt = resolve(cat, fault, target)
    vals: dict[str, float | None] = {"value": None, "value2": None}
    for pname, text in (("value", value), ("value2", value2)):
        if text is None:
            continue
        p = spec.param(pname)
        if p is None:
            takes = ", ".join(x.name for x in spec.params) or "no parameter"
            raise UsageError(f'{spec.name} on {tgt.name}: takes {takes}, got {pname} "{text}"')
        vals[pname] = parse_quantity(text, f"{spec.name} on {tgt.name}: {pname} ({p.doc})",
                                     p.unit_for(tgt) if p.unit else "")
    duration_ms = parse_seconds(for_s, "--for", allow_zero=False) * 1000.0 if for_s is not None else 0.0
    on_ms = off_ms = None
    if intermittent is not None:
        on_ms, off_ms = parse_intermittent(intermittent)
    from rig.faults import FaultRejected

    try:
        return cat.request(spec, tgt, vals["value"], vals["value2"], duration_ms=duration_ms,
                           on_ms=on_ms, off_ms=off_ms)
    except FaultRejected as exc:
        raise UsageError(exc.message) from None


def fault_targets(cat, spec) -> list:
    """The targets a fault applies to in this rig (a runtime fault: scheduled nodes only)."""
    from rig.faults import UNSCHEDULED_NODE_CODE0

    out = [t for t in cat.targets() if t.kind in spec.kinds]
    if spec.route == "runtime":
        out = [t for t in out if t.code < UNSCHEDULED_NODE_CODE0]
    return out


def catalogue_json(cat) -> dict[str, Any]:
    """The JSON of ``rig fault list --json``: every parameter's range resolved per target."""
    from rig.faults import BURST_MAX_MS, BURST_MIN_MS, DURATION_MAX_MS

    def num(x):
        return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x

    faults = []
    for f in cat.faults():
        targets = fault_targets(cat, f)
        params = []
        for p in f.params:
            ranges = {}
            for t in targets:
                lo, hi = p.bounds(t)
                ranges[t.name] = {"lo": num(lo), "hi": num(hi), "unit": p.unit_for(t) if p.unit else ""}
            params.append({"name": p.name, "doc": p.doc, "required": p.required, "default": num(p.default),
                           "choices": list(p.choices) if p.choices is not None else None,
                           "unit": p.unit, "scale": p.scale, "ranges": ranges})
        faults.append({"name": f.name, "code": f.code, "owner": f.owner, "kinds": list(f.kinds), "doc": f.doc,
                       "timed": f.timed, "targets": [t.name for t in targets], "params": params})
    targets = [{"name": t.name, "code": t.code, "kind": t.kind, "unit": t.unit, "lo": t.lo, "hi": t.hi, "doc": t.doc}
               for t in cat.targets()]
    return {"faults": faults, "targets": targets,
            "timing": {"duration_max_s": DURATION_MAX_MS / 1000.0, "burst_min_ms": BURST_MIN_MS,
                       "burst_max_ms": BURST_MAX_MS}}


__all__ = ["build_request", "catalogue_json", "fault_targets", "parse_intermittent", "parse_quantity",
           "parse_seconds", "request_from", "resolve"]
