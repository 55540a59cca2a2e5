"""The system matrix of the time-triggered bus (TTCAN level 1 style): load, validate, time.

The ``[schedule]`` section of ``config/rig.toml`` describes one basic cycle of the scheduled bus
and the matrix of ``cycles_in_matrix`` basic cycles:

- a **reference window** at offset 0, in which the current time master sends ``REF``
  (cycle count, master id, gap flag, membership vector);
- **exclusive windows**, each owned by one node, carrying one or more of its messages; each
  message has a repeat factor (sent every ``repeat`` basic cycles) and a cycle offset (in the
  basic cycles ``c`` with ``c % repeat == cycle_offset``);
- **arbitrating windows** for event traffic (messages without ``GenMsgCycleTime``).

Times are offsets from the start of REF on the bus. A node keeps its cycle from the REF it
received (the frame's receive timestamp, which the embedded bus sets at the end of the frame,
minus the frame's length on the wire) and fires the Tx trigger of each of its windows at
``REF start + offset_us``. A frame may start until ``tx_enable_us`` after its trigger; after
that the slot is dropped ("lost"), never sent late.

:func:`build_schedule` checks the matrix against the nodes, the DBC file and the bit rate and
returns a :class:`Schedule`. Every inconsistency raises :class:`~rig.errors.ScheduleError`
naming the object, with expected against actual, for example::

    ScheduleError: DAQ_SPOOL: 10 ms in rig.toml, 20 ms in dcs.dbc

Frame lengths come from :mod:`rig.bus.bits`: the exact bits of a frame (stuffing included) for
timing, the worst case (Davis et al. 2007) for the static fit checks and the bus load.
"""

from __future__ import annotations

import difflib
import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal
from collections.abc import Sequence

from rig.bus import bits
from rig.bus.bits import frame_time_s
from rig.config import NON_NEGATIVE, POSITIVE, display_path, num
from rig.errors import ScheduleError

if TYPE_CHECKING:  # pragma: no cover
    from rig.config import NodeConfig, RigConfig, Where
    from rig.dbc import Codec, DbcMessage

#: Largest matrix: REF.CYCLE_COUNT has 6 bits.
MAX_CYCLES = 64
#: The harness and other untimed buses should stay below this load.
LOAD_LIMIT = 0.60


# --------------------------------------------------------------------------- config section


@dataclass(frozen=True)
class MessageSlot:
    """A message in an exclusive window, with its repeat factor and cycle offset."""

    name: str
    #: Sent every ``repeat`` basic cycles (a power of 2, at most ``cycles_in_matrix``).
    repeat: int = 1
    #: ... in the basic cycles ``c`` with ``c % repeat == cycle_offset``.
    cycle_offset: int = num(0, **NON_NEGATIVE)


@dataclass(frozen=True)
class WindowConfig:
    """``[[schedule.windows]]``: one time window of the basic cycle."""

    kind: Literal["reference", "exclusive", "arbitrating"]
    #: Start of the window after the start of REF, in microseconds.
    offset_us: float = num(**NON_NEGATIVE)
    #: Length of the window in microseconds.
    width_us: float = num(**POSITIVE)
    #: Name shown in tables and errors; default: the first message (or "ARB<n>").
    name: str = ""
    #: Owner node of an exclusive window (reference: the current time master; arbitrating: none).
    owner: str = ""
    #: Messages of the window: names, or tables {name, repeat, cycle_offset}.
    messages: list[str | MessageSlot] = num([])
    #: How long after the Tx trigger a transmission may still start; later, the slot is lost.
    tx_enable_us: float = num(300.0, **NON_NEGATIVE)


@dataclass(frozen=True)
class ScheduleConfig:
    """``[schedule]``: the time-triggered matrix of one bus. ``bus = ""``: no scheduled bus."""

    bus: str = ""
    basic_cycle_ms: float = num(10.0, **POSITIVE)
    cycles_in_matrix: int = 4
    #: Potential time masters, highest priority first.
    time_masters: list[str] = num([])
    #: A REF not received this long after the expected cycle start is missing (watch trigger).
    watch_us: float = num(1000.0, **POSITIVE)
    #: Extra wait per priority rank before a backup master takes over.
    takeover_step_us: float = num(2000.0, **NON_NEGATIVE)
    #: A scheduled node's steps are phase-locked to the cycle: one starts at most this long (and
    #: at least 400 us) before the node's first window, clear of the other nodes' Tx triggers.
    step_lead_us: float = num(1000.0, **NON_NEGATIVE)
    #: Real-time runtime: sleep until this long before a Tx trigger, then spin.
    spin_us: float = num(200.0, **NON_NEGATIVE)
    windows: list[WindowConfig] = num([])

    def _check_config(self, cfg: RigConfig, where: Where) -> None:
        if self.bus:
            sched = build_schedule(cfg)
            from rig.cpuplan import check as check_plan

            plan = check_plan(cfg, sched)
            if plan.collisions:
                more = f" (and {len(plan.collisions) - 1} more)" if len(plan.collisions) > 1 else ""
                raise ScheduleError(f"{display_path(cfg.path)}: CPU plan: {plan.collisions[0]}{more}")


