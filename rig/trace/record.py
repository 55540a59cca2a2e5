"""Record a running rig: the kernel's scheduler events, the nodes' marks and the host probes.

:func:`record` is what ``rig trace`` calls (a library function: no printing, progress through
``tick``). In order: it checks root and tracefs and that the rig is up; creates a tracefs
instance of its own (:class:`rig.trace.tracefs.Instance`); starts one host probe per CPU
(:class:`rig.trace.probe.Probes`); starts the trace; writes the instance's marker path into the run
directory's ``tracing`` file (:data:`rig.runtime.tracemark.TRACE_FILE`) and sends SIGUSR2 to
every node process (not the brokers or the supervisor), so that each node opens the marker and
marks its own events; waits ``seconds`` (Ctrl-C ends the wait early, the recording is kept);
then deletes the file and sends SIGUSR2 again (the nodes close the marker), stops the trace and
the probes, reads the buffers and removes the instance, in ``finally`` blocks: also on Ctrl-C
and errors.

A node process is signalled only when it catches SIGUSR2 (``SigCgt`` in ``/proc/PID/status``):
SIGUSR2's default action would kill a node that has not set its handler up yet. While recording,
the state file is read four times a second, so that a node the supervisor restarts is named in
the trace and signalled too. After the recording ``rig trace`` lowers its own priority (nice 19):
reading and explaining the trace takes seconds of CPU, which must not starve the rig's own
helper processes (the nodes' metrics writers, whose heartbeats the supervisor watches).
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig.errors import RigError, UsageError
from rig.rundir import RunDir, pid_alive
from rig.runtime.tracemark import TRACE_FILE
from rig.trace.parse import Parsed, parse_text
from rig.trace.probe import Probes
from rig.trace.timeline import NodeInfo, Recording, Task
from rig.trace.tracefs import CpuStats, Instance, TraceError, cpus_online, remove_stale, tracefs_root

#: Ring buffer per CPU: this much per second recorded (a busy rig writes ~1 MB/s per CPU), at least MIN.
BUFFER_KB_PER_S = 3072
BUFFER_KB_MIN = 8192
BUFFER_KB_MAX = 1 << 20
TRACER = "rig-trace"

#: ``tick(elapsed_s, seconds, events)`` while recording; ``events()`` counts the entries in the buffers so far.
Tick = Callable[[float, float, Callable[[], int]], None]


def catches(pid: int, sig: int) -> bool:
    """``pid`` has a handler for ``sig`` (its ``SigCgt`` mask)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    except (OSError, ValueError, IndexError):
        pass
    return False


