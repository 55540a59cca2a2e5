"""The supervisor of one rig: :class:`Supervisor` (see :mod:`rig.supervisor` for what it does).

Running it as a process (arguments, logging, its own priority) is :mod:`rig.supervisor.daemon`.
"""

from __future__ import annotations

import difflib
import logging
import os
import selectors
import signal
import subprocess
import time
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping

from rig import paths
from rig.config import RigConfig
from rig.control import ControlServer
from rig.errors import RigError, UsageError
from rig.owner import OwnerWatch
from rig.processes import (
    BrokerProcess,
    LaunchContext,
    ManagedProcess,
    NodeProcess,
    bus_backend,
    node_processes,
    rig_processes,
    write_effective_config,
)
from rig.standby import START_DELAY_S, Standby, StandbyPool, start_standby
from rig.proctable import Proc, RestartPolicy, parse_signal, signal_name
from rig.readiness import Readiness
from rig.rundir import RunDir, pid_alive, read_json, unlink, write_json_atomic

log = logging.getLogger("rig.supervisor")

#: Process states reported in ``supervisor.json`` and by ``rig status``.
STATES = ("starting", "running", "restarting", "stopped", "failed")
TICK_S = 0.1
STATE_PERIOD_S = 0.5


def locate(name: str | None = None, config: str | os.PathLike | None = None) -> tuple[str, Path]:
    """(rig name, run directory) of :meth:`rig.rundir.RunDir.find` (not created)."""
    rd = RunDir.find(name, config)
    return rd.rig, rd.path


def collect_status(rig: str, run_dir: Path) -> dict[str, Any]:
    """``rig status --json``: :meth:`rig.rundir.RunDir.status`. Raises :class:`NotUp`."""
    return RunDir(rig, run_dir).status()