# --------------------------------------------------------------------------- the built matrix
def folded_overlap(a0: float, alen: float, b0: float, blen: float, period: float) -> float:
    """Seconds that [a0, a0 + alen) and [b0, b0 + blen) share, folded onto one ``period``."""
    tot = 0.0
    for shift in (-period, 0.0, period):
        tot += max(0.0, min(a0 + alen, b0 + shift + blen) - max(a0, b0 + shift))
    return tot



@dataclass(frozen=True)
class Slot:
    """A message planned in a window."""

    name: str
    frame_id: int
    extended: bool
    length: int
    repeat: int
    cycle_offset: int
    #: Worst-case time on the wire (stuffing, intermission) in seconds.
    worst_s: float
    senders: tuple[str, ...] = ()

    def in_cycle(self, cycle: int) -> bool:
        """Is the message sent in basic cycle ``cycle``?"""
        return cycle % self.repeat == self.cycle_offset


@dataclass(frozen=True)
class Window:
    """One window of the basic cycle, times in seconds from the start of REF."""

    index: int
    name: str
    kind: str  #: "reference", "exclusive", "arbitrating"
    owner: str | None
    offset_s: float
    width_s: float
    tx_enable_s: float
    slots: tuple[Slot, ...] = ()
    #: ``by_cycle[c]``: the slots sent in basic cycle ``c`` of the matrix (filled by the builder).
    by_cycle: tuple[tuple[Slot, ...], ...] = ()

    @property
    def end_s(self) -> float:
        return self.offset_s + self.width_s

    def slots_in(self, cycle: int) -> tuple[Slot, ...]:
        """The slots of this window sent in basic cycle ``cycle``."""
        if self.by_cycle:
            return self.by_cycle[cycle % len(self.by_cycle)]
        return tuple(s for s in self.slots if s.in_cycle(cycle))

    def contains(self, start_s: float, duration_s: float, tol_s: float = 1e-6) -> bool:
        """Does a frame starting at cycle time ``start_s`` lie inside the window?"""
        return self.offset_s - tol_s <= start_s and start_s + duration_s <= self.end_s + tol_s


