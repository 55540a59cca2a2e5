"""Live fault injection into a running rig: the facade behind ``rig fault`` and the scenario runner.

:class:`LiveInjector` takes a checked :class:`rig.faults.FaultRequest` and puts it where the
fault is applied (the route: :class:`rig.faults.route.Router`):

============================== ===================================================================
fault (owner / name)           how it is applied
============================== ===================================================================
plant faults                   authenticated TEST_CMD frames (PARAM frames, then INJECT) on the
                               plant's bus; the plant applies them, with their duration and
                               intermittent timing, and reports them in its fault-status frame
                               (the profile's :class:`rig.profile.FaultStatus`) and in its
                               metrics file
silence, babble, slot_slip     TEST_CMD frames on the scheduled bus with TARGET = the node's id,
                               sent in an arbitrating window; the node's runtime applies them and
                               lists them in its metrics file (``faults``)
kill                           SIGKILL through the supervisor (a node death: the supervisor
                               restarts it as configured)
stop                           SIGSTOP through the supervisor (the watchdog and the restart logic
                               leave it alone); clearing it sends SIGCONT
drop, corrupt, delay,          the embedded bus's broker (:func:`rig.bus.rigbus_control`);
error_frames, bus_off          refused on SocketCAN and UDP buses (not available there)
============================== ===================================================================

Every injection and clearance that is not itself a TEST_CMD frame (kill, stop, bus faults) is
announced as one: a TEST_CMD INJECT (with its PARAM frames) or CLEAR with the fault's FAULT and
TARGET codes on the scheduled bus, so that every recorder on the bus stamps it (a ``#`` comment in
``.log`` files). The receivers ignore it: the plant decodes TEST_CMD for the ``plant`` owner
only, and a node's runtime applies only its own runtime faults on its own node id. An
announcement of a bus fault goes out before the fault is applied and the clearance after it is
removed, so that a dropping or bus-off bus does not swallow them.

Timing. Frame-carried faults keep their own time at their target. Supervisor and broker faults
with a duration or an intermittent timing are *held* (:mod:`rig.faults.held`) while the injector
lives; :meth:`LiveInjector.close` ends those still held. ``at_s`` delays an injection. They are
listed in ``RUN_DIR/faults-live.json`` (:mod:`rig.faults.registry`).

The rooms behind the facade: :class:`~rig.faults.route.Router` (where),
:class:`~rig.faults.sender.TestCmdSender` (frames), :class:`~rig.faults.state.RigState`
(supervisor, metrics, brokers), :mod:`rig.faults.actions` (supervisor and broker faults),
:class:`~rig.faults.held.HeldFaults` (timing), :mod:`rig.faults.report` (what is in force,
read-back).

Examples
--------
::

    inj = LiveInjector(cfg, "default")
    req = cat.request("silence", "daq1", duration_ms=500)
    inj.inject(req)                                  # 'silence on daq1: ...: sent to daq1 on dcs (2 TEST_CMD frames)'
    inj.confirm_inject(req)                          # Confirmation(ok=True, text='daq1 lists it in its metrics ...')
    inj.inject(cat.request("drop", "dcs", 5.0, duration_ms=2000))   # held for 2 s
    inj.clear_all()
    inj.close()
"""

from __future__ import annotations

import logging
import math
import os
import time
from typing import Any

from rig import paths
from rig.errors import BusError, RigError, UsageError
from rig.faults.actions import TICK_S, FaultAction, Once, action_for, needs_holder
from rig.faults.catalogue import FaultCatalogue, FaultRejected, FaultRequest, FaultSpec, Target, catalogue_for_config
from rig.faults.held import Held, HeldFaults, HeldState
from rig.faults.registry import Registry, fault_key
from rig.faults.report import CONFIRM_TIMEOUT_S, ActiveFaults, Before, Confirmation, Confirmer, SendLog
from rig.faults.route import Route, Router
from rig.faults.sender import TestCmdSender
from rig.faults.state import RigState
from rig.faults.testcmd import encode_clear, encode_clear_all, encode_request

log = logging.getLogger("rig.inject")


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.6g}"


def _announced(bus: str | None) -> str:
    return f"; announced on {bus}" if bus else ""


