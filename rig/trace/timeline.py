"""A recording and what it says, on the trace's clock: who ran on each CPU, what the nodes did.

:class:`Recording` is what ``rig trace`` took (the parsed trace, the rig's tasks by thread id,
the nodes and the CPUs they may run on); :class:`Timeline` derives from it:

- ``slices[cpu]``: who held the CPU from when to when (:class:`Slice`), from ``sched_switch``
  (the task before the CPU's first switch held it from the start of the recording);
- ``states[tid]``: a node thread's state (``running``, ``waiting`` for a CPU, ``sleeping``,
  ``stopped``) over time (:class:`StateSpan`), from ``sched_switch`` (``prev_state`` R: preempted,
  still waiting; T or t: stopped, by a signal or a tracer) and ``sched_wakeup`` (SIGCONT wakes a
  stopped thread too);
- ``nodes[name]``: a node's own events (:class:`NodeTrack`), their times moved from the node's
  clock (``time.time()``) to the trace's (CLOCK_MONOTONIC) by the node's offset: the median of
  ``ts - now`` over its marks (the kernel stamps a mark ``ts`` as the node writes it at ``now``);
- ``stalls[cpu]``: the host probe's late wake-ups (:class:`Stall`): the CPU was not the guest's
  from the probe's deadline ``planned`` to the kernel's wake-up of the probe (its
  ``sched_wakeup``; without one, to ``planned + late``), unless a guest task at the probe's
  priority or above held it for most of that time. A probe woken on time that ran late waited
  for a guest task to give the CPU up (on a kernel without preemption, ``preempt=none``, a task
  inside a system call keeps the CPU until it yields): that delay is the task's, not the host's;
- a probe that *held* its CPU longer than :data:`PROBE_HOLD_S` after it came on (its work per
  wake-up is a few microseconds of Python: read the clock, maybe write a mark) did not run its
  work in that time: the machine took the CPU while the guest's trace shows the probe on it
  (:meth:`Timeline.host_at`).
"""

from __future__ import annotations

import bisect
import statistics
from dataclasses import dataclass, field
from collections.abc import Iterable, Mapping

from rig.trace.parse import Mark, Parsed, Switch, Wakeup

#: The kernel priority the probes run at (SCHED_FIFO 99 prints as 0).
PROBE_PRIO = 0
#: A probe's wake-up this late or later is the host's (when nothing above the probe ran).
PROBE_WAKE_LATE_S = 50e-6
#: A wake-up of the probe this long before its deadline still belongs to it (clock rounding).
PROBE_WAKE_SLACK_S = 20e-6
#: A probe on its CPU longer than this after it came on was held up by the machine (a probe's
#: wake-up takes ~5-30 us of its CPU; at SCHED_FIFO 99 no guest task can take the CPU from it).
PROBE_HOLD_S = 200e-6
RUNNING, WAITING, SLEEPING, STOPPED = "running", "waiting", "sleeping", "stopped"


@dataclass(frozen=True)
class Task:
    """A thread the trace names: ``name`` (the rig process's, e.g. ``daq1``), ``kind`` (``rig``
    for the rig's processes and their threads and children, ``tracer`` for ``rig trace`` and its
    probes) and ``process`` (the rig process it belongs to)."""

    name: str
    kind: str
    process: str


@dataclass(frozen=True)
class NodeInfo:
    """A node process: its pid (the main thread, the one that serves the slots) and the CPUs it
    may run on (its affinity when the recording began). A node restarted while recording has
    another pid for its later marks: :attr:`Recording.affinity` holds that one's CPUs."""

    name: str
    pid: int
    cpus: tuple[int, ...]


