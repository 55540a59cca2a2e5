"""The fault catalogue: fault types, their targets, requests and the one duty cycle of the rig.

A HIL rig's failure-insertion unit (FIU) knows a fixed list of faults, each with a code, the kind
of object it applies to, its parameters and their ranges, and a timing (start, duration, and an
intermittent option with contact bursts from 20 ms to 60 s). This module is that list:

- :class:`FaultSpec` and :class:`Target` (name, code, kind, unit, range), collected in a
  :class:`FaultCatalogue`. The bench's own node and bus faults and bus targets are here
  (:data:`NODE_FAULTS`, :data:`BUS_FAULTS`, :data:`BUS_TARGETS`); the plant's faults and targets
  come from the installed profile (:attr:`rig.profile.Profile.plant_faults`), so
  :func:`catalogue` builds the rig's catalogue when it is first asked for, not at import.
- :class:`FaultRequest`: one fault on one target with its parameters and timing, checked by
  :meth:`FaultCatalogue.request` (raises :class:`FaultRejected`, a :class:`~rig.errors.UsageError`
  with a machine-readable ``reason`` and a "did you mean"), and its duty cycle
  (:meth:`FaultRequest.in_effect`).

Codes are stable: fault codes are below 32 so that a 32-bit mask (the plant's fault mask) has
one bit per fault type. Target codes: 1..15 are node ids (see :meth:`FaultCatalogue.with_nodes`),
16.. actuators, 32.. sensors, 64.. buses, 96.. nodes off the schedule.

Owners: ``plant`` faults are applied by the plant; ``node`` faults by the supervisor or a node's
runtime; ``bus`` faults by the bus backends. A receiver acts only on the faults it owns and
ignores the others. :attr:`FaultSpec.route` says which path applies a fault.

>>> cat = FaultCatalogue(NODE_FAULTS + BUS_FAULTS, BUS_TARGETS).with_nodes({"core": 1})
>>> cat.request("drop", "dcs", 5.0, duration_ms=2000).describe()
'drop on dcs: value=5, for 2000 ms'
>>> cat.fault("kill").route, cat.fault("silence").route, cat.fault("drop").route
('supervisor', 'runtime', 'broker')
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from typing import Any
from collections.abc import Iterable, Mapping, Sequence

from rig.errors import UsageError

# --------------------------------------------------------------------------- constants

#: Kinds of target. ``lvdt`` is a sensor with two secondaries (sensor faults apply to it too).
TARGET_KINDS = ("actuator", "sensor", "lvdt", "node", "bus")
#: Who applies a fault.
OWNERS = ("plant", "node", "bus")
#: Who applies a fault (:attr:`FaultSpec.route`).
ROUTES = ("plant", "runtime", "supervisor", "broker")
#: Node faults applied by a node's runtime (from TEST_CMD frames).
RUNTIME_FAULTS = ("silence", "babble", "slot_slip")
#: Node faults applied by the supervisor (signals to the process).
SUPERVISOR_FAULTS = ("kill", "stop")

#: FIU convention: an intermittent contact burst lasts 20 ms .. 60 s.
BURST_MIN_MS = 20.0
BURST_MAX_MS = 60_000.0
#: Target codes of nodes off the schedule (node id 0): 96, 97, ... in configuration order.
UNSCHEDULED_NODE_CODE0 = 96
UNSCHEDULED_NODE_CODE_MAX = 127
#: Longest duration a fault may be given (one day); 0 means "until cleared".
DURATION_MAX_MS = 86_400_000.0

#: Reasons a fault command is refused (``FaultRejected.reason``; counters in node status).
REASONS = (
    "unknown_fault",  # no fault type with that name or code
    "unknown_target",  # no target with that name or code
    "wrong_target",  # the fault does not apply to that kind of target
    "missing_value",  # a required parameter was not given
    "out_of_range",  # a parameter outside its range
    "bad_timing",  # duration or intermittent timing outside the FIU convention
    "bad_op",  # a TEST_CMD with an unknown OP
    "bad_param",  # a TEST_CMD PARAM frame with an unknown PARAM id
    "bad_status",  # the frame failed its E2E or authentication check
    "not_applicable",  # the receiver cannot apply it (for example a position beyond the stops)
)


class FaultRejected(UsageError):
    """A fault command that cannot be accepted.

    Parameters
    ----------
    reason : str
        One of :data:`REASONS`.
    message : str
        A one-line explanation naming the fault, the target and expected against actual.
    """

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason
        self.message = message


def _did_you_mean(name: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(name), list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def fmt_number(x: float) -> str:
    """A number as the fault texts print it (six significant digits): ``fmt_number(0.4) == "0.4"``."""
    return f"{x:.6g}"


_fmt = fmt_number


# --------------------------------------------------------------------------- catalogue entries


@dataclass(frozen=True)
class Target:
    """An object a fault can be put on.

    Attributes
    ----------
    name, code : str, int
        Name (as typed on the CLI) and TEST_CMD TARGET code (0..255).
    kind : str
        One of :data:`TARGET_KINDS`.
    unit : str
        Engineering unit of the target's quantity ("m2", "%", "kPa", "mm"...).
    lo, hi : float
        Range of the quantity in that unit; parameter ranges of scale "target" and "span" use it.
    """

    name: str
    code: int
    kind: str
    unit: str = ""
    lo: float = 0.0
    hi: float = 0.0
    doc: str = ""

    @property
    def span(self) -> float:
        """Width of the target's range."""
        return self.hi - self.lo


