"""The fault catalogue shared by the CLI, the plant and the nodes.

A HIL rig's failure-insertion unit (FIU) knows a fixed list of faults, each with a code, the kind
of object it applies to, its parameters and their ranges, and a timing (start, duration, and an
intermittent option with contact bursts from 20 ms to 60 s). This module is that list and the
machinery around it:

- :class:`FaultSpec` and :class:`Target` (name, code, kind, unit, range), collected in a
  :class:`FaultCatalogue`; :data:`CATALOGUE` is the rig's catalogue.
- :class:`FaultRequest`: one fault on one target with its parameters and timing, checked by
  :meth:`FaultCatalogue.request` (raises :class:`FaultRejected`, a :class:`~rig.errors.UsageError`
  with a machine-readable ``reason`` and a "did you mean").
- The TEST_CMD frame (``dbc/dcs.dbc`` and ``dbc/harness.dbc``): :func:`encode_request`,
  :func:`encode_clear`, :func:`encode_clear_all` give signal dictionaries (without FRESHNESS and
  MAC, which the sender's codec fills), and :class:`TestCmdDecoder` is the receive side, which
  never raises per frame.

The TEST_CMD layout is multiplexed on ``OP``:

======== ======================================= ==============================================
OP       signals                                 meaning
======== ======================================= ==============================================
1 param  PARAM, PARAM_EXP, PARAM_MANT            set one parameter of the next INJECT;
                                                 value = PARAM_MANT * 10^(PARAM_EXP - 8)
2 inject FAULT, TARGET                           insert fault code FAULT on target code TARGET
                                                 with the parameters set since the last INJECT
3 clear  CLR_FAULT, CLR_TARGET                   remove that fault from that target
4 clear_all                                      remove every fault of the receiver
======== ======================================= ==============================================

PARAM ids: 0 value, 1 duration_ms, 2 on_ms, 3 off_ms, 4 value2. The start of a fault commanded by
frame is the moment its INJECT is processed; scenario files and the Python API may give a start.

Codes are stable: fault codes are below 32 so that a 32-bit mask (PLANT_STATUS.FAULT_MASK) has
one bit per fault type. Target codes: 1..15 are node ids (see :meth:`FaultCatalogue.with_nodes`),
16.. actuators, 32.. sensors, 64.. buses, 96.. nodes off the schedule.

Owners: ``plant`` faults are applied by the plant (``nodes.plant``); ``node`` faults by the
supervisor or a node's runtime; ``bus`` faults by the bus backends. A receiver acts only on the
faults it owns and ignores the others.

>>> req = CATALOGUE.request("loe", "a8", value=0.4, duration_ms=2000)
>>> req.describe()
'loe on a8: value=0.4, for 2000 ms'
>>> [f["OP"] for f in encode_request(req)]
[1, 1, 2]
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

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

#: TEST_CMD OP values (VAL_ table of the DBC).
OP_PARAM, OP_INJECT, OP_CLEAR, OP_CLEAR_ALL = 1, 2, 3, 4
OP_NAMES = {OP_PARAM: "param", OP_INJECT: "inject", OP_CLEAR: "clear", OP_CLEAR_ALL: "clear_all"}
#: TEST_CMD PARAM ids (VAL_ table of the DBC).
PARAM_IDS = {"value": 0, "duration_ms": 1, "on_ms": 2, "off_ms": 3, "value2": 4}
PARAM_NAMES = {v: k for k, v in PARAM_IDS.items()}
#: PARAM_MANT is a signed 12-bit integer, PARAM_EXP 4 bits: value = MANT * 10^(EXP - 8).
MANT_MAX = 2047
EXP_BIAS = 8
EXP_MAX = 15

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


def _fmt(x: float) -> str:
    return f"{x:.6g}"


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

        >>> req = CATALOGUE.request("loe", "a8", value=0.5, duration_ms=1000, on_ms=100, off_ms=300)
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

    def copy(self) -> "FaultCatalogue":
        return FaultCatalogue(self._faults.values(), self._targets.values())

    def with_nodes(self, nodes: Mapping[str, int], *, unscheduled: bool = False) -> "FaultCatalogue":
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
        >>> CATALOGUE.request("lok", "a8")
        Traceback (most recent call last):
        ...
        rig.faults.FaultRejected: unknown fault 'lok' (did you mean 'lock'?)
        """
        t = target if isinstance(target, Target) else self.target(target)
        spec = fault if isinstance(fault, FaultSpec) else self.fault(fault, t)
        if not spec.applies_to(t):
            raise self._wrong_target(spec, t)
        vals = {"value": value, "value2": value2}
        out: dict[str, float | None] = {}
        for pname, v in vals.items():
            p = spec.param(pname)
            if p is None:
                if v is not None:
                    raise FaultRejected("out_of_range", f"{spec.name} on {t.name}: takes no {pname}, got {_fmt(v)}")
                out[pname] = None
                continue
            if v is None:
                if p.required:
                    lo, hi = p.bounds(t)
                    raise FaultRejected(
                        "missing_value",
                        f"{spec.name} on {t.name}: {pname} ({p.doc}) is required, "
                        f"expected {_fmt(lo)} .. {_fmt(hi)} {p.unit_for(t)}".rstrip(),
                    )
                out[pname] = p.default
                continue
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
            else:
                lo, hi = p.bounds(t)
                tol = 1e-12 * max(1.0, abs(lo), abs(hi))
                if not lo - tol <= v <= hi + tol:
                    raise FaultRejected(
                        "out_of_range",
                        f"{spec.name} on {t.name}: {pname} ({p.doc}): expected {_fmt(lo)} .. {_fmt(hi)}"
                        f"{' ' + p.unit_for(t) if p.unit else ''}, got {_fmt(v)}",
                    )
            out[pname] = v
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


