"""The host probe: one process per CPU, pinned, at SCHED_FIFO 99, that notes its late wake-ups.

A guest's scheduler trace cannot show that the machine (the hypervisor) took a CPU away: the
task on that CPU seems to go on running. A probe pinned to the CPU at SCHED_FIFO 99, above every
process of the rig, sleeps on absolute deadlines (``time.sleep`` to a ``time.monotonic``
deadline, which Python 3.11 serves with ``clock_nanosleep(TIMER_ABSTIME)``) at ~1 kHz and writes
one mark to the trace's marker when it woke more than ``late_us`` (100 us) late::

    rig probe cpu=N planned=T late_us=N

``T`` is its deadline on CLOCK_MONOTONIC, the trace's clock. With nothing above it runnable, such
a wake-up means the CPU was not the guest's (:mod:`rig.trace.explain` checks that nothing at its
priority ran). A probe costs its CPU a few per cent (a Python wake-up a millisecond) and never
outlives ``rig trace``: it stops on SIGTERM, when its parent dies (``PR_SET_PDEATHSIG``, and its
parent pid changing), when its stdin closes, and after ``--max-s`` in any case.

:class:`Probes` starts one per CPU and stops them (a context manager);
``python -m rig.trace.probe --cpu N --marker PATH`` is one probe.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterable

from rig.errors import RigError

#: The probe's real-time priority (above every rig process).
PROBE_RT_PRIO = 99
PROBE_HZ = 1000.0
LATE_US = 100
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def run(cpu: int, marker: str, hz: float = PROBE_HZ, late_us: int = LATE_US, max_s: float = 600.0,
        parent: int | None = None) -> int:
    """One probe's loop (see the module docstring); returns when told to stop."""
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches rig trace, which stops us
    _die_with_parent()
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PROBE_RT_PRIO))
    fd = os.open(marker, os.O_WRONLY)
    period, thr = 1.0 / hz, late_us / 1e6
    print("ready", flush=True)
    clock, sleep, write = time.monotonic, time.sleep, os.write
    t = clock() + period
    end = clock() + max_s
    n = 0
    while not stop:
        d = t - clock()
        if d > 0:
            sleep(d)
        now = clock()
        late = now - t
        if late > thr:
            write(fd, f"rig probe cpu={cpu} planned={t:.6f} late_us={round(late * 1e6)}\n".encode())
        t += period
        if now - t > period:  # a long stall: plan from now, not a burst of catch-up wake-ups
            t = now + period
        n += 1
        if n % 256 == 0 and (now > end or (parent is not None and os.getppid() != parent) or _stdin_closed()):
            break
    os.close(fd)
    return 0


def _stdin_closed() -> bool:
    try:
        r, _, _ = select.select([sys.stdin], [], [], 0)
    except (OSError, ValueError):
        return True
    return bool(r) and not sys.stdin.buffer.read1(64)


class ProbeError(RigError):
    """A probe could not be started (not root, no SCHED_FIFO, no marker)."""


class Probes:
    """One probe per CPU of ``cpus``, writing to ``marker``; started on enter, stopped on exit.

    ``pids`` maps each CPU to its probe's pid (the trace names them ``rig-trace probe cpuN``).
    """

    def __init__(self, cpus: Iterable[int], marker: str, *, hz: float = PROBE_HZ, late_us: int = LATE_US,
                 max_s: float = 600.0):
        self.cpus = tuple(cpus)
        self.marker = str(marker)
        self.hz, self.late_us, self.max_s = hz, late_us, max_s
        self.procs: dict[int, subprocess.Popen] = {}

    @property
    def pids(self) -> dict[int, int]:
        return {c: p.pid for c, p in self.procs.items()}

    def __enter__(self) -> Probes:
        try:
            for c in self.cpus:
                self.procs[c] = subprocess.Popen(
                    [sys.executable, "-m", "rig.trace.probe", "--cpu", str(c), "--marker", self.marker,
                     "--hz", str(self.hz), "--late-us", str(self.late_us), "--max-s", str(self.max_s),
                     "--parent", str(os.getpid())],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, close_fds=True)
            for c, p in self.procs.items():
                self._wait_ready(c, p)
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_ready(self, cpu: int, p: subprocess.Popen, timeout_s: float = 10.0) -> None:
        assert p.stdout is not None
        r, _, _ = select.select([p.stdout], [], [], timeout_s)
        line = p.stdout.readline().decode(errors="replace").strip() if r else ""
        if line != "ready":
            err = ""
            if p.poll() is not None and p.stderr is not None:
                lines = p.stderr.read().decode(errors="replace").strip().splitlines()
                err = lines[-1] if lines else ""
            why = err or f"no answer in {timeout_s:g} s"
            raise ProbeError(f"host probe on cpu{cpu}: did not start ({why})")

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self, grace_s: float = 2.0) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            for f in (p.stdin, p.stdout, p.stderr):
                if f is not None:
                    try:
                        f.close()
                    except OSError:
                        pass


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rig.trace.probe", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cpu", type=int, required=True)
    ap.add_argument("--marker", required=True, help="the trace_marker to write to")
    ap.add_argument("--hz", type=float, default=PROBE_HZ)
    ap.add_argument("--late-us", type=int, default=LATE_US)
    ap.add_argument("--max-s", type=float, default=600.0)
    ap.add_argument("--parent", type=int)
    a = ap.parse_args(argv)
    try:
        return run(a.cpu, a.marker, a.hz, a.late_us, a.max_s, a.parent)
    except OSError as exc:
        print(f"error: probe cpu{a.cpu}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
