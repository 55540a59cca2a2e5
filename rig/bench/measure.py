"""Phases 4 and 5: the whole rig measured from outside over a window, and a basic cycle held.

:func:`measure_rig` brings the rig up, starts the bench's own processes beside it (the bus
monitor of the latency probe, and the bare absolute-deadline loop), reads the rig at both edges
of the window (:class:`Reading`), brings it down and turns the readings into figures.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.bench.figures import NO_SAMPLES, Samples, delta, merge_windows, pct, ratio, rounded, total, window_samples
from rig.bench.latency import MonitorProcess, find_chain, latency_figures
from rig.rtprio import realtime_env
from rig.bench.machine import (ProcCpu, bench_child, cpu_pct, machine_busy_s, machine_steal_s, proc_cpu_s,
                               realtime_processes)
from rig.bench.progress import Progress
from rig.bench.session import RigSession, Scheduled, restarts, scheduled
from rig.errors import RigError

#: Metrics files are read this often during the window (for the merged whole-window figures).
SNAPSHOT_PERIOD_S = 10.0
#: The counters of each node reported as deltas over the window.
NODE_COUNTERS = ("lost_slots", "late_steps", "overruns", "guardian_refusals")


@dataclass(frozen=True)
class RigPlan:
    """What a configuration says about the rig measured."""

    nodes: list[str]
    sched: Scheduled
    plant: str | None
    realtime: bool
    node_prio: int
    cycle_s: float


def rig_plan(cfg: Any) -> RigPlan:
    from rig import profile

    prof = profile.load()
    nodes = [n for n, nc in cfg.nodes.items() if nc.autostart]
    plant = next((n for n in nodes if prof.is_plant(cfg.nodes[n].impl)), None)
    realtime = bool(cfg.supervisor.realtime)
    node_prio = max((cfg.nodes[n].rt_priority for n in nodes), default=0) if realtime else 0
    sched = scheduled(cfg)
    cycle_s = sched.schedule.cycle_s if sched.schedule is not None else 0.010
    return RigPlan(nodes, sched, plant, realtime, node_prio, cycle_s)


@dataclass
class Helpers:
    """The bench's own processes beside the rig: the bus monitor and the bare loop."""

    work: Path
    monitor: MonitorProcess | None = None
    bare: subprocess.Popen | None = None

    @property
    def bare_out(self) -> Path:
        return self.work / "bare.json"

    def start_monitor(self, config: Path, rig: str, realtime: bool) -> None:
        self.monitor = MonitorProcess(config, rig, self.work, prio=1 if realtime else 0)
        self.monitor.wait_ready(60.0)

    def start_bare_loop(self, measure_s: float, cycle_s: float, prio: int) -> None:
        self.bare = subprocess.Popen(
            [sys.executable, "-c", "import sys; from rig.bench.schedule import bare_loop; "
             f"sys.exit(bare_loop({measure_s!r}, {str(self.bare_out)!r}, period_s={cycle_s!r}))"],
            env=realtime_env(prio), preexec_fn=bench_child())

    def pids(self) -> dict[str, int]:
        out = {"monitor": self.monitor.pid} if self.monitor is not None else {}
        return {**out, "bare_loop": self.bare.pid}

    def latency_p99_ms(self) -> float | None:
        return self.monitor.last_latency_p99_ms() if self.monitor is not None else None

    def finish(self, measure_s: float) -> dict[str, np.ndarray] | None:
        """Stop the monitor (its recording) and wait for the bare loop's end."""
        rec = self.monitor.stop() if self.monitor is not None else None
        self.monitor = None
        try:
            self.bare.wait(max(30.0, 0.2 * measure_s))
        except subprocess.TimeoutExpired:
            self.bare.kill()
            self.bare.wait(5)
        return rec

    def wake_errors_us(self) -> np.ndarray:
        return np.asarray(json.loads(self.bare_out.read_text()) if self.bare_out.exists() else [], dtype=float) * 1e6

    def kill(self) -> None:
        if self.monitor is not None:
            self.monitor.stop(10.0)
        if self.bare is not None and self.bare.poll() is None:
            self.bare.kill()
            self.bare.wait(5)