# --------------------------------------------------------------------------- the rig's catalogue


def _p(name: str, doc: str, unit: str = "", lo: float = -math.inf, hi: float = math.inf, **kw) -> ParamSpec:
    return ParamSpec(name, doc, unit, lo, hi, **kw)


_PLANT_FAULTS = [
    # actuator faults: the piston (lock, hardover, stuck) or what the engine sees of it (loe, drift)
    FaultSpec("loe", 1, "plant", ("actuator",),
              "loss of effectiveness: the engine sees f times the actuator's deviation from design (B F u)",
              (_p("value", "effectiveness f", "", 0.0, 1.0, required=True),)),
    FaultSpec("lock", 2, "plant", ("actuator",),
              "lock-in-place: the piston holds its position at onset; the drive current has no effect"),
    FaultSpec("hardover", 3, "plant", ("actuator",),
              "hard-over: the servo valve opens fully and the piston runs at its rate limit to a stop",
              (_p("value", "direction: +1 max stop, -1 min stop", "", choices=(-1.0, 1.0), default=1.0),)),
    FaultSpec("stuck", 4, "plant", ("actuator",),
              "stuck at a position: the piston runs at its rate limit to the position and stays there",
              (_p("value", "position", "{unit}", scale="target", required=True),)),
    FaultSpec("drift", 5, "plant", ("actuator",),
              "slow drift: what the engine sees creeps away from the piston (linkage), value per second",
              (_p("value", "drift rate", "{unit}/s", -0.1, 0.1, scale="span", required=True),)),
    # sensor faults, on the measured quantity or on the ADC input
    FaultSpec("bias", 8, "plant", ("sensor", "lvdt"), "bias: a constant offset of the measured quantity",
              (_p("value", "offset", "{unit}", -1.0, 1.0, scale="span", required=True),)),
    FaultSpec("drift", 9, "plant", ("sensor", "lvdt"), "drift: an offset growing from the fault's start",
              (_p("value", "drift rate", "{unit}/s", -0.1, 0.1, scale="span", required=True),)),
    FaultSpec("stuck", 10, "plant", ("sensor", "lvdt"),
              "stuck: the sensor output freezes at its value at onset, or at the given value (wire noise stays)",
              (_p("value", "stuck value (default: the value at onset)", "{unit}", scale="target"),)),
    FaultSpec("noise", 11, "plant", ("sensor", "lvdt"), "extra noise: Gaussian noise on the measured quantity",
              (_p("value", "standard deviation", "{unit}", 0.0, 0.1, scale="span", required=True),)),
    FaultSpec("open", 12, "plant", ("sensor", "lvdt"), "open circuit: the ADC input floats to its rail (full scale)"),
    FaultSpec("short", 13, "plant", ("sensor", "lvdt"), "short to ground: the ADC input reads 0 V"),
    FaultSpec("intermittent", 14, "plant", ("sensor", "lvdt"),
              "intermittent contact: the line opens (ADC rail) in random bursts",
              (_p("value", "longest burst", "ms", BURST_MIN_MS, BURST_MAX_MS, default=200.0),
               _p("value2", "shortest burst", "ms", BURST_MIN_MS, BURST_MAX_MS, default=BURST_MIN_MS))),
    # wire faults
    FaultSpec("open_sec_a", 15, "plant", ("lvdt",), "open LVDT secondary A: its demodulated amplitude drops to 0 V"),
    FaultSpec("open_sec_b", 16, "plant", ("lvdt",), "open LVDT secondary B: its demodulated amplitude drops to 0 V"),
]

