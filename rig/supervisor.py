"""Start, watch, restart and stop the processes of one rig.

The supervisor is one process per rig (``python -m rig.supervisor``, started by ``rig up``). It
owns every process of the registry (:mod:`rig.processes`): brokers first, then the nodes, each
``python -m rig.runtime --config PATH --name RIG --node NODE`` with stdout and stderr appended to
``RUN_DIR/logs/NODE.log``.

Watching
    A process that exits without being asked to is restarted after
    ``[supervisor].restart_backoff_s[k]`` seconds (``k`` = restarts within ``restart_window_s``,
    the last delay repeats); after ``max_restarts`` in the window it is marked ``failed``. A node
    that exits with code 2 (a configuration error) before it ever ran is ``failed`` at once.
    The watchdog restarts a node whose heartbeat, the mtime of ``RUN_DIR/metrics/NODE.json``, is
    older than ``watchdog_s`` (a node that has not written one ``up_timeout_s`` after its start
    counts as hung too).

Files in the run directory
    ``supervisor.pid``  the supervisor's pid, locked with ``flock`` for as long as it runs (the
                        lock, not the file, says the rig is up);
    ``supervisor.sock`` the control socket (mode 0600), see :class:`Control`;
    ``supervisor.json`` its state, rewritten atomically on every change and at 2 Hz;
    ``logs/NAME.log``   per process (the previous run's as ``NAME.log.1``).
    All but the logs and the last metrics are removed when the supervisor exits.

Stopping
    SIGTERM or SIGINT (or the ``down`` request) stops every node with SIGINT, then SIGKILL after
    ``grace_s``; then the brokers the same way; then the supervisor removes its files and exits.

Control protocol
    One JSON object per connection on ``supervisor.sock``, one JSON reply, e.g.
    ``{"cmd": "signal", "node": "act_a8", "signal": "STOP"}`` -> ``{"ok": true, ...}``.
    Requests: ``ping``, ``status``, ``down``, ``restart``, ``stop``, ``start``, ``signal``
    (``STOP`` and ``CONT`` suspend and resume a node without the watchdog or the restart logic
    taking it for dead; any other signal is delivered as is, so ``KILL`` is a node death that the
    supervisor detects and restarts). :class:`Control` is the client.
"""

from __future__ import annotations

import argparse
import ctypes
import difflib
import fcntl
import json
import logging
import math
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from rig import paths
from rig.config import RigConfig, load_config
from rig.errors import NodeTimeout, RigError, UsageError
from rig.processes import (
    BrokerProcess,
    LaunchContext,
    ManagedProcess,
    NodeProcess,
    bus_backend,
    node_processes,
    parse_only,
    rig_processes,
    write_effective_config,
)

log = logging.getLogger("rig.supervisor")

PID_FILE = "supervisor.pid"
SOCK_FILE = "supervisor.sock"
STATE_FILE = "supervisor.json"
SUPERVISOR_LOG = "supervisor.log"
#: Process states reported in ``supervisor.json`` and by ``rig status``.
STATES = ("starting", "running", "restarting", "stopped", "failed")
#: Exit code of a process that failed on its configuration (rig.cli.main convention).
CONFIG_ERROR_EXIT = 2
_MARK = "--- rig supervisor:"
TICK_S = 0.1
#: ``rig up``: a scheduled node counts as a member if it was in the membership this recently.
MEMBER_WINDOW_S = 2.0
STATE_PERIOD_S = 0.5
SUN_PATH_MAX = 107


class AlreadyUp(RigError):
    """The rig already has a live supervisor."""


class NotUp(RigError):
    """The rig has no live supervisor."""


def not_up_message(rig: str, run_dir: Path) -> str:
    return f'rig "{rig}" is not up (no supervisor in {run_dir})'