@dataclass(frozen=True)
class Reading:
    """The rig read at one edge of the measurement window."""

    t: float
    busy_s: float | None
    cpu: dict[str, ProcCpu | None]
    metrics: dict[str, dict[str, Any] | None]
    brokers: dict[str, dict[str, Any] | None]
    status: dict[str, Any]
    foreign_rt: int
    #: CPU seconds the hypervisor had taken from the vCPUs (/proc/stat steal; None: unknown)
    steal_s: float | None = None


@dataclass(frozen=True)
class MeasureWindow:
    """Both edges of the window, the processes measured and the metrics read in between."""

    start: Reading
    end: Reading
    pids: dict[str, int]
    bench_pids: dict[str, int]
    snapshots: list[dict[str, Any]] = field(default_factory=list)

    @property
    def elapsed_s(self) -> float:
        return self.end.t - self.start.t


def _read_start(sess: RigSession, rp: RigPlan, procs: dict[str, int], ours: set[int], st0: dict[str, Any]) -> Reading:
    m0 = sess.metrics(rp.nodes)
    b0 = sess.broker_stats()
    foreign = len(realtime_processes(ours))
    c0 = {k: proc_cpu_s(p) for k, p in procs.items()}
    busy0, steal0 = machine_busy_s(), machine_steal_s()
    return Reading(time.time(), busy0, c0, m0, b0, st0, foreign, steal0)


def _read_end(sess: RigSession, rp: RigPlan, procs: dict[str, int], ours: set[int], start: Reading) -> Reading:
    t1 = time.time()
    busy1, steal1 = machine_busy_s(), machine_steal_s()
    c1 = {k: proc_cpu_s(p) for k, p in procs.items()}
    foreign = max(start.foreign_rt, len(realtime_processes(ours)))
    m1 = sess.metrics(rp.nodes)
    b1 = sess.broker_stats()
    return Reading(t1, busy1, c1, m1, b1, sess.status(), foreign, steal1)


def _settle(settle_s: float, prog: Progress) -> None:
    t_set = time.monotonic()
    while time.monotonic() - t_set < settle_s:
        prog.bar(time.monotonic() - t_set, settle_s, "settling")
        time.sleep(0.2)


def _watch(sess: RigSession, rp: RigPlan, helpers: Helpers, start: Reading, measure_s: float,
           prog: Progress) -> list[dict[str, Any]]:
    """Wait out the window with a progress line; the metrics snapshots read on the way."""
    sched_nodes, plant, m0, t0 = rp.sched.nodes, rp.plant, start.metrics, start.t
    snapshots: list[dict[str, Any]] = []
    next_snap = t0 + 60.0
    while True:
        now = time.time()
        if now - t0 >= measure_s:
            break
        time.sleep(min(0.5, max(0.0, t0 + measure_s - now)))
        now = time.time()
        if now >= next_snap:
            snapshots.append(sess.metrics(rp.nodes))
            next_snap = now + SNAPSHOT_PERIOD_S
        mm = sess.metrics(sched_nodes + ([plant] if plant else []))
        lost = total(delta(m0.get(n), mm.get(n), "lost_slots") for n in sched_nodes)
        ov = delta(m0.get(plant), mm.get(plant), "overruns") if plant else None
        so = max((((mm.get(n) or {}).get("slot_offset_us") or {}).get("p99") or 0.0) for n in sched_nodes) \
            if sched_nodes else None
        prog.bar(now - t0, measure_s, f"lost slots {lost}  plant overruns {ov}  slot p99 {so} us  "
                                     f"latency p99 {helpers.latency_p99_ms()} ms")
    return snapshots


@dataclass
class NodeFigures:
    """The figures of every node, and the slot offsets and REF jitter of all scheduled nodes."""

    per: dict[str, Any]
    slot: dict[str, Any]
    ref: dict[str, Any]


@dataclass
class _Pool:
    """Samples of one kind pooled over the scheduled nodes, with their metrics windows."""

    values: list[np.ndarray] = field(default_factory=list)
    windows: list[dict[str, Any]] = field(default_factory=list)
    covered: bool = True

    def add(self, s: Samples, windows: list[dict[str, Any]]) -> None:
        self.values.append(s.values_us)
        self.windows.extend(windows)
        self.covered &= s.covered

    def merged(self) -> dict[str, Any]:
        return merge_windows(np.concatenate(self.values) if self.values else np.zeros(0),
                             self.covered and bool(self.values), self.windows)


