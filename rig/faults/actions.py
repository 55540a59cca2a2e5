"""How the supervisor's and the brokers' faults are applied and removed.

One small class per way of applying a fault (a room each, with the rig as :class:`RigState`):

=================== ============================================================================
:class:`StopNode`   ``stop``: SIGSTOP through the supervisor, SIGCONT to remove it
:class:`NodeBusOff` ``bus_off`` on a node: its controller on its bus forced bus-off
:class:`BrokerFault` ``drop``, ``corrupt``, ``delay``: a setting of the broker
:class:`ErrorFrames` ``error_frames``: error frames at a rate (sent on each :meth:`tick`)
:class:`BusOffAll`  ``bus_off`` on a bus: every controller, also those that attach later
=================== ============================================================================

``kill`` is one signal and is not held (the injector sends it itself). :func:`action_for` picks
the class for a request.

>>> from rig.faults.catalogue import FaultCatalogue, BUS_FAULTS, BUS_TARGETS
>>> req = FaultCatalogue(BUS_FAULTS, BUS_TARGETS).request("error_frames", "dcs", 100.0)
>>> act = action_for(req, "broker", bus="dcs", state=None)
>>> type(act).__name__, act.tick_s, act.frames_sent()
('ErrorFrames', 0.02, 0)
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any
from collections.abc import Callable

from rig.errors import BusError, UsageError
from rig.faults.catalogue import FaultRequest, fmt_number

log = logging.getLogger("rig.faults")

#: Error frames are sent at this period.
TICK_S = 0.02
#: A whole-bus bus-off looks for new clients at this period.
BUS_OFF_SWEEP_S = 0.25
#: The broker settings of the broker faults (``rigbus_control`` ``fault`` fields).
BROKER_FIELDS = {"drop": "drop_pct", "corrupt": "corrupt_pct", "delay": "delay_ms"}


class FaultAction:
    """Applies and removes one fault. ``tick_s`` > 0: :meth:`tick` is called at that period while
    the fault is applied."""

    tick_s = 0.0

    def apply(self) -> str:
        """Apply it; return what was done (one line)."""
        raise NotImplementedError

    def remove(self) -> None:
        """Remove it (quietly when there is nothing left to remove)."""

    def tick(self, now: float) -> None:
        """Keep it applied (``now``: ``time.monotonic()``)."""

    def frames_sent(self) -> int | None:
        """Error frames sent so far (None: not a fault that sends any)."""
        return None


class Once(FaultAction):
    """A delayed one-shot: ``fire()`` at the start, nothing to remove."""

    def __init__(self, fire: Callable[[], str]):
        self.fire = fire

    def apply(self) -> str:
        return self.fire()


class StopNode(FaultAction):
    def __init__(self, state: Any, node: str):
        self.state = state
        self.node = node

    def apply(self) -> str:
        r = self.state.signal(self.node, "STOP")
        return f"SIGSTOP sent to pid {r.get('pid')}"

    def remove(self) -> None:
        try:
            self.state.signal(self.node, "CONT")
        except UsageError as exc:  # it died meanwhile: nothing to continue
            log.info("stop on %s: SIGCONT not sent: %s", self.node, exc)


class NodeBusOff(FaultAction):
    def __init__(self, state: Any, node: str, bus: str | None):
        self.state = state
        self.node = node
        self.bus = bus
        self.pid: int | None = None

    def apply(self) -> str:
        pid = self.state.node_pid(self.node)
        if pid is None:
            raise UsageError(f"bus_off on {self.node}: {self.node} is not running")
        r = self.state.rigbus(self.bus, {"op": "bus_off", "target": pid, "on": True})
        self.pid = pid
        clients = ", ".join(map(str, r.get("clients", [])))
        return f"{self.node}'s controller on {self.bus} (pid {pid}, client {clients}) forced bus-off"

    def remove(self) -> None:
        if self.pid is None:
            return
        try:
            self.state.rigbus(self.bus, {"op": "bus_off", "target": self.pid, "on": False})
        except BusError as exc:  # the node restarted (new pid, not bus-off) or the broker is gone
            log.info("bus_off on %s: recovery not sent: %s", self.node, exc)


class BrokerFault(FaultAction):
    def __init__(self, state: Any, bus: str, name: str, value: float | None):
        self.state = state
        self.bus = bus
        self.name = name
        self.field = BROKER_FIELDS[name]
        self.value = value

    def apply(self) -> str:
        r = self.state.rigbus(self.bus, {"op": "fault", self.field: float(self.value)})
        got = (r.get("faults") or {}).get(self.field)
        return f"broker of {self.bus}: {self.field} = {'-' if got is None else fmt_number(got)}"

    def remove(self) -> None:
        try:
            self.state.rigbus(self.bus, {"op": "fault", self.field: 0.0})
        except BusError as exc:
            log.info("%s on %s: not removed: %s", self.name, self.bus, exc)


class ErrorFrames(FaultAction):
    tick_s = TICK_S

    def __init__(self, state: Any, bus: str, rate_hz: float):
        self.state = state
        self.bus = bus
        self.rate_hz = rate_hz
        self.owed = 0.0
        self.last_t: float | None = None
        self.sent = 0

    def apply(self) -> str:
        self.last_t = time.monotonic()
        return f"broker of {self.bus}: error frames at {fmt_number(self.rate_hz)}/s"

    def tick(self, now: float) -> None:
        last = self.last_t if self.last_t is not None else now
        self.owed += self.rate_hz * max(0.0, now - last)
        self.last_t = now
        n = int(self.owed)
        if n >= 1:
            n = min(n, 10000)
            self.state.rigbus(self.bus, {"op": "error_frames", "count": n})
            self.owed -= n
            self.sent += n

    def remove(self) -> None:
        self.last_t = None

    def frames_sent(self) -> int | None:
        return self.sent


class BusOffAll(FaultAction):
    tick_s = BUS_OFF_SWEEP_S

    def __init__(self, state: Any, bus: str):
        self.state = state
        self.bus = bus
        self.forced: set[int] = set()

    def sweep(self) -> int:
        """Force off every client not forced yet (but this process's); how many."""
        n = 0
        for c in self.state.rigbus(self.bus, {"op": "clients"}).get("clients") or []:
            if c.get("pid") == os.getpid() or c.get("bus_off") or c.get("id") in self.forced:
                continue
            try:
                self.state.rigbus(self.bus, {"op": "bus_off", "target": int(c["id"]), "on": True})
            except BusError:
                continue  # it left meanwhile
            self.forced.add(int(c["id"]))
            n += 1
        return n

    def apply(self) -> str:
        n = self.sweep()
        return f"broker of {self.bus}: {n} controller{'s' if n != 1 else ''} forced bus-off"

    def tick(self, now: float) -> None:
        self.sweep()

    def remove(self) -> None:
        for cid in sorted(self.forced):
            try:
                self.state.rigbus(self.bus, {"op": "bus_off", "target": cid, "on": False})
            except BusError:
                pass  # the client left
        self.forced.clear()


def action_for(req: FaultRequest, route: str, *, bus: str | None, state: Any) -> FaultAction:
    """The action of a supervisor or broker fault (``bus``: the route's bus)."""
    spec, t = req.fault, req.target
    name = spec.name
    if route == "supervisor":  # stop
        return StopNode(state, t.name)
    if t.kind == "node":  # bus_off of one node's controller
        return NodeBusOff(state, t.name, bus)
    if name in BROKER_FIELDS:
        return BrokerFault(state, t.name, name, req.value)
    if name == "error_frames":
        return ErrorFrames(state, t.name, float(req.value or 0.0))
    if name == "bus_off":  # the whole bus
        return BusOffAll(state, t.name)
    raise UsageError(f"{spec.name} on {t.name}: no way to apply it")  # pragma: no cover - catalogue is closed


def needs_holder(req: FaultRequest) -> bool:
    """Whether the injector keeps the fault's timing (a duration, an intermittent timing, error
    frames to send, a whole bus to keep off)."""
    if req.duration_ms or req.intermittent:
        return True
    return req.fault.name == "error_frames" or (req.fault.name == "bus_off" and req.target.kind == "bus")


__all__ = ["BROKER_FIELDS", "BUS_OFF_SWEEP_S", "BrokerFault", "BusOffAll", "ErrorFrames", "FaultAction",
           "NodeBusOff", "Once", "StopNode", "TICK_S", "action_for", "needs_holder"]
