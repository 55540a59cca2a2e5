"""How a starter hands a process the SCHED_FIFO priority that the process takes itself.

A process started at a real-time priority runs its start-up there: the interpreter, the
imports, the DBC, hundreds of milliseconds of CPU in which it holds up every process below that
priority on its CPU (the running nodes, the metrics writers at SCHED_FIFO 1 that carry the
heartbeats, the supervisor). The supervisor and the bench therefore start their real-time
children at normal scheduling with the priority in ``$RIG_RT_PRIORITY``; the child takes it
when its start-up is done (:func:`rig.runtime.osrt.deferred_realtime`). Standard library only:
the supervisor imports it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping

log = logging.getLogger("rig.runtime")

#: the environment variable that carries the priority
RT_PRIORITY_ENV = "RIG_RT_PRIORITY"

#: The niceness at which such a child runs its start-up: above the normally scheduled processes
#: beside the rig (a test's harness, the CLI), so that a node restarted on a loaded machine is
#: back in about the CPU time its start-up needs, yet below every real-time process (it holds up
#: no running node, writer or supervisor) and not above the tools altogether (CFS still gives a
#: nice-0 process about a tenth of what it gives this one).
START_NICE = -10


def realtime_env(priority: int, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's environment) with ``$RIG_RT_PRIORITY`` set to
    ``priority`` when it is > 0, else without it."""
    out = {k: v for k, v in (os.environ if env is None else env).items() if k != RT_PRIORITY_ENV}
    if priority > 0:
        out[RT_PRIORITY_ENV] = str(int(priority))
    return out


def priority_from_env() -> int:
    """The priority passed in ``$RIG_RT_PRIORITY`` (0: none, or not 1..99, which is logged), taken
    out of the environment so that the process's own children do not take it too."""
    raw = os.environ.pop(RT_PRIORITY_ENV, None)
    if raw is None:
        return 0
    try:
        prio = int(raw)
    except ValueError:
        prio = 0
    if not 1 <= prio <= 99:
        log.warning("$%s=%r: not a SCHED_FIFO priority (1..99); normal scheduling", RT_PRIORITY_ENV, raw)
        return 0
    return prio


__all__ = ["RT_PRIORITY_ENV", "START_NICE", "priority_from_env", "realtime_env"]
