"""The node shell: the runtime's whole behaviour for one node, with **time as an input**.

:class:`NodeShell` is the facade over the runtime's rooms: :class:`~rig.runtime.cycle.CycleSync`
(REF, masters, membership), :class:`~rig.runtime.tx.TxPlan` (buffers, guardian, triggers),
:class:`~rig.runtime.faults.NodeFaults` (silence, babble, slot slip) and
:class:`~rig.runtime.metrics.ShellMetrics`. It owns the step timing itself:

- Steps run at ``rate_hz`` on absolute deadlines (``due += period``). For a node with windows
  they are phase-locked to the cycle, one step ``step_lead_us`` before the node's first window.
  A step that starts more than half a period late is a late step; missed deadlines (and steps
  longer than a period) are overruns, and the deadline chain skips ahead (Ratekeeper style). In
  real time a step is deferred until after a Tx trigger it would overlap.
- Before each step the node's ``rt_metrics`` hook gets the runtime's figures (see
  :class:`rig.node.Node`).
"""

from __future__ import annotations

import logging
import math
import time
import traceback
from typing import Any
from collections.abc import Callable, Mapping, Sequence

import can

from rig.dbc import Codec, RxTracker
from rig.errors import DbcError
from rig.faults import TestCmdDecoder, catalogue_for_config
from rig.node import Node, Rx, Tx
from rig.runtime.cycle import CycleSync
from rig.runtime.faults import NodeFaults
from rig.runtime.frames import BusState, Emitter, Out, SentFrame
from rig.runtime.metrics import Limiter, ShellMetrics
from rig.runtime.tracemark import TraceMarks
from rig.runtime.tx import FrameEncoder, TxPlan
from rig.schedule import Schedule, Window, build_schedule, frame_time_s
from rig.secoc import SecOC

log = logging.getLogger("rig.runtime")

#: Frames held for the next step (a stalled node must not grow memory without bound).
INPUT_QUEUE_MAX = 20_000
#: A step that starts this fraction of its period after its deadline is a late step.
LATE_FRACTION = 0.5

# priorities of actions due at the same instant (lower first)
_P_REF, _P_TRIG, _P_WATCH, _P_ARB, _P_BABBLE, _P_STEP = 0, 1, 2, 3, 4, 5
_INF = math.inf


def _bus_states(node: Node, name: str, cfg: Any, buses: Sequence[str], sched: Schedule | None,
                tt_bus: str | None, key: bytes, runtime_needs: set[str], echo: Mapping[str, bool]) -> dict[str, BusState]:
    """The per-bus state of a node: its subscriptions and the runtime's own needs, checked now."""
    subs = dict(getattr(node, "subscriptions", {}) or {})
    for b in subs:
        if b not in buses:
            raise DbcError(f"node {name}: subscribes to bus {b!r}, which it is not attached to "
                           f"(its buses: {', '.join(buses)})")
    catalogue = catalogue_for_config(cfg)
    out: dict[str, BusState] = {}
    for b in buses:
        bc = cfg.bus[b]
        codec = Codec(bc.dbc_path, b)
        node_subs = set(subs.get(b, ()))
        for n in node_subs:
            codec.message(n)  # DbcError for an unknown name, here and not at run time
        internal: set[str] = {"TEST_CMD"} if codec.has("TEST_CMD") else set()
        if b == tt_bus:
            internal.update(runtime_needs)
        names = node_subs | internal
        tracker = RxTracker(codec, sorted(names), secoc=SecOC(key))
        accept = {}
        for n in names:
            m = codec.message(n)
            accept[(m.frame_id, bool(m.is_extended_frame))] = n
        dec = TestCmdDecoder(catalogue) if "TEST_CMD" in names else None
        st = BusState(b, codec, tracker, float(bc.bitrate), float(bc.data_bitrate), node_subs, accept, dec)
        st.echo = bool(echo.get(b, False))
        st.warm(name)
        out[b] = st
    return out