@dataclass(frozen=True)
class ParamSpec:
    """One parameter of a fault (``value`` or ``value2``).

    ``scale`` says how ``lo`` and ``hi`` are read: ``"abs"`` as they are; ``"target"`` as the
    target's own range (``lo`` and ``hi`` unused); ``"span"`` as multiples of the target's span.
    ``unit`` may contain ``{unit}``, replaced by the target's unit.
    """

    name: str
    doc: str
    unit: str = ""
    lo: float = -math.inf
    hi: float = math.inf
    scale: str = "abs"
    required: bool = False
    default: float | None = None
    choices: tuple[float, ...] | None = None

    def bounds(self, target: Target) -> tuple[float, float]:
        """The allowed range for ``target``."""
        if self.scale == "target":
            return target.lo, target.hi
        if self.scale == "span":
            return self.lo * target.span, self.hi * target.span
        return self.lo, self.hi

    def unit_for(self, target: Target | None) -> str:
        return self.unit.replace("{unit}", target.unit if target else "unit")


@dataclass(frozen=True)
class FaultSpec:
    """One fault type of the catalogue.

    Attributes
    ----------
    name : str
        Name as typed on the CLI. The same name may be used by two specs for different target
        kinds (``drift`` of an actuator and of a sensor); they have different codes.
    code : int
        TEST_CMD FAULT code, 1..31 (bit ``code`` of a fault mask).
    owner : str
        Who applies it: one of :data:`OWNERS`.
    kinds : tuple of str
        Target kinds it applies to.
    params : tuple of ParamSpec
        Its parameters (``value``, ``value2``).
    timed : bool
        False for one-shot faults (a kill): no duration and no intermittent option.
    """

    name: str
    code: int
    owner: str
    kinds: tuple[str, ...]
    doc: str
    params: tuple[ParamSpec, ...] = ()
    timed: bool = True

    def param(self, name: str) -> ParamSpec | None:
        for p in self.params:
            if p.name == name:
                return p
        return None

    def applies_to(self, target: Target) -> bool:
        return target.kind in self.kinds

    @property
    def route(self) -> str:
        """Who applies it: ``plant`` (the plant's fault insertion, by TEST_CMD on the harness bus),
        ``runtime`` (a node's runtime, by TEST_CMD), ``supervisor`` (a signal to the process) or
        ``broker`` (the bus itself). One of :data:`ROUTES`."""
        if self.owner == "plant":
            return "plant"
        if self.owner == "bus":
            return "broker"
        if self.name in SUPERVISOR_FAULTS:
            return "supervisor"
        return "runtime"


