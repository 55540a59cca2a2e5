"""The machine and its processes: CPU time per process, the machine's busy time, real-time
processes, SCHED_FIFO for a child, and a description of the machine."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass
from typing import Any
from collections.abc import Callable, Mapping


@dataclass(frozen=True)
class ProcCpu:
    """CPU time a process has used, and when it started (which tells a restarted process with a
    reused pid from the one measured before)."""

    cpu_s: float
    start_ticks: int


def proc_cpu_s(pid: int) -> ProcCpu | None:
    """The CPU time (utime + stime) and start time of ``pid`` from /proc, or None."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            parts = f.read().rsplit(b")", 1)[1].split()
        return ProcCpu((int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK"), int(parts[19]))
    except (OSError, IndexError, ValueError):
        return None


def cpu_pct(before: Mapping[str, ProcCpu | None], after: Mapping[str, ProcCpu | None],
            elapsed_s: float) -> dict[str, float | None]:
    """CPU per process in % of one core between two :func:`proc_cpu_s` readings (None: the
    process was restarted or is gone)."""
    out: dict[str, float | None] = {}
    for k, b in before.items():
        a = after.get(k)
        if b is None or a is None or a.start_ticks != b.start_ticks or elapsed_s <= 0:
            out[k] = None
        else:
            out[k] = round(100.0 * (a.cpu_s - b.cpu_s) / elapsed_s, 1)
    return out


def _all_cpus_s() -> list[float] | None:
    """/proc/stat's first line (all cores): user, nice, system, idle, iowait, irq, softirq, steal,
    in CPU seconds; None when it cannot be read."""
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()
        tick = os.sysconf("SC_CLK_TCK")
        return [int(x) / tick for x in parts[1:9]] if len(parts) >= 9 else None
    except (OSError, ValueError):
        return None


def machine_busy_s() -> float | None:
    """CPU seconds the whole machine has been busy (all cores: user, nice, system, irq, softirq,
    steal), from /proc/stat."""
    t = _all_cpus_s()
    if t is None:
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = t
    return user + nice + system + irq + softirq + steal


def machine_steal_s() -> float | None:
    """CPU seconds the hypervisor has taken from the machine's vCPUs (all of them: /proc/stat's
    steal, time it ran something else while a vCPU wanted to run)."""
    t = _all_cpus_s()
    return t[7] if t is not None else None


def realtime_processes(exclude: set[int] = frozenset()) -> list[int]:
    """Pids of SCHED_FIFO / SCHED_RR user processes on the machine (other work that preempts
    ours; kernel threads are left out, and so are the children of ``exclude``: a real-time
    node's metrics writer runs SCHED_FIFO 1)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) in exclude:
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as f:
                parts = f.read().rsplit(b")", 1)[1].split()
            ppid = int(parts[1])
            if int(parts[38]) in (1, 2) and int(d) != 2 and ppid != 2 and ppid not in exclude:  # not kernel threads
                out.append(int(d))
        except (OSError, IndexError, ValueError):
            continue
    return out


#: prctl(2) option: the signal a process gets when the thread that started it dies.
_PR_SET_PDEATHSIG = 1


def bench_child() -> Callable[[], None]:
    """A ``preexec_fn`` for the bench's own processes: SIGKILL when the bench dies (a bench ended
    by SIGTERM or SIGKILL leaves no bare loop or node of its own spinning: Linux's parent-death
    signal). A real-time one gets its priority through its environment
    (:func:`rig.rtprio.realtime_env`) and takes it when started, not here: its start-up at that
    priority would hold up the rig it measures."""
    import ctypes
    import signal

    parent = os.getpid()
    kill = int(signal.SIGKILL)
    try:  # looked up here: the child, between fork and exec, only calls it
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        prctl = None

    def setup() -> None:
        if prctl is not None:
            prctl(_PR_SET_PDEATHSIG, kill, 0, 0, 0)
        if os.getppid() != parent:  # the bench died before the signal was set
            os._exit(1)
    return setup


def loadavg() -> list[float] | None:
    """The load averages over 1, 5 and 15 minutes."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine() -> dict[str, Any]:
    """The machine the figures were measured on."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    return {"nproc": usable, "cpus": os.cpu_count(), "arch": platform.machine(), "kernel": platform.release(),
            "python": platform.python_version(), "loadavg": loadavg(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %z")}