class NodeShell:
    """The runtime's behaviour for one node, with time as an input.

    Frames go in with :meth:`on_frame` (their bus timestamps), :meth:`run` performs everything
    due at ``now`` (steps, Tx triggers, REF, takeover) and returns the frames to send, and
    :meth:`next_event` says when to call it again.

    Parameters
    ----------
    node : Node
        The node object (its ``name`` is its [nodes] key).
    cfg : RigConfig
    schedule : Schedule or None, optional
        The validated matrix; default :func:`rig.schedule.build_schedule` of ``cfg``.
    key : bytes
        The rig's SecOC key (verification of authenticated frames, signing of outgoing ones).
    freshness : callable(now) -> int
        A new freshness value (ms) for an outgoing authenticated frame.
    t0 : float
        Start time (seconds, on the clock of the bus timestamps).
    echo : mapping bus -> bool
        Buses on which the node receives its own frames back (receive_own_messages).
    realtime : bool
        Measure step execution time and defer a step that would overlap a Tx trigger.
    """

    def __init__(self, node: Node, cfg: Any, *, schedule: Schedule | None = None, key: bytes = b"\0" * 32,
                 freshness: Callable[[float], int] | None = None, t0: float = 0.0,
                 echo: Mapping[str, bool] | None = None, realtime: bool = False):
        self.node = node
        self.name = node.name
        nc = cfg.nodes[self.name]
        self.node_id = int(nc.node_id)
        self.rate_hz = float(nc.rate_hz)
        self.period = 1.0 / self.rate_hz
        self.buses = list(nc.buses)
        self.sched = s = schedule if schedule is not None else build_schedule(cfg)
        self.tt_bus = s.bus if s is not None and s.bus in self.buses else None
        self.realtime = realtime
        self.t0 = t0
        self.key = bytes(key)
        self.metrics = ShellMetrics(self.rate_hz, self.buses)
        #: the node's trace marks (see :mod:`rig.runtime.tracemark`): the runner opens them
        self.marks = self.metrics.marks = TraceMarks(self.name, None)
        self._limit = Limiter()
        self.my_windows: tuple[Window, ...] = s.windows_of_node(self.name) if self.tt_bus else ()
        self.rank = s.rank(self.name) if self.tt_bus else None
        self.potential_master = self.rank is not None
        needs: set[str] = set()
        if self.tt_bus:
            needs = {s.ref.name, *(w_sl.name for w in self.my_windows for w_sl in w.slots)}
            if self.potential_master:
                needs.update(s.window_of)
        self.bus = _bus_states(node, self.name, cfg, self.buses, s, self.tt_bus, self.key, needs, echo or {})
        encoder = FrameEncoder(self.name, SecOC(self.key), freshness or (lambda now: int(now * 1000)),
                               self.metrics, self._limit)
        self.tx = TxPlan(self.name, s, self.tt_bus, self.my_windows, self.bus, encoder, self.metrics, self._limit)
        self.faults = NodeFaults(self.name, self.node_id, self.metrics)
        self.cycle: CycleSync | None = None
        if self.tt_bus:
            self.cycle = CycleSync(self.name, self.node_id, s, self.rank, self.bus[self.tt_bus], t0=t0,
                                   metrics=self.metrics, limit=self._limit, silenced=self.faults.silenced,
                                   on_open=self._cycle_opened, on_shift=self._cycle_shifted,
                                   on_timing=self._timing_moved)
        self.step_due = t0 + self.period
        self.last_step_t = -_INF
        self._phase_s: float | None = s.step_phase_s(self.name) if self.my_windows else None
        #: the REF's name and the exclusive windows' messages (None / empty without a schedule)
        self._ref_name = s.ref.name if self.tt_bus else None
        self._window_of = s.window_of if self.tt_bus else {}
        self.inputs: list[Rx] = []
        #: Set when a received frame moved the shell's next event (REF, a node fault): a driver
        #: that caches :meth:`next_event` asks again. Cleared by the driver.
        self.timing_changed = False
        #: After :meth:`run`: the time of the shell's next action, as :meth:`next_event` gives it
        #: until a frame comes in or a fault is inserted (None: ask :meth:`next_event`).
        self.next_t: float | None = None

    def begin(self, now: float) -> None:
        """The driver starts serving the shell at ``now`` (after its buses are open): what counts
        from the start counts from here, so that a node that took long to get ready (a busy
        machine, a warm standby's takeover) neither claims the time master role for a REF it
        could not have heard nor starts with its steps overdue."""
        if self.cycle is not None and not self.cycle.synced:
            self.cycle.begin(now)
        if self.last_step_t == -_INF:
            self.t0 = now
            self.step_due = now + self.period

    # =================================================================== views
    @property
    def my_slots(self) -> dict[str, Window]:
        return self.tx.my_slots

    @property
    def events(self):
        """Event messages waiting for an arbitrating window."""
        return self.tx.events

    @property
    def is_master(self) -> bool:
        return self.cycle is not None and self.cycle.is_master

    @property
    def synced(self) -> bool:
        return self.cycle is not None and self.cycle.synced

    @property
    def cycle_start(self) -> float | None:
        return self.cycle.cycle_start if self.cycle is not None else None

    @property
    def cycle_count(self) -> int:
        return self.cycle.cycle_count if self.cycle is not None else 0

    @property
    def watch_due(self) -> float | None:
        return self.cycle.watch_due if self.cycle is not None else None

    @property
    def counts(self) -> dict[str, int]:
        """The counters of the metrics (read them; the rooms count)."""
        return self.metrics.counts

    @property
    def awaiting_own_ref(self) -> bool:
        """The time master has sent this cycle's REF and not yet seen it on the bus."""
        return self.cycle is not None and self.cycle.awaiting_own_ref

    def sends_ref_at(self, t: float) -> bool:
        """Whether this node's next REF (as the time master, or taking the role back) is due at ``t``."""
        return self.cycle is not None and self.cycle.next_ref_action() == t

    def echo_wait_s(self, t: float) -> float:
        """How long past the Tx trigger at ``t`` the master may wait for its own REF to come back
        (the window's Tx enable; 0 when ``t`` is not a Tx trigger)."""
        return self.tx.echo_wait_s(t)

    def drop_trigger(self, now: float, why: str) -> None:
        """Give up the next Tx trigger: its slot is lost, nothing is sent (a time master whose own
        REF has not shown on the bus cannot place its slot: sent anyway, the frame may go out
        right behind a late REF, before its window)."""
        self.tx.drop(now, self.cycle_count, why)

    def expected_ref_s(self) -> float | None:
        """When the next REF is due on the bus (None: not synchronised, it may come any time)."""
        return self.cycle.expected_ref_s() if self.cycle is not None else None

    def membership(self) -> dict[str, bool]:
        """The membership vector of the last REF, by node name (nodes with a node id)."""
        if self.cycle is None:
            ids = self.sched.node_ids if self.sched is not None else {}
            return {n: False for n, _ in sorted(ids.items(), key=lambda x: x[1])}
        return self.cycle.membership()

    # =================================================================== room hooks
    def _timing_moved(self) -> None:
        self.timing_changed = True

    def _cycle_opened(self, start: float, cc: int, arm: bool) -> None:
        self.tx.open_cycle(start, cc, arm, self.faults.slip_s(start))
        self._lock_phase(start)
        self.timing_changed = True

    def _cycle_shifted(self, shift_s: float) -> None:
        self.tx.shift(shift_s)

    # =================================================================== receive side
    def filters(self, bus: str) -> list[dict[str, Any]]:
        """Acceptance filters for ``bus``: the node's subscriptions and the runtime's own needs."""
        out = []
        for (fid, ext) in sorted(self.bus[bus].accept):
            out.append({"can_id": fid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext})
        return out

    def on_frame(self, bus: str, msg: can.Message) -> None:
        """Account one received frame (``msg.timestamp`` is its bus time). Never raises."""
        st = self.bus.get(bus)
        if st is None or msg.is_error_frame:
            return
        if st.echo and st.unechoed and self._own_echo(st, msg):
            return
        ts = msg.timestamp
        name = st.accept.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if name is None:
            if st.codec.by_id(msg.arbitration_id, bool(msg.is_extended_id)) is None:
                self.metrics.count("unknown_frames")
                st.tracker.unknown += 1
            else:
                self.metrics.count("filtered_frames")
            return
        try:
            d = st.tracker.update(ts, msg)
        except Exception as exc:  # a decoder bug must not end the loop
            self._limit("decode", ts, "%s: cannot decode %s on %s: %s", self.name, name, bus, exc)
            return
        if bus == self.tt_bus:
            if name == self._ref_name:
                self.cycle.on_ref(ts, msg, d.signals, d.status)
            elif self.potential_master and name in self._window_of and d.status in ("ok", "counter"):
                dur = frame_time_s(msg, st.bitrate, st.data_bitrate)
                self.cycle.heard(name, ts - dur, dur)
        if name == "TEST_CMD" and st.decoder is not None:
            self._on_test_cmd(st, ts, d.signals, d.status)
        if name in st.node_subs:
            inputs = self.inputs
            if len(inputs) >= INPUT_QUEUE_MAX:
                self.metrics.count("input_overflow")
                del inputs[0]
            inputs.append(Rx(ts, bus, name, d.signals, d.status, msg))

    def _own_echo(self, st: BusState, msg: can.Message) -> bool:
        data = bytes(msg.data)
        for i, sent in enumerate(st.unechoed):
            if sent.frame_id == msg.arbitration_id and sent.payload == data:
                for _ in range(i + 1):
                    st.unechoed.popleft()
                start = msg.timestamp - frame_time_s(msg, st.bitrate, st.data_bitrate)
                if sent.kind == "ref" and self.cycle is not None:
                    self.cycle.own_echo(sent.payload, start)
                elif sent.kind == "slot" and sent.planned is not None:
                    self.metrics.bus_offset.add(msg.timestamp, start - sent.planned)
                return True
            if i >= 8:
                break
        # drop entries whose echo never came
        while st.unechoed and msg.timestamp - st.unechoed[0].t_send > 0.5:
            st.unechoed.popleft()
        return False

    def _on_test_cmd(self, st: BusState, ts: float, sig: Mapping[str, Any], status: str) -> None:
        self.timing_changed = True
        res = st.decoder.feed(ts, sig, status)
        if not res.ok:
            self.metrics.count("cmd_refused")
            return
        if res.op == "inject" and res.request is not None:
            self.faults.inject(res.request, ts)
        elif res.op == "clear" and res.target is not None and res.fault is not None:
            self.faults.clear(res.target.code, res.fault.code)
        elif res.op == "clear_all":
            self.faults.clear_all()

    def insert_fault(self, name: str, *, now: float, value: float | None = None, value2: float | None = None,
                     duration_s: float = 0.0) -> None:
        """Insert a runtime node fault directly (tests, the lockstep API)."""
        self.faults.insert(name, now=now, value=value, value2=value2, duration_s=duration_s)

    # =================================================================== timing
    def _lock_phase(self, start: float) -> None:
        if self._phase_s is None:
            return
        p = self.period
        base = start + self._phase_s
        k = round((self.step_due - base) / p)
        cand = base + k * p
        if cand < self.last_step_t + 0.5 * p:
            cand += p * math.ceil((self.last_step_t + 0.5 * p - cand) / p)
        self.step_due = cand

    def _guard_s(self) -> float:
        if not self.realtime:
            return 0.0
        return min(self.metrics.tet_block.value + 150e-6, 0.5 * self.period)

    def busy_next(self, now: float) -> float:
        """The next moment the runner must be free for: a Tx trigger or REF of ours, or the REF
        expected from the master (the triggers of the next cycle hang on it)."""
        t = self._precise_next()
        if self.my_windows or self.potential_master:
            exp = self.expected_ref_s()
            if exp is not None and exp < t:
                t = exp - 0.5e-3  # the REF may come a little early
        return t

    def _precise_next(self) -> float:
        tr = self.tx.next_trigger
        t = tr.t if tr is not None else _INF
        ref = self.cycle.next_ref_action() if self.cycle is not None else None
        if ref is not None and ref < t:
            t = ref
        return t

    def _step_time(self, now: float, precise: float) -> float:
        d = self.step_due
        if self.realtime and d <= precise:
            g = self._guard_s()
            if precise - max(d, now) < g:
                tr = self.tx.next_trigger
                if d <= now and tr is not None and tr.t == precise \
                        and not self.tx.slot_fresh(tr.window, self.cycle_count):
                    # the step is overdue and the coming slot has nothing new without it: a slot
                    # sent a step's time late beats an empty one
                    return d
                return precise  # after the trigger (it has priority at equal times)
        return d

    def _other_next(self) -> tuple[float, int]:
        """The next watch trigger, arbitrating window or babble wake-up, and its priority."""
        best_t, best_p = _INF, 9
        watch = self.watch_due
        if watch is not None:
            best_t, best_p = watch, _P_WATCH
        arb = self.tx.next_arbitrating
        if arb is not None and arb.open < best_t:
            best_t, best_p = arb.open, _P_ARB
        babble = self.faults.babble_due
        if babble is not None and babble < best_t:
            best_t, best_p = babble, _P_BABBLE
        return best_t, best_p

    def next_event(self, now: float) -> tuple[float, bool]:
        """``(t, precise)``: when to call :meth:`run` next, and whether it is a Tx trigger or REF
        (the real-time runner spins before those)."""
        precise = self._precise_next()
        other = min(self._step_time(now, precise), self._other_next()[0])
        if other < precise:
            return other, False
        return precise, True

    def _next_action(self, now: float) -> tuple[float, int]:
        """The next action and its priority: the first of the earliest in the order REF, Tx
        trigger, watch, arbitrating window, babble, step (:meth:`next_event`'s time)."""
        best_t, best_p = _INF, 9
        cy = self.cycle
        if cy is not None:
            ref = cy.next_ref_action()
            if ref is not None:
                best_t, best_p = ref, _P_REF
        tx = self.tx
        tr = tx.next_trigger
        if tr is not None and tr.t < best_t:
            best_t, best_p = tr.t, _P_TRIG
        precise = best_t
        if cy is not None:
            watch = cy.watch_due
            if watch is not None and watch < best_t:
                best_t, best_p = watch, _P_WATCH
        arb = tx.next_arbitrating
        if arb is not None and arb.open < best_t:
            best_t, best_p = arb.open, _P_ARB
        babble = self.faults.babble_due
        if babble is not None and babble < best_t:
            best_t, best_p = babble, _P_BABBLE
        st = self._step_time(now, precise) if self.realtime else self.step_due
        if st < best_t:
            best_t, best_p = st, _P_STEP
        return best_t, best_p

    # =================================================================== actions
    def run(self, now: float, emit: Callable[[Out], None] | None = None) -> list[Out]:
        """Perform everything due at ``now`` (in time order) and return the frames to send now.

        ``emit``: called with each frame as soon as it is ready (the real-time runner sends it
        at once, before the shell's bookkeeping); the returned list is then empty.
        """
        outs: list[Out] = Emitter(emit) if emit is not None else []
        self.next_t = None
        for _ in range(10_000):
            t, kind = self._next_action(now)
            if t > now:
                self.next_t = t
                break
            if kind == _P_STEP:
                self._do_step(now, outs)
            elif kind == _P_TRIG:
                if self.tx.fire(now, self.cycle_count, self.faults.silenced(now), outs) and self.potential_master:
                    self.cycle.heard_self()
            elif kind == _P_REF:
                self.cycle.ref_action(now, outs)
            elif kind == _P_WATCH:
                self.cycle.watch(now, outs)
            elif kind == _P_ARB:
                self.tx.arbitrate(now, self.faults.silenced(now), outs)
            elif kind == _P_BABBLE:
                bus = self.tt_bus or self.buses[0]
                st = self.bus.get(bus)
                self.faults.babble(now, bus, st.bitrate if st is not None else 500_000.0, outs)
        return outs

    def _do_step(self, now: float, outs: list[Out]) -> None:
        p = self.period
        late = now - self.step_due
        if late >= p:
            missed = int(late // p)
            self.metrics.count("overruns", missed)
            self.step_due += missed * p
            late -= missed * p
        if late > LATE_FRACTION * p:
            self.metrics.count("late_steps")
            if self.marks.on:
                self.marks.mark("late_step", start=now, due=self.step_due, late_us=round(late * 1e6))
        inputs, self.inputs = self.inputs, []
        result: Sequence[Tx] | None = None
        t0 = time.perf_counter() if self.realtime else 0.0
        try:
            hook = getattr(self.node, "rt_metrics", None)
            if callable(hook):
                hook(self.metrics.rt_metrics())
                if self.realtime:
                    t0 = time.perf_counter()  # the step's own execution time
            result = self.node.step(now, inputs)
        except Exception as exc:  # a node's bug is counted and logged; the shell keeps its timing
            self.metrics.count("step_errors")
            if self.metrics.counts["step_errors"] == 1:
                log.error("%s: step raised:\n%s", self.name, traceback.format_exc())
            else:
                self._limit("step_error", now, "%s: step raised %s: %s", self.name, type(exc).__name__, exc)
        tet = 0.0
        if self.realtime:
            tet = time.perf_counter() - t0
            self.metrics.tet.add(now, tet)
            self.metrics.tet_block.add(now, tet)
            if tet > p:
                self.metrics.count("overruns")
        self.metrics.count("steps")
        if self.marks.on:
            self.marks.mark("step", start=now, end=now + tet, due=self.step_due)
        self.last_step_t = now
        self.step_due += p
        if result:
            self.tx.accept(now, result, outs, self.faults.silenced(now) if self.faults else False)

    def prepare(self, t: float) -> None:
        """Encode the frames of the Tx trigger or REF at ``t`` ahead of time (the real-time runner
        calls this before its final spin, so the trigger costs little more than the send)."""
        if self.cycle is not None and self.cycle.prepare(t):
            return
        self.tx.prepare(t, self.cycle_count)

    def record_send(self, out: Out, t_send: float, ok: bool = True) -> None:
        """The runner sent ``out`` at ``t_send`` (just before the bus call); ``ok`` False: it failed."""
        if not ok:
            self.metrics.count("tx_errors")
            if out.kind == "babble":
                self.faults.refused()
            return
        self.metrics.sent(out.bus)
        if out.kind in ("slot", "ref") and out.planned is not None and out.first:
            self.metrics.slot_offset.add(t_send, t_send - out.planned)
            if self.marks.on and out.kind == "slot" and out.window is not None:
                self.marks.mark("slot", win=out.window.name, cc=self.cycle_count, planned=out.planned, go=t_send,
                                enable_us=round(out.window.tx_enable_s * 1e6))
        st = self.bus.get(out.bus)
        if st is not None and st.echo and out.kind in ("slot", "ref"):
            st.unechoed.append(SentFrame(out.msg.arbitration_id, bytes(out.msg.data), out.kind, out.planned, t_send))

    # =================================================================== metrics
    def summaries(self, now: float, budget: int | None = None) -> dict[str, dict[str, Any]]:
        """p50/p99/max of every timing window (see :meth:`ShellMetrics.summaries`)."""
        return self.metrics.summaries(now, budget)

    def _rx_counts(self, now: float) -> dict[str, int]:
        rx = {"frames": 0, "crc": 0, "counter": 0, "length": 0, "auth": 0, "timeouts": 0, "unknown": 0}
        for st in self.bus.values():
            for n in st.tracker.states:
                st.tracker.valid(n, now)  # account timeouts
            for k, v in st.tracker.counts().items():
                rx[k] = rx.get(k, 0) + v
        rx["unknown"] = self.metrics.counts["unknown_frames"]
        return rx

    def snapshot(self, now: float, budget: int | None = None) -> dict[str, Any]:
        """The metrics of the contract (without ``pid`` and ``started``, which the runner adds).

        ``budget``: recompute at most that many timing windows (see :meth:`summaries`)."""
        tm = self.metrics.timing(now, budget)
        self.faults.expire(now)
        rx = self._rx_counts(now)
        try:
            status = dict(self.node.status() or {})
        except Exception as exc:  # a node's status() bug must not stop the heartbeat
            status = {"error": f"{type(exc).__name__}: {exc}"}
        c = self.metrics.counts
        cy = self.cycle
        return {
            "node": self.name, "t": now, "node_id": self.node_id, "rate_hz": self.rate_hz,
            "scheduled": bool(self.tt_bus) and self.node_id > 0,
            "cycle": cy.cycles_seen if cy is not None else 0,
            "cycle_count": self.cycle_count,
            "time_master": self.is_master,
            "master": cy.master_name() if cy is not None else None,
            "membership": self.membership() if self.tt_bus else {},
            "lost_slots": c["lost_slots"],
            "lost_recent": [x.as_dict() for x in self.metrics.lost_recent],
            "guardian_refusals": c["guardian_refusals"],
            "late_steps": c["late_steps"],
            "slot_offset_us": tm["slot_offset_us"],
            "ref_jitter_us": tm["ref_jitter_us"],
            "tet_us": tm["tet_us"],
            "overruns": c["overruns"],
            "rx": rx,
            "tx": {"frames": c["tx_frames"], "errors": c["tx_errors"]},
            "faults": self.faults.as_dicts(now),
            "bus_reconnects": c["bus_reconnects"],
            "status": status,
            # additions to the contract
            "bus_offset_us": tm["bus_offset_us"], "wake_error_us": tm["wake_error_us"], "spin_us": tm["spin_us"],
            "loop_busy_us": tm["loop_busy_us"], "metrics_write_us": tm["metrics_write_us"], "gc_us": tm["gc_us"],
            "sleep_late_us": tm["sleep_late_us"],
            "synced": self.synced,
            "counts": dict(c),
            "tx_by_bus": dict(self.metrics.tx_by_bus),
        }
