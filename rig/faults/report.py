"""What is in force in a running rig, and what the targets said about an injection or clearance.

:class:`ActiveFaults` lists every fault in force from the targets' own reports: the nodes'
metrics files (runtime faults, the plant's fault table), the supervisor's process table
(stopped nodes), the brokers (their fault settings, bus-off clients) and the registry of the
faults the injector holds. :class:`Confirmer` reads back one command: the plant's fault-status
frames and metrics, a node's metrics, the process state, the broker's answer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Mapping

from rig.errors import BusError, RigError
from rig.faults.catalogue import FaultRejected, FaultRequest, FaultSpec, Target, fmt_number
from rig.faults.registry import fault_key
from rig.faults.state import proc_state

#: How long to wait for one plant fault-status frame (sent every 100 ms) before a command.
FAULT_STATUS_WAIT_S = 0.25
#: Metrics older than this are stale (a node writes them at 4 Hz).
METRICS_STALE_S = 2.0
#: How long a command waits for its target's confirmation by default. A node writes its metrics
#: about 3 times a second, in gaps of its loop clear of its next Tx trigger, so on a busy machine
#: the first metrics after a command can be late; confirmations that come are not slowed (the
#: wait ends with the first metrics that show the fault). A babble is confirmed on the bus
#: instead (:class:`BabbleOnBus`): a babbler's flood leaves its loop no gaps to write metrics in.
CONFIRM_TIMEOUT_S = 3.0


def _fmt(x: float | None) -> str:
    return "-" if x is None else fmt_number(x)


@dataclass
class Confirmation:
    """What the target reported back about an injection or clearance.

    ``ok`` is True when it confirmed, False when it refused or did not confirm in time, None when
    there is nothing to read back (the text says why).
    """

    ok: bool | None
    text: str
    elapsed_s: float | None = None


@dataclass(frozen=True)
class Before:
    """What a target said just before a command: its TEST_CMD counters and refusals (metrics),
    the plant's last fault mask, the pid of a killed process."""

    t: float = 0.0
    test_cmd: Mapping[str, Any] = field(default_factory=dict)
    cmd_refused: int | None = None
    mask: int | None = None
    pid: int | None = None


class SendLog:
    """When the injector last sent something per fault key (``"*"``: clear all), and what the
    target said before it."""

    def __init__(self) -> None:
        self._sent_t: dict[str, float] = {}
        self._before: dict[str, Before] = {}

    def sent(self, key: str, t: float | None = None) -> None:
        self._sent_t[key] = time.time() if t is None else t

    def set_before(self, key: str, before: Before) -> None:
        self._before[key] = before

    def sent_at(self, key: str) -> float | None:
        return self._sent_t.get(key)

    def before(self, key: str) -> Before:
        return self._before.get(key) or Before()


def _row(fault: Any, code: Any, owner: Any, target: Any, target_code: Any, source: str, active: bool, *,
         value: Any = None, value2: Any = None, duration_ms: Any = 0.0, on_ms: Any = None, off_ms: Any = None,
         since: Any = None, until: Any = None, held_by: Any = None, stale: bool = False, detail: str = "") -> dict:
    return {"fault": fault, "code": code, "owner": owner, "target": target, "target_code": target_code,
            "source": source, "active": active, "value": value, "value2": value2, "duration_ms": duration_ms,
            "on_ms": on_ms, "off_ms": off_ms, "since": since, "until": until, "held_by": held_by, "stale": stale,
            "detail": detail}


