"""The whole benchmark: its plan, its five phases in order, and the result written as JSON."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.bench.configs import base_config, write_cycle_config
from rig.bench.figures import goals, rounded
from rig.bench.latency import latency_floor_ms
from rig.bench.machine import loadavg, machine
from rig.bench.measure import hold_cycle, measure_rig
from rig.bench.progress import Progress
from rig.bench.session import Scheduled, scheduled
from rig.errors import ConfigError, ScheduleError, UsageError

#: Basic cycles tried by the minimum-cycle search (those below the configured one), ms.
DEFAULT_CYCLES_MS = (10, 8, 6, 5, 4)
#: Keys every result carries (issue 9), each a number or a table of numbers.
REQUIRED_KEYS = ("slot_offset_us", "baseline_wake_us", "ratio_p99", "ref_jitter_us", "latency_ms", "plant_overruns",
                 "plant_tet_us", "cpu_pct", "bus_load_pct", "lockstep_x_realtime", "min_cycle_ms_bus_limit",
                 "min_cycle_ms_held")
N_PHASES = 5


@dataclass
class Plan:
    """Durations of the phases, seconds."""

    measure_s: float
    settle_s: float
    hold_s: float
    hold_settle_s: float
    lockstep_sim_s: float
    broker: bool = True
    cycles_ms: tuple[float, ...] = DEFAULT_CYCLES_MS
    soak: bool = False

    @classmethod
    def make(cls, quick: bool = False, soak_s: float | None = None) -> Plan:
        if quick:
            p = cls(measure_s=15.0, settle_s=3.0, hold_s=5.0, hold_settle_s=2.0, lockstep_sim_s=3.0)
        else:
            p = cls(measure_s=60.0, settle_s=5.0, hold_s=30.0, hold_settle_s=3.0, lockstep_sim_s=10.0)
        if soak_s is not None:
            if not soak_s > 0:
                raise UsageError(f"rig bench --soak: expected a positive number of seconds, got {soak_s:g}")
            p.measure_s = float(soak_s)
            p.soak = True
        return p


def schedule_phase(sched: Any, prog: Progress) -> dict[str, Any]:
    """Phase 1: the bus-limited minimum basic cycle and the latency the schedule alone imposes."""
    from rig import profile

    prog.start(f"[1/{N_PHASES}] schedule check")
    frames_s, laid_s = sched.min_cycle_s()
    out = {"min_cycle_ms_bus_limit": rounded(frames_s * 1e3, 3), "min_cycle_ms_layout": rounded(laid_s * 1e3, 3),
           "schedule_load_pct": rounded(sched.load() * 100, 1),
           "latency_floor_ms": latency_floor_ms(sched, profile.load().latency_probe)}
    prog.done(f"bus-limited minimum basic cycle {frames_s * 1e3:.3f} ms ({laid_s * 1e3:.3f} ms with this "
              f"layout's Tx enable intervals)")
    return out


def lockstep_phase(plan: Plan, config: str, prog: Progress) -> dict[str, Any]:
    """Phase 2: the lockstep harness's speed."""
    from rig.bench.schedule import lockstep_speed

    prog.start(f"[2/{N_PHASES}] lockstep: {plan.lockstep_sim_s:g} simulated s of the rig in one process")
    ls = lockstep_speed(plan.lockstep_sim_s, config)
    prog.done(f"{ls['x_wall']}x real time ({ls['x_cpu']}x per CPU second)")
    return {"lockstep": ls, "lockstep_x_realtime": ls["x_wall"]}


def broker_phase(prog: Progress) -> dict[str, Any]:
    """Phase 3: the quick form of :mod:`rig.bus.bench`."""
    from rig.bus import bench as bus_bench

    sub = Progress(prog.stream, prog.quiet, prefix=f"[3/{N_PHASES}] broker: ")
    b = bus_bench.run(quick=True, progress=sub)
    return {
        "pingpong_off_us": {k: rounded(b["pingpong_off"][k + "_us"]) for k in ("p50", "p99", "max")},
        "pingpong_on_us": {k: rounded(b["pingpong_on"][k + "_us"]) for k in ("p50", "p99", "max")},
        "raw_socket_us": {k: rounded(b["raw"][k + "_us"]) for k in ("p50", "p99", "max")},
        "throughput_off_fps": rounded(b["throughput_off"]["frames_per_s"], 0),
        "throughput_off_lossless": b["throughput_off"]["lossless"],
        "throughput_on_fps": rounded(b["throughput_on"]["frames_per_s"], 0),
        "throughput_on_pct_of_capacity": rounded(b["throughput_on"].get("pct_of_capacity")),
        "goals_met": b["goals"],
    }