_NODE_FAULTS = [
    FaultSpec("kill", 20, "node", ("node",), "kill the node's process (SIGKILL); the supervisor may restart it",
              timed=False),
    FaultSpec("stop", 21, "node", ("node",), "stop the node's process (SIGSTOP); clearing it continues (SIGCONT)"),
    FaultSpec("silence", 22, "node", ("node",), "the node runs but sends nothing (fail-silent)"),
    FaultSpec("babble", 23, "node", ("node",), "babbling idiot: the node floods its bus with frames",
              (_p("value", "frame rate", "1/s", 1.0, 20_000.0, default=1000.0),
               _p("value2", "CAN identifier", "", 0.0, 2047.0, default=0.0))),
    FaultSpec("slot_slip", 24, "node", ("node",), "the node's slot timing slips by an offset",
              (_p("value", "offset", "ms", -10.0, 10.0, required=True),)),
]

_BUS_FAULTS = [
    FaultSpec("drop", 26, "bus", ("bus",), "frames are lost", (_p("value", "probability", "%", 0.0, 100.0, required=True),)),
    FaultSpec("corrupt", 27, "bus", ("bus",), "frames are corrupted (a receiver sees a CRC error)",
              (_p("value", "probability", "%", 0.0, 100.0, required=True),)),
    FaultSpec("delay", 28, "bus", ("bus",), "frames are delivered late", (_p("value", "delay", "ms", 0.0, 1000.0, required=True),)),
    FaultSpec("error_frames", 29, "bus", ("bus",), "error frames are injected",
              (_p("value", "rate", "1/s", 0.0, 1000.0, required=True),)),
    FaultSpec("bus_off", 30, "bus", ("bus", "node"),
              "bus-off: on a bus, every controller (the bus carries nothing); on a node, its controller "
              "on the scheduled bus"),
]

_TARGETS = [
    Target("wf", 16, "actuator", "kg/s", 0.0, 3.27675, "fuel metering valve (fuel flow)"),
    Target("a8", 17, "actuator", "m2", 0.0, 0.13107, "nozzle throat area actuator"),
    Target("a125", 18, "actuator", "m2", 0.0, 0.0327675, "front VABI area actuator"),
    Target("nh", 32, "sensor", "%", 0.0, 131.07, "high-pressure spool speed pickup"),
    Target("tc", 33, "sensor", "K", 273.15, 1645.15, "gas temperature thermocouple (type K)"),
    Target("p_hi", 34, "sensor", "kPa", 0.0, 2047.5, "turbine inlet pressure transducer"),
    Target("p_lo", 35, "sensor", "kPa", 0.0, 2047.5, "turbine outlet pressure transducer"),
    Target("lvdt_wf", 36, "lvdt", "mm", -100.0, 100.0, "LVDT of the fuel metering valve"),
    Target("lvdt_a8", 37, "lvdt", "mm", -100.0, 100.0, "LVDT of the A8 actuator"),
    Target("lvdt_a125", 38, "lvdt", "mm", -100.0, 100.0, "LVDT of the A125 actuator"),
    Target("dcs", 64, "bus", "", doc="distributed control network"),
    Target("harness", 65, "bus", "", doc="harness bus (interface simulator wires)"),
]

#: The rig's catalogue (plant, node and bus faults). Node targets: :func:`catalogue_for_config`.
CATALOGUE = FaultCatalogue(_PLANT_FAULTS + _NODE_FAULTS + _BUS_FAULTS, _TARGETS)


def catalogue_for_config(cfg: Any) -> FaultCatalogue:
    """:data:`CATALOGUE` with a node target for each node of a RigConfig.

    Scheduled nodes have their node id as target code; nodes off the schedule (node id 0, the
    plant) get codes from :data:`UNSCHEDULED_NODE_CODE0` on, in file order.
    """
    return CATALOGUE.with_nodes({name: n.node_id for name, n in cfg.nodes.items()}, unscheduled=True)


# --------------------------------------------------------------------------- TEST_CMD codec