class LiveInjector:
    """Injects and clears faults in a running rig.

    Parameters
    ----------
    cfg : RigConfig
        The rig's configuration (the one its processes loaded: for ``rig up --bus``, the
        generated ``RUN_DIR/rig.toml``).
    rig : str, optional
        Rig name (default ``$RIG_NAME``, else ``[rig].name``).
    announce : bool
        Announce kill, stop and bus faults as TEST_CMD frames on the scheduled bus.
    read_back : bool
        Prepare the read-back of :meth:`confirm_inject` (wait for the plant's current fault
        status before a plant fault is sent, up to 0.25 s). Off for callers that need the
        injection on time (the scenario runner); confirmation then relies on the metrics files.
    profile : rig.profile.Profile, optional
        Default: the installed one.
    """

    def __init__(self, cfg: Any, rig: str | None = None, *, announce: bool = True, read_back: bool = False,
                 profile: Any = None):
        if profile is None:
            from rig import profile as profiles

            profile = profiles.load()
        self.cfg = cfg
        self.rig = paths.rig_name(rig or os.environ.get("RIG_NAME") or cfg.rig.name)
        self.run_dir = paths.run_dir(self.rig, cfg.rig.run_root, create=False)
        self.catalogue: FaultCatalogue = catalogue_for_config(cfg, profile)
        self.state = RigState(cfg, self.rig, self.run_dir)
        self.control = self.state.control
        self.registry = Registry(self.run_dir)
        self.announce_enabled = announce
        try:
            from rig.schedule import build_schedule

            self.sched = build_schedule(cfg)
        except RigError:
            self.sched = None
        self.sender = TestCmdSender(self.state, self.sched, profile.fault_status)
        self.router = Router(cfg, self.sender.has_test_cmd, self.sched.bus if self.sched is not None else None, profile)
        self.errors: list[str] = []
        self.held = HeldFaults(self.registry, self, self.errors)
        self.sent = SendLog()
        self.faults_in_force = ActiveFaults(self.state, self.router, self.registry, self.catalogue, self.sender)
        self.confirmer = Confirmer(self.state, self.router, self.sender, self.registry, self.faults_in_force,
                                   self.sent, self.held, profile.fault_status, read_back=read_back)
        self._closed = False

    # ================================================================= topology
    def plant_node(self) -> str | None:
        """The node that runs the plant."""
        return self.router.plant_node()

    def harness_bus(self) -> str | None:
        """The bus the plant listens to for TEST_CMD."""
        return self.router.plant_bus()

    def node_bus(self, node: str) -> str | None:
        """The bus on which ``node`` takes its TEST_CMD frames (the scheduled bus first)."""
        return self.router.node_bus(node)

    def node_controller_bus(self, node: str) -> str | None:
        """The bus whose controller a node-level ``bus_off`` forces off (the scheduled bus first)."""
        return self.router.node_controller_bus(node)

    def announce_bus(self) -> str | None:
        """Where announcements go: the scheduled bus, else any reachable bus with TEST_CMD."""
        order = []
        if self.sched is not None and self.sched.bus in self.cfg.bus:
            order.append(self.sched.bus)
        order += [b for b in self.cfg.bus if b not in order]
        for b in order:
            if self.sender.has_test_cmd(b) and self.state.reachable(b):
                return b
        return None

    def backend(self, bus: str) -> str:
        return self.state.backend(bus)

    def check(self, req: FaultRequest) -> str:
        """Raise :class:`UsageError` if the rig cannot apply ``req``; return its route."""
        return self.router.check(req, self.state.backend).path

    # ================================================================= frames
    def send_test_cmd(self, bus: str, frames: list[dict[str, int]]) -> int:
        """Send TEST_CMD frames (signed now) on ``bus``; in arbitrating windows on the scheduled bus."""
        return self.sender.send(bus, frames)

    def announce(self, frames: list[dict[str, int]]) -> str | None:
        """Send an announcement (TEST_CMD frames) on :meth:`announce_bus`; its bus, or None."""
        if not self.announce_enabled:
            return None
        bus = self.announce_bus()
        if bus is None:
            return None
        try:
            self.sender.send(bus, frames)
        except RigError as exc:
            self.errors.append(f"announcement not sent: {exc}")
            log.warning("announcement not sent: %s", exc)
            return None
        return bus

    # ================================================================= rig state
    def node_pid(self, node: str) -> int | None:
        return self.state.node_pid(node)

    def metrics(self, node: str) -> dict[str, Any] | None:
        """The node's metrics file (``RUN_DIR/metrics/NODE.json``), or None."""
        return self.state.metrics(node)

    # ================================================================= inject
    def inject(self, req: FaultRequest, *, at_s: float | None = None) -> str:
        """Inject ``req`` now (or in ``at_s`` seconds); return a one-line description.

        Raises :class:`UsageError` when the rig cannot apply it, :class:`rig.supervisor.NotUp`
        when the rig is not up, :class:`BusError` when a bus or broker refuses.
        """
        route = self.router.check(req, self.state.backend)
        if at_s is not None:
            if not math.isfinite(at_s) or at_s < 0:
                raise UsageError(f"{req.describe()}: at: expected a delay >= 0 s, got {at_s}")
            if at_s > 0:
                return self._schedule(req, route, at_s)
        if route.by_frame:
            return self._inject_frames(req, route)
        if req.fault.name == "kill":
            return self._kill(req)
        held = self._make_held(req, route, time.monotonic())
        if held is None:
            return self._apply_permanent(req, route)
        return self._start_held(held)

    def _schedule(self, req: FaultRequest, route: Route, at_s: float) -> str:
        """An injection ``at_s`` from now, done by the background thread."""
        key = fault_key(req.fault, req.target)
        t0 = time.monotonic() + at_s
        if route.by_frame:
            h = Held(key, req, t0, None, Once(lambda: self._inject_frames(req, route)), once=True)
        elif req.fault.name == "kill":
            h = Held(key, req, t0, None, Once(lambda: self._kill(req)), once=True)
        else:
            h = self._make_held(req, route, t0)
            if h is None:  # a permanent fault, applied late
                h = Held(key, req, t0, None, Once(lambda: self._apply_permanent(req, route)), once=True)
        self.held.replace(key)
        self.held.add(h)
        return f"{req.describe()}: in {at_s:g} s"

    def _inject_frames(self, req: FaultRequest, route: Route) -> str:
        key = fault_key(req.fault, req.target)
        who = "the plant" if route.path == "plant" else req.target.name
        self.sent.set_before(key, self.confirmer.snapshot(route.node, route.bus))
        frames = encode_request(req)
        t = time.time()
        self.sender.send(route.bus, frames)
        self.sent.sent(key, t)
        return f"{req.describe()}: sent to {who} on {route.bus} ({len(frames)} TEST_CMD frame{'s' if len(frames) > 1 else ''})"

    def _kill(self, req: FaultRequest) -> str:
        node = req.target.name
        key = fault_key(req.fault, req.target)
        r = self.state.signal(node, "KILL")
        self.sent.sent(key)
        self.sent.set_before(key, Before(time.time(), pid=r.get("pid")))
        bus = self.announce(encode_request(req))
        restart = getattr(self.cfg.nodes.get(node), "restart", True)
        tail = "the supervisor restarts it" if restart else "restart = false: it stays down"
        return f"kill on {node}: SIGKILL sent to pid {r.get('pid')} ({tail}){_announced(bus)}"

    # ----------------------------------------------------------------- supervisor / broker
    def _action(self, req: FaultRequest, route: Route) -> FaultAction:
        return action_for(req, route.path, bus=route.bus, state=self.state)

    def _make_held(self, req: FaultRequest, route: Route, t_start: float) -> Held | None:
        if not needs_holder(req):
            return None
        action = self._action(req, route)
        t_end = t_start + req.duration_ms / 1000.0 if req.duration_ms else None
        return Held(fault_key(req.fault, req.target), req, t_start, t_end, action, action.tick_s or TICK_S)

    def _entry(self, req: FaultRequest, route: str, detail: str, *, held: bool) -> dict[str, Any]:
        now = time.time()
        e = req.as_dict()
        e.update(owner=req.fault.owner, route=route, since=now, detail=detail,
                 until=(now + req.duration_ms / 1000.0) if req.duration_ms else None,
                 pid=os.getpid() if held else None, supervisor_pid=self.state.supervisor_pid())
        if req.target.kind == "node":
            try:
                e["node_pid"] = self.state.node_pid(req.target.name)
            except RigError:
                e["node_pid"] = None
        return e

    def _apply_permanent(self, req: FaultRequest, route: Route) -> str:
        """A supervisor or broker fault that stays until cleared, applied now."""
        key = fault_key(req.fault, req.target)
        self.held.replace(key)
        action = self._action(req, route)
        if route.path == "broker":
            bus = self.announce(encode_request(req))
            try:
                detail = action.apply()
            except BaseException:
                if bus:  # close the stamp of a fault that did not happen
                    self.announce([encode_clear(req.fault, req.target)])
                raise
        else:
            detail = action.apply()
            bus = self.announce(encode_request(req))
        self.sent.sent(key)
        self.registry.put(key, self._entry(req, route.path, detail, held=False))
        return f"{req.describe()}: {detail}{_announced(bus)}"

    def _start_held(self, h: Held) -> str:
        """Apply a held fault for the first time here (errors reach the caller), then hand it over."""
        req = h.req
        self.held.replace(h.key)
        bus = self.begin(h)
        self.held.add(h)
        timing = []
        if req.duration_ms:
            timing.append(f"for {_fmt(req.duration_ms / 1000.0)} s")
        if req.intermittent:
            timing.append(f"intermittent {_fmt(req.on_ms)}/{_fmt(req.off_ms)} ms")
        held = f"held by this process ({', '.join(timing)})" if timing else "held by this process"
        return f"{req.describe()}: {h.detail}; {held}{_announced(bus)}"

    # ----------------------------------------------------------------- hooks of the held faults
    def begin(self, h: Held) -> str | None:
        """The first application of a held fault: announced (a broker fault before it is applied),
        applied, listed in the registry. Returns the announcement's bus."""
        from rig.faults.held import REGISTRY_CHECK_S

        req = h.req
        route = req.fault.route
        bus = None
        if route == "broker":
            bus = self.announce(encode_request(req))
        h.detail = h.action.apply()
        h.applied = True
        h.started = True
        now = time.monotonic()
        h.next_tick = now + h.tick_s
        h.next_check = now + REGISTRY_CHECK_S
        if route != "broker":
            bus = self.announce(encode_request(req))
        h.announced = True
        self.sent.sent(h.key)
        self.registry.put(h.key, self._entry(req, route, h.detail, held=True))
        return bus

    def announce_clear(self, h: Held) -> str | None:
        """Announce the end of a held fault."""
        return self.announce([encode_clear(h.req.fault, h.req.target)])

    # ----------------------------------------------------------------- held faults
    def holding(self, spec: FaultSpec | None = None, target: Target | None = None) -> list[Held]:
        """The faults held by this injector now (optionally one)."""
        return self.held.holding(spec, target)

    def held_state(self, spec: FaultSpec, target: Target) -> HeldState | None:
        """What the held fault ``spec`` on ``target`` is doing now (None when it is not held)."""
        hs = self.held.holding(spec, target)
        return hs[0].state() if hs else None

    def wait_held(self, spec: FaultSpec, target: Target, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a held fault to end; True when it has."""
        return self.held.wait(fault_key(spec, target), timeout_s)

    # ================================================================= clear
    def _resolve(self, spec: FaultSpec | str | int, target: Target | str | int) -> tuple[FaultSpec, Target]:
        t = target if isinstance(target, Target) else self.catalogue.target(target)
        s = spec if isinstance(spec, FaultSpec) else self.catalogue.fault(spec, t)
        if not s.applies_to(t):
            raise FaultRejected("wrong_target", f"{s.name} does not apply to {t.name} ({t.kind})")
        return s, t

    def clear(self, spec: FaultSpec | str, target: Target | str) -> str:
        """Clear one fault on one target; return a one-line description."""
        spec, target = self._resolve(spec, target)
        req = FaultRequest(spec, target)
        route = self.router.check(req, self.state.backend)
        key = fault_key(spec, target)
        if spec.name == "kill":
            raise UsageError(f"kill on {target.name}: a one-shot fault, nothing to clear")
        if route.by_frame:
            return self._clear_by_frame(spec, target, route)
        cancelled = self.held.cancel(key)
        if cancelled is not None:
            if cancelled.pending:
                return f"{spec.name} on {target.name}: pending injection cancelled"
            self.sent.sent(key)
            return f"{spec.name} on {target.name}: cleared{_announced(cancelled.bus)}"
        entry = self.registry.pop(key)
        if spec.name == "bus_off" and target.kind == "bus":
            self._recover_all(target.name)
        elif spec.name == "bus_off":
            self._recover_node(target.name, entry)
        else:
            self._action(req, route).remove()
        self.sent.sent(key)
        bus = self.announce([encode_clear(spec, target)])
        held_by = ""
        if entry and entry.get("pid") not in (None, os.getpid()):
            held_by = f" (it was held by pid {entry['pid']}, which lets go)"
        return f"{spec.name} on {target.name}: cleared{held_by}{_announced(bus)}"

    def _clear_by_frame(self, spec: FaultSpec, target: Target, route: Route) -> str:
        key = fault_key(spec, target)
        self.held.cancel_pending(key)  # a delayed injection not sent yet
        self.sent.set_before(key, self.confirmer.snapshot(route.node, route.bus))
        t = time.time()
        self.sender.send(route.bus, [encode_clear(spec, target)])
        self.sent.sent(key, t)
        who = "the plant" if route.path == "plant" else target.name
        return f"{spec.name} on {target.name}: clear sent to {who} on {route.bus}"

    def _recover_all(self, bus: str) -> int:
        """Bring every bus-off client of ``bus`` back; returns how many."""
        n = 0
        try:
            clients = self.state.rigbus(bus, {"op": "clients"}).get("clients") or []
        except BusError:
            return 0
        for c in clients:
            if c.get("bus_off"):
                try:
                    self.state.rigbus(bus, {"op": "bus_off", "target": int(c["id"]), "on": False})
                    n += 1
                except BusError:
                    pass
        return n

    def _recover_node(self, node: str, entry: dict | None) -> None:
        bus = self.router.node_controller_bus(node)
        pids = {p for p in ((entry or {}).get("node_pid"), self.state.node_pid(node)) if isinstance(p, int)}
        try:
            clients = self.state.rigbus(bus, {"op": "clients"}).get("clients") or []
        except BusError:
            return
        for c in clients:
            if c.get("bus_off") and c.get("pid") in pids:
                try:
                    self.state.rigbus(bus, {"op": "bus_off", "target": int(c["id"]), "on": False})
                except BusError:
                    pass

    def clear_all(self) -> str:
        """Clear every fault: held ones, the brokers', stopped nodes, the plant's and the nodes'."""
        self.held.cancel_all()
        entries = self.registry.pop_all()
        # the brokers' faults first, so that the clear-all frames are not dropped
        parts = self._clear_brokers()
        resumed = self._resume_stopped(entries)
        if resumed:
            parts.append(f"resumed {', '.join(resumed)}")
        sent = []
        t = time.time()
        plant_bus = self.router.plant_bus()
        for bus in self.router.clear_all_buses():
            if not self.state.reachable(bus):
                continue
            if bus == plant_bus:
                self.sent.set_before("*", self.confirmer.snapshot(self.router.plant_node(), bus))
            self.sender.send(bus, [encode_clear_all()])
            sent.append(bus)
        self.sent.sent("*", t)
        if sent:
            parts.append(f"TEST_CMD clear_all on {', '.join(sent)}")
        return "all faults cleared: " + ("; ".join(parts) if parts else "nothing to clear")

    def _clear_brokers(self) -> list[str]:
        parts = []
        for b in self.state.rigbus_buses():
            try:
                self.state.rigbus(b, {"op": "fault", "clear": True})
                n = self._recover_all(b)
            except BusError as exc:
                self.errors.append(str(exc))
                continue
            parts.append(f"broker of {b}" + (f" ({n} bus-off)" if n else ""))
        return parts

    def _resume_stopped(self, entries: dict[str, dict[str, Any]]) -> list[str]:
        resumed = []
        try:
            procs = self.state.processes()
        except RigError:
            procs = {}
        stopped = {k.split("/", 1)[1] for k, e in entries.items() if e.get("fault") == "stop"}
        stopped |= {n for n, p in procs.items() if p.get("suspended")}
        for n in sorted(stopped):
            try:
                self.state.signal(n, "CONT")
                resumed.append(n)
            except RigError:
                pass
        return resumed

    # ================================================================= what is active, read-back
    def active(self) -> list[dict[str, Any]]:
        """Every fault in force in the rig, from the targets' own reports
        (:meth:`rig.faults.report.ActiveFaults.rows`)."""
        return self.faults_in_force.rows()

    def plant_status(self, timeout_s: float = 0.3) -> dict[str, Any] | None:
        """The newest plant fault-status frame on the plant's bus (waiting up to ``timeout_s``), decoded."""
        return self.faults_in_force.plant_status(timeout_s)

    def confirm_inject(self, req: FaultRequest, timeout_s: float = CONFIRM_TIMEOUT_S) -> Confirmation:
        """Read back what the target made of the injection of ``req`` (just done)."""
        return self.confirmer.confirm_inject(req, timeout_s)

    def confirm_clear(self, spec: FaultSpec, target: Target, timeout_s: float = CONFIRM_TIMEOUT_S) -> Confirmation:
        """Read back that a cleared fault is gone."""
        return self.confirmer.confirm_clear(spec, target, timeout_s)

    def confirm_clear_all(self, timeout_s: float = CONFIRM_TIMEOUT_S) -> Confirmation:
        """Read back that the plant and the nodes list no faults any more."""
        return self.confirmer.confirm_clear_all(timeout_s)

    # ================================================================= closing
    def close(self) -> None:
        """End the faults this injector still holds (announcing their clearance), close the buses."""
        if self._closed:
            return
        self._closed = True
        self.held.close()
        self.sender.close()

    def __enter__(self) -> LiveInjector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["Confirmation", "LiveInjector"]
