"""Scenario drivers: what a scenario needs from a rig, in lockstep (simulated time) or live.

:class:`LockstepDriver` runs the node objects in :class:`rig.lockstep.Lockstep`;
:class:`LiveDriver` runs the live rig (``rig up``, a recorder on every bus, authenticated
commands, the live fault injector for supervisor and broker faults). Both route faults with the
one fault router (:class:`rig.faults.route.Router`) and feed one :class:`~rig.scenario.trace.Trace`.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any
from collections.abc import Callable

import can

from rig import profile, rigctl
from rig.signals import deferred_interrupts
from rig.config import load_config
from rig.dbc import Codec
from rig.errors import RigError, UsageError
from rig.rundir import RunDir
from rig.scenario.spec import FaultAction
from rig.scenario.trace import Trace, design_values, member_ids


def _command_message() -> str:
    """The message of the profile's operator commands (:attr:`rig.profile.Commands.message`)."""
    cmds = profile.load().commands
    if cmds is None:
        raise UsageError(f"profile {profile.load().name!r} has no operator commands")
    return cmds.message


class Driver:
    """What a scenario needs from a rig: time, commands, faults, and metrics."""

    mode = "?"
    trace: Trace

    def start(self) -> None: ...
    def now(self) -> float: ...
    def advance(self, t_s: float) -> None: ...
    def command(self, signals: dict[str, float]) -> None: ...
    def fault(self, fa: FaultAction) -> str: ...
    def clear(self, what: str) -> str: ...
    def mark(self, text: str) -> None: ...
    def metrics(self) -> dict[str, dict]: ...
    def stop(self) -> None: ...


def _fault_request(cfg, fa: FaultAction):
    from rig import faults

    cat = faults.catalogue_for_config(cfg)
    return cat, cat.request(fa.name, fa.target, **fa.request_kwargs())


def _split_clear(cat, what: str):
    fault, _, target = what.partition("@")
    if not target:
        raise UsageError(f"clear {what!r}: expected FAULT@TARGET or \"all\"")
    return cat.resolve(fault, target)


def _fault_router(cfg, codecs: dict[str, Codec], scheduled_bus: str | None):
    """The fault router of a scenario's rig (:class:`rig.faults.route.Router`)."""
    from rig.faults.route import Router

    return Router(cfg, lambda bus: bus in codecs and codecs[bus].has("TEST_CMD"), scheduled_bus)


def _frame_route(router, req):
    """The route of a request carried by TEST_CMD frames, with its bus (None for the others)."""
    r = router.route(req)
    if not r.by_frame:
        return None
    if r.bus is None:
        router.check(req, backend=lambda bus: "rigbus")  # raises: names what is missing
    return r