def _tids(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def _children(parents: Mapping[int, str]) -> dict[int, str]:
    """Processes whose parent is one of ``parents`` (pid -> name): pid -> the parent's name."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as f:
                st = f.read()
            ppid = int(st[st.rindex(b")") + 2:].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if ppid in parents:
            out[int(d)] = parents[ppid]
    return out


def rig_processes(procs: Mapping[str, Mapping[str, Any]], supervisor: int | None) -> dict[str, int]:
    """The rig's live processes, name -> pid, the supervisor as ``supervisor``."""
    out: dict[str, int] = {}
    if supervisor and supervisor > 0:
        out["supervisor"] = supervisor
    for name, p in procs.items():
        pid = p.get("pid")
        if isinstance(pid, int) and pid > 0 and pid_alive(pid):
            out[name] = pid
    return out


def rig_tasks(procs: Mapping[str, Mapping[str, Any]], supervisor: int | None) -> dict[int, Task]:
    """The rig's threads by thread id: each process's threads under its name, its children's as
    ``NAME:child``, the supervisor's as ``supervisor``."""
    by_pid = {pid: name for name, pid in rig_processes(procs, supervisor).items()}
    tasks: dict[int, Task] = {}
    for pid, name in _children(by_pid).items():
        for t in _tids(pid):
            tasks[t] = Task(f"{name}:child", "rig", name)
    for pid, name in by_pid.items():
        for t in _tids(pid):
            tasks[t] = Task(name, "rig", name)
    return tasks


def node_pids(procs: Mapping[str, Mapping[str, Any]]) -> dict[str, int]:
    out = {}
    for name, p in procs.items():
        pid = p.get("pid")
        if p.get("kind") == "node" and isinstance(pid, int) and pid > 0 and pid_alive(pid):
            out[name] = pid
    return out


def signal_nodes(pids: Iterable[int]) -> list[int]:
    """SIGUSR2 to each of ``pids`` that catches it; the pids that were skipped."""
    skipped = []
    for pid in pids:
        if not catches(pid, signal.SIGUSR2):
            skipped.append(pid)
            continue
        try:
            os.kill(pid, signal.SIGUSR2)
        except ProcessLookupError:
            pass
    return skipped


class _Watch:
    """The rig's node processes while recording. A node the supervisor restarts has a new pid:
    it is named, given its CPUs, and signalled as soon as it catches SIGUSR2 (a node that starts
    while the trace runs opens the marker itself; the signal makes sure)."""

    def __init__(self, rd: RunDir, tasks: dict[int, Task]):
        self.rd, self.tasks = rd, tasks
        self.nodes: dict[int, str] = {}  #: every node pid seen -> its name
        self.affinity: dict[int, tuple[int, ...]] = {}
        self.unsignalled: dict[int, str] = {}  #: node pids that did not catch SIGUSR2 yet

    def add(self, name: str, pid: int) -> None:
        if pid in self.nodes:
            return
        self.nodes[pid] = name
        try:
            self.affinity[pid] = tuple(sorted(os.sched_getaffinity(pid)))
        except OSError:
            pass
        self.unsignalled[pid] = name

    def signal_new(self) -> None:
        for pid in [p for p in self.unsignalled if not signal_nodes([p])]:
            del self.unsignalled[pid]

    def poll(self) -> None:
        """Look for restarted nodes (cheap: the state file, and /proc for new processes only)."""
        procs = self.rd.processes()
        fresh = {n: p for n, p in procs.items() if isinstance(p.get("pid"), int) and p["pid"] not in self.nodes
                 and p["pid"] not in self.tasks}
        if fresh:
            for t, task in rig_tasks(fresh, None).items():
                self.tasks.setdefault(t, task)
            for n, pid in node_pids(fresh).items():
                self.add(n, pid)
        self.signal_new()

    def close(self) -> None:
        """SIGUSR2 to every node seen that still runs (the tracing file is gone: they close the marker)."""
        self.poll()
        signal_nodes([p for p in self.nodes if p not in self.unsignalled and pid_alive(p)])


def lost_counters(rd: RunDir, nodes: Iterable[str]) -> dict[str, int]:
    """Each node's ``lost_slots`` counter, as its metrics file says now (nodes without one left out)."""
    out = {}
    for n in nodes:
        v = (rd.metrics(n) or {}).get("lost_slots")
        if isinstance(v, int):
            out[n] = v
    return out


def _unmarked(before: Mapping[str, int], after: Mapping[str, int], marked: Mapping[str, int]) -> list[str]:
    """Notes for nodes whose counter rose by more lost slots than they marked (the metrics files
    lag up to a write period at either end, so a difference of one or two says nothing)."""
    out = []
    for n, a in after.items():
        counted = a - before.get(n, a)
        if counted - marked.get(n, 0) > 2:
            out.append(f"{n}: its metrics count about {counted} lost slots while recording, the trace has "
                       f"{marked.get(n, 0)} lost marks (the rest were not marked by its runtime)")
    return out


def _write_trace_file(rd: RunDir, marker: os.PathLike) -> None:
    tmp = rd.path / f".{TRACE_FILE}.{os.getpid()}"
    tmp.write_text(f"{marker}\n")
    os.replace(tmp, rd.path / TRACE_FILE)


def _check_free(rd: RunDir) -> None:
    """Refuse a second trace of the same rig (its nodes keep the first one's marker)."""
    try:
        held = (rd.path / TRACE_FILE).read_text().strip()
    except OSError:
        return
    if held and os.path.exists(held):
        raise TraceError(f'rig "{rd.rig}": another rig trace is recording it (marker {held}); '
                         f"wait for it, or remove {rd.path / TRACE_FILE} if it died")


def _wait(seconds: float, inst: Instance, watch: _Watch, tick: Tick | None) -> float:
    """Wait ``seconds`` (Ctrl-C ends it early), watching the nodes; the time waited."""
    t0 = time.monotonic()
    try:
        while True:
            el = time.monotonic() - t0
            if el >= seconds:
                break
            if tick is not None:
                tick(el, seconds, lambda: sum(s.entries for s in inst.cpu_stats()))
            time.sleep(min(0.25, seconds - el))
            watch.poll()
    except KeyboardInterrupt:
        pass
    return time.monotonic() - t0


def buffer_kb(seconds: float) -> int:
    return int(min(BUFFER_KB_MAX, max(BUFFER_KB_MIN, BUFFER_KB_PER_S * seconds + 4096)))


@dataclass
class _Capture:
    """What the recording phase took from the instance and the nodes."""

    text: str
    stats: list[CpuStats]
    waited: float
    watch: _Watch
    lost_before: dict[str, int]
    lost_after: dict[str, int]
    #: /proc/stat's steal per CPU (s) as the recording started and stopped (:func:`proc_steal_s`)
    steal_before: dict[int, float]
    steal_after: dict[int, float]


def _capture(rd: RunDir, root: Path, watch: _Watch, cpus: tuple[int, ...], seconds: float, probes: bool,
             probe_hz: float, tick: Tick | None, say: Callable[[str], None] | None) -> _Capture:
    """The recording itself (see the module docstring); the probes' tasks are added to ``watch.tasks``."""
    names = sorted(set(watch.nodes.values()))
    with Instance(root, f"rig-{rd.rig}-{os.getpid()}", buffer_kb(seconds)) as inst:
        # the probes first (a Python start on a loaded machine takes a while), then the trace
        with Probes(cpus, str(inst.marker_path), hz=probe_hz, max_s=seconds + 120) if probes \
                else contextlib.nullcontext() as pr:
            for c, pid in (pr.pids.items() if pr is not None else ()):
                watch.tasks[pid] = Task(f"{TRACER} probe cpu{c}", "tracer", TRACER)
            inst.start()
            inst.write_mark("rig trace ev=start")
            steal0 = proc_steal_s()
            before = lost_counters(rd, names)
            try:
                _write_trace_file(rd, inst.marker_path)
                watch.signal_new()
                waited = _wait(seconds, inst, watch, tick)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    (rd.path / TRACE_FILE).unlink()
                watch.close()
            inst.write_mark("rig trace ev=stop")
            steal1 = proc_steal_s()
            inst.stop()
            after = lost_counters(rd, names)
        # from here on the work is ours alone: let the rig's own helpers (the nodes' metric
        # writers, whose heartbeats the supervisor watches) go first
        _lower_priority()
        if say is not None:
            say("rig trace: reading the buffers ...")
        return _Capture(inst.read_text(), inst.cpu_stats(), waited, watch, before, after, steal0, steal1)


def proc_steal_s() -> dict[int, float]:
    """Per CPU, the steal time the kernel has counted since boot (``/proc/stat``'s eighth field, in
    seconds; empty when it cannot be read): time the hypervisor ran something else while the vCPU
    wanted to run."""
    out: dict[int, float] = {}
    try:
        tick = os.sysconf("SC_CLK_TCK")
        text = Path("/proc/stat").read_text()
    except (OSError, ValueError):
        return out
    for line in text.splitlines():
        w = line.split()
        if len(w) > 8 and w[0].startswith("cpu") and w[0][3:].isdigit():
            out[int(w[0][3:])] = int(w[8]) / tick
    return out


def _rt_throttling() -> bool | None:
    """Whether the kernel's RT throttling is on now (``sched_rt_runtime_us`` >= 0), None unknown."""
    from rig.rtthrottle import SYSCTL

    try:
        return int(SYSCTL.read_text()) >= 0
    except (OSError, ValueError):
        return None


def _lower_priority() -> None:
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, 19)


