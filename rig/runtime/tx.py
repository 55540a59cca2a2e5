"""The transmit side of a node: message buffers, the local bus guardian, the Tx triggers of the
node's exclusive windows and the arbitrating windows for its event messages.

- A message the node returns for one of its windows goes into a buffer, the latest value
  winning; at the window's Tx trigger it is encoded (COUNTER, CRC, MAC filled now) and sent. A
  buffer is sent once per update: a node that stops updating falls silent.
- A periodic message of the scheduled bus that the node has no window for is refused and
  counted; event messages wait for the next arbitrating window.
- A trigger that cannot be served within ``tx_enable_us`` is dropped and counted, never sent late.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence

import can

from rig.errors import DbcError
from rig.node import Tx
from rig.runtime.frames import ArbWindow, BusState, EventFrame, Out, PreparedSlot, SlotFrame, TxTrigger
from rig.runtime.metrics import Limiter, ShellMetrics
from rig.schedule import Schedule, Window, worst_frame_s
from rig.secoc import SecOC

#: Event frames waiting for an arbitrating window.
EVENT_QUEUE_MAX = 64


class FrameEncoder:
    """Encodes a node's outgoing messages: alive counter, CRC and, when the message has one,
    SecOC MAC with a fresh freshness value. Problems are counted and logged, never raised."""

    def __init__(self, name: str, secoc: SecOC, freshness: Callable[[float], int], metrics: ShellMetrics,
                 limit: Limiter):
        self.name = name
        self.secoc = secoc
        self.freshness = freshness
        self.metrics = metrics
        self.limit = limit

    def encode(self, st: BusState, name: str, signals: Mapping[str, float], now: float) -> can.Message | None:
        try:
            enc = st.encoder(name)
            counter = st.counters.get(name, 0) if enc.has_counter else None
            if enc.has_mac:
                return enc.encode(signals, counter=counter, secoc=self.secoc, freshness=int(self.freshness(now)),
                                  timestamp=now)
            return enc.encode(signals, counter=counter, timestamp=now)
        except (DbcError, TypeError, ValueError, KeyError) as exc:
            self.metrics.count("tx_errors")
            self.limit("encode:" + name, now, "%s: cannot encode %s: %s", self.name, name, exc)
            return None


class TxPlan:
    """Buffers, guardian and triggers of one node (time as an input)."""

    def __init__(self, name: str, sched: Schedule | None, tt_bus: str | None, my_windows: Sequence[Window],
                 buses: Mapping[str, BusState], encoder: FrameEncoder, metrics: ShellMetrics, limit: Limiter):
        self.name = name
        self.sched = sched
        self.tt_bus = tt_bus
        self.my_windows = tuple(my_windows)
        self.my_slots = {sl.name: w for w in self.my_windows for sl in w.slots}
        self.buses = buses
        self.encoder = encoder
        self.metrics = metrics
        self.limit = limit
        # routing: message name -> bus, when unique among the node's buses
        self.tx_bus: dict[str, str | None] = {}
        for b, st in buses.items():
            for n in st.codec.names():
                self.tx_bus[n] = b if n not in self.tx_bus else None
        self.buffer: dict[str, Mapping[str, float]] = {}
        self.fresh: set[str] = set()
        self._buf_version = 0
        self._prepared: PreparedSlot | None = None
        self.events: deque[EventFrame] = deque()
        #: the Tx triggers of this cycle not yet served, in time order
        self.triggers: list[TxTrigger] = []
        #: the arbitrating windows of this cycle not yet opened, in time order
        self.arbitrating: list[ArbWindow] = []

    # ----------------------------------------------------------------- cycle
    def open_cycle(self, start: float, cc: int, arm: bool, slip_s: float) -> None:
        """A basic cycle (count ``cc``) began at ``start``: the triggers left of the old one are
        lost; arm this one's (``arm`` False: integration, follow only) and its arbitrating windows."""
        for tr in self.triggers:  # (never served: the next REF came first)
            self.metrics.lost(tr.t, tr.window.name, start - tr.t, cc=(cc - 1) % max(1, self.sched.cycles),
                              enable_s=tr.window.tx_enable_s, served=False)
        if arm:
            self.triggers = sorted((TxTrigger(start + w.offset_s + slip_s, start + w.offset_s, w)
                                    for w in self.my_windows if w.slots_in(cc)), key=lambda x: x.t)
        else:
            self.triggers = []
        self.arbitrating = [ArbWindow(start + w.offset_s, start + w.end_s, w) for w in self.sched.arbitrating]
        self._prepared = None

    def shift(self, shift_s: float) -> None:
        """The cycle start moved by ``shift_s`` (the master's own REF came back)."""
        self.triggers = [tr.shifted(shift_s) for tr in self.triggers]
        self.arbitrating = [a.shifted(shift_s) for a in self.arbitrating]
        self._prepared = None

    @property
    def next_trigger(self) -> TxTrigger | None:
        return self.triggers[0] if self.triggers else None

    @property
    def next_arbitrating(self) -> ArbWindow | None:
        return self.arbitrating[0] if self.arbitrating else None

    def echo_wait_s(self, t: float) -> float:
        """The Tx enable of the trigger at ``t`` (0 when ``t`` is not the next trigger): how long
        a time master may wait for its own REF to show on the bus before it serves the trigger."""
        if self.triggers and self.triggers[0].t == t:
            return self.triggers[0].window.tx_enable_s
        return 0.0

    def drop(self, now: float, cc: int, why: str) -> None:
        """Give up the next Tx trigger at ``now``: its slot is lost (``why`` goes to the log)."""
        self._lose(self.triggers.pop(0), now, cc, "%s", why)

    def _lose(self, tr: TxTrigger, now: float, cc: int, why: str, *args: object) -> None:
        """Trigger ``tr`` (taken off the list) was not served: count its slot lost and log it
        (rate-limited; ``why % args`` is the reason in brackets)."""
        w = tr.window
        self.metrics.lost(tr.t, w.name, now - tr.t, cc=cc, enable_s=w.tx_enable_s)
        self.limit("lost", now, f"%s: slot %s lost ({why})", self.name, w.name, *args)
        self._prepared = None

    def slot_fresh(self, w: Window, cc: int) -> bool:
        fresh = self.fresh
        return all(sl.name in fresh for sl in w.slots_in(cc))

    # ----------------------------------------------------------------- from the step
    def accept(self, now: float, result: Sequence[Tx], outs: list[Out], silenced: bool) -> None:
        """Route a step's messages: buffers, event queue, guardian, or out at once (untimed buses)."""
        tt = self.tt_bus
        my_slots = self.my_slots
        tx_bus = self.tx_bus
        for tx in result:
            try:
                name = tx.name
                bus = tx.bus or tx_bus.get(name)
            except AttributeError:
                self.metrics.count("tx_errors")
                self.limit("tx_type", now, "%s: step returned %r, expected Tx", self.name, tx)
                continue
            if bus == tt and name in my_slots:
                self.buffer[name] = tx.signals
                self.fresh.add(name)
                self._buf_version += 1
                continue
            if bus is None or bus not in self.buses:
                self.metrics.count("tx_errors")
                where = "on several of its buses; set Tx.bus" if name in tx_bus else "on none of its buses"
                self.limit("tx_bus:" + name, now, "%s: Tx %s: the message is %s", self.name, name, where)
                continue
            if bus == tt:
                self._guard(now, name, tx.signals)
                continue
            if silenced:
                continue
            st = self.buses[bus]
            msg = self.encoder.encode(st, name, tx.signals, now)
            if msg is not None:
                st.commit(name)
                outs.append(Out(bus, msg, None, "untimed"))

    def _guard(self, now: float, name: str, signals: Mapping[str, float]) -> None:
        """The local bus guardian: an event message waits for an arbitrating window, a periodic
        one without a window of this node is refused."""
        if name in self.sched.event_messages:
            if len(self.events) >= EVENT_QUEUE_MAX:
                self.metrics.count("event_overflow")
                self.events.popleft()
            self.events.append(EventFrame(name, signals))
        else:
            self.metrics.count("guardian_refusals")
            self.limit("guardian:" + name, now, "%s: bus guardian refused %s: no window of %s in the "
                       "schedule", self.name, name, self.name)

    # ----------------------------------------------------------------- triggers
    def _slot_frames(self, w: Window, cc: int, t: float) -> tuple[SlotFrame, ...]:
        st = self.buses[self.tt_bus]
        frames = []
        for sl in w.slots_in(cc):
            if sl.name in self.fresh:
                msg = self.encoder.encode(st, sl.name, self.buffer[sl.name], t)
                if msg is not None:
                    frames.append(SlotFrame(sl.name, msg))
        return tuple(frames)

    def prepare(self, t: float, cc: int) -> None:
        """Encode the frames of the Tx trigger at ``t`` ahead of time."""
        if not self.triggers or self.triggers[0].t != t:
            return
        prep = self._prepared
        if prep is not None and prep.t == t and prep.version == self._buf_version:
            return  # encoded already (before the sleep) and nothing new since
        self._prepared = PreparedSlot(t, self._buf_version, self._slot_frames(self.triggers[0].window, cc, t))

    def fire(self, now: float, cc: int, silenced: bool, outs: list[Out]) -> bool:
        """Serve the next Tx trigger at ``now``; True when frames went out."""
        tr = self.triggers.pop(0)
        w = tr.window
        if silenced:
            self.metrics.count("silenced_slots")
            return False
        if now - tr.t > w.tx_enable_s + 1e-9:
            self._lose(tr, now, cc, "Tx trigger served %.0f us late, Tx enable %.0f us",
                       (now - tr.t) * 1e6, w.tx_enable_s * 1e6)
            return False
        prep = self._prepared
        self._prepared = None
        if prep is not None and prep.t == tr.t and prep.version == self._buf_version:
            frames = prep.frames
        else:
            frames = self._slot_frames(w, cc, now)
        if not frames:
            self.metrics.count("empty_slots")
            return False
        st = self.buses[self.tt_bus]
        for i, f in enumerate(frames):
            st.commit(f.name)
            self.fresh.discard(f.name)
            outs.append(Out(self.tt_bus, f.msg, tr.planned, "slot", w, i == 0))
        return True

    def arbitrate(self, now: float, silenced: bool, outs: list[Out]) -> None:
        """The next arbitrating window opens at ``now``: send the waiting events that fit in it."""
        arb = self.arbitrating.pop(0)
        if not self.events or silenced:
            return
        st = self.buses[self.tt_bus]
        budget = arb.end - now
        while self.events:
            ev = self.events[0]
            m = st.codec.message(ev.name)
            d = worst_frame_s(int(m.length), bool(m.is_extended_frame), st.bitrate)
            if d > budget:
                break
            self.events.popleft()
            msg = self.encoder.encode(st, ev.name, ev.signals, now)
            if msg is None:
                continue
            st.commit(ev.name)
            budget -= d
            self.metrics.count("events_sent")
            outs.append(Out(self.tt_bus, msg, now, "event", arb.window))
