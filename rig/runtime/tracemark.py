"""Trace marks: a node's own events in the kernel's trace, while ``rig trace`` records.

``rig trace`` sets up tracefs, writes the marker's path into the run directory's
:data:`TRACE_FILE` and sends ``SIGUSR2`` to every node process; each node then opens the marker
(tracefs ``trace_marker``) and writes one line per event of its own, which the kernel stamps on
the same clock as its ``sched_switch`` and ``sched_wakeup`` events. When the file is gone, the
next ``SIGUSR2`` closes the marker again. While no trace runs, a mark costs one attribute test.

A mark is one line of ``key=value`` words after the word ``rig``; times are the node's clock
(``time.time()``, the clock of the bus timestamps) in seconds with microsecond digits, so that a
reader can place them on the trace's clock (``now`` is when the mark was written)::

    rig node=daq1 ev=step now=T start=T end=T due=T
    rig node=daq1 ev=late_step now=T start=T due=T late_us=N
    rig node=daq1 ev=slot now=T win=W cc=N planned=T go=T enable_us=N
    rig node=daq1 ev=lost now=T win=W cc=N planned=T late_us=N enable_us=N
    rig node=core ev=ref now=T start=T cc=N master=ID
    rig node=daq1 ev=wake now=T planned=T trigger=T

``ev`` is one of :data:`EVENTS`. :func:`parse_mark` reads a line back.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

#: The file in the run directory that holds the marker's path while a trace runs.
TRACE_FILE = "tracing"
#: The events a node marks.
EVENTS = ("step", "late_step", "slot", "lost", "ref", "wake")
#: Where tracefs is mounted (the first that exists is used).
TRACEFS_MOUNTS = (Path("/sys/kernel/tracing"), Path("/sys/kernel/debug/tracing"))


class TraceMarks:
    """A node's trace marks: off (``on`` False) until :meth:`refresh` finds a trace running.

    Parameters
    ----------
    node : str
        The node's name (in every mark).
    run_dir : Path or None
        The rig's run directory, where ``rig trace`` leaves :data:`TRACE_FILE`.
    clock : callable
        The node's clock (``time.time``).
    """

    def __init__(self, node: str, run_dir: Path | None, clock=time.time):
        self.node = node
        self.run_dir = run_dir
        self.clock = clock
        self.on = False
        self.written = 0
        self.errors = 0
        self._fd: int | None = None
        self._head = f"rig node={node} ev="

    def refresh(self, *_: object) -> None:
        """Open the marker when a trace runs (its path in the run directory's file), else close
        it. Safe from a signal handler: it touches only this object and one descriptor."""
        path = None
        if self.run_dir is not None:
            try:
                path = (self.run_dir / TRACE_FILE).read_text().strip() or None
            except OSError:
                path = None
        if path is None:
            self.close()
            return
        if self._fd is not None:
            return
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        except OSError:
            self._fd = None
            self.errors += 1
            return
        self.on = True

    def close(self) -> None:
        self.on = False
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def mark(self, ev: str, **fields: float | int | str) -> None:
        """Write one mark (callers test :attr:`on` first, so that no trace costs nothing)."""
        fd = self._fd
        if fd is None:
            return
        words = [self._head + ev, f"now={self.clock():.6f}"]
        for k, v in fields.items():
            words.append(f"{k}={v:.6f}" if isinstance(v, float) else f"{k}={v}")
        try:
            os.write(fd, (" ".join(words) + "\n").encode())
            self.written += 1
        except OSError:
            self.errors += 1


def parse_mark(text: str) -> dict[str, str | float | int] | None:
    """The fields of one mark (``node``, ``ev``, ``now`` and the event's own), or None when
    ``text`` holds none. Numbers come back as int or float; the mark may sit inside a line of
    the kernel's trace (after its ``tracing_mark_write:`` prefix)."""
    i = text.find("rig node=")
    if i < 0:
        return None
    out: dict[str, str | float | int] = {}
    for word in text[i + 4:].split():
        k, sep, v = word.partition("=")
        if not sep:
            continue
        if k in ("node", "ev", "win"):
            out[k] = v
            continue
        try:
            out[k] = int(v)
        except ValueError:
            try:
                out[k] = float(v)
            except ValueError:
                out[k] = v
    if "node" not in out or "ev" not in out:
        return None
    return out


__all__ = ["EVENTS", "TRACEFS_MOUNTS", "TRACE_FILE", "TraceMarks", "parse_mark"]