@dataclass
class Recording:
    """What ``rig trace`` recorded (see the module docstring)."""

    rig: str
    seconds: float
    cpus: tuple[int, ...]
    parsed: Parsed
    tasks: Mapping[int, Task]
    nodes: Mapping[str, NodeInfo]
    #: CPU -> events the buffer dropped (the instance's stats)
    dropped: Mapping[int, int] = field(default_factory=dict)
    #: the rig's processes (nodes, brokers, the supervisor): name -> pid
    processes: Mapping[str, int] = field(default_factory=dict)
    #: pid -> the CPUs it may run on, for every node process seen while recording
    affinity: Mapping[int, tuple[int, ...]] = field(default_factory=dict)
    #: the kernel's RT throttling was on during the recording (``sched_rt_runtime_us`` >= 0 at its
    #: start or end; None: not known)
    rt_throttling: bool | None = None
    #: per CPU, the steal time ``/proc/stat`` counted while recording (s, in its 10 ms ticks): the
    #: hypervisor's own count of the time it ran something else while the vCPU wanted to run
    steal_s: Mapping[int, float] = field(default_factory=dict)

    def node_cpus(self, node: str, pid: int | None) -> tuple[int, ...]:
        """The CPUs node process ``pid`` may run on (all the recording's CPUs when unknown)."""
        got = self.affinity.get(pid) if pid is not None else None
        info = self.nodes.get(node)
        if got is None and info is not None and info.pid == pid:
            got = info.cpus
        cpus = tuple(c for c in (got or ()) if c in self.cpus)
        return cpus or tuple(self.cpus)
    #: what the user should know (a node that made no marks, dropped events, ...)
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class Slice:
    """Task ``pid`` (``comm``, kernel priority ``prio``) held ``cpu`` from ``start`` to ``end``."""

    cpu: int
    start: float
    end: float
    pid: int
    comm: str
    prio: int


@dataclass(frozen=True, slots=True)
class StateSpan:
    """A thread's state from ``start`` to ``end``; ``cpu``: where it runs, or would run."""

    start: float
    end: float
    state: str
    cpu: int


@dataclass(frozen=True, slots=True)
class Step:
    start: float
    end: float
    due: float


@dataclass(frozen=True, slots=True)
class LateStep:
    start: float
    due: float
    late_us: int
    pid: int = 0  #: the node thread that marked it


@dataclass(frozen=True, slots=True)
class Slot:
    """A slot's Tx trigger ``planned`` and its send ``go`` (``go`` None: the slot was lost)."""

    win: str
    cc: int
    planned: float
    go: float | None
    enable_s: float
    late_us: int | None = None
    pid: int = 0  #: the node thread that marked it (the one that serves the slots)


@dataclass(frozen=True, slots=True)
class Ref:
    start: float
    cc: int
    master: int


@dataclass
class NodeTrack:
    """A node's own events on the trace's clock (``offset_s``: trace clock minus node clock)."""

    name: str
    offset_s: float
    steps: list[Step] = field(default_factory=list)
    late_steps: list[LateStep] = field(default_factory=list)
    slots: list[Slot] = field(default_factory=list)
    lost: list[Slot] = field(default_factory=list)
    refs: list[Ref] = field(default_factory=list)
    wakes: list[float] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class Stall:
    """The probe on ``cpu`` was due at ``start`` and came ``late_us`` late. ``end`` is when the
    kernel woke it (its ``sched_wakeup``): until then the CPU did not serve the probe's timer.
    ``guest_us`` of [start, end] a guest task at the probe's priority or above held the CPU;
    ``host``: the rest dominates, and the machine had the CPU (the delay from the wake-up to the
    probe running is the guest's: a task that did not yield the CPU, e.g. inside the kernel on a
    kernel without preemption, and counts as that task's)."""

    cpu: int
    start: float
    end: float
    late_us: int
    guest_us: float
    host: bool