@dataclass(frozen=True)
class FaultRequest:
    """One fault on one target, with parameters and timing, as checked by the catalogue.

    Attributes
    ----------
    value, value2 : float or None
        Parameters (defaults filled in; None when the fault has no such parameter or it is an
        optional one left out).
    duration_ms : float
        How long the fault stays after its start; 0 = until cleared.
    on_ms, off_ms : float or None
        Intermittent option: the fault is in effect for ``on_ms``, then out for ``off_ms``,
        repeating from its start. Both None: permanent.
    start_s : float or None
        Start time in rig seconds; None = when it is received.
    """

    fault: FaultSpec
    target: Target
    value: float | None = None
    value2: float | None = None
    duration_ms: float = 0.0
    on_ms: float | None = None
    off_ms: float | None = None
    start_s: float | None = None

    @property
    def intermittent(self) -> bool:
        return self.on_ms is not None

    def in_effect(self, t_s: float, start_s: float) -> bool:
        """Whether the fault acts at ``t_s`` when it started at ``start_s``.

        Not before its start, not from ``duration_ms`` after it (0: until cleared), and, with
        the intermittent option, only in the first ``on_ms`` of each ``on_ms + off_ms`` period
        counted from its start. This is the one duty cycle of the rig: the runtime, the plant's
        fault insertion and the live injector all ask it.

        >>> cat = FaultCatalogue(BUS_FAULTS, BUS_TARGETS)
        >>> req = cat.request("drop", "dcs", 50.0, duration_ms=1000, on_ms=100, off_ms=300)
        >>> [req.in_effect(t, 2.0) for t in (1.9, 2.05, 2.2, 2.45, 3.0)]
        [False, True, False, True, False]
        """
        elapsed = t_s - start_s
        if elapsed < 0 or (self.duration_ms and elapsed >= self.duration_ms * 1e-3):
            return False
        return self.duty_on(elapsed)

    def duty_on(self, elapsed_s: float) -> bool:
        """In the "on" part of the intermittent duty cycle ``elapsed_s`` after the start (always,
        for a permanent fault)."""
        if self.on_ms is None or self.off_ms is None or self.on_ms + self.off_ms <= 0:
            return True
        return elapsed_s % ((self.on_ms + self.off_ms) * 1e-3) < self.on_ms * 1e-3

    def next_duty_edge(self, elapsed_s: float) -> float:
        """Seconds after the start at which the duty cycle next turns on or off (inf when permanent)."""
        if self.on_ms is None or self.off_ms is None or self.on_ms + self.off_ms <= 0:
            return math.inf
        on, period = self.on_ms * 1e-3, (self.on_ms + self.off_ms) * 1e-3
        phase = elapsed_s % period
        return elapsed_s + (on - phase if phase < on else period - phase)

    def describe(self) -> str:
        """A one-line description: ``loe on a8: value=0.4, for 2000 ms``."""
        parts = []
        if self.value is not None:
            parts.append(f"value={_fmt(self.value)}")
        if self.value2 is not None:
            parts.append(f"value2={_fmt(self.value2)}")
        if self.start_s is not None:
            parts.append(f"at {_fmt(self.start_s)} s")
        if self.duration_ms:
            parts.append(f"for {_fmt(self.duration_ms)} ms")
        if self.intermittent:
            parts.append(f"intermittent {_fmt(self.on_ms)}/{_fmt(self.off_ms)} ms")
        head = f"{self.fault.name} on {self.target.name}"
        return head + (": " + ", ".join(parts) if parts else "")

    def as_dict(self) -> dict[str, Any]:
        return {
            "fault": self.fault.name,
            "code": self.fault.code,
            "target": self.target.name,
            "target_code": self.target.code,
            "value": self.value,
            "value2": self.value2,
            "duration_ms": self.duration_ms,
            "on_ms": self.on_ms,
            "off_ms": self.off_ms,
            "start_s": self.start_s,
        }


# --------------------------------------------------------------------------- catalogue


