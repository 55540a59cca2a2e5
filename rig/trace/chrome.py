"""A recording as a Chrome Trace Event Format file, for Perfetto (ui.perfetto.dev) and chrome://tracing.

``{"traceEvents": [...], "displayTimeUnit": "ms"}``; times in microseconds since the recording
began. The tracks (a "process" with "threads", named by ``M`` metadata events):

- **CPUs**: one thread per CPU; an ``X`` event per stretch a task held it, named by the rig
  process's name when the task is one of the rig's (``daq1``, ``bus-dcs``, ``supervisor``), else
  by its comm (idle is left out: a gap is an idle CPU). The host probes' stalls are instants
  (``i``) named ``host stall`` on the CPU they hit.
- **each rig process** (its real pid): one thread per thread of it that ran, an ``X`` event per
  stretch on a CPU (named ``cpuN``). A node's process has two more threads: ``steps`` (an ``X``
  per step; late steps as instants with their lateness) and ``slots`` (an ``X`` from the Tx
  trigger to the send, lost slots as instants with ``late_us`` and ``enable_us``, REFs as
  instants).
- **bus**: one thread per window; an ``X`` per Tx enable window of a slot that was sent or
  lost (``args.sent``), the slot's node and cycle in its args.

The CPU track names come from the same :class:`rig.trace.timeline.Timeline` names as
``--explain``; with an explanation, a lost slot's instant carries its cause.
"""

from __future__ import annotations

from typing import Any

from rig.trace.explain import Explanation
from rig.trace.timeline import Timeline

#: Synthetic pids of the tracks that are not processes (above any Linux pid, 2**22).
CPU_PID = 100_000_001
BUS_PID = 100_000_002
STEPS_TID = 1
SLOTS_TID = 2


def _meta(pid: int, tid: int | None, kind: str, name: str) -> dict[str, Any]:
    ev: dict[str, Any] = {"ph": "M", "pid": pid, "name": kind, "args": {"name": name}}
    if tid is not None:
        ev["tid"] = tid
    return ev


def _sort(pid: int, tid: int | None, index: int) -> dict[str, Any]:
    if tid is None:
        return {"ph": "M", "pid": pid, "name": "process_sort_index", "args": {"sort_index": index}}
    return {"ph": "M", "pid": pid, "tid": tid, "name": "thread_sort_index", "args": {"sort_index": index}}


class _Writer:
    def __init__(self, tl: Timeline):
        self.tl = tl
        self.events: list[dict[str, Any]] = []

    def us(self, t: float) -> float:
        return round((t - self.tl.t0) * 1e6, 3)

    def x(self, pid: int, tid: int, name: str, a: float, b: float, cat: str, args: dict | None = None) -> None:
        ev = {"ph": "X", "pid": pid, "tid": tid, "name": name, "cat": cat, "ts": self.us(a),
              "dur": round(max(0.0, b - a) * 1e6, 3)}
        if args:
            ev["args"] = args
        self.events.append(ev)

    def instant(self, pid: int, tid: int, name: str, t: float, cat: str, args: dict | None = None) -> None:
        ev = {"ph": "i", "s": "t", "pid": pid, "tid": tid, "name": name, "cat": cat, "ts": self.us(t)}
        if args:
            ev["args"] = args
        self.events.append(ev)


def _cpus(w: _Writer) -> None:
    tl = w.tl
    w.events += [_meta(CPU_PID, None, "process_name", "CPUs"), _sort(CPU_PID, None, 0)]
    for c in tl.rec.cpus:
        w.events += [_meta(CPU_PID, c, "thread_name", f"cpu{c}"), _sort(CPU_PID, c, c)]
        for s in tl.slices.get(c, ()):
            if s.pid == 0:
                continue
            w.x(CPU_PID, c, tl.name_of(s.pid, s.comm), s.start, s.end, "cpu",
                {"pid": s.pid, "comm": s.comm, "prio": s.prio})
        for st in tl.stalls.get(c, ()):
            w.instant(CPU_PID, c, "host stall" if st.host else "probe late", st.start, "probe",
                      {"late_us": st.late_us, "guest_us": round(st.guest_us, 1)})


