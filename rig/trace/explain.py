"""Why a slot was lost: what held the CPUs during its Tx enable window, and the cause.

For a lost slot the window is its Tx enable window ``[planned, planned + enable]`` (the node
had to serve its Tx trigger in it, and did not); for a late step ``[due, start]``. Every
microsecond of the window is given to one reason, from the node's own state at that moment
(its main thread, which serves the slots and runs the steps; from ``sched_switch`` and
``sched_wakeup``) and what its CPUs did (the CPUs it may run on, its affinity):

- the node was **running** (its own work: a step, a spin, a send that overran) or **sleeping**
  (it had not asked for a CPU: it slept past its trigger, blocked on its own lock, e.g. the GIL
  held by another of its threads, or waited for a frame that had not come yet): ``self``; but
  ``host`` when a host probe on the node's CPU was stalled at that moment (the guest's trace
  shows the node on the CPU, or its timer firing late, while the machine had taken the CPU away)
  or a probe had held that CPU for more than 200 us (its work takes a few: the machine took the
  CPU from the probe);
- the node was **stopped** (SIGSTOP, a debugger): ``self``, always; it would not have run
  whatever the machine did with the CPU, so a host stall then explains nothing;
- the node was **waiting** for a CPU (runnable, not running; also when the trace has no event
  of the node): left on the idle CPU it was woken to for more than 1 ms while the kernel's RT
  throttling was on (``sched_rt_runtime_us`` >= 0, read at the start and end of the recording),
  ``kernel: rt-throttling``: the kernel holds a CPU's real-time tasks back, the CPU idle, for the
  rest of a period in which they used 95 % of it (the supervisor turns throttling off unless
  ``[supervisor].rt_throttling = "keep"``; a shorter stretch on an idle CPU, or one with
  throttling off, may be a halted vCPU that the host was slow to run, which no probe proved, and
  stays under the next rule); else if one of its CPUs was idle, ``self`` (it was not short of a CPU: a CPU sat idle
  for it); else each of its CPUs shares the moment: a CPU whose probe was stalled, or held
  it for more than 200 us, gives it to ``host``, else to its occupant: the node's own other thread or child ``self``, another process
  of the rig ``rig`` (named), ``rig trace``'s probes or a process outside the rig ``other``
  (named);
- a moment after a CPU's record ended (its buffer was full and dropped the rest) is ``unknown``.

The **cause** is the reason with the most time in the window (the dominant occupant, not the
dominant class: 300 us of the plant beats 200 us of core plus 200 us of a broker); the
``culprit`` names it (the node itself for ``self``). ``occupants`` list, per CPU, every task
that held it inside the window with its time there, as the guest's trace shows it (idle as
``idle``, pid 0); ``blame_us`` the time per reason; ``node_state_us`` the node's time per state;
``in_step_us`` its time inside its own steps; ``before_us`` what it waited for in the 1 ms before
the window (a node that is ``self`` in its window often ran into it with a backlog after waiting
for a CPU just before); ``t`` is the window's start in seconds after the recording began
(``t0_s``, on CLOCK_MONOTONIC).

A probe stall is the interval ``[planned, planned + late]`` of a probe wake-up that came more
than ~100 us late, while no guest task at its priority (SCHED_FIFO 99) or above held its CPU for
most of that interval (:class:`rig.trace.timeline.Stall`). The probes wake at ~1 kHz, so a stall
shorter than the probe period is seen only when a probe deadline falls inside it: a ``self`` or
``rig`` verdict may hide a short host stall that no probe saw.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from rig.trace.timeline import RUNNING, SLEEPING, STOPPED, Timeline, overlap

#: The causes, in the order the summaries list them.
CAUSES = ("rig", "other", "host", "kernel", "self", "unknown")
#: A runnable node left this long on the idle CPU it was woken to, with RT throttling on, is held
#: back by the kernel (a vCPU's wake-up by the host takes ~0.1-0.5 ms here; a throttled CPU idles
#: up to 50 ms).
THROTTLED_AFTER_S = 1e-3
#: How far before a window ``before_us`` looks.
LEAD_S = 0.001


@dataclass(frozen=True)
class Occupant:
    """``name`` (pid ``pid``) held ``cpu`` for ``us`` microseconds of the window."""

    cpu: int
    name: str
    pid: int
    us: float

    def as_json(self) -> dict[str, Any]:
        return {"cpu": self.cpu, "name": self.name, "pid": self.pid, "us": round(self.us, 1)}


@dataclass(frozen=True)
class Finding:
    """One lost slot (``what`` ``lost``) or late step (``late_step``) and its explanation."""

    what: str
    node: str
    start: float  #: the window, on the trace's clock
    end: float
    t: float  #: the window's start, seconds after the recording began
    late_us: int
    cause: str
    culprit: str
    occupants: tuple[Occupant, ...]
    blame_us: dict[str, float] = field(default_factory=dict)
    state_us: dict[str, float] = field(default_factory=dict)
    #: the other reasons (not ``self``) in the :data:`LEAD_S` before the window: what the node
    #: waited for before it (a node that ran into its window with a backlog waited earlier)
    before_us: dict[str, float] = field(default_factory=dict)
    #: the time of the window the node spent in its own steps (the step marks)
    in_step_us: float = 0.0
    window: str | None = None
    cycle: int | None = None
    enable_us: int | None = None

    def as_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"node": self.node}
        if self.what == "lost":
            d.update(window=self.window, cycle=self.cycle)
        d.update(t=round(self.t, 6), late_us=self.late_us)
        if self.what == "lost":
            d["enable_us"] = self.enable_us
        else:
            d["span_us"] = round((self.end - self.start) * 1e6, 1)
        d.update(cause=self.cause, culprit=self.culprit, occupants=[o.as_json() for o in self.occupants],
                 blame_us={k: round(v, 1) for k, v in self.blame_us.items()},
                 node_state_us={k: round(v, 1) for k, v in self.state_us.items()},
                 in_step_us=round(self.in_step_us, 1),
                 before_us={k: round(v, 1) for k, v in self.before_us.items()})
        return d


@dataclass
class Explanation:
    """Every lost slot and late step of a recording, explained."""

    seconds: float
    lost: list[Finding]
    late_steps: list[Finding]
    notes: list[str] = field(default_factory=list)
    #: the recording's start on the trace's clock (CLOCK_MONOTONIC, s): each finding's ``t`` counts from it
    t0_s: float = 0.0
    #: ``cpuN`` -> the steal time /proc/stat counted on it while recording, ms
    steal_ms: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        def by(fs: list[Finding], key) -> dict[str, int]:
            c = Counter(key(f) for f in fs)
            return dict(sorted(c.items(), key=lambda kv: (-kv[1], kv[0])))

        return {"lost": len(self.lost), "by_cause": by(self.lost, lambda f: f.cause),
                "by_culprit": by(self.lost, lambda f: f"{f.cause}:{f.culprit}"),
                "late_steps": len(self.late_steps), "late_steps_by_cause": by(self.late_steps, lambda f: f.cause),
                "late_steps_by_culprit": by(self.late_steps, lambda f: f"{f.cause}:{f.culprit}")}

    def as_json(self) -> dict[str, Any]:
        return {"seconds": self.seconds, "t0_s": self.t0_s, "lost_slots": [f.as_json() for f in self.lost],
                "late_steps": [f.as_json() for f in self.late_steps], "summary": self.summary(),
                "steal_ms": dict(self.steal_ms), "notes": list(self.notes)}

    def worst(self) -> Finding | None:
        """The lost slot served latest (None without one)."""
        return max(self.lost, key=lambda f: f.late_us, default=None)


# --------------------------------------------------------------------------- the rule
def occupants(tl: Timeline, a: float, b: float) -> tuple[Occupant, ...]:
    """Who held each CPU in [a, b], with the time, largest first per CPU."""
    out = []
    for c in tl.rec.cpus:
        got: dict[int, list] = {}
        for s in tl.slices_in(c, a, b):
            e = got.setdefault(s.pid, [tl.name_of(s.pid, s.comm), 0.0])
            e[1] += overlap(a, b, s.start, s.end)
        for pid, (name, sec) in sorted(got.items(), key=lambda kv: -kv[1][1]):
            out.append(Occupant(c, name, pid, sec * 1e6))
    return tuple(out)


def _points(tl: Timeline, tid: int | None, cpus: tuple[int, ...], a: float, b: float) -> list[float]:
    pts = {a, b}
    for c in cpus:
        for s in tl.slices_in(c, a, b):
            pts.update((s.start, s.end))
        for st in tl.stalls_in(c, a, b):
            pts.update((st.start, st.end))
        for x, _ in tl.probe_held(c, a, b):
            pts.add(x)
        if tl.covered.get(c, b) < b:
            pts.add(tl.covered[c])
    if tid is not None:
        for sp in tl.states_in(tid, a, b):
            pts.update((sp.start, sp.end, sp.start + THROTTLED_AFTER_S))
    return sorted(p for p in pts if a <= p <= b)


def _waiting_reason(tl: Timeline, node: str, tid: int | None, cpus: tuple[int, ...], m: float) -> list[str]:
    """The reasons of a moment ``m`` when the node waited for a CPU (one per CPU, or one ``self``)."""
    occ = [(c, tl.occupant_at(c, m)) for c in cpus]
    if any(o is not None and o.pid == 0 for _, o in occ):
        return ["self:" + node]
    out = []
    for c, o in occ:
        if tl.host_at(c, m):
            out.append("host:host")
        elif o is None:
            out.append("unknown:?")
        elif o.pid == tid or tl.process_of(o.pid) == node:
            out.append("self:" + node)
        else:
            out.append(("rig:" if tl.kind_of(o.pid) == "rig" else "other:") + tl.name_of(o.pid, o.comm))
    return out


def blame(tl: Timeline, node: str, a: float, b: float, tid: int | None = None) -> tuple[dict[str, float], dict[str, float]]:
    """Microseconds of [a, b] per reason (``CAUSE:NAME``), and the node's state there (see the
    module docstring). ``tid``: the node's thread that serves the slots (default: the node's pid
    when the recording began)."""
    if tid is None:
        info = tl.rec.nodes.get(node)
        tid = info.pid if info is not None else None
    cpus = tl.rec.node_cpus(node, tid)
    throttling = bool(tl.rec.rt_throttling)
    reasons: Counter[str] = Counter()
    states: Counter[str] = Counter()
    pts = _points(tl, tid, cpus, a, b)
    for x, y in zip(pts, pts[1:]):
        if y <= x:
            continue
        m, d = (x + y) / 2, (y - x) * 1e6
        if any(tl.covered.get(c, b) < m for c in cpus):
            reasons["unknown:?"] += d
            states["unknown"] += d
            continue
        sp = tl.state_at(tid, m) if tid is not None else None
        state = sp.state if sp is not None else "unknown"
        states[state] += d
        if state == STOPPED:
            reasons["self:" + node] += d
            continue
        if sp is not None and state in (RUNNING, SLEEPING):
            reasons["host:host" if tl.host_at(sp.cpu, m) else "self:" + node] += d
            continue
        if throttling and sp is not None and m - sp.start > THROTTLED_AFTER_S:
            o = tl.occupant_at(sp.cpu, m)
            if o is not None and o.pid == 0:
                reasons["kernel:rt-throttling"] += d
                continue
        got = _waiting_reason(tl, node, tid, cpus, m)
        for r in got:
            reasons[r] += d / len(got)
    return dict(reasons), dict(states)


def _verdict(reasons: dict[str, float], node: str) -> tuple[str, str]:
    if not reasons:
        return "unknown", "?"
    order = {c: i for i, c in enumerate(CAUSES)}
    key = max(reasons, key=lambda k: (reasons[k], -order.get(k.partition(":")[0], 9)))
    cause, _, culprit = key.partition(":")
    return cause, culprit


def _finding(tl: Timeline, what: str, node: str, a: float, b: float, late_us: int, tid: int | None,
             **kw: Any) -> Finding:
    a_in, b_in = max(a, tl.t0), min(b, tl.t1)
    if b_in <= a_in:
        return Finding(what, node, a, b, a - tl.t0, late_us, "unknown", "?", (), **kw)
    tid = tid or None
    reasons, states = blame(tl, node, a_in, b_in, tid)
    cause, culprit = _verdict(reasons, node)
    ordered = dict(sorted(reasons.items(), key=lambda kv: -kv[1]))
    lead, _ = blame(tl, node, max(tl.t0, a_in - LEAD_S), a_in, tid) if a_in > tl.t0 else ({}, {})
    before = dict(sorted(((k, v) for k, v in lead.items() if not k.startswith("self:") and v >= 1.0),
                         key=lambda kv: -kv[1])[:3])
    tr = tl.nodes.get(node)
    in_step = sum(overlap(a_in, b_in, st.start, st.end) for st in tr.steps) * 1e6 if tr is not None else 0.0
    return Finding(what, node, a, b, a - tl.t0, late_us, cause, culprit, occupants(tl, a_in, b_in),
                   ordered, states, before, in_step, **kw)


def explain(tl: Timeline) -> Explanation:
    """Every lost slot and late step of the recording, explained (in time order)."""
    lost, late = [], []
    for name, tr in tl.nodes.items():
        for s in tr.lost:
            lost.append(_finding(tl, "lost", name, s.planned, s.planned + s.enable_s, int(s.late_us or 0), s.pid,
                                 window=s.win, cycle=s.cc, enable_us=round(s.enable_s * 1e6)))
        for ls in tr.late_steps:
            late.append(_finding(tl, "late_step", name, ls.due, ls.start, ls.late_us, ls.pid))
    lost.sort(key=lambda f: f.start)
    late.sort(key=lambda f: f.start)
    steal = {f"cpu{c}": round(v * 1e3, 1) for c, v in sorted(tl.rec.steal_s.items())}
    notes = list(tl.rec.notes)
    if any(steal.values()):
        notes.append("/proc/stat counted steal while recording (the hypervisor ran something else while the vCPU "
                     "wanted to run; where in time it does not say): "
                     + ", ".join(f"{c} {v:g} ms" for c, v in steal.items()))
    return Explanation(tl.rec.seconds, lost, late, notes, tl.t0, steal)


# --------------------------------------------------------------------------- text
def _occ_text(f: Finding) -> str:
    parts = []
    for c in sorted({o.cpu for o in f.occupants}):
        row = ", ".join(f"{o.name} {o.us:.0f}" for o in f.occupants if o.cpu == c and o.us >= 1)
        parts.append(f"cpu{c}: {row}")
    return "; ".join(parts)


def _self_text(f: Finding) -> str:
    """What a ``self`` finding's node did: its state in the window, and what it waited for before."""
    parts = [", ".join(f"{k} {v:.0f}" for k, v in sorted(f.state_us.items(), key=lambda kv: -kv[1]) if v >= 1)]
    if f.in_step_us >= 1:
        parts.append(f"in its step {f.in_step_us:.0f}")
    if f.before_us:
        parts.append("before it waited for " + ", ".join(f"{k.partition(':')[2]} {v:.0f}" for k, v in f.before_us.items()))
    return " (" + "; ".join(p for p in parts if p) + ")"