class FaultCatalogue:
    """Fault types and targets, looked up by name or code.

    Parameters
    ----------
    faults, targets : iterables, optional
        Initial entries.
    """

    def __init__(self, faults: Iterable[FaultSpec] = (), targets: Iterable[Target] = ()):
        self._faults: dict[int, FaultSpec] = {}
        self._targets: dict[int, Target] = {}
        for f in faults:
            self.add_fault(f)
        for t in targets:
            self.add_target(t)

    # ----------------------------------------------------------------- building
    def add_fault(self, spec: FaultSpec) -> FaultSpec:
        """Register a fault type. Codes are unique; a name is unique per target kind."""
        if not 1 <= spec.code <= 31:
            raise ValueError(f"fault {spec.name!r}: code must be 1..31, got {spec.code}")
        if spec.owner not in OWNERS:
            raise ValueError(f"fault {spec.name!r}: owner must be one of {OWNERS}, got {spec.owner!r}")
        if spec.code in self._faults:
            raise ValueError(f"fault {spec.name!r}: code {spec.code} is taken by {self._faults[spec.code].name!r}")
        for kind in spec.kinds:
            if kind not in TARGET_KINDS:
                raise ValueError(f"fault {spec.name!r}: unknown target kind {kind!r}")
            for other in self._faults.values():
                if other.name == spec.name and kind in other.kinds:
                    raise ValueError(f"fault {spec.name!r}: already defined for {kind} targets (code {other.code})")
        self._faults[spec.code] = spec
        return spec

    def add_target(self, target: Target) -> Target:
        """Register a target. Codes and names are unique."""
        if not 0 < target.code <= 255:
            raise ValueError(f"target {target.name!r}: code must be 1..255, got {target.code}")
        if target.kind not in TARGET_KINDS:
            raise ValueError(f"target {target.name!r}: unknown kind {target.kind!r}")
        if target.code in self._targets:
            raise ValueError(f"target {target.name!r}: code {target.code} is taken by {self._targets[target.code].name!r}")
        if any(t.name == target.name for t in self._targets.values()):
            raise ValueError(f"target {target.name!r}: name already registered")
        self._targets[target.code] = target
        return target

    def copy(self) -> FaultCatalogue:
        return FaultCatalogue(self._faults.values(), self._targets.values())

    def with_nodes(self, nodes: Mapping[str, int], *, unscheduled: bool = False) -> FaultCatalogue:
        """A copy with one ``node`` target per node: ``{name: node_id}``, ids 1..15.

        Nodes with id 0 (off the schedule) are skipped, unless ``unscheduled``: then they get
        target codes from :data:`UNSCHEDULED_NODE_CODE0` on, in the given order (the processes
        the supervisor kills and stops; the runtime applies its node faults only to scheduled
        nodes).
        """
        cat = self.copy()
        extra = UNSCHEDULED_NODE_CODE0
        for name, node_id in nodes.items():
            if node_id:
                cat.add_target(Target(name, int(node_id), "node", doc=f"node {name} (node id {node_id})"))
            elif unscheduled and extra <= UNSCHEDULED_NODE_CODE_MAX:
                cat.add_target(Target(name, extra, "node", doc=f"node {name} (off the schedule, node id 0)"))
                extra += 1
        return cat

    # ----------------------------------------------------------------- lookups
    def faults(self, owner: str | None = None) -> list[FaultSpec]:
        """Fault types in code order, optionally only those of one owner."""
        return [f for _, f in sorted(self._faults.items()) if owner is None or f.owner == owner]

    def targets(self, kind: str | None = None) -> list[Target]:
        """Targets in code order, optionally only those of one kind."""
        return [t for _, t in sorted(self._targets.items()) if kind is None or t.kind == kind]

    def fault_names(self) -> list[str]:
        return sorted({f.name for f in self._faults.values()})

    def target_names(self) -> list[str]:
        return [t.name for t in self.targets()]

    def fault_by_code(self, code: int) -> FaultSpec:
        try:
            return self._faults[int(code)]
        except (KeyError, ValueError, TypeError):
            raise FaultRejected("unknown_fault", f"unknown fault code {code!r}") from None

    def target(self, name_or_code: str | int) -> Target:
        """A target by name or code; FaultRejected("unknown_target") with a "did you mean"."""
        if isinstance(name_or_code, int) and not isinstance(name_or_code, bool):
            t = self._targets.get(name_or_code)
            if t is None:
                raise FaultRejected("unknown_target", f"unknown target code {name_or_code}")
            return t
        name = str(name_or_code)
        for t in self._targets.values():
            if t.name == name:
                return t
        if name.isdigit():
            return self.target(int(name))
        raise FaultRejected(
            "unknown_target", f"unknown target {name!r}{_did_you_mean(name, self.target_names())}"
        )

    def fault(self, name_or_code: str | int, target: Target | None = None) -> FaultSpec:
        """A fault type by code, or by name (and target kind when the name is shared)."""
        if isinstance(name_or_code, int) and not isinstance(name_or_code, bool):
            spec = self.fault_by_code(name_or_code)
            if target is not None and not spec.applies_to(target):
                raise self._wrong_target(spec, target)
            return spec
        name = str(name_or_code)
        if name.isdigit():
            return self.fault(int(name), target)
        specs = [f for f in self.faults() if f.name == name]
        if not specs:
            raise FaultRejected("unknown_fault", f"unknown fault {name!r}{_did_you_mean(name, self.fault_names())}")
        if target is None:
            return specs[0]
        for s in specs:
            if s.applies_to(target):
                return s
        raise self._wrong_target(specs[0], target, specs)

    def _wrong_target(self, spec: FaultSpec, target: Target, specs: Sequence[FaultSpec] = ()) -> FaultRejected:
        kinds = sorted({k for s in (specs or [spec]) for k in s.kinds})
        fits = [t.name for t in self.targets() if t.kind in kinds]
        return FaultRejected(
            "wrong_target",
            f"fault {spec.name!r} applies to {'/'.join(kinds)} targets ({', '.join(fits) or 'none registered'}), "
            f"got {target.name!r} ({target.kind})",
        )

    def resolve(self, fault: str | int, target: str | int) -> tuple[FaultSpec, Target]:
        """Fault type and target by name or code, checked against each other."""
        t = self.target(target)
        return self.fault(fault, t), t

    # ----------------------------------------------------------------- checking
    def request(
        self,
        fault: str | int | FaultSpec,
        target: str | int | Target,
        value: float | None = None,
        value2: float | None = None,
        *,
        duration_ms: float = 0.0,
        on_ms: float | None = None,
        off_ms: float | None = None,
        start_s: float | None = None,
    ) -> FaultRequest:
        """Build and check a request; raises :class:`FaultRejected` with a reason.

        Examples
        --------
        >>> FaultCatalogue(NODE_FAULTS, BUS_TARGETS).request("kil", "dcs")
        Traceback (most recent call last):
        ...
        rig.faults.catalogue.FaultRejected: unknown fault 'kil' (did you mean 'kill'?)
        """
        t = target if isinstance(target, Target) else self.target(target)
        spec = fault if isinstance(fault, FaultSpec) else self.fault(fault, t)
        if not spec.applies_to(t):
            raise self._wrong_target(spec, t)
        out = {pname: _checked_param(spec, t, pname, v) for pname, v in (("value", value), ("value2", value2))}
        check_timing(spec, t, duration_ms, on_ms, off_ms)
        if start_s is not None and (not math.isfinite(start_s) or start_s < 0):
            raise FaultRejected("bad_timing", f"{spec.name} on {t.name}: start: expected a time >= 0 s, got {start_s}")
        return FaultRequest(
            spec,
            t,
            out["value"],
            out["value2"],
            float(duration_ms or 0.0),
            None if on_ms is None else float(on_ms),
            None if off_ms is None else float(off_ms),
            None if start_s is None else float(start_s),
        )

    def table(self) -> str:
        """The catalogue as text, for ``rig fault list``."""
        lines = ["code  fault         owner  kinds        parameters (? = optional; unit = the target's unit)"]
        for f in self.faults():
            params = "; ".join(
                f"{p.name}{'' if p.required else '?'}: {p.doc}" + (f" [{p.unit_for(None)}]" if p.unit else "")
                for p in f.params
            )
            lines.append(f"{f.code:>4}  {f.name:<12}  {f.owner:<5}  {','.join(f.kinds):<11}  {params or '-'}")
        lines.append("")
        lines.append("code  target        kind      unit  range")
        for t in self.targets():
            rng = f"{_fmt(t.lo)} .. {_fmt(t.hi)}" if t.span else "-"
            lines.append(f"{t.code:>4}  {t.name:<12}  {t.kind:<8}  {t.unit or '-':<4}  {rng}")
        return "\n".join(lines)