class ActiveFaults:
    """The faults in force in a running rig.

    Parameters
    ----------
    state : rig.faults.state.RigState
    router : rig.faults.route.Router
    registry : rig.faults.registry.Registry
    catalogue : rig.faults.FaultCatalogue
        With the rig's node targets.
    sender : rig.faults.sender.TestCmdSender
        For the plant's fault-status frames.
    """

    def __init__(self, state: Any, router: Any, registry: Any, catalogue: Any, sender: Any):
        self.state = state
        self.cfg = state.cfg
        self.router = router
        self.registry = registry
        self.catalogue = catalogue
        self.sender = sender

    def _target(self, code: Any) -> Target | None:
        try:
            return self.catalogue.target(int(code))
        except (FaultRejected, TypeError, ValueError):
            return None

    def _target_named(self, name: str) -> Target | None:
        return self.catalogue.target(name) if name in self.catalogue.target_names() else None

    def _spec(self, code: Any) -> FaultSpec | None:
        try:
            return self.catalogue.fault_by_code(int(code))
        except (FaultRejected, TypeError, ValueError):
            return None

    def rows(self) -> list[dict[str, Any]]:
        """Every fault in force in the rig, from the targets' own reports.

        Each entry: ``fault, code, owner, target, target_code, source`` (``plant``, ``runtime``,
        ``supervisor``, ``broker``), ``active`` (in effect now; an intermittent fault in its off
        phase is False), ``value, value2, duration_ms, on_ms, off_ms``, ``since`` and ``until``
        (Unix time or None), ``held_by`` (pid of the process keeping its timing, or None),
        ``stale`` (the report is older than 2 s) and ``detail``.
        """
        sup = self.state.supervisor_pid()
        # entries of an earlier run of the rig (another supervisor) say nothing about this one
        reg = {k: e for k, e in self.registry.read().items() if e.get("supervisor_pid") in (None, sup)}
        try:
            procs = self.state.processes()
        except RigError:
            procs = {}
        out: list[dict[str, Any]] = []
        now = time.time()
        for node, p in procs.items():
            if p.get("kind") != "node":
                continue
            m = self.state.metrics(node)
            if not m or (p.get("pid") is not None and m.get("pid") not in (None, p.get("pid"))):
                continue
            stale = now - float(m.get("t") or 0.0) > METRICS_STALE_S
            out += self._runtime_rows(node, m, stale) + self._plant_rows(node, m, stale)
        for node, p in procs.items():
            if p.get("suspended"):
                out.append(self._reg_row(reg.get(f"stop/{node}") or {}, "stop", node, self._target_named(node),
                                         "supervisor", active=True, detail=f"pid {p.get('pid')} stopped (SIGSTOP)"))
        for b in self.state.rigbus_buses():
            out += self._broker_rows(b, reg, procs)
        seen = {(r["fault"], r["target"]) for r in out}
        for e in reg.values():
            if (e.get("fault"), e.get("target")) in seen or not self._holder_alive(e):
                continue  # what no target reports is not in force (unless a live holder has it off now)
            out.append(self._reg_row(e, str(e.get("fault")), str(e.get("target")), self._target(e.get("target_code")),
                                     str(e.get("route") or "?"), active=False, detail="off phase"))
        return out

    def _runtime_rows(self, node: str, m: Mapping[str, Any], stale: bool) -> list[dict]:
        out = []
        t = self._target(self.cfg.nodes[node].node_id) if node in self.cfg.nodes else None
        for f in m.get("faults") or []:
            if not isinstance(f, dict):
                continue
            s = self._spec(f.get("code"))
            dur = ((f["until"] - f["since"]) * 1000.0) if f.get("until") and f.get("since") else 0.0
            out.append(_row(s.name if s else f.get("name"), f.get("code"), "node", node, t.code if t else None,
                            "runtime", bool(f.get("active")), value=f.get("value"), value2=f.get("value2"),
                            duration_ms=dur, on_ms=f.get("on_ms"), off_ms=f.get("off_ms"), since=f.get("since"),
                            until=f.get("until"), stale=stale))
        return out

    def _plant_rows(self, node: str, m: Mapping[str, Any], stale: bool) -> list[dict]:
        st = m.get("status")
        if not (isinstance(st, dict) and isinstance(st.get("faults"), list) and "fault_mask" in st):
            return []
        out = []
        for f in st["faults"]:
            if not isinstance(f, dict):
                continue
            start = f.get("start_s")
            dur = float(f.get("duration_ms") or 0.0)
            row = _row(f.get("fault"), f.get("code"), "plant", f.get("target"), f.get("target_code"), "plant",
                       bool(f.get("effective")), value=f.get("value"), value2=f.get("value2"), duration_ms=dur,
                       on_ms=f.get("on_ms"), off_ms=f.get("off_ms"), since=start,
                       until=(start + dur / 1000.0) if (dur and start is not None) else None, stale=stale,
                       detail=self._plant_detail(f))
            row["node"] = node
            out.append(row)
        return out

    def _plant_detail(self, f: Mapping[str, Any]) -> str:
        d = str(f["reason"]) if f.get("reason") else ""  # a fault the plant raised itself says why
        if f.get("live") and not f.get("effective"):
            d = "intermittent: off"
        elif not f.get("live"):
            d = "pending"
        if f.get("captured") is not None:
            tt = self._target(f.get("target_code"))
            actuator = bool(tt and tt.kind == "actuator")
            where = "piston held at" if actuator else "output frozen at"
            unit = "mm" if actuator else (tt.unit if tt else "")
            d = (d + "; " if d else "") + f"{where} {_fmt(f.get('captured'))} {unit}".rstrip()
        return d

    def _broker_rows(self, b: str, reg: Mapping[str, Any], procs: Mapping[str, Any]) -> list[dict]:
        try:
            st = self.state.rigbus(b, {"op": "stats"}).get("stats") or {}
            clients = self.state.rigbus(b, {"op": "clients"}).get("clients") or []
        except BusError:
            return []
        out = []
        flts = st.get("faults") or {}
        t = self._target_named(b)
        for name, field_ in (("drop", "drop_pct"), ("corrupt", "corrupt_pct"), ("delay", "delay_ms")):
            v = flts.get(field_)
            if v:
                out.append(self._reg_row(reg.get(f"{name}/{b}") or {}, name, b, t, "broker", active=True,
                                         value=float(v), detail=f"{field_} = {_fmt(v)}"))
        off = [c for c in clients if c.get("bus_off")]
        pid_node = {p.get("pid"): n for n, p in procs.items() if p.get("pid")}
        nodes_off = [n for n in (pid_node.get(c.get("pid")) for c in off)
                     if n is not None and self.router.node_controller_bus(n) == b]
        for n in nodes_off:
            out.append(self._reg_row(reg.get(f"bus_off/{n}") or {}, "bus_off", n, self._target_named(n), "broker",
                                     active=True, detail=f"controller on {b} bus-off"))
        rest = [c for c in off if pid_node.get(c.get("pid")) not in nodes_off]
        e = reg.get(f"bus_off/{b}")
        if e is not None or rest:
            out.append(self._reg_row(e or {}, "bus_off", b, t, "broker", active=bool(rest),
                                     detail=f"{len(rest)} of {len(clients)} controllers bus-off"))
        e = reg.get(f"error_frames/{b}")
        if e is not None:
            out.append(self._reg_row(e, "error_frames", b, t, "broker", active=self._holder_alive(e),
                                     detail=f"{(st.get('errors') or {}).get('injected_error_frames', 0)} injected"))
        return out

    @staticmethod
    def _holder_alive(e: Mapping[str, Any]) -> bool:
        from rig.supervisor import pid_alive

        pid = e.get("pid")
        return isinstance(pid, int) and pid_alive(pid)

    def _reg_row(self, e: Mapping[str, Any], fault: str, target: str, t: Target | None, source: str, *,
                 active: bool, value: float | None = None, detail: str = "") -> dict:
        s = next((f for f in self.catalogue.faults() if f.name == fault and (t is None or f.applies_to(t))), None)
        held = e.get("pid") if self._holder_alive(e) else None
        if e.get("pid") and held is None:
            detail = (detail + "; " if detail else "") + f"its holder (pid {e.get('pid')}) is gone"
        return _row(fault, s.code if s else e.get("code"), s.owner if s else e.get("owner"), target,
                    t.code if t else e.get("target_code"), source, active,
                    value=value if value is not None else e.get("value"), value2=e.get("value2"),
                    duration_ms=e.get("duration_ms") or 0.0, on_ms=e.get("on_ms"), off_ms=e.get("off_ms"),
                    since=e.get("since"), until=e.get("until"), held_by=held, detail=detail)

    def plant_status(self, timeout_s: float = 0.3) -> dict[str, Any] | None:
        """The newest plant fault-status frame on the plant's bus (waiting up to ``timeout_s``), decoded:
        ``t``, ``fault_mask``, ``active_faults`` and the names of the faults in the mask."""
        bus = self.router.plant_bus()
        if bus is None or not self.state.reachable(bus) or not self.sender.has_fault_status(bus):
            return None
        try:
            lst = self.sender.listener(bus)
        except RigError:
            return None
        st = lst.recent_status(timeout_s)
        if st is None:
            return None
        names = [s.name for s in self.catalogue.faults() if st.mask >> s.code & 1]
        known = {s.code for s in self.catalogue.faults()}
        names += [f"bit {b}" for b in range(32) if st.mask >> b & 1 and b not in known]  # the plant's own (its status says)
        return {"t": st.t, "fault_mask": st.mask, "active_faults": st.active,
                "faults": sorted(set(names), key=names.index)}


