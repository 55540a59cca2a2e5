"""Live fault injection into a running rig: the router behind ``rig fault`` and the scenario runner.

:class:`LiveInjector` takes a checked :class:`rig.faults.FaultRequest` and puts it where the
fault is applied:

============================== ===================================================================
fault (owner / name)           how it is applied
============================== ===================================================================
plant faults                   authenticated TEST_CMD frames (PARAM frames, then INJECT) on the
                               plant's harness bus; the plant applies them, with their duration
                               and intermittent timing, and reports them in PLANT_STATUS
                               (FAULT_MASK, ACTIVE_FAULTS) and in ``metrics/PLANT.json``
silence, babble, slot_slip     TEST_CMD frames on the scheduled (dcs) bus with TARGET = the
                               node's id, sent in an arbitrating window; the node's runtime
                               applies them and lists them in its metrics file (``faults``)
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

Timing. Frame-carried faults (plant, runtime) carry their duration and intermittent timing in
their PARAM frames: the target keeps time itself. Supervisor and broker faults with a duration or
an intermittent timing (and ``error_frames``, which needs a sender of error frames at its rate,
and a whole-bus ``bus_off``, which must also catch clients that attach later) are *held* by the
injector: a background thread applies, removes and re-applies them on time while the injector
lives; :meth:`LiveInjector.close` ends those still held. ``at_s`` delays an injection.

Faults that the injector applied to the supervisor or a broker are listed in
``RUN_DIR/faults-live.json`` (with the pid of the process holding them), so that ``rig fault
status`` can show their timing and ``rig fault clear`` from another terminal ends a fault that a
foreground ``rig fault inject`` holds (that process sees its entry gone and stops).

Examples
--------
::

    inj = LiveInjector(cfg, "default")
    inj.inject(cat.request("lock", "a8"))            # 'lock on a8: sent to the plant on harness'
    inj.confirm_inject(req)                          # Confirmation(ok=True, text='PLANT_STATUS ...')
    inj.inject(cat.request("drop", "dcs", 5.0, duration_ms=2000))   # held for 2 s
    inj.clear_all()
    inj.close()
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from rig import paths
from rig.errors import BusError, RigError, UsageError
from rig.faults import (
    FaultCatalogue,
    FaultRejected,
    FaultRequest,
    FaultSpec,
    Target,
    catalogue_for_config,
    encode_clear,
    encode_clear_all,
    encode_request,
)

log = logging.getLogger("rig.inject")

#: Node faults applied by a node's runtime (from TEST_CMD frames).
RUNTIME_FAULTS = ("silence", "babble", "slot_slip")
#: Node faults applied by the supervisor.
SUPERVISOR_FAULTS = ("kill", "stop")
#: The registry of faults applied to the supervisor and the brokers.
REGISTRY_FILE = "faults-live.json"
REGISTRY_LOCK = "faults-live.lock"
#: How long to wait for a REF before sending on the scheduled bus without a window.
REF_WAIT_S = 0.25
#: Error frames and whole-bus bus-off are maintained at this period.
TICK_S = 0.02
BUS_OFF_SWEEP_S = 0.25
#: A held fault checks its registry entry this often (cleared from another process?).
REGISTRY_CHECK_S = 0.25
#: How long to wait for one PLANT_STATUS (sent every 100 ms) before a command.
PLANT_STATUS_WAIT_S = 0.25
#: Metrics older than this are stale (a node writes them at 4 Hz).
METRICS_STALE_S = 2.0

ROUTES = ("plant", "runtime", "supervisor", "broker")


def route_of(spec: FaultSpec) -> str:
    """Who applies a fault: ``plant``, ``runtime``, ``supervisor`` or ``broker``."""
    if spec.owner == "plant":
        return "plant"
    if spec.owner == "bus":
        return "broker"
    if spec.name in SUPERVISOR_FAULTS:
        return "supervisor"
    return "runtime"


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.6g}"


def fault_key(spec: FaultSpec, target: Target) -> str:
    """The registry key of a fault on a target: ``"stop/act_a8"``."""
    return f"{spec.name}/{target.name}"


@dataclass
class Confirmation:
    """What the target reported back about an injection or clearance.

    ``ok`` is True when it confirmed, False when it refused or did not confirm in time, None when
    there is nothing to read back (the text says why).
    """

    ok: bool | None
    text: str
    elapsed_s: float | None = None


# --------------------------------------------------------------------------- registry


class Registry:
    """``RUN_DIR/faults-live.json``: the faults applied to the supervisor and the brokers.

    ``{"faults": {KEY: entry}}``, read-modify-written under an ``flock`` on
    ``faults-live.lock``. An entry holds the request (``FaultRequest.as_dict()``), ``since`` and
    ``until`` (Unix time, ``until`` None: until cleared), ``pid`` of the process that holds its
    timing (None: nobody needs to, the fault stays until cleared) and ``detail``.
    """

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / REGISTRY_FILE
        self.lock_path = Path(run_dir) / REGISTRY_LOCK

    def _locked(self):
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        return fd

    def read(self) -> dict[str, dict[str, Any]]:
        """The entries (empty when there is no file or it is unreadable)."""
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        faults = data.get("faults") if isinstance(data, dict) else None
        return {k: v for k, v in faults.items() if isinstance(v, dict)} if isinstance(faults, dict) else {}

    def _write(self, entries: Mapping[str, Any]) -> None:
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump({"faults": dict(entries)}, f, indent=1, default=str)
        os.replace(tmp, self.path)

    def update(self, fn: Callable[[dict[str, dict[str, Any]]], Any]) -> Any:
        """Apply ``fn(entries)`` (which may change them) under the lock and write them back."""
        fd = self._locked()
        try:
            entries = self.read()
            out = fn(entries)
            self._write(entries)
            return out
        finally:
            os.close(fd)

    def put(self, key: str, entry: dict[str, Any]) -> None:
        self.update(lambda e: e.__setitem__(key, entry))

    def pop(self, key: str) -> dict[str, Any] | None:
        return self.update(lambda e: e.pop(key, None))

    def pop_all(self) -> dict[str, dict[str, Any]]:
        def take(e):
            out = dict(e)
            e.clear()
            return out

        return self.update(take)


# --------------------------------------------------------------------------- held faults


@dataclass
class _Held:
    """A supervisor or broker fault whose timing the injector keeps (or a delayed injection)."""

    key: str
    req: FaultRequest
    t_start: float  # time.monotonic()
    t_end: float | None
    apply: Callable[[], str]
    remove: Callable[[], None]
    tick: Callable[[float], None] | None = None
    tick_s: float = TICK_S
    applied: bool = False
    started: bool = False
    done: bool = False
    announced: bool = False
    error: str = ""
    detail: str = ""
    next_tick: float = 0.0
    next_check: float = 0.0
    toggles: int = 0
    #: Why it ended: "time" (its duration), "cleared" (here), "elsewhere" (``rig fault clear`` in
    #: another process), "replaced" (injected again by another process), "error", "closed".
    ended: str = ""
    #: A delayed frame-carried injection: only ``apply`` at the start, then done.
    once: bool = False

    def wanted(self, now: float) -> bool:
        r = self.req
        if not r.intermittent:
            return True
        on, off = r.on_ms / 1000.0, r.off_ms / 1000.0
        return (now - self.t_start) % (on + off) < on

    def next_event(self, now: float) -> float:
        if now < self.t_start:
            return self.t_start
        t = math.inf
        if self.t_end is not None:
            t = self.t_end
        r = self.req
        if r.intermittent and not self.once:
            on, off = r.on_ms / 1000.0, r.off_ms / 1000.0
            phase = (now - self.t_start) % (on + off)
            t = min(t, now + (on - phase if phase < on else on + off - phase))
        if self.tick is not None and self.applied:
            t = min(t, self.next_tick)
        return min(t, self.next_check)


# --------------------------------------------------------------------------- bus listener


class _Listener:
    """Keeps one open bus drained: the newest REF and the recent PLANT_STATUS frames.

    A client of the embedded bus that stops reading is disconnected by the broker, so every bus
    the injector opens is read all the time by this thread (it receives only REF and
    PLANT_STATUS, by acceptance filter).
    """

    def __init__(self, name: str, bus: Any, codec: Any, ref_id: int | None, status_id: int | None):
        from collections import deque

        self.name = name
        self.bus = bus
        self.codec = codec
        self.ref_id = ref_id
        self.status_id = status_id
        self.last_ref: Any = None
        #: (timestamp, FAULT_MASK, ACTIVE_FAULTS) of the PLANT_STATUS frames of the last ~20 s.
        self.status: Any = deque(maxlen=400)
        self.rx_errors = 0
        self.cond = threading.Condition()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"rig-fault-rx-{name}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.bus.recv(0.1)
            except Exception:  # the bus reconnects on its own; count, wait, retry
                self.rx_errors += 1
                if self._stop.wait(0.05):
                    return
                continue
            if m is None or m.is_error_frame or m.is_remote_frame or m.is_extended_id:
                continue
            if m.arbitration_id == self.ref_id:
                with self.cond:
                    self.last_ref = m
                    self.cond.notify_all()
            elif m.arbitration_id == self.status_id:
                d = self.codec.decode(m)
                if d.name == "PLANT_STATUS" and d.status == "ok":
                    with self.cond:
                        self.status.append((m.timestamp, int(d.signals.get("FAULT_MASK", 0)),
                                            int(d.signals.get("ACTIVE_FAULTS", 0))))
                        self.cond.notify_all()

    def wait_ref(self, max_age_s: float, wait_s: float):
        """The newest REF if younger than ``max_age_s``, else the next one within ``wait_s``."""
        deadline = time.monotonic() + wait_s
        with self.cond:
            while True:
                r = self.last_ref
                if r is not None and time.time() - r.timestamp < max_age_s:
                    return r
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def wait_status(self, after_t: float, wait_s: float):
        """The first PLANT_STATUS with a timestamp after ``after_t`` (waiting up to ``wait_s``)."""
        deadline = time.monotonic() + wait_s
        with self.cond:
            while True:
                for st in self.status:
                    if st[0] > after_t:
                        return st
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def statuses_after(self, t: float) -> list:
        with self.cond:
            return [st for st in self.status if st[0] > t]

    def latest_status(self):
        with self.cond:
            return self.status[-1] if self.status else None

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=1.0)
        try:
            self.bus.shutdown()
        except Exception:  # a bus that is already gone
            pass


# --------------------------------------------------------------------------- the injector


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
        Prepare the read-back of :meth:`confirm_inject` (wait for the plant's current
        PLANT_STATUS before a plant fault is sent, up to 0.25 s). Off for callers that need the
        injection on time (the scenario runner); confirmation then relies on the metrics files.
    """

    def __init__(self, cfg: Any, rig: str | None = None, *, announce: bool = True, read_back: bool = False):
        from rig.secoc import SecOC, load_or_create_key
        from rig.supervisor import Control

        self.cfg = cfg
        self.rig = paths.rig_name(rig or os.environ.get("RIG_NAME") or cfg.rig.name)
        self.run_dir = paths.run_dir(self.rig, cfg.rig.run_root, create=False)
        self.catalogue: FaultCatalogue = catalogue_for_config(cfg)
        self.control = Control(self.run_dir, self.rig)
        self.registry = Registry(self.run_dir)
        self.announce_enabled = announce
        self.read_back = read_back
        self._key_loader = lambda: SecOC(load_or_create_key(self.run_dir))
        self._secoc = None
        try:
            from rig.schedule import build_schedule

            self.sched = build_schedule(cfg)
        except RigError:
            self.sched = None
        self._buses: dict[str, _Listener] = {}
        self._codecs: dict[str, Any] = {}
        self._tx_lock = threading.RLock()
        self._cond = threading.Condition()
        #: Held by whoever changes a held fault (the thread's steps, clear, clear_all): always
        #: taken before ``_cond``, never while holding it.
        self._job_lock = threading.RLock()
        self._held: dict[str, _Held] = {}
        self._thread: threading.Thread | None = None
        self._stopping = False
        #: Wall time of the last frames sent per fault key, and what the target said before.
        self._sent_t: dict[str, float] = {}
        self._before: dict[str, dict[str, Any]] = {}
        self.errors: list[str] = []
        self._closed = False

    # ================================================================= topology
    def plant_node(self) -> str | None:
        """The node that runs the plant (its impl is ``nodes.plant...:PlantNode``)."""
        for name, nc in self.cfg.nodes.items():
            mod, _, cls = str(nc.impl).partition(":")
            if cls == "PlantNode" or mod.startswith("nodes.plant"):
                return name
        return None

    def harness_bus(self) -> str | None:
        """The bus the plant listens to for TEST_CMD."""
        plant = getattr(self.cfg, "plant", None)
        b = getattr(plant, "harness_bus", None)
        node = self.plant_node()
        if node is not None:
            buses = list(self.cfg.nodes[node].buses)
            if b in buses:
                return b
            for bb in buses:
                if self._has_test_cmd(bb):
                    return bb
        return None

    def node_bus(self, node: str) -> str | None:
        """The bus on which ``node`` takes its TEST_CMD frames (the scheduled bus first)."""
        nc = self.cfg.nodes.get(node)
        if nc is None:
            return None
        buses = list(nc.buses)
        if self.sched is not None and self.sched.bus in buses and self._has_test_cmd(self.sched.bus):
            return self.sched.bus
        for b in buses:
            if self._has_test_cmd(b):
                return b
        return None

    def node_controller_bus(self, node: str) -> str | None:
        """The bus whose controller a node-level ``bus_off`` forces off (the scheduled bus first)."""
        nc = self.cfg.nodes.get(node)
        if nc is None or not nc.buses:
            return None
        if self.sched is not None and self.sched.bus in nc.buses:
            return self.sched.bus
        return list(nc.buses)[0]

    def announce_bus(self) -> str | None:
        """Where announcements go: the scheduled bus, else any reachable bus with TEST_CMD."""
        order = []
        if self.sched is not None and self.sched.bus in self.cfg.bus:
            order.append(self.sched.bus)
        order += [b for b in self.cfg.bus if b not in order]
        for b in order:
            if self._has_test_cmd(b) and self._reachable(b):
                return b
        return None

    def backend(self, bus: str) -> str:
        from rig.processes import bus_backend

        return bus_backend(self.cfg, bus)

    def _has_test_cmd(self, bus: str) -> bool:
        try:
            return self._codec(bus).has("TEST_CMD")
        except RigError:
            return False

    def _codec(self, bus: str):
        c = self._codecs.get(bus)
        if c is None:
            from rig.dbc import Codec

            bc = self.cfg.bus.get(bus)
            if bc is None or bc.dbc_path is None:
                raise UsageError(f"bus {bus!r}: not configured with a DBC in {self.cfg.path}")
            c = self._codecs[bus] = Codec(bc.dbc_path, bus)
        return c

    def _reachable(self, bus: str) -> bool:
        """Can the bus be opened without starting anything (a running broker, an interface)?"""
        if bus not in self.cfg.bus:
            return False
        be = self.backend(bus)
        if be == "rigbus":
            from rig.bus.control import broker_pid

            return broker_pid(self.rig, bus, self.cfg.rig.run_root) is not None
        if be == "socketcan":
            from rig.bus import interface_exists

            return interface_exists(self.cfg.bus[bus].interface)
        return True

    def _bus(self, bus: str) -> _Listener:
        """The open bus ``bus`` and its listener (opened on first use)."""
        with self._tx_lock:
            b = self._buses.get(bus)
            if b is None:
                codec = self._codec(bus)
                ref_id = self.sched.ref.frame_id if (self.sched is not None and bus == self.sched.bus) else None
                status_id = codec.message("PLANT_STATUS").frame_id if codec.has("PLANT_STATUS") else None
                b = self._buses[bus] = _Listener(bus, self._open(bus), codec, ref_id, status_id)
            return b

    def _open(self, bus: str):
        if not self._reachable(bus):
            raise BusError(f'bus {bus} of rig "{self.rig}" is not running (no broker or interface to attach to)')
        from rig.bus import open_bus

        codec = self._codec(bus)
        filters = []
        for name in ("PLANT_STATUS",) + ((self.sched.ref.name,) if self.sched and bus == self.sched.bus else ()):
            if codec.has(name):
                m = codec.message(name)
                filters.append({"can_id": m.frame_id, "can_mask": 0x1FFFFFFF if m.is_extended_frame else 0x7FF,
                                "extended": bool(m.is_extended_frame)})
        kw: dict[str, Any] = {}
        if self.backend(bus) == "rigbus":
            kw.update(client_name="rig-fault", ignore_rx_error_frames=True)
            if not filters:
                kw["receive"] = False
        elif not filters:  # receive nothing: an extended id no DBC of the rig uses
            filters = [{"can_id": 0x1FFFFFFF, "can_mask": 0x1FFFFFFF, "extended": True}]
        try:
            b = open_bus(bus, self.cfg, rig=self.rig, can_filters=filters or None, **kw)
        except RigError:
            raise
        except Exception as exc:  # python-can raises CanError, OSError... per backend
            raise BusError(f'cannot open bus {bus} of rig "{self.rig}": {exc}') from None
        return b

    # ================================================================= checks
    def check(self, req: FaultRequest) -> str:
        """Raise :class:`UsageError` if the rig cannot apply ``req``; return its route."""
        spec, t = req.fault, req.target
        head = f"{spec.name} on {t.name}"
        route = route_of(spec)
        if route == "plant":
            if self.plant_node() is None:
                raise UsageError(f"{head}: no plant node in {self.cfg.path} (impl nodes.plant.node:PlantNode)")
            if self.harness_bus() is None:
                raise UsageError(f"{head}: no bus of the plant carries TEST_CMD")
        elif t.kind == "node" and t.name not in self.cfg.nodes:
            raise UsageError(f"{head}: no node {t.name!r} in {self.cfg.path}")
        if route == "runtime":
            nc = self.cfg.nodes[t.name]
            if not nc.node_id:
                raise UsageError(f"{head}: a node's runtime applies {spec.name} only on the schedule "
                                 f"(node id 1..15); {t.name} has node id 0")
            if self.node_bus(t.name) is None:
                raise UsageError(f"{head}: no bus of {t.name} carries TEST_CMD")
        if route == "broker":
            bus = t.name if t.kind == "bus" else self.node_controller_bus(t.name)
            if bus is None or bus not in self.cfg.bus:
                raise UsageError(f"{head}: no bus {t.name!r} in {self.cfg.path} (buses: {', '.join(self.cfg.bus)})")
            be = self.backend(bus)
            if be != "rigbus":
                where = f"{be} ({self.cfg.bus[bus].interface})" if be == "socketcan" else be
                raise UsageError(f"{head}: bus faults are injected by the embedded bus (rigbus); bus {bus} is "
                                 f"{where}: not available there")
        return route

    # ================================================================= frames
    def _sec(self):
        if self._secoc is None:
            self._secoc = self._key_loader()
        return self._secoc

    def _encode(self, bus: str, signals: Mapping[str, int]):
        from rig import secoc

        enc = self._codec(bus).encoder("TEST_CMD")
        return enc.encode(signals, secoc=self._sec(), freshness=secoc.next_freshness(self.run_dir), timestamp=time.time())

    def send_test_cmd(self, bus: str, frames: list[dict[str, int]]) -> int:
        """Send TEST_CMD frames (signed now) on ``bus``; in arbitrating windows on the scheduled bus.

        Returns the number of frames sent; raises :class:`BusError` when the bus refuses them.
        """
        with self._tx_lock:
            lst = self._bus(bus)
            if self.sched is not None and bus == self.sched.bus and self.sched.arbitrating:
                return self._send_scheduled(lst, frames)
            for f in frames:
                self._send_one(lst.bus, bus, f)
            return len(frames)

    def _send_one(self, b, bus: str, signals: Mapping[str, int]) -> None:
        msg = self._encode(bus, signals)
        try:
            b.send(msg, timeout=1.0)
        except Exception as exc:  # CanOperationError while the broker is away, OSError on SocketCAN
            raise BusError(f'rig "{self.rig}": TEST_CMD not sent on {bus}: {exc}') from None

    def _send_scheduled(self, lst: _Listener, frames: list[dict[str, int]]) -> int:
        from rig.schedule import frame_time_s, worst_frame_s

        s = self.sched
        bus = s.bus
        pending = list(frames)
        worst = worst_frame_s(8, False, s.bitrate)
        deadline = time.monotonic() + 1.0
        b = lst.bus
        while pending:
            ref = lst.wait_ref(4 * s.cycle_s, REF_WAIT_S)
            if ref is None or time.monotonic() > deadline:
                break  # no time master: nothing to keep out of the way of
            start = ref.timestamp - frame_time_s(ref, s.bitrate)
            now = time.time()
            k = max(0, math.floor((now - start) / s.cycle_s))
            sent_here = False
            for _ in range(3):
                for w in s.arbitrating:
                    t_open = start + k * s.cycle_s + w.offset_s
                    t_close = start + k * s.cycle_s + w.end_s
                    if time.time() + worst > t_close:
                        continue
                    wait = t_open - time.time()
                    if wait > 0:
                        time.sleep(wait)
                    while pending and time.time() + worst <= t_close:
                        self._send_one(b, bus, pending.pop(0))
                        sent_here = True
                    if not pending:
                        break
                if not pending or sent_here:
                    break
                k += 1
        n = len(frames) - len(pending)
        for f in pending:  # no REF on the bus: send them as they are
            self._send_one(b, bus, f)
        return n + len(pending)

    def announce(self, frames: list[dict[str, int]]) -> str | None:
        """Send an announcement (TEST_CMD frames) on :meth:`announce_bus`; its bus, or None."""
        if not self.announce_enabled:
            return None
        bus = self.announce_bus()
        if bus is None:
            return None
        try:
            self.send_test_cmd(bus, frames)
        except RigError as exc:
            self.errors.append(f"announcement not sent: {exc}")
            log.warning("announcement not sent: %s", exc)
            return None
        return bus

    # ================================================================= rig state
    def _processes(self) -> dict[str, Any]:
        return self.control.status().get("processes") or {}

    def node_pid(self, node: str) -> int | None:
        p = self._processes().get(node) or {}
        pid = p.get("pid")
        return int(pid) if isinstance(pid, int) else None

    def metrics(self, node: str) -> dict[str, Any] | None:
        """The node's metrics file (``RUN_DIR/metrics/NODE.json``), or None."""
        from rig.supervisor import read_json

        return read_json(self.run_dir / "metrics" / f"{node}.json")

    def _rigbus(self, bus: str, request: dict) -> dict:
        from rig.bus import rigbus_control

        return rigbus_control(self.rig, bus, request, run_root=self.cfg.rig.run_root)

    # ================================================================= inject
    def inject(self, req: FaultRequest, *, at_s: float | None = None) -> str:
        """Inject ``req`` now (or in ``at_s`` seconds); return a one-line description.

        Raises :class:`UsageError` when the rig cannot apply it, :class:`rig.supervisor.NotUp`
        when the rig is not up, :class:`BusError` when a bus or broker refuses.
        """
        route = self.check(req)
        key = fault_key(req.fault, req.target)
        if at_s is not None:
            if not math.isfinite(at_s) or at_s < 0:
                raise UsageError(f"{req.describe()}: at: expected a delay >= 0 s, got {at_s}")
            if at_s > 0:
                return self._schedule(req, route, at_s)
        if route == "plant":
            return self._inject_frames(req, self.harness_bus(), "the plant")
        if route == "runtime":
            return self._inject_frames(req, self.node_bus(req.target.name), req.target.name)
        if route == "supervisor" and req.fault.name == "kill":
            return self._kill(req)
        held = self._make_held(req, route, time.monotonic())
        if held is None:
            return self._apply_permanent(req, route)
        return self._start_held(held)

    def _schedule(self, req: FaultRequest, route: str, at_s: float) -> str:
        """An injection ``at_s`` from now, done by the background thread."""
        key = fault_key(req.fault, req.target)
        t0 = time.monotonic() + at_s
        if route in ("plant", "runtime") or req.fault.name == "kill":
            def fire() -> str:
                if route == "plant":
                    return self._inject_frames(req, self.harness_bus(), "the plant")
                if route == "runtime":
                    return self._inject_frames(req, self.node_bus(req.target.name), req.target.name)
                return self._kill(req)

            h = _Held(key, req, t0, None, fire, lambda: None, once=True)
        else:
            h = self._make_held(req, route, t0)
            if h is None:  # a permanent fault, applied late
                h = _Held(key, req, t0, None, lambda: self._apply_permanent(req, route), lambda: None, once=True)
        self._replace_held(key)
        with self._cond:
            self._held[key] = h
            self._ensure_thread()
            self._cond.notify_all()
        return f"{req.describe()}: in {at_s:g} s"

    def _inject_frames(self, req: FaultRequest, bus: str, who: str) -> str:
        key = fault_key(req.fault, req.target)
        node = self.plant_node() if req.fault.owner == "plant" else req.target.name
        self._before[key] = self._snapshot(node, bus)
        frames = encode_request(req)
        t = time.time()
        self.send_test_cmd(bus, frames)
        self._sent_t[key] = t
        return f"{req.describe()}: sent to {who} on {bus} ({len(frames)} TEST_CMD frame{'s' if len(frames) > 1 else ''})"

    def _snapshot(self, node: str | None, bus: str | None) -> dict[str, Any]:
        """What the target says before a command: its metrics counters, the last FAULT_MASK."""
        snap: dict[str, Any] = {"t": time.time()}
        m = self.metrics(node) if node else None
        if m:
            st = m.get("status") if isinstance(m.get("status"), dict) else {}
            snap["test_cmd"] = dict(st.get("test_cmd") or {})
            snap["cmd_refused"] = (m.get("counts") or {}).get("cmd_refused")
        if bus and bus == self.harness_bus():
            snap["mask"] = None
            try:
                lst = self._bus(bus)
            except RigError:
                return snap
            st = lst.latest_status()
            if (st is None or time.time() - st[0] > 0.5) and self.read_back:
                st = lst.wait_status(time.time() - 0.5, PLANT_STATUS_WAIT_S)
            snap["mask"] = st[1] if st is not None else None
        return snap

    def _kill(self, req: FaultRequest) -> str:
        node = req.target.name
        r = self.control.signal(node, "KILL")
        self._sent_t[fault_key(req.fault, req.target)] = time.time()
        self._before[fault_key(req.fault, req.target)] = {"pid": r.get("pid")}
        bus = self.announce(encode_request(req))
        restart = getattr(self.cfg.nodes.get(node), "restart", True)
        tail = "the supervisor restarts it" if restart else "restart = false: it stays down"
        return f"kill on {node}: SIGKILL sent to pid {r.get('pid')} ({tail}){self._announced(bus)}"

    @staticmethod
    def _announced(bus: str | None) -> str:
        return f"; announced on {bus}" if bus else ""

    # ----------------------------------------------------------------- supervisor / broker
    def _actions(self, req: FaultRequest, route: str):
        """(apply, remove, tick, tick_s) for a supervisor or broker fault."""
        spec, t = req.fault, req.target
        name = spec.name
        if route == "supervisor":  # stop
            node = t.name
            state: dict[str, Any] = {}

            def apply() -> str:
                r = self.control.signal(node, "STOP")
                state["pid"] = r.get("pid")
                return f"SIGSTOP sent to pid {r.get('pid')}"

            def remove() -> None:
                try:
                    self.control.signal(node, "CONT")
                except UsageError as exc:  # it died meanwhile: nothing to continue
                    log.info("stop on %s: SIGCONT not sent: %s", node, exc)

            return apply, remove, None, 0.0
        if t.kind == "node":  # bus_off of one node's controller
            node = t.name
            bus = self.node_controller_bus(node)
            st: dict[str, Any] = {}

            def apply() -> str:
                pid = self.node_pid(node)
                if pid is None:
                    raise UsageError(f"bus_off on {node}: {node} is not running")
                r = self._rigbus(bus, {"op": "bus_off", "target": pid, "on": True})
                st["pid"] = pid
                return f"{node}'s controller on {bus} (pid {pid}, client {', '.join(map(str, r.get('clients', [])))}) forced bus-off"

            def remove() -> None:
                pid = st.get("pid")
                if pid is None:
                    return
                try:
                    self._rigbus(bus, {"op": "bus_off", "target": pid, "on": False})
                except BusError as exc:  # the node restarted (new pid, not bus-off) or the broker is gone
                    log.info("bus_off on %s: recovery not sent: %s", node, exc)

            return apply, remove, None, 0.0
        bus = t.name
        if name in ("drop", "corrupt", "delay"):
            field_ = {"drop": "drop_pct", "corrupt": "corrupt_pct", "delay": "delay_ms"}[name]
            unit = " ms" if name == "delay" else " %"

            def apply() -> str:
                r = self._rigbus(bus, {"op": "fault", field_: float(req.value)})
                got = (r.get("faults") or {}).get(field_)
                return f"broker of {bus}: {field_} = {_fmt(got)}"

            def remove() -> None:
                try:
                    self._rigbus(bus, {"op": "fault", field_: 0.0})
                except BusError as exc:
                    log.info("%s on %s: not removed: %s", name, bus, exc)

            del unit
            return apply, remove, None, 0.0
        if name == "error_frames":
            acc = {"n": 0.0, "t": None, "sent": 0}
            rate = float(req.value or 0.0)

            def apply() -> str:
                acc["t"] = time.monotonic()
                return f"broker of {bus}: error frames at {_fmt(rate)}/s"

            def tick(now: float) -> None:
                last = acc["t"] if acc["t"] is not None else now
                acc["n"] += rate * max(0.0, now - last)
                acc["t"] = now
                n = int(acc["n"])
                if n >= 1:
                    n = min(n, 10000)
                    self._rigbus(bus, {"op": "error_frames", "count": n})
                    acc["n"] -= n
                    acc["sent"] += n

            def remove() -> None:
                acc["t"] = None

            apply.acc = acc  # type: ignore[attr-defined]
            return apply, remove, tick, TICK_S
        if name == "bus_off":  # the whole bus
            forced: set[int] = set()

            def sweep() -> int:
                n = 0
                for c in self._rigbus(bus, {"op": "clients"}).get("clients") or []:
                    if c.get("pid") == os.getpid() or c.get("bus_off") or c.get("id") in forced:
                        continue
                    try:
                        self._rigbus(bus, {"op": "bus_off", "target": int(c["id"]), "on": True})
                    except BusError:
                        continue  # it left meanwhile
                    forced.add(int(c["id"]))
                    n += 1
                return n

            def apply() -> str:
                n = sweep()
                return f"broker of {bus}: {n} controller{'s' if n != 1 else ''} forced bus-off"

            def tick(now: float) -> None:
                sweep()

            def remove() -> None:
                for cid in sorted(forced):
                    try:
                        self._rigbus(bus, {"op": "bus_off", "target": cid, "on": False})
                    except BusError:
                        pass  # the client left
                forced.clear()

            return apply, remove, tick, BUS_OFF_SWEEP_S
        raise UsageError(f"{spec.name} on {t.name}: no way to apply it")  # pragma: no cover - catalogue is closed

    def _needs_holder(self, req: FaultRequest) -> bool:
        if req.duration_ms or req.intermittent:
            return True
        return req.fault.name == "error_frames" or (req.fault.name == "bus_off" and req.target.kind == "bus")

    def _make_held(self, req: FaultRequest, route: str, t_start: float) -> _Held | None:
        if not self._needs_holder(req):
            return None
        apply, remove, tick, tick_s = self._actions(req, route)
        t_end = t_start + req.duration_ms / 1000.0 if req.duration_ms else None
        return _Held(fault_key(req.fault, req.target), req, t_start, t_end, apply, remove, tick, tick_s or TICK_S)

    def _entry(self, req: FaultRequest, route: str, detail: str, *, held: _Held | None) -> dict[str, Any]:
        now = time.time()
        e = req.as_dict()
        from rig.supervisor import supervisor_pid

        e.update(owner=req.fault.owner, route=route, since=now, detail=detail,
                 until=(now + req.duration_ms / 1000.0) if req.duration_ms else None,
                 pid=os.getpid() if held is not None else None, supervisor_pid=supervisor_pid(self.run_dir))
        if req.target.kind == "node":
            try:
                e["node_pid"] = self.node_pid(req.target.name)
            except RigError:
                e["node_pid"] = None
        return e

    def _apply_permanent(self, req: FaultRequest, route: str) -> str:
        """A supervisor or broker fault that stays until cleared, applied now."""
        key = fault_key(req.fault, req.target)
        self._replace_held(key)
        apply, remove, _tick, _ = self._actions(req, route)
        bus = None
        if route == "broker":
            bus = self.announce(encode_request(req))
            try:
                detail = apply()
            except BaseException:
                if bus:  # close the stamp of a fault that did not happen
                    self.announce([encode_clear(req.fault, req.target)])
                raise
        else:
            detail = apply()
            bus = self.announce(encode_request(req))
        self._sent_t[key] = time.time()
        self.registry.put(key, self._entry(req, route, detail, held=None))
        return f"{req.describe()}: {detail}{self._announced(bus)}"

    def _start_held(self, h: _Held) -> str:
        """Apply a held fault for the first time here (errors reach the caller), then hand it over."""
        req = h.req
        self._replace_held(h.key)
        bus = self._first_apply(h)
        with self._cond:
            self._held[h.key] = h
            self._ensure_thread()
            self._cond.notify_all()
        timing = []
        if req.duration_ms:
            timing.append(f"for {_fmt(req.duration_ms / 1000.0)} s")
        if req.intermittent:
            timing.append(f"intermittent {_fmt(req.on_ms)}/{_fmt(req.off_ms)} ms")
        held = f"held by this process ({', '.join(timing)})" if timing else "held by this process"
        return f"{req.describe()}: {h.detail}; {held}{self._announced(bus)}"

    def _first_apply(self, h: _Held) -> str | None:
        req = h.req
        route = route_of(req.fault)
        bus = None
        if route == "broker":
            bus = self.announce(encode_request(req))
        h.detail = h.apply()
        h.applied = True
        h.started = True
        now = time.monotonic()
        h.next_tick = now + h.tick_s
        h.next_check = now + REGISTRY_CHECK_S
        if route != "broker":
            bus = self.announce(encode_request(req))
        h.announced = True
        self._sent_t[h.key] = time.time()
        self.registry.put(h.key, self._entry(req, route, h.detail, held=h))
        return bus

    def _replace_held(self, key: str) -> None:
        """End a held fault of the same key (a new injection replaces it), quietly."""
        with self._job_lock:
            with self._cond:
                old = self._held.pop(key, None)
            if old is None:
                return
            old.ended = old.ended or "replaced"
            old.done = True
            if old.applied:
                try:
                    old.remove()
                except RigError as exc:
                    log.warning("%s: not removed: %s", key, exc)
                old.applied = False

    # ----------------------------------------------------------------- the thread
    def _ensure_thread(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._stopping = False
            self._thread = threading.Thread(target=self._run, name="rig-fault-injector", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cond:
                if self._stopping:
                    return
                now = time.monotonic()
                jobs = [h for h in self._held.values() if not h.done]
                nxt = min((h.next_event(now) for h in jobs), default=now + 1.0)
                if nxt > now:
                    self._cond.wait(min(nxt - now, 1.0))
                    continue
            for h in jobs:
                try:
                    with self._job_lock:
                        self._step(h, time.monotonic())
                except Exception as exc:  # a refused request must not end the thread
                    msg = f"{h.key}: {exc}"
                    h.error = msg
                    h.ended = h.ended or "error"
                    self.errors.append(msg)
                    log.warning("%s", msg)
                    if not isinstance(exc, RigError) or h.once:
                        h.done = True
                    if h.done and h.applied:
                        with self._job_lock:
                            try:
                                h.remove()
                            except Exception:  # best effort: report the first error only
                                pass
                            h.applied = False
            with self._cond:
                for k in [k for k, h in self._held.items() if h.done]:
                    del self._held[k]
                self._cond.notify_all()

    def _step(self, h: _Held, now: float) -> None:
        if h.done or now < h.t_start:
            return
        if h.once:
            h.done = True
            h.detail = h.apply()
            return
        if not h.started:
            self._first_apply(h)
            return
        if now >= h.next_check:
            h.next_check = now + REGISTRY_CHECK_S
            e = self.registry.read().get(h.key)
            if e is None:
                # cleared by another process (it announced the clearance)
                if h.applied:
                    h.remove()
                    h.applied = False
                h.ended = "elsewhere"
                h.done = True
                return
            if e.get("pid") != os.getpid():
                # injected again by another process, which holds it now
                h.applied = False
                h.ended = "replaced"
                h.done = True
                return
        if h.t_end is not None and now >= h.t_end:
            h.ended = "time"
            self._end(h, announce=True)
            return
        want = h.wanted(now)
        if want and not h.applied:
            h.apply()
            h.applied = True
            h.toggles += 1
            h.next_tick = now + h.tick_s
        elif not want and h.applied:
            h.remove()
            h.applied = False
            h.toggles += 1
        if h.applied and h.tick is not None and now >= h.next_tick:
            h.next_tick = now + h.tick_s
            h.tick(now)

    def _end(self, h: _Held, *, announce: bool) -> str | None:
        """Remove a held fault for good: remove, registry, announce the clearance."""
        h.done = True
        if h.applied:
            h.remove()
            h.applied = False
        self.registry.pop(h.key)
        if announce and h.announced:
            return self.announce([encode_clear(h.req.fault, h.req.target)])
        return None

    def holding(self, spec: FaultSpec | None = None, target: Target | None = None) -> list[_Held]:
        """The faults held by this injector now (optionally one)."""
        with self._cond:
            hs = [h for h in self._held.values() if not h.done]
        if spec is not None and target is not None:
            hs = [h for h in hs if h.key == fault_key(spec, target)]
        return hs

    def wait_held(self, spec: FaultSpec, target: Target, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a held fault to end; True when it has."""
        key = fault_key(spec, target)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                h = self._held.get(key)
                if h is None or h.done:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)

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
        route = self.check(req)
        key = fault_key(spec, target)
        if spec.name == "kill":
            raise UsageError(f"kill on {target.name}: a one-shot fault, nothing to clear")
        if route in ("plant", "runtime"):
            with self._job_lock:
                with self._cond:
                    h = self._held.pop(key, None)  # a delayed injection not sent yet
                if h is not None:
                    h.ended = "cleared"
                    h.done = True
            bus = self.harness_bus() if route == "plant" else self.node_bus(target.name)
            node = self.plant_node() if route == "plant" else target.name
            self._before[key] = self._snapshot(node, bus)
            t = time.time()
            self.send_test_cmd(bus, [encode_clear(spec, target)])
            self._sent_t[key] = t
            who = "the plant" if route == "plant" else target.name
            return f"{spec.name} on {target.name}: clear sent to {who} on {bus}"
        with self._job_lock:
            with self._cond:
                h = self._held.pop(key, None)
            if h is not None:
                was_pending = not h.started
                h.ended = "cleared"
                h.done = True
                if was_pending:
                    self.registry.pop(key)
                    return f"{spec.name} on {target.name}: pending injection cancelled"
                bus = self._end(h, announce=True)
                self._sent_t[key] = time.time()
                return f"{spec.name} on {target.name}: cleared{self._announced(bus)}"
        entry = self.registry.pop(key)
        _apply, remove, _t, _ = self._actions(req, route)
        if spec.name == "bus_off" and target.kind == "bus":
            self._recover_all(target.name)
        elif spec.name == "bus_off":
            self._recover_node(target.name, entry)
        else:
            remove()
        self._sent_t[key] = time.time()
        bus = self.announce([encode_clear(spec, target)])
        held_by = ""
        if entry and entry.get("pid") not in (None, os.getpid()):
            held_by = f" (it was held by pid {entry['pid']}, which lets go)"
        return f"{spec.name} on {target.name}: cleared{held_by}{self._announced(bus)}"

    def _recover_all(self, bus: str) -> int:
        """Bring every bus-off client of ``bus`` back; returns how many."""
        n = 0
        try:
            clients = self._rigbus(bus, {"op": "clients"}).get("clients") or []
        except BusError:
            return 0
        for c in clients:
            if c.get("bus_off"):
                try:
                    self._rigbus(bus, {"op": "bus_off", "target": int(c["id"]), "on": False})
                    n += 1
                except BusError:
                    pass
        return n

    def _recover_node(self, node: str, entry: dict | None) -> None:
        bus = self.node_controller_bus(node)
        pids = {p for p in ((entry or {}).get("node_pid"), self.node_pid(node)) if isinstance(p, int)}
        try:
            clients = self._rigbus(bus, {"op": "clients"}).get("clients") or []
        except BusError:
            return
        for c in clients:
            if c.get("bus_off") and c.get("pid") in pids:
                try:
                    self._rigbus(bus, {"op": "bus_off", "target": int(c["id"]), "on": False})
                except BusError:
                    pass

    def clear_all(self) -> str:
        """Clear every fault: held ones, the brokers', stopped nodes, the plant's and the nodes'."""
        parts = []
        with self._job_lock:
            with self._cond:
                held = list(self._held.values())
                self._held.clear()
            for h in held:
                h.ended = "cleared"
                h.done = True
                if h.applied:
                    try:
                        h.remove()
                    except RigError as exc:
                        self.errors.append(f"{h.key}: {exc}")
                    h.applied = False
        entries = self.registry.pop_all()
        # the brokers' faults first, so that the clear-all frames are not dropped
        for b in self.cfg.bus:
            if self.backend(b) != "rigbus" or not self._reachable(b):
                continue
            try:
                self._rigbus(b, {"op": "fault", "clear": True})
                n = self._recover_all(b)
            except BusError as exc:
                self.errors.append(str(exc))
                continue
            parts.append(f"broker of {b}" + (f" ({n} bus-off)" if n else ""))
        resumed = []
        try:
            procs = self._processes()
        except RigError:
            procs = {}
        stopped = {k.split("/", 1)[1] for k, e in entries.items() if e.get("fault") == "stop"}
        stopped |= {n for n, p in procs.items() if p.get("suspended")}
        for n in sorted(stopped):
            try:
                self.control.signal(n, "CONT")
                resumed.append(n)
            except RigError:
                pass
        if resumed:
            parts.append(f"resumed {', '.join(resumed)}")
        sent = []
        hb = self.harness_bus()
        t = time.time()
        if hb is not None and self._reachable(hb):
            self._before["*"] = self._snapshot(self.plant_node(), hb)
            self.send_test_cmd(hb, [encode_clear_all()])
            sent.append(hb)
        nb = self.sched.bus if self.sched is not None else None
        if nb is not None and nb != hb and self._has_test_cmd(nb) and self._reachable(nb):
            self.send_test_cmd(nb, [encode_clear_all()])
            sent.append(nb)
        self._sent_t["*"] = t
        if sent:
            parts.append(f"TEST_CMD clear_all on {', '.join(sent)}")
        return "all faults cleared: " + ("; ".join(parts) if parts else "nothing to clear")

    # ================================================================= what is active
    def active(self) -> list[dict[str, Any]]:
        """Every fault in force in the rig, from the targets' own reports.

        Each entry: ``fault, code, owner, target, target_code, source`` (``plant``, ``runtime``,
        ``supervisor``, ``broker``), ``active`` (in effect now; an intermittent fault in its off
        phase is False), ``value, value2, duration_ms, on_ms, off_ms``, ``since`` and ``until``
        (Unix time or None), ``held_by`` (pid of the process keeping its timing, or None),
        ``stale`` (the report is older than 2 s) and ``detail``.
        """
        from rig.supervisor import supervisor_pid

        out: list[dict[str, Any]] = []
        sup = supervisor_pid(self.run_dir)
        # entries of an earlier run of the rig (another supervisor) say nothing about this one
        reg = {k: e for k, e in self.registry.read().items() if e.get("supervisor_pid") in (None, sup)}
        try:
            procs = self._processes()
        except RigError:
            procs = {}
        now = time.time()
        cat = self.catalogue

        def tgt(code: Any) -> Target | None:
            try:
                return cat.target(int(code))
            except (FaultRejected, TypeError, ValueError):
                return None

        def spec_of(code: Any) -> FaultSpec | None:
            try:
                return cat.fault_by_code(int(code))
            except (FaultRejected, TypeError, ValueError):
                return None

        for node, p in procs.items():
            if p.get("kind") != "node":
                continue
            m = self.metrics(node)
            if not m or (p.get("pid") is not None and m.get("pid") not in (None, p.get("pid"))):
                continue
            stale = now - float(m.get("t") or 0.0) > METRICS_STALE_S
            for f in m.get("faults") or []:
                if not isinstance(f, dict):
                    continue
                s = spec_of(f.get("code"))
                t = tgt(self.cfg.nodes[node].node_id) if node in self.cfg.nodes else None
                out.append({
                    "fault": s.name if s else f.get("name"), "code": f.get("code"), "owner": "node",
                    "target": node, "target_code": t.code if t else None, "source": "runtime",
                    "active": bool(f.get("active")), "value": f.get("value"), "value2": f.get("value2"),
                    "duration_ms": ((f["until"] - f["since"]) * 1000.0) if f.get("until") and f.get("since") else 0.0,
                    "on_ms": f.get("on_ms"), "off_ms": f.get("off_ms"), "since": f.get("since"),
                    "until": f.get("until"), "held_by": None, "stale": stale, "detail": "",
                })
            st = m.get("status")
            if isinstance(st, dict) and isinstance(st.get("faults"), list) and "fault_mask" in st:
                for f in st["faults"]:
                    if not isinstance(f, dict):
                        continue
                    start = f.get("start_s")
                    dur = float(f.get("duration_ms") or 0.0)
                    d = ""
                    if f.get("live") and not f.get("effective"):
                        d = "intermittent: off"
                    elif not f.get("live"):
                        d = "pending"
                    if f.get("captured") is not None:
                        tt = tgt(f.get("target_code"))
                        where = "piston held at" if (tt and tt.kind == "actuator") else "output frozen at"
                        unit = "mm" if (tt and tt.kind == "actuator") else (tt.unit if tt else "")
                        d = (d + "; " if d else "") + f"{where} {_fmt(f.get('captured'))} {unit}".rstrip()
                    out.append({
                        "fault": f.get("fault"), "code": f.get("code"), "owner": "plant",
                        "target": f.get("target"), "target_code": f.get("target_code"), "source": "plant",
                        "active": bool(f.get("effective")), "value": f.get("value"), "value2": f.get("value2"),
                        "duration_ms": dur, "on_ms": f.get("on_ms"), "off_ms": f.get("off_ms"),
                        "since": start, "until": (start + dur / 1000.0) if (dur and start is not None) else None,
                        "held_by": None, "stale": stale, "detail": d, "node": node,
                    })
        for node, p in procs.items():
            if p.get("suspended"):
                e = reg.get(f"stop/{node}") or {}
                t = cat.target(node) if node in cat.target_names() else None
                out.append(self._reg_row(e, "stop", node, t, "supervisor", procs, active=True,
                                         detail=f"pid {p.get('pid')} stopped (SIGSTOP)"))
        for b in self.cfg.bus:
            if self.backend(b) != "rigbus" or not self._reachable(b):
                continue
            try:
                st = self._rigbus(b, {"op": "stats"}).get("stats") or {}
                clients = self._rigbus(b, {"op": "clients"}).get("clients") or []
            except BusError:
                continue
            flts = st.get("faults") or {}
            t = cat.target(b) if b in cat.target_names() else None
            for name, field_, unit in (("drop", "drop_pct", "%"), ("corrupt", "corrupt_pct", "%"), ("delay", "delay_ms", "ms")):
                v = flts.get(field_)
                if v:
                    e = reg.get(f"{name}/{b}") or {}
                    out.append(self._reg_row(e, name, b, t, "broker", procs, active=True, value=float(v),
                                             detail=f"{field_} = {_fmt(v)}"))
            off = [c for c in clients if c.get("bus_off")]
            pid_node = {p.get("pid"): n for n, p in procs.items() if p.get("pid")}
            nodes_off = []
            for c in off:
                n = pid_node.get(c.get("pid"))
                if n is not None and self.node_controller_bus(n) == b:
                    nodes_off.append(n)
            for n in nodes_off:
                e = reg.get(f"bus_off/{n}") or {}
                out.append(self._reg_row(e, "bus_off", n, cat.target(n) if n in cat.target_names() else None,
                                         "broker", procs, active=True, detail=f"controller on {b} bus-off"))
            rest = [c for c in off if pid_node.get(c.get("pid")) not in nodes_off]
            e = reg.get(f"bus_off/{b}")
            if e is not None or rest:
                out.append(self._reg_row(e or {}, "bus_off", b, t, "broker", procs, active=bool(rest),
                                         detail=f"{len(rest)} of {len(clients)} controllers bus-off"))
            e = reg.get(f"error_frames/{b}")
            if e is not None:
                out.append(self._reg_row(e, "error_frames", b, t, "broker", procs,
                                         active=self._holder_alive(e),
                                         detail=f"{(st.get('errors') or {}).get('injected_error_frames', 0)} injected"))
        seen = {(r["fault"], r["target"]) for r in out}
        for key, e in reg.items():
            k = (e.get("fault"), e.get("target"))
            if k in seen or not self._holder_alive(e):
                continue  # what no target reports is not in force (unless a live holder has it off now)
            t = tgt(e.get("target_code"))
            out.append(self._reg_row(e, str(e.get("fault")), str(e.get("target")), t, str(e.get("route") or "?"),
                                     procs, active=False, detail="off phase"))
        return out

    @staticmethod
    def _holder_alive(e: Mapping[str, Any]) -> bool:
        from rig.supervisor import pid_alive

        pid = e.get("pid")
        return isinstance(pid, int) and pid_alive(pid)

    def _reg_row(self, e: Mapping[str, Any], fault: str, target: str, t: Target | None, source: str,
                 procs: Mapping[str, Any], *, active: bool, value: float | None = None, detail: str = "") -> dict:
        s = None
        for f in self.catalogue.faults():
            if f.name == fault and (t is None or f.applies_to(t)):
                s = f
                break
        held = e.get("pid") if self._holder_alive(e) else None
        if e.get("pid") and held is None:
            detail = (detail + "; " if detail else "") + f"its holder (pid {e.get('pid')}) is gone"
        return {
            "fault": fault, "code": s.code if s else e.get("code"), "owner": s.owner if s else e.get("owner"),
            "target": target, "target_code": t.code if t else e.get("target_code"), "source": source,
            "active": active, "value": value if value is not None else e.get("value"), "value2": e.get("value2"),
            "duration_ms": e.get("duration_ms") or 0.0, "on_ms": e.get("on_ms"), "off_ms": e.get("off_ms"),
            "since": e.get("since"), "until": e.get("until"), "held_by": held, "stale": False, "detail": detail,
        }

    def plant_status(self, timeout_s: float = 0.3) -> dict[str, Any] | None:
        """The newest PLANT_STATUS on the harness bus (waiting up to ``timeout_s``), decoded."""
        bus = self.harness_bus()
        if bus is None or not self._reachable(bus):
            return None
        if not self._codec(bus).has("PLANT_STATUS"):
            return None
        try:
            lst = self._bus(bus)
        except RigError:
            return None
        st = lst.latest_status()
        if st is None or time.time() - st[0] > 0.5:
            st = lst.wait_status(time.time() - 0.5, timeout_s)
        if st is None:
            return None
        names = [s.name for s in self.catalogue.faults() if st[1] >> s.code & 1]
        return {"t": st[0], "fault_mask": st[1], "active_faults": st[2], "faults": sorted(set(names), key=names.index)}

    # ================================================================= confirmation
    def confirm_inject(self, req: FaultRequest, timeout_s: float = 1.0) -> Confirmation:
        """Read back what the target made of the injection of ``req`` (just done)."""
        key = fault_key(req.fault, req.target)
        route = route_of(req.fault)
        t_sent = self._sent_t.get(key)
        before = self._before.get(key, {})
        if t_sent is None:
            return Confirmation(None, "nothing sent yet")
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        if route == "plant":
            return self._confirm_plant(req, t_sent, before, deadline, t0, inject=True)
        if route == "runtime":
            return self._confirm_runtime(req, t_sent, before, deadline, t0, inject=True)
        if req.fault.name == "kill":
            from rig.supervisor import pid_alive

            pid = before.get("pid")
            while isinstance(pid, int) and pid_alive(pid):
                if time.monotonic() > deadline:
                    return Confirmation(False, f"pid {pid} still alive {timeout_s:g} s after SIGKILL")
                time.sleep(0.02)
            return Confirmation(True, f"pid {pid} is gone", time.monotonic() - t0)
        if req.fault.name == "stop":
            pid = self.node_pid(req.target.name)
            if req.intermittent:
                return Confirmation(True, "the supervisor signalled it (intermittent: it stops and continues on time)")
            while True:
                if pid is not None and _proc_state(pid) == "T":
                    return Confirmation(True, f"pid {pid} is stopped (state T)", time.monotonic() - t0)
                if time.monotonic() > deadline:
                    return Confirmation(False, f"pid {pid} not in the stopped state within {timeout_s:g} s")
                time.sleep(0.02)
        # broker faults: the broker answered the request itself
        h = self._held.get(key)
        detail = h.detail if h is not None else ((self.registry.read().get(key) or {}).get("detail") or "")
        return Confirmation(True, f"the broker answered: {detail}" if detail else "the broker answered", 0.0)

    def confirm_clear(self, spec: FaultSpec, target: Target, timeout_s: float = 1.0) -> Confirmation:
        """Read back that a cleared fault is gone."""
        key = fault_key(spec, target)
        route = route_of(spec)
        t_sent = self._sent_t.get(key)
        if t_sent is None:
            return Confirmation(None, "nothing sent")
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        req = FaultRequest(spec, target)
        before = self._before.get(key, {})
        if route == "plant":
            return self._confirm_plant(req, t_sent, before, deadline, t0, inject=False)
        if route == "runtime":
            return self._confirm_runtime(req, t_sent, before, deadline, t0, inject=False)
        if spec.name == "stop":
            pid = self.node_pid(target.name)
            while pid is not None and _proc_state(pid) == "T":
                if time.monotonic() > deadline:
                    return Confirmation(False, f"pid {pid} still stopped {timeout_s:g} s after SIGCONT")
                time.sleep(0.02)
            return Confirmation(True, f"pid {pid} runs again" if pid else "the node is not running",
                                time.monotonic() - t0)
        still = [r for r in self.active() if r["fault"] == spec.name and r["target"] == target.name and r["active"]]
        if still:
            return Confirmation(False, f"the broker still reports it: {still[0].get('detail')}")
        return Confirmation(True, "the broker no longer reports it", time.monotonic() - t0)

    def confirm_clear_all(self, timeout_s: float = 1.0) -> Confirmation:
        """Read back that the plant and the nodes list no faults any more."""
        t_sent = self._sent_t.get("*")
        if t_sent is None:
            return Confirmation(None, "nothing sent")
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        try:
            running = {n for n, p in self._processes().items()
                       if p.get("kind") == "node" and p.get("pid") and not p.get("suspended")}
        except RigError:
            running = set()
        while True:
            left = [r for r in self.active() if r["source"] in ("plant", "runtime") and not r.get("stale")]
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
            m = self.metrics(n)
            if m and float(m.get("t") or 0.0) > t_sent + 0.002:
                out.add(n)
        return out

    def _confirm_plant(self, req: FaultRequest, t_sent: float, before: Mapping[str, Any], deadline: float,
                       t0: float, *, inject: bool) -> Confirmation:
        bus = self.harness_bus()
        node = self.plant_node()
        code, tcode = req.fault.code, req.target.code
        bit = 1 << code
        pre_mask = before.get("mask")
        pre_cmd = before.get("test_cmd") or {}
        lst = None
        try:
            lst = self._bus(bus)
        except RigError:
            pass
        while True:
            # PLANT_STATUS on the bus
            for _ts, mask, _n in (lst.statuses_after(t_sent) if lst is not None else ()):
                if inject and mask & bit and pre_mask is not None and not pre_mask & bit:
                    return Confirmation(True, f"PLANT_STATUS FAULT_MASK bit {code} ({req.fault.name}) set",
                                        time.monotonic() - t0)
                if not inject and not mask & bit:
                    return Confirmation(True, f"PLANT_STATUS FAULT_MASK bit {code} ({req.fault.name}) clear",
                                        time.monotonic() - t0)
            # the plant's metrics
            m = self.metrics(node) if node else None
            if m and float(m.get("t") or 0.0) > t_sent + 0.002:
                st = m.get("status") if isinstance(m.get("status"), dict) else {}
                cmd = st.get("test_cmd") or {}
                listed = [f for f in st.get("faults") or [] if isinstance(f, dict)
                          and f.get("code") == code and f.get("target_code") == tcode]
                if inject:  # this injection, not an earlier one of the same fault
                    listed = [f for f in listed if float(f.get("start_s") or 0.0) >= t_sent - 0.01]
                if cmd.get("refused", 0) > pre_cmd.get("refused", 0):
                    return Confirmation(False, f"refused by the plant: {st.get('last_refusal') or '?'}",
                                        time.monotonic() - t0)
                if inject and listed:
                    return Confirmation(True, f"the plant lists it ({'live' if listed[-1].get('live') else 'pending'})",
                                        time.monotonic() - t0)
                if inject and cmd.get("accepted", 0) > pre_cmd.get("accepted", 0):
                    return Confirmation(True, "accepted by the plant (already over)" if req.duration_ms
                                        else "accepted by the plant", time.monotonic() - t0)
                if not inject and not listed:
                    return Confirmation(True, "the plant no longer lists it", time.monotonic() - t0)
            if time.monotonic() > deadline:
                what = (f"no PLANT_STATUS with FAULT_MASK bit {code} and no plant metrics listing it"
                        if inject else "the plant still lists it")
                return Confirmation(False, f"{what} within {deadline - t0:g} s{self._not_run_hint(node)}")
            time.sleep(0.02)

    def _confirm_runtime(self, req: FaultRequest, t_sent: float, before: Mapping[str, Any], deadline: float,
                         t0: float, *, inject: bool) -> Confirmation:
        node = req.target.name
        code = req.fault.code
        pre_ref = before.get("cmd_refused")
        while True:
            m = self.metrics(node)
            if m and float(m.get("t") or 0.0) > t_sent + 0.002:
                listed = [f for f in m.get("faults") or [] if isinstance(f, dict) and f.get("code") == code]
                if inject:
                    listed = [f for f in listed if float(f.get("since") or 0.0) >= t_sent - 0.01]
                refused = (m.get("counts") or {}).get("cmd_refused")
                if inject and listed:
                    f = listed[-1]
                    return Confirmation(True, f"{node} lists it in its metrics ({'active' if f.get('active') else 'off phase'})",
                                        time.monotonic() - t0)
                if isinstance(refused, int) and isinstance(pre_ref, int) and refused > pre_ref:
                    return Confirmation(False, f"{node} refused the TEST_CMD (cmd_refused {pre_ref} -> {refused})",
                                        time.monotonic() - t0)
                if not inject and not listed:
                    return Confirmation(True, f"{node} no longer lists it", time.monotonic() - t0)
                if inject and req.duration_ms and time.time() > t_sent + req.duration_ms / 1000.0:
                    return Confirmation(None, f"over before {node}'s metrics could show it "
                                              f"({_fmt(req.duration_ms)} ms; metrics are written at 4 Hz)")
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
            p = self._processes().get(node)
        except RigError:
            return ""
        if p is None:
            return f"; {node} is not one of this rig's processes (rig up --only?)"
        if not p.get("pid"):
            return f"; {node} is not running (state {p.get('state')})"
        return ""

    # ================================================================= closing
    def close(self) -> None:
        """End the faults this injector still holds (announcing their clearance), close the buses."""
        if self._closed:
            return
        self._closed = True
        with self._cond:
            held = [h for h in self._held.values() if not h.done]
            self._held.clear()
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for h in held:
            h.ended = h.ended or "closed"
            if not h.started:
                continue
            try:
                self._end(h, announce=True)
            except RigError as exc:
                self.errors.append(f"{h.key}: {exc}")
        for lst in self._buses.values():
            lst.close()
        self._buses.clear()

    def __enter__(self) -> "LiveInjector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _proc_state(pid: int) -> str | None:
    """The state letter of a process (R, S, T, Z...) or None when it does not exist."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read().decode(errors="replace")
    except OSError:
        return None
    i = data.rfind(")")
    return data[i + 2: i + 3] if i >= 0 else None


__all__ = ["Confirmation", "LiveInjector", "Registry", "ROUTES", "RUNTIME_FAULTS", "SUPERVISOR_FAULTS",
           "fault_key", "route_of"]