def _checked_param(spec: FaultSpec, t: Target, pname: str, v: Any) -> float | None:
    """A parameter of a request, checked against its spec and the target (default filled in)."""
    p = spec.param(pname)
    if p is None:
        if v is not None:
            raise FaultRejected("out_of_range", f"{spec.name} on {t.name}: takes no {pname}, got {_fmt(v)}")
        return None
    if v is None:
        if p.required:
            lo, hi = p.bounds(t)
            raise FaultRejected(
                "missing_value",
                f"{spec.name} on {t.name}: {pname} ({p.doc}) is required, "
                f"expected {_fmt(lo)} .. {_fmt(hi)} {p.unit_for(t)}".rstrip(),
            )
        return p.default
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise FaultRejected("out_of_range", f"{spec.name} on {t.name}: {pname}: expected a number, got {v!r}") from None
    if not math.isfinite(v):
        raise FaultRejected("out_of_range", f"{spec.name} on {t.name}: {pname}: expected a finite number, got {v}")
    if p.choices is not None:
        if v not in p.choices:
            raise FaultRejected(
                "out_of_range",
                f"{spec.name} on {t.name}: {pname} ({p.doc}): expected one of "
                f"{', '.join(_fmt(c) for c in p.choices)}, got {_fmt(v)}",
            )
        return v
    lo, hi = p.bounds(t)
    tol = 1e-12 * max(1.0, abs(lo), abs(hi))
    if not lo - tol <= v <= hi + tol:
        raise FaultRejected(
            "out_of_range",
            f"{spec.name} on {t.name}: {pname} ({p.doc}): expected {_fmt(lo)} .. {_fmt(hi)}"
            f"{' ' + p.unit_for(t) if p.unit else ''}, got {_fmt(v)}",
        )
    return v