def _notes(cap: _Capture, parsed: Parsed, seconds: float) -> list[str]:
    notes = [f"{n} (pid {p}) did not catch SIGUSR2 while recording (starting?): it made no marks"
             for p, n in cap.watch.unsignalled.items()]
    pids: dict[str, list[int]] = {}
    for p, n in cap.watch.nodes.items():
        pids.setdefault(n, []).append(p)
    notes += [f"{n}: restarted while recording (pids {', '.join(map(str, ps))})" for n, ps in pids.items() if len(ps) > 1]
    if cap.waited < seconds - 0.05:
        notes.append(f"interrupted: recorded {cap.waited:.1f} s of {seconds:g} s")
    notes += [f"cpu{s.cpu}: the buffer dropped {s.dropped + s.overrun} events (its record ends early); a longer "
              f"recording needs more memory per CPU" for s in cap.stats if s.dropped or s.overrun]
    marked = {m.node for m in parsed.marks}
    silent = {n for n in cap.watch.nodes.values() if n not in marked} - set(cap.watch.unsignalled.values())
    notes += [f"{n}: no marks in the trace" for n in sorted(silent)]
    lost_marks: dict[str, int] = {}
    for m in parsed.marks:
        if m.ev == "lost":
            lost_marks[m.node] = lost_marks.get(m.node, 0) + 1
    return notes + _unmarked(cap.lost_before, cap.lost_after, lost_marks)


