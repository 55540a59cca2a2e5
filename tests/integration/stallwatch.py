"""A machine-stall watchdog for the timing tests: ``python stallwatch.py CPU OUT SECONDS``.

Pinned to one CPU at SCHED_FIFO 99 (above every process of the rig, so that nothing of the rig
can delay it), it sleeps on absolute 1 ms deadlines for SECONDS and writes to OUT (JSON) every
wake-up that came more than ``MIN_STALL_S`` late: ``{"cpu": N, "fifo": bool, "wakeups": N,
"stalls": [[t_planned, t_woken], ...]}`` in ``time.time()`` seconds (the rig's clock). A wake-up
that late at the highest priority is the machine's (a vCPU the host did not run, a halted CPU
woken late), not the rig's: the four-toy test sets every lost slot against these.
"""

from __future__ import annotations

import json
import os
import sys
import time

PERIOD_S = 1e-3
MIN_STALL_S = 0.5e-3


def main(argv: list[str]) -> int:
    cpu, out, seconds = int(argv[0]), argv[1], float(argv[2])
    fifo = True
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
    except (OSError, AttributeError):
        fifo = False
    stalls = []
    n = 0
    t0 = time.time()
    due = t0 + PERIOD_S
    while due - t0 < seconds:
        d = due - time.time()
        if d > 0:
            time.sleep(d)
        woke = time.time()
        n += 1
        if woke - due > MIN_STALL_S:
            stalls.append([due, woke])
        due += PERIOD_S
        if woke > due:  # skip the deadlines a stall ate
            due = woke + PERIOD_S
    with open(out + ".tmp", "w") as f:
        json.dump({"cpu": cpu, "fifo": fifo, "wakeups": n, "stalls": stalls}, f)
    os.replace(out + ".tmp", out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
