"""Process-level real-time settings of a node process (Linux): SCHED_FIFO, timer slack, and a
CPU idle-latency request (PM QoS)."""

from __future__ import annotations

import ctypes
import logging
import os
import sys
import threading

from rig.rtprio import priority_from_env

log = logging.getLogger("rig.runtime")


def set_realtime(priority: int) -> bool:
    """Run this process with SCHED_FIFO at ``priority`` (1..99); False when not permitted.

    Every thread of the process takes it, not only the calling one (Linux schedules threads, and
    a thread keeps the policy it was created with). The node's other threads (the buses' monitor
    threads) block for as long as their broker lives, so this costs nothing while the node runs.
    It matters when the node dies: a SIGKILLed process's memory is freed by whichever of its
    threads exits last, and at normal priority that thread waits behind every real-time process
    of the rig (measured on a 2-CPU machine with the rig up: 10-40 ms from the SIGKILL to the
    exit the supervisor waits for; the supervisor cannot start the warm standby before it)."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    param = os.sched_param(int(priority))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, param)
    except (OSError, ValueError) as exc:
        log.info("SCHED_FIFO priority %d refused (%s): normal scheduling", priority, exc)
        return False
    me = threading.get_native_id()
    for tid in _threads():
        if tid != me:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            except OSError:  # (a thread that ended just now)
                pass
    return True


def _threads() -> list[int]:
    """The ids of this process's threads (Linux: ``/proc/self/task``)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except (OSError, ValueError):
        return []


def set_timer_slack(ns: int = 1) -> bool:
    """Ask Linux for a timer slack of ``ns`` nanoseconds (sleeps end closer to their deadline)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, int(ns), 0, 0, 0) == 0  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def drop_realtime() -> int:
    """If this process runs under SCHED_FIFO, switch it to normal scheduling and return its
    priority (0: it was not real-time)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return 0
        prio = os.sched_getparam(0).sched_priority
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return prio
    except (OSError, AttributeError):
        return 0


def deferred_realtime() -> int:
    """The SCHED_FIFO priority this process is to run at once its start-up is done (0: none):
    the one its starter passed (:mod:`rig.rtprio`), else, when it was started under SCHED_FIFO
    anyway (by hand, ``chrt``), that one, dropped to normal scheduling for the start-up."""
    passed = priority_from_env()
    dropped = drop_realtime()
    return passed or dropped


def take_deferred_realtime() -> int:
    """For a helper process, once its start-up is done: take the priority of
    :func:`deferred_realtime`. Returns the priority it runs at (0: normal scheduling)."""
    prio = deferred_realtime()
    return prio if prio and set_realtime(prio) else 0


def background(on: bool) -> bool:
    """``on``: run this process under SCHED_IDLE (only when no other process wants the CPU: a warm
    standby's start-up must not slow the tools beside a running rig); off: normal scheduling
    again. False when the change is refused."""
    policy = getattr(os, "SCHED_IDLE" if on else "SCHED_OTHER", None)
    if policy is None:
        return False
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))
        return True
    except (OSError, ValueError) as exc:
        log.info("scheduling policy %s refused (%s)", "SCHED_IDLE" if on else "SCHED_OTHER", exc)
        return False


def startup_account() -> dict[str, float] | None:
    """What this process's start-up cost until now, from the kernel's own accounts: ``wall_s``
    since the exec, ``cpu_s`` (user and system, every thread) and ``wait_s``, the time its main
    thread was runnable but waiting for a CPU (``/proc/self/schedstat``'s run delay). A start
    whose wall time is mostly ``wait_s`` was held up by what else ran, not by its own work. None
    where /proc does not give them.

    >>> a = startup_account()                                          # doctest: +SKIP
    >>> sorted(a)                                                      # doctest: +SKIP
    ['cpu_s', 'wait_s', 'wall_s']
    """
    try:
        with open("/proc/self/stat", "rb") as f:
            stat = f.read()
        with open("/proc/uptime", "rb") as f:
            uptime = float(f.read().split()[0])
        with open("/proc/self/schedstat", "rb") as f:
            run_delay_ns = int(f.read().split()[1])
        # the fields after the command's closing parenthesis; starttime is field 22 of stat(5)
        start_ticks = int(stat[stat.rindex(b")") + 2:].split()[19])
    except (OSError, ValueError, IndexError):
        return None
    t = os.times()
    return {"wall_s": max(uptime - start_ticks / os.sysconf("SC_CLK_TCK"), 0.0),
            "cpu_s": t.user + t.system, "wait_s": run_delay_ns * 1e-9}


#: Linux's PM QoS device: while a process holds it open with a value written, no CPU enters an
#: idle state whose exit latency is above that many microseconds.
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def request_cpu_latency(us: int, device: str = CPU_LATENCY_DEVICE) -> tuple[int | None, str]:
    """Hold a CPU idle-state latency request of ``us`` microseconds (as cyclictest does) for the
    life of the process; returns ``(fd, "")``, or ``(None, why)`` when it is not available.

    On a virtual machine an idle vCPU halts and its wake-up waits for the host to run it again:
    a timer there fires 0.1-10 ms late, now and then (measured on the rig's 2-vCPU test machine:
    sleep lateness p99 146 us without the request, 36 us with it; see docs/bench.md). With 0,
    an idle CPU polls instead of halting. The request ends when the descriptor is closed (at exit,
    whatever the exit)."""
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        return None, f"{device}: {exc.strerror or exc}"
    try:
        os.write(fd, int(us).to_bytes(4, sys.byteorder, signed=True))
    except OSError as exc:
        os.close(fd)
        return None, f"{device}: {exc.strerror or exc}"
    return fd, ""