class LockstepDriver(Driver):
    """The scenario in simulated time (:class:`rig.lockstep.Lockstep`)."""

    mode = "lockstep"

    def __init__(self, cfg, seed: int = 0, record: Path | None = None):
        from rig.lockstep import Lockstep

        self.cfg = cfg
        self.ls = Lockstep(cfg, seed=seed)
        self.codecs = {b: self.ls.codec(b) for b in cfg.bus}
        self.trace = Trace(self.codecs, design_values(cfg), member_ids=member_ids(cfg))
        self.ls.add_recorder(self.trace.on_frame)
        self._writer = None
        self._rec_path = record
        self._pending_restarts: list[tuple[float, str]] = []
        self.router = _fault_router(cfg, self.codecs, self.ls.sched.bus if self.ls.sched is not None else None)

    def start(self) -> None:
        if self._rec_path is not None:
            from rig.recorder import Recorder

            from rig.faults import catalogue_for_config

            self._writer = Recorder(self._rec_path, codecs=self.codecs, clock=lambda: self.ls.t, holdback_s=0.0,
                                    catalogue=catalogue_for_config(self.cfg))
            self.ls.add_recorder(lambda bus, t, msg: self._writer.record(msg, bus))
        # let the rig come up in simulated time (REF master elected, membership full, servos settled)
        self.ls.run_until(0.5)
        self.trace.t0 = self.ls.t

    def now(self) -> float:
        return self.ls.t - (self.trace.t0 or 0.0)

    def advance(self, t_s: float) -> None:
        self.ls.run_until((self.trace.t0 or 0.0) + t_s)

    def command(self, signals: dict[str, float]) -> None:
        self.ls.send(_command_message(), signals)

    def _send_test_cmds(self, bus: str, frames: list[dict]) -> None:
        for f in frames:
            self.ls.send("TEST_CMD", f, bus=bus)

    def fault(self, fa: FaultAction) -> str:
        from rig import faults

        cat, req = _fault_request(self.cfg, fa)
        route = _frame_route(self.router, req)
        if route is not None:
            self._send_test_cmds(route.bus, faults.encode_request(req))
        elif req.fault.name == "kill":
            node = req.target.name
            self.ls.kill(node)
            delay = self.cfg.supervisor.restart_backoff_s[0] if self.cfg.supervisor.restart_backoff_s else 0.2
            if self.cfg.nodes[node].restart:
                t_restart = self.ls.t + delay
                self.ls.at(t_restart, lambda n=node: self.ls.restart(n))
        else:
            raise UsageError(f"fault {req.fault.name} on {req.target.name}: not available in lockstep "
                             f"(it needs OS processes or the embedded broker; run without --lockstep)")
        if self._writer:
            self._writer.stamp("fault-inject", {"fault": req.fault.name, "target": req.target.name})
        return req.describe()

    def clear(self, what: str) -> str:
        from rig import faults

        cat = faults.catalogue_for_config(self.cfg)
        if what == "all":
            for bus in self.router.clear_all_buses():
                self._send_test_cmds(bus, [faults.encode_clear_all()])
            return "all faults cleared"
        spec, target = _split_clear(cat, what)
        route = self.router.route_of(spec, target)
        # a clear of a fault lockstep cannot apply goes on the scheduled bus, where nothing takes it
        bus = route.bus if route.by_frame and route.bus is not None else self.router.scheduled_bus
        self._send_test_cmds(bus, [faults.encode_clear(spec, target)])
        return f"{spec.name} on {target.name} cleared"

    def mark(self, text: str) -> None:
        if self._writer:
            self._writer.mark(text)

    def metrics(self) -> dict[str, dict]:
        out = {}
        for n in list(self.ls.shells) + list(self.ls.dead):
            try:
                out[n] = self.ls.metrics(n)
            except RigError:
                pass
        return out

    def stop(self) -> None:
        if self._writer is not None:
            self._writer.stop()
            self._writer = None