class Confirmer:
    """Reads back what the targets made of the injector's commands.

    Parameters
    ----------
    state, router, sender, registry
        As for :class:`ActiveFaults`.
    active : ActiveFaults
    log : SendLog
        What was sent when, and what the targets said before.
    held : rig.faults.held.HeldFaults
        The faults the injector holds (a broker's answer is their detail).
    fault_status : rig.profile.FaultStatus or None
        The plant's fault-status message.
    read_back : bool
        Wait for the plant's current status before a plant fault is sent (see :meth:`snapshot`).
    """

    def __init__(self, state: Any, router: Any, sender: Any, registry: Any, active: ActiveFaults, log: SendLog,
                 held: Any, fault_status: Any, *, read_back: bool = False):
        self.state = state
        self.cfg = state.cfg
        self.router = router
        self.sender = sender
        self.registry = registry
        self.active = active
        self.log = log
        self.held = held
        self.fault_status = fault_status
        self.read_back = read_back

    def snapshot(self, node: str | None, bus: str | None) -> Before:
        """What the target says before a command: its metrics counters, the plant's last fault mask."""
        test_cmd: dict[str, Any] = {}
        refused = None
        m = self.state.metrics(node) if node else None
        if m:
            st = m.get("status") if isinstance(m.get("status"), dict) else {}
            test_cmd = dict(st.get("test_cmd") or {})
            refused = (m.get("counts") or {}).get("cmd_refused")
        mask = None
        if bus and bus == self.router.plant_bus():
            try:
                lst = self.sender.listener(bus)
            except RigError:
                lst = None
            if lst is not None:
                st = lst.recent_status(FAULT_STATUS_WAIT_S) if self.read_back else lst.latest_status()
                mask = st.mask if st is not None else None
        return Before(time.time(), test_cmd, refused, mask)

    # ----------------------------------------------------------------- inject
    def confirm_inject(self, req: FaultRequest, timeout_s: float = CONFIRM_TIMEOUT_S) -> Confirmation:
        """Read back what the target made of the injection of ``req`` (just done)."""
        key = fault_key(req.fault, req.target)
        route = req.fault.route
        t_sent = self.log.sent_at(key)
        if t_sent is None:
            return Confirmation(None, "nothing sent yet")
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        before = self.log.before(key)
        if route == "plant":
            return self._confirm_plant(req, t_sent, before, deadline, t0, inject=True)
        if route == "runtime":
            return self._confirm_runtime(req, t_sent, before, deadline, t0, inject=True)
        if req.fault.name == "kill":
            return self._confirm_killed(before.pid, deadline, t0, timeout_s)
        if req.fault.name == "stop":
            return self._confirm_stopped(req, deadline, t0, timeout_s)
        # broker faults: the broker answered the request itself
        detail = self.held.detail(key)
        if detail is None:
            detail = (self.registry.read().get(key) or {}).get("detail") or ""
        return Confirmation(True, f"the broker answered: {detail}" if detail else "the broker answered", 0.0)

    def _confirm_killed(self, pid: int | None, deadline: float, t0: float, timeout_s: float) -> Confirmation:
        from rig.supervisor import pid_alive

        while isinstance(pid, int) and pid_alive(pid):
            if time.monotonic() > deadline:
                return Confirmation(False, f"pid {pid} still alive {timeout_s:g} s after SIGKILL")
            time.sleep(0.02)
        return Confirmation(True, f"pid {pid} is gone", time.monotonic() - t0)

    def _confirm_stopped(self, req: FaultRequest, deadline: float, t0: float, timeout_s: float) -> Confirmation:
        pid = self.state.node_pid(req.target.name)
        if req.intermittent:
            return Confirmation(True, "the supervisor signalled it (intermittent: it stops and continues on time)")
        while True:
            if pid is not None and proc_state(pid) == "T":
                return Confirmation(True, f"pid {pid} is stopped (state T)", time.monotonic() - t0)
            if time.monotonic() > deadline:
                return Confirmation(False, f"pid {pid} not in the stopped state within {timeout_s:g} s")
            time.sleep(0.02)

    # ----------------------------------------------------------------- clear
    def confirm_clear(self, spec: FaultSpec, target: Target, timeout_s: float = CONFIRM_TIMEOUT_S) -> Confirmation:
        """Read back that a cleared fault is gone."""
        key = fault_key(spec, target)
        route = spec.route
        t_sent = self.log.sent_at(key)
        if t_sent is None:
            return Confirmation(None, "nothing sent")
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        req = FaultRequest(spec, target)
        before = self.log.before(key)
        if route == "plant":
            return self._confirm_plant(req, t_sent, before, deadline, t0, inject=False)
        if route == "runtime":
            return self._confirm_runtime(req, t_sent, before, deadline, t0, inject=False)
        if spec.name == "stop":
            pid = self.state.node_pid(target.name)
            while pid is not None and proc_state(pid) == "T":
                if time.monotonic() > deadline:
                    return Confirmation(False, f"pid {pid} still stopped {timeout_s:g} s after SIGCONT")
                time.sleep(0.02)
            return Confirmation(True, f"pid {pid} runs again" if pid else "the node is not running",
                                time.monotonic() - t0)
        still = [r for r in self.active.rows() if r["fault"] == spec.name and r["target"] == target.name and r["active"]]
        if still:
            return Confirmation(False, f"the broker still reports it: {still[0].get('detail')}")
        return Confirmation(True, "the broker no longer reports it", time.monotonic() - t0)

    def confirm_clear_all(self, timeout_s: float = CONFIRM_TIMEOUT_S) -> Confirmation:
        """Read back that the plant and the nodes list no faults any more."""
        t_sent = self.log.sent_at("*")
        if t_sent is None:
            return Confirmation(None, "nothing sent")
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        try:
            running = {n for n, p in self.state.processes().items()
                       if p.get("kind") == "node" and p.get("pid") and not p.get("suspended")}
        except RigError:
            running = set()
        while True:
            left = [r for r in self.active.rows() if r["source"] in ("plant", "runtime") and not r.get("stale")]
            fresh = self._fresh_nodes(t_sent)
            if not left and fresh and (running <= fresh or time.monotonic() > deadline):
                return Confirmation(True, f"no faults reported by {', '.join(sorted(fresh))}", time.monotonic() - t0)
            if time.monotonic() > deadline:
                if left:
                    return Confirmation(False, "still reported: " + ", ".join(f"{r['fault']} on {r['target']}" for r in left))
                return Confirmation(None, "no node wrote fresh metrics to confirm it")
            time.sleep(0.05)

    def _fresh_nodes(self, t_sent: float) -> set[str]:
        out = set()
        for n in self.cfg.nodes:
            m = self.state.metrics(n)
            if m and float(m.get("t") or 0.0) > t_sent + 0.002:
                out.add(n)
        return out

    # ----------------------------------------------------------------- the plant, a node
    def _status_confirms(self, lst: Any, req: FaultRequest, t_sent: float, pre_mask: int | None,
                         inject: bool) -> str | None:
        """The plant's fault-status frames since ``t_sent``: the text of a confirmation, or None."""
        fs = self.fault_status
        code = req.fault.code
        bit = 1 << code
        for st in (lst.statuses_after(t_sent) if lst is not None else ()):
            if inject and st.mask & bit and pre_mask is not None and not pre_mask & bit:
                return f"{fs.message} {fs.mask} bit {code} ({req.fault.name}) set"
            if not inject and not st.mask & bit:
                return f"{fs.message} {fs.mask} bit {code} ({req.fault.name}) clear"
        return None

    def _plant_metrics_confirm(self, m: Mapping[str, Any], req: FaultRequest, t_sent: float, before: Before,
                               inject: bool) -> Confirmation | None:
        """The plant's metrics (written after ``t_sent``): a confirmation or refusal, or None."""
        st = m.get("status") if isinstance(m.get("status"), dict) else {}
        cmd = st.get("test_cmd") or {}
        pre_cmd = before.test_cmd or {}
        listed = [f for f in st.get("faults") or [] if isinstance(f, dict)
                  and f.get("code") == req.fault.code and f.get("target_code") == req.target.code]
        if inject:  # this injection, not an earlier one of the same fault
            listed = [f for f in listed if float(f.get("start_s") or 0.0) >= t_sent - 0.01]
        if cmd.get("refused", 0) > pre_cmd.get("refused", 0):
            return Confirmation(False, f"refused by the plant: {st.get('last_refusal') or '?'}")
        if inject and listed:
            return Confirmation(True, f"the plant lists it ({'live' if listed[-1].get('live') else 'pending'})")
        if inject and cmd.get("accepted", 0) > pre_cmd.get("accepted", 0):
            return Confirmation(True, "accepted by the plant (already over)" if req.duration_ms else "accepted by the plant")
        if not inject and not listed:
            return Confirmation(True, "the plant no longer lists it")
        return None

    def _confirm_plant(self, req: FaultRequest, t_sent: float, before: Before, deadline: float,
                       t0: float, *, inject: bool) -> Confirmation:
        bus = self.router.plant_bus()
        node = self.router.plant_node()
        lst = None
        try:
            lst = self.sender.listener(bus)
        except RigError:
            pass
        while True:
            text = self._status_confirms(lst, req, t_sent, before.mask, inject)
            if text is not None:
                return Confirmation(True, text, time.monotonic() - t0)
            m = self.state.metrics(node) if node else None
            if m and float(m.get("t") or 0.0) > t_sent + 0.002:
                c = self._plant_metrics_confirm(m, req, t_sent, before, inject)
                if c is not None:
                    return Confirmation(c.ok, c.text, time.monotonic() - t0)
            if time.monotonic() > deadline:
                fs = self.fault_status
                what = (f"no {fs.message} with {fs.mask} bit {req.fault.code} and no plant metrics listing it"
                        if inject else "the plant still lists it")
                return Confirmation(False, f"{what} within {deadline - t0:g} s{self._not_run_hint(node)}")
            time.sleep(0.02)

    def _runtime_confirm(self, m: Mapping[str, Any], req: FaultRequest, t_sent: float, before: Before,
                         inject: bool) -> Confirmation | None:
        node = req.target.name
        listed = [f for f in m.get("faults") or [] if isinstance(f, dict) and f.get("code") == req.fault.code]
        if inject:
            listed = [f for f in listed if float(f.get("since") or 0.0) >= t_sent - 0.01]
        refused = (m.get("counts") or {}).get("cmd_refused")
        pre_ref = before.cmd_refused
        if inject and listed:
            f = listed[-1]
            return Confirmation(True, f"{node} lists it in its metrics ({'active' if f.get('active') else 'off phase'})")
        if isinstance(refused, int) and isinstance(pre_ref, int) and refused > pre_ref:
            return Confirmation(False, f"{node} refused the TEST_CMD (cmd_refused {pre_ref} -> {refused})")
        if not inject and not listed:
            return Confirmation(True, f"{node} no longer lists it")
        if inject and req.duration_ms and time.time() > t_sent + req.duration_ms / 1000.0:
            return Confirmation(None, f"over before {node}'s metrics could show it "
                                      f"({_fmt(req.duration_ms)} ms; metrics are written at 4 Hz)")
        return None

    def _confirm_runtime(self, req: FaultRequest, t_sent: float, before: Before, deadline: float,
                         t0: float, *, inject: bool) -> Confirmation:
        node = req.target.name
        on_bus = (BabbleOnBus.start(self.state, req, self.router.node_controller_bus(node))
                  if inject and req.fault.name == "babble" else None)
        while True:
            if on_bus is not None:
                text = on_bus.check()
                if text is not None:
                    return Confirmation(True, text, time.monotonic() - t0)
            m = self.state.metrics(node)
            if m and float(m.get("t") or 0.0) > t_sent + 0.002:
                c = self._runtime_confirm(m, req, t_sent, before, inject)
                if c is not None:
                    return Confirmation(c.ok, c.text, time.monotonic() - t0)
            if time.monotonic() > deadline:
                if not m:
                    return Confirmation(False, f"{node} wrote no metrics{self._not_run_hint(node) or ' (is it running?)'}")
                what = f"{node}'s metrics do not list it" if inject else f"{node} still lists it"
                return Confirmation(False, f"{what} within {deadline - t0:g} s{self._not_run_hint(node)}")
            time.sleep(0.02)

    def _not_run_hint(self, node: str | None) -> str:
        """`` (NODE is not running ...)`` when the supervisor does not run ``node`` now."""
        if not node:
            return ""
        try:
            p = self.state.processes().get(node)
        except RigError:
            return ""
        if p is None:
            return f"; {node} is not one of this rig's processes (rig up --only?)"
        if not p.get("pid"):
            return f"; {node} is not running (state {p.get('state')})"
        return ""


