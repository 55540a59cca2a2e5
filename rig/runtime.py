"""The node runtime: the shell around a pure node object, time-triggered on the scheduled bus.

A node (:class:`rig.node.Node`) has no clock, socket or sleep. Its runtime gives it both:

- :class:`NodeShell` is the whole behaviour of the runtime with **time as an input**: frames go
  in with :meth:`NodeShell.on_frame` (their bus timestamps), :meth:`NodeShell.run` performs
  everything due at ``now`` (steps, Tx triggers, REF, takeover) and returns the frames to send,
  and :meth:`NodeShell.next_event` says when to call it again. The lockstep harness
  (:mod:`rig.lockstep`) drives the same shell in simulated time.
- :class:`RealTimeRunner` drives a shell on the machine clock (``time.time()``, the clock of the
  embedded bus's timestamps): it sleeps on absolute deadlines, wakes on REF, spins the last
  ``spin_us`` before a Tx trigger, sends, and writes the metrics file. What it does to keep a
  Python process on time (measured by :mod:`rig.schedule_bench`): a timer slack of 1 ns; the
  frames of a trigger encoded before the final spin; under SCHED_FIFO (the supervisor's
  ``[nodes.*].rt_priority``), a raised priority from 1.5 ms before a Tx trigger until it is
  served, so that the node does not queue behind the others that are all taking in the REF;
  under SCHED_FIFO, a CPU idle-latency request (``[supervisor].cpu_latency_us``, Linux PM QoS)
  so that a timer does not wait for a halted vCPU to be run again by its host;
  a wake-up per frame only when a REF may come (other frames carry their timestamps and are
  read at the next wake-up); the metrics file and the log written by a helper process (a disk
  write, or a thread holding the GIL while descheduled, can stall for milliseconds); a metrics
  write and the garbage collector only in gaps clear of the next trigger and the expected REF.
- :func:`main` is the process entry point, ``python -m rig.runtime --config PATH --name RIG
  --node NODE``.

Behaviour on the scheduled bus (TTCAN level 1 style, see :mod:`rig.schedule`):

- **Cycle alignment.** Each REF opens a basic cycle at its start on the bus (receive timestamp
  minus the frame's own length). The node's Tx triggers fire at ``REF start + offset``.
- **Message buffers.** A message the node returns for one of its windows goes into a buffer,
  the latest value winning; at the window's Tx trigger the runtime encodes it (COUNTER, CRC,
  MAC filled now) and sends it. A buffer is sent once per update: a node that stops updating
  falls silent instead of repeating stale values (its membership bit drops).
- **Local bus guardian.** A periodic message of the scheduled bus that the node has no window
  for is refused and counted; event messages (no GenMsgCycleTime) wait for the next
  arbitrating window.
- **Lost slots.** A trigger that cannot be served within ``tx_enable_us`` is dropped and counted,
  never sent late.
- **Time masters.** The current master sends REF (cycle count, master id, gap flag, membership)
  on its own absolute deadlines. A potential master of rank ``r`` that hears no REF for
  ``basic cycle + watch_us + r * takeover_step_us`` takes over (GAP = 1). A returning
  higher-priority master listens for a full cycle, then sends its REF at the start of the free
  tail after the last window (that cycle ends early, GAP = 1); the backup yields when it hears a
  REF of higher priority.
- **Membership.** A potential master records which owners were heard inside their windows (a
  frame with a good CRC that starts and ends in the window); the master publishes one bit per
  node id for the previous cycle.
- **Step timing.** Steps run at ``rate_hz`` on absolute deadlines (``due += period``). For a
  node with windows they are phase-locked to the cycle, one step ``step_lead_us`` before the
  node's first window. A step that starts more than half a period late is a late step; missed
  deadlines (and steps longer than a period) are overruns, and the deadline chain skips ahead
  (Ratekeeper style). In real time a step is deferred until after a Tx trigger it would overlap.
- **Node faults.** Authenticated TEST_CMD frames whose TARGET is this node's id insert the
  runtime's own node faults (``silence``, ``babble``, ``slot_slip``, codes from
  :mod:`rig.faults`); ``kill`` and ``stop`` are the supervisor's.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import logging
import math
import os
import select
import signal
import struct
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import can

from rig.dbc import Codec, Encoder, RxTracker
from rig.errors import DbcError, RigError, UsageError
from rig.faults import TestCmdDecoder, catalogue_for_config
from rig.metrics import BlockMax, Rolling, WriterProcess, dumps, write_json_atomic, write_text_atomic
from rig.node import Node, Rx, Tx
from rig.schedule import Schedule, Window, build_schedule, frame_time_s, worst_frame_s
from rig.secoc import SecOC

log = logging.getLogger("rig.runtime")

#: Node faults the runtime applies itself (the supervisor applies kill and stop).
RUNTIME_FAULTS = ("silence", "babble", "slot_slip")
#: Event frames waiting for an arbitrating window.
EVENT_QUEUE_MAX = 64
#: Frames held for the next step (a stalled node must not grow memory without bound).
INPUT_QUEUE_MAX = 20_000
#: Babble frames sent in one go at most.
BABBLE_BURST_MAX = 100
#: Lost slots kept (time, window, lateness) for the metrics' ``lost_recent``.
LOST_RECENT_MAX = 32
#: A babbling node wakes at most this often and sends the frames due since in one burst.
BABBLE_TICK_S = 1e-3
#: When the bus refuses a babble burst (its transmit queue is full), the babbler tries again this
#: many frame times later: the queue (64 frames in the broker's emulated controller, more in the
#: socket) keeps the bus flooded meanwhile.
BABBLE_BACKOFF_FRAMES = 16
#: A step that starts this fraction of its period after its deadline is a late step.
LATE_FRACTION = 0.5

# priorities of actions due at the same instant (lower first)
_P_REF, _P_TRIG, _P_WATCH, _P_ARB, _P_BABBLE, _P_STEP = 0, 1, 2, 3, 4, 5
_INF = math.inf
#: Under SCHED_FIFO, the runner sleeps at a raised priority when its next Tx trigger is this near.
BOOST_AHEAD_S = 1.5e-3
#: a scheduled node reads the cycle's REF this long before its first Tx trigger's spin
REF_READ_AHEAD_S = 300e-6
#: before a Tx trigger, a sleep shorter than this is spun through
MIN_SLEEP_S = 300e-6
#: How long a send may wait while the bus holds senders back, by kind of frame.
_SEND_TIMEOUT_S = {"babble": 0.0, "slot": 0.002, "ref": 0.002}


@dataclass(slots=True)
class Out:
    """A frame the shell wants sent now."""

    bus: str
    msg: can.Message
    #: Planned send time (the schedule's Tx trigger, before any slot slip); None: untimed.
    planned: float | None
    #: "ref", "slot", "event", "untimed", "babble"
    kind: str
    window: Window | None = None
    #: the first frame of its Tx trigger (the slot offset is measured on it)
    first: bool = True


@dataclass
class ActiveFault:
    """A node fault in effect in the runtime."""

    name: str
    code: int
    start: float
    duration_s: float = 0.0
    on_s: float | None = None
    off_s: float | None = None
    value: float | None = None
    value2: float | None = None

    def active(self, t: float) -> bool:
        if t < self.start or self.expired(t):
            return False
        if self.on_s is not None and self.off_s is not None and self.on_s + self.off_s > 0:
            return (t - self.start) % (self.on_s + self.off_s) < self.on_s
        return True

    def expired(self, t: float) -> bool:
        return bool(self.duration_s) and t >= self.start + self.duration_s

    def as_dict(self, now: float) -> dict[str, Any]:
        return {
            "name": self.name, "code": self.code, "source": "runtime", "since": self.start,
            "until": self.start + self.duration_s if self.duration_s else None, "active": self.active(now),
            "value": self.value, "value2": self.value2,
            "on_ms": None if self.on_s is None else self.on_s * 1e3,
            "off_ms": None if self.off_s is None else self.off_s * 1e3,
        }


class _Emitter(list):
    """A list of outgoing frames that hands each one on as it is appended."""

    def __init__(self, emit: Callable[[Out], None]):
        super().__init__()
        self.emit = emit

    def append(self, out: Out) -> None:  # noqa: D401 - list API
        self.emit(out)

    def extend(self, outs) -> None:
        for o in outs:
            self.emit(o)


class _Limiter:
    """Log a kind of problem at most once per ``every_s`` seconds (of the shell's clock)."""

    def __init__(self, every_s: float = 1.0):
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    def __call__(self, key: str, now: float, msg: str, *args: Any, level: int = logging.WARNING) -> None:
        last = self._last.get(key)
        if last is not None and now - last < self.every_s:
            self.suppressed[key] = self.suppressed.get(key, 0) + 1
            return
        n = self.suppressed.pop(key, 0)
        self._last[key] = now
        log.log(level, msg + (f" (+{n} more since)" if n else ""), *args)


class _BusState:
    """Per-bus state of a shell: codec, receive tracking, encoders and counters."""

    def __init__(self, name: str, codec: Codec, tracker: RxTracker, bitrate: float, data_bitrate: float,
                 node_subs: set[str], accept: dict[tuple[int, bool], str], decoder: TestCmdDecoder | None):
        self.name = name
        self.codec = codec
        self.tracker = tracker
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.node_subs = node_subs
        self.accept = accept
        self.decoder = decoder
        self.encoders: dict[str, Encoder] = {}
        self.counters: dict[str, int] = {}
        #: frames sent and not yet seen back (own-message echo), oldest first
        self.unechoed: deque[tuple[int, bytes, str, float, float]] = deque(maxlen=64)
        self.echo = False
        self.filtered = 0


class NodeShell:
    """The runtime's behaviour for one node, with time as an input.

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
        self.sched = schedule if schedule is not None else build_schedule(cfg)
        s = self.sched
        self.tt_bus = s.bus if s is not None and s.bus in self.buses else None
        self.realtime = realtime
        self._freshness = freshness or (lambda now: int(now * 1000))
        self._limit = _Limiter()
        self.t0 = t0
        self.key = bytes(key)
        self._secoc_tx = SecOC(self.key)
        catalogue = catalogue_for_config(cfg)

        subs = dict(getattr(node, "subscriptions", {}) or {})
        for b in subs:
            if b not in self.buses:
                raise DbcError(f"node {self.name}: subscribes to bus {b!r}, which it is not attached to "
                               f"(its buses: {', '.join(self.buses)})")
        # what this node sends in its windows
        self.my_windows: tuple[Window, ...] = s.windows_of_node(self.name) if self.tt_bus else ()
        self.my_slots = {sl.name: w for w in self.my_windows for sl in w.slots}
        self.rank = s.rank(self.name) if self.tt_bus else None
        self.potential_master = self.rank is not None
        self.bus: dict[str, _BusState] = {}
        for b in self.buses:
            bc = cfg.bus[b]
            codec = Codec(bc.dbc_path, b)
            node_subs = set(subs.get(b, ()))
            for n in node_subs:
                codec.message(n)  # DbcError for an unknown name, here and not at run time
            internal: set[str] = set()
            if codec.has("TEST_CMD"):
                internal.add("TEST_CMD")
            if b == self.tt_bus:
                internal.add(s.ref.name)
                if self.potential_master:
                    internal.update(s.window_of)
                internal.update(self.my_slots)
            names = node_subs | internal
            tracker = RxTracker(codec, sorted(names), secoc=SecOC(self.key))
            accept = {}
            for n in names:
                m = codec.message(n)
                accept[(m.frame_id, bool(m.is_extended_frame))] = n
            dec = TestCmdDecoder(catalogue) if "TEST_CMD" in names else None
            st = _BusState(b, codec, tracker, float(bc.bitrate), float(bc.data_bitrate), node_subs, accept, dec)
            st.echo = bool((echo or {}).get(b, False))
            self.bus[b] = st
        # Tx routing: message name -> bus, when unique among the node's buses
        self._tx_bus: dict[str, str | None] = {}
        for b, st in self.bus.items():
            for n in st.codec.names():
                self._tx_bus[n] = b if n not in self._tx_bus else None

        # ----------------------------------------------------------- cycle state
        self.cycle_start: float | None = None
        self.cycle_count = 0
        self.cycles_seen = 0
        self.master_id: int | None = None
        self.synced = False
        #: True until the first REF after start or after a lost REF: that cycle only synchronises
        #: (TTCAN's integration), its slots are not armed.
        self.integrating = True
        self.is_master = False
        self.membership_bits = 0
        self._ref_counter: int | None = None
        #: payload of our own REF that opened the current cycle (its echo refines the cycle start)
        self._ref_open_own: bytes | None = None
        self._own_ref_start: float | None = None
        self.ref_due: float | None = None
        self.handover_due: float | None = None
        self._lower_refs = 0
        self._lower_id: int | None = None
        self.watch_due: float | None = (t0 + s.takeover_s(self.rank)) if self.potential_master else None
        self._trig: list[tuple[float, float, Window]] = []  # (trigger time incl. slip, planned, window)
        self._arb: list[tuple[float, float, Window]] = []
        self._heard_now: set[int] = set()
        self.heard_bits = 0
        #: per basic cycle of the matrix: node ids of the owners with a slot in it
        self._owners_in: list[tuple[int, ...]] = []
        if self.tt_bus:
            for c in range(s.cycles):
                self._owners_in.append(tuple(s.node_ids[o] for o in s.owners()
                                             if any(w.slots_in(c) for w in s.windows_of_node(o))))
        # ----------------------------------------------------------- step state
        self.step_due = t0 + self.period
        self.last_step_t = -_INF
        self._phase_s: float | None = None
        if self.my_windows:
            self._phase_s = s.step_phase_s(self.name)
        self.inputs: list[Rx] = []
        # ----------------------------------------------------------- buffers
        self.buffer: dict[str, Mapping[str, float]] = {}
        self.fresh: set[str] = set()
        self._buf_version = 0
        self._prepared: tuple[float, int, list] | None = None
        self._prepared_ref: tuple | None = None
        self.events: deque[tuple[str, Mapping[str, float]]] = deque()
        # ----------------------------------------------------------- faults
        self.faults: list[ActiveFault] = []
        self._babble_due: float | None = None
        #: the last lost slots: (Tx trigger time, window, how late it was served; None: never,
        #: the next REF came first)
        self.lost_recent: deque[tuple[float, str, float | None]] = deque(maxlen=LOST_RECENT_MAX)
        #: when the babbler's next frame is due at its rate (it wakes later, per tick)
        self._babble_next: float | None = None
        self._babble_seq = 0
        self._babble_refused = False
        # ----------------------------------------------------------- metrics
        self.slot_offset = Rolling(60.0, 16384)
        self.bus_offset = Rolling(60.0, 16384)
        #: real time only: how late the OS woke the runner before a Tx trigger's spin, and how long
        #: it then spun
        self.wake_error = Rolling(60.0, 16384)
        self.spin = Rolling(60.0, 16384)
        #: real time only: work between two waits of the runner's loop, and metrics writes
        self.loop_busy = Rolling(60.0, 16384)
        self.metrics_write = Rolling(60.0, 1024)
        self.gc_time = Rolling(60.0, 4096)
        self.sleep_late = Rolling(60.0, 16384)
        self._summary_cache: dict[str, dict[str, Any]] = {}
        self._summary_t: dict[str, float] = {}
        self.ref_jitter = Rolling(60.0, 8192)
        self.tet = Rolling(60.0, min(16384, max(1024, int(self.rate_hz * 60) + 16)))
        self.tet_block = BlockMax(1.0)
        self.counts = {
            "lost_slots": 0, "guardian_refusals": 0, "late_steps": 0, "overruns": 0, "empty_slots": 0,
            "silenced_slots": 0, "steps": 0, "step_errors": 0, "tx_frames": 0, "tx_errors": 0, "ref_missing": 0,
            "ref_sent": 0, "late_refs": 0, "late_handovers": 0, "takeovers": 0, "yields": 0, "dual_master_refs": 0, "foreign_refs": 0,
            "bad_refs": 0, "event_overflow": 0, "events_sent": 0, "babble_frames": 0, "babble_backoffs": 0, "input_overflow": 0, "metrics_dropped": 0,
            "unknown_frames": 0, "filtered_frames": 0, "cmd_refused": 0, "bus_reconnects": 0,
        }
        self.tx_by_bus = {b: 0 for b in self.buses}
        #: Set when a received frame moved the shell's next event (REF, a node fault): a driver
        #: that caches :meth:`next_event` asks again. Cleared by the driver.
        self.timing_changed = False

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
        ts = msg.timestamp
        if st.echo and st.unechoed and self._own_echo(st, msg):
            return
        name = st.accept.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if name is None:
            if st.codec.by_id(msg.arbitration_id, bool(msg.is_extended_id)) is None:
                self.counts["unknown_frames"] += 1
                st.tracker.unknown += 1
            else:
                self.counts["filtered_frames"] += 1
            return
        try:
            d = st.tracker.update(ts, msg)
        except Exception as exc:  # a decoder bug must not end the loop
            self._limit("decode", ts, "%s: cannot decode %s on %s: %s", self.name, name, bus, exc)
            return
        if bus == self.tt_bus:
            if name == self.sched.ref.name:
                self._on_ref(ts, msg, d.signals, d.status)
            elif self.potential_master and name in self.sched.window_of and d.status in ("ok", "counter"):
                dur = frame_time_s(msg, st.bitrate, st.data_bitrate)
                self._heard(name, ts - dur, dur)
        if name == "TEST_CMD" and st.decoder is not None:
            self._on_test_cmd(st, ts, d.signals, d.status)
        if name in st.node_subs:
            if len(self.inputs) >= INPUT_QUEUE_MAX:
                self.counts["input_overflow"] += 1
                del self.inputs[0]
            self.inputs.append(Rx(ts, bus, name, d.signals, d.status, msg))

    def _own_echo(self, st: _BusState, msg: can.Message) -> bool:
        data = bytes(msg.data)
        for i, (fid, payload, kind, planned, _t) in enumerate(st.unechoed):
            if fid == msg.arbitration_id and payload == data:
                for _ in range(i + 1):
                    st.unechoed.popleft()
                start = msg.timestamp - frame_time_s(msg, st.bitrate, st.data_bitrate)
                if kind == "ref" and self.is_master and self._ref_open_own == payload:
                    self._refine_cycle(start)
                elif kind == "slot" and planned is not None:
                    self.bus_offset.add(msg.timestamp, start - planned)
                return True
            if i >= 8:
                break
        # drop entries whose echo never came
        while st.unechoed and msg.timestamp - st.unechoed[0][4] > 0.5:
            st.unechoed.popleft()
        return False

    def _refine_cycle(self, start: float) -> None:
        """Our own REF came back: its start on the bus is the cycle start (shift what is pending)."""
        self._ref_open_own = None
        self.timing_changed = True
        if self.cycle_start is None:
            return
        shift = start - self.cycle_start
        if not 0.0 <= shift < 0.5 * self.sched.cycle_s:
            # (it was sent at cycle_start and cannot start before). Later than the REF window is
            # still this cycle's REF (the echo matched its payload): a bus or broker that took it
            # late moved the cycle for every node, which all align on it, so the master follows
            return
        prev = self._own_ref_start
        if prev is not None and 0.5 * self.sched.cycle_s < start - prev < 1.5 * self.sched.cycle_s:
            self.ref_jitter.add(start, abs((start - prev) - self.sched.cycle_s))
        self._own_ref_start = start
        self.cycle_start = start
        self._trig = [(t + shift, p + shift, w) for (t, p, w) in self._trig]
        self._arb = [(a + shift, e + shift, w) for (a, e, w) in self._arb]
        self._prepared = None

    @property
    def awaiting_own_ref(self) -> bool:
        """The time master has sent this cycle's REF and not yet seen it on the bus."""
        return self.is_master and self._ref_open_own is not None and self.bus[self.tt_bus].echo

    def echo_wait_s(self, t: float) -> float:
        """How long past the Tx trigger at ``t`` the master may wait for its own REF to come back
        (half the window's Tx enable; 0 when ``t`` is not a Tx trigger)."""
        if self._trig and self._trig[0][0] == t:
            return 0.5 * self._trig[0][2].tx_enable_s
        return 0.0

    def _heard(self, name: str, start: float, dur: float) -> None:
        """A frame of an exclusive window was on the bus from ``start`` for ``dur`` seconds."""
        if self.cycle_start is None:
            return
        w = self.sched.window_of[name]
        if w.contains(start - self.cycle_start, dur):
            self._heard_now.add(self.sched.node_ids[w.owner])

    def _on_ref(self, ts: float, msg: can.Message, sig: Mapping[str, float], status: str) -> None:
        s = self.sched
        if status not in ("ok", "counter"):
            self.counts["bad_refs"] += 1
            return
        try:
            mid = int(sig["MASTER_ID"])
            cc = int(sig["CYCLE_COUNT"]) % s.cycles
            gap = bool(int(sig.get("GAP", 0)))
            mem = int(sig.get("MEMBERSHIP", 0))
            counter = int(sig["COUNTER"]) if "COUNTER" in sig else None
        except (KeyError, TypeError, ValueError):
            self.counts["bad_refs"] += 1
            return
        st = self.bus[self.tt_bus]
        start = ts - frame_time_s(msg, st.bitrate, st.data_bitrate)
        other = s.master_by_id(mid)
        if other is None:
            self.counts["foreign_refs"] += 1
            self._limit("foreign_ref", ts, "%s: REF from node id %d, which is not a time master", self.name, mid)
            return
        r_other = s.rank(other)
        if mid == self.node_id:
            # our own REF without a matching echo entry (a restarted process): nothing to follow
            return
        if self.is_master:
            if r_other < self.rank:
                self._yield()
            else:
                self.counts["dual_master_refs"] += 1
                self._limit("dual", ts, "%s: REF of lower-priority master %s ignored (we are master)", self.name, other)
                return
        if self.potential_master and r_other > self.rank:
            if self._lower_id == mid:
                self._lower_refs += 1
            else:
                self._lower_id, self._lower_refs = mid, 1
            if self._lower_refs >= 2 and self.handover_due is None:
                self.handover_due = start + s.handover_s
        else:
            self._lower_refs, self._lower_id = 0, None
            self.handover_due = None
        self._ref_counter = counter
        self._new_cycle(start, cc, mid, gap, mem)

    def _yield(self) -> None:
        self.timing_changed = True
        self.is_master = False
        self.ref_due = None
        self.handover_due = None
        self.counts["yields"] += 1
        log.info("%s: yields the time master role", self.name)

    def _close_membership(self) -> int:
        """Close the membership record of the cycle that ends now; return the vector."""
        bits = self.heard_bits
        if self.cycle_start is not None and self._owners_in:
            heard = self._heard_now
            for nid in self._owners_in[self.cycle_count % len(self._owners_in)]:
                if nid in heard:
                    bits |= 1 << nid
                else:
                    bits &= ~(1 << nid)
        self.heard_bits = bits
        if self._heard_now:
            self._heard_now = set()
        return bits

    def _new_cycle(self, start: float, cc: int, master_id: int, gap: bool, mem: int, *, close: bool = True) -> None:
        s = self.sched
        if close:
            self._close_membership()
        if self._trig:
            # triggers of the old cycle that never fired: those slots are lost
            self.counts["lost_slots"] += len(self._trig)
            for trig, _p, w in self._trig:
                self.lost_recent.append((trig, w.name, None))
        if self.cycle_start is not None and not gap and master_id == self.master_id \
                and cc == (self.cycle_count + 1) % s.cycles and master_id != self.node_id:
            # (our own REF: measured on its echo, where its start on the bus is known)
            self.ref_jitter.add(start, abs((start - self.cycle_start) - s.cycle_s))
        self.cycle_start = start
        self.cycle_count = cc
        self.master_id = master_id
        self.membership_bits = mem
        self.cycles_seen += 1
        self.synced = True
        slip = self._slip_s(start)
        if self.integrating and master_id != self.node_id:
            self._trig = []  # integration: follow this cycle, send from the next one
        else:
            self._trig = sorted(((start + w.offset_s + slip, start + w.offset_s, w) for w in self.my_windows
                                 if w.slots_in(cc)), key=lambda x: x[0])
        self.integrating = False
        self._arb = [(start + w.offset_s, start + w.end_s, w) for w in s.arbitrating]
        self._prepared = None
        if self.is_master:
            self.watch_due = None
        elif self.potential_master:
            self.watch_due = start + s.takeover_s(self.rank)
        else:
            self.watch_due = start + s.cycle_s + s.watch_s
        self._lock_phase(start)
        self.timing_changed = True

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

    # =================================================================== faults
    def _on_test_cmd(self, st: _BusState, ts: float, sig: Mapping[str, Any], status: str) -> None:
        self.timing_changed = True
        res = st.decoder.feed(ts, sig, status)
        if not res.ok:
            self.counts["cmd_refused"] += 1
            return
        if res.op == "inject" and res.request is not None:
            req = res.request
            if req.target.kind != "node" or req.target.code != self.node_id or not self.node_id:
                return
            if req.fault.name not in RUNTIME_FAULTS:
                return
            self.faults = [f for f in self.faults if f.code != req.fault.code]
            f = ActiveFault(req.fault.name, req.fault.code, ts, (req.duration_ms or 0.0) / 1000.0,
                            None if req.on_ms is None else req.on_ms / 1000.0,
                            None if req.off_ms is None else req.off_ms / 1000.0, req.value, req.value2)
            self.faults.append(f)
            log.warning("%s: node fault %s inserted (%s)", self.name, f.name, req.describe())
            if f.name == "babble":
                self._babble_due = ts
                self._babble_next = None
        elif res.op == "clear" and res.target is not None and res.fault is not None:
            if res.target.code == self.node_id and self.node_id:
                self.faults = [f for f in self.faults if f.code != res.fault.code]
        elif res.op == "clear_all":
            self.faults = []

    def _fault(self, name: str, now: float) -> ActiveFault | None:
        for f in self.faults:
            if f.name == name and f.active(now):
                return f
        return None

    def _silenced(self, now: float) -> bool:
        return bool(self.faults) and self._fault("silence", now) is not None

    def _slip_s(self, now: float) -> float:
        if not self.faults:
            return 0.0
        f = self._fault("slot_slip", now)
        return (f.value or 0.0) / 1000.0 if f is not None else 0.0

    def insert_fault(self, name: str, *, now: float, value: float | None = None, value2: float | None = None,
                     duration_s: float = 0.0) -> None:
        """Insert a runtime node fault directly (tests, the lockstep API)."""
        from rig.faults import CATALOGUE

        if name not in RUNTIME_FAULTS:
            raise UsageError(f"fault {name!r}: expected one of {', '.join(RUNTIME_FAULTS)}")
        code = next(f.code for f in CATALOGUE.faults("node") if f.name == name)
        self.faults = [f for f in self.faults if f.name != name]
        self.faults.append(ActiveFault(name, code, now, duration_s, None, None, value, value2))
        if name == "babble":
            self._babble_due = now
            self._babble_next = None

    # =================================================================== timing
    def _guard_s(self) -> float:
        if not self.realtime:
            return 0.0
        return min(self.tet_block.value + 150e-6, 0.5 * self.period)

    def expected_ref_s(self) -> float | None:
        """When the next REF is due on the bus (None: not synchronised, it may come any time)."""
        if not self.synced or self.cycle_start is None or self.sched is None:
            return None
        if self.is_master and self.ref_due is not None:
            return self.ref_due
        return self.cycle_start + self.sched.cycle_s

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
        t = _INF
        if self._trig:
            t = self._trig[0][0]
        if self.ref_due is not None and self.ref_due < t:
            t = self.ref_due
        if self.handover_due is not None and self.handover_due < t:
            t = self.handover_due
        return t

    def _step_time(self, now: float, precise: float) -> float:
        d = self.step_due
        if self.realtime and d <= precise:
            g = self._guard_s()
            if precise - max(d, now) < g:
                if d <= now and self._trig and self._trig[0][0] == precise and not self._slot_fresh(self._trig[0][2]):
                    # the step is overdue and the coming slot has nothing new without it: a slot
                    # sent a step's time late beats an empty one
                    return d
                return precise  # after the trigger (it has priority at equal times)
        return d

    def _slot_fresh(self, w: Window) -> bool:
        fresh = self.fresh
        return all(sl.name in fresh for sl in w.slots_in(self.cycle_count))

    def next_event(self, now: float) -> tuple[float, bool]:
        """``(t, precise)``: when to call :meth:`run` next, and whether it is a Tx trigger or REF
        (the real-time runner spins before those)."""
        precise = self._precise_next()
        t = precise
        st = self._step_time(now, precise)
        other = st
        if self.watch_due is not None and self.watch_due < other:
            other = self.watch_due
        if self._arb and self._arb[0][0] < other:
            other = self._arb[0][0]
        if self._babble_due is not None and self._babble_due < other:
            other = self._babble_due
        if other < t:
            return other, False
        return t, True

    def _next_action(self, now: float) -> tuple[float, int]:
        best_t, best_p = _INF, 9
        precise = _INF
        if self.ref_due is not None:
            best_t, best_p = self.ref_due, _P_REF
        if self.handover_due is not None and self.handover_due < best_t:
            best_t, best_p = self.handover_due, _P_REF
        if self._trig and (self._trig[0][0] < best_t):
            best_t, best_p = self._trig[0][0], _P_TRIG
        precise = best_t
        if self.watch_due is not None and self.watch_due < best_t:
            best_t, best_p = self.watch_due, _P_WATCH
        if self._arb and self._arb[0][0] < best_t:
            best_t, best_p = self._arb[0][0], _P_ARB
        if self._babble_due is not None and self._babble_due < best_t:
            best_t, best_p = self._babble_due, _P_BABBLE
        st = self._step_time(now, precise)
        if st < best_t:
            best_t, best_p = st, _P_STEP
        return best_t, best_p

    def run(self, now: float, emit: Callable[[Out], None] | None = None) -> list[Out]:
        """Perform everything due at ``now`` (in time order) and return the frames to send now.

        ``emit``: called with each frame as soon as it is ready (the real-time runner sends it
        at once, before the shell's bookkeeping); the returned list is then empty.
        """
        outs: list[Out] = _Emitter(emit) if emit is not None else []
        for _ in range(10_000):
            t, kind = self._next_action(now)
            if t > now:
                break
            if kind == _P_STEP:
                self._do_step(now, outs)
            elif kind == _P_TRIG:
                trig, planned, w = self._trig.pop(0)
                self._fire(now, trig, planned, w, outs)
            elif kind == _P_REF:
                self._ref_action(now, outs)
            elif kind == _P_WATCH:
                self._watch(now, outs)
            elif kind == _P_ARB:
                a, e, w = self._arb.pop(0)
                self._arbitrate(now, e, w, outs)
            elif kind == _P_BABBLE:
                self._babble(now, outs)
        return outs

    # =================================================================== actions
    def _do_step(self, now: float, outs: list[Out]) -> None:
        p = self.period
        late = now - self.step_due
        if late >= p:
            missed = int(late // p)
            self.counts["overruns"] += missed
            self.step_due += missed * p
            late -= missed * p
        if late > LATE_FRACTION * p:
            self.counts["late_steps"] += 1
        inputs, self.inputs = self.inputs, []
        self.node.rt_metrics = {"overruns": self.counts["overruns"], "tet_max_us": self.tet_block.value * 1e6}
        result: Sequence[Tx] | None = None
        t0 = time.perf_counter() if self.realtime else 0.0
        try:
            result = self.node.step(now, inputs)
        except Exception as exc:  # a node's bug is counted and logged; the shell keeps its timing
            self.counts["step_errors"] += 1
            if self.counts["step_errors"] == 1:
                log.error("%s: step raised:\n%s", self.name, traceback.format_exc())
            else:
                self._limit("step_error", now, "%s: step raised %s: %s", self.name, type(exc).__name__, exc)
        if self.realtime:
            tet = time.perf_counter() - t0
            self.tet.add(now, tet)
            self.tet_block.add(now, tet)
            if tet > p:
                self.counts["overruns"] += 1
        self.counts["steps"] += 1
        self.last_step_t = now
        self.step_due += p
        if result:
            self._accept(now, result, outs)

    def _accept(self, now: float, result: Sequence[Tx], outs: list[Out]) -> None:
        silenced = self._silenced(now) if self.faults else False
        tt = self.tt_bus
        my_slots = self.my_slots
        tx_bus = self._tx_bus
        for tx in result:
            try:
                name = tx.name
                bus = tx.bus or tx_bus.get(name)
            except AttributeError:
                self.counts["tx_errors"] += 1
                self._limit("tx_type", now, "%s: step returned %r, expected Tx", self.name, tx)
                continue
            if bus == tt and name in my_slots:
                self.buffer[name] = tx.signals
                self.fresh.add(name)
                self._buf_version += 1
                continue
            if bus is None or bus not in self.bus:
                self.counts["tx_errors"] += 1
                where = "on several of its buses; set Tx.bus" if name in self._tx_bus else "on none of its buses"
                self._limit("tx_bus:" + name, now, "%s: Tx %s: the message is %s", self.name, name, where)
                continue
            if bus == tt:
                if name in self.sched.event_messages:
                    if len(self.events) >= EVENT_QUEUE_MAX:
                        self.counts["event_overflow"] += 1
                        self.events.popleft()
                    self.events.append((name, tx.signals))
                else:
                    self.counts["guardian_refusals"] += 1
                    self._limit("guardian:" + name, now, "%s: bus guardian refused %s: no window of %s in the "
                                "schedule", self.name, name, self.name)
                continue
            if silenced:
                continue
            msg = self._encode(self.bus[bus], name, tx.signals, now)
            if msg is not None:
                self._commit(self.bus[bus], name)
                outs.append(Out(bus, msg, None, "untimed"))

    def _encode(self, st: _BusState, name: str, signals: Mapping[str, float], now: float) -> can.Message | None:
        enc = st.encoders.get(name)
        try:
            if enc is None:
                enc = st.encoders[name] = Encoder(st.codec, name)
            kw: dict[str, Any] = {"timestamp": now}
            if enc.has_counter:
                kw["counter"] = st.counters.get(name, 0)
            if enc.has_mac:
                kw["secoc"] = self._secoc_tx
                kw["freshness"] = int(self._freshness(now))
            return enc.encode(signals, **kw)
        except (DbcError, TypeError, ValueError, KeyError) as exc:
            self.counts["tx_errors"] += 1
            self._limit("encode:" + name, now, "%s: cannot encode %s: %s", self.name, name, exc)
            return None

    def _commit(self, st: _BusState, name: str) -> None:
        enc = st.encoders.get(name)
        if enc is not None and enc.has_counter:
            st.counters[name] = (st.counters.get(name, 0) + 1) % enc.counter_mod

    def prepare(self, t: float) -> None:
        """Encode the frames of the Tx trigger or REF at ``t`` ahead of time (the real-time runner
        calls this before its final spin, so the trigger costs little more than the send)."""
        if self.ref_due is not None and self.ref_due == t and self.is_master:
            built = self._ref_frame(t, False)
            self._prepared_ref = (t, *built) if built is not None else None
            return
        if not self._trig or self._trig[0][0] != t:
            return
        w = self._trig[0][2]
        st = self.bus[self.tt_bus]
        frames = []
        for sl in w.slots_in(self.cycle_count):
            if sl.name in self.fresh:
                msg = self._encode(st, sl.name, self.buffer[sl.name], t)
                if msg is not None:
                    frames.append((sl.name, msg))
        self._prepared = (t, self._buf_version, frames)

    def _fire(self, now: float, trig: float, planned: float, w: Window, outs: list[Out]) -> None:
        if self._silenced(now):
            self.counts["silenced_slots"] += 1
            return
        if now - trig > w.tx_enable_s + 1e-9:
            self.counts["lost_slots"] += 1
            self.lost_recent.append((trig, w.name, now - trig))
            self._limit("lost", now, "%s: slot %s lost (Tx trigger served %.0f us late, Tx enable %.0f us)",
                        self.name, w.name, (now - trig) * 1e6, w.tx_enable_s * 1e6)
            self._prepared = None
            return
        st = self.bus[self.tt_bus]
        prep = self._prepared
        self._prepared = None
        if prep is not None and prep[0] == trig and prep[1] == self._buf_version:
            frames = prep[2]
        else:
            frames = []
            for sl in w.slots_in(self.cycle_count):
                if sl.name in self.fresh:
                    msg = self._encode(st, sl.name, self.buffer[sl.name], now)
                    if msg is not None:
                        frames.append((sl.name, msg))
        if not frames:
            self.counts["empty_slots"] += 1
            return
        for i, (name, msg) in enumerate(frames):
            self._commit(st, name)
            self.fresh.discard(name)
            outs.append(Out(self.tt_bus, msg, planned, "slot", w, i == 0))
        if self.potential_master:
            self._heard_now.add(self.node_id)

    def _arbitrate(self, now: float, end: float, w: Window, outs: list[Out]) -> None:
        if not self.events or self._silenced(now):
            return
        st = self.bus[self.tt_bus]
        budget = end - now
        while self.events:
            name, signals = self.events[0]
            m = st.codec.message(name)
            d = worst_frame_s(int(m.length), bool(m.is_extended_frame), st.bitrate)
            if d > budget:
                break
            self.events.popleft()
            msg = self._encode(st, name, signals, now)
            if msg is None:
                continue
            self._commit(st, name)
            budget -= d
            self.counts["events_sent"] += 1
            outs.append(Out(self.tt_bus, msg, now, "event", w))

    def _babble(self, now: float, outs: list[Out]) -> None:
        f = self._fault("babble", now)
        if f is None:
            # not in effect now: look again at the next period (an intermittent fault comes back)
            if any(x.name == "babble" and not x.expired(now) for x in self.faults):
                self._babble_due = now + 0.001
                self._babble_next = None
            else:
                self._babble_due = None
            return
        rate = f.value if f.value and f.value > 0 else 1000.0
        period = 1.0 / rate
        cid = int(f.value2 or 0) & 0x7FF
        bus = self.tt_bus or self.buses[0]
        n = 0
        due = self._babble_next if self._babble_next is not None else now
        if self._silenced(now):  # silence wins: nothing at all goes out
            self._babble_due = self._babble_next = max(due, now) + period
            return
        if self._babble_refused:
            # the last burst found the transmit queue full: the queue keeps the bus busy for a
            # while (a babbling controller floods the bus, not the CPU); refill it later
            self._babble_refused = False
            self.counts["babble_backoffs"] += 1
            st = self.bus.get(bus)
            self._babble_due = self._babble_next = now + BABBLE_BACKOFF_FRAMES * worst_frame_s(
                8, False, st.bitrate if st is not None else 500_000.0)
            return
        while due <= now and n < BABBLE_BURST_MAX:
            self._babble_seq += 1
            msg = can.Message(arbitration_id=cid, is_extended_id=False, data=struct.pack("<Q", self._babble_seq),
                              timestamp=now)
            outs.append(Out(bus, msg, None, "babble"))
            self.counts["babble_frames"] += 1
            due += period
            n += 1
            if self._babble_refused:  # (sent one by one) the queue is full: the rest would be refused too
                break
        if due <= now:  # too far behind: do not try to catch up
            due = now + period
        # the frames due in the next tick go out together (one send, one wake-up)
        self._babble_next = due
        self._babble_due = max(due, now + BABBLE_TICK_S)

    def _ref_action(self, now: float, outs: list[Out]) -> None:
        s = self.sched
        if self.handover_due is not None and (self.ref_due is None or self.handover_due <= self.ref_due):
            planned = self.handover_due
            self.handover_due = None
            if self._silenced(now) or self.is_master:
                return
            if now - planned > s.ref_window.tx_enable_s:
                # woken too late: the backup's next REF may be on its way; try in the next cycle
                self.counts["late_handovers"] += 1
                return
            self.is_master = True
            self.counts["takeovers"] += 1
            log.info("%s: takes the time master role back (handover)", self.name)
            self._send_ref(now, planned, gap=True, outs=outs)
            self.ref_due = planned + s.cycle_s
            return
        planned = self.ref_due
        self.ref_due = planned + s.cycle_s
        gap = False
        if now - self.ref_due >= 0:  # missed whole cycles: skip ahead, and say so in GAP
            self.counts["overruns"] += 1
            self.ref_due = now + s.cycle_s
            gap = True
        if self._silenced(now):
            return
        if now - planned > s.ref_window.tx_enable_s:
            self.counts["late_refs"] += 1
        self._send_ref(now, planned, gap=gap, outs=outs)

    def _watch(self, now: float, outs: list[Out]) -> None:
        s = self.sched
        self.watch_due = None
        if self.potential_master and not self.is_master:
            if self._silenced(now):
                self.watch_due = now + s.cycle_s
                return
            self.counts["ref_missing"] += 1
            self.is_master = True
            self.counts["takeovers"] += 1
            log.warning("%s: no REF for %.1f ms: takes over as time master", self.name,
                        (now - (self.cycle_start if self.cycle_start is not None else self.t0)) * 1e3)
            self._send_ref(now, now, gap=True, outs=outs)
            self.ref_due = now + s.cycle_s
            return
        if not self.is_master:
            self.counts["ref_missing"] += 1
            self.synced = False
            self.integrating = True
            self._limit("ref_missing", now, "%s: REF missing (watch trigger)", self.name)

    def _ref_content(self, now: float, gap: bool) -> tuple[int, int, int | None]:
        """(cycle count, membership vector, counter) of a REF sent at ``now`` (no side effect)."""
        s = self.sched
        if self.cycle_start is None:
            cc = 0
        else:
            n = max(1, round((now - self.cycle_start) / s.cycle_s))
            cc = (self.cycle_count + (1 if not gap else n)) % s.cycles
        bits = self.heard_bits
        if self.cycle_start is not None and self._owners_in:
            for nid in self._owners_in[self.cycle_count % len(self._owners_in)]:
                bits = bits | (1 << nid) if nid in self._heard_now else bits & ~(1 << nid)
        enc = self._ref_encoder()
        counter = None
        if enc.has_counter:
            counter = ((self._ref_counter + 1) if self._ref_counter is not None else 0) % enc.counter_mod
        return cc, bits, counter

    def _ref_encoder(self) -> Encoder:
        st = self.bus[self.tt_bus]
        name = self.sched.ref.name
        enc = st.encoders.get(name)
        if enc is None:
            enc = st.encoders[name] = Encoder(st.codec, name)
        return enc

    def _ref_frame(self, now: float, gap: bool) -> tuple[can.Message, int, int, int | None] | None:
        cc, bits, counter = self._ref_content(now, gap)
        sig = {"CYCLE_COUNT": cc, "MASTER_ID": self.node_id, "GAP": 1 if gap else 0, "MEMBERSHIP": bits}
        kw: dict[str, Any] = {"timestamp": now}
        if counter is not None:
            kw["counter"] = counter
        try:
            return self._ref_encoder().encode(sig, **kw), cc, bits, counter
        except DbcError as exc:
            self.counts["tx_errors"] += 1
            self._limit("ref", now, "%s: cannot encode REF: %s", self.name, exc)
            return None

    def _send_ref(self, now: float, planned: float, *, gap: bool, outs: list[Out]) -> None:
        s = self.sched
        prep = self._prepared_ref
        self._prepared_ref = None
        built = None
        if prep is not None and prep[0] == planned and not gap:
            content = self._ref_content(now, gap)
            if content == (prep[2], prep[3], prep[4]):
                built = prep[1:]
        if built is None:
            built = self._ref_frame(now, gap)
            if built is None:
                return
        msg, cc, bits, counter = built
        self._ref_counter = counter
        self.counts["ref_sent"] += 1
        outs.append(Out(self.tt_bus, msg, planned, "ref", s.ref_window))
        self._close_membership()
        self._new_cycle(now, cc, self.node_id, gap, bits, close=False)
        self._ref_open_own = bytes(msg.data)

    # =================================================================== after sending
    def record_send(self, out: Out, t_send: float, ok: bool = True) -> None:
        """The runner sent ``out`` at ``t_send`` (just before the bus call); ``ok`` False: it failed."""
        if not ok:
            self.counts["tx_errors"] += 1
            if out.kind == "babble":
                self._babble_refused = True
            return
        self.counts["tx_frames"] += 1
        self.tx_by_bus[out.bus] = self.tx_by_bus.get(out.bus, 0) + 1
        if out.kind in ("slot", "ref") and out.planned is not None and out.first:
            self.slot_offset.add(t_send, t_send - out.planned)
        st = self.bus.get(out.bus)
        if st is not None and st.echo and out.kind in ("slot", "ref"):
            st.unechoed.append((out.msg.arbitration_id, bytes(out.msg.data), out.kind, out.planned, t_send))

    # =================================================================== metrics
    def membership(self) -> dict[str, bool]:
        """The membership vector of the last REF, by node name (nodes with a node id)."""
        ids = self.sched.node_ids if self.sched is not None else {}
        return {n: bool(self.membership_bits >> i & 1) for n, i in sorted(ids.items(), key=lambda x: x[1])}

    #: timing windows of the metrics, by key
    _WINDOWS = (("slot_offset_us", "slot_offset"), ("ref_jitter_us", "ref_jitter"), ("tet_us", "tet"),
                ("bus_offset_us", "bus_offset"), ("wake_error_us", "wake_error"), ("spin_us", "spin"),
                ("loop_busy_us", "loop_busy"), ("metrics_write_us", "metrics_write"), ("gc_us", "gc_time"),
                ("sleep_late_us", "sleep_late"))

    def summaries(self, now: float, budget: int | None = None) -> dict[str, dict[str, Any]]:
        """p50/p99/max of every timing window. With ``budget``, only that many windows (those
        summarised longest ago) are recomputed and the others repeat their last figures, so
        that one metrics write stays short (the real-time runner writes between Tx triggers)."""
        cache = self._summary_cache
        order = sorted(self._WINDOWS, key=lambda kw: self._summary_t.get(kw[0], -_INF))
        for i, (key, attr) in enumerate(order):
            if budget is not None and i >= budget and key in cache:
                continue
            cache[key] = getattr(self, attr).summary(now, 1e6)
            self._summary_t[key] = now
        return cache

    def snapshot(self, now: float, budget: int | None = None) -> dict[str, Any]:
        """The metrics of the contract (without ``pid`` and ``started``, which the runner adds).

        ``budget``: recompute at most that many timing windows (see :meth:`summaries`)."""
        sums = self.summaries(now, budget)
        s = self.sched
        self.faults = [f for f in self.faults if not f.expired(now)]
        rx = {"frames": 0, "crc": 0, "counter": 0, "length": 0, "auth": 0, "timeouts": 0, "unknown": 0}
        for st in self.bus.values():
            for n in st.tracker.states:
                st.tracker.valid(n, now)  # account timeouts
            for k, v in st.tracker.counts().items():
                rx[k] = rx.get(k, 0) + v
        rx["unknown"] = self.counts["unknown_frames"]
        master = s.master_by_id(self.master_id) if (s is not None and self.master_id is not None and self.synced) else None
        try:
            status = dict(self.node.status() or {})
        except Exception as exc:  # a node's status() bug must not stop the heartbeat
            status = {"error": f"{type(exc).__name__}: {exc}"}
        c = self.counts
        return {
            "node": self.name,
            "t": now,
            "node_id": self.node_id,
            "rate_hz": self.rate_hz,
            "scheduled": bool(self.tt_bus) and self.node_id > 0,
            "cycle": self.cycles_seen,
            "cycle_count": self.cycle_count,
            "time_master": self.is_master,
            "master": self.name if self.is_master else master,
            "membership": self.membership() if self.tt_bus else {},
            "lost_slots": c["lost_slots"],
            "lost_recent": [{"t": t, "window": w, "late_us": None if late is None else round(late * 1e6, 1)}
                            for t, w, late in self.lost_recent],
            "guardian_refusals": c["guardian_refusals"],
            "late_steps": c["late_steps"],
            "slot_offset_us": dict(sums["slot_offset_us"]),
            "ref_jitter_us": dict(sums["ref_jitter_us"]),
            "tet_us": {k: v for k, v in sums["tet_us"].items() if k != "n"},
            "overruns": c["overruns"],
            "rx": rx,
            "tx": {"frames": c["tx_frames"], "errors": c["tx_errors"]},
            "faults": [f.as_dict(now) for f in self.faults],
            "bus_reconnects": c["bus_reconnects"],
            "status": status,
            # additions to the contract
            "bus_offset_us": dict(sums["bus_offset_us"]),
            "wake_error_us": dict(sums["wake_error_us"]),
            "spin_us": dict(sums["spin_us"]),
            "loop_busy_us": dict(sums["loop_busy_us"]),
            "metrics_write_us": dict(sums["metrics_write_us"]),
            "gc_us": dict(sums["gc_us"]),
            "sleep_late_us": dict(sums["sleep_late_us"]),
            "synced": self.synced,
            "counts": dict(c),
            "tx_by_bus": dict(self.tx_by_bus),
        }


# ======================================================================= real time


def set_realtime(priority: int) -> bool:
    """Run this process with SCHED_FIFO at ``priority`` (1..99); False when not permitted."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return True
    except (OSError, ValueError) as exc:
        log.info("SCHED_FIFO priority %d refused (%s): normal scheduling", priority, exc)
        return False


def set_timer_slack(ns: int = 1) -> bool:
    """Ask Linux for a timer slack of ``ns`` nanoseconds (sleeps end closer to their deadline)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, int(ns), 0, 0, 0) == 0  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def _drop_realtime() -> int:
    """If this process runs under SCHED_FIFO, switch it to normal scheduling and return its
    priority (0: it was not real-time)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return 0
        prio = os.sched_getparam(0).sched_priority
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return prio
    except (OSError, AttributeError):
        return 0


#: Linux's PM QoS device: while a process holds it open with a value written, no CPU enters an
#: idle state whose exit latency is above that many microseconds.
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def request_cpu_latency(us: int, device: str = CPU_LATENCY_DEVICE) -> tuple[int | None, str]:
    """Hold a CPU idle-state latency request of ``us`` microseconds (as cyclictest does) for the
    life of the process; returns ``(fd, "")``, or ``(None, why)`` when it is not available.

    On a virtual machine an idle vCPU halts and its wake-up waits for the host to run it again:
    a timer there fires 0.1-10 ms late, now and then (measured on the rig's 2-vCPU test machine:
    sleep lateness p99 146 us without the request, 36 us with it; see docs/bench.md). With 0,
    an idle CPU polls instead of halting. The request ends when the descriptor is closed (at exit,
    whatever the exit)."""
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        return None, f"{device}: {exc.strerror or exc}"
    try:
        os.write(fd, int(us).to_bytes(4, sys.byteorder, signed=True))
    except OSError as exc:
        os.close(fd)
        return None, f"{device}: {exc.strerror or exc}"
    return fd, ""


class _Reader(threading.Thread):
    """Reads a bus without a file descriptor into a deque and wakes the main loop."""

    def __init__(self, bus: can.BusABC, sink: deque, wake_fd: int):
        super().__init__(daemon=True, name="rx")
        self.bus, self.sink, self.wake_fd = bus, sink, wake_fd
        self.stop = False
        self.error: BaseException | None = None

    def run(self) -> None:
        while not self.stop:
            try:
                msg = self.bus.recv(0.05)
            except (can.CanError, OSError, ValueError) as exc:
                self.error = exc
                return
            if msg is not None:
                self.sink.append(msg)
                try:
                    os.write(self.wake_fd, b"\0")
                except OSError:
                    pass


class RealTimeRunner:
    """Drive a :class:`NodeShell` on the machine clock.

    Parameters
    ----------
    shell : NodeShell
    buses : dict of bus name -> can.BusABC
        Open buses (the scheduled one with receive_own_messages when possible).
    metrics_path : Path or None
        Where to write the metrics file (at ``metrics_hz``).
    opener : callable(bus name) -> can.BusABC, optional
        Reopens a bus after an error (counted in ``bus_reconnects``).
    spin_s : float
        Sleep until this long before a Tx trigger or REF, then spin.
    clock : callable
        The clock of the bus timestamps (``time.time``).
    """

    def __init__(self, shell: NodeShell, buses: dict[str, can.BusABC], *, metrics_path: Path | None = None,
                 opener: Callable[[str], can.BusABC] | None = None, spin_s: float | None = None,
                 metrics_hz: float = 3.0, clock: Callable[[], float] = time.time,
                 writer: WriterProcess | None = None):
        self.shell = shell
        self.buses = dict(buses)
        self.metrics_path = metrics_path
        self.opener = opener
        sched = shell.sched
        self.spin_s = spin_s if spin_s is not None else (sched.spin_s if sched is not None else 200e-6)
        self.metrics_period = 1.0 / metrics_hz
        self.clock = clock
        self.started = clock()
        self.stop = False
        self._pending: list[Out] = []
        #: offset of the node's first Tx trigger in a cycle (from the REF)
        self._first_trigger_s = min((w.offset_s for w in shell.my_windows), default=0.0)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._fds: dict[str, int] = {}
        self._readers: dict[str, _Reader] = {}
        self._queues: dict[str, deque] = {}
        self._down: dict[str, float] = {}
        self._last_metrics = -_INF
        self._metrics_cost = 2e-3
        self._running = False
        #: the helper process that writes the metrics file (and the log), when set
        self.writer: WriterProcess | None = writer
        self._gc_manual = False
        self._gc_full = self._gc_mid = clock()
        self._boosted = False
        self.read_priority()
        for b in self.buses:
            self._attach(b)

    def read_priority(self) -> None:
        """Take the process's SCHED_FIFO priority (if any) as the base of the Tx-trigger boost."""
        self._rt_base = 0
        try:
            if os.sched_getscheduler(0) == os.SCHED_FIFO:
                self._rt_base = os.sched_getparam(0).sched_priority
        except (OSError, AttributeError):
            pass
        #: priority for the stretch before a Tx trigger: above the steps of every node
        self._rt_boost = min(98, max(self._rt_base + 6, 26))

    # ----------------------------------------------------------------- buses
    def _attach(self, b: str) -> None:
        bus = self.buses[b]
        fd = -1
        try:
            fd = int(bus.fileno())
        except (NotImplementedError, AttributeError, ValueError, OSError, can.CanError):
            fd = -1
        if fd >= 0:
            self._fds[b] = fd
        elif hasattr(bus, "_sock"):
            # the embedded bus has no fileno(); its socket (replaced on reconnection) is readable
            # when the broker has sent something, and every wake-up drains its local queue
            self._fds[b] = -1
        else:
            q: deque = deque()
            self._queues[b] = q
            r = _Reader(bus, q, self._wake_w)
            self._readers[b] = r
            r.start()

    def _detach(self, b: str) -> None:
        self._fds.pop(b, None)
        r = self._readers.pop(b, None)
        if r is not None:
            r.stop = True
            r.join(0.5)
        self._queues.pop(b, None)

    def _bus_failed(self, b: str, exc: BaseException) -> None:
        now = self.clock()
        log.warning("%s: bus %s failed: %s", self.shell.name, b, exc)
        self._detach(b)
        bus = self.buses.pop(b, None)
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # closing a broken bus may fail again: nothing left to do
                pass
        self._down[b] = now

    def _reconnect(self, now: float) -> None:
        if self.opener is None:
            return
        for b, since in list(self._down.items()):
            if now - since < 0.5:
                continue
            try:
                self.buses[b] = self.opener(b)
            except (RigError, can.CanError, OSError) as exc:
                self._down[b] = now
                log.debug("%s: reopen %s failed: %s", self.shell.name, b, exc)
                continue
            del self._down[b]
            self.shell.counts["bus_reconnects"] += 1
            self._attach(b)
            log.info("%s: bus %s reconnected", self.shell.name, b)

    def _drain(self, b: str) -> None:
        shell = self.shell
        q = self._queues.get(b)
        if q is not None:
            while q:
                shell.on_frame(b, q.popleft())
            r = self._readers.get(b)
            if r is not None and r.error is not None:
                self._bus_failed(b, r.error)
            return
        bus = self.buses.get(b)
        if bus is None:
            return
        try:
            for _ in range(10_000):
                msg = bus.recv(0.0)
                if msg is None:
                    break
                shell.on_frame(b, msg)
        except (can.CanError, OSError, ValueError) as exc:
            self._bus_failed(b, exc)

    def _drain_all(self) -> None:
        for b in list(self.buses):
            self._drain(b)

    def _send(self, outs: list[Out]) -> None:
        for out in outs:
            self._send_one(out)

    def _emit(self, out: Out) -> None:
        """The shell's frames as they are ready: slots, REF and events go out at once; a step's
        frames on the other buses (the plant's five sensor frames, say) and a babbler's burst
        are held until the end of the shell's run and then written together (:meth:`_flush`)."""
        if out.kind == "untimed" or out.kind == "babble":
            self._pending.append(out)
        else:
            self._send_one(out)

    def _flush(self) -> None:
        pend = self._pending
        if not pend:
            return
        self._pending = []
        groups: dict[str, list[Out]] = {}
        for out in pend:
            groups.setdefault(out.bus, []).append(out)
        for b, outs in groups.items():
            if len(outs) > 1 and not hasattr(self.buses.get(b), "send_batch"):
                for out in outs:
                    self._send_outs(b, [out])
            else:
                self._send_outs(b, outs)

    def _send_one(self, out: Out) -> None:
        self._send_outs(out.bus, [out])

    def _send_outs(self, b: str, outs: list[Out]) -> None:
        """Send ``outs`` (all on bus ``b``; several only where the bus has ``send_batch``) with
        one bus call, and account each of them."""
        shell = self.shell
        bus = self.buses.get(b)
        t = self.clock()
        if bus is None:
            for out in outs:
                shell.record_send(out, t, ok=False)
            return
        try:
            # a slot or REF that the bus holds back for long is of no use any more
            if len(outs) == 1:
                bus.send(outs[0].msg, timeout=_SEND_TIMEOUT_S.get(outs[0].kind, 0.005))
            else:
                bus.send_batch([o.msg for o in outs], timeout=_SEND_TIMEOUT_S.get(outs[0].kind, 0.005))
        except can.CanError as exc:  # disconnected, bus-off, held back: counted, not fatal
            for out in outs:
                shell.record_send(out, t, ok=False)
            if outs[0].kind != "babble":
                shell._limit("send:" + b, t, "%s: send on %s failed: %s", shell.name, b, exc)
            return
        except (OSError, ValueError) as exc:
            for out in outs:
                shell.record_send(out, t, ok=False)
            self._bus_failed(b, exc)
            return
        for out in outs:
            shell.record_send(out, t)

    # ----------------------------------------------------------------- metrics
    def snapshot(self, now: float | None = None, budget: int | None = None) -> dict[str, Any]:
        """The metrics file's content."""
        now = self.clock() if now is None else now
        m = self.shell.snapshot(now, budget)
        m["pid"] = os.getpid()
        m["started"] = self.started
        m["bus_reconnects"] += sum(int(getattr(b, "reconnects", 0) or 0) for b in self.buses.values())
        return m

    def write_metrics(self, now: float) -> None:
        self._last_metrics = now
        if self.metrics_path is None:
            return
        t0 = time.perf_counter()
        try:
            self._write_metrics(now)
        finally:
            cost = time.perf_counter() - t0
            self._metrics_cost = max(cost, 0.8 * self._metrics_cost)
            self.shell.metrics_write.add(now, cost)

    def _write_metrics(self, now: float) -> None:
        # two timing windows per write: each is at most ~3 writes (1 s) old, a write stays short;
        # the file itself is written by a thread (a slow disk must not hold up the schedule)
        m = self.snapshot(now, budget=2 if self._running else None)
        try:
            text = dumps(m)
        except (ValueError, TypeError) as exc:
            self.shell._limit("metrics", now, "%s: cannot write metrics: %s", self.shell.name, exc)
            return
        if self._running and self.writer is not None:
            if not self.writer.write_file(self.metrics_path, text):
                self.shell.counts["metrics_dropped"] += 1
        else:
            try:
                write_text_atomic(self.metrics_path, text)
            except OSError as exc:
                self.shell._limit("metrics", now, "%s: cannot write metrics: %s", self.shell.name, exc)

    # ----------------------------------------------------------------- loop
    def request_stop(self, *_: Any) -> None:
        """Stop at the next wake-up (safe from a signal handler)."""
        self.stop = True
        try:
            os.write(self._wake_w, b"\1")
        except OSError:
            pass

    def run(self, duration_s: float | None = None) -> None:
        """Run until :meth:`request_stop` (or for ``duration_s`` seconds)."""
        shell = self.shell
        clock = self.clock
        spin = self.spin_s
        end = clock() + duration_s if duration_s is not None else _INF
        tt = shell.tt_bus
        self.write_metrics(clock())
        busy = shell.loop_busy
        self._running = True
        #: the last wait watched the scheduled bus's socket and it stayed silent: nothing to read
        quiet = False
        while not self.stop:
            now = t_top = clock()
            if now >= end:
                break
            if tt is not None and tt in self.buses and not quiet:
                self._drain(tt)
            quiet = False
            if shell.step_due <= now + 1e-4 or now - self._last_metrics >= self.metrics_period:
                for b in list(self.buses):
                    if b != tt:
                        self._drain(b)
            sent = shell.counts["tx_frames"] + shell.counts["tx_errors"]
            shell.run(now, emit=self._emit)
            self._flush()
            if tt is not None and tt in self.buses and shell.counts["tx_frames"] + shell.counts["tx_errors"] != sent:
                self._drain(tt)  # a send may have moved received frames into a local queue
            now = clock()
            t_next, precise = shell.next_event(now)
            if now - self._last_metrics >= self.metrics_period:
                # a metrics write (percentiles, JSON, rename) only where it cannot delay a Tx
                # trigger: before the next one by more than its own cost (measured) and a margin
                gap = shell.busy_next(now) - now
                if gap > 1.5 * self._metrics_cost + 0.5e-3 or now - self._last_metrics > 1.0:
                    self.write_metrics(now)
                    if self._down:
                        self._reconnect(now)
                    continue
            wake = t_next - spin if precise else t_next
            t_metrics = self._last_metrics + self.metrics_period
            if t_metrics > now:  # (when already due, it waits for a gap after the coming trigger)
                wake = min(wake, t_metrics)
            wake = min(wake, end)
            timeout = wake - now
            busy.add(now, now - t_top)
            if precise and not self._boosted and t_next - now < BOOST_AHEAD_S:
                # sleep boosted when a Tx trigger is near: the wake-up must not queue behind the
                # other nodes, which all take in the REF at the start of the cycle
                self._boost(True)
            if timeout > 2e-3 and self._gc_manual:
                self._idle_gc(now, shell.busy_next(now) - now)
                timeout = wake - clock()
            if precise and 0 < timeout < MIN_SLEEP_S and wake == t_next - spin:
                # a sleep this short before a Tx trigger or REF costs a wake-up whose lateness
                # (50-200 us here, sometimes more) is most of it: spin through instead
                timeout = 0.0
            if timeout > 0:
                # wake on the scheduled bus only (REF moves the triggers); other buses carry
                # their own timestamps and are read before each step
                fds = [self._wake_r]
                # wake on the scheduled bus only while a REF is needed at once: before the node is
                # synchronised, and once the REF is late for the node's first Tx trigger of the
                # cycle. Otherwise the REF (with its bus timestamp) is read at the wake-up planned
                # for that trigger, early enough to place it, so the nodes do not all wake together
                # at the start of each cycle; other frames carry their timestamps too and are
                # read at the next wake-up, so they need not cost one each.
                expect = shell.expected_ref_s()
                fd = -1
                watch = expect is None
                if not watch and not shell.is_master and tt is not None:
                    if shell.my_windows:
                        first = self._first_trigger_s
                        t_ref = expect + first - spin - REF_READ_AHEAD_S
                        if now >= t_ref:
                            watch = True  # the REF is late for it: wake as soon as it comes
                        elif wake > t_ref:
                            wake = t_ref
                            timeout = wake - now
                    else:
                        watch = wake >= expect - 1.5e-3
                if tt is not None and tt in self._fds and watch:
                    fd = self._fds[tt]
                    if fd < 0:
                        sock = getattr(self.buses.get(tt), "_sock", None)
                        fd = sock.fileno() if sock is not None else -1
                    if fd >= 0:
                        fds.append(fd)
                t_sel = clock()
                tmo = min(timeout, 0.25)
                try:
                    r, _, _ = select.select(fds, [], [], tmo)
                except (OSError, ValueError) as exc:
                    log.debug("select: %s", exc)
                    r = [fd]
                if not r:  # woken by the timeout: how late
                    t_ret = clock()
                    shell.sleep_late.add(t_ret, t_ret - t_sel - tmo)
                # the socket was watched and had nothing; the bus's own queue was emptied after the
                # last send: the next drain would find nothing (a syscall saved per wake-up)
                quiet = fd >= 0 and fd not in r and self._fds.get(tt, 0) < 0
                if self._wake_r in r:
                    try:
                        while os.read(self._wake_r, 4096):
                            pass
                    except BlockingIOError:
                        pass
                    except OSError:
                        pass
                continue
            if precise:
                if not self._boosted:
                    self._boost(True)
                shell.prepare(t_next)
                t_spin = clock()
                shell.wake_error.add(t_spin, t_spin - (t_next - spin))
                if tt is not None and shell.awaiting_own_ref and tt in self.buses:
                    # the time master's REF is not back yet: its start on the bus moves this
                    # trigger (TTCAN's master follows its own reference message too), so look for
                    # the echo while spinning, and plan again when it has come
                    # (until a little past the trigger: the REF may still be waiting for the bus,
                    # and then the cycle has not begun)
                    moved = False
                    limit = t_next + shell.echo_wait_s(t_next)
                    while clock() < limit:
                        self._drain(tt)
                        if not shell.awaiting_own_ref:
                            moved = shell.next_event(clock())[0] != t_next
                            break
                    if moved:
                        continue
                while clock() < t_next:
                    pass
                t_go = clock()
                shell.spin.add(t_go, t_go - t_spin)
                shell.run(t_go, emit=self._emit)
                self._flush()
                if self._boosted:
                    self._boost(False)
                quiet = False  # a send may have moved received frames into the bus's own queue
        self._running = False
        self.write_metrics(clock())

    def _boost(self, on: bool) -> bool:
        """Under SCHED_FIFO, raise the priority for the last stretch before a Tx trigger (the other
        nodes' steps can wait that long; a slot cannot), and lower it again afterwards."""
        if self._rt_base <= 0:
            return False
        prio = self._rt_boost if on else self._rt_base
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError):
            self._rt_base = 0
            self._boosted = False
            return False
        self._boosted = on
        return True

    def manual_gc(self) -> None:
        """Take the garbage collector off automatic: it runs in the loop's idle time instead
        (young objects whenever 500 have piled up, a full pass every 10 s where the next Tx
        trigger is more than 6 ms away), so it never starts just before a trigger."""
        gc.disable()
        self._gc_manual = True

    def _idle_gc(self, now: float, precise_gap: float) -> None:
        t0 = time.perf_counter()
        if now - self._gc_full >= 10.0 and precise_gap > 6e-3:
            gc.collect()
            self._gc_full = self._gc_mid = now
        elif now - self._gc_mid >= 1.0 and precise_gap > 3e-3:
            gc.collect(1)
            self._gc_mid = now
        elif gc.get_count()[0] > 500:
            gc.collect(0)
        else:
            return
        self.shell.gc_time.add(now, time.perf_counter() - t0)

    def dump_samples(self, path: Path) -> None:
        """Write the raw samples of the timing windows (``t``, seconds) as JSON (benchmarks)."""
        out = {}
        for key in ("slot_offset", "bus_offset", "wake_error", "spin", "tet", "ref_jitter", "sleep_late"):
            t, v = getattr(self.shell, key).items()
            out[key] = {"t": t.tolist(), "v": v.tolist()}
        out["counts"] = dict(self.shell.counts)
        write_json_atomic(path, out)

    def close(self) -> None:
        for b in list(self._readers):
            self._detach(b)
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass


# ======================================================================= helpers for tools


def send_in_arbitrating_window(bus: can.BusABC, sched: Schedule, msgs: Sequence[can.Message], *,
                               timeout_s: float = 1.0, clock: Callable[[], float] = time.time) -> int:
    """Send event frames inside the next arbitrating window of the scheduled bus.

    For a tool that is not a node (the CLI's ``rig send``/``rig fault``): it waits for a REF on
    ``bus`` (which must accept REF), sleeps until the start of the cycle's first arbitrating
    window, and sends as many frames as fit; the rest go in the following cycles. Returns the
    number of frames sent (fewer than given when ``timeout_s`` runs out).
    """
    pending = list(msgs)
    if not sched.arbitrating:
        return 0
    deadline = clock() + timeout_s
    ref_id = sched.ref.frame_id
    sent = 0
    while pending and clock() < deadline:
        msg = bus.recv(max(0.0, min(0.05, deadline - clock())))
        if msg is None or msg.arbitration_id != ref_id or msg.is_extended_id:
            continue
        start = msg.timestamp - frame_time_s(msg, sched.bitrate)
        for w in sched.arbitrating:
            t_open = start + w.offset_s
            t_close = start + w.end_s
            wait = t_open - clock()
            if wait > 0:
                time.sleep(wait)
            while pending and clock() + worst_frame_s(len(pending[0].data), bool(pending[0].is_extended_id),
                                                      sched.bitrate) <= t_close:
                bus.send(pending.pop(0), timeout=0.1)
                sent += 1
            if not pending:
                break
    return sent


