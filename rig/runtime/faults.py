"""The node faults the runtime applies itself: ``silence``, ``babble`` and ``slot_slip``
(:data:`rig.faults.RUNTIME_FAULTS`; ``kill`` and ``stop`` are the supervisor's).

Their timing (start, duration, intermittent duty cycle) is the catalogue's one duty cycle,
:meth:`rig.faults.FaultRequest.in_effect`: an :class:`ActiveFault` holds its request.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from typing import Any

import can

from rig.errors import UsageError
from rig.faults import CATALOGUE, RUNTIME_FAULTS, FaultRequest, Target
from rig.runtime.frames import Out
from rig.runtime.metrics import ShellMetrics
from rig.schedule import worst_frame_s

log = logging.getLogger("rig.runtime")

#: Babble frames sent in one go at most.
BABBLE_BURST_MAX = 100
#: A babbling node wakes at most this often and sends the frames due since in one burst.
BABBLE_TICK_S = 1e-3
#: When the bus refuses a babble burst (its transmit queue is full), the babbler tries again this
#: many frame times later: the queue (64 frames in the broker's emulated controller, more in the
#: socket) keeps the bus flooded meanwhile.
BABBLE_BACKOFF_FRAMES = 16


@dataclass(frozen=True)
class ActiveFault:
    """A node fault in effect in the runtime: its checked request and when it started."""

    request: FaultRequest
    start: float

    @property
    def name(self) -> str:
        return self.request.fault.name

    @property
    def code(self) -> int:
        return self.request.fault.code

    @property
    def value(self) -> float | None:
        return self.request.value

    @property
    def value2(self) -> float | None:
        return self.request.value2

    @property
    def duration_s(self) -> float:
        return (self.request.duration_ms or 0.0) / 1000.0

    def active(self, t: float) -> bool:
        return self.request.in_effect(t, self.start)

    def expired(self, t: float) -> bool:
        d_ms = self.request.duration_ms
        return bool(d_ms) and t - self.start >= d_ms * 1e-3

    def as_dict(self, now: float) -> dict[str, Any]:
        r = self.request
        return {
            "name": self.name, "code": self.code, "source": "runtime", "since": self.start,
            "until": self.start + self.duration_s if self.duration_s else None, "active": self.active(now),
            "value": r.value, "value2": r.value2, "on_ms": r.on_ms, "off_ms": r.off_ms,
        }


class NodeFaults:
    """The runtime faults of one node, and the babbler they may make of it."""

    def __init__(self, name: str, node_id: int, metrics: ShellMetrics):
        self.name = name
        self.node_id = node_id
        self.metrics = metrics
        self.active: list[ActiveFault] = []
        #: when the babbler next wakes (None: no babble fault)
        self.babble_due: float | None = None
        #: when the babbler's next frame is due at its rate (it wakes later, per tick)
        self._babble_next: float | None = None
        self._babble_seq = 0
        self._babble_refused = False

    def __bool__(self) -> bool:
        return bool(self.active)

    # ----------------------------------------------------------------- insertion
    def inject(self, req: FaultRequest, ts: float) -> None:
        """A TEST_CMD inject: applied when it names this node and a runtime fault."""
        if req.target.kind != "node" or req.target.code != self.node_id or not self.node_id:
            return
        if req.fault.name not in RUNTIME_FAULTS:
            return
        self.active = [f for f in self.active if f.code != req.fault.code]
        f = ActiveFault(req, ts)
        self.active.append(f)
        log.warning("%s: node fault %s inserted (%s)", self.name, f.name, req.describe())
        if f.name == "babble":
            self._start_babble(ts)

    def clear(self, target_code: int, fault_code: int) -> None:
        if target_code == self.node_id and self.node_id:
            self.active = [f for f in self.active if f.code != fault_code]

    def clear_all(self) -> None:
        self.active = []

    def insert(self, name: str, *, now: float, value: float | None = None, value2: float | None = None,
               duration_s: float = 0.0) -> None:
        """Insert a runtime node fault directly (tests, the lockstep API), unchecked."""
        if name not in RUNTIME_FAULTS:
            raise UsageError(f"fault {name!r}: expected one of {', '.join(RUNTIME_FAULTS)}")
        spec = next(f for f in CATALOGUE.faults("node") if f.name == name)
        req = FaultRequest(spec, Target(self.name, self.node_id, "node"), value, value2,
                           duration_ms=duration_s * 1000.0)
        self.active = [f for f in self.active if f.name != name]
        self.active.append(ActiveFault(req, now))
        if name == "babble":
            self._start_babble(now)

    def _start_babble(self, t: float) -> None:
        self.babble_due = t
        self._babble_next = None

    # ----------------------------------------------------------------- queries
    def find(self, name: str, now: float) -> ActiveFault | None:
        for f in self.active:
            if f.name == name and f.active(now):
                return f
        return None

    def silenced(self, now: float) -> bool:
        return bool(self.active) and self.find("silence", now) is not None

    def slip_s(self, now: float) -> float:
        if not self.active:
            return 0.0
        f = self.find("slot_slip", now)
        return (f.value or 0.0) / 1000.0 if f is not None else 0.0

    def expire(self, now: float) -> None:
        self.active = [f for f in self.active if not f.expired(now)]

    def as_dicts(self, now: float) -> list[dict[str, Any]]:
        return [f.as_dict(now) for f in self.active]

    # ----------------------------------------------------------------- babble
    def refused(self) -> None:
        """The bus refused a babble frame (its transmit queue is full)."""
        self._babble_refused = True

    def babble(self, now: float, bus: str, bitrate: float, outs: list[Out]) -> None:
        """The babbler's wake-up at ``now``: the frames due since, in one burst, on ``bus``."""
        f = self.find("babble", now)
        if f is None:
            # not in effect now: look again at the next period (an intermittent fault comes back)
            if any(x.name == "babble" and not x.expired(now) for x in self.active):
                self.babble_due = now + 0.001
                self._babble_next = None
            else:
                self.babble_due = None
            return
        rate = f.value if f.value and f.value > 0 else 1000.0
        period = 1.0 / rate
        due = self._babble_next if self._babble_next is not None else now
        if self.silenced(now):  # silence wins: nothing at all goes out
            self.babble_due = self._babble_next = max(due, now) + period
            return
        if self._babble_refused:
            # the last burst found the transmit queue full: the queue keeps the bus busy for a
            # while (a babbling controller floods the bus, not the CPU); refill it later
            self._babble_refused = False
            self.metrics.count("babble_backoffs")
            self.babble_due = self._babble_next = now + BABBLE_BACKOFF_FRAMES * worst_frame_s(8, False, bitrate)
            return
        cid = int(f.value2 or 0) & 0x7FF
        n = 0
        while due <= now and n < BABBLE_BURST_MAX:
            self._babble_seq += 1
            msg = can.Message(arbitration_id=cid, is_extended_id=False, data=struct.pack("<Q", self._babble_seq),
                              timestamp=now)
            outs.append(Out(bus, msg, None, "babble"))
            self.metrics.count("babble_frames")
            due += period
            n += 1
            if self._babble_refused:  # (sent one by one) the queue is full: the rest would be refused too
                break
        if due <= now:  # too far behind: do not try to catch up
            due = now + period
        # the frames due in the next tick go out together (one send, one wake-up)
        self._babble_next = due
        self.babble_due = max(due, now + BABBLE_TICK_S)
