"""The CPU plan: which work of the rig may run on which CPU, at which priority, and whether a
slot can be kept waiting for a CPU.

A real TTCAN or TTP/C cluster gives every node its own CPU; a rig that emulates one on a few
CPUs has to plan them as carefully as the bus. The plan is read off the configuration:

- every node's **steps** run at its ``[nodes.*].rt_priority`` on its ``cpus`` (empty: any CPU),
  ``rate_hz`` times a second, each taking its execution time (TET): measured by ``rig bench``
  (``rig schedule check --tet FILE``) or planned in ``[nodes.*].tet_budget_us``;
- every node's **Tx triggers** (slots, and REF for the time master) run at
  ``[supervisor].slot_rt_priority`` from the wake-up before them (at most
  :data:`BOOST_AHEAD_S`, and the node's phase-locked step, ``[schedule].step_lead_us``, or its
  final spin, ``spin_us``, before the trigger) to the end of the window's Tx enable;
- every embedded bus's **broker** runs at its priority on its ``broker_cpus``, at any moment.
  The scheduled bus's broker is part of every slot's path (it stamps and delivers REF and the
  slots), so it must run *above* the slots, like a priority ceiling: below them, the time master
  spinning at the slot priority for its REF's echo can starve the broker that would deliver it
  (measured: 5-15x the lost slots). The other brokers run below the slots.

Under SCHED_FIFO a CPU runs the highest-priority work that is ready, and work of equal priority
waits for the running one to finish. So a step or a broker *can collide* with a slot, that is
hold a CPU through the slot's Tx enable window, when it may run on a CPU the slot may use and its
priority is not below the slot's. Two Tx triggers collide when their stretches overlap in time
and they have fewer CPUs between them than triggers. Without ``[supervisor].realtime`` nothing
here holds (the kernel's fair scheduler decides), and the check says so.

:func:`check` lists the collisions (each naming both parties) and each CPU's utilisation;
``rig schedule check`` refuses a plan with any collision, or a CPU loaded beyond
:data:`MAX_UTILISATION`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.errors import ConfigError
from rig.schedule import folded_overlap

#: A CPU planned beyond this utilisation (steps, spins and brokers) is refused: what is left is
#: the margin for the kernel, the supervisor, the operator's tools and the wake-up errors.
MAX_UTILISATION = 0.75
#: Planned CPU time of one Tx trigger beyond its spin (prepare, send, bookkeeping), seconds.
TRIGGER_WORK_S = 60e-6
#: Under SCHED_FIFO, a node sleeps at the slot priority when its next wake-up is this near a Tx
#: trigger (:mod:`rig.runtime.realtime`): what it does then (take in REF, the step whose outputs
#: the slot carries, the final spin, the send) runs at the slot priority.
BOOST_AHEAD_S = 1.5e-3


@dataclass(frozen=True)
class Work:
    """One kind of CPU work of one process."""

    process: str
    kind: str  #: "step", "trigger", "broker"
    priority: int  #: SCHED_FIFO priority (0: normal scheduling)
    cpus: frozenset[int]  #: CPUs it may run on
    #: CPU seconds per second (its utilisation if it had a CPU to itself); None: unknown
    load: float | None
    #: Tx triggers only: (window name, start, end) of each stretch in the basic cycle (seconds
    #: from REF), start = trigger - spin, end = trigger + Tx enable
    stretches: tuple[tuple[str, float, float], ...] = ()

    def label(self) -> str:
        prio = f"FIFO {self.priority}" if self.priority else "normal"
        return f"{self.kind} of {self.process} ({prio}, CPUs {_cpus(self.cpus)})"


@dataclass
class PlanReport:
    """What :func:`check` found."""

    realtime: bool
    cpus: tuple[int, ...]
    works: list[Work]
    collisions: list[str] = field(default_factory=list)
    utilisation: dict[int, float] = field(default_factory=dict)
    unknown: list[str] = field(default_factory=list)
    source: str = "configured budgets"

    @property
    def overloaded(self) -> list[int]:
        return [c for c, u in self.utilisation.items() if u > MAX_UTILISATION]

    @property
    def ok(self) -> bool:
        return not self.collisions and not self.overloaded

    def lines(self) -> list[str]:
        """The plan as a short table and its findings, for ``rig schedule check``."""
        out = [f"CPU plan ({'SCHED_FIFO' if self.realtime else 'normal scheduling'}, "
               f"{len(self.cpus)} CPUs, step times from {self.source}):"]
        for c in self.cpus:
            out.append(f"  CPU {c}: {self.utilisation.get(c, 0.0) * 100:5.1f} % planned")
        if self.unknown:
            out.append(f"  no step time for {', '.join(self.unknown)} (not in the utilisation)")
        for c in self.overloaded:
            out.append(f"  CPU {c} planned at {self.utilisation[c] * 100:.0f} %, over {MAX_UTILISATION * 100:.0f} %")
        out.extend(f"  collision: {x}" for x in self.collisions)
        return out


def _cpus(cpus: frozenset[int]) -> str:
    return ",".join(str(c) for c in sorted(cpus))


def machine_cpus() -> tuple[int, ...]:
    """The CPUs this process may use (those the rig's processes start with)."""
    try:
        return tuple(sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return tuple(range(os.cpu_count() or 1))


def load_tets(path: str | os.PathLike) -> dict[str, dict[str, float]]:
    """Measured step times: ``{"nodes": {NAME: {"tet_p99_us": ..., "rate_hz": ..., "cpu": fraction
    of one CPU}}, "brokers": {NAME: {"cpu": fraction}}}`` as ``rig bench`` writes it
    (``tets.json``); a process's measured ``cpu`` counts for it when above its steps' share."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the measured step times: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ConfigError(f"{p}: not JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("nodes"), dict):
        raise ConfigError(f"{p}: expected {{\"nodes\": {{NAME: {{\"tet_p99_us\": ...}}}}}}, as rig bench writes it")
    return data


def tets_from_bench(res: Mapping[str, Any], cfg: Any) -> dict[str, Any]:
    """The measured step times of a ``rig bench`` result (the file ``rig bench --tet`` writes):
    each node's TET p99 and rate, and each process's CPU use as a fraction of one CPU."""
    cpu = res.get("cpu_pct") or {}
    nodes: dict[str, dict[str, float | None]] = {}
    for name, fig in (res.get("nodes") or {}).items():
        tet = (fig or {}).get("tet_us") or {}
        nc = cfg.nodes.get(name)
        nodes[name] = {"tet_p99_us": tet.get("p99"), "tet_max_us": tet.get("max"),
                       "rate_hz": float(nc.rate_hz) if nc is not None else None,
                       "cpu": cpu[name] / 100.0 if cpu.get(name) is not None else None}
    brokers = {k: {"cpu": v / 100.0} for k, v in cpu.items() if k.startswith("bus-") and v is not None}
    return {"source": "rig bench", "window_s": res.get("window_s"), "nodes": nodes, "brokers": brokers}


def works(cfg: Any, sched: Any, tets: Mapping[str, Any] | None = None,
          cpus: tuple[int, ...] | None = None) -> tuple[list[Work], list[str]]:
    """The rig's CPU work from the configuration ``cfg`` and its schedule ``sched``; the second
    item: processes whose step time is unknown."""
    from rig.processes import broker_priority, bus_backend

    allc = frozenset(cpus if cpus is not None else machine_cpus())
    realtime = bool(cfg.supervisor.realtime)
    measured = (tets or {}).get("nodes", {})
    brokers_measured = (tets or {}).get("brokers", {})
    out: list[Work] = []
    unknown: list[str] = []

    def cpuset(raw) -> frozenset[int]:
        own = frozenset(int(c) for c in raw) & allc
        return own or allc

    used_buses: list[str] = []
    for name, nc in cfg.nodes.items():
        cs = cpuset(nc.cpus)
        prio = nc.rt_priority if realtime else 0
        m = measured.get(name) or {}
        tet_us = m.get("tet_p99_us") if m.get("tet_p99_us") is not None else (nc.tet_budget_us or None)
        load = float(tet_us) * 1e-6 * float(nc.rate_hz) if tet_us else None
        if m.get("cpu") is not None:  # measured: the whole process (receiving, waiting) beyond its steps
            load = max(load or 0.0, float(m["cpu"]))
        if load is None:
            unknown.append(name)
        out.append(Work(name, "step", prio, cs, load))
        for b in nc.buses:
            if b not in used_buses:
                used_buses.append(b)
        if sched is None or sched.bus not in nc.buses:
            continue
        mine = [w for w in sched.windows
                if (w.kind == "exclusive" and w.owner == name) or (w.kind == "reference" and name in sched.masters)]
        if not mine:
            continue
        slot_prio = slot_priority(cfg.supervisor.slot_rt_priority, nc.rt_priority) if realtime else 0
        lead = max(sched.spin_s, min(BOOST_AHEAD_S, sched.step_lead_s))
        stretches = tuple((w.name, w.offset_s - lead, w.offset_s + w.tx_enable_s) for w in mine)
        out.append(Work(name, "trigger", slot_prio, cs, len(mine) * (sched.spin_s + TRIGGER_WORK_S) / sched.cycle_s,
                        stretches))
    for b in used_buses:
        if bus_backend(cfg, b) != "rigbus":
            continue
        bname = f"bus-{b}"
        cpu = (brokers_measured.get(bname) or {}).get("cpu")
        if cpu is None:
            unknown.append(bname)
        out.append(Work(bname, "broker", broker_priority(cfg, b), cpuset(cfg.bus[b].broker_cpus),
                        float(cpu) if cpu is not None else None))
    return out, unknown


def slot_priority(configured: int, node_priority: int) -> int:
    """The SCHED_FIFO priority of a node's Tx triggers: ``[supervisor].slot_rt_priority``
    (``configured``), or for 0 the node's own priority + 6 (at least 26)."""
    return int(configured) if configured > 0 else min(98, max(int(node_priority) + 6, 26))


def check(cfg: Any, sched: Any, tets: Mapping[str, Any] | None = None,
          cpus: tuple[int, ...] | None = None, source: str | None = None) -> PlanReport:
    """Check the CPU plan of ``cfg``: collisions between a step or broker and a slot, between two
    Tx triggers, and the planned utilisation of each CPU."""
    allc = tuple(sorted(cpus if cpus is not None else machine_cpus()))
    ws, unknown = works(cfg, sched, tets, allc)
    rep = PlanReport(bool(cfg.supervisor.realtime), allc, ws, unknown=unknown,
                     source=source or ("measured step times" if tets else "configured budgets"))
    # utilisation: pinned work on its CPUs, spread evenly over the CPUs it may use
    util = {c: 0.0 for c in allc}
    for w in ws:
        if w.load is None:
            continue
        for c in w.cpus:
            util[c] += w.load / len(w.cpus)
    rep.utilisation = util
    if not rep.realtime:
        return rep
    triggers = [w for w in ws if w.kind == "trigger"]
    bus_of_slots = f"bus-{sched.bus}" if sched is not None else None
    for t in triggers:
        for w in ws:
            if w.process == t.process or w.kind == "trigger":
                continue
            if w.process == bus_of_slots:
                # the scheduled bus's broker carries every slot and REF: a node at the slot
                # priority that waits for a frame (the master spins for its REF's echo) would
                # starve it, so it must run above the slots (its work per frame is short)
                if w.priority <= t.priority and (w.cpus & t.cpus):
                    rep.collisions.append(f"{w.label()} serves the slots of {t.label()} and must run above "
                                          f"them (above FIFO {t.priority}): below, a node waiting at the slot "
                                          f"priority for its frame starves the bus it waits on")
                continue
            shared = w.cpus & t.cpus
            if shared and w.priority >= t.priority and w.priority > 0:
                win = ", ".join(s[0] for s in t.stretches)
                rep.collisions.append(f"{w.label()} can hold CPU {_cpus(shared)} through the Tx enable window of "
                                      f"{t.process}'s {win} ({t.label()}): its priority must be below {t.priority}")
    if sched is not None:
        rep.collisions.extend(_crowded_stretches(triggers, sched.cycle_s, sched.ref_window.name))
    sup = int(cfg.supervisor.supervisor_rt_priority)
    below = [w for w in ws if w.kind != "trigger" and 0 < w.priority <= sup]
    if sup and below:
        rep.collisions.append(f"[supervisor].supervisor_rt_priority {sup} must be below the rig's real-time work "
                              f"(FIFO {min(w.priority for w in below)} for {below[0].label()}): the supervisor "
                              f"would hold a CPU from it while it writes its state")
    return rep


def _crowded_stretches(triggers: list[Work], cycle: float, ref: str) -> list[str]:
    """Moments of the cycle where more Tx stretches are open than CPUs they may use."""
    spans = []  # (start, end, process, window, cpus) folded into [0, cycle), then the unfolded times
    for t in triggers:
        for name, a0, a1 in t.stretches:
            start = a0 % cycle
            spans.append((start, start + min(a1 - a0, cycle), t.process, name, t.cpus, a0, a1))
    out: list[str] = []
    seen: set[tuple[str, ...]] = set()
    for s0, *_ in spans:
        active = [x for x in spans if folded_overlap(s0, 1e-9, x[0], x[1] - x[0], cycle) > 0]
        masters_ref = [x for x in active if x[3] == ref]
        if len(masters_ref) > 1:  # one time master at a time sends REF: count one of them
            active = [x for x in active if x[3] != ref] + masters_ref[:1]
        cpus = frozenset().union(*(x[4] for x in active)) if active else frozenset()
        if len(active) > len(cpus):
            key = tuple(sorted(f"{x[2]}:{x[3]}" for x in active))
            if key in seen:
                continue
            seen.add(key)
            names = " and ".join(f"{x[2]}'s {x[3]} ({x[5] * 1e6:.0f}-{x[6] * 1e6:.0f} us)" for x in active)
            out.append(f"Tx triggers of {names} overlap in time on CPU {_cpus(cpus)}: "
                       f"{len(active)} stretches at the slot priority, {len(cpus)} CPU(s) for them")
    return out


__all__ = ["BOOST_AHEAD_S", "MAX_UTILISATION", "PlanReport", "TRIGGER_WORK_S", "Work", "check", "load_tets", "machine_cpus",
           "slot_priority", "tets_from_bench", "works"]