# --------------------------------------------------------------------------- builders
def cpu_slices(switches: Iterable[Switch], cpus: Iterable[int], t0: float, t1: float) -> dict[int, list[Slice]]:
    """Who held each CPU, from ``t0`` to ``t1`` (the task a CPU's first switch takes off it held
    it from ``t0``; the last task to come on holds it to ``t1``)."""
    out: dict[int, list[Slice]] = {c: [] for c in cpus}
    cur: dict[int, tuple[float, int, str, int]] = {}
    for s in switches:
        if s.ts < t0 or s.ts > t1:
            continue
        lst = out.setdefault(s.cpu, [])
        start, pid, comm, prio = cur.get(s.cpu, (t0, s.prev_pid, s.prev_comm, s.prev_prio))
        if s.ts > start:
            lst.append(Slice(s.cpu, start, s.ts, pid, comm, prio))
        cur[s.cpu] = (s.ts, s.next_pid, s.next_comm, s.next_prio)
    for c, (start, pid, comm, prio) in cur.items():
        if t1 > start:
            out[c].append(Slice(c, start, t1, pid, comm, prio))
    return out


def task_states(switches: list[Switch], wakeups: list[Wakeup], tids: Iterable[int],
                t0: float, t1: float) -> dict[int, list[StateSpan]]:
    """The states of threads ``tids`` from ``t0`` to ``t1`` (see the module docstring)."""
    want = set(tids)
    # (ts, order at one instant: a wake-up before a switch, then the file's order), tid, state, cpu
    evs: list[tuple[float, int, int, int, str, int]] = []
    for i, w in enumerate(wakeups):
        if w.pid in want:
            evs.append((w.ts, 0, i, w.pid, "woken", w.target_cpu))
    for i, s in enumerate(switches):
        if s.prev_pid in want:
            state = WAITING if s.preempted else STOPPED if s.stopped else SLEEPING
            evs.append((s.ts, 1, 2 * i, s.prev_pid, state, s.cpu))
        if s.next_pid in want:
            evs.append((s.ts, 1, 2 * i + 1, s.next_pid, RUNNING, s.cpu))
    evs.sort()
    cur: dict[int, tuple[float, str, int]] = {}
    out: dict[int, list[StateSpan]] = {t: [] for t in want}
    for ts, _, _, tid, new, cpu in evs:
        if tid not in cur:  # the first event says what came before it
            before = {RUNNING: WAITING, "woken": SLEEPING}.get(new, RUNNING)
            cur[tid] = (t0, before, cpu)
        start, state, last_cpu = cur[tid]
        if new == "woken":
            if state not in (SLEEPING, STOPPED):
                continue
            new = WAITING
        if ts > start and ts >= t0:
            out[tid].append(StateSpan(max(start, t0), min(ts, t1), state, last_cpu))
        cur[tid] = (ts, new, cpu)
    for tid, (start, state, cpu) in cur.items():
        if t1 > start:
            out[tid].append(StateSpan(max(start, t0), t1, state, cpu))
    return out


def _f(fields: Mapping, key: str, default: float = 0.0) -> float:
    v = fields.get(key, default)
    return float(v) if isinstance(v, int | float) else default


def node_tracks(marks: Iterable[Mark]) -> dict[str, NodeTrack]:
    """The nodes' marks, per node, on the trace's clock (see the module docstring)."""
    by_node: dict[str, list[Mark]] = {}
    for m in marks:
        by_node.setdefault(m.node, []).append(m)
    out = {}
    for node, ms in by_node.items():
        off = statistics.median(m.ts - _f(m.fields, "now") for m in ms)
        tr = NodeTrack(node, off)
        for m in ms:
            _add_mark(tr, m.ev, m.fields, off, m.pid)
        out[node] = tr
    return out


