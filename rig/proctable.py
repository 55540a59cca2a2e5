"""The supervisor's table of processes: one :class:`Proc` per registry entry, and its restart policy.

A :class:`Proc` starts its process (:meth:`Proc.spawn`, with the child set up to die with the
supervisor and to run at the entry's niceness and SCHED_FIFO priority), signals it, and records
its exit (:meth:`Proc.record_exit`, an :class:`ExitEvent`). :class:`RestartPolicy` decides what
an unrequested exit leads to, with time as an input:

* a node that exits with code 2 (a configuration error) before it ever ran is ``failed`` at once;
* an entry with ``restart = false`` is ``failed``;
* otherwise it is ``restarting``, after ``restart_backoff_s[k]`` seconds (``k`` = restarts within
  ``restart_window_s``, the last delay repeats), or ``failed`` after ``max_restarts`` in the window.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping, Sequence

from rig.errors import UsageError
from rig.processes import BrokerProcess, ManagedProcess
from rig.rundir import LOG_MARK, heartbeat_time, last_log_line, pid_alive
from rig.rtprio import START_NICE, realtime_env

#: Exit code of a process that failed on its configuration (rig.cli.main convention).
CONFIG_ERROR_EXIT = 2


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


def child_setup(nice: int, parent: int, rt_priority: int = 0, cpus: Sequence[int] = ()) -> Callable[[], None]:
    """Runs in the child before exec: die with the supervisor, apply the niceness increment, the
    CPU affinity of the CPU plan and the SCHED_FIFO priority (a real-time target's scheduling;
    the kernel's RT throttling keeps 5 % of each core for everything else)."""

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
        if cpus:
            try:
                os.sched_setaffinity(0, set(cpus))
            except (OSError, ValueError) as exc:
                os.write(2, f"rig: CPU affinity {sorted(cpus)} not available ({exc}); running on any CPU\n".encode())
        if rt_priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            except (OSError, AttributeError) as exc:
                os.write(2, f"rig: SCHED_FIFO priority {rt_priority} not available ({exc}); "
                            f"running with normal scheduling\n".encode())

    return setup


def popen_logged(p: Proc, argv: list[str], env: Mapping[str, str], cwd: Path, note: str,
                 stdin: int = subprocess.DEVNULL) -> subprocess.Popen:
    """Start ``argv`` for ``p`` (its CPU plan and priority applied, in a session of its own, dying
    with the supervisor), its output appended to ``p``'s log after a start line with ``note``.
    A node's SCHED_FIFO priority is not applied here but passed in ``$RIG_RT_PRIORITY``: the
    node runs its start-up at niceness START_NICE and takes the priority, and its configured
    niceness, when its start-up is done (:mod:`rig.rtprio`).
    Raises OSError when it cannot start."""
    prio, nice = p.spec.rt_priority, p.spec.nice
    if p.spec.kind == "node" and prio:  # (its start-up at START_NICE; it sets its own niceness after)
        env, prio, nice = realtime_env(prio, dict(env)), 0, START_NICE
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime())
    with open(p.log_path, "ab") as logf:
        logf.write(f"{LOG_MARK} start {p.name} {note} at {stamp}: {' '.join(argv)}\n".encode())
        logf.flush()
        return subprocess.Popen(
            argv,
            stdin=stdin,
            stdout=logf,
            stderr=subprocess.STDOUT,
            env=dict(env),
            cwd=str(cwd),
            start_new_session=True,
            preexec_fn=child_setup(nice, os.getpid(), prio, p.spec.cpus),
            close_fds=True,
        )