# --------------------------------------------------------------------------- the supervisor
class Supervisor:
    """The supervisor of one rig.

    Parameters
    ----------
    cfg : RigConfig
        The source configuration (``rig up --config``).
    rig : str
        The rig's name (checked by :func:`rig.paths.rig_name`).
    only : set of str, optional
        Nodes to start instead of those with ``autostart = true``.
    bus_override : str, optional
        Backend that replaces every ``[bus.*].backend`` (``rig up --bus``).
    processes : callable, optional
        ``processes(ctx) -> [ManagedProcess, ...]``, the registry (default
        :func:`rig.processes.rig_processes`).
    env : mapping, optional
        The environment of the processes it starts (default ``os.environ``), to which
        ``RIG_NAME``, ``RIG_RUN_ROOT`` and ``PYTHONUNBUFFERED`` are added.
    owner : int, optional
        The pid of the process whose death stops the rig (:mod:`rig.owner`); None: none.
    """

    def __init__(
        self,
        cfg: RigConfig,
        rig: str,
        *,
        only: frozenset[str] | None = None,
        bus_override: str | None = None,
        processes: Callable[[LaunchContext], list[ManagedProcess]] = rig_processes,
        env: Mapping[str, str] | None = None,
        owner: int | None = None,
    ):
        self.source_cfg = cfg
        self.owner = owner
        self.registry = processes
        self.env = dict(os.environ if env is None else env)
        self.rig = paths.rig_name(rig, environ=self.env)
        self.only = only
        self.bus_override = bus_override
        self.sup = cfg.supervisor
        self.run_dir = paths.run_dir(self.rig, cfg.rig.run_root, environ=self.env)
        self.rundir = RunDir(self.rig, self.run_dir)
        self.policy = RestartPolicy(self.sup)
        self.procs: dict[str, Proc] = {}
        self.phase = "starting"
        self.started_wall = time.time()
        self._started_mono = time.monotonic()
        self.readiness = Readiness(self.rig, self.run_dir, self.sup.up_timeout_s, self._started_mono)
        self.control = ControlServer(self.rundir.sock_path, self.handle)
        #: Why the supervisor is stopping (a signal's name, "down request", "up failed"), or None.
        self.stop_request: str | None = None
        self._dirty = True
        self._last_state_write = 0.0
        self._ready_report: dict[str, Any] | None = None
        self._pid_fd: int | None = None
        self._sel: selectors.DefaultSelector | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._old_handlers: dict[int, Any] = {}
        self._old_wakeup: int = -1
        self.ctx: LaunchContext | None = None
        self.standbys = StandbyPool(self._start_standby)
        self._owner: OwnerWatch | None = None

    # ------------------------------------------------------------------ paths
    @property
    def sock_path(self) -> Path:
        return self.rundir.sock_path

    @property
    def state_path(self) -> Path:
        return self.rundir.state_path

    # ------------------------------------------------------------------ main
    def run(self, on_ready: Callable[[dict[str, Any]], None] | None = None) -> int:
        """Bring the rig up, supervise it until asked to stop, stop it. Returns the exit code.

        ``on_ready(report)`` is called once: when membership is full (``report["ok"]`` true) or
        when ``up_timeout_s`` passed or a node failed first (false; the rig is then torn down and
        1 is returned).
        """
        self._pid_fd = self.rundir.lock_pid_file()
        code = 0
        try:
            self._install_signals()
            self._watch_owner()
            self._prepare()
            assert self._sel is not None
            self.control.open(self._sel, "accept")
            self._start_all()
            code = self._loop(on_ready)
        finally:
            self._shutdown()
        return code

    def _prepare(self) -> None:
        (self.run_dir / "logs").mkdir(mode=0o700, exist_ok=True)
        metrics = self.run_dir / "metrics"
        metrics.mkdir(mode=0o700, exist_ok=True)
        for old in metrics.glob("*.json"):  # the previous run's: not this run's heartbeats
            unlink(old)
        cfg = write_effective_config(self.source_cfg, self.run_dir, bus_backend_override=self.bus_override)
        self.cfg = cfg
        self.ctx = LaunchContext(cfg=cfg, config_path=Path(cfg.path).resolve(), rig=self.rig, run_dir=self.run_dir, only=self.only)
        for spec in self.registry(self.ctx):
            self._add(spec)
        log.info(
            "rig %s: run dir %s, config %s, processes %s",
            self.rig, self.run_dir, self.ctx.config_path, ", ".join(self.procs),
        )

    def _add(self, spec: ManagedProcess) -> Proc:
        assert self.ctx is not None
        lp = spec.log_path(self.ctx)
        if lp.exists():
            os.replace(lp, lp.with_name(lp.name + ".1"))
        p = Proc(spec, lp, spec.metrics_path(self.ctx) if spec.heartbeat else None)
        self.procs[spec.name] = p
        return p

    def _start_all(self) -> None:
        brokers = [p for p in self.procs.values() if p.spec.kind == "broker" and not self.stop_request]
        for p in brokers:
            self._spawn(p)
        self._wait_brokers(brokers)
        for p in self.procs.values():
            if p.spec.kind != "broker" and not self.stop_request:
                self._spawn(p)

    def _wait_brokers(self, brokers: list[Proc]) -> None:
        """Wait (at most up_timeout_s) until every broker serves its socket, so no node starts its own."""
        deadline = time.monotonic() + self.sup.up_timeout_s
        while time.monotonic() < deadline and not self._check_owner():
            now = time.monotonic()
            self._reap(now)
            self._watchdog(now)
            if all(p.state != "starting" for p in brokers):
                return
            time.sleep(0.02)

    # ------------------------------------------------------------------ spawning
    def _env(self) -> dict[str, str]:
        return dict(self.env, RIG_NAME=self.rig, RIG_RUN_ROOT=str(self.run_dir.parent), PYTHONUNBUFFERED="1")

    def _start_standby(self, p: Proc) -> Standby:
        assert self.ctx is not None and isinstance(p.spec, NodeProcess)
        sb = start_standby(p, p.spec.standby_argv(self.ctx), self._env(), self.run_dir)
        log.info("%s: warm standby pid %d starting", p.name, sb.pid)
        self._dirty = True
        return sb

    def _spawn(self, p: Proc) -> None:
        assert self.ctx is not None
        sb = self.standbys.take(p.name)
        if sb is not None:
            if sb.go():
                p.took_over(sb.popen, time.time())
                self._dirty = True
                log.info("started %s pid %d: its warm standby took over", p.name, p.pid)
                self.standbys.schedule(p.name, time.monotonic())
                return
            sb.stop()  # it died just now: start afresh
        error = p.spawn(p.spec.argv(self.ctx), self._env(), self.run_dir)
        self._dirty = True
        if error is not None:
            log.error("%s: %s", p.name, error)
            return
        log.info("started %s pid %d", p.name, p.pid)

    # ------------------------------------------------------------------ the loop
    def _loop(self, on_ready) -> int:
        assert self._sel is not None
        ready_sent = False
        while not self.stop_request:
            for key, _ in self._sel.select(TICK_S):
                if key.data == "wake":
                    try:
                        os.read(self._wake_r, 512)  # type: ignore[arg-type]
                    except OSError:
                        pass
                elif key.data == "accept":
                    self.control.serve_one()
            if self._check_owner():
                break
            now = time.monotonic()
            self._reap(now)
            self._watchdog(now)
            self._escalate(now)
            self._restart_due(now)
            if self.standbys.tick(self.procs, now):
                self._dirty = True
            if not ready_sent:
                report = self.readiness.check(list(self.procs.values()), now)
                if report is not None:
                    ready_sent = True
                    if not self._report_ready(report, on_ready):
                        self.stop_request = "up failed"
                        return 1
            self._write_state()
        return 0

    def _report_ready(self, report: dict[str, Any], on_ready) -> bool:
        """Record the readiness report, tell ``on_ready``; whether the rig is up."""
        self._ready_report = report
        self.phase = "up" if report["ok"] else "failed"
        self._dirty = True
        if report["ok"]:  # the standbys start once the rig is up, one after another
            now = time.monotonic()
            wanted = [p for p in self.procs.values() if isinstance(p.spec, NodeProcess) and p.spec.standby]
            for i, p in enumerate(wanted):
                self.standbys.schedule(p.name, now, START_DELAY_S * (1 + i))
        self._write_state(force=True)
        if on_ready is not None:
            on_ready(report)
        return bool(report["ok"])

    def _reap(self, now: float) -> None:
        for p in self.procs.values():
            if p.adopted_pid is not None:
                if not pid_alive(p.adopted_pid):
                    log.warning("%s: adopted broker pid %d is gone", p.spec.name, p.adopted_pid)
                    p.adopted_pid = None
                    self.process_exited(p, 0, now, how="adopted broker exited")
                continue
            if p.popen is None or p.exit_recorded:
                continue
            rc = p.popen.poll()  # (or the returncode of an exit that an alive() check saw first)
            if rc is None:
                continue
            self.process_exited(p, rc, now)

    def process_exited(self, p: Proc, rc: int, now: float, how: str | None = None) -> None:
        """React to the exit of ``p`` (code ``rc``, or minus a signal number) at monotonic ``now``:
        a requested stop is ``stopped``, a requested restart starts it again, a broker whose bus a
        client's broker serves is adopted, anything else goes to the :class:`RestartPolicy`."""
        self._dirty = True
        ev = p.record_exit(rc, how)
        if ev.requested in ("stop", "down"):
            p.state = "stopped"
            log.info("%s stopped (%s)", p.name, ev.how)
            return
        if ev.requested == "restart":
            log.info("%s stopped for restart (%s)", p.name, ev.how)
            p.restarts += 1
            self._spawn(p)
            return
        if isinstance(p.spec, BrokerProcess) and self._adopt(p):
            return
        line = self.policy.after_crash(p, ev, now)
        if p.state == "restarting" and self.standbys.ready(p.name):
            p.next_start = now  # a warm standby is waiting: no backoff (the crash is still counted)
            log.warning("%s %s; its warm standby takes over now", p.name, p.reason)
            # at once, not at this pass's _restart_due after the watchdog's checks: the
            # supervisor runs below every node, and each step of its pass can wait for a CPU
            p.restarts += 1
            self._spawn(p)
            return
        if p.state == "failed":
            log.error("%s", line)
        else:
            log.warning("%s", line)

    def _adopt(self, p: Proc) -> bool:
        """A broker of ours that exited because a client's broker serves the bus: watch that one."""
        assert self.ctx is not None and isinstance(p.spec, BrokerProcess)
        try:
            other = int(p.spec.pid_path(self.ctx).read_text().strip())
        except (OSError, ValueError):
            return False
        if other == (p.popen.pid if p.popen else None) or not pid_alive(other) or not p.spec.sock_path(self.ctx).exists():
            return False
        p.adopted_pid = other
        p.state = "running"
        p.ever_ran = True
        p.reason = f"serving through broker pid {other}, which a client had started"
        # A client's broker runs with its starter's scheduling (a node's thread, a recorder at
        # normal priority): give it the brokers' own, above the nodes, or the nodes' real-time
        # load starves the bus they all wait on. The broker is one thread: its pid is enough.
        if p.spec.cpus:
            try:
                os.sched_setaffinity(other, set(p.spec.cpus))
            except (OSError, ValueError) as exc:
                p.reason += f"; CPU affinity {list(p.spec.cpus)} refused ({exc})"
        prio = p.spec.rt_priority
        if prio:
            try:
                os.sched_setscheduler(other, os.SCHED_FIFO, os.sched_param(prio))
                p.reason += f"; set to SCHED_FIFO {prio}"
            except (OSError, AttributeError) as exc:
                p.reason += f"; SCHED_FIFO {prio} refused ({exc})"
        log.info("%s: %s", p.spec.name, p.reason)
        return True

    def _restart_due(self, now: float) -> None:
        for p in self.procs.values():
            if p.state == "restarting" and p.next_start is not None and now >= p.next_start and not p.alive():
                p.restarts += 1
                self._spawn(p)

    def _watchdog(self, now: float) -> None:
        wall = time.time()
        for p in self.procs.values():
            if isinstance(p.spec, BrokerProcess) and p.state == "starting" and p.adopted_pid is None:
                self._broker_ready(p, now)
                continue
            if not p.spec.heartbeat or p.stopping or p.suspended or not p.alive():
                continue
            hb = p.heartbeat_mtime()
            fresh = hb is not None and p.started_wall is not None and hb >= p.started_wall - 0.001
            if p.state == "starting":
                if fresh and self._metrics_pid(p) == p.pid:
                    p.state = "running"
                    p.ever_ran = True
                    self._dirty = True
                elif now - p.started_mono > self.sup.up_timeout_s:
                    self._stop(p, "watchdog", f"no heartbeat within {self.sup.up_timeout_s:g} s of its start")
                continue
            ref = max(hb if fresh else 0.0, p.started_wall or 0.0, p.resumed_wall)
            age = wall - ref
            if age > self.sup.watchdog_s:
                self._stop(p, "watchdog", f"heartbeat {age:.1f} s old (watchdog_s = {self.sup.watchdog_s:g})")

    def _broker_ready(self, p: Proc, now: float) -> None:
        """A broker is running once its socket exists and its pid file names it."""
        assert self.ctx is not None and isinstance(p.spec, BrokerProcess)
        if not p.alive():
            return
        try:
            pid = int(p.spec.pid_path(self.ctx).read_text().strip())
        except (OSError, ValueError):
            pid = None
        if pid == p.pid and p.spec.sock_path(self.ctx).exists():
            p.state = "running"
            p.ever_ran = True
            self._dirty = True
        elif now - p.started_mono > self.sup.up_timeout_s:
            self._stop(p, "watchdog", f"socket not ready within {self.sup.up_timeout_s:g} s of its start")

    def _metrics_pid(self, p: Proc) -> int | None:
        m = read_json(p.metrics_path) if p.metrics_path else None
        pid = m.get("pid") if m else None
        return pid if isinstance(pid, int) else None

    def _stop(self, p: Proc, why: str, reason: str = "") -> None:
        """Ask a process to stop (SIGINT now, SIGKILL after grace_s); ``why`` decides what follows."""
        if not p.alive():
            return
        p.stopping = why
        if reason:
            p.reason = reason
            log.warning("%s: %s; stopping it (%s)", p.spec.name, reason, why)
        p.state = "restarting" if why in ("restart", "watchdog") else p.state
        p.kill_at = time.monotonic() + self.sup.grace_s
        p.send_signal(signal.SIGINT)
        p.send_signal(signal.SIGCONT)  # a stopped process handles SIGINT only once continued
        self._dirty = True

    def _escalate(self, now: float) -> None:
        for p in self.procs.values():
            if p.kill_at is not None and now >= p.kill_at and p.alive():
                log.warning("%s did not stop within grace_s = %g s: SIGKILL", p.spec.name, self.sup.grace_s)
                p.send_signal(signal.SIGKILL)
                p.kill_at = None

    # ------------------------------------------------------------------ state file
    def state(self) -> dict[str, Any]:
        """The supervisor's state (what ``supervisor.json`` holds)."""
        wall = time.time()
        procs = {}
        for name, p in self.procs.items():
            hb = p.heartbeat_mtime()
            entry: dict[str, Any] = {
                "kind": p.spec.kind,
                "pid": p.pid,
                "state": "stopped" if p.suspended else p.state,
                "suspended": p.suspended,
                "restarts": p.restarts,
                "last_exit": p.last_exit,
                "reason": p.reason or None,
                "started": p.started_wall,
                "restart": p.spec.restart,
                "heartbeat_age_s": round(wall - hb, 3) if hb is not None and p.pid else None,
                "log": str(p.log_path),
                "metrics": str(p.metrics_path) if p.metrics_path else None,
            }
            if isinstance(p.spec, NodeProcess):
                entry["standby"] = self.standbys.describe(name) if p.spec.standby else None
                entry["node_id"] = p.spec.node_id
                entry["scheduled"] = p.spec.scheduled
                nc = self.cfg.nodes.get(name)
                entry["buses"] = list(nc.buses) if nc is not None else []
            else:
                entry["bus"] = getattr(p.spec, "bus", None)
            if p.state == "restarting" and p.next_start is not None:
                entry["restart_in_s"] = round(max(0.0, p.next_start - time.monotonic()), 3)
            procs[name] = entry
        buses = {}
        for b, bc in self.cfg.bus.items():
            buses[b] = {"backend": bus_backend(self.cfg, b), "configured_backend": bc.backend, "bitrate": bc.bitrate, "interface": bc.interface}
        return {
            "rig": self.rig,
            "pid": os.getpid(),
            "phase": self.phase,
            "started": self.started_wall,
            "t": wall,
            "run_dir": str(self.run_dir),
            "config": str(self.ctx.config_path) if self.ctx else None,
            "source_config": str(Path(self.source_cfg.path).resolve()),
            "bus_override": self.bus_override,
            "only": sorted(self.only) if self.only is not None else None,
            "owner": self.owner,
            "supervisor": {
                "grace_s": self.sup.grace_s,
                "watchdog_s": self.sup.watchdog_s,
                "restart_backoff_s": list(self.sup.restart_backoff_s),
                "max_restarts": self.sup.max_restarts,
                "restart_window_s": self.sup.restart_window_s,
                "up_timeout_s": self.sup.up_timeout_s,
            },
            "buses": buses,
            "processes": procs,
            "up_report": self._ready_report,
        }

    def _write_state(self, force: bool = False) -> None:
        now = time.monotonic()
        if not (force or self._dirty or now - self._last_state_write >= STATE_PERIOD_S):
            return
        try:
            write_json_atomic(self.state_path, self.state(), indent=1, mode=0o600)
        except OSError as exc:  # a full disk must not stop supervision
            log.error("cannot write %s: %s", self.state_path, exc)
        self._dirty = False
        self._last_state_write = now

    # ------------------------------------------------------------------ control requests
    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """Answer one control request (see the module docstring)."""
        cmd = req.get("cmd")
        try:
            if cmd == "ping":
                return {"ok": True, "pid": os.getpid(), "rig": self.rig, "phase": self.phase}
            if cmd == "status":
                return {"ok": True, "state": self.state()}
            if cmd == "down":
                self.stop_request = "down request"
                return {"ok": True, "pid": os.getpid()}
            node = req.get("node")
            if cmd in ("restart", "stop", "start", "signal"):
                p = self._proc(node)
                if cmd == "restart":
                    return self._req_restart(p)
                if cmd == "stop":
                    return self._req_stop(p)
                if cmd == "start":
                    return self._req_start(p)
                return self._req_signal(p, req.get("signal"))
            return {"ok": False, "error": f"unknown request {cmd!r} (expected ping, status, down, restart, stop, start, signal)"}
        except RigError as exc:
            return {"ok": False, "error": str(exc)}

    def _proc(self, node: Any) -> Proc:
        if not isinstance(node, str) or not node:
            raise UsageError("expected a node name")
        if node in self.procs:
            return self.procs[node]
        if node in self.cfg.nodes and self.ctx is not None:
            # A node of the config that `rig up --only` left out: it can be started on request.
            spec = next(s for s in node_processes(self.cfg) if s.name == node)
            return self._add(spec)
        close = difflib.get_close_matches(node, list(self.procs), n=1)
        hint = f' (did you mean "{close[0]}"?)' if close else ""
        raise UsageError(f'rig "{self.rig}": no process "{node}"{hint}')

    def _req_restart(self, p: Proc) -> dict[str, Any]:
        p.crash_times.clear()
        if p.alive():
            self._stop(p, "restart", "restart requested")
        else:
            if p.started_wall is not None:
                p.restarts += 1
            self._spawn(p)
        return {"ok": True, "node": p.spec.name, "pid": p.pid}

    def _req_stop(self, p: Proc) -> dict[str, Any]:
        if p.alive():
            self._stop(p, "stop", "stop requested")
        else:
            p.state = "stopped"
            p.next_start = None
            self._dirty = True
        return {"ok": True, "node": p.spec.name}

    def _req_start(self, p: Proc) -> dict[str, Any]:
        if p.alive():
            return {"ok": False, "error": f'"{p.spec.name}" is already running (pid {p.pid})'}
        p.crash_times.clear()
        if p.started_wall is not None:
            p.restarts += 1
        self._spawn(p)
        return {"ok": True, "node": p.spec.name, "pid": p.pid}

    def _req_signal(self, p: Proc, sig_text: Any) -> dict[str, Any]:
        if sig_text is None:
            raise UsageError("signal: expected a signal name")
        sig = parse_signal(sig_text)
        if not p.alive():
            return {"ok": False, "error": f'"{p.spec.name}" is not running (state {p.state})'}
        pid = p.pid
        if sig == signal.SIGSTOP:
            p.send_signal(sig)
            p.suspended = True
        elif sig == signal.SIGCONT:
            p.send_signal(sig)
            p.suspended = False
            p.resumed_wall = time.time()
        else:
            p.send_signal(sig)  # a fault: its death is handled like any other
        self._dirty = True
        log.info("%s: %s sent on request", p.spec.name, sig.name)
        return {"ok": True, "node": p.spec.name, "pid": pid, "signal": sig.name}

    # ------------------------------------------------------------------ the owner
    def _watch_owner(self) -> None:
        """Watch the owner (its pidfd in the loop's selector); an owner already gone stops the rig."""
        if self.owner is None:
            return
        self._owner = OwnerWatch(self.owner)
        fd = self._owner.fileno()
        if fd is not None and self._sel is not None:
            self._sel.register(fd, selectors.EVENT_READ, "owner")
        log.info("owner pid %d: the rig stops when it exits", self.owner)
        self._check_owner()

    def _check_owner(self) -> bool:
        """Whether the supervisor is to stop: asked to, or its owner has exited."""
        if self.stop_request is None and self._owner is not None and self._owner.gone():
            self.stop_request = f"owner pid {self._owner.pid} exited"
        return self.stop_request is not None

    # ------------------------------------------------------------------ signals
    def _install_signals(self) -> None:
        self._sel = selectors.DefaultSelector()
        r, w = os.pipe()
        os.set_blocking(r, False)
        os.set_blocking(w, False)
        self._wake_r, self._wake_w = r, w
        self._sel.register(r, selectors.EVENT_READ, "wake")
        self._old_wakeup = signal.set_wakeup_fd(w)

        def on_signal(signum, frame):
            if self.stop_request is None:
                self.stop_request = signal_name(signum)

        for s in (signal.SIGTERM, signal.SIGINT):
            self._old_handlers[s] = signal.signal(s, on_signal)
        self._old_handlers[signal.SIGHUP] = signal.signal(signal.SIGHUP, signal.SIG_IGN)
        self._old_handlers[signal.SIGCHLD] = signal.signal(signal.SIGCHLD, lambda s, f: None)

    def _restore_signals(self) -> None:
        for s, h in self._old_handlers.items():
            try:
                signal.signal(s, h)
            except (TypeError, ValueError):
                pass
        self._old_handlers.clear()
        try:
            signal.set_wakeup_fd(self._old_wakeup)
        except ValueError:
            pass

    # ------------------------------------------------------------------ shutdown
    def _stop_group(self, procs: list[Proc]) -> None:
        """SIGINT to every process, SIGKILL to those alive after grace_s; wait for all."""
        for p in procs:
            if p.alive():
                p.stopping = "down"
                p.send_signal(signal.SIGINT)
                p.send_signal(signal.SIGCONT)
        deadline = time.monotonic() + self.sup.grace_s
        while any(p.alive() for p in procs) and time.monotonic() < deadline:
            time.sleep(0.02)
        for p in procs:
            if p.alive():
                log.warning("%s did not stop within grace_s = %g s: SIGKILL", p.spec.name, self.sup.grace_s)
                p.send_signal(signal.SIGKILL)
        for p in procs:
            if p.adopted_pid is not None:
                end = time.monotonic() + 5.0
                while pid_alive(p.adopted_pid) and time.monotonic() < end:
                    time.sleep(0.02)
                p.adopted_pid = None
                p.state = "stopped"
            elif p.popen is not None and not p.exit_recorded:
                # (not Popen.returncode: the grace wait's alive() polls reaped the processes that
                # stopped in it, and their exits must be recorded too; wait() gives their code)
                try:
                    rc = p.popen.wait(timeout=5.0)
                except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL cannot be ignored
                    log.error("%s pid %d survived SIGKILL", p.spec.name, p.popen.pid)
                    continue
                if p.stopping == "down":
                    self.process_exited(p, rc, time.monotonic())

    def _shutdown(self) -> None:
        if self.stop_request:
            log.info("stopping rig %s (%s)", self.rig, self.stop_request)
        self.phase = "stopping"
        self.control.close(self._sel)
        try:
            if self.ctx is not None:
                self._write_state(force=True)
        except Exception:  # noqa: BLE001 - the state file is advisory; stopping must go on
            pass
        nodes = [p for p in self.procs.values() if p.spec.kind != "broker"]
        brokers = [p for p in self.procs.values() if p.spec.kind == "broker"]
        self.standbys.stop_all()
        self._stop_group(nodes)
        self._stop_group(brokers)
        for p in brokers:  # a broker killed by SIGKILL cannot remove its own socket and pid file
            if self.ctx is not None and isinstance(p.spec, BrokerProcess):
                try:
                    owner = int(p.spec.pid_path(self.ctx).read_text().strip())
                except (OSError, ValueError):
                    owner = None
                if owner is None or not pid_alive(owner):
                    unlink(p.spec.sock_path(self.ctx))
                    unlink(p.spec.pid_path(self.ctx))
        unlink(self.state_path)
        self._restore_signals()
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        if self._owner is not None:
            self._owner.close()
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                os.close(fd)
        self._wake_r = self._wake_w = None
        if self._pid_fd is not None:
            unlink(self.rundir.pid_path)
            os.close(self._pid_fd)
            self._pid_fd = None
        log.info("rig %s down", self.rig)