def encode_param_value(x: float) -> tuple[int, int]:
    """``(PARAM_EXP, PARAM_MANT)`` with MANT * 10^(EXP - 8) closest to ``x`` (finest exponent).

    >>> encode_param_value(0.4)
    (5, 400)
    >>> decode_param_value(*encode_param_value(-1.5e-6))
    -1.5e-06
    """
    if not isinstance(x, (int, float)) or not math.isfinite(x):
        raise FaultRejected("out_of_range", f"TEST_CMD value: expected a finite number, got {x!r}")
    if x == 0:
        return EXP_BIAS, 0
    for exp in range(EXP_MAX + 1):
        mant = round(x / 10.0 ** (exp - EXP_BIAS))
        if abs(mant) <= MANT_MAX:
            return exp, int(mant)
    raise FaultRejected(
        "out_of_range", f"TEST_CMD value: expected |value| <= {MANT_MAX}e{EXP_MAX - EXP_BIAS}, got {_fmt(x)}"
    )


def decode_param_value(exp: int, mant: int) -> float:
    """MANT * 10^(EXP - 8), rounded to the exponent's decimal places."""
    e = int(exp) - EXP_BIAS
    v = int(mant) * 10.0 ** e
    return round(v, -e) if e < 0 else v


def quantise_param_value(x: float) -> float:
    """The value a receiver gets when ``x`` is sent in a PARAM frame."""
    return decode_param_value(*encode_param_value(x))


def encode_request(req: FaultRequest) -> list[dict[str, int]]:
    """TEST_CMD signal dictionaries for ``req``: one PARAM frame per set parameter, then INJECT.

    ``start_s`` is not carried by frames (a frame-commanded fault starts when it is received).
    """
    frames: list[dict[str, int]] = []
    items = [("value", req.value), ("value2", req.value2), ("duration_ms", req.duration_ms or None),
             ("on_ms", req.on_ms), ("off_ms", req.off_ms)]
    for name, v in items:
        if v is None:
            continue
        exp, mant = encode_param_value(v)
        frames.append({"OP": OP_PARAM, "PARAM": PARAM_IDS[name], "PARAM_EXP": exp, "PARAM_MANT": mant})
    frames.append({"OP": OP_INJECT, "FAULT": req.fault.code, "TARGET": req.target.code})
    return frames


def encode_clear(fault: FaultSpec, target: Target) -> dict[str, int]:
    """TEST_CMD signals that clear ``fault`` on ``target``."""
    return {"OP": OP_CLEAR, "CLR_FAULT": fault.code, "CLR_TARGET": target.code}


def encode_clear_all() -> dict[str, int]:
    """TEST_CMD signals that clear every fault of the receiver."""
    return {"OP": OP_CLEAR_ALL}


def _as_int(v: Any) -> int | None:
    """A decoded signal as an int (cantools may give a NamedSignalValue, a str or a float)."""
    if v is None:
        return None
    if hasattr(v, "value") and not isinstance(v, (int, float)):
        v = v.value
    if isinstance(v, str):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f) or f != int(f):
        return None
    return int(f)


def _op_of(v: Any) -> int | None:
    if isinstance(v, str):
        for code, name in OP_NAMES.items():
            if name == v:
                return code
        return None
    if hasattr(v, "name") and hasattr(v, "value") and not isinstance(v, (int, float)):
        return _as_int(v.value)
    return _as_int(v)


@dataclass
class TestCmdResult:
    """What one TEST_CMD frame meant to the receiver.

    ``op`` is "param", "inject", "clear", "clear_all" or "" (not understood). ``ok`` is False
    with ``reason`` and ``message`` set when the frame is refused. For "inject", ``request``;
    for "clear", ``fault`` and ``target``. ``foreign`` is True for a fault another owner applies
    (the receiver ignores it; its target and parameters are not checked).
    """

    op: str
    ok: bool = True
    request: FaultRequest | None = None
    fault: FaultSpec | None = None
    target: Target | None = None
    reason: str = ""
    message: str = ""
    foreign: bool = False

    @property
    def owner(self) -> str:
        spec = self.request.fault if self.request is not None else self.fault
        return spec.owner if spec is not None else ""


