"""The kernel's trace text, line by line, into events: switches, wake-ups and marks.

tracefs prints one event a line (the ``trace`` file of an instance)::

    <comm>-<pid> [(<tgid>)] [<cpu>] <flags> <seconds>: <event>: <body>
      python3-1234  [001] d..2. 123.456789: sched_switch: prev_comm=python3 prev_pid=1234 prev_prio=79
          prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
      <idle>-0      [000] dNh4. 123.456800: sched_wakeup: comm=python3 pid=1234 prio=79 target_cpu=000
      python3-1234  [001] ...1. 123.456900: tracing_mark_write: rig node=daq1 ev=slot now=...

(the sched_switch line is one line in the file). ``prio`` is the kernel's priority: 0..99 for the
real-time classes (``99 - rtprio``: SCHED_FIFO 99 prints 0, FIFO 20 prints 79), 100..139 for
SCHED_OTHER (nice 0 prints 120). A line ``CPU:N [LOST M EVENTS]`` counts events the buffer
dropped. Marks are the nodes' (:func:`rig.runtime.tracemark.parse_mark`), the host probes'
(``rig probe cpu=N planned=T late_us=N``, :mod:`rig.trace.probe`) and ``rig trace``'s own
(``rig trace ev=start`` and ``ev=stop``, the ends of the recording).

:func:`parse_text` reads a whole trace into a :class:`Parsed`; :func:`parse_line` one line.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from rig.runtime.tracemark import parse_mark

_LINE_RE = re.compile(
    r"^[ \t]*(?P<comm>[^\n]*?)-(?P<pid>\d+) +(?:\( *[-\d]+\) +)?\[(?P<cpu>\d+)\] +(?:\S{4,6} +)?"
    r"(?P<ts>\d+\.\d+): (?P<event>\w+): ?(?P<body>[^\n]*)$", re.M)
_SWITCH_RE = re.compile(
    r"prev_comm=(?P<pc>.*?) prev_pid=(?P<pp>-?\d+) prev_prio=(?P<ppr>-?\d+) prev_state=(?P<ps>\S+) "
    r"==> next_comm=(?P<nc>.*?) next_pid=(?P<np>-?\d+) next_prio=(?P<npr>-?\d+)")
_WAKEUP_RE = re.compile(r"comm=(?P<c>.*?) pid=(?P<p>-?\d+) prio=(?P<pr>-?\d+)(?: success=\d)? target_cpu=(?P<t>\d+)")
_LOST_RE = re.compile(r"^ *CPU:(?P<cpu>\d+) \[LOST (?P<n>\d+) EVENTS\]", re.M)
_PROBE_RE = re.compile(r"rig probe cpu=(?P<cpu>\d+) planned=(?P<planned>\d+\.\d+) late_us=(?P<late>\d+)")
_TRACER_RE = re.compile(r"rig trace ev=(?P<ev>\w+)")


@dataclass(frozen=True, slots=True)
class Switch:
    """``sched_switch`` on ``cpu`` at ``ts``: ``prev`` leaves the CPU in ``prev_state``, ``next`` takes it."""

    ts: float
    cpu: int
    prev_comm: str
    prev_pid: int
    prev_prio: int
    prev_state: str
    next_comm: str
    next_pid: int
    next_prio: int

    @property
    def preempted(self) -> bool:
        """The previous task left the CPU still runnable (``R``, ``R+``): it waits for a CPU."""
        return self.prev_state.startswith("R")

    @property
    def stopped(self) -> bool:
        """The previous task left the CPU stopped (``T``: by a signal, SIGSTOP say; ``t``: by a
        tracer): it runs again only when it is continued, whatever the CPUs do."""
        return self.prev_state[:1] in ("T", "t")


@dataclass(frozen=True, slots=True)
class Wakeup:
    """``sched_wakeup`` at ``ts``: task ``pid`` becomes runnable, to run on ``target_cpu``."""

    ts: float
    cpu: int
    comm: str
    pid: int
    prio: int
    target_cpu: int


@dataclass(frozen=True, slots=True)
class Mark:
    """A node's trace mark (fields as :func:`rig.runtime.tracemark.parse_mark` gives them),
    stamped ``ts`` by the kernel; written by task ``pid`` on ``cpu``."""

    ts: float
    cpu: int
    pid: int
    fields: dict

    @property
    def node(self) -> str:
        return str(self.fields["node"])

    @property
    def ev(self) -> str:
        return str(self.fields["ev"])


@dataclass(frozen=True, slots=True)
class ProbeMark:
    """A host probe on ``probe_cpu`` woke ``late_us`` after its deadline ``planned`` (trace clock)."""

    ts: float
    probe_cpu: int
    pid: int
    planned: float
    late_us: int


@dataclass(frozen=True, slots=True)
class TracerMark:
    """``rig trace``'s own mark: ``ev`` is ``start`` or ``stop``."""

    ts: float
    ev: str