def _add_mark(tr: NodeTrack, ev: str, f: Mapping, off: float, pid: int) -> None:
    if ev == "step":
        tr.steps.append(Step(_f(f, "start") + off, _f(f, "end") + off, _f(f, "due") + off))
    elif ev == "late_step":
        tr.late_steps.append(LateStep(_f(f, "start") + off, _f(f, "due") + off, int(_f(f, "late_us")), pid))
    elif ev == "slot":
        tr.slots.append(Slot(str(f.get("win")), int(_f(f, "cc")), _f(f, "planned") + off, _f(f, "go") + off,
                             _f(f, "enable_us") / 1e6, None, pid))
    elif ev == "lost":
        tr.lost.append(Slot(str(f.get("win")), int(_f(f, "cc")), _f(f, "planned") + off, None,
                            _f(f, "enable_us") / 1e6, int(_f(f, "late_us")), pid))
    elif ev == "ref":
        tr.refs.append(Ref(_f(f, "start") + off, int(_f(f, "cc")), int(_f(f, "master"))))
    elif ev == "wake":
        tr.wakes.append(_f(f, "planned") + off)


# --------------------------------------------------------------------------- the timeline
def _spans_in(spans: list, starts: list[float], a: float, b: float) -> list:
    """The spans (sorted by ``start``, whose starts are ``starts``) that overlap [a, b]."""
    i = max(0, bisect.bisect_right(starts, a) - 1)
    out = []
    while i < len(spans) and spans[i].start < b:
        if spans[i].end > a:
            out.append(spans[i])
        i += 1
    return out


def _span_at(spans: list, starts: list[float], t: float):
    """The span (sorted by ``start``, whose starts are ``starts``) holding ``t``, or None."""
    i = bisect.bisect_right(starts, t) - 1
    return spans[i] if 0 <= i < len(spans) and spans[i].end >= t else None


def overlap(a: float, b: float, c: float, d: float) -> float:
    """Length of [a, b] and [c, d] in common (0 when apart)."""
    return max(0.0, min(b, d) - max(a, c))


