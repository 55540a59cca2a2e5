"""A node's pulse: its loop's own heartbeat, in shared memory, for the supervisor's watchdog.

The metrics file (``metrics/NODE.json``) is written by the node's helper process at SCHED_FIFO 1
(:class:`rig.metrics.WriterProcess`), so its age says as much about that helper's share of a busy
machine as about the node: on a machine whose real-time work filled both CPUs for a few seconds,
the helpers of five healthy nodes were held off at once, their heartbeats went 2.5-2.9 s stale and
the watchdog stopped all five (``rig demo``, then a restart storm). The pulse is written by the
node's loop itself: ``NODE.pulse`` beside the metrics file, 16 bytes mapped into the node
(``<dQ``: the wall time of the beat, the number of beats), stored into about ten times a second
with no system call; the supervisor reads it through the page cache. A loop that hangs stops
beating; a loop that runs, however late, does not.
"""

from __future__ import annotations

import mmap
import os
from pathlib import Path

# the reading side lives with the run directory (``rig status`` reads pulses without the runtime)
from rig.rundir import PULSE_FORMAT as _FMT, heartbeat_time, read_pulse  # noqa: F401 - re-exported

#: Seconds between beats.
PERIOD_S = 0.1


class Pulse:
    """The writing side: ``beat(now)`` stores the time ``now`` (``time.time()``)."""

    def __init__(self, path: Path):
        self.path = path
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.ftruncate(fd, _FMT.size)
            self._mm = mmap.mmap(fd, _FMT.size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        self.beats = 0
        self.last = float("-inf")

    def beat(self, now: float) -> None:
        self.beats += 1
        self.last = now
        _FMT.pack_into(self._mm, 0, now, self.beats)

    def close(self) -> None:
        try:
            self._mm.close()
        except (BufferError, ValueError):
            pass