def record(rd: RunDir, seconds: float = 5.0, *, probes: bool = True, probe_hz: float = 1000.0,
           environ: Mapping[str, str] | None = None, tick: Tick | None = None,
           say: Callable[[str], None] | None = None) -> Recording:
    """Record the running rig of ``rd`` for ``seconds`` (see the module docstring).

    ``tick`` is called while recording, ``say`` with each later phase. Raises
    :class:`rig.trace.tracefs.TraceError` without root or tracefs, :class:`rig.rundir.NotUp` when
    the rig is not up.
    """
    if not seconds > 0:
        raise UsageError(f"rig trace --seconds: expected a positive number, got {seconds:g}")
    root = tracefs_root(environ)
    sup = rd.supervisor_pid()
    if sup is None:
        raise rd.not_up()
    procs = rd.processes()
    nodes = node_pids(procs)
    if not nodes:
        raise RigError(f'rig "{rd.rig}": no node process is running (state file {rd.state_path})')
    _check_free(rd)
    remove_stale(root)
    cpus = cpus_online()
    tasks = rig_tasks(procs, sup)
    for t in _tids(os.getpid()):
        tasks[t] = Task(TRACER, "tracer", TRACER)
    watch = _Watch(rd, tasks)
    for n, pid in nodes.items():
        watch.add(n, pid)
    infos = {n: NodeInfo(n, pid, watch.affinity.get(pid, ())) for n, pid in nodes.items()}
    throttled = [_rt_throttling()]
    cap = _capture(rd, root, watch, cpus, seconds, probes, probe_hz, tick, say)
    throttled.append(_rt_throttling())
    if say is not None:
        say(f"rig trace: parsing {len(cap.text) >> 20} MB of trace ...")
    parsed = parse_text(cap.text)
    dropped = {s.cpu: s.dropped + s.overrun for s in cap.stats if s.dropped or s.overrun}
    notes = _notes(cap, parsed, seconds)
    if any(t for t in throttled if t):
        notes.append("the kernel's RT throttling was on (sched_rt_runtime_us >= 0; the rig's supervisor turns it off "
                     "unless [supervisor].rt_throttling = \"keep\"): a CPU whose real-time tasks used 95 % of a "
                     "second idles with them runnable for the rest of it")
    return Recording(rd.rig, round(cap.waited, 3), cpus, parsed, tasks, infos, dropped=dropped,
                     notes=notes, processes=rig_processes(procs, sup),
                     affinity=dict(watch.affinity),
                     rt_throttling=None if None in throttled else any(throttled),
                     steal_s={c: round(max(0.0, cap.steal_after[c] - cap.steal_before[c]), 3) for c in cpus
                              if c in cap.steal_before and c in cap.steal_after})


__all__ = ["BUFFER_KB_PER_S", "Tick", "buffer_kb", "catches", "node_pids", "proc_steal_s", "record", "rig_processes", "rig_tasks",
           "signal_nodes"]