@dataclass
class Parsed:
    """A whole trace: its events in file order (time order) and the counts of what was dropped."""

    switches: list[Switch] = field(default_factory=list)
    wakeups: list[Wakeup] = field(default_factory=list)
    marks: list[Mark] = field(default_factory=list)
    probes: list[ProbeMark] = field(default_factory=list)
    tracer: list[TracerMark] = field(default_factory=list)
    #: CPU -> events the buffer lost (``[LOST N EVENTS]`` lines)
    lost_events: dict[int, int] = field(default_factory=dict)
    #: lines that looked like events but could not be read
    unreadable: int = 0
    #: CPU -> the last event's time (where that CPU's record ends)
    last_ts: dict[int, float] = field(default_factory=dict)

    def add(self, ev: object) -> None:
        if isinstance(ev, Switch):
            self.switches.append(ev)
        elif isinstance(ev, Wakeup):
            self.wakeups.append(ev)
        elif isinstance(ev, Mark):
            self.marks.append(ev)
        elif isinstance(ev, ProbeMark):
            self.probes.append(ev)
        elif isinstance(ev, TracerMark):
            self.tracer.append(ev)

    def span(self) -> tuple[float, float] | None:
        """The recording's ends: ``rig trace``'s start and stop marks, else the first and last events."""
        starts = [m.ts for m in self.tracer if m.ev == "start"]
        stops = [m.ts for m in self.tracer if m.ev == "stop"]
        ts = [e.ts for e in (*self.switches[:1], *self.wakeups[:1], *self.marks[:1])]
        te = [e.ts for e in (*self.switches[-1:], *self.wakeups[-1:], *self.marks[-1:])]
        a = min(starts) if starts else (min(ts) if ts else None)
        b = max(stops) if stops else (max(te) if te else None)
        return (a, b) if a is not None and b is not None else None


def _mark(ts: float, cpu: int, pid: int, body: str) -> Mark | ProbeMark | TracerMark | None:
    if body.startswith("rig probe "):
        m = _PROBE_RE.search(body)
        if m is None:
            return None
        return ProbeMark(ts, int(m["cpu"]), pid, float(m["planned"]), int(m["late"]))
    if body.startswith("rig trace "):
        m = _TRACER_RE.search(body)
        return TracerMark(ts, m["ev"]) if m else None
    fields = parse_mark(body)
    return Mark(ts, cpu, pid, fields) if fields is not None else None


def _switch(ts: float, cpu: int, body: str) -> Switch | None:
    w = body.split(" ")
    if len(w) == 8 and w[4] == "==>" and w[0].startswith("prev_comm=") and w[5].startswith("next_comm="):
        try:  # the common case, no space in either comm: 3x faster than the regular expression
            return Switch(ts, cpu, w[0][10:], int(w[1][9:]), int(w[2][10:]), w[3][11:], w[5][10:], int(w[6][9:]),
                          int(w[7][10:]))
        except ValueError:
            pass
    s = _SWITCH_RE.search(body)
    if s is None:
        return None
    return Switch(ts, cpu, s["pc"], int(s["pp"]), int(s["ppr"]), s["ps"], s["nc"], int(s["np"]), int(s["npr"]))


def _event(ts: float, cpu: int, pid: int, event: str, body: str) -> Switch | Wakeup | Mark | ProbeMark | TracerMark | None:
    if event == "sched_switch":
        return _switch(ts, cpu, body)
    if event == "sched_wakeup":
        w = _WAKEUP_RE.search(body)
        if w is None:
            return None
        return Wakeup(ts, cpu, w["c"], int(w["p"]), int(w["pr"]), int(w["t"]))
    if event == "tracing_mark_write":
        return _mark(ts, cpu, pid, body)
    return None


def parse_line(line: str) -> Switch | Wakeup | Mark | ProbeMark | TracerMark | None:
    """One line of the trace as an event; None for a header, comment, other event or a line
    this module cannot read."""
    m = _LINE_RE.match(line)
    if m is None:
        return None
    return _event(float(m["ts"]), int(m["cpu"]), int(m["pid"]), m["event"], m["body"])


def parse_text(text: str) -> Parsed:
    """A whole trace (the ``trace`` file's text)."""
    out = Parsed()
    for m in _LINE_RE.finditer(text):
        event = m["event"]
        ts, cpu = float(m["ts"]), int(m["cpu"])
        ev = _event(ts, cpu, int(m["pid"]), event, m["body"])
        if ev is None:
            if event in ("sched_switch", "sched_wakeup") or m["body"].startswith("rig "):
                out.unreadable += 1
            continue
        out.add(ev)
        out.last_ts[cpu] = ts
    for lost in _LOST_RE.finditer(text):
        c = int(lost["cpu"])
        out.lost_events[c] = out.lost_events.get(c, 0) + int(lost["n"])
    return out


__all__ = ["Mark", "Parsed", "ProbeMark", "Switch", "TracerMark", "Wakeup", "parse_line", "parse_text"]
