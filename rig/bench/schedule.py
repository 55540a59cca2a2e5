"""Benchmark of the time-triggered schedule in real time: slot offset error against a bare
absolute-deadline sleep loop measured in the same run.

::

    python -m rig.schedule_bench [--quick] [--json FILE]
    rig bench schedule [--quick] [--json FILE]

The scheduled nodes of the configuration (``config/rig.toml``: core, daq1, daq2, act_wf, act_a8,
act_a125) each run in their own process with the rig's runtime (``python -m rig.runtime``) on
the embedded bus with its bit timing, the shipped ``[schedule]`` (10 ms basic cycle) and the
real ``dcs.dbc``; the node objects are :class:`BenchNode`, which fill every one of their
messages each step, so the figures are the runtime's own. In the same run, one more process
runs a bare absolute-deadline loop (``due += 10 ms; sleep(due - now)``, the best a plain Python
loop does on this machine, with the same timer slack as the runtime) and records its wake-up
error. The figures:

- **slot offset error**: actual send time minus planned Tx trigger, over every slot and REF of
  every node (p50, p99, max), and the ratio of its p99 (p50) to the bare loop's;
- the same measured on the bus: frame start (broker timestamp minus the frame's length) minus
  REF start plus the window offset, which adds the bus's own latency;
- lost slots, late steps, overruns, REF jitter, how late the OS woke the runtime before its
  final spin and how long it spun, and the CPU used by each process (the whole rig should stay
  near 60 % of one core).

Goal: p99 <= 300 us and a p99 ratio <= 2. ``--quick`` measures 10 s instead of 60 s. A status
line on stderr shows the progress.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from rig.bench.figures import pct
from rig.bench.machine import fifo, proc_cpu_s
from rig.node import Node, Tx
from rig.rundir import RunDir

GOAL_P99_US = 300.0
GOAL_RATIO = 2.0
PERIOD_S = 0.010


class BenchNode(Node):
    """A scheduled node that fills every message it owns in every step (no computation)."""

    def __init__(self, name: str, cfg: Any):
        from rig.schedule import build_schedule

        self.name = name
        sched = build_schedule(cfg)
        self.messages = [sl.name for w in sched.windows_of_node(name) for sl in w.slots] if sched else []
        self.subscriptions = {}
        self.steps = 0

    def step(self, t: float, inputs):
        self.steps += 1
        return [Tx(m, {}) for m in self.messages]

    def status(self) -> dict[str, Any]:
        return {"steps": self.steps}


# --------------------------------------------------------------------------- helpers


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return repr(v)


def bench_config(src_cfg: Any, rig: str, directory: Path) -> Path:
    """Write the benchmark's configuration: the source's buses and schedule, bench nodes."""
    raw = src_cfg.raw
    lines = [f"[rig]\nname = {json.dumps(rig)}\n"]
    for b, bc in src_cfg.bus.items():
        lines.append(f"[bus.{b}]\nbackend = \"rigbus\"\ndbc = {json.dumps(str(bc.dbc_path))}\n"
                     f"bitrate = {bc.bitrate}\nbit_timing = {_toml_value(bc.bit_timing)}\n")
    sched = raw.get("schedule", {})
    for name, nc in src_cfg.nodes.items():
        if nc.node_id and sched.get("bus") in nc.buses:
            lines.append(f"[nodes.{name}]\nimpl = \"rig.schedule_bench:BenchNode\"\nbuses = [{json.dumps(sched['bus'])}]\n"
                         f"rate_hz = {nc.rate_hz!r}\nnode_id = {nc.node_id}\nrestart = false\n")
    lines.append("[schedule]")
    for k, v in sched.items():
        if k != "windows":
            lines.append(f"{k} = {_toml_value(v)}")
    for w in sched.get("windows", []):
        lines.append("\n[[schedule.windows]]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in w.items()]
    path = directory / "bench.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _cpu_s(pid: int) -> float | None:
    got = proc_cpu_s(pid)
    return None if got is None else got.cpu_s


def wake_errors(duration_s: float, period_s: float = PERIOD_S, first_due: float | None = None) -> list[float]:
    """Sleep on the absolute deadlines ``first_due + k * period_s`` (default: one period from
    now) for ``duration_s``; the wake-up error of each, in seconds (``time.time()``)."""
    errs = []
    due = time.time() + period_s if first_due is None else first_due
    end = due + duration_s
    while due < end:
        dt = due - time.time()
        if dt > 0:
            time.sleep(dt)
        errs.append(time.time() - due)
        due += period_s
    return errs


def bare_loop(duration_s: float, out: str, period_s: float = PERIOD_S) -> int:
    """The baseline: ``due += period; sleep(due - now)``, wake-up error recorded (worker role)."""
    from rig.runtime import set_timer_slack

    set_timer_slack(1)
    Path(out).write_text(json.dumps(wake_errors(duration_s, period_s)))
    return 0


# --------------------------------------------------------------------------- the run


def run(quick: bool = False, json_path: str | os.PathLike | None = None, *, config: str | None = None,
        progress: Any = None) -> dict[str, Any]:
    """Run the benchmark; return the figures (and write them to ``json_path`` as JSON)."""
    from rig.bus.bench import Progress
    from rig.bus.control import broker_pid, rigbus_control
    from rig.config import load_config
    from rig.errors import BusError
    from rig.paths import run_dir
    from rig.schedule import build_schedule, frame_time_s

    prog = progress or Progress()
    duration = 10.0 if quick else 60.0
    src = load_config(config)
    rig = f"schedbench-{os.getpid()}"
    tmp = Path(tempfile.mkdtemp(prefix="schedbench-"))
    procs: dict[str, subprocess.Popen] = {}
    spy = None
    stop = threading.Event()
    frames: list = []
    res: dict[str, Any] = {"quick": quick, "duration_s": duration, "cpus": os.cpu_count(),
                           "python": sys.version.split()[0]}
    t_begin = time.time()
    try:
        path = bench_config(src, rig, tmp)
        cfg = load_config(path)
        sched = build_schedule(cfg)
        names = [n for n in cfg.nodes]
        target = run_dir(rig, cfg.rig.run_root, create=False)
        if Path("/dev/shm").is_dir() and not target.exists():
            # the run directory on tmpfs, as with $XDG_RUNTIME_DIR: no disk stalls in the brokers
            shm = Path(tempfile.mkdtemp(prefix="schedbench-", dir="/dev/shm"))
            target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            target.symlink_to(shm, target_is_directory=True)
        rd = run_dir(rig, cfg.rig.run_root)
        env = dict(os.environ, RIG_RUNTIME_DUMP=str(tmp), RIG_NAME=rig)
        # scheduling as under the supervisor: SCHED_FIFO at [nodes.*].rt_priority when
        # [supervisor].realtime is on, the brokers at [supervisor].broker_rt_priority
        realtime = bool(getattr(src.supervisor, "realtime", False))
        prios = {n: (getattr(src.nodes[n], "rt_priority", 0) if realtime else 0) for n in names}
        res["realtime"] = {"nodes": prios, "broker": getattr(src.supervisor, "broker_rt_priority", 0) if realtime else 0}
        prog.start(f"starting {len(names)} node processes on the embedded bus")
        for n in names:
            log = open(tmp / f"{n}.log", "wb")
            procs[n] = subprocess.Popen([sys.executable, "-m", "rig.runtime", "--config", str(path), "--name", rig,
                                         "--node", n], stdout=log, stderr=subprocess.STDOUT, env=env,
                                        preexec_fn=fifo(prios[n]))
            log.close()

        run = RunDir(rig, rd)

        def metrics(n: str) -> dict | None:
            return run.metrics(n)

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            ms = [metrics(n) for n in names]
            if all(m and m.get("synced") and m.get("master") == sched.masters[0]
                   and all(m["membership"].get(x) for x in names) for m in ms):
                break
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(f"node {dead[0]} exited: {(tmp / f'{dead[0]}.log').read_text()[-500:]}")
            prog.update("waiting for full membership")
            time.sleep(0.2)
        else:
            raise RuntimeError("the nodes did not reach full membership in 60 s")
        prog.done("full membership")
        if res["realtime"]["broker"]:
            for b in (sched.bus,):
                pid = broker_pid(rig, b)
                if pid:
                    try:
                        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(res["realtime"]["broker"]))
                    except (OSError, AttributeError):
                        res["realtime"]["broker"] = 0

        from rig.bus import open_bus

        spy = open_bus(sched.bus, cfg, rig=rig)

        def record() -> None:
            while not stop.is_set():
                m = spy.recv(0.1)
                if m is not None and not m.is_error_frame:
                    frames.append(m)

        th = threading.Thread(target=record, daemon=True)
        th.start()
        bare_out = tmp / "bare.json"
        bare = subprocess.Popen([sys.executable, "-m", "rig.schedule_bench", "--bare-loop", str(duration),
                                 str(bare_out)], preexec_fn=fifo(max(prios.values(), default=0)))
        pids = {n: p.pid for n, p in procs.items()}
        bp = broker_pid(rig, sched.bus)
        if bp:
            pids["broker"] = bp
        pids["bare_loop"] = bare.pid
        cpu0 = {k: _cpu_s(p) for k, p in pids.items()}
        before = {n: metrics(n) for n in names}
        t0 = time.time()
        prog.start(f"measuring for {duration:g} s")
        while time.time() - t0 < duration:
            time.sleep(0.5)
            m = metrics(sched.masters[0]) or {}
            lost = sum((metrics(n) or {}).get("lost_slots", 0) - before[n]["lost_slots"] for n in names)
            so = m.get("slot_offset_us", {})
            prog.update(f"{time.time() - t0:5.1f}/{duration:g} s: {len(frames)} frames, lost slots {lost}, "
                        f"{sched.masters[0]} slot offset p99 {so.get('p99')} us")
        t1 = time.time()
        cpu1 = {k: _cpu_s(p) for k, p in pids.items()}
        after = {n: metrics(n) for n in names}
        bare.wait(duration + 30)
        prog.done(f"{len(frames)} frames")
        stop.set()
        th.join(2)
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)

        # ------------------------------------------------------------ figures
        per: dict[str, Any] = {}
        all_off, all_wake, all_spin = [], [], []
        for n in names:
            d = json.loads((tmp / f"{n}.samples.json").read_text())

            def window(key: str, d: dict = d) -> np.ndarray:
                t = np.array(d[key]["t"])
                v = np.array(d[key]["v"])
                return v[(t >= t0) & (t <= t1)] * 1e6

            off, wake, spin, tet, jit = (window(k) for k in ("slot_offset", "wake_error", "spin", "tet", "ref_jitter"))
            all_off.append(off)
            all_wake.append(wake)
            all_spin.append(spin)
            c0, c1 = cpu0.get(n), cpu1.get(n)
            per[n] = {
                "slot_offset_us": pct(off), "ref_jitter_us": pct(jit), "tet_us": pct(tet),
                "wake_error_us": pct(wake), "spin_us": pct(spin),
                "lost_slots": after[n]["lost_slots"] - before[n]["lost_slots"],
                "late_steps": after[n]["late_steps"] - before[n]["late_steps"],
                "overruns": after[n]["overruns"] - before[n]["overruns"],
                "cpu_pct": None if c0 is None or c1 is None else round(100 * (c1 - c0) / (t1 - t0), 1),
                "counts": {k: after[n]["counts"].get(k, 0) - before[n]["counts"].get(k, 0)
                           for k in ("ref_missing", "takeovers", "yields", "dual_master_refs", "late_refs",
                                     "empty_slots", "tx_errors")},
            }
        off = np.concatenate(all_off) if all_off else np.array([])
        bare_err = np.array(json.loads(bare_out.read_text())) * 1e6
        # on the bus: frame start against the plan of the REF that opened its cycle
        by_id = {sl.frame_id: w for w in sched.exclusive for sl in w.slots}
        bus_off, ref_start = [], None
        for m in frames:
            if not t0 <= m.timestamp <= t1:
                continue
            dur = frame_time_s(m, sched.bitrate)
            if m.arbitration_id == sched.ref.frame_id:
                ref_start = m.timestamp - dur
            elif m.arbitration_id in by_id and ref_start is not None:
                w = by_id[m.arbitration_id]
                if w.slots[0].frame_id == m.arbitration_id:  # the first frame of the window
                    bus_off.append((m.timestamp - dur - ref_start - w.offset_s) * 1e6)
        cpu = {k: (None if cpu0.get(k) is None or cpu1.get(k) is None else
                   round(100 * (cpu1[k] - cpu0[k]) / (t1 - t0), 1)) for k in pids}
        slot = pct(off)
        base = pct(bare_err)
        res.update({
            "nodes": per,
            "slot_offset_us": slot,
            "bus_offset_us": pct(np.array(bus_off)),
            "bare_wakeup_us": base,
            "wake_error_us": pct(np.concatenate(all_wake) if all_wake else np.array([])),
            "spin_us": pct(np.concatenate(all_spin) if all_spin else np.array([])),
            "ratio_p99": (slot["p99"] / base["p99"]) if slot["p99"] is not None and base["p99"] else None,
            "ratio_p50": (slot["p50"] / base["p50"]) if slot["p50"] is not None and base["p50"] else None,
            "lost_slots": sum(p["lost_slots"] for p in per.values()),
            "frames": len(frames),
            "cpu_pct": cpu,
            "cpu_pct_nodes_total": round(sum(v for k, v in cpu.items() if k in per and v is not None), 1),
        })
        res["goals"] = {
            "p99_us": GOAL_P99_US, "p99_met": slot["p99"] is not None and slot["p99"] <= GOAL_P99_US,
            "ratio": GOAL_RATIO, "ratio_met": res["ratio_p99"] is not None and res["ratio_p99"] <= GOAL_RATIO,
        }
    finally:
        stop.set()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5)
        if spy is not None:
            spy.shutdown()
        for b in ("dcs", "harness"):
            try:
                rigbus_control(rig, b, {"op": "stop"})
            except BusError:
                pass
        for b in ("dcs", "harness"):
            pid = broker_pid(rig, b)
            end = time.monotonic() + 5
            while pid and time.monotonic() < end:
                try:
                    os.kill(pid, 0)
                except OSError:
                    break
                time.sleep(0.02)
        rdir = run_dir(rig, create=False)
        if rdir.is_symlink():
            shutil.rmtree(rdir.resolve(), ignore_errors=True)
            rdir.unlink()
        shutil.rmtree(rdir, ignore_errors=True)
        shutil.rmtree(tmp, ignore_errors=True)
    res["elapsed_s"] = round(time.time() - t_begin, 1)
    if json_path is not None:
        Path(json_path).write_text(json.dumps(res, indent=1) + "\n")
    return res


def lockstep_speed(sim_s: float = 10.0, config: str | None = None, seed: int = 0) -> dict[str, Any]:
    """How much faster than real time the lockstep harness runs the configured rig.

    Returns the simulated and wall/CPU seconds, the speed-up, and the share of the time spent in
    the nodes' own ``step`` (the rest is the runtime shells, the codec and the simulated buses).
    """
    import logging

    from rig.config import load_config
    from rig.lockstep import Lockstep

    cfg = load_config(config)
    logging.getLogger("rig.runtime").setLevel(logging.ERROR)
    ls = Lockstep(cfg, seed=seed)
    spent = {n: 0.0 for n in ls.nodes}
    for n, node in ls.nodes.items():
        orig = node.step

        def timed(t, inputs, orig=orig, n=n, clock=time.perf_counter):
            t0 = clock()
            try:
                return orig(t, inputs)
            finally:
                spent[n] += clock() - t0

        node.step = timed
    ls.run_until(0.5)  # start-up: master elected, membership full
    for n in spent:
        spent[n] = 0.0
    frames = sum(b.frames for b in ls.buses.values())
    w0, c0 = time.perf_counter(), time.process_time()
    ls.run_until(0.5 + sim_s)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    frames = sum(b.frames for b in ls.buses.values()) - frames
    steps = sum(sh.counts["steps"] for sh in ls.shells.values())
    node_s = sum(spent.values())
    return {
        "nodes": len(ls.nodes), "sim_s": sim_s, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
        "x_wall": round(sim_s / wall, 2), "x_cpu": round(sim_s / cpu, 2),
        "frames_per_sim_s": round(frames / sim_s), "steps_per_sim_s": round(steps / (0.5 + sim_s)),
        "node_step_share": round(node_s / wall, 3),
        "node_step_s": {n: round(v, 3) for n, v in spent.items()},
        "x_without_node_steps": round(sim_s / max(wall - node_s, 1e-9), 2),
        "lost_slots": sum(sh.counts["lost_slots"] for sh in ls.shells.values()),
    }


def report(res: dict[str, Any]) -> str:
    """The figures as a table."""
    def f(d: dict, k: str) -> str:
        v = d.get(k)
        return "-" if v is None else f"{v:.1f}"

    lines = [f"schedule benchmark{' --quick' if res['quick'] else ''}: {res['duration_s']:g} s at a 10 ms basic cycle, "
             f"{len(res['nodes'])} node processes on the embedded bus, {res['cpus']} CPUs, Python {res['python']}", "",
             f"{'':<28}{'p50 us':>9}{'p99 us':>9}{'max us':>10}{'n':>8}"]
    for key, title in (("slot_offset_us", "slot offset (send - plan)"), ("bus_offset_us", "on the bus (start - plan)"),
                       ("bare_wakeup_us", "bare sleep loop wake-up"), ("wake_error_us", "runtime wake before spin"),
                       ("spin_us", "runtime spin")):
        d = res[key]
        lines.append(f"{title:<28}{f(d, 'p50'):>9}{f(d, 'p99'):>9}{f(d, 'max'):>10}{d['n']:>8}")
    lines.append("")
    lines.append(f"ratio slot offset / bare loop: p99 {res['ratio_p99']:.2f}, p50 "
                 f"{res['ratio_p50'] if res['ratio_p50'] is None else round(res['ratio_p50'], 2)}")
    lines.append("")
    lines.append(f"{'node':<10}{'slot p50':>9}{'p99':>8}{'max':>9}{'lost':>6}{'late':>6}{'overr':>6}"
                 f"{'REF jit p99':>12}{'TET p99':>9}{'CPU %':>7}")
    for n, p in res["nodes"].items():
        lines.append(f"{n:<10}{f(p['slot_offset_us'], 'p50'):>9}{f(p['slot_offset_us'], 'p99'):>8}"
                     f"{f(p['slot_offset_us'], 'max'):>9}{p['lost_slots']:>6}{p['late_steps']:>6}{p['overruns']:>6}"
                     f"{f(p['ref_jitter_us'], 'p99'):>12}{f(p['tet_us'], 'p99'):>9}"
                     f"{'-' if p['cpu_pct'] is None else p['cpu_pct']:>7}")
    cpu = res["cpu_pct"]
    rt = res.get("realtime") or {}
    lines.append("")
    lines.append("scheduling: " + (f"SCHED_FIFO (nodes {sorted(set(rt['nodes'].values()))}, broker {rt['broker']})"
                                   if any(rt.get("nodes", {}).values()) else "normal (no SCHED_FIFO)"))
    lines.append(f"CPU: nodes {res['cpu_pct_nodes_total']} % in total, broker {cpu.get('broker')} %, "
                 f"bare loop {cpu.get('bare_loop')} % (of one core)")
    g = res["goals"]
    lines.append(f"goals: p99 <= {g['p99_us']:.0f} us: {'met' if g['p99_met'] else 'NOT met'}; "
                 f"p99 ratio <= {g['ratio']:g}: {'met' if g['ratio_met'] else 'NOT met'}; lost slots {res['lost_slots']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rig.schedule_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="measure 10 s instead of 60 s")
    p.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    p.add_argument("--config", metavar="FILE", help="configuration whose schedule is measured")
    p.add_argument("--lockstep", type=float, metavar="SIM_S", help="instead: measure the lockstep harness's speed "
                   "over SIM_S simulated seconds of the configured rig")
    p.add_argument("--bare-loop", nargs=2, metavar=("SECONDS", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.bare_loop:
        return bare_loop(float(args.bare_loop[0]), args.bare_loop[1])
    if args.lockstep:
        r = lockstep_speed(args.lockstep, args.config)
        print(f"lockstep, {r['nodes']} nodes, {r['sim_s']:g} simulated s: {r['wall_s']} s wall ({r['x_wall']}x real "
              f"time), {r['cpu_s']} s CPU ({r['x_cpu']}x); {r['frames_per_sim_s']} frames and {r['steps_per_sim_s']} "
              f"steps per simulated second; the nodes' own steps take {r['node_step_share'] * 100:.0f} % "
              f"({r['x_without_node_steps']}x without them); lost slots {r['lost_slots']}")
        print("node step seconds: " + ", ".join(f"{n} {v}" for n, v in r["node_step_s"].items()))
        if args.json:
            Path(args.json).write_text(json.dumps(r, indent=1) + "\n")
        return 0
    from rig.errors import RigError

    try:
        res = run(args.quick, args.json, config=args.config)
    except RigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report(res))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