def check_timing(spec: FaultSpec, target: Target, duration_ms: float | None, on_ms: float | None, off_ms: float | None) -> None:
    """Check a fault's timing against the FIU convention; raises FaultRejected("bad_timing")."""
    head = f"{spec.name} on {target.name}"
    d = 0.0 if duration_ms is None else duration_ms
    if not isinstance(d, (int, float)) or not math.isfinite(d) or not 0 <= d <= DURATION_MAX_MS:
        raise FaultRejected("bad_timing", f"{head}: duration: expected 0 .. {_fmt(DURATION_MAX_MS)} ms (0 = until cleared), got {d}")
    if (on_ms is None) != (off_ms is None):
        raise FaultRejected("bad_timing", f"{head}: intermittent: expected both on_ms and off_ms, got only one")
    if not spec.timed and (d or on_ms is not None):
        raise FaultRejected("bad_timing", f"{head}: a one-shot fault takes no duration or intermittent timing")
    for name, v in (("on_ms", on_ms), ("off_ms", off_ms)):
        if v is None:
            continue
        if not isinstance(v, (int, float)) or not math.isfinite(v) or not BURST_MIN_MS <= v <= BURST_MAX_MS:
            raise FaultRejected(
                "bad_timing",
                f"{head}: {name}: expected a contact burst of {_fmt(BURST_MIN_MS)} .. {_fmt(BURST_MAX_MS)} ms, got {v}",
            )


# --------------------------------------------------------------------------- the bench's own faults


def param(name: str, doc: str, unit: str = "", lo: float = -math.inf, hi: float = math.inf, **kw: Any) -> ParamSpec:
    """A :class:`ParamSpec` with its range given positionally (the catalogue's tables use it)."""
    return ParamSpec(name, doc, unit, lo, hi, **kw)


_p = param