@dataclass
class Schedule:
    """The validated matrix of the scheduled bus. Build it with :func:`build_schedule`."""

    bus: str
    bitrate: float
    dbc_name: str
    config_name: str
    cycle_s: float
    cycles: int
    masters: tuple[str, ...]
    node_ids: dict[str, int]
    windows: tuple[Window, ...]
    ref: Slot
    watch_s: float
    takeover_step_s: float
    step_lead_s: float
    spin_s: float
    #: Messages of the scheduled bus without GenMsgCycleTime (sent in arbitrating windows).
    event_messages: frozenset[str] = frozenset()
    window_of: dict[str, Window] = field(default_factory=dict)
    #: Step period of each window owner (from [nodes.*].rate_hz), for :meth:`step_phase_s`.
    step_periods: dict[str, float] = field(default_factory=dict)
    _phases: dict[str, float] | None = field(default=None, repr=False)

    # ----------------------------------------------------------------- views
    @property
    def ref_window(self) -> Window:
        return next(w for w in self.windows if w.kind == "reference")

    @property
    def exclusive(self) -> tuple[Window, ...]:
        return tuple(w for w in self.windows if w.kind == "exclusive")

    @property
    def arbitrating(self) -> tuple[Window, ...]:
        return tuple(w for w in self.windows if w.kind == "arbitrating")

    def windows_of_node(self, node: str) -> tuple[Window, ...]:
        """Exclusive windows owned by ``node``, in time order."""
        return tuple(w for w in self.exclusive if w.owner == node)

    def owners(self) -> list[str]:
        """Owners of exclusive windows, in time order of their first window."""
        out: list[str] = []
        for w in self.exclusive:
            if w.owner not in out:
                out.append(w.owner)
        return out

    def rank(self, node: str) -> int | None:
        """Priority rank of a potential time master (0 = highest), None for other nodes."""
        return self.masters.index(node) if node in self.masters else None

    def master_by_id(self, node_id: int) -> str | None:
        for name in self.masters:
            if self.node_ids.get(name) == node_id:
                return name
        return None

    @property
    def handover_s(self) -> float:
        """Cycle time at which a returning higher-priority master sends its first REF: the end
        of the last exclusive window. What comes after (the arbitrating windows and the free
        tail) is the backup's margin to hear it before its own next REF: with the free tail
        alone (600 us in the shipped schedule), a handover REF a few hundred microseconds late
        was still on its way when the backup sent its own, and that cycle had two REFs. The
        events waiting for that cycle's arbitrating window go in the next one's."""
        timed = [w.end_s for w in self.windows if w.kind != "arbitrating"]
        return max(timed or [w.end_s for w in self.windows])

    def takeover_s(self, rank: int) -> float:
        """Time after the start of the last REF at which the master of ``rank`` takes over."""
        return self.cycle_s + self.watch_s + rank * self.takeover_step_s

    def step_phase_s(self, node: str, period_s: float | None = None, busy_s: float = 200e-6) -> float | None:
        """Cycle time at which the steps of ``node`` are phase-locked (None: it owns no window).

        One step comes before the node's first window, between ``step_lead_us`` and 400 us ahead of
        it, so that its data are fresh in its slot. Within that range the lead is chosen (in 50 us
        steps, the longest lead winning ties) so that a step of ``busy_s`` keeps out of the last
        stretch before every other node's Tx trigger (its final spin, ``spin_us``, and 100 us
        around it) and, with half the weight, out of the steps already placed (owners in time
        order), all folded onto the step period: on a small machine the nodes' steps then do not
        pile up in front of someone's slot. Every node computes the same plan from the schedule.
        """
        if period_s is not None and self.step_periods.get(node) != period_s:
            self.step_periods = {**self.step_periods, node: period_s}
            self._phases = None
        if self._phases is None:
            self._phases = self._plan_phases(busy_s)
        return self._phases.get(node)

    def _plan_phases(self, busy_s: float) -> dict[str, float]:
        trig = [w.offset_s for w in self.windows if w.kind in ("exclusive", "reference")]
        owner_of = {w.offset_s: w.owner for w in self.windows if w.kind == "exclusive"}
        placed: list[float] = []
        out: dict[str, float] = {}
        lo = min(400e-6, self.step_lead_s)
        n = int(round((self.step_lead_s - lo) / 50e-6))
        overlap = folded_overlap
        for node in self.owners():
            p = self.step_periods.get(node)
            if not p:
                continue
            first = self.windows_of_node(node)[0].offset_s
            best, best_cost = self.step_lead_s, None
            for k in range(n + 1):
                lead = self.step_lead_s - k * 50e-6
                ph = (first - lead) % p
                cost = 0.0
                for t in trig:
                    if owner_of.get(t) == node:
                        continue
                    cost += overlap(ph, busy_s, (t - self.spin_s - 100e-6) % p, self.spin_s + 200e-6, p)
                for q in placed:
                    cost += 0.5 * overlap(ph, busy_s, q % p, busy_s, p)
                if best_cost is None or cost < best_cost - 1e-12:
                    best, best_cost = lead, cost
            out[node] = first - best
            placed.append(first - best)
        return out

    # ----------------------------------------------------------------- load
    def cycle_frames_s(self, cycle: int) -> float:
        """Worst-case frame time of REF and the exclusive slots of basic cycle ``cycle``."""
        t = self.ref.worst_s
        for w in self.exclusive:
            t += sum(s.worst_s for s in w.slots_in(cycle))
        return t

    def load(self) -> float:
        """Bus load of the scheduled traffic in the busiest basic cycle (worst-case stuffing)."""
        return max(self.cycle_frames_s(c) for c in range(self.cycles)) / self.cycle_s

    def min_cycle_s(self) -> tuple[float, float]:
        """Bus-limited minimum basic cycle: ``(frames only, frames + Tx enable intervals)``.

        Frames only: REF and the busiest cycle's slots back to back, plus one 8-byte frame per
        arbitrating window. With the layout's Tx enable intervals: each window needs its Tx
        enable plus its frames.
        """
        arb = len(self.arbitrating) * bits.worst_case_bits(8) / self.bitrate
        frames = max(self.cycle_frames_s(c) for c in range(self.cycles)) + arb
        laid = arb
        for w in self.windows:
            if w.kind == "arbitrating":
                continue
            laid += w.tx_enable_s + max(sum(s.worst_s for s in w.slots_in(c)) for c in range(self.cycles))
        return frames, laid


# --------------------------------------------------------------------------- frame timing

# A frame's exact time on the bus is :func:`rig.bus.bits.frame_time_s` (imported above, and
# importable from here as ``rig.schedule.frame_time_s``); the static checks use the worst case.


def worst_frame_s(length: int, extended: bool, bitrate: float) -> float:
    """Worst-case seconds of a classical frame of ``length`` bytes."""
    return bits.worst_case_bits(min(length, 8), extended) / bitrate


# --------------------------------------------------------------------------- building


def _names(xs: Sequence[str]) -> str:
    return ", ".join(xs)


