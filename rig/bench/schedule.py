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
  near 35 % of one core).

Goal: p99 <= 150 us and a p99 ratio <= 1.5 (:mod:`rig.bench.figures`, the schedule issue's). ``--quick`` measures 10 s instead of 60 s. A status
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.bench.figures import GOAL_RATIO_P99, GOAL_SLOT_P99_US, pct
from rig.bench.machine import bench_child, proc_cpu_s
from rig.rtprio import realtime_env
from rig.node import Node, Tx
from rig.rundir import RunDir

#: the schedule bench's goals are the rig bench's (one set of goals for every bench)
GOAL_P99_US = GOAL_SLOT_P99_US
GOAL_RATIO = GOAL_RATIO_P99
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
    from rig.runtime.osrt import take_deferred_realtime

    take_deferred_realtime()  # (its priority, passed by the bench, taken after the imports)
    set_timer_slack(1)
    Path(out).write_text(json.dumps(wake_errors(duration_s, period_s)))
    return 0


# --------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class _Setup:
    """The benchmark's rig, written and loaded: what every later phase works on."""

    rig: str
    tmp: Path
    path: Path
    cfg: Any
    sched: Any
    names: list[str]
    prios: dict[str, int]
    env: dict[str, str]
    rundir: RunDir


@dataclass
class _Procs:
    """Every process the run starts, so that the clean-up stops each of them on every path."""

    nodes: dict[str, subprocess.Popen] = field(default_factory=dict)
    bare: subprocess.Popen | None = None

    def all(self) -> list[subprocess.Popen]:
        return list(self.nodes.values()) + ([self.bare] if self.bare is not None else [])


class _Spy:
    """A receiver on the scheduled bus that keeps every frame (not error frames) in a thread."""

    def __init__(self) -> None:
        self.bus = None
        self.stop = threading.Event()
        self.frames: list = []
        self.thread: threading.Thread | None = None

    def start(self, setup: _Setup) -> None:
        from rig.bus import open_bus

        self.bus = open_bus(setup.sched.bus, setup.cfg, rig=setup.rig)
        self.thread = threading.Thread(target=self._record, daemon=True)
        self.thread.start()

    def _record(self) -> None:
        while not self.stop.is_set():
            m = self.bus.recv(0.1)
            if m is not None and not m.is_error_frame:
                self.frames.append(m)

    def finish(self) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join(2)

    def shutdown(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()


@dataclass(frozen=True)
class _Measured:
    """What the measurement window leaves for the figures."""

    t0: float
    t1: float
    pids: dict[str, int]
    cpu0: dict[str, float | None]
    cpu1: dict[str, float | None]
    before: dict[str, dict | None]
    after: dict[str, dict | None]
    frames: list


def _bench_run_dir_on_tmpfs(rig: str, cfg: Any) -> None:
    """The run directory on tmpfs, as with $XDG_RUNTIME_DIR: no disk stalls in the brokers."""
    from rig.paths import run_dir

    target = run_dir(rig, cfg.rig.run_root, create=False)
    if Path("/dev/shm").is_dir() and not target.exists():
        shm = Path(tempfile.mkdtemp(prefix="schedbench-", dir="/dev/shm"))
        target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        target.symlink_to(shm, target_is_directory=True)


def _realtime(src: Any, names: list[str]) -> dict[str, Any]:
    """Scheduling as under the supervisor: SCHED_FIFO at [nodes.*].rt_priority when
    [supervisor].realtime is on, the brokers at [supervisor].broker_rt_priority."""
    realtime = bool(getattr(src.supervisor, "realtime", False))
    prios = {n: (getattr(src.nodes[n], "rt_priority", 0) if realtime else 0) for n in names}
    return {"nodes": prios, "broker": getattr(src.supervisor, "broker_rt_priority", 0) if realtime else 0}


def _prepare(src: Any, rig: str, tmp: Path, realtime: dict[str, Any]) -> _Setup:
    """Write and load the bench configuration, place its run directory; fills ``realtime``."""
    from rig.config import load_config
    from rig.paths import run_dir
    from rig.schedule import build_schedule

    path = bench_config(src, rig, tmp)
    cfg = load_config(path)
    sched = build_schedule(cfg)
    names = [n for n in cfg.nodes]
    _bench_run_dir_on_tmpfs(rig, cfg)
    rd = run_dir(rig, cfg.rig.run_root)
    env = dict(os.environ, RIG_RUNTIME_DUMP=str(tmp), RIG_NAME=rig)
    realtime.update(_realtime(src, names))
    return _Setup(rig=rig, tmp=tmp, path=path, cfg=cfg, sched=sched, names=names, prios=realtime["nodes"],
                  env=env, rundir=RunDir(rig, rd))


def _start_nodes(setup: _Setup, procs: _Procs, prog: Any) -> None:
    """One runtime process per node; each goes into ``procs`` as soon as it is started."""
    prog.start(f"starting {len(setup.names)} node processes on the embedded bus")
    for n in setup.names:
        with open(setup.tmp / f"{n}.log", "wb") as log:
            procs.nodes[n] = subprocess.Popen(
                [sys.executable, "-m", "rig.runtime", "--config", str(setup.path), "--name", setup.rig, "--node", n],
                stdout=log, stderr=subprocess.STDOUT, env=realtime_env(setup.prios[n], setup.env),
                preexec_fn=bench_child())


def _fully_synced(setup: _Setup) -> bool:
    ms = [setup.rundir.metrics(n) for n in setup.names]
    return all(m and m.get("synced") and m.get("master") == setup.sched.masters[0]
               and all(m["membership"].get(x) for x in setup.names) for m in ms)


def _wait_for_membership(setup: _Setup, procs: _Procs, prog: Any) -> None:
    """Until every node is synced to the first master and sees all the others (at most 60 s)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if _fully_synced(setup):
            break
        dead = [n for n, p in procs.nodes.items() if p.poll() is not None]
        if dead:
            raise RuntimeError(f"node {dead[0]} exited: {(setup.tmp / f'{dead[0]}.log').read_text()[-500:]}")
        prog.update("waiting for full membership")
        time.sleep(0.2)
    else:
        raise RuntimeError("the nodes did not reach full membership in 60 s")
    prog.done("full membership")


def _raise_broker_priority(setup: _Setup, realtime: dict[str, Any]) -> None:
    """SCHED_FIFO for the scheduled bus's broker; ``realtime["broker"]`` is 0 where refused."""
    from rig.bus.control import broker_pid

    if not realtime["broker"]:
        return
    for b in (setup.sched.bus,):
        pid = broker_pid(setup.rig, b)
        if pid:
            try:
                os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(realtime["broker"]))
            except (OSError, AttributeError):
                realtime["broker"] = 0


def _bare_out(setup: _Setup) -> Path:
    return setup.tmp / "bare.json"


def _start_bare_loop(setup: _Setup, procs: _Procs, duration: float) -> None:
    procs.bare = subprocess.Popen([sys.executable, "-m", "rig.schedule_bench", "--bare-loop", str(duration),
                                   str(_bare_out(setup))], env=realtime_env(max(setup.prios.values(), default=0)),
                                  preexec_fn=bench_child())


def _measured_pids(setup: _Setup, procs: _Procs) -> dict[str, int]:
    """The processes whose CPU is measured: the nodes, the broker (if found), the bare loop."""
    from rig.bus.control import broker_pid

    pids = {n: p.pid for n, p in procs.nodes.items()}
    bp = broker_pid(setup.rig, setup.sched.bus)
    if bp:
        pids["broker"] = bp
    pids["bare_loop"] = procs.bare.pid
    return pids


def _show_progress(setup: _Setup, spy: _Spy, before: dict, t0: float, duration: float, prog: Any) -> None:
    metrics = setup.rundir.metrics
    m = metrics(setup.sched.masters[0]) or {}
    lost = sum((metrics(n) or {}).get("lost_slots", 0) - before[n]["lost_slots"] for n in setup.names)
    so = m.get("slot_offset_us", {})
    prog.update(f"{time.time() - t0:5.1f}/{duration:g} s: {len(spy.frames)} frames, lost slots {lost}, "
                f"{setup.sched.masters[0]} slot offset p99 {so.get('p99')} us")


def _measure(setup: _Setup, procs: _Procs, spy: _Spy, duration: float, prog: Any) -> _Measured:
    """Start the spy and the bare loop, measure for ``duration`` s, wait for the bare loop."""
    spy.start(setup)
    _start_bare_loop(setup, procs, duration)
    pids = _measured_pids(setup, procs)
    cpu0 = {k: _cpu_s(p) for k, p in pids.items()}
    before = {n: setup.rundir.metrics(n) for n in setup.names}
    t0 = time.time()
    prog.start(f"measuring for {duration:g} s")
    while time.time() - t0 < duration:
        time.sleep(0.5)
        _show_progress(setup, spy, before, t0, duration, prog)
    t1 = time.time()
    cpu1 = {k: _cpu_s(p) for k, p in pids.items()}
    after = {n: setup.rundir.metrics(n) for n in setup.names}
    procs.bare.wait(duration + 30)
    prog.done(f"{len(spy.frames)} frames")
    return _Measured(t0=t0, t1=t1, pids=pids, cpu0=cpu0, cpu1=cpu1, before=before, after=after, frames=spy.frames)


def _stop_nodes(procs: _Procs) -> None:
    """SIGTERM to every node (they write their samples on the way out), kill after 15 s."""
    for p in procs.nodes.values():
        p.send_signal(signal.SIGTERM)
    for p in procs.nodes.values():
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


# --------------------------------------------------------------------------- the figures

_SAMPLE_KEYS = ("slot_offset", "wake_error", "spin", "tet", "ref_jitter")
_COUNT_KEYS = ("ref_missing", "takeovers", "yields", "dual_master_refs", "late_refs", "empty_slots", "tx_errors")


def _node_samples(setup: _Setup, n: str, m: _Measured) -> dict[str, np.ndarray]:
    """A node's dumped samples inside the measurement window, in us."""
    d = json.loads((setup.tmp / f"{n}.samples.json").read_text())

    def window(key: str) -> np.ndarray:
        t = np.array(d[key]["t"])
        v = np.array(d[key]["v"])
        return v[(t >= m.t0) & (t <= m.t1)] * 1e6

    return {k: window(k) for k in _SAMPLE_KEYS}


def _cpu_pct(m: _Measured, k: str) -> float | None:
    c0, c1 = m.cpu0.get(k), m.cpu1.get(k)
    return None if c0 is None or c1 is None else round(100 * (c1 - c0) / (m.t1 - m.t0), 1)


def _node_figures(n: str, s: dict[str, np.ndarray], m: _Measured) -> dict[str, Any]:
    before, after = m.before[n], m.after[n]
    return {
        "slot_offset_us": pct(s["slot_offset"]), "ref_jitter_us": pct(s["ref_jitter"]), "tet_us": pct(s["tet"]),
        "wake_error_us": pct(s["wake_error"]), "spin_us": pct(s["spin"]),
        "lost_slots": after["lost_slots"] - before["lost_slots"],
        "late_steps": after["late_steps"] - before["late_steps"],
        "overruns": after["overruns"] - before["overruns"],
        "cpu_pct": _cpu_pct(m, n),
        "counts": {k: after["counts"].get(k, 0) - before["counts"].get(k, 0) for k in _COUNT_KEYS},
    }


def _bus_offsets(sched: Any, m: _Measured) -> list[float]:
    """On the bus: frame start against the plan of the REF that opened its cycle, in us."""
    from rig.schedule import frame_time_s

    by_id = {sl.frame_id: w for w in sched.exclusive for sl in w.slots}
    bus_off, ref_start = [], None
    for f in m.frames:
        if not m.t0 <= f.timestamp <= m.t1:
            continue
        dur = frame_time_s(f, sched.bitrate)
        if f.arbitration_id == sched.ref.frame_id:
            ref_start = f.timestamp - dur
        elif f.arbitration_id in by_id and ref_start is not None:
            w = by_id[f.arbitration_id]
            if w.slots[0].frame_id == f.arbitration_id:  # the first frame of the window
                bus_off.append((f.timestamp - dur - ref_start - w.offset_s) * 1e6)
    return bus_off


def _joined(samples: dict[str, dict[str, np.ndarray]], key: str) -> np.ndarray:
    parts = [s[key] for s in samples.values()]
    return np.concatenate(parts) if parts else np.array([])


def _ratio(a: dict, b: dict, key: str) -> float | None:
    return (a[key] / b[key]) if a[key] is not None and b[key] else None


def _figures(setup: _Setup, m: _Measured) -> dict[str, Any]:
    """Every figure of the run, in the order of the JSON (``goals`` last)."""
    samples = {n: _node_samples(setup, n, m) for n in setup.names}
    per = {n: _node_figures(n, samples[n], m) for n in setup.names}
    bare_err = np.array(json.loads(_bare_out(setup).read_text())) * 1e6
    cpu = {k: _cpu_pct(m, k) for k in m.pids}
    slot = pct(_joined(samples, "slot_offset"))
    base = pct(bare_err)
    figs = {
        "nodes": per,
        "slot_offset_us": slot,
        "bus_offset_us": pct(np.array(_bus_offsets(setup.sched, m))),
        "bare_wakeup_us": base,
        "wake_error_us": pct(_joined(samples, "wake_error")),
        "spin_us": pct(_joined(samples, "spin")),
        "ratio_p99": _ratio(slot, base, "p99"),
        "ratio_p50": _ratio(slot, base, "p50"),
        "lost_slots": sum(p["lost_slots"] for p in per.values()),
        "frames": len(m.frames),
        "cpu_pct": cpu,
        "cpu_pct_nodes_total": round(sum(v for k, v in cpu.items() if k in per and v is not None), 1),
    }
    figs["goals"] = {
        "p99_us": GOAL_P99_US, "p99_met": slot["p99"] is not None and slot["p99"] <= GOAL_P99_US,
        "ratio": GOAL_RATIO, "ratio_met": figs["ratio_p99"] is not None and figs["ratio_p99"] <= GOAL_RATIO,
    }
    return figs


# --------------------------------------------------------------------------- the clean-up


def _kill_all(procs: _Procs) -> None:
    for p in procs.all():
        if p.poll() is None:
            p.kill()
            p.wait(5)


def _stop_brokers(rig: str, buses: list[str], run_root: str) -> None:
    """Ask each bus's broker to stop and give it 5 s to go."""
    from rig.bus.control import broker_pid, rigbus_control
    from rig.errors import BusError

    for b in buses:
        try:
            rigbus_control(rig, b, {"op": "stop"}, run_root=run_root)
        except BusError:
            pass
    for b in buses:
        pid = broker_pid(rig, b, run_root)
        end = time.monotonic() + 5
        while pid and time.monotonic() < end:
            try:
                os.kill(pid, 0)
            except OSError:
                break
            time.sleep(0.02)


def _remove_dirs(rig: str, tmp: Path, run_root: str) -> None:
    from rig.paths import run_dir

    rdir = run_dir(rig, run_root, create=False)
    if rdir.is_symlink():
        shutil.rmtree(rdir.resolve(), ignore_errors=True)
        rdir.unlink()
    shutil.rmtree(rdir, ignore_errors=True)
    shutil.rmtree(tmp, ignore_errors=True)


def _clean_up(rig: str, tmp: Path, procs: _Procs, spy: _Spy, cfg: Any) -> None:
    """Every path out of :func:`run`: no process, broker or directory of the run is left."""
    spy.stop.set()
    _kill_all(procs)
    spy.shutdown()
    _stop_brokers(rig, list(cfg.bus), cfg.rig.run_root)
    _remove_dirs(rig, tmp, cfg.rig.run_root)


def run(quick: bool = False, json_path: str | os.PathLike | None = None, *, config: str | None = None,
        progress: Any = None) -> dict[str, Any]:
    """Run the benchmark; return the figures (and write them to ``json_path`` as JSON)."""
    from rig.bus.bench import Progress
    from rig.config import load_config

    prog = progress or Progress()
    duration = 10.0 if quick else 60.0
    src = load_config(config)
    rig = f"schedbench-{os.getpid()}"
    tmp = Path(tempfile.mkdtemp(prefix="schedbench-"))
    procs, spy, setup = _Procs(), _Spy(), None
    res: dict[str, Any] = {"quick": quick, "duration_s": duration, "cpus": os.cpu_count(),
                           "python": sys.version.split()[0], "realtime": {}}
    t_begin = time.time()
    try:
        setup = _prepare(src, rig, tmp, res["realtime"])
        _start_nodes(setup, procs, prog)
        _wait_for_membership(setup, procs, prog)
        _raise_broker_priority(setup, res["realtime"])
        measured = _measure(setup, procs, spy, duration, prog)
        spy.finish()
        _stop_nodes(procs)
        res.update(_figures(setup, measured))
    finally:
        # the buses and run root of the configuration run (the bench's copies the source's)
        _clean_up(rig, tmp, procs, spy, setup.cfg if setup is not None else src)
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