def node_figures(rp: RigPlan, dumps: dict[str, dict[str, Any] | None], w: MeasureWindow) -> NodeFigures:
    """Per node: slot offset error, REF jitter (scheduled nodes) and TET from the raw samples of
    the window, merged with the metrics windows where those do not reach back; counter deltas."""
    m0, m1 = w.start.metrics, w.end.metrics
    pools = {"slot_offset_us": _Pool(), "ref_jitter_us": _Pool()}
    per: dict[str, Any] = {}
    for n in rp.nodes:
        p: dict[str, Any] = {}
        keys = (("slot_offset_us", "slot_offset"), ("ref_jitter_us", "ref_jitter"), ("tet_us", "tet")) \
            if n in rp.sched.nodes else (("tet_us", "tet"),)
        for key, attr in keys:
            s = window_samples(dumps[n], attr, w.start.t, w.end.t)
            wins = [snap[n][key] for snap in w.snapshots if snap.get(n) and isinstance(snap[n].get(key), dict)]
            if dumps[n] is None and isinstance((m1.get(n) or {}).get(key), dict):
                wins.append(m1[n][key])  # no raw samples: the last metrics window
            p[key] = merge_windows(s.values_us, s.covered, wins)
            p[key]["exact_s"] = round(s.span_s, 1)
            if key in pools:
                pools[key].add(s, wins)
        for k in NODE_COUNTERS:
            p[k] = delta(m0.get(n), m1.get(n), k)
        p["restarted"] = (m0.get(n) or {}).get("pid") != (m1.get(n) or {}).get("pid")
        per[n] = p
    return NodeFigures(per, pools["slot_offset_us"].merged(), pools["ref_jitter_us"].merged())


def bus_loads(cfg: Any, b0: dict[str, Any], b1: dict[str, Any]) -> dict[str, float | None]:
    """Bus load per bus in %, from each broker's busy time between two readings."""
    loads: dict[str, float | None] = {}
    for b in cfg.bus:
        x, y = b0.get(b), b1.get(b)
        if x and y and y["t"] > x["t"] and x.get("pid") == y.get("pid"):
            loads[b] = round(100.0 * (y["busy_s"] - x["busy_s"]) / (y["t"] - x["t"]), 2)
        else:
            loads[b] = None
    return loads


def _cpu_figures(w: MeasureWindow) -> dict[str, Any]:
    cpu = cpu_pct(w.start.cpu, w.end.cpu, w.elapsed_s)
    rig_cpu = {k: cpu[k] for k in w.pids}
    known = [v for v in rig_cpu.values() if v is not None]
    busy0, busy1 = w.start.busy_s, w.end.busy_s
    out = {
        "cpu_pct": {**rig_cpu, "total": round(sum(known), 1) if known else None},
        "cpu_pct_bench": {k: cpu[k] for k in w.bench_pids},
        "cpu_pct_machine": rounded(100.0 * (busy1 - busy0) / w.elapsed_s) if busy0 is not None and busy1 else None,
        "foreign_realtime_processes": w.end.foreign_rt,
        "cpu_complete": len(known) == len(rig_cpu),
    }
    s0, s1 = w.start.steal_s, w.end.steal_s
    # the hypervisor's share of the machine's busy time: not the guest's work, nobody's here
    out["cpu_pct_steal"] = rounded(100.0 * (s1 - s0) / w.elapsed_s) if s0 is not None and s1 is not None else None
    if out["cpu_pct_machine"] is not None and out["cpu_pct"]["total"] is not None:
        mine = out["cpu_pct"]["total"] + sum(v for v in out["cpu_pct_bench"].values() if v is not None)
        out["cpu_pct_others"] = rounded(max(0.0, out["cpu_pct_machine"] - (out["cpu_pct_steal"] or 0.0) - mine))
    else:
        out["cpu_pct_others"] = None
    return out


def _plant_figures(plant: str | None, per: dict[str, Any], w: MeasureWindow) -> dict[str, Any]:
    s0 = ((w.start.metrics.get(plant) or {}).get("status") or {}) if plant else {}
    s1 = ((w.end.metrics.get(plant) or {}).get("status") or {}) if plant else {}
    return {
        "plant": plant,
        "plant_overruns": per[plant]["overruns"] if plant else None,
        "plant_tet_us": per[plant]["tet_us"] if plant else dict(NO_SAMPLES),
        "plant_lost_steps": (int(s1["lost_steps"]) - int(s0["lost_steps"])
                             if "lost_steps" in s0 and "lost_steps" in s1 else None),
    }