#: Node faults: the supervisor's (kill, stop) and a node runtime's (:data:`RUNTIME_FAULTS`).
NODE_FAULTS = (
    FaultSpec("kill", 20, "node", ("node",), "kill the node's process (SIGKILL); the supervisor may restart it",
              timed=False),
    FaultSpec("stop", 21, "node", ("node",), "stop the node's process (SIGSTOP); clearing it continues (SIGCONT)"),
    FaultSpec("silence", 22, "node", ("node",), "the node runs but sends nothing (fail-silent)"),
    FaultSpec("babble", 23, "node", ("node",), "babbling idiot: the node floods its bus with frames",
              (_p("value", "frame rate", "1/s", 1.0, 20_000.0, default=1000.0),
               _p("value2", "CAN identifier", "", 0.0, 2047.0, default=0.0))),
    FaultSpec("slot_slip", 24, "node", ("node",), "the node's slot timing slips by an offset",
              (_p("value", "offset", "ms", -10.0, 10.0, required=True),)),
)

#: Bus faults, applied by the embedded bus's broker.
BUS_FAULTS = (
    FaultSpec("drop", 26, "bus", ("bus",), "frames are lost", (_p("value", "probability", "%", 0.0, 100.0, required=True),)),
    FaultSpec("corrupt", 27, "bus", ("bus",), "frames are corrupted (a receiver sees a CRC error)",
              (_p("value", "probability", "%", 0.0, 100.0, required=True),)),
    FaultSpec("delay", 28, "bus", ("bus",), "frames are delivered late", (_p("value", "delay", "ms", 0.0, 1000.0, required=True),)),
    FaultSpec("error_frames", 29, "bus", ("bus",), "error frames are injected",
              (_p("value", "rate", "1/s", 0.0, 1000.0, required=True),)),
    FaultSpec("bus_off", 30, "bus", ("bus", "node"),
              "bus-off: on a bus, every controller (the bus carries nothing); on a node, its controller "
              "on the scheduled bus"),
)

#: The bench's bus targets.
BUS_TARGETS = (
    Target("dcs", 64, "bus", "", doc="distributed control network"),
    Target("harness", 65, "bus", "", doc="harness bus (interface simulator wires)"),
)

_BUILT: dict[int, tuple[Any, FaultCatalogue]] = {}


def catalogue(profile: Any = None) -> FaultCatalogue:
    """The rig's catalogue: the profile's plant faults and targets, the bench's node and bus faults
    and bus targets (node targets: :func:`catalogue_for_config`).

    ``profile`` defaults to :func:`rig.profile.load` (the installed system under test); the
    generic profile gives node and bus faults only. Built once per profile, when first asked for
    (the profile's own module imports this one). Treat it as read-only: :meth:`FaultCatalogue.copy`
    gives one to extend.
    """
    if profile is None:
        from rig import profile as profiles

        profile = profiles.load()
    built = _BUILT.get(id(profile))
    if built is None or built[0] is not profile:
        cat = FaultCatalogue(tuple(profile.plant_faults) + NODE_FAULTS + BUS_FAULTS,
                             tuple(profile.plant_targets) + BUS_TARGETS)
        built = _BUILT[id(profile)] = (profile, cat)
    return built[1]


def catalogue_for_config(cfg: Any, profile: Any = None) -> FaultCatalogue:
    """:func:`catalogue` with a node target for each node of a RigConfig.

    Scheduled nodes have their node id as target code; nodes off the schedule (node id 0, the
    plant) get codes from :data:`UNSCHEDULED_NODE_CODE0` on, in file order.
    """
    return catalogue(profile).with_nodes({name: n.node_id for name, n in cfg.nodes.items()}, unscheduled=True)


__all__ = [
    "BURST_MAX_MS", "BURST_MIN_MS", "BUS_FAULTS", "BUS_TARGETS", "DURATION_MAX_MS", "FaultCatalogue", "FaultRejected",
    "FaultRequest", "FaultSpec", "NODE_FAULTS", "OWNERS", "ParamSpec", "REASONS", "ROUTES", "RUNTIME_FAULTS",
    "SUPERVISOR_FAULTS", "TARGET_KINDS", "Target", "UNSCHEDULED_NODE_CODE0", "UNSCHEDULED_NODE_CODE_MAX", "catalogue",
    "catalogue_for_config", "check_timing", "fmt_number", "param",
]