def _mean(name: str, choices: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _fmt_us(s: float) -> str:
    v = s * 1e6
    return f"{v:.0f}" if abs(v - round(v)) < 1e-6 else f"{v:.1f}"


def _fmt_ms(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class _BuildContext:
    """What every step of :func:`build_schedule` reads: the section, the scheduled bus, its DBC."""

    sc: ScheduleConfig
    cfg_name: str
    bitrate: float
    codec: Codec
    dbc_name: str
    cycle_s: float
    #: ``cycles_in_matrix``.
    cycles: int
    nodes: dict[str, NodeConfig]


@dataclass(frozen=True)
class _BuiltWindows:
    """The windows in config order, the window of each exclusive message, and the slot of REF."""

    windows: tuple[Window, ...]
    window_of: dict[str, Window]
    ref_slot: Slot


def _context(cfg: RigConfig, codec_type: type[Codec]) -> _BuildContext:
    """Check the scheduled bus and the matrix size; load the bus's DBC."""
    sc: ScheduleConfig = cfg.schedule
    cfg_name = cfg.path.name
    if sc.bus not in cfg.bus:
        buses = list(cfg.bus)
        raise ScheduleError(
            f"schedule.bus: expected one of {', '.join(map(json.dumps, buses))}, got {json.dumps(sc.bus)}"
            + _mean(sc.bus, buses))
    bus_cfg = cfg.bus[sc.bus]
    bitrate = float(bus_cfg.bitrate)
    codec = codec_type(bus_cfg.dbc_path, sc.bus)
    dbc_name = bus_cfg.dbc_path.name
    cycle_s = sc.basic_cycle_ms / 1000.0
    m = sc.cycles_in_matrix
    if not (0 < m <= MAX_CYCLES and m & (m - 1) == 0):
        raise ScheduleError(f"schedule.cycles_in_matrix: expected a power of 2 (1, 2, 4, ... {MAX_CYCLES}), got {m}")
    return _BuildContext(sc=sc, cfg_name=cfg_name, bitrate=bitrate, codec=codec, dbc_name=dbc_name,
                         cycle_s=cycle_s, cycles=m, nodes=cfg.nodes)


def _check_node(ctx: _BuildContext, name: str, what: str) -> None:
    """``name`` is a node on the scheduled bus with a node id."""
    nodes = ctx.nodes
    known = sorted(nodes)
    if name not in nodes:
        raise ScheduleError(f"{what}: {json.dumps(name)} is not a node in [nodes] (expected one of {_names(known)})"
                            + _mean(name, known))
    n = nodes[name]
    if ctx.sc.bus not in n.buses:
        raise ScheduleError(f"{what}: node {name} is not attached to bus {ctx.sc.bus} (its buses: {_names(n.buses)})")
    if not n.node_id:
        raise ScheduleError(f"{what}: node {name} has node_id 0; expected 1..15 (its membership bit)")


def _check_time_masters(ctx: _BuildContext) -> None:
    """At least one potential time master, each a node of the bus, none listed twice."""
    sc = ctx.sc
    if not sc.time_masters:
        raise ScheduleError("schedule.time_masters: expected at least one potential time master, got none")
    for i, name in enumerate(sc.time_masters):
        _check_node(ctx, name, f"schedule.time_masters[{i}]")
        if sc.time_masters.index(name) != i:
            raise ScheduleError(f"schedule.time_masters[{i}]: {name} is listed twice")


def _window_name(i: int, wc: WindowConfig, slots_in: Sequence[MessageSlot], n_arb: int) -> str:
    """The configured name, else "ARB"/"ARB<n>" (``n_arb``: unnamed arbitrating windows so far, this
    one included), else the first message, else "windows[<i>]"."""
    if wc.name:
        return wc.name
    if wc.kind == "arbitrating":
        return f"ARB{n_arb}" if n_arb > 1 else "ARB"
    if slots_in:
        return slots_in[0].name
    return f"windows[{i}]"


def _window_owner(ctx: _BuildContext, wc: WindowConfig, label: str, slots_in: Sequence[MessageSlot]) -> str | None:
    """Check the owner and the message count against the window's kind; the owner (exclusive only)."""
    owner: str | None = None
    if wc.kind == "exclusive":
        if not wc.owner:
            raise ScheduleError(f"{label}: an exclusive window needs an owner node, got none")
        _check_node(ctx, wc.owner, f"{label}: owner")
        owner = wc.owner
        if not slots_in:
            raise ScheduleError(f"{label}: an exclusive window needs at least one message, got none")
    else:
        if wc.owner:
            who = "the current time master" if wc.kind == "reference" else "no owner"
            art = "an" if wc.kind[0] in "aeiou" else "a"
            raise ScheduleError(f"{label}: {art} {wc.kind} window has {who}; expected no owner, "
                                f"got {json.dumps(wc.owner)}")
    if wc.kind == "arbitrating" and slots_in:
        raise ScheduleError(f"{label}: an arbitrating window carries any event message; expected no messages, "
                            f"got {', '.join(s.name for s in slots_in)}")
    if wc.kind == "reference" and len(slots_in) != 1:
        raise ScheduleError(f"{label}: a reference window carries exactly one message (REF), got {len(slots_in)}")
    return owner


def _slot_message(ctx: _BuildContext, s: MessageSlot, kind: str, owner: str | None) -> DbcMessage:
    """The DBC message of slot ``s``, checked to exist and to be sent by the window's owner (REF:
    by every time master)."""
    codec, dbc_name = ctx.codec, ctx.dbc_name
    if not codec.has(s.name):
        raise ScheduleError(f"{s.name}: no such message in {dbc_name}" + _mean(s.name, codec.names()))
    msg = codec.message(s.name)
    senders = tuple(msg.senders or ())
    if kind == "reference":
        for tm in ctx.sc.time_masters:
            if tm not in senders:
                raise ScheduleError(f"{s.name}: sent by {_names(senders) or 'nobody'} in {dbc_name}; "
                                    f"expected the time master {tm} among its senders")
    elif owner not in senders:
        raise ScheduleError(f"{s.name}: sent by {_names(senders) or 'nobody'} in {dbc_name}, "
                            f"window owner is {owner}")
    return msg


def _check_slot_period(ctx: _BuildContext, s: MessageSlot, msg: DbcMessage) -> None:
    """Repeat factor and cycle offset valid; basic cycle x repeat equals the DBC's GenMsgCycleTime."""
    sc, m, dbc_name = ctx.sc, ctx.cycles, ctx.dbc_name
    if not (0 < s.repeat <= m and s.repeat & (s.repeat - 1) == 0):
        raise ScheduleError(f"{s.name}: repeat {s.repeat}: expected a power of 2 up to cycles_in_matrix ({m})")
    if not 0 <= s.cycle_offset < s.repeat:
        raise ScheduleError(f"{s.name}: cycle_offset {s.cycle_offset}: expected 0 .. {s.repeat - 1} (below repeat {s.repeat})")
    planned_ms = sc.basic_cycle_ms * s.repeat
    ct = msg.cycle_time
    if not ct:
        raise ScheduleError(f"{s.name}: {_fmt_ms(planned_ms)} ms in {ctx.cfg_name}, "
                            f"no GenMsgCycleTime (an event message) in {dbc_name}")
    if abs(float(ct) - planned_ms) > 1e-9:
        raise ScheduleError(f"{s.name}: {_fmt_ms(planned_ms)} ms in {ctx.cfg_name}, {_fmt_ms(float(ct))} ms in {dbc_name}")


def _window_slots(ctx: _BuildContext, kind: str, owner: str | None, wname: str, slots_in: Sequence[MessageSlot],
                  window_of: dict[str, Window], ref_slot: Slot | None) -> list[Slot]:
    """The slots of one window, each checked against the DBC and scheduled only once."""
    slots: list[Slot] = []
    for s in slots_in:
        msg = _slot_message(ctx, s, kind, owner)
        _check_slot_period(ctx, s, msg)
        if s.name in window_of or (ref_slot is not None and ref_slot.name == s.name) or \
                any(x.name == s.name for x in slots):
            other = window_of[s.name].name if s.name in window_of else wname
            raise ScheduleError(f"{s.name}: scheduled twice (windows {other} and {wname}); expected one window per message")
        slots.append(Slot(s.name, msg.frame_id, bool(msg.is_extended_frame), int(msg.length), s.repeat,
                          s.cycle_offset, worst_frame_s(int(msg.length), bool(msg.is_extended_frame), ctx.bitrate),
                          tuple(msg.senders or ())))
    return slots


def _build_windows(ctx: _BuildContext) -> _BuiltWindows:
    """The windows of ``[[schedule.windows]]`` with their slots, in config order; exactly one
    reference window, at offset 0."""
    m = ctx.cycles
    windows: list[Window] = []
    window_of: dict[str, Window] = {}
    ref_slot: Slot | None = None
    n_arb = 0
    seen_names: set[str] = set()
    for i, wc in enumerate(ctx.sc.windows):
        slots_in: list[MessageSlot] = [s if isinstance(s, MessageSlot) else MessageSlot(s) for s in wc.messages]
        if not wc.name and wc.kind == "arbitrating":
            n_arb += 1
        wname = _window_name(i, wc, slots_in, n_arb)
        label = f"window {wname}"
        if wname in seen_names:
            raise ScheduleError(f"{label}: the name is used by two windows; expected unique window names")
        seen_names.add(wname)
        owner = _window_owner(ctx, wc, label, slots_in)
        slots = _window_slots(ctx, wc.kind, owner, wname, slots_in, window_of, ref_slot)
        w = Window(i, wname, wc.kind, owner, wc.offset_us * 1e-6, wc.width_us * 1e-6, wc.tx_enable_us * 1e-6,
                   tuple(slots), tuple(tuple(x for x in slots if x.in_cycle(c)) for c in range(m)))
        if wc.kind == "reference":
            if ref_slot is not None:
                raise ScheduleError(f"{label}: a second reference window; expected exactly one")
            ref_slot = slots[0]
            if wc.offset_us != 0:
                raise ScheduleError(f"{label}: a reference window opens the cycle; expected offset_us 0, got {wc.offset_us:g}")
        else:
            for sl in slots:
                window_of[sl.name] = w
        windows.append(w)
    if ref_slot is None:
        raise ScheduleError("schedule.windows: expected one reference window (kind = \"reference\") at offset 0, got none")
    return _BuiltWindows(windows=tuple(windows), window_of=window_of, ref_slot=ref_slot)


def _check_inside_cycle(ctx: _BuildContext, windows: Sequence[Window]) -> None:
    """Every window ends within the basic cycle."""
    cycle_s = ctx.cycle_s
    for w in windows:
        if w.end_s > cycle_s + 1e-9:
            raise ScheduleError(f"window {w.name}: ends at {_fmt_us(w.end_s)} us, after the end of the basic cycle "
                                f"({_fmt_us(cycle_s)} us)")


def _ordered_without_overlap(windows: Sequence[Window]) -> list[Window]:
    """The windows in time order (config order on ties), checked not to overlap."""
    ordered = sorted(windows, key=lambda w: (w.offset_s, w.index))
    for a, b in zip(ordered, ordered[1:]):
        if b.offset_s < a.end_s - 1e-9:
            raise ScheduleError(f"window {b.name} ({_fmt_us(b.offset_s)} .. {_fmt_us(b.end_s)} us) overlaps window "
                                f"{a.name} ({_fmt_us(a.offset_s)} .. {_fmt_us(a.end_s)} us)")
    return ordered


def _check_frames_fit(ctx: _BuildContext, ordered: Sequence[Window]) -> None:
    """An arbitrating window holds an 8-byte frame; any other holds its Tx enable plus the
    worst-case frames of its slots in every basic cycle, at the bus's bit rate."""
    bitrate, m = ctx.bitrate, ctx.cycles
    kbit = f"{bitrate / 1000:g} kbit/s"
    max8 = worst_frame_s(8, False, bitrate)
    for w in ordered:
        if w.kind == "arbitrating":
            if w.width_s < max8 - 1e-12:
                raise ScheduleError(f"window {w.name}: {_fmt_us(w.width_s)} us; expected at least one 8-byte frame "
                                    f"({_fmt_us(max8)} us at {kbit})")
            continue
        for c in range(m):
            sl = w.slots_in(c)
            need = w.tx_enable_s + sum(s.worst_s for s in sl)
            if need > w.width_s + 1e-12:
                nf = len(sl)
                raise ScheduleError(
                    f"window {w.name}: Tx enable {_fmt_us(w.tx_enable_s)} us + {nf} frame{'s' if nf != 1 else ''} of "
                    f"{_fmt_us(need - w.tx_enable_s)} us (worst-case stuffing at {kbit}) = {_fmt_us(need)} us; "
                    f"expected <= the window's {_fmt_us(w.width_s)} us")


def _check_periodic_have_windows(ctx: _BuildContext, built: _BuiltWindows) -> None:
    """Every periodic message of the bus's DBC has a window."""
    for msg in ctx.codec.db.messages:
        if msg.cycle_time and msg.name not in built.window_of and msg.name != built.ref_slot.name:
            raise ScheduleError(f"{msg.name}: periodic message of {ctx.dbc_name} (sent by {_names(msg.senders or ()) or 'nobody'}) "
                                f"has no window in the schedule")


def _check_master_timing(ctx: _BuildContext, windows: Sequence[Window]) -> None:
    """Watch trigger, takeover steps, the free tail for a master handover, and the step lead
    against the basic cycle."""
    sc, cycle_s = ctx.sc, ctx.cycle_s
    ref_w = next(w for w in windows if w.kind == "reference")
    if sc.watch_us * 1e-6 < ref_w.width_s - 1e-12:
        raise ScheduleError(f"schedule.watch_us: expected at least the reference window's width "
                            f"({_fmt_us(ref_w.width_s)} us), got {sc.watch_us:g}")
    n_m = len(sc.time_masters)
    last = (sc.watch_us + (n_m - 1) * sc.takeover_step_us) * 1e-6
    if last >= cycle_s:
        raise ScheduleError(
            f"schedule.takeover_step_us: the last potential master would take over {_fmt_us(cycle_s + last)} us after "
            f"the last REF; expected within 2 basic cycles (watch_us + {n_m - 1} x takeover_step_us < {_fmt_us(cycle_s)} us)")
    if n_m > 1:
        tail = cycle_s - max(w.end_s for w in windows)
        need = ref_w.width_s
        if tail < need - 1e-12:
            raise ScheduleError(
                f"schedule: {n_m} time masters need a free tail after the last window for a master handover; "
                f"expected >= {_fmt_us(need)} us (the reference window's width), got {_fmt_us(tail)} us")
    if sc.step_lead_us * 1e-6 >= cycle_s:
        raise ScheduleError(f"schedule.step_lead_us: expected less than the basic cycle ({_fmt_us(cycle_s)} us), "
                            f"got {sc.step_lead_us:g}")


def _make_schedule(ctx: _BuildContext, built: _BuiltWindows, ordered: Sequence[Window]) -> Schedule:
    """The :class:`Schedule` of the checked matrix, windows in time order."""
    sc, nodes = ctx.sc, ctx.nodes
    ids = {name: n.node_id for name, n in nodes.items() if n.node_id}
    events = frozenset(msg.name for msg in ctx.codec.db.messages if not msg.cycle_time)
    return Schedule(
        bus=sc.bus, bitrate=ctx.bitrate, dbc_name=ctx.dbc_name, config_name=ctx.cfg_name, cycle_s=ctx.cycle_s,
        cycles=ctx.cycles, masters=tuple(sc.time_masters), node_ids=ids, windows=tuple(ordered), ref=built.ref_slot,
        watch_s=sc.watch_us * 1e-6, takeover_step_s=sc.takeover_step_us * 1e-6, step_lead_s=sc.step_lead_us * 1e-6,
        spin_s=sc.spin_us * 1e-6, event_messages=events, window_of=built.window_of,
        step_periods={w.owner: 1.0 / nodes[w.owner].rate_hz for w in ordered if w.kind == "exclusive"})


def build_schedule(cfg: RigConfig) -> Schedule | None:
    """Validate ``cfg.schedule`` against the nodes, the DBC and the bit rate; None without one.

    Raises
    ------
    ScheduleError
        The first inconsistency found, naming the object.
    """
    from rig.dbc import Codec  # rig.dbc imports cantools: keep config loading light without a schedule

    if not cfg.schedule.bus:
        return None
    ctx = _context(cfg, Codec)
    _check_time_masters(ctx)
    built = _build_windows(ctx)
    # timing: inside the cycle, no overlap, frames fit
    _check_inside_cycle(ctx, built.windows)
    ordered = _ordered_without_overlap(built.windows)
    _check_frames_fit(ctx, ordered)
    _check_periodic_have_windows(ctx, built)
    _check_master_timing(ctx, built.windows)
    return _make_schedule(ctx, built, ordered)


# --------------------------------------------------------------------------- bus load of untimed buses


@dataclass
class BusLoad:
    """Load of one bus from its DBC cycle times (untimed) or its schedule (scheduled)."""

    bus: str
    bitrate: float
    scheduled: bool
    load: float
    #: (message, period_ms, worst_us) of the periodic messages.
    messages: list[tuple[str, float, float]] = field(default_factory=list)
    events: list[str] = field(default_factory=list)


def untimed_load(cfg: RigConfig, bus: str) -> BusLoad:
    """Load of an untimed bus from GenMsgCycleTime and frame lengths (worst-case stuffing)."""
    from rig.dbc import Codec

    b = cfg.bus[bus]
    codec = Codec(b.dbc_path, bus)
    rate = float(b.bitrate)
    out = BusLoad(bus, rate, False, 0.0)
    for msg in codec.db.messages:
        w = worst_frame_s(int(msg.length), bool(msg.is_extended_frame), rate)
        if msg.cycle_time:
            out.messages.append((msg.name, float(msg.cycle_time), w * 1e6))
            out.load += w / (msg.cycle_time / 1000.0)
        else:
            out.events.append(msg.name)
    return out


# --------------------------------------------------------------------------- table


def _table(rows: list[list[str]], right: set[int]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    out = []
    for r in rows:
        cells = [c.rjust(widths[i]) if i in right else c.ljust(widths[i]) for i, c in enumerate(r)]
        out.append("  ".join(cells).rstrip())
    return out


def render(cfg: RigConfig, sched: Schedule | None) -> str:
    """The text of ``rig schedule show``: matrix, timing, load per bus, minimum basic cycle."""
    lines: list[str] = []
    if sched is None:
        lines.append("no scheduled bus ([schedule].bus is empty): every bus is untimed")
    else:
        s = sched
        kbit = f"{s.bitrate / 1000:g} kbit/s"
        masters = " > ".join(s.masters)
        lines.append(f"schedule of bus {s.bus} ({kbit}, {s.dbc_name}): basic cycle {s.cycle_s * 1e3:g} ms, "
                     f"{s.cycles} basic cycles in the matrix, time masters {masters}")
        lines.append("")
        rows = [["window", "kind", "owner", "offset_us", "end_us", "width_us", "tx_enable_us", "frames_us", "slack_us",
                 "messages (repeat/cycle offset)"]]
        for w in s.windows:
            if w.kind == "arbitrating":
                rows.append([w.name, w.kind, "-", _fmt_us(w.offset_s), _fmt_us(w.end_s), _fmt_us(w.width_s), "-", "-", "-",
                             "event: " + (", ".join(sorted(s.event_messages)) or "-")])
                continue
            frames = max(sum(x.worst_s for x in w.slots_in(c)) for c in range(s.cycles))
            slack = w.width_s - w.tx_enable_s - frames
            owner = "(master)" if w.kind == "reference" else (w.owner or "-")
            msgs = ", ".join(f"{x.name} {x.repeat}/{x.cycle_offset}" for x in w.slots)
            rows.append([w.name, w.kind, owner, _fmt_us(w.offset_s), _fmt_us(w.end_s), _fmt_us(w.width_s),
                         _fmt_us(w.tx_enable_s), _fmt_us(frames), _fmt_us(slack), msgs])
        tail = s.cycle_s - max(w.end_s for w in s.windows)
        rows.append(["(free)", "idle", "-", _fmt_us(s.cycle_s - tail), _fmt_us(s.cycle_s), _fmt_us(tail), "-", "-", "-",
                     f"a returning master's handover REF comes at {_fmt_us(s.handover_s)} us" if len(s.masters) > 1 else "-"])
        lines += _table(rows, {3, 4, 5, 6, 7, 8})
        lines.append("")
        lines.append("matrix (x: sent in that basic cycle):")
        rows = [["message", "window", "id"] + [f"c{c}" for c in range(s.cycles)]]
        for w in s.windows:
            if w.kind == "arbitrating":
                rows.append(["(event)", w.name, "-"] + ["arb"] * s.cycles)
                continue
            for x in w.slots:
                rows.append([x.name, w.name, f"0x{x.frame_id:03X}"] + ["x" if x.in_cycle(c) else "." for c in range(s.cycles)])
        rows.append(["frames_us", "", ""] + [_fmt_us(s.cycle_frames_s(c)) for c in range(s.cycles)])
        lines += _table(rows, set(range(3, 3 + s.cycles)))
        lines.append("")
        arb = sum(w.width_s for w in s.arbitrating)
        n8 = int(arb // worst_frame_s(8, False, s.bitrate)) if s.arbitrating else 0
        load = s.load()
        lines.append(f"bus {s.bus}: scheduled load {load * 100:.1f} % (busiest basic cycle: "
                     f"{_fmt_us(load * s.cycle_s)} us of frames per {_fmt_us(s.cycle_s)} us, worst-case stuffing); "
                     f"arbitrating windows {_fmt_us(arb)} us per cycle (room for {n8} 8-byte frames)")
        fmin, laid = s.min_cycle_s()
        lines.append(f"bus-limited minimum basic cycle: {fmin * 1e3:.3f} ms (frames back to back); "
                     f"{laid * 1e3:.3f} ms with this layout's Tx enable intervals")
        lines.append(f"time masters: {masters}; watch trigger {_fmt_us(s.watch_s)} us after the expected REF; "
                     f"takeover by rank r at {_fmt_us(s.takeover_s(0))} + r x {_fmt_us(s.takeover_step_s)} us after the last REF")
    for bus in cfg.bus:
        if sched is not None and bus == sched.bus:
            continue
        bl = untimed_load(cfg, bus)
        verdict = "under" if bl.load < LOAD_LIMIT else "NOT under"
        lines.append(f"bus {bus} ({bl.bitrate / 1000:g} kbit/s, untimed): load {bl.load * 100:.1f} % from "
                     f"GenMsgCycleTime and frame lengths (worst-case stuffing, {len(bl.messages)} periodic messages): "
                     f"{verdict} {LOAD_LIMIT * 100:.0f} %")
    return "\n".join(lines)


def describe(sched: Schedule) -> dict[str, Any]:
    """A JSON-ready description of the matrix (for tools such as the monitor)."""
    return {
        "bus": sched.bus,
        "bitrate": sched.bitrate,
        "basic_cycle_us": sched.cycle_s * 1e6,
        "cycles_in_matrix": sched.cycles,
        "time_masters": list(sched.masters),
        "windows": [
            {
                "name": w.name, "kind": w.kind, "owner": w.owner, "offset_us": w.offset_s * 1e6,
                "width_us": w.width_s * 1e6, "tx_enable_us": w.tx_enable_s * 1e6,
                "messages": [{"name": s.name, "frame_id": s.frame_id, "repeat": s.repeat,
                              "cycle_offset": s.cycle_offset} for s in w.slots],
            }
            for w in sched.windows
        ],
    }


__all__ = [
    "BusLoad", "LOAD_LIMIT", "MessageSlot", "Schedule", "ScheduleConfig", "Slot", "Window", "WindowConfig",
    "build_schedule", "describe", "frame_time_s", "render", "untimed_load", "worst_frame_s",
]