def window_figures(cfg: Any, rp: RigPlan, w: MeasureWindow, nf: NodeFigures, bare_err_us: np.ndarray,
                   latency_ms: dict[str, Any]) -> dict[str, Any]:
    """The result keys of phase 4 (see :mod:`rig.bench`) from the window's readings."""
    per, slot = nf.per, nf.slot
    base = pct(bare_err_us)
    res = {
        "t0": w.start.t, "t1": w.end.t, "window_s": round(w.elapsed_s, 2),
        "nodes": per,
        "scheduled_nodes": rp.sched.nodes,
        "slot_offset_us": slot,
        "baseline_wake_us": base,
        "ratio_p99": ratio(slot["p99"], base["p99"]),
        "ratio_p50": ratio(slot["p50"], base["p50"]),
        "ref_jitter_us": nf.ref,
        "latency_ms": latency_ms,
        **_plant_figures(rp.plant, per, w),
        "lost_slots": total(per[n]["lost_slots"] for n in rp.sched.nodes),
        "late_steps": total(per[n]["late_steps"] for n in rp.nodes),
        **_cpu_figures(w),
        "bus_load_pct": bus_loads(cfg, w.start.brokers, w.end.brokers),
        "restarts": {n: r for n, r in restarts(w.start.status, w.end.status).items() if r},
        "membership_full": bool(w.end.status.get("membership_full")),
        "realtime": rp.realtime,
        "basic_cycle_ms": round(rp.cycle_s * 1e3, 3),
    }
    res["cpu_pct_others"] = res.pop("cpu_pct_others")  # last, where the JSON has always had it
    return res


def _window(sess: RigSession, rp: RigPlan, helpers: Helpers, measure_s: float, prog: Progress,
            label: str) -> MeasureWindow:
    """Start the bare loop, read the rig, wait out the window, read it again."""
    st0 = sess.status()
    pids = sess.pids(st0)
    helpers.start_bare_loop(measure_s, rp.cycle_s, rp.node_prio)
    bench_pids = helpers.pids()
    procs = {**pids, **bench_pids}
    ours = set(pids.values()) | set(bench_pids.values()) | {os.getpid()}
    start = _read_start(sess, rp, procs, ours, st0)
    prog.start(f"{label}: measuring {measure_s:g} s")
    snapshots = _watch(sess, rp, helpers, start, measure_s, prog)
    end = _read_end(sess, rp, procs, ours, start)
    prog.done(f"{end.t - start.t:.1f} s")
    return MeasureWindow(start, end, pids, bench_pids, snapshots)


def measure_rig(config: Path, rig: str, *, measure_s: float, settle_s: float, prog: Progress,
                keep_raw: bool = False, label: str = "the rig") -> dict[str, Any]:
    """Phase 4: bring the rig up, measure it for ``measure_s`` seconds, bring it down.

    Returns the figures (see :mod:`rig.bench`); with ``keep_raw`` also ``raw``: the monitor's
    recording, the nodes' raw samples and the bare loop's wake-up errors. Without a latency
    probe in the profile no monitor runs and the latency is not measured (``chain`` None).
    """
    from rig import profile

    work = Path(tempfile.mkdtemp(prefix="rigbench-"))
    dump_dir = work / "dump"
    dump_dir.mkdir()
    sess = RigSession(config, rig, dump_dir=dump_dir)
    rp = rig_plan(sess.cfg)
    probe = profile.load().latency_probe
    helpers = Helpers(work)
    res: dict[str, Any] = {"rig": rig, "config": str(config), "measure_s": measure_s, "settle_s": settle_s}
    ok = False
    try:
        prog.start(f"{label}: rig up ({len(rp.nodes)} nodes)")
        sess.up()
        res["up_s"] = sess.up_s
        prog.done(f"up in {sess.up_s:g} s")
        prog.start(f"{label}: monitor on both buses, settling {settle_s:g} s" if probe is not None
                   else f"{label}: settling {settle_s:g} s (no latency probe: no monitor)")
        chain = None
        if probe is not None:
            helpers.start_monitor(config, rig, rp.realtime)
            chain = find_chain(sess.cfg, probe).describe()
        _settle(settle_s, prog)
        prog.done("settled")
        w = _window(sess, rp, helpers, measure_s, prog, label)
        prog.start(f"{label}: stopping")
        # down first: the nodes write their raw samples at exit, and their rings hold only the
        # last 16384 of each kind, so every second after t1 pushes samples of the window out
        sess.down()
        rec = helpers.finish(measure_s)
        prog.done("down")

        dumps = {n: _load_dump(dump_dir / f"{n}.samples.json") for n in rp.nodes}
        bare_err = helpers.wake_errors_us()
        res.update(window_figures(sess.cfg, rp, w, node_figures(rp, dumps, w), bare_err,
                                  latency_figures(rec, w.start.t, w.end.t, chain)))
        if keep_raw:
            res["raw"] = {"monitor": rec, "dumps": dumps, "bare_wake_us": bare_err,
                          "pids": {**w.pids, **w.bench_pids}}
        ok = True
        return res
    finally:
        helpers.kill()
        try:
            sess.down()
        finally:
            if ok:
                sess.remove()
            shutil.rmtree(work, ignore_errors=True)