# --------------------------------------------------------------------------- pid file / lock
def supervisor_pid(run_dir: Path) -> int | None:
    """The pid of the live supervisor of the rig in ``run_dir``, or None.

    The supervisor holds an exclusive ``flock`` on its pid file for as long as it runs, so a pid
    file left by a killed supervisor does not count.
    """
    try:
        fd = os.open(run_dir / PID_FILE, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            text = os.pread(fd, 64, 0).decode(errors="replace").strip()
            try:
                return int(text)
            except ValueError:
                return -1  # locked but not written yet: a supervisor is starting
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _acquire_pid_file(path: Path, rig: str) -> int:
    """Create and lock the pid file; raise :class:`AlreadyUp` when another supervisor holds it."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            text = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise AlreadyUp(
                f'rig "{rig}" is already up (supervisor pid {text or "?"}); `rig down --name {rig}` stops it'
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # unlinked by the previous owner between our open and our lock
            os.close(fd)
            continue
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return fd


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and ``os.replace``."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=1, sort_keys=False, default=str)
        f.write("\n")
    os.replace(tmp, path)


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON object from ``path``, or None when missing or unreadable (never raises)."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def last_log_line(path: Path, max_bytes: int = 8192) -> str:
    """The last non-empty line of a log that the supervisor did not write itself."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            tail = f.read().decode(errors="replace")
    except OSError:
        return ""
    for line in reversed(tail.splitlines()):
        line = line.strip()
        if line and not line.startswith(_MARK):
            return line[:300]
    return ""


def pid_alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return b") Z " not in f.read()
    except OSError:
        return False


def signal_name(sig: int) -> str:
    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


def parse_signal(text: str | int) -> signal.Signals:
    """``"KILL"``, ``"SIGKILL"``, ``"9"`` or 9 -> ``signal.SIGKILL``."""
    if isinstance(text, int) or str(text).isdigit():
        try:
            return signal.Signals(int(text))
        except ValueError:
            raise UsageError(f"signal {text}: no such signal number") from None
    name = str(text).upper()
    if not name.startswith("SIG"):
        name = "SIG" + name
    try:
        return signal.Signals[name]
    except KeyError:
        raise UsageError(f"signal {text!r}: expected a signal name such as KILL, STOP, CONT, TERM, INT") from None


# --------------------------------------------------------------------------- child setup
try:
    _libc = ctypes.CDLL(None, use_errno=True)
except OSError:  # pragma: no cover - every Linux has a libc
    _libc = None
_PR_SET_PDEATHSIG = 1


def _child_setup(nice: int, parent: int, rt_priority: int = 0) -> Callable[[], None]:
    """Runs in the child before exec: die with the supervisor, apply the niceness increment and
    the SCHED_FIFO priority (a real-time target's scheduling; the kernel's RT throttling keeps
    5 % of each core for everything else)."""

    def setup() -> None:
        if _libc is not None:
            _libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent:  # the supervisor died between fork and prctl
            os._exit(1)
        if nice:
            try:
                os.nice(nice)
            except OSError:
                pass  # a negative increment needs privileges; run at the inherited priority
        if rt_priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            except (OSError, AttributeError) as exc:
                os.write(2, f"rig: SCHED_FIFO priority {rt_priority} not available ({exc}); "
                            f"running with normal scheduling\n".encode())

    return setup


# --------------------------------------------------------------------------- one process
@dataclass
class Proc:
    """The supervisor's record of one process of the registry."""

    spec: ManagedProcess
    log_path: Path
    metrics_path: Path | None
    state: str = "stopped"
    popen: subprocess.Popen | None = None
    restarts: int = 0
    crash_times: deque = field(default_factory=deque)
    last_exit: dict[str, Any] | None = None
    started_wall: float | None = None
    started_mono: float = 0.0
    ever_ran: bool = False
    #: Why the supervisor itself is stopping the process ("restart", "watchdog", "stop", "down").
    stopping: str | None = None
    kill_at: float | None = None
    next_start: float | None = None
    suspended: bool = False
    resumed_wall: float = 0.0
    reason: str = ""
    #: A broker that a client had started before ours could bind: watched by pid, not owned.
    adopted_pid: int | None = None

    @property
    def pid(self) -> int | None:
        if self.adopted_pid is not None:
            return self.adopted_pid
        return self.popen.pid if self.popen is not None and self.popen.returncode is None else None

    def alive(self) -> bool:
        if self.adopted_pid is not None:
            return pid_alive(self.adopted_pid)
        return self.popen is not None and self.popen.poll() is None

    def heartbeat_mtime(self) -> float | None:
        if self.metrics_path is None:
            return None
        try:
            return self.metrics_path.stat().st_mtime
        except OSError:
            return None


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
    """

    def __init__(
        self,
        cfg: RigConfig,
        rig: str,
        *,
        only: frozenset[str] | None = None,
        bus_override: str | None = None,
        processes: Callable[[LaunchContext], list[ManagedProcess]] = rig_processes,
    ):
        self.source_cfg = cfg
        self.registry = processes
        self.rig = paths.rig_name(rig)
        self.only = only
        self.bus_override = bus_override
        self.sup = cfg.supervisor
        self.run_dir = paths.run_dir(self.rig, cfg.rig.run_root)
        self.procs: dict[str, Proc] = {}
        self.phase = "starting"
        self.started_wall = time.time()
        self._started_mono = time.monotonic()
        self._stop_request: str | None = None
        self._dirty = True
        self._last_state_write = 0.0
        self._ready_report: dict[str, Any] | None = None
        self._last_member: dict[str, float] = {}
        self._pid_fd: int | None = None
        self._sock: socket.socket | None = None
        self._sel: selectors.DefaultSelector | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._old_handlers: dict[int, Any] = {}
        self._old_wakeup: int = -1
        self.ctx: LaunchContext | None = None

    # ------------------------------------------------------------------ paths
    @property
    def sock_path(self) -> Path:
        return self.run_dir / SOCK_FILE

    @property
    def state_path(self) -> Path:
        return self.run_dir / STATE_FILE

    # ------------------------------------------------------------------ main
    def run(self, on_ready: Callable[[dict[str, Any]], None] | None = None) -> int:
        """Bring the rig up, supervise it until asked to stop, stop it. Returns the exit code.

        ``on_ready(report)`` is called once: when membership is full (``report["ok"]`` true) or
        when ``up_timeout_s`` passed or a node failed first (false; the rig is then torn down and
        1 is returned).
        """
        self._pid_fd = _acquire_pid_file(self.run_dir / PID_FILE, self.rig)
        code = 0
        try:
            self._install_signals()
            self._prepare()
            self._open_control()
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
            _unlink(old)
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
        brokers = [p for p in self.procs.values() if p.spec.kind == "broker"]
        for p in brokers:
            self._spawn(p)
        self._wait_brokers(brokers)
        for p in self.procs.values():
            if p.spec.kind != "broker":
                self._spawn(p)

    def _wait_brokers(self, brokers: list[Proc]) -> None:
        """Wait (at most up_timeout_s) until every broker serves its socket, so no node starts its own."""
        deadline = time.monotonic() + self.sup.up_timeout_s
        while time.monotonic() < deadline and not self._stop_request:
            now = time.monotonic()
            self._reap(now)
            self._watchdog(now)
            if all(p.state != "starting" for p in brokers):
                return
            time.sleep(0.02)

    # ------------------------------------------------------------------ spawning
    def _spawn(self, p: Proc) -> None:
        assert self.ctx is not None
        argv = p.spec.argv(self.ctx)
        env = dict(os.environ)
        env["RIG_NAME"] = self.rig
        env["RIG_RUN_ROOT"] = str(self.run_dir.parent)
        env["PYTHONUNBUFFERED"] = "1"
        now = time.time()
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(now))
        with open(p.log_path, "ab") as logf:
            logf.write(f"{_MARK} start {p.spec.name} (restart {p.restarts}) at {stamp}: {' '.join(argv)}\n".encode())
            logf.flush()
            try:
                p.popen = subprocess.Popen(
                    argv,
                    stdin=subprocess.DEVNULL,
                    stdout=logf,
                    stderr=subprocess.STDOUT,
                    env=env,
                    cwd=str(self.run_dir),
                    start_new_session=True,
                    preexec_fn=_child_setup(p.spec.nice, os.getpid(), p.spec.rt_priority),
                    close_fds=True,
                )
            except OSError as exc:
                p.popen = None
                p.state = "failed"
                p.reason = f"cannot start {argv[0]}: {exc}"
                log.error("%s: %s", p.spec.name, p.reason)
                self._dirty = True
                return
        p.started_wall = now
        p.started_mono = time.monotonic()
        p.state = "starting" if p.spec.heartbeat or isinstance(p.spec, BrokerProcess) else "running"
        p.stopping = None
        p.kill_at = None
        p.next_start = None
        p.suspended = False
        p.resumed_wall = 0.0
        p.reason = ""
        self._dirty = True
        log.info("started %s pid %d", p.spec.name, p.popen.pid)

    # ------------------------------------------------------------------ the loop
    def _loop(self, on_ready) -> int:
        assert self._sel is not None
        ready_sent = False
        code = 0
        while not self._stop_request:
            for key, _ in self._sel.select(TICK_S):
                if key.data == "wake":
                    try:
                        os.read(self._wake_r, 512)  # type: ignore[arg-type]
                    except OSError:
                        pass
                elif key.data == "accept":
                    self._serve_one()
            now = time.monotonic()
            self._reap(now)
            self._watchdog(now)
            self._escalate(now)
            self._restart_due(now)
            if not ready_sent:
                report = self._readiness(now)
                if report is not None:
                    ready_sent = True
                    self._ready_report = report
                    self.phase = "up" if report["ok"] else "failed"
                    self._dirty = True
                    self._write_state(force=True)
                    if on_ready is not None:
                        on_ready(report)
                    if not report["ok"]:
                        code = 1
                        self._stop_request = "up failed"
                        break
            self._write_state()
        return code

    def _reap(self, now: float) -> None:
        for p in self.procs.values():
            if p.adopted_pid is not None:
                if not pid_alive(p.adopted_pid):
                    log.warning("%s: adopted broker pid %d is gone", p.spec.name, p.adopted_pid)
                    p.adopted_pid = None
                    self._on_exit(p, 0, now, how=f"adopted broker exited")
                continue
            if p.popen is None or p.popen.returncode is not None:
                continue
            rc = p.popen.poll()
            if rc is None:
                continue
            self._on_exit(p, rc, now)

    def _on_exit(self, p: Proc, rc: int, now: float, how: str | None = None) -> None:
        self._dirty = True
        exit_info: dict[str, Any] = {"code": rc if rc >= 0 else None, "signal": signal_name(-rc) if rc < 0 else None, "t": time.time()}
        if how is None:
            how = f"exited with code {rc}" if rc >= 0 else f"killed by {signal_name(-rc)}"
        else:
            exit_info["code"] = None
        line = last_log_line(p.log_path)
        exit_info["reason"] = how
        exit_info["last_log_line"] = line
        p.last_exit = exit_info
        p.kill_at = None
        p.suspended = False
        why = p.stopping
        p.stopping = None
        if why in ("stop", "down"):
            p.state = "stopped"
            log.info("%s stopped (%s)", p.spec.name, how)
            return
        if why == "restart":
            log.info("%s stopped for restart (%s)", p.spec.name, how)
            p.restarts += 1
            self._spawn(p)
            return
        detail = f"{how} (last log line: {line})" if line else how
        if isinstance(p.spec, BrokerProcess) and self._adopt(p):
            return
        if why == "watchdog":
            detail = p.reason
        elif rc == CONFIG_ERROR_EXIT and not p.ever_ran and p.spec.heartbeat:
            p.state = "failed"
            p.reason = detail
            log.error("%s failed at start, not restarting: %s", p.spec.name, detail)
            return
        if not p.spec.restart:
            p.state = "failed"
            p.reason = f"{detail} (restart = false)"
            log.error("%s died, restart disabled: %s", p.spec.name, detail)
            return
        window = self.sup.restart_window_s
        while p.crash_times and now - p.crash_times[0] > window:
            p.crash_times.popleft()
        if len(p.crash_times) >= self.sup.max_restarts:
            p.state = "failed"
            p.reason = f"{len(p.crash_times)} restarts within {window:g} s; last {detail}"
            log.error("%s failed: %s", p.spec.name, p.reason)
            return
        backoff = list(self.sup.restart_backoff_s)
        delay = backoff[min(len(p.crash_times), len(backoff) - 1)] if backoff else 0.0
        p.crash_times.append(now)
        p.state = "restarting"
        p.reason = detail
        p.next_start = now + max(0.0, float(delay))
        log.warning("%s %s; restarting in %.2f s", p.spec.name, detail, delay)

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
        self._signal(p, signal.SIGINT)
        self._signal(p, signal.SIGCONT)  # a stopped process handles SIGINT only once continued
        self._dirty = True

    def _escalate(self, now: float) -> None:
        for p in self.procs.values():
            if p.kill_at is not None and now >= p.kill_at and p.alive():
                log.warning("%s did not stop within grace_s = %g s: SIGKILL", p.spec.name, self.sup.grace_s)
                self._signal(p, signal.SIGKILL)
                p.kill_at = None

    @staticmethod
    def _signal(p: Proc, sig: int) -> bool:
        if p.adopted_pid is not None:
            try:
                os.kill(p.adopted_pid, sig)
                return True
            except ProcessLookupError:
                return False
        if p.popen is None or p.popen.returncode is not None:
            return False
        try:
            p.popen.send_signal(sig)
            return True
        except ProcessLookupError:
            return False

    # ------------------------------------------------------------------ readiness
    def _readiness(self, now: float) -> dict[str, Any] | None:
        """None while coming up; a report once up, failed, or timed out."""
        nodes = [p for p in self.procs.values() if p.spec.kind == "node"]
        scheduled = [p.spec.name for p in nodes if isinstance(p.spec, NodeProcess) and p.spec.scheduled]
        master, membership = self._membership()
        # A node is a member when its bit was set in one of the master's vectors of the last
        # MEMBER_WINDOW_S: one slot lost on a loaded machine does not hold `rig up` back.
        for n in scheduled:
            if membership.get(n) is True:
                self._last_member[n] = now
        member = {n: now - self._last_member.get(n, -math.inf) <= MEMBER_WINDOW_S for n in scheduled}
        all_running = all(p.state == "running" for p in self.procs.values())
        full = all(member.values())
        failed = any(p.state == "failed" for p in self.procs.values())
        timed_out = now - self._started_mono > self.sup.up_timeout_s
        if not (all_running and full) and not failed and not timed_out:
            return None
        ok = all_running and full
        # Failing early because a process failed: name the processes that failed, not those that
        # were still on their way up; at the timeout, name every process that is not up.
        early = not ok and not timed_out
        rows: dict[str, dict[str, Any]] = {}
        for p in self.procs.values():
            row: dict[str, Any] = {"state": p.state, "pid": p.pid, "restarts": p.restarts}
            why = ""
            if early and p.state not in ("failed", "restarting"):
                rows[p.spec.name] = row
                continue
            if p.state == "failed":
                why = p.reason
            elif p.state == "restarting":
                why = f"restarting after it {p.reason}" if p.reason else "restarting"
            elif p.state == "starting":
                line = last_log_line(p.log_path)
                why = "no heartbeat yet (no metrics file)" + (f"; last log line: {line}" if line else "")
            elif p.state == "stopped":
                why = "stopped"
            elif p.spec.name in scheduled and not member[p.spec.name]:
                why = (
                    f"running, but not in the membership of time master {master}"
                    if master else "running, but no time master is sending REF (no node reports time_master)"
                )
            if why:
                row["reason"] = why
            rows[p.spec.name] = row
        return {
            "ok": ok,
            "rig": self.rig,
            "pid": os.getpid(),
            "run_dir": str(self.run_dir),
            "elapsed_s": round(now - self._started_mono, 2),
            "up_timeout_s": self.sup.up_timeout_s,
            "timed_out": timed_out and not ok,
            "time_master": master,
            "membership": member,
            "processes": rows,
        }

    def _membership(self) -> tuple[str | None, dict[str, bool]]:
        """The current time master and its membership vector, from the fresh metrics files."""
        best: tuple[float, str, dict] | None = None
        for p in self.procs.values():
            if p.metrics_path is None or p.state != "running":
                continue
            m = read_json(p.metrics_path)
            if not m or m.get("pid") != p.pid or not m.get("time_master"):
                continue
            t = float(m.get("t") or 0.0)
            if best is None or t > best[0]:
                best = (t, p.spec.name, m)
        if best is None:
            return None, {}
        mem = best[2].get("membership")
        return best[1], dict(mem) if isinstance(mem, dict) else {}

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
            write_json_atomic(self.state_path, self.state())
        except OSError as exc:  # a full disk must not stop supervision
            log.error("cannot write %s: %s", self.state_path, exc)
        self._dirty = False
        self._last_state_write = now

    # ------------------------------------------------------------------ control socket
    def _open_control(self) -> None:
        path = self.sock_path
        if len(os.fsencode(path)) > SUN_PATH_MAX:
            raise RigError(f"{path}: control socket path is {len(os.fsencode(path))} bytes, more than the {SUN_PATH_MAX} a Unix socket allows; use a shorter $RIG_RUN_ROOT")
        _unlink(path)
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            s.bind(str(path))
        finally:
            os.umask(old)
        os.chmod(path, 0o600)
        s.listen(16)
        s.setblocking(False)
        self._sock = s
        assert self._sel is not None
        self._sel.register(s, selectors.EVENT_READ, "accept")

    def _serve_one(self) -> None:
        assert self._sock is not None
        try:
            conn, _ = self._sock.accept()
        except (BlockingIOError, InterruptedError):
            return
        with conn:
            conn.setblocking(True)
            conn.settimeout(1.0)
            buf = b""
            try:
                while b"\n" not in buf and len(buf) < 65536:
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    buf += chunk
                try:
                    req = json.loads(buf.decode("utf-8") or "null")
                except ValueError:
                    req = None
                if not isinstance(req, dict):
                    reply = {"ok": False, "error": "expected one JSON object per request"}
                else:
                    reply = self.handle(req)
                conn.sendall((json.dumps(reply, default=str) + "\n").encode())
            except OSError as exc:
                log.warning("control connection: %s", exc)

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """Answer one control request (see the module docstring)."""
        cmd = req.get("cmd")
        try:
            if cmd == "ping":
                return {"ok": True, "pid": os.getpid(), "rig": self.rig, "phase": self.phase}
            if cmd == "status":
                return {"ok": True, "state": self.state()}
            if cmd == "down":
                self._stop_request = "down request"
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
            self._signal(p, sig)
            p.suspended = True
        elif sig == signal.SIGCONT:
            self._signal(p, sig)
            p.suspended = False
            p.resumed_wall = time.time()
        else:
            self._signal(p, sig)  # a fault: its death is handled like any other
        self._dirty = True
        log.info("%s: %s sent on request", p.spec.name, sig.name)
        return {"ok": True, "node": p.spec.name, "pid": pid, "signal": sig.name}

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
            if self._stop_request is None:
                self._stop_request = signal_name(signum)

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
                self._signal(p, signal.SIGINT)
                self._signal(p, signal.SIGCONT)
        deadline = time.monotonic() + self.sup.grace_s
        while any(p.alive() for p in procs) and time.monotonic() < deadline:
            time.sleep(0.02)
        for p in procs:
            if p.alive():
                log.warning("%s did not stop within grace_s = %g s: SIGKILL", p.spec.name, self.sup.grace_s)
                self._signal(p, signal.SIGKILL)
        for p in procs:
            if p.adopted_pid is not None:
                end = time.monotonic() + 5.0
                while pid_alive(p.adopted_pid) and time.monotonic() < end:
                    time.sleep(0.02)
                p.adopted_pid = None
                p.state = "stopped"
            elif p.popen is not None and p.popen.returncode is None:
                try:
                    rc = p.popen.wait(timeout=5.0)
                except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL cannot be ignored
                    log.error("%s pid %d survived SIGKILL", p.spec.name, p.popen.pid)
                    continue
                if p.stopping == "down":
                    self._on_exit(p, rc, time.monotonic())

    def _shutdown(self) -> None:
        if self._stop_request:
            log.info("stopping rig %s (%s)", self.rig, self._stop_request)
        self.phase = "stopping"
        if self._sock is not None:
            try:
                if self._sel is not None:
                    self._sel.unregister(self._sock)
            except (KeyError, ValueError):
                pass
            self._sock.close()
            self._sock = None
        _unlink(self.sock_path)
        try:
            if self.ctx is not None:
                self._write_state(force=True)
        except Exception:  # noqa: BLE001 - the state file is advisory; stopping must go on
            pass
        nodes = [p for p in self.procs.values() if p.spec.kind != "broker"]
        brokers = [p for p in self.procs.values() if p.spec.kind == "broker"]
        self._stop_group(nodes)
        self._stop_group(brokers)
        for p in brokers:  # a broker killed by SIGKILL cannot remove its own socket and pid file
            if self.ctx is not None and isinstance(p.spec, BrokerProcess):
                try:
                    owner = int(p.spec.pid_path(self.ctx).read_text().strip())
                except (OSError, ValueError):
                    owner = None
                if owner is None or not pid_alive(owner):
                    _unlink(p.spec.sock_path(self.ctx))
                    _unlink(p.spec.pid_path(self.ctx))
        _unlink(self.state_path)
        self._restore_signals()
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                os.close(fd)
        self._wake_r = self._wake_w = None
        if self._pid_fd is not None:
            _unlink(self.run_dir / PID_FILE)
            os.close(self._pid_fd)
            self._pid_fd = None
        log.info("rig %s down", self.rig)


# --------------------------------------------------------------------------- client side
class Control:
    """Client of a running supervisor's control socket.

    Example (what ``rig fault`` uses to stop, continue, kill or restart a node)::

        c = Control.for_rig("default")
        c.signal("act_a8", "STOP")    # suspend; the watchdog leaves it alone
        c.signal("act_a8", "CONT")
        c.signal("act_a8", "KILL")    # a node death: detected and restarted with backoff
        c.restart("act_a8")           # clean restart (SIGINT, SIGKILL after grace_s)
        c.stop("act_a8"); c.start("act_a8")
    """

    def __init__(self, run_dir: Path, rig: str, timeout_s: float = 5.0):
        self.run_dir = Path(run_dir)
        self.rig = rig
        self.timeout_s = timeout_s

    @classmethod
    def for_rig(cls, rig: str | None = None, configured_root: str = "", timeout_s: float = 5.0) -> "Control":
        name = paths.rig_name(rig)
        return cls(paths.run_dir(name, configured_root, create=False), name, timeout_s)

    def request(self, req: dict[str, Any]) -> dict[str, Any]:
        """Send one request; return the reply, or raise :class:`NotUp` / :class:`RigError`."""
        path = self.run_dir / SOCK_FILE
        if supervisor_pid(self.run_dir) is None:
            raise NotUp(not_up_message(self.rig, self.run_dir))
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(self.timeout_s)
        try:
            s.connect(str(path))
            s.sendall((json.dumps(req) + "\n").encode())
            buf = b""
            while b"\n" not in buf:
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
        except FileNotFoundError:
            raise NotUp(f'rig "{self.rig}": supervisor is starting or stopping (no {path})') from None
        except ConnectionRefusedError:
            raise NotUp(f'rig "{self.rig}": supervisor is not accepting requests on {path}') from None
        except socket.timeout:
            raise NodeTimeout(f'rig "{self.rig}": supervisor did not answer within {self.timeout_s:g} s') from None
        finally:
            s.close()
        try:
            reply = json.loads(buf.decode() or "null")
        except ValueError:
            reply = None
        if not isinstance(reply, dict):
            raise RigError(f'rig "{self.rig}": supervisor sent no valid reply')
        if not reply.get("ok"):
            raise UsageError(str(reply.get("error", "request refused")))
        return reply

    def ping(self) -> dict[str, Any]:
        return self.request({"cmd": "ping"})

    def status(self) -> dict[str, Any]:
        return self.request({"cmd": "status"})["state"]

    def down(self) -> dict[str, Any]:
        return self.request({"cmd": "down"})

    def restart(self, node: str) -> dict[str, Any]:
        return self.request({"cmd": "restart", "node": node})

    def stop(self, node: str) -> dict[str, Any]:
        return self.request({"cmd": "stop", "node": node})

    def start(self, node: str) -> dict[str, Any]:
        return self.request({"cmd": "start", "node": node})

    def signal(self, node: str, sig: str | int) -> dict[str, Any]:
        return self.request({"cmd": "signal", "node": node, "signal": sig if isinstance(sig, str) else int(sig)})


# --------------------------------------------------------------------------- locating a rig
def rig_section(config: str | os.PathLike | None = None):
    """The ``[rig]`` table of ``config`` (default: the default config file), checked; defaults if absent.

    Only that table is read, so ``rig status``/``down``/``logs`` find a rig's run directory without
    loading (and importing) the whole configuration.
    """
    import tomllib

    from rig.config import RigSection, Where, default_config_path, display_path, load_dataclass
    from rig.errors import ConfigError

    p = Path(config) if config is not None else default_config_path()
    if not p.is_file():
        if config is not None:
            raise ConfigError(f"{display_path(p)}: no such file")
        return RigSection()
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{display_path(p)}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{display_path(p)}: not valid TOML: {exc}") from None
    return load_dataclass(RigSection, data.get("rig", {}), Where(display_path(p)).child("rig"))


def locate(name: str | None = None, config: str | os.PathLike | None = None) -> tuple[str, Path]:
    """(rig name, run directory) from ``--name``, ``$RIG_NAME``, ``[rig].name``, in that order.

    The run directory is not created.
    """
    sec = rig_section(config)
    rig = paths.rig_name(name or os.environ.get("RIG_NAME") or sec.name)
    return rig, paths.run_dir(rig, sec.run_root, create=False)


# --------------------------------------------------------------------------- rig status
def _num(v: Any) -> float | int | None:
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _pick(d: Any, *keys: str) -> dict[str, Any]:
    d = d if isinstance(d, dict) else {}
    return {k: _num(d.get(k)) for k in keys}


def bus_load(run_dir: Path, bus: str, info: dict[str, Any]) -> float | None:
    """Load of ``bus`` in percent of its bit rate over the last second; None if not measured.

    The embedded bus measures it: its broker writes ``bus_load_pct`` to ``bus-BUS.stats.json``
    every second. On SocketCAN the nodes' tx counters do not say which bus a frame went to, so
    the load is reported as null there.
    """
    if info.get("backend") != "rigbus":
        return None
    st = read_json(run_dir / f"bus-{bus}.stats.json")
    if not st or not st.get("running") or not pid_alive(int(_num(st.get("pid")) or 0)):
        return None
    if time.time() - float(_num(st.get("t")) or 0.0) > 5.0:
        return None
    v = _num(st.get("bus_load_pct"))
    return round(float(v), 3) if v is not None else None


def collect_status(rig: str, run_dir: Path) -> dict[str, Any]:
    """Everything ``rig status --json`` prints (keys documented in docs/status-json.md).

    Raises :class:`NotUp` when the rig has no live supervisor.
    """
    sup_pid = supervisor_pid(run_dir)
    state = read_json(run_dir / STATE_FILE) if sup_pid is not None else None
    if sup_pid is None or state is None:
        raise NotUp(not_up_message(rig, run_dir))
    wall = time.time()
    procs = state.get("processes") or {}
    metrics: dict[str, dict[str, Any]] = {}
    for name, p in procs.items():
        if p.get("kind") == "node":
            m = read_json(run_dir / "metrics" / f"{name}.json")
            if m is not None:
                metrics[name] = m
    nodes: dict[str, Any] = {}
    brokers: dict[str, Any] = {}
    for name, p in procs.items():
        base = {
            "pid": p.get("pid"),
            "state": p.get("state"),
            "restarts": p.get("restarts", 0),
            "last_exit": p.get("last_exit"),
            "reason": p.get("reason"),
        }
        if p.get("kind") != "node":
            bst = read_json(run_dir / f"bus-{p.get('bus')}.stats.json") or {}
            brokers[name] = {
                **base,
                "bus": p.get("bus"),
                "clients": _num(bst.get("clients")),
                "frames": _num(bst.get("frames")),
                "errors": {k: _num(v) for k, v in (bst.get("errors") or {}).items()} if isinstance(bst.get("errors"), dict) else {},
                "faults": bst.get("faults"),
            }
            continue
        m = metrics.get(name) or {}
        current = bool(m) and m.get("pid") == p.get("pid")
        hb = None
        try:
            hb = wall - (run_dir / "metrics" / f"{name}.json").stat().st_mtime if m else None
        except OSError:
            pass
        rx = m.get("rx") if isinstance(m.get("rx"), dict) else {}
        nodes[name] = {
            **base,
            "node_id": p.get("node_id"),
            "scheduled": p.get("scheduled"),
            "suspended": bool(p.get("suspended")),
            "metrics_current": current,
            "heartbeat_age_s": round(hb, 3) if hb is not None else None,
            "uptime_s": round(wall - float(m["started"]), 3) if current and _num(m.get("started")) else None,
            "rate_hz": _num(m.get("rate_hz")),
            "cycle": _num(m.get("cycle")),
            "cycle_count": _num(m.get("cycle_count")),
            "time_master": bool(m.get("time_master")) if m else False,
            "lost_slots": _num(m.get("lost_slots")),
            "lost_recent": [x for x in m["lost_recent"] if isinstance(x, dict)][-8:]
            if isinstance(m.get("lost_recent"), list) else [],
            "guardian_refusals": _num(m.get("guardian_refusals")),
            "late_steps": _num(m.get("late_steps")),
            "slot_offset_us": _pick(m.get("slot_offset_us"), "p50", "p99", "max"),
            "ref_jitter_us": _pick(m.get("ref_jitter_us"), "p50", "p99", "max"),
            "tet_us": _pick(m.get("tet_us"), "p50", "p99", "max"),
            "overruns": _num(m.get("overruns")),
            "rx_frames": _num(rx.get("frames")),
            "rx_errors": {k: _num(v) for k, v in rx.items() if k != "frames"},
            "tx_frames": _num((m.get("tx") or {}).get("frames")) if isinstance(m.get("tx"), dict) else None,
            "tx_errors": _num((m.get("tx") or {}).get("errors")) if isinstance(m.get("tx"), dict) else None,
            "bus_reconnects": _num(m.get("bus_reconnects")),
        }
    # The time master: the node whose fresh metrics say it is; else what the others last heard.
    watchdog_s = float((state.get("supervisor") or {}).get("watchdog_s") or 2.0)
    master = None
    best_t = -1.0
    for name, m in metrics.items():
        n = nodes[name]
        fresh = n["metrics_current"] and not n["suspended"] and (n["heartbeat_age_s"] or 0.0) <= watchdog_s
        if m.get("time_master") and fresh and float(_num(m.get("t")) or 0) > best_t:
            master, best_t = name, float(_num(m.get("t")) or 0)
    if master is None:
        heard = [m.get("master") for m in metrics.values() if isinstance(m.get("master"), str)]
        master = max(set(heard), key=heard.count) if heard else None
    for name in nodes:
        nodes[name]["time_master"] = name == master
    scheduled = [n for n, p in procs.items() if p.get("kind") == "node" and p.get("scheduled")]
    src = metrics.get(master) if master else None
    vec = src.get("membership") if src and isinstance(src.get("membership"), dict) else {}
    membership = {n: vec.get(n) is True for n in scheduled}
    for n, v in vec.items():
        if n not in membership:
            membership[n] = v is True
    # The law and mode: from the node whose status reports a law (the core).
    law = None
    law_node = None
    for name in sorted(metrics, key=lambda n: n != "core"):
        st = metrics[name].get("status")
        if isinstance(st, dict) and st.get("law") is not None:
            law, law_node = st.get("law"), name
            break
    faults: list[dict[str, Any]] = []
    for name, m in metrics.items():
        if m.get("pid") != procs[name].get("pid"):
            continue
        for f in m.get("faults") or []:
            faults.append({"node": name, "source": "runtime", **(f if isinstance(f, dict) else {"name": str(f)})})
        st = m.get("status")
        if isinstance(st, dict):
            for f in st.get("faults") or []:
                faults.append({"node": name, "source": "node", **(f if isinstance(f, dict) else {"name": str(f)})})
    for name, p in procs.items():
        if p.get("suspended"):
            faults.append({"node": name, "source": "supervisor", "name": "stop", "signal": "SIGSTOP"})
    buses = state.get("buses") or {}
    return {
        "rig": rig,
        "up": True,
        "phase": state.get("phase"),
        "supervisor_pid": sup_pid,
        "uptime_s": round(wall - float(state.get("started") or wall), 3),
        "run_dir": str(run_dir),
        "config": state.get("config"),
        "time_master": master,
        "law": law,
        "law_node": law_node,
        "mode": (metrics.get(law_node, {}).get("status") or {}).get("mode") if law_node else None,
        "nodes": nodes,
        "brokers": brokers,
        "membership": membership,
        "membership_full": all(membership.get(n) for n in scheduled),
        "buses": {b: {"backend": i.get("backend"), "bitrate": i.get("bitrate")} for b, i in buses.items()},
        "bus_load_pct": {b: bus_load(run_dir, b, i) for b, i in buses.items()},
        "faults": faults,
    }


# --------------------------------------------------------------------------- daemon entry
def _setup_logging(stream) -> None:
    h = logging.StreamHandler(stream)
    h.setFormatter(logging.Formatter("%(asctime)s supervisor[%(process)d] %(levelname)s %(message)s"))
    root = logging.getLogger("rig.supervisor")
    root.handlers[:] = [h]
    root.setLevel(logging.INFO)
    root.propagate = False


def main(argv: list[str] | None = None) -> int:
    """``python -m rig.supervisor --config PATH --name RIG [--only N,..] [--bus B] [--ready-fd FD]``.

    The daemon form of ``rig up``. With ``--ready-fd``, one JSON line is written to that file
    descriptor when the rig is up or failed to come up (or an ``{"ok": false, "error": ...}``
    line when the supervisor cannot start), and the descriptor is closed.
    """
    ap = argparse.ArgumentParser(prog="python -m rig.supervisor")
    ap.add_argument("--config", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--only", default=None)
    ap.add_argument("--bus", default=None)
    ap.add_argument("--ready-fd", type=int, default=None)
    args = ap.parse_args(argv)
    _setup_logging(sys.stderr)
    ready_f = os.fdopen(args.ready_fd, "w", encoding="utf-8") if args.ready_fd is not None else None

    def tell(msg: dict[str, Any]) -> None:
        nonlocal ready_f
        if ready_f is None:
            return
        try:
            ready_f.write(json.dumps(msg, default=str) + "\n")
            ready_f.close()
        except OSError:
            pass  # `rig up` is gone (Ctrl-C); the rig stays up
        ready_f = None

    try:
        cfg = load_config(args.config)
        only = parse_only(args.only, cfg) if args.only else None
        sup = Supervisor(cfg, args.name, only=only, bus_override=args.bus)
        code = sup.run(on_ready=tell)
    except RigError as exc:
        log.error("%s", exc)
        tell({"ok": False, "error": str(exc), "already_up": isinstance(exc, AlreadyUp)})
        return 2
    tell({"ok": False, "error": "supervisor stopped before the rig was up"})
    return code


if __name__ == "__main__":
    sys.exit(main())