class TestCmdDecoder:
    """Receive side of TEST_CMD: PARAM frames collect, INJECT takes them. Never raises.

    Parameters
    ----------
    catalogue : FaultCatalogue
    param_timeout_s : float
        Parameters older than this at INJECT time are discarded (a sender that died between its
        PARAM frames and its INJECT must not leave them for the next command).
    owners : iterable of str, optional
        The owners whose faults this receiver applies (``{"plant"}``); a known fault of another
        owner gives ``foreign=True`` without checking its target. None: check everything.
    """

    __test__ = False  # not a pytest test class

    def __init__(self, catalogue: FaultCatalogue = CATALOGUE, param_timeout_s: float = 1.0,
                 owners: Iterable[str] | None = None):
        self.catalogue = catalogue
        self.param_timeout_s = param_timeout_s
        self.owners = None if owners is None else frozenset(owners)
        self.pending: dict[str, float] = {}
        self._pending_t: float | None = None
        self.stale_params = 0

    def reset(self) -> None:
        self.pending.clear()
        self._pending_t = None

    def _refuse(self, op: str, reason: str, message: str) -> TestCmdResult:
        return TestCmdResult(op, ok=False, reason=reason, message=message)

    def feed(self, t: float, signals: Mapping[str, Any], status: str = "ok") -> TestCmdResult:
        """Interpret one decoded TEST_CMD at time ``t`` (seconds)."""
        op = _op_of(signals.get("OP"))
        op_name = OP_NAMES.get(op, "") if op is not None else ""
        if status != "ok":
            if op == OP_INJECT:
                self.reset()
            return self._refuse(op_name, "bad_status", f"TEST_CMD refused: frame status {status!r}")
        if op not in OP_NAMES:
            return self._refuse("", "bad_op", f"TEST_CMD: unknown OP {signals.get('OP')!r}, expected 1..4")
        if op == OP_PARAM:
            pid = _as_int(signals.get("PARAM"))
            exp = _as_int(signals.get("PARAM_EXP"))
            mant = _as_int(signals.get("PARAM_MANT"))
            if pid not in PARAM_NAMES:
                return self._refuse("param", "bad_param", f"TEST_CMD: unknown PARAM id {signals.get('PARAM')!r}, expected 0..4")
            if exp is None or mant is None or not 0 <= exp <= EXP_MAX or abs(mant) > MANT_MAX + 1:
                return self._refuse("param", "bad_param", "TEST_CMD: PARAM frame without a valid PARAM_EXP/PARAM_MANT")
            if self._pending_t is not None and t - self._pending_t > self.param_timeout_s:
                self.pending.clear()
                self.stale_params += 1
            self.pending[PARAM_NAMES[pid]] = decode_param_value(exp, mant)
            self._pending_t = t
            return TestCmdResult("param")
        if op == OP_CLEAR_ALL:
            self.reset()
            return TestCmdResult("clear_all")
        if op == OP_CLEAR:
            try:
                fault = self.catalogue.fault_by_code(_as_int(signals.get("CLR_FAULT")))
                if self.owners is not None and fault.owner not in self.owners:
                    return TestCmdResult("clear", fault=fault, foreign=True)
                target = self.catalogue.target(_as_int(signals.get("CLR_TARGET")) or 0)
            except FaultRejected as exc:
                return self._refuse("clear", exc.reason, exc.message)
            if not fault.applies_to(target):
                return self._refuse("clear", "wrong_target", f"clear {fault.name}: not applicable to {target.name}")
            return TestCmdResult("clear", fault=fault, target=target)
        # OP_INJECT
        params = dict(self.pending)
        if self._pending_t is not None and t - self._pending_t > self.param_timeout_s:
            params = {}
            self.stale_params += 1
        self.reset()
        try:
            spec = self.catalogue.fault_by_code(_as_int(signals.get("FAULT")))
            if self.owners is not None and spec.owner not in self.owners:
                return TestCmdResult("inject", fault=spec, foreign=True)
            target = self.catalogue.target(_as_int(signals.get("TARGET")) or 0)
            req = self.catalogue.request(
                spec,
                target,
                params.get("value"),
                params.get("value2"),
                duration_ms=params.get("duration_ms", 0.0),
                on_ms=params.get("on_ms"),
                off_ms=params.get("off_ms"),
            )
        except FaultRejected as exc:
            return self._refuse("inject", exc.reason, exc.message)
        return TestCmdResult("inject", request=req)


__all__ = [
    "ROUTES",
    "RUNTIME_FAULTS",
    "SUPERVISOR_FAULTS",
    "BURST_MAX_MS",
    "BURST_MIN_MS",
    "CATALOGUE",
    "DURATION_MAX_MS",
    "FaultCatalogue",
    "FaultRejected",
    "FaultRequest",
    "FaultSpec",
    "OP_CLEAR",
    "OP_CLEAR_ALL",
    "OP_INJECT",
    "OP_PARAM",
    "PARAM_IDS",
    "ParamSpec",
    "REASONS",
    "TARGET_KINDS",
    "Target",
    "TestCmdDecoder",
    "TestCmdResult",
    "UNSCHEDULED_NODE_CODE0",
    "catalogue_for_config",
    "check_timing",
    "decode_param_value",
    "encode_clear",
    "encode_clear_all",
    "encode_param_value",
    "encode_request",
    "quantise_param_value",
]