# --------------------------------------------------------------------------- one process
@dataclass(frozen=True)
class ExitEvent:
    """How a process ended, as :meth:`Proc.record_exit` recorded it."""

    rc: int  #: exit code, or minus the signal number
    how: str  #: "exited with code 1", "killed by SIGKILL", or what the caller said
    last_line: str  #: the last line of its log that the supervisor did not write
    requested: str | None  #: why the supervisor had asked it to stop ("restart", "watchdog", "stop", "down"), or None

    @property
    def detail(self) -> str:
        return f"{self.how} (last log line: {self.last_line})" if self.last_line else self.how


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
    #: The exit of ``popen`` is recorded (:meth:`record_exit`). Its returncode cannot say so:
    #: :meth:`alive` polls too, and the poll that sees the exit sets it before the reaper looks.
    exit_recorded: bool = False

    @property
    def name(self) -> str:
        return self.spec.name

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
        """The node's last sign of life (:func:`rig.rundir.heartbeat_time`); None: none yet."""
        if self.metrics_path is None:
            return None
        return heartbeat_time(self.metrics_path)

    def send_signal(self, sig: int) -> bool:
        """Signal the process (or the adopted broker); False when there is none to signal."""
        if self.adopted_pid is not None:
            try:
                os.kill(self.adopted_pid, sig)
                return True
            except ProcessLookupError:
                return False
        if self.popen is None or self.popen.returncode is not None:
            return False
        try:
            self.popen.send_signal(sig)
            return True
        except ProcessLookupError:
            return False

    def spawn(self, argv: list[str], env: Mapping[str, str], cwd: Path) -> str | None:
        """Start the process, its output appended to its log; None, or why it could not start
        (the process is then ``failed``)."""
        now = time.time()
        try:
            popen = popen_logged(self, argv, env, cwd, f"(restart {self.restarts})")
        except OSError as exc:
            self.popen = None
            self.state = "failed"
            self.reason = f"cannot start {argv[0]}: {exc}"
            return self.reason
        self.took_over(popen, now)
        return None

    def took_over(self, popen: subprocess.Popen, now: float) -> None:
        """``popen`` is now this process (just started, or a warm standby told to take over at
        wall time ``now``): it starts afresh."""
        self.popen = popen
        self.exit_recorded = False
        self.started_wall = now
        self.started_mono = time.monotonic()
        self.state = "starting" if self.spec.heartbeat or isinstance(self.spec, BrokerProcess) else "running"
        self.stopping = None
        self.kill_at = None
        self.next_start = None
        self.suspended = False
        self.resumed_wall = 0.0
        self.reason = ""

    def record_exit(self, rc: int, how: str | None = None) -> ExitEvent:
        """Record the exit (``last_exit``) and clear what only a live process has."""
        info: dict[str, Any] = {"code": rc if rc >= 0 else None, "signal": signal_name(-rc) if rc < 0 else None, "t": time.time()}
        if how is None:
            how = f"exited with code {rc}" if rc >= 0 else f"killed by {signal_name(-rc)}"
        else:
            info["code"] = None
        line = last_log_line(self.log_path)
        info["reason"] = how
        info["last_log_line"] = line
        self.last_exit = info
        self.exit_recorded = True
        self.kill_at = None
        self.suspended = False
        ev = ExitEvent(rc, how, line, self.stopping)
        self.stopping = None
        return ev


# --------------------------------------------------------------------------- restart policy
class RestartPolicy:
    """What an exit the supervisor did not ask for leads to (``[supervisor]`` settings).

    ``section`` needs ``restart_backoff_s``, ``max_restarts`` and ``restart_window_s``.
    """

    def __init__(self, section: Any):
        self.backoff_s = [float(x) for x in section.restart_backoff_s]
        self.max_restarts = int(section.max_restarts)
        self.window_s = float(section.restart_window_s)

    def after_crash(self, p: Proc, ev: ExitEvent, now: float) -> str:
        """Set ``p.state`` (``failed`` or ``restarting``), ``p.reason`` and ``p.next_start`` after
        ``ev`` at monotonic time ``now``; return a line for the log."""
        detail = ev.detail
        if ev.requested == "watchdog":
            detail = p.reason
        elif ev.rc == CONFIG_ERROR_EXIT and not p.ever_ran and p.spec.heartbeat:
            p.state = "failed"
            p.reason = detail
            return f"{p.name} failed at start, not restarting: {detail}"
        if not p.spec.restart:
            p.state = "failed"
            p.reason = f"{detail} (restart = false)"
            return f"{p.name} died, restart disabled: {detail}"
        while p.crash_times and now - p.crash_times[0] > self.window_s:
            p.crash_times.popleft()
        if len(p.crash_times) >= self.max_restarts:
            p.state = "failed"
            p.reason = f"{len(p.crash_times)} restarts within {self.window_s:g} s; last {detail}"
            return f"{p.name} failed: {p.reason}"
        delay = self.backoff_s[min(len(p.crash_times), len(self.backoff_s) - 1)] if self.backoff_s else 0.0
        p.crash_times.append(now)
        p.state = "restarting"
        p.reason = detail
        p.next_start = now + max(0.0, delay)
        return f"{p.name} {detail}; restarting in {delay:.2f} s"