class Timeline:
    """The recording's derived views (see the module docstring)."""

    def __init__(self, rec: Recording):
        self.rec = rec
        span = rec.parsed.span() or (0.0, 0.0)
        self.t0, self.t1 = span
        p = rec.parsed
        self.slices = cpu_slices(p.switches, rec.cpus, self.t0, self.t1)
        self._starts = {c: [s.start for s in lst] for c, lst in self.slices.items()}
        tids = {n.pid for n in rec.nodes.values()} | {m.pid for m in p.marks}
        self.states = task_states(p.switches, p.wakeups, tids, self.t0, self.t1)
        self._state_starts = {t: [s.start for s in lst] for t, lst in self.states.items()}
        self.nodes = node_tracks(p.marks)
        self.stalls = self._stalls()
        #: the probes' pids (named ``rig-trace probe cpuN`` in the recording's tasks)
        self.probe_pids = {pid for pid, t in rec.tasks.items() if t.kind == "tracer" and " probe cpu" in t.name}
        self.probe_pids |= {pm.pid for pm in p.probes}
        #: CPU -> where its record ends (earlier than t1 when the buffer dropped events)
        self.covered = {c: (p.last_ts.get(c, self.t0) if rec.dropped.get(c) or p.lost_events.get(c) else self.t1)
                        for c in rec.cpus}

    # ------------------------------------------------------------------ names
    def name_of(self, pid: int, comm: str = "") -> str:
        if pid == 0:
            return "idle"
        t = self.rec.tasks.get(pid)
        return t.name if t is not None else (comm or f"pid {pid}")

    def kind_of(self, pid: int) -> str:
        """``idle``, ``rig`` (a process of the rig), ``tracer`` (rig trace, its probes) or ``other``."""
        if pid == 0:
            return "idle"
        t = self.rec.tasks.get(pid)
        return t.kind if t is not None else "other"

    def process_of(self, pid: int) -> str | None:
        t = self.rec.tasks.get(pid)
        return t.process if t is not None else None

    # ------------------------------------------------------------------ queries
    def slices_in(self, cpu: int, a: float, b: float) -> list[Slice]:
        """The slices of ``cpu`` that overlap [a, b]."""
        return _spans_in(self.slices.get(cpu) or [], self._starts.get(cpu, []), a, b)

    def occupant_at(self, cpu: int, t: float) -> Slice | None:
        return _span_at(self.slices.get(cpu) or [], self._starts.get(cpu, []), t)

    def state_at(self, tid: int, t: float) -> StateSpan | None:
        return _span_at(self.states.get(tid) or [], self._state_starts.get(tid, []), t)

    def states_in(self, tid: int, a: float, b: float) -> list[StateSpan]:
        return _spans_in(self.states.get(tid) or [], self._state_starts.get(tid, []), a, b)

    def stalls_in(self, cpu: int, a: float, b: float) -> list[Stall]:
        """The host stalls on ``cpu`` that overlap [a, b]."""
        return [s for s in self.stalls.get(cpu, ()) if s.host and s.end > a and s.start < b]

    def stall_at(self, cpu: int, t: float) -> Stall | None:
        for s in self.stalls.get(cpu, ()):
            if s.start <= t < s.end and s.host:
                return s
        return None

    def probe_held(self, cpu: int, a: float, b: float) -> list[tuple[float, float]]:
        """The stretches of [a, b] in which a probe held ``cpu`` more than :data:`PROBE_HOLD_S`
        after it came on (the machine's time, see the module docstring)."""
        out = []
        for s in self.slices_in(cpu, a, b):
            if s.pid in self.probe_pids and s.end - s.start > PROBE_HOLD_S:
                x, y = max(a, s.start + PROBE_HOLD_S), min(b, s.end)
                if y > x:
                    out.append((x, y))
        return out

    def host_at(self, cpu: int, t: float) -> bool:
        """Whether the machine, not the guest, had ``cpu`` at ``t``: a probe's stall, or a probe
        on it for more than :data:`PROBE_HOLD_S`."""
        if self.stall_at(cpu, t) is not None:
            return True
        o = self.occupant_at(cpu, t)
        return o is not None and o.pid in self.probe_pids and t - o.start > PROBE_HOLD_S

    def ref_starts(self) -> list[float]:
        """The REF starts (the cycles' starts) as the node that marked the most of them saw them."""
        best: list[float] = []
        for tr in self.nodes.values():
            starts = sorted({round(r.start, 6) for r in tr.refs})
            if len(starts) > len(best):
                best = starts
        return best

    def cycle_s(self) -> float | None:
        """The basic cycle: the median distance between consecutive REF starts."""
        starts = self.ref_starts()
        d = [b - a for a, b in zip(starts, starts[1:]) if b > a]
        return statistics.median(d) if d else None

    def _stalls(self) -> dict[int, list[Stall]]:
        probes = {pm.pid for pm in self.rec.parsed.probes}
        woken: dict[int, list[float]] = {p: [] for p in probes}
        for w in self.rec.parsed.wakeups:
            if w.pid in woken:
                woken[w.pid].append(w.ts)
        out: dict[int, list[Stall]] = {c: [] for c in self.rec.cpus}
        for pm in self.rec.parsed.probes:
            a, b = pm.planned, pm.planned + pm.late_us / 1e6
            ws = woken.get(pm.pid, [])
            i = bisect.bisect_right(ws, b) - 1
            if i >= 0 and ws[i] >= a - PROBE_WAKE_SLACK_S:
                b = max(a, ws[i])  # woken then: the time after is the guest's
            guest = sum(overlap(a, b, s.start, s.end) for s in self.slices_in(pm.probe_cpu, a, b)
                        if s.prio <= PROBE_PRIO and s.pid != pm.pid and s.pid != 0)
            host = b - a >= PROBE_WAKE_LATE_S and guest < 0.5 * (b - a)
            out.setdefault(pm.probe_cpu, []).append(Stall(pm.probe_cpu, a, b, pm.late_us, guest * 1e6, host))
        return out


__all__ = ["LateStep", "NodeInfo", "NodeTrack", "Recording", "Ref", "Slice", "Slot", "Stall", "StateSpan",
           "Step", "Task", "Timeline", "cpu_slices", "node_tracks", "overlap", "task_states"]
