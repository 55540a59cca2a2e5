"""A machine-stall watchdog for the timing tests: ``python stallwatch.py CPU OUT SECONDS``.

The benchmark's bare absolute-deadline loop (:func:`rig.schedule_bench.wake_errors`) at 1 ms,
pinned to one CPU at SCHED_FIFO 99 (above every process of the rig, so that nothing of the rig
can delay it), for SECONDS. It writes to OUT (JSON) every stretch in which it woke more than
``MIN_STALL_S`` late: ``{"cpu": N, "fifo": bool, "wakeups": N, "stalls": [[t_planned, t_woken],
...]}`` in ``time.time()`` seconds (the rig's clock), the catch-up wake-ups after a stall merged
into it. A wake-up that late at the highest priority is the machine's (a vCPU the host did not
run, a halted CPU woken late), not the rig's: the four-toy test sets every lost slot against these.
"""

from __future__ import annotations

import json
import os
import sys
import time

from rig.schedule_bench import wake_errors

PERIOD_S = 1e-3
MIN_STALL_S = 0.5e-3


def stalls(first_due: float, errs: list[float], period_s: float = PERIOD_S) -> list[list[float]]:
    """``[planned, woken]`` of each late stretch: wake-ups later than MIN_STALL_S, overlapping
    ones (a stall and the deadlines it ate) merged."""
    out: list[list[float]] = []
    for i, e in enumerate(errs):
        if e <= MIN_STALL_S:
            continue
        due = first_due + i * period_s
        if out and due <= out[-1][1]:
            out[-1][1] = max(out[-1][1], due + e)
        else:
            out.append([due, due + e])
    return out


def main(argv: list[str]) -> int:
    cpu, out, seconds = int(argv[0]), argv[1], float(argv[2])
    fifo = True
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
    except (OSError, AttributeError):
        fifo = False
    first = time.time() + PERIOD_S
    errs = wake_errors(seconds, PERIOD_S, first)
    with open(out + ".tmp", "w") as f:
        json.dump({"cpu": cpu, "fifo": fifo, "wakeups": len(errs), "stalls": stalls(first, errs)}, f)
    os.replace(out + ".tmp", out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