class LiveDriver(Driver):
    """The scenario on the live rig: real processes on the configured buses.

    It brings the rig up with ``rig up`` (unless ``attach``), records every bus through
    :class:`rig.recorder.Recorder`, sends authenticated MON_CMD and TEST_CMD frames, asks the
    supervisor for node faults (kill, stop) and the embedded broker for bus faults, and brings
    the rig down at the end if it brought it up. The rig it brings up is owned by this process
    (:mod:`rig.owner`): if the process dies before :meth:`stop`, the rig stops by itself.

    ``scratch``: the rig's name is this run's alone, so its run directory goes when the rig is
    down (its logs are copied to ``keep_logs`` first, when given): nothing is left behind.
    """

    mode = "hil"

    def __init__(self, cfg, rig: str, record: Path | None = None, attach: bool = False, bus: str | None = None,
                 progress: Callable[[str], None] | None = None, scratch: bool = False, keep_logs: Path | None = None):
        from rig import paths

        self.cfg = cfg
        self.rig = rig
        self.attach = attach
        self.scratch = scratch and not attach
        self.keep_logs = keep_logs
        self.bus_override = bus
        self.run_dir = paths.run_dir(rig, cfg.rig.run_root)
        self.rundir = RunDir(rig, self.run_dir)
        self.codecs = {b: Codec(cfg.bus[b].dbc_path, b) for b in cfg.bus}
        self.trace = Trace(self.codecs, design_values(cfg), member_ids=member_ids(cfg))
        self._rec_path = record
        self._writer = None
        self._buses: dict[str, can.BusABC] = {}
        self._notifiers: list[can.Notifier] = []
        self._up = False
        self._injector = None
        self._sched: tuple | None = None
        self.answers: list[dict] = []
        self.progress = progress or (lambda s: None)
        from rig.schedule import build_schedule

        try:
            scheduled_bus = build_schedule(cfg).bus
        except RigError:
            scheduled_bus = None
        self.router = _fault_router(cfg, self.codecs, scheduled_bus)

    def start(self) -> None:
        from rig.bus import open_bus

        if not self.attach:
            self.progress(f"rig up {self.rig}")
            self._up = True  # from here on stop() brings it down, even after a Ctrl-C in rig up
            try:
                # owned by this process: the rig stops when it dies, however (a timeout's SIGKILL)
                rigctl.up(Path(self.cfg.path).resolve(), name=self.rig, bus=self.bus_override or None,
                          owner=os.getpid())
            except RigError as exc:
                if isinstance(exc, rigctl.AlreadyUp):
                    self._up = False  # not ours: left alone
                msg = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
                raise RigError(f"rig up failed: {' / '.join(msg[:4])}") from None
        cfg = self.cfg
        if self.bus_override:
            cfg = load_config(self.run_dir / "rig.toml")
        if cfg.supervisor.realtime:
            # the recorder is a node of the rig too: give its threads a real-time priority below
            # the nodes', so that a loaded machine does not leave holes in the recording
            try:
                self._sched = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            except (OSError, AttributeError):
                self._sched = None
        for b in cfg.bus:
            self._buses[b] = open_bus(b, cfg.bus[b], rig=self.rig)
        if self._rec_path is not None:
            from rig.recorder import Recorder

            from rig.faults import catalogue_for_config

            self._writer = Recorder(self._rec_path, codecs=self.codecs, run_dir=self.run_dir,
                                    catalogue=catalogue_for_config(self.cfg))
        self._notifiers = [can.Notifier(b, [_BusTap(self, name)], timeout=0.05) for name, b in self._buses.items()]
        from rig import secoc

        self._secoc = secoc.SecOC(secoc.load_or_create_key(self.run_dir))
        # wait for the first REF so that the trace starts on a running schedule
        deadline = time.monotonic() + 5.0
        self.trace.t0 = time.time()
        while time.monotonic() < deadline and "REF" not in self.trace.series:
            time.sleep(0.02)
        self._wall0 = time.monotonic()
        self.trace.t0 = time.time()
        self.trace.series.clear()

    def now(self) -> float:
        return time.monotonic() - self._wall0

    def advance(self, t_s: float) -> None:
        while True:
            left = t_s - self.now()
            if left <= 0:
                return
            time.sleep(min(left, 0.05))
            if self._writer is not None:
                self._writer.tick()

    def _send(self, bus: str, name: str, signals: dict) -> None:
        from rig import secoc

        enc = self.codecs[bus].encoder(name)
        kw: dict[str, Any] = {}
        fresh = 0
        if enc.has_mac:
            fresh = secoc.next_freshness(self.run_dir)
            kw = {"secoc": self._secoc, "freshness": fresh}
        msg = enc.encode(signals, **kw)
        self._buses[bus].send(msg, timeout=1.0)
        # the recorder hears our own frames only through the bus echo; keep them in the trace too
        msg.timestamp = time.time()
        msg.channel = bus
        if self._writer is not None:
            self._writer.record(msg, bus)
        return fresh

    #: CORE_STATUS.CMD_RESULT codes after which a command is sent again (the core could not
    #: take it now), and how often. A command with no answer (the frame or every CORE_STATUS
    #: that carried the answer was lost) is sent again too: setpoint, law and F-hat commands
    #: carry absolute values, so a repeat of one that was taken changes nothing.
    RETRY_RESULTS = {None: "no answer", 2: "rate_limited", 9: "busy"}
    RETRIES = 4

    def command(self, signals: dict[str, float]) -> None:
        """Send MON_CMD and read the core's answer back from CORE_STATUS; a command the core
        could not take now (rate_limited, busy) is sent again after its minimum interval.
        The answers are kept in :attr:`answers` and the trace's events."""
        names = {int(k): v for k, v in self.codecs["dcs"].message("CORE_STATUS").get_signal_by_name("CMD_RESULT").choices.items()} \
            if self.codecs["dcs"].message("CORE_STATUS").get_signal_by_name("CMD_RESULT").choices else {}
        wait_s = max(0.25, getattr(getattr(self.cfg, "core", None), "min_cmd_interval_ms", 200.0) / 1000.0 + 0.05)
        for attempt in range(self.RETRIES + 1):
            fresh = self._send("dcs", _command_message(), signals)
            res = self._answer(fresh & 0xF, timeout_s=0.5)
            text = names.get(res, "no answer" if res is None else str(res))
            self.answers.append({"t_s": round(self.now(), 4), "signals": dict(signals), "result": text,
                                 "attempt": attempt + 1})
            if res not in self.RETRY_RESULTS:
                return
            if res is not None:  # (no answer: the 0.5 s of waiting for it were the pause)
                self.advance(self.now() + wait_s)

    def _answer(self, seq: int, timeout_s: float) -> int | None:
        """The CMD_RESULT of the first CORE_STATUS after now whose CMD_SEQ is ``seq``."""
        start = len(self.trace.series.get("CORE_STATUS", ([], []))[0])
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            ts, vs = self.trace.series.get("CORE_STATUS", ([], []))
            for s in vs[start:]:
                if int(s.get("CMD_SEQ", -1)) == seq and int(s.get("CMD_RESULT", 0)) != 0:
                    return int(s["CMD_RESULT"])
            time.sleep(0.005)
        return None

    def fault(self, fa: FaultAction) -> str:
        from rig import faults

        cat, req = _fault_request(self.cfg, fa)
        route = _frame_route(self.router, req)
        if route is not None:
            for f in faults.encode_request(req):
                self._send(route.bus, "TEST_CMD", f)
        else:
            # kill, stop and bus faults: the injector announces them as TEST_CMD on the dcs bus,
            # which the recorder stamps like any other injection
            self._live_injector().inject(req)
        return req.describe()

    def _live_injector(self):
        if self._injector is None:
            from rig.faults.injector import LiveInjector

            self._injector = LiveInjector(self.cfg, self.rig)
        return self._injector

    def clear(self, what: str) -> str:
        from rig import faults

        cat = faults.catalogue_for_config(self.cfg)
        if what == "all":
            for bus in self.router.clear_all_buses():
                self._send(bus, "TEST_CMD", faults.encode_clear_all())
            return "all faults cleared"
        spec, target = _split_clear(cat, what)
        route = self.router.route_of(spec, target)
        if route.by_frame and route.bus is not None:
            self._send(route.bus, "TEST_CMD", faults.encode_clear(spec, target))
        else:
            self._live_injector().clear(spec, target)
        return f"{spec.name} on {target.name} cleared"

    def on_frame(self, bus: str, msg: can.Message) -> None:
        """A frame heard on ``bus``: into the trace and the recording."""
        self.trace.on_frame(bus, msg.timestamp, msg)
        if self._writer is not None:
            self._writer.record(msg, bus)

    def mark(self, text: str) -> None:
        if self._writer:
            self._writer.mark(text)

    def metrics(self) -> dict[str, dict]:
        got = {n: self.rundir.metrics(n) for n in self.cfg.nodes}
        return {n: m for n, m in got.items() if m is not None}

    def stop(self) -> None:
        """Close the recording and the buses, bring the rig down: to the end, even through a
        Ctrl-C (held back until the rig is down, then raised)."""
        with deferred_interrupts():
            self._stop()

    def _stop(self) -> None:
        try:
            if self._injector is not None:  # ends any timed supervisor/bus fault it still holds
                self._injector.close()
                self._injector = None
            for n in self._notifiers:
                n.stop(timeout=1.0)
            self._notifiers = []
            if self._writer is not None:
                self._writer.stop()
        finally:
            for b in self._buses.values():
                try:
                    b.shutdown()
                except Exception:  # noqa: BLE001 - shutting down: nothing more to do with a bus
                    pass
            self._buses.clear()
            if self._sched is not None:
                try:
                    os.sched_setscheduler(0, self._sched[0], self._sched[1])
                except OSError:
                    pass
                self._sched = None
            if self._up:
                try:
                    rigctl.down(self.rundir)
                except rigctl.NotUp:
                    pass
                self._up = False
            if self.scratch:
                self._remove_run_dir()

    def _remove_run_dir(self) -> None:
        """Remove the run directory of a rig that was this run's alone (its logs kept if asked)."""
        import shutil

        logs = self.run_dir / "logs"
        if self.keep_logs is not None and logs.is_dir():
            shutil.copytree(logs, self.keep_logs, dirs_exist_ok=True)
        shutil.rmtree(self.run_dir, ignore_errors=True)


class _BusTap(can.Listener):
    """Feeds one bus's frames to the driver (its trace and recorder), under the bus's name."""

    def __init__(self, drv: LiveDriver, bus: str):
        self.drv = drv
        self.bus = bus

    def on_message_received(self, msg: can.Message) -> None:
        self.drv.on_frame(self.bus, msg)

    def on_error(self, exc: Exception) -> None:  # a bus error must not stop the recording
        self.drv.trace.bad += 1


__all__ = ["Driver", "LiveDriver", "LockstepDriver"]