# ======================================================================= entry point


class _PipeLogHandler(logging.Handler):
    """Log records go to the writer process (a write to a log file on a busy disk can block for
    milliseconds, and the loop must never wait for one)."""

    def __init__(self, writer: WriterProcess):
        super().__init__()
        self.writer = writer
        self.setFormatter(logging.Formatter(LOG_FORMAT))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.writer.log_line(self.format(record) + "\n")
        except Exception:  # noqa: BLE001 - logging must never raise into the loop
            self.handleError(record)


LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s: %(message)s"


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m rig.runtime", description="Run one node of the rig.")
    p.add_argument("--config", help="rig configuration (default: config/rig.toml)")
    p.add_argument("--name", help="rig name (default: $RIG_NAME or [rig].name)")
    p.add_argument("--node", required=True, help="node name ([nodes.NAME])")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--log-level", default=os.environ.get("RIG_LOG_LEVEL", "INFO"))
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rig.runtime --config PATH --name RIG --node NODE``: exit 0 on SIGINT/SIGTERM,
    2 with one ``error: ...`` line for a configuration, DBC or schedule error."""
    args = _parse(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO), stream=sys.stderr,
                        format=LOG_FORMAT)
    writer: WriterProcess | None = None
    from rig.config import load_config
    from rig.node import build_node
    from rig.paths import rig_name, run_dir
    from rig.secoc import load_or_create_key, next_freshness

    buses: dict[str, can.BusABC] = {}
    runner: RealTimeRunner | None = None
    # started under SCHED_FIFO (the supervisor's rt_priority): initialise at normal priority (the
    # imports, the DBC and the node's set-up take most of a second of CPU, which at a real-time
    # priority would hold up the running nodes on that CPU), then take the priority back to run
    rt_prio = _drop_realtime()
    try:
        cfg = load_config(args.config)
        rig = rig_name(args.name or os.environ.get("RIG_NAME") or cfg.rig.name)
        cfg = cfg.with_name(rig)
        if args.node not in cfg.nodes:
            raise UsageError(f"node {args.node!r}: not in [nodes] (expected one of {', '.join(sorted(cfg.nodes))})")
        nc = cfg.nodes[args.node]
        sched = build_schedule(cfg)
        rd = run_dir(rig, cfg.rig.run_root)
        key = load_or_create_key(rd)
        node = build_node(cfg, args.node)
        if nc.nice:
            try:
                os.nice(nc.nice)
            except OSError as exc:
                log.info("%s: nice %+d refused: %s", args.node, nc.nice, exc)
        set_timer_slack(1)
        writer = WriterProcess()
        t0 = time.time()
        tt = sched.bus if sched is not None and sched.bus in nc.buses else None
        shell = NodeShell(node, cfg, schedule=sched, key=key, freshness=lambda now: next_freshness(rd), t0=t0,
                          echo={tt: True} if tt else {}, realtime=True)
        import rig.bus as rigbus_layer

        def opener(b: str) -> can.BusABC:
            return rigbus_layer.open_bus(b, cfg.bus[b], rig=rig, receive_own_messages=(b == tt),
                                         can_filters=shell.filters(b))

        for b in nc.buses:
            buses[b] = opener(b)
        root = logging.getLogger()
        root.handlers[:] = [_PipeLogHandler(writer)]
        runner = RealTimeRunner(shell, buses, metrics_path=rd / "metrics" / f"{args.node}.json", opener=opener,
                                writer=writer)
        # everything built so far lives as long as the process: keep it out of the collector's
        # full passes (which would otherwise stall the loop for milliseconds)
        gc.collect()
        gc.freeze()
        runner.manual_gc()
        if rt_prio:
            set_realtime(rt_prio)
            runner.read_priority()
        rt = runner._rt_base > 0
        qos = ""
        if rt and cfg.supervisor.cpu_latency_us >= 0:
            qos_fd, why = request_cpu_latency(cfg.supervisor.cpu_latency_us)
            qos = f", CPU latency request {cfg.supervisor.cpu_latency_us} us" if qos_fd is not None else \
                f", no CPU latency request ({why})"
        signal.signal(signal.SIGTERM, runner.request_stop)
        signal.signal(signal.SIGINT, runner.request_stop)
        log.info("%s: running (node id %d, %g Hz, buses %s%s%s)", args.node, nc.node_id, nc.rate_hz,
                 ", ".join(nc.buses), f", scheduled on {tt}" if tt else "",
                 f", SCHED_FIFO {runner._rt_base}{qos}" if rt else "")
        runner.run(args.duration)
        dump = os.environ.get("RIG_RUNTIME_DUMP")
        if dump:
            runner.dump_samples(Path(dump) / f"{args.node}.samples.json")
        return 0
    except RigError as exc:
        print(f"error: {str(exc).replace(chr(10), ' ')}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    finally:
        if runner is not None:
            runner.close()
            buses = runner.buses
        for b in buses.values():
            try:
                b.shutdown()
            except Exception:  # best effort at exit
                pass
        if writer is not None:
            logging.getLogger().handlers[:] = [logging.StreamHandler(sys.stderr)]
            writer.close()


__all__ = ["ActiveFault", "NodeShell", "Out", "RUNTIME_FAULTS", "RealTimeRunner", "main", "request_cpu_latency",
           "send_in_arbitrating_window", "set_realtime", "set_timer_slack"]

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