def lost_line(f: Finding) -> str:
    """One lost slot as a line of text (times in us)."""
    why = f"{f.cause}: {f.culprit}" + (_self_text(f) if f.cause == "self" else "")
    return (f"{f.t:9.6f} s  {f.node} {f.window} cc {f.cycle}: served {f.late_us} us late (enable {f.enable_us} us)"
            f"  -> {why}   [{_occ_text(f)}]")


def _by_culprit(fs: list[Finding]) -> str:
    causes = Counter(f.cause for f in fs)
    parts = []
    for cause in CAUSES:
        if not causes.get(cause):
            continue
        names = Counter(f.culprit for f in fs if f.cause == cause)
        inner = ", ".join(f"{n} {k}" for n, k in names.most_common())
        parts.append(f"{cause} {causes[cause]} ({inner})")
    return "; ".join(parts)


def render(ex: Explanation) -> str:
    """The text of ``rig trace --explain``: one line per lost slot, the late steps per node, the summary."""
    out = [f"lost slots: {len(ex.lost)} in {ex.seconds:g} s"]
    out += ["  " + lost_line(f) for f in ex.lost]
    out.append(f"late steps: {len(ex.late_steps)}")
    nodes = sorted({f.node for f in ex.late_steps})
    for n in nodes:
        fs = [f for f in ex.late_steps if f.node == n]
        out.append(f"  {n}: {len(fs)}: {_by_culprit(fs)}")
    out.append(f"summary: {len(ex.lost)} lost" + (f": {_by_culprit(ex.lost)}" if ex.lost else ""))
    out += [f"note: {n}" for n in ex.notes]
    return "\n".join(out)


__all__ = ["CAUSES", "Explanation", "Finding", "Occupant", "blame", "explain", "lost_line", "occupants", "render"]
