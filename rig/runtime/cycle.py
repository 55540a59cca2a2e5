"""Cycle synchronisation on the scheduled bus: following REF, the time masters, membership.

- **Cycle alignment.** Each REF opens a basic cycle at its start on the bus (receive timestamp
  minus the frame's own length). The first REF after start or after a lost one only
  synchronises (TTCAN's integration): that cycle's slots are not armed.
- **Time masters.** The current master sends REF (cycle count, master id, gap flag, membership)
  on its own absolute deadlines. A potential master of rank ``r`` that hears no REF for
  ``basic cycle + watch_us + r * takeover_step_us`` takes over (GAP = 1). A returning
  higher-priority master listens for a full cycle, then sends its REF at the start of the free
  tail after the last window (that cycle ends early, GAP = 1); the backup yields when it hears a
  REF of higher priority. The master follows its own REF's echo (its start on the bus).
- **Membership.** A potential master records which owners were heard inside their windows; the
  master publishes one bit per node id for the previous cycle.

:class:`CycleSync` tells the shell through its hooks: ``on_open(start, cc, arm)`` when a cycle
opens, ``on_shift(shift_s)`` when the master's echo moves it, ``on_timing()`` when its next
event moved; it asks ``silenced(now)`` before it sends.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any
from collections.abc import Callable, Mapping

import can

from rig.errors import DbcError
from rig.runtime.frames import BusState, Out
from rig.runtime.metrics import Limiter, ShellMetrics
from rig.schedule import Schedule, frame_time_s

log = logging.getLogger("rig.runtime")


@dataclass(frozen=True, slots=True)
class RefContent:
    """What a REF sent now would carry."""

    cycle_count: int
    membership: int
    counter: int | None


@dataclass(frozen=True, slots=True)
class RefFrame:
    """An encoded REF and its content."""

    msg: can.Message
    content: RefContent


@dataclass(frozen=True, slots=True)
class PreparedRef:
    """The REF planned at ``t``, encoded ahead of its send."""

    t: float
    frame: RefFrame


class CycleSync:
    """The REF side of one node on the scheduled bus (time as an input)."""

    def __init__(self, name: str, node_id: int, sched: Schedule, rank: int | None, bus: BusState, *,
                 t0: float, metrics: ShellMetrics, limit: Limiter, silenced: Callable[[float], bool],
                 on_open: Callable[[float, int, bool], None], on_shift: Callable[[float], None],
                 on_timing: Callable[[], None]):
        self.name = name
        self.node_id = node_id
        self.sched = sched
        self.rank = rank
        self.potential_master = rank is not None
        self.bus = bus
        self.t0 = t0
        self.metrics = metrics
        self.limit = limit
        self._silenced = silenced
        self._on_open = on_open
        self._on_shift = on_shift
        self._on_timing = on_timing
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
        self._prepared_ref: PreparedRef | None = None
        self.ref_due: float | None = None
        self.handover_due: float | None = None
        self._lower_refs = 0
        self._lower_id: int | None = None
        self.watch_due: float | None = (t0 + sched.takeover_s(rank)) if self.potential_master else None
        self._heard_now: set[int] = set()
        self.heard_bits = 0
        #: per basic cycle of the matrix: node ids of the owners with a slot in it
        self._owners_in: list[tuple[int, ...]] = [
            tuple(sched.node_ids[o] for o in sched.owners() if any(w.slots_in(c) for w in sched.windows_of_node(o)))
            for c in range(sched.cycles)]

    # ----------------------------------------------------------------- queries
    @property
    def awaiting_own_ref(self) -> bool:
        """The time master has sent this cycle's REF and not yet seen it on the bus."""
        return self.is_master and self._ref_open_own is not None and self.bus.echo

    def expected_ref_s(self) -> float | None:
        """When the next REF is due on the bus (None: not synchronised, it may come any time)."""
        if not self.synced or self.cycle_start is None:
            return None
        if self.is_master and self.ref_due is not None:
            return self.ref_due
        return self.cycle_start + self.sched.cycle_s

    def next_ref_action(self) -> float | None:
        """When this node next sends a REF (as master, or to take the role back)."""
        t = self.ref_due
        if self.handover_due is not None and (t is None or self.handover_due < t):
            t = self.handover_due
        return t

    def membership(self) -> dict[str, bool]:
        """The membership vector of the last REF, by node name (nodes with a node id)."""
        ids = self.sched.node_ids
        return {n: bool(self.membership_bits >> i & 1) for n, i in sorted(ids.items(), key=lambda x: x[1])}

    def master_name(self) -> str | None:
        if self.is_master:
            return self.name
        if self.master_id is not None and self.synced:
            return self.sched.master_by_id(self.master_id)
        return None

    # ----------------------------------------------------------------- receive side
    def heard(self, name: str, start: float, dur: float) -> None:
        """A frame of an exclusive window was on the bus from ``start`` for ``dur`` seconds."""
        if self.cycle_start is None:
            return
        w = self.sched.window_of[name]
        if w.contains(start - self.cycle_start, dur):
            self._heard_now.add(self.sched.node_ids[w.owner])

    def heard_self(self) -> None:
        """This node's own slot went out."""
        self._heard_now.add(self.node_id)

    def own_echo(self, payload: bytes, start: float) -> None:
        """Our REF with ``payload`` came back, on the bus from ``start``."""
        if self.is_master and self._ref_open_own == payload:
            self._refine_cycle(start)

    def _refine_cycle(self, start: float) -> None:
        """Our own REF came back: its start on the bus is the cycle start (shift what is pending)."""
        self._ref_open_own = None
        self._on_timing()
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
            self.metrics.ref_jitter.add(start, abs((start - prev) - self.sched.cycle_s))
        self._own_ref_start = start
        self.cycle_start = start
        self._on_shift(shift)

    def on_ref(self, ts: float, msg: can.Message, sig: Mapping[str, float], status: str) -> None:
        s = self.sched
        if status not in ("ok", "counter"):
            self.metrics.count("bad_refs")
            return
        try:
            mid = int(sig["MASTER_ID"])
            cc = int(sig["CYCLE_COUNT"]) % s.cycles
            gap = bool(int(sig.get("GAP", 0)))
            mem = int(sig.get("MEMBERSHIP", 0))
            counter = int(sig["COUNTER"]) if "COUNTER" in sig else None
        except (KeyError, TypeError, ValueError):
            self.metrics.count("bad_refs")
            return
        start = ts - frame_time_s(msg, self.bus.bitrate, self.bus.data_bitrate)
        other = s.master_by_id(mid)
        if other is None:
            self.metrics.count("foreign_refs")
            self.limit("foreign_ref", ts, "%s: REF from node id %d, which is not a time master", self.name, mid)
            return
        r_other = s.rank(other)
        if mid == self.node_id:
            # our own REF without a matching echo entry (a restarted process): nothing to follow
            return
        if self.is_master:
            if r_other < self.rank:
                self._yield()
            else:
                self.metrics.count("dual_master_refs")
                self.limit("dual", ts, "%s: REF of lower-priority master %s ignored (we are master)", self.name, other)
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
        self._on_timing()
        self.is_master = False
        self.ref_due = None
        self.handover_due = None
        self.metrics.count("yields")
        log.info("%s: yields the time master role", self.name)

    # ----------------------------------------------------------------- cycles
    def _membership_now(self) -> int:
        """The membership vector of the cycle that is ending (no side effect)."""
        bits = self.heard_bits
        if self.cycle_start is not None and self._owners_in:
            heard = self._heard_now
            for nid in self._owners_in[self.cycle_count % len(self._owners_in)]:
                bits = bits | (1 << nid) if nid in heard else bits & ~(1 << nid)
        return bits

    def _close_membership(self) -> int:
        """Close the membership record of the cycle that ends now; return the vector."""
        self.heard_bits = bits = self._membership_now()
        if self._heard_now:
            self._heard_now = set()
        return bits

    def _new_cycle(self, start: float, cc: int, master_id: int, gap: bool, mem: int, *, close: bool = True) -> None:
        s = self.sched
        if close:
            self._close_membership()
        if self.cycle_start is not None and not gap and master_id == self.master_id \
                and cc == (self.cycle_count + 1) % s.cycles and master_id != self.node_id:
            # (our own REF: measured on its echo, where its start on the bus is known)
            self.metrics.ref_jitter.add(start, abs((start - self.cycle_start) - s.cycle_s))
        self.cycle_start = start
        self.cycle_count = cc
        self.master_id = master_id
        if self.metrics.marks.on:
            self.metrics.marks.mark("ref", start=start, cc=cc, master=master_id)
        self.membership_bits = mem
        self.cycles_seen += 1
        self.synced = True
        arm = not (self.integrating and master_id != self.node_id)  # integration: follow, send from the next
        self.integrating = False
        if self.is_master:
            self.watch_due = None
        elif self.potential_master:
            self.watch_due = start + s.takeover_s(self.rank)
        else:
            self.watch_due = start + s.cycle_s + s.watch_s
        self._on_open(start, cc, arm)

    # ----------------------------------------------------------------- REF out
    def ref_action(self, now: float, outs: list[Out]) -> None:
        """A REF of ours is due at ``now``: the master's next one, or the handover."""
        s = self.sched
        if self.handover_due is not None and (self.ref_due is None or self.handover_due <= self.ref_due):
            self._handover(now, outs)
            return
        planned = self.ref_due
        self.ref_due = planned + s.cycle_s
        gap = False
        if now - self.ref_due >= 0:  # missed whole cycles: skip ahead, and say so in GAP
            self.metrics.count("overruns")
            self.ref_due = now + s.cycle_s
            gap = True
        if self._silenced(now):
            return
        if now - planned > s.ref_window.tx_enable_s:
            self.metrics.count("late_refs")
        self._send_ref(now, planned, gap=gap, outs=outs)

    def _handover(self, now: float, outs: list[Out]) -> None:
        s = self.sched
        planned = self.handover_due
        self.handover_due = None
        if self._silenced(now) or self.is_master:
            return
        if now - planned > s.ref_window.tx_enable_s:
            # woken too late: the backup's next REF may be on its way; try in the next cycle
            self.metrics.count("late_handovers")
            return
        self.is_master = True
        self.metrics.count("takeovers")
        log.info("%s: takes the time master role back (handover)", self.name)
        self._send_ref(now, planned, gap=True, outs=outs)
        self.ref_due = planned + s.cycle_s

    def begin(self, now: float) -> None:
        """Listening starts at ``now``: a potential master waits its full takeover time from here."""
        self.t0 = now
        if self.potential_master and not self.is_master:
            self.watch_due = now + self.sched.takeover_s(self.rank)

    def watch(self, now: float, outs: list[Out]) -> None:
        """The watch trigger: no REF came in time."""
        s = self.sched
        self.watch_due = None
        if self.potential_master and not self.is_master:
            if self._silenced(now):
                self.watch_due = now + s.cycle_s
                return
            self.metrics.count("ref_missing")
            self.is_master = True
            self.metrics.count("takeovers")
            log.warning("%s: no REF for %.1f ms: takes over as time master", self.name,
                        (now - (self.cycle_start if self.cycle_start is not None else self.t0)) * 1e3)
            self._send_ref(now, now, gap=True, outs=outs)
            self.ref_due = now + s.cycle_s
            return
        if not self.is_master:
            self.metrics.count("ref_missing")
            self.synced = False
            self.integrating = True
            self.limit("ref_missing", now, "%s: REF missing (watch trigger)", self.name)

    def _ref_content(self, now: float, gap: bool) -> RefContent:
        """What a REF sent at ``now`` would carry (no side effect)."""
        s = self.sched
        if self.cycle_start is None:
            cc = 0
        else:
            n = max(1, round((now - self.cycle_start) / s.cycle_s))
            cc = (self.cycle_count + (1 if not gap else n)) % s.cycles
        enc = self.bus.encoder(s.ref.name)
        counter = None
        if enc.has_counter:
            counter = ((self._ref_counter + 1) if self._ref_counter is not None else 0) % enc.counter_mod
        return RefContent(cc, self._membership_now(), counter)

    def _ref_frame(self, now: float, gap: bool) -> RefFrame | None:
        content = self._ref_content(now, gap)
        sig = {"CYCLE_COUNT": content.cycle_count, "MASTER_ID": self.node_id, "GAP": 1 if gap else 0,
               "MEMBERSHIP": content.membership}
        kw: dict[str, Any] = {"timestamp": now}
        if content.counter is not None:
            kw["counter"] = content.counter
        try:
            return RefFrame(self.bus.encoder(self.sched.ref.name).encode(sig, **kw), content)
        except DbcError as exc:
            self.metrics.count("tx_errors")
            self.limit("ref", now, "%s: cannot encode REF: %s", self.name, exc)
            return None

    def prepare(self, t: float) -> bool:
        """Encode the REF due at ``t`` ahead of time; False when no REF of ours is due then."""
        if self.ref_due is not None and self.ref_due == t and self.is_master:
            prep = self._prepared_ref
            if prep is not None and prep.t == t:
                return True  # encoded already (before the sleep); its content is checked at the send
            built = self._ref_frame(t, False)
            self._prepared_ref = PreparedRef(t, built) if built is not None else None
            return True
        return False

    def _send_ref(self, now: float, planned: float, *, gap: bool, outs: list[Out]) -> None:
        prep = self._prepared_ref
        self._prepared_ref = None
        built = None
        if prep is not None and prep.t == planned and not gap:
            if self._ref_content(now, gap) == prep.frame.content:
                built = prep.frame
        if built is None:
            built = self._ref_frame(now, gap)
            if built is None:
                return
        msg, c = built.msg, built.content
        self._ref_counter = c.counter
        self.metrics.count("ref_sent")
        outs.append(Out(self.bus.name, msg, planned, "ref", self.sched.ref_window))
        self._close_membership()
        self._new_cycle(now, c.cycle_count, self.node_id, gap, c.membership, close=False)
        self._ref_open_own = bytes(msg.data)