def _window_as_cycle(m: dict[str, Any], c0: float, sched_nodes: list[str]) -> dict[str, Any]:
    """The configured cycle, held or not by the measurement window of phase 4."""
    first = {"cycle_ms": c0, "hold_s": m["window_s"], "lost_slots": m["lost_slots"],
             "restarts": sum(m["restarts"].values()), "membership_full": m["membership_full"],
             "slot_p99_us_worst_node": max((p["slot_offset_us"]["p99"] or 0.0
                                            for n, p in m["nodes"].items() if n in sched_nodes), default=None),
             "held": m["lost_slots"] == 0 and not m["restarts"] and m["membership_full"],
             "source": "the measurement window"}
    if not first["held"]:
        first["reason"] = (f"{m['lost_slots']} lost slot(s)" if m["lost_slots"] else "restart or membership not full")
    return first


def cycles_phase(src: Any, sched: Scheduled, m: dict[str, Any], plan: Plan, work: Path, tag: str,
                 prog: Progress) -> dict[str, Any]:
    """Phase 5: lower the basic cycle step by step until one loses a slot."""
    c0 = round(sched.schedule.cycle_s * 1e3, 6)
    results = [_window_as_cycle(m, c0, sched.nodes)]
    held = c0 if results[0]["held"] else None
    if held is not None:
        for c in [c for c in plan.cycles_ms if c < c0 - 1e-9]:
            label = f"[5/{N_PHASES}] minimum cycle: {c:g} ms for {plan.hold_s:g} s"
            try:
                path = write_cycle_config(src, c, work)
            except (ScheduleError, ConfigError) as exc:
                prog.start(label)
                prog.done(f"does not fit: {exc}")
                results.append({"cycle_ms": c, "held": False, "lost_slots": None, "reason": f"does not fit: {exc}"})
                break
            r = hold_cycle(path, f"{tag}-c{c:g}".replace(".", "_"), hold_s=plan.hold_s,
                           settle_s=plan.hold_settle_s, prog=prog, label=label)
            r["source"] = "hold"
            results.append(r)
            if not r["held"]:
                break
            held = c
    return {"cycles": results, "min_cycle_ms_held": held}


def run(quick: bool = False, json_path: str | os.PathLike | None = None, *, config: str | os.PathLike | None = None,
        soak_s: float | None = None, plan: Plan | None = None, progress: Progress | None = None,
        keep_raw: bool = False) -> dict[str, Any]:
    """Run the whole benchmark; return the figures (and write them to ``json_path`` as JSON).

    Parameters
    ----------
    quick : bool
        Short phases (about 2 minutes in all).
    json_path : path, optional
        Also write the result there (written even when a later phase fails, with ``error``).
    config : path, optional
        The rig's configuration (default: ``$RIG_CONFIG`` or config/rig.toml).
    soak_s : float, optional
        Measure the rig for this long (a soak); the overrun goal is checked from 600 s.
    plan : Plan, optional
        Durations of every phase (instead of ``quick``/``soak_s``), e.g. for a test.
    keep_raw : bool
        Keep the raw recordings in ``res["raw"]`` (not JSON-serialisable; dropped when writing).
    """
    from rig.config import load_config

    prog = progress or Progress()
    plan = plan or Plan.make(quick, soak_s)
    out = Path(json_path) if json_path is not None else None
    if out is not None and not out.parent.is_dir():
        raise UsageError(f"rig bench: --json {json_path}: directory {out.parent} does not exist")
    src = load_config(config)
    sched = scheduled(src)
    if sched.schedule is None:
        raise ConfigError(f"{src.path}: [schedule].bus is empty; rig bench measures a scheduled rig")
    t_begin = time.time()
    res: dict[str, Any] = {"quick": quick, "soak": plan.soak, "plan": plan.__dict__ | {"cycles_ms": list(plan.cycles_ms)},
                           "machine": machine(), "source_config": str(Path(src.path).resolve())}
    work = Path(tempfile.mkdtemp(prefix="rigbench-cfg-"))
    tag = f"bench{os.getpid()}"
    try:
        res.update(schedule_phase(sched.schedule, prog))
        res.update(lockstep_phase(plan, str(src.path), prog))
        res["broker"] = broker_phase(prog) if plan.broker else None
        m = measure_rig(base_config(src, work), f"{tag}-rig", measure_s=plan.measure_s, settle_s=plan.settle_s,
                        prog=prog, keep_raw=keep_raw, label=f"[4/{N_PHASES}] {'soak' if plan.soak else 'the rig'}")
        res.update(m)
        res.update(cycles_phase(src, sched, m, plan, work, tag, prog))
    except BaseException as exc:
        res["error"] = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        res["machine"]["loadavg_end"] = loadavg()
        res["elapsed_s"] = round(time.time() - t_begin, 1)
        if "slot_offset_us" in res:
            res["goals"] = goals(res)
        shutil.rmtree(work, ignore_errors=True)
        if out is not None:
            out.write_text(json.dumps({k: v for k, v in res.items() if k != "raw"}, indent=1, default=json_default)
                           + "\n")
    return res


def json_default(o: Any) -> Any:
    """NumPy numbers and arrays as JSON; anything else as its text."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