def _processes(w: _Writer) -> dict[str, int]:
    """A track per rig process: its threads' stretches on the CPUs. Returns process name -> pid."""
    tl = w.tl
    procs: dict[str, int] = dict(tl.rec.processes)
    for n, info in tl.rec.nodes.items():
        procs[n] = info.pid
    order = sorted(procs, key=lambda n: (n not in tl.rec.nodes, n))
    for i, name in enumerate(order, start=1):
        pid = procs[name]
        w.events += [_meta(pid, None, "process_name", name), _sort(pid, None, i)]
    seen: set[int] = set()
    for c, slices in tl.slices.items():
        for s in slices:
            task = tl.rec.tasks.get(s.pid)
            if task is None or task.kind != "rig" or task.process not in procs:
                continue
            pid = procs[task.process]
            if s.pid not in seen:
                seen.add(s.pid)
                label = task.name if s.pid == pid else f"{task.name} tid {s.pid}"
                w.events.append(_meta(pid, s.pid, "thread_name", label))
            w.x(pid, s.pid, f"cpu{c}", s.start, s.end, "run", {"cpu": c, "prio": s.prio})
    return procs


def _nodes(w: _Writer, procs: dict[str, int], ex: Explanation | None) -> None:
    tl = w.tl
    causes = {(f.node, round(f.start, 6)): f for f in (ex.lost if ex else ())}
    for i, (name, tr) in enumerate(sorted(tl.nodes.items())):
        pid = procs.get(name) or (BUS_PID + 1 + i)
        if name not in procs:
            w.events.append(_meta(pid, None, "process_name", name))
        w.events += [_meta(pid, STEPS_TID, "thread_name", "steps"), _sort(pid, STEPS_TID, -2),
                     _meta(pid, SLOTS_TID, "thread_name", "slots"), _sort(pid, SLOTS_TID, -1)]
        for s in tr.steps:
            w.x(pid, STEPS_TID, "step", s.start, s.end, "step", {"due_us": w.us(s.due)})
        for ls in tr.late_steps:
            w.instant(pid, STEPS_TID, "late step", ls.start, "late",
                      {"late_us": ls.late_us, "due_us": w.us(ls.due)})
        for s in tr.slots:
            w.x(pid, SLOTS_TID, f"slot {s.win}", s.planned, s.go or s.planned, "slot",
                {"cc": s.cc, "offset_us": round(((s.go or s.planned) - s.planned) * 1e6, 1)})
        for s in tr.lost:
            f = causes.get((name, round(s.planned, 6)))
            extra = {"cause": f.cause, "culprit": f.culprit} if f is not None else {}
            w.instant(pid, SLOTS_TID, f"LOST {s.win}", s.planned, "lost",
                      {"cc": s.cc, "late_us": s.late_us, "enable_us": round(s.enable_s * 1e6), **extra})
        for r in tr.refs:
            w.instant(pid, SLOTS_TID, "REF", r.start, "ref", {"cc": r.cc, "master": r.master})


def _bus(w: _Writer) -> None:
    tl = w.tl
    wins = sorted({s.win for tr in tl.nodes.values() for s in (*tr.slots, *tr.lost)})
    tid_of = {win: i + 1 for i, win in enumerate(wins)}
    w.events += [_meta(BUS_PID, None, "process_name", "bus (Tx enable windows)"), _sort(BUS_PID, None, 1000)]
    for win, tid in tid_of.items():
        w.events.append(_meta(BUS_PID, tid, "thread_name", win))
    for name, tr in tl.nodes.items():
        for s in tr.slots:
            w.x(BUS_PID, tid_of[s.win], s.win, s.planned, s.planned + s.enable_s, "window",
                {"node": name, "cc": s.cc, "sent": True})
        for s in tr.lost:
            w.x(BUS_PID, tid_of[s.win], f"{s.win} (lost)", s.planned, s.planned + s.enable_s, "window",
                {"node": name, "cc": s.cc, "sent": False, "late_us": s.late_us})


def chrome_trace(tl: Timeline, ex: Explanation | None = None) -> dict[str, Any]:
    """The recording as a Chrome Trace Event Format object (see the module docstring)."""
    w = _Writer(tl)
    _cpus(w)
    procs = _processes(w)
    _nodes(w, procs, ex)
    _bus(w)
    return {"traceEvents": w.events, "displayTimeUnit": "ms",
            "otherData": {"rig": tl.rec.rig, "seconds": tl.rec.seconds, "clock": "CLOCK_MONOTONIC",
                          "t0_s": tl.t0, "cpus": list(tl.rec.cpus)}}


__all__ = ["BUS_PID", "CPU_PID", "chrome_trace"]