class BabbleOnBus:
    """A babble seen where it happens: the broker's count of the babble's identifier on the node's
    bus, rising faster than that identifier's own traffic allows.

    A babbling node floods its bus, and its own loop with it: it writes its metrics in the loop's
    gaps, and a flood leaves none, so on a busy machine its metrics may not show the fault for
    seconds (a fresh-clone slow suite: not confirmed within 3 s). The embedded bus's broker counts
    every frame it transmits by identifier; 20 frames of the babble's identifier beyond what its
    DBC cycle time allows (an event or unknown identifier: none) are the babble on the bus.
    """

    #: Frames of the babble's identifier beyond its own traffic that confirm it.
    EXCESS = 20

    def __init__(self, state: Any, bus: str, cid: int, normal_hz: float, node: str):
        self.state, self.bus, self.cid, self.normal_hz, self.node = state, bus, cid, normal_hz, node
        self.key = f"0x{cid:03X}"
        self.c0: int | None = None
        self.t0 = 0.0

    @classmethod
    def start(cls, state: Any, req: FaultRequest, bus: str | None) -> BabbleOnBus | None:
        """The watch of ``req``'s babble on ``bus`` (where the node's runtime babbles: its
        controller bus, :meth:`rig.faults.route.Router.node_controller_bus`), or None where no
        broker counts that bus (SocketCAN)."""
        if bus is None or bus not in state.rigbus_buses():
            return None
        cid = int(req.value2 or 0) & 0x7FF
        normal = 0.0
        try:
            from rig.dbc import Codec

            m = Codec(state.cfg.bus[bus].dbc_path, bus).by_id(cid, False)
            ct = getattr(m, "cycle_time", None) if m is not None else None
            normal = 1000.0 / ct if ct else 0.0
        except Exception:  # a DBC that does not load here: count every frame of the identifier
            pass
        w = cls(state, bus, cid, normal, req.target.name)
        w.count()  # the baseline
        return w

    def count(self) -> int | None:
        """The broker's count of the identifier now (the first call sets the baseline); None when
        the broker does not answer."""
        try:
            st = self.state.rigbus(self.bus, {"op": "stats", "window_s": 1.0}).get("stats") or {}
        except (RigError, OSError, ValueError):
            return None
        c = int((st.get("per_id") or {}).get(self.key, 0))
        if self.c0 is None:
            self.c0, self.t0 = c, time.monotonic()
        return c

    def check(self) -> str | None:
        """The confirmation's text once the bus carries the babble, else None."""
        c = self.count()
        if c is None or self.c0 is None:
            return None
        dt = time.monotonic() - self.t0
        extra = (c - self.c0) - self.normal_hz * dt
        if extra < self.EXCESS:
            return None
        return (f"the bus {self.bus} carries {self.node}'s babble (identifier {self.key}: {c - self.c0} frames "
                f"in {dt:.2f} s)")


__all__ = ["ActiveFaults", "BabbleOnBus", "Before", "CONFIRM_TIMEOUT_S", "Confirmation", "Confirmer", "METRICS_STALE_S", "FAULT_STATUS_WAIT_S", "SendLog"]