def _load_dump(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _why_not_held(out: dict[str, Any]) -> str:
    why = []
    if out["lost_slots"] is None:
        why.append("a node restarted (its counters restarted)")
    elif out["lost_slots"]:
        why.append(f"{out['lost_slots']} lost slot(s)")
    if out["restarts"]:
        why.append(f"{out['restarts']} restart(s)")
    if not out["membership_full"]:
        why.append("membership not full")
    return ", ".join(why)


def _hold(sess: RigSession, sched_nodes: list[str], hold_s: float, prog: Progress) -> dict[str, Any]:
    """Count lost slots of the running rig over ``hold_s`` seconds."""
    m0 = sess.metrics(sched_nodes)
    st0 = sess.status()
    t0 = time.time()
    while time.time() - t0 < hold_s:
        time.sleep(min(0.5, max(0.0, t0 + hold_s - time.time())))
        mm = sess.metrics(sched_nodes)
        lost = total(delta(m0.get(n), mm.get(n), "lost_slots") for n in sched_nodes)
        prog.bar(time.time() - t0, hold_s, f"lost slots {lost}")
    m1 = sess.metrics(sched_nodes)
    st1 = sess.status()
    p99 = [((m1.get(n) or {}).get("slot_offset_us") or {}).get("p99") for n in sched_nodes]
    return {
        "lost_slots": total(delta(m0.get(n), m1.get(n), "lost_slots") for n in sched_nodes),
        "lost_by_node": {n: delta(m0.get(n), m1.get(n), "lost_slots") for n in sched_nodes},
        "late_steps": total(delta(m0.get(n), m1.get(n), "late_steps") for n in sched_nodes),
        "restarts": sum(restarts(st0, st1).values()),
        "membership_full": bool(st1.get("membership_full")),
        "slot_p99_us_worst_node": max((x for x in p99 if x is not None), default=None),
    }


def hold_cycle(config: Path, rig: str, *, hold_s: float, settle_s: float, prog: Progress,
               label: str) -> dict[str, Any]:
    """Phase 5, one step: bring up the rig of ``config``, count lost slots over ``hold_s``
    seconds after ``settle_s``, bring it down. Held: no lost slot, no restart, full membership."""
    sess = RigSession(config, rig)
    sched = scheduled(sess.cfg)
    out: dict[str, Any] = {"cycle_ms": round(sched.schedule.cycle_s * 1e3, 3), "hold_s": hold_s}
    ok = False
    try:
        prog.start(f"{label}: rig up")
        try:
            sess.up()
        except RigError as exc:
            prog.done(f"did not come up: {exc}")
            return {**out, "held": False, "lost_slots": None, "reason": str(exc)}
        prog.done(f"up in {sess.up_s:g} s")
        prog.start(f"{label}: holding")
        _settle(settle_s, prog)
        out.update(_hold(sess, sched.nodes, hold_s, prog))
        out["held"] = out["lost_slots"] == 0 and out["restarts"] == 0 and out["membership_full"]
        if not out["held"]:
            out["reason"] = _why_not_held(out)
        prog.done("held" if out["held"] else f"NOT held: {out['reason']}")
        ok = True
        return out
    finally:
        try:
            sess.down()
        finally:
            if ok:
                sess.remove()
