"""The whole-rig benchmark: ``rig bench [--quick] [--json FILE] [--soak SECONDS] [--config FILE]``.

It runs the configured rig (every node in its own process, on the configured buses) the way
``rig up`` does, measures it from outside, and compares each figure with its goal. Phases:

1. **schedule check**: the bus-limited minimum basic cycle of the configured matrix
   (:meth:`rig.schedule.Schedule.min_cycle_s`: REF and the busiest cycle's frames back to back,
   worst-case stuffing; and with the layout's Tx enable intervals);
2. **lockstep**: the same nodes in one process in simulated time
   (:func:`rig.schedule_bench.lockstep_speed`), as a multiple of real time;
3. **broker**: latency and lossless throughput of the embedded bus, the quick form of
   :mod:`rig.bus.bench` (against a raw Unix-socket ping-pong measured in the same run);
4. **the rig**: ``rig up`` of the configuration, a settling time, then the measurement window
   (15 s with ``--quick``, 60 s, or ``--soak SECONDS``). Measured in the window:

   - per node, the runtime's own slot offset error (actual send time minus planned Tx trigger),
     REF jitter and step execution time (TET), from the raw samples each node writes at exit
     (``$RIG_RUNTIME_DUMP``, see :meth:`rig.runtime.RealTimeRunner.dump_samples`);
   - the wake-up error of a bare absolute-deadline loop (``due += cycle; sleep(due - now)``,
     :func:`rig.schedule_bench.bare_loop`) run in the same window at the same priority: the
     baseline, and the ratio of the p99s;
   - sensor-to-demand latency: one monitor process (``python -m rig.bench --monitor``) listens
     on both buses and takes the broker timestamps: from an ``HS_PRESS`` frame with COUNTER k on
     the harness bus to the first ``CORE_DEMAND`` on the dcs bus after the ``DAQ_GASPATH``
     whose SAMPLE_SEQ is k (:func:`latencies`);
   - plant TET and overruns, lost slots, late steps and overruns per node (counter deltas);
   - CPU of every process of the rig (supervisor, brokers, nodes), in % of one core, from
     ``/proc/PID/stat`` utime + stime over the window, and their total;
   - bus load per bus, from each broker's busy time over the window.

5. **minimum cycle**: the rig with the basic cycle lowered step by step (10, 8, 6, 5, 4 ms; the
   windows scaled in a generated configuration and DBC, :func:`write_cycle_config`), held 30 s
   each (5 s with ``--quick``); the search stops at the first cycle that loses a slot. The
   configured cycle counts as held when the measurement window of phase 4 lost none.

Goals (issue 9): slot offset p99 <= 300 us with a ratio <= 2; latency p99 <= 5 ms; the whole
rig <= 60 % of one core; lockstep >= 20x real time; 0 plant overruns in 10 min (checked only
when the window lasts at least 600 s, i.e. in a soak).

Samples a node keeps are bounded (its metrics rings hold the last 16384 samples of each kind):
when the raw samples do not reach back to the start of the window (a long soak), the figures of
the whole window are merged from the node's metrics files read every 10 s (one-minute windows):
the max is exact, the p99 is the worst window's (an upper bound of the p99 of the whole run),
the p50 the median of the windows'; ``exact`` says which applies.
"""

from __future__ import annotations

import bisect
import contextlib
import io
import json
import math
import os
import platform
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from rig.errors import BusError, ConfigError, RigError, ScheduleError, UsageError

GOAL_SLOT_P99_US = 300.0
GOAL_RATIO_P99 = 2.0
GOAL_LATENCY_P99_MS = 5.0
GOAL_CPU_PCT = 60.0
GOAL_LOCKSTEP_X = 20.0
#: The overrun goal is over this many seconds (10 min): only a soak this long checks it.
GOAL_OVERRUN_WINDOW_S = 600.0
#: Basic cycles tried by the minimum-cycle search (those below the configured one), ms.
DEFAULT_CYCLES_MS = (10, 8, 6, 5, 4)
#: Metrics files are read this often during the window (for the merged whole-window figures).
SNAPSHOT_PERIOD_S = 10.0

#: The messages of the latency measurement: (message, signal) on the harness and dcs buses.
SAMPLE_MSG, SAMPLE_COUNTER = "HS_PRESS", "COUNTER"
DAQ_MSG, DAQ_SEQ = "DAQ_GASPATH", "SAMPLE_SEQ"
DEMAND_MSG = "CORE_DEMAND"
#: A DAQ frame whose matching sample is older than this is not matched (COUNTER wraps at 256).
MAX_SAMPLE_AGE_S = 0.25

#: Keys every result carries (issue 9), each a number or a table of numbers.
REQUIRED_KEYS = ("slot_offset_us", "baseline_wake_us", "ratio_p99", "ref_jitter_us", "latency_ms", "plant_overruns",
                 "plant_tet_us", "cpu_pct", "bus_load_pct", "lockstep_x_realtime", "min_cycle_ms_bus_limit",
                 "min_cycle_ms_held")


# =========================================================================== statistics
def pct(values: Any, scale: float = 1.0) -> dict[str, Any]:
    """``{"p50", "p99", "max", "n"}`` of ``values`` times ``scale`` (None without samples).

    Examples
    --------
    >>> pct([1.0, 2.0, 3.0, 4.0, 100.0])["max"], pct([])["p99"]
    (100.0, None)
    """
    v = np.asarray(values, dtype=float).ravel() * scale
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    p50, p99 = np.percentile(v, (50, 99))
    return {"p50": _r(p50), "p99": _r(p99), "max": _r(v.max()), "n": int(v.size)}


def _r(x: Any, nd: int = 1) -> float | None:
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def merge_windows(exact: Any, covered: bool, windows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Figures of a whole measurement window from raw samples and, where those do not reach
    back to its start, window summaries.

    Parameters
    ----------
    exact : array_like
        The raw samples inside the window that are still available.
    covered : bool
        The raw samples reach back to the start of the window: their percentiles are exact.
    windows : sequence of dict
        ``{"p50", "p99", "max", "n"}`` summaries of sub-windows lying inside the window (the
        nodes' metrics files), used when ``covered`` is false.

    Returns
    -------
    dict
        ``p50``, ``p99``, ``max``, ``n`` (raw samples used) and ``exact``. Not covered: ``max``
        is the largest of all, ``p99`` the largest p99 (for a mixture of sub-windows each with at
        most 1 % of its samples above its p99, at most 1 % of all samples lie above the largest:
        an upper bound), ``p50`` the median of the p50s; ``windows`` says how many were merged.
        Not covered and no windows: the figures of the raw samples there are (the end of the
        window), ``exact`` false.
    """
    ex = pct(exact)
    ws = [w for w in windows if w and w.get("p99") is not None] if not covered else []
    if not ws:
        return {**ex, "exact": bool(covered), "windows": 0}
    if ex["n"]:
        ws = ws + [ex]
    return {"p50": _r(float(np.median([w["p50"] for w in ws]))), "p99": _r(max(w["p99"] for w in ws)),
            "max": _r(max(w["max"] for w in ws)), "n": ex["n"], "exact": False, "windows": len(ws)}


def latencies(press_t: Any, press_k: Any, gas_t: Any, gas_seq: Any, demand_t: Any,
              max_age_s: float = MAX_SAMPLE_AGE_S) -> dict[str, np.ndarray | int]:
    """Sensor-to-demand latencies from bus timestamps.

    For each DAQ frame (time ``gas_t[i]``, ``gas_seq[i]`` = the COUNTER of the sample frame it
    was computed from), the sample is the latest sample frame with that COUNTER at or before the
    DAQ frame (and at most ``max_age_s`` before it), and the demand is the first demand frame
    after the DAQ frame. The latency is demand time minus sample time.

    Returns
    -------
    dict
        ``latency_s`` and ``gas_t`` (of the matched DAQ frames), ``sample_t`` and ``demand_t``
        (the frames matched), ``matched`` and ``unmatched`` (no sample with that COUNTER, or no
        demand after it yet).

    Examples
    --------
    >>> r = latencies([0.000, 0.002], [7, 8], [0.003], [8], [0.001, 0.008])
    >>> round(float(r["latency_s"][0]), 6), r["matched"]
    (0.006, 1)
    """
    pt = np.asarray(press_t, dtype=float)
    pk = np.asarray(press_k, dtype=np.int64)
    gt = np.asarray(gas_t, dtype=float)
    gk = np.asarray(gas_seq, dtype=np.int64)
    dt = np.sort(np.asarray(demand_t, dtype=float))
    empty = np.zeros(0)
    if gt.size == 0 or pt.size == 0 or dt.size == 0:
        return {"latency_s": empty, "gas_t": empty, "sample_t": empty, "demand_t": empty, "matched": 0,
                "unmatched": int(gt.size)}
    base = min(pt.min(), gt.min())
    span = 1e6  # seconds: one counter value per 1e6 s of key space
    order = np.lexsort((pt, pk))
    pkey = pk[order] * span + (pt[order] - base)
    gkey = gk * span + (gt - base)
    idx = np.searchsorted(pkey, gkey, side="right") - 1
    ok = idx >= 0
    idx_c = np.where(ok, idx, 0)
    same = pk[order][idx_c] == gk
    ts = pt[order][idx_c]
    ok &= same & (gt - ts <= max_age_s) & (ts <= gt)
    j = np.searchsorted(dt, gt, side="right")
    ok &= j < dt.size
    jd = np.where(j < dt.size, j, 0)
    td = dt[jd]
    return {"latency_s": (td - ts)[ok], "gas_t": gt[ok], "sample_t": ts[ok], "demand_t": td[ok],
            "matched": int(ok.sum()), "unmatched": int((~ok).sum())}


def latency_floor_ms(sched: Any) -> float | None:
    """The sensor-to-demand latency the schedule alone imposes, in ms: from a sample that
    arrives just before the DAQ node's step (``step_lead_us`` before its window) to the end of
    the demand frame in the core's window (worst-case frame times). Samples are older by up
    to the plant's I/O period, and every delay of the real rig adds to it."""
    try:
        wd = sched.window_of[DAQ_MSG]
        wc = sched.window_of[DEMAND_MSG]
    except (KeyError, AttributeError):
        return None
    end = wc.offset_s
    for sl in wc.slots:
        end += sl.worst_s
        if sl.name == DEMAND_MSG:
            break
    return _r((end - (wd.offset_s - sched.step_lead_s)) * 1e3, 2)


# =========================================================================== processes
def proc_cpu_s(pid: int) -> tuple[float, int] | None:
    """``(utime + stime in seconds, start time in clock ticks)`` of ``pid`` from /proc, or None.

    The start time tells a restarted process (same pid reused) from the one measured before.
    """
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            parts = f.read().rsplit(b")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK"), int(parts[19])
    except (OSError, IndexError, ValueError):
        return None


def cpu_pct(before: dict[str, tuple[float, int] | None], after: dict[str, tuple[float, int] | None],
            elapsed_s: float) -> dict[str, float | None]:
    """CPU per process in % of one core between two :func:`proc_cpu_s` readings (None: the
    process was restarted or is gone)."""
    out: dict[str, float | None] = {}
    for k, b in before.items():
        a = after.get(k)
        if b is None or a is None or a[1] != b[1] or elapsed_s <= 0:
            out[k] = None
        else:
            out[k] = round(100.0 * (a[0] - b[0]) / elapsed_s, 1)
    return out


def machine_busy_s() -> float | None:
    """CPU seconds the whole machine has been busy (all cores: user, nice, system, irq, softirq,
    steal), from /proc/stat."""
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()
        user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in parts[1:9])
        return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def realtime_processes(exclude: set[int] = frozenset()) -> list[int]:
    """Pids of SCHED_FIFO / SCHED_RR user processes on the machine (other work that preempts
    ours; kernel threads are left out)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) in exclude:
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as f:
                parts = f.read().rsplit(b")", 1)[1].split()
            if int(parts[38]) in (1, 2) and int(d) != 2 and int(parts[1]) != 2:  # not kernel threads
                out.append(int(d))
        except (OSError, IndexError, ValueError):
            continue
    return out


def _fifo(prio: int) -> Callable[[], None] | None:
    if prio <= 0:
        return None

    def setup() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError):
            pass
    return setup


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine() -> dict[str, Any]:
    """The machine the figures were measured on."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    return {"nproc": usable, "cpus": os.cpu_count(), "arch": platform.machine(), "kernel": platform.release(),
            "python": platform.python_version(), "loadavg": _loadavg(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %z")}


# =========================================================================== progress
class Progress:
    """Status lines on stderr: a live line with a bar on a terminal, else a line now and then."""

    def __init__(self, stream=None, quiet: bool = False, prefix: str = ""):
        self.stream = stream or sys.stderr
        self.prefix = prefix
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.quiet = quiet
        self.phase = ""
        self._last = 0.0
        self._t0 = time.monotonic()

    def _w(self, text: str) -> None:
        if not self.quiet:
            self.stream.write(text)
            self.stream.flush()

    def start(self, phase: str) -> None:
        self.phase = self.prefix + phase
        phase = self.phase
        self._last = self._t0 = time.monotonic()
        self._w(f"\r\x1b[K{phase} ..." if self.tty else f"bench: {phase} ...\n")

    def update(self, what: str, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            if force or now - self._last >= 0.1:
                self._last = now
                self._w(f"\r\x1b[K{self.phase} {what}")
        elif force or now - self._last >= 30.0:
            self._last = now
            self._w(f"bench: {self.phase}: {what}\n")

    def bar(self, done_s: float, total_s: float, what: str = "") -> None:
        """A progress bar of ``done_s`` of ``total_s`` seconds, then ``what``."""
        frac = 0.0 if total_s <= 0 else min(1.0, max(0.0, done_s / total_s))
        n = int(round(20 * frac))
        self.update(f"[{'#' * n}{'-' * (20 - n)}] {done_s:5.0f}/{total_s:g} s  {what}")

    def done(self, what: str) -> None:
        self._w(f"\r\x1b[K{self.phase}: {what}\n" if self.tty else f"bench: {self.phase}: {what}\n")


# =========================================================================== configurations
def bench_run_root(cfg: Any) -> str:
    """The run root of the benchmark's rigs: the configuration's, else a private directory on
    tmpfs (/dev/shm), so that no disk stall of a log write disturbs the timing."""
    if cfg.rig.run_root or os.environ.get("RIG_RUN_ROOT"):
        return cfg.rig.run_root
    if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
        return f"/dev/shm/vce-hil-rig-bench-{os.getuid()}"
    return ""


def _raw_with_paths(cfg: Any) -> dict[str, Any]:
    from rig.processes import absolutise_paths

    raw = tomllib.loads(Path(cfg.path).read_text(encoding="utf-8"))
    return absolutise_paths(raw, Path(cfg.path).resolve().parent)


def write_config(raw: dict[str, Any], path: Path, note: str) -> Path:
    """Write a configuration table as TOML (with a header comment); return the path."""
    from rig.processes import dump_toml

    path.write_text(f"# Generated by rig bench: {note}\n\n" + dump_toml(raw), encoding="utf-8")
    return path


def base_config(cfg: Any, directory: Path) -> Path:
    """The configuration of the measured rig: the source with absolute paths and the bench's
    run root."""
    raw = _raw_with_paths(cfg)
    raw.setdefault("rig", {})["run_root"] = bench_run_root(cfg)
    return write_config(raw, directory / "bench.toml", f"{Path(cfg.path).resolve()} as measured")


def scaled_schedule(raw_sched: dict[str, Any], sched: Any, cycle_ms: float) -> dict[str, Any]:
    """The ``[schedule]`` table of ``sched`` (built from ``raw_sched``) at a basic cycle of
    ``cycle_ms``.

    Every window keeps the time its frames need (worst-case stuffing; one 8-byte frame for an
    arbitrating window; the REF frame for the free tail, where a returning master sends its
    REF); everything else (Tx enable intervals, slack, gaps, the tail) is scaled by one factor
    so that the cycle is ``cycle_ms`` long. The watch trigger keeps its margin over the REF
    window scaled the same way; ``takeover_step_us`` and ``step_lead_us`` scale with the cycle.

    Raises
    ------
    ScheduleError
        When the frames alone do not fit in ``cycle_ms`` (below the bus limit).
    """
    from rig.bus import bits

    c0_us = sched.cycle_s * 1e6
    c_us = float(cycle_ms) * 1e3
    arb_us = bits.worst_case_bits(8) / sched.bitrate * 1e6
    wins = sorted(sched.windows, key=lambda w: w.offset_s)

    def frames_us(w) -> float:
        if w.kind == "arbitrating":
            return arb_us
        return max(sum(s.worst_s for s in w.slots_in(c)) for c in range(sched.cycles)) * 1e6

    fixed = {w.index: min(frames_us(w), w.width_s * 1e6) for w in wins}
    ref_frame_us = sched.ref.worst_s * 1e6
    tail_us = c0_us - max(w.end_s for w in wins) * 1e6
    tail_fixed = min(ref_frame_us, tail_us) if len(sched.masters) > 1 else 0.0
    total_fixed = sum(fixed.values()) + tail_fixed
    g = (c_us - total_fixed) / (c0_us - total_fixed)
    if g <= 0:
        raise ScheduleError(f"schedule at {cycle_ms:g} ms: the frames alone need {total_fixed:.0f} us per cycle; "
                            f"expected a basic cycle above that (bus limit)")
    out = {k: v for k, v in raw_sched.items() if k != "windows"}
    out["basic_cycle_ms"] = float(cycle_ms)
    new: dict[int, dict[str, Any]] = {}
    t = 0.0
    prev_end = 0.0
    ref_new = 0.0
    for w in wins:
        t += g * (w.offset_s * 1e6 - prev_end)
        width = fixed[w.index] + g * (w.width_s * 1e6 - fixed[w.index])
        rw = dict(raw_sched["windows"][w.index])
        # both edges rounded to 0.1 us, so that adjacent windows still touch without overlapping
        off_r, end_r = round(t, 1), round(t + width, 1)
        rw["offset_us"] = off_r
        rw["width_us"] = round(end_r - off_r, 1)
        if w.kind != "arbitrating":
            # rounded down with 0.1 us to spare: the frames still fit after the edges' rounding
            spare = 0.1 if g < 1.0 else 0.0
            rw["tx_enable_us"] = max(0.0, math.floor((g * w.tx_enable_s * 1e6 - spare) * 10) / 10)
        new[w.index] = rw
        t += width
        prev_end = w.end_s * 1e6
        if w.kind == "reference":
            ref_new = width
    out["windows"] = [new[i] for i in sorted(new)]
    f = c_us / c0_us
    watch = float(raw_sched.get("watch_us", sched.watch_s * 1e6))
    ref_w = sched.ref_window.width_s * 1e6
    out["watch_us"] = round(ref_new + g * max(0.0, watch - ref_w), 1)
    for k in ("takeover_step_us", "step_lead_us"):
        if k in raw_sched:
            out[k] = round(float(raw_sched[k]) * f, 1)
    return out


def scaled_dbc_text(text: str, periods_ms: dict[int, int]) -> str:
    """A DBC's text with ``BA_ "GenMsgCycleTime" BO_ ID value;`` set to ``periods_ms[ID]``."""
    def sub(m: re.Match) -> str:
        fid = int(m.group(2))
        return f"{m.group(1)}{periods_ms[fid]};" if fid in periods_ms else m.group(0)

    return re.sub(r'(BA_\s+"GenMsgCycleTime"\s+BO_\s+(\d+)\s+)\d+\s*;', sub, text)


def write_cycle_config(cfg: Any, cycle_ms: float, directory: Path) -> Path:
    """Write the configuration (and the scheduled bus's DBC) of ``cfg`` at another basic cycle.

    The scheduled messages' GenMsgCycleTime become ``cycle_ms`` times their repeat factor (whole
    milliseconds, as the DBC attribute is an integer); the windows are scaled by
    :func:`scaled_schedule`. The file is loaded back with the strict loader, so a layout the
    schedule check refuses raises here.

    Raises
    ------
    ScheduleError, ConfigError
        The layout does not fit at ``cycle_ms``.
    """
    from rig.config import load_config
    from rig.schedule import build_schedule

    sched = build_schedule(cfg)
    if sched is None:
        raise ScheduleError("schedule: no scheduled bus ([schedule].bus is empty); nothing to scale")
    raw = _raw_with_paths(cfg)
    raw.setdefault("rig", {})["run_root"] = bench_run_root(cfg)
    raw["schedule"] = scaled_schedule(raw["schedule"], sched, cycle_ms)
    periods: dict[int, int] = {}
    for w in sched.windows:
        for s in w.slots:
            p = cycle_ms * s.repeat
            if abs(p - round(p)) > 1e-9:
                raise ScheduleError(f"{s.name}: {p:g} ms at a {cycle_ms:g} ms cycle; expected whole milliseconds "
                                    "(GenMsgCycleTime is an integer)")
            periods[s.frame_id] = int(round(p))
    dbc_src = Path(cfg.bus[sched.bus].dbc_path)
    tag = f"{cycle_ms:g}".replace(".", "_")
    dbc_out = directory / f"{dbc_src.stem}-{tag}ms.dbc"
    dbc_out.write_text(scaled_dbc_text(dbc_src.read_text(encoding="utf-8"), periods), encoding="utf-8")
    raw["bus"][sched.bus]["dbc"] = str(dbc_out)
    path = write_config(raw, directory / f"bench-{tag}ms.toml",
                        f"{Path(cfg.path).resolve()} at a {cycle_ms:g} ms basic cycle")
    load_config(path)
    return path


# =========================================================================== the monitor
def _bus_roles(cfg: Any) -> dict[str, dict[int, tuple[str, Any]]]:
    """``{bus: {frame_id: (kind, cantools message)}}`` of the latency measurement's messages."""
    import cantools

    want = {SAMPLE_MSG: "sample", DAQ_MSG: "daq", DEMAND_MSG: "demand"}
    roles: dict[str, dict[int, tuple[str, Any]]] = {}
    found = set()
    for b, bc in cfg.bus.items():
        db = cantools.database.load_file(str(bc.dbc_path), strict=False)
        for m in db.messages:
            if m.name in want and m.name not in found:
                roles.setdefault(b, {})[m.frame_id] = (want[m.name], m)
                found.add(m.name)
    missing = sorted(set(want) - found)
    if missing:
        raise ConfigError(f"rig bench: message(s) {', '.join(missing)} not in any bus's DBC; expected "
                          f"{SAMPLE_MSG}, {DAQ_MSG} and {DEMAND_MSG} for the latency measurement")
    return roles


def monitor(config: str, rig: str, out: str) -> int:
    """The monitor process: record the latency measurement's frames on both buses.

    One line of JSON on stdout when the buses are open (``{"ready": true}``), then one a second
    with the counts and the latency of the last seconds; on EOF of stdin the recording is
    written to ``out`` (NumPy ``.npz``: ``press_t``, ``press_k``, ``gas_t``, ``gas_seq``,
    ``demand_t``, broker timestamps in seconds) and the process exits.
    """
    from rig.bus import open_bus
    from rig.config import load_config
    from rig.processes import bus_backend

    cfg = load_config(config)
    roles = _bus_roles(cfg)
    data: dict[str, list] = {k: [] for k in ("press_t", "press_k", "gas_t", "gas_seq", "demand_t")}
    bad = {"frames": 0}
    stop = threading.Event()
    buses = {}
    try:
        for b, ids in roles.items():
            kw = {"client_name": "bench-monitor"} if bus_backend(cfg, b) == "rigbus" else {}
            buses[b] = open_bus(b, cfg, rig=rig, can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                                              for i in ids], **kw)

        def reader(bus, ids) -> None:
            append = {"sample": (data["press_t"].append, data["press_k"].append, SAMPLE_COUNTER),
                      "daq": (data["gas_t"].append, data["gas_seq"].append, DAQ_SEQ)}
            while not stop.is_set():
                try:
                    m = bus.recv(0.2)
                except Exception:  # a broker restart: the client reconnects; never fatal here
                    time.sleep(0.05)
                    continue
                if m is None or m.is_error_frame or m.is_remote_frame:
                    continue
                role = ids.get(m.arbitration_id)
                if role is None:
                    continue
                kind, msg = role
                if kind == "demand":
                    data["demand_t"].append(m.timestamp)
                    continue
                try:
                    sig = msg.decode(bytes(m.data), decode_choices=False, scaling=False)
                except Exception:  # a frame of the wrong length (a fuzzer): counted, not fatal
                    bad["frames"] += 1
                    continue
                at, ak, name = append[kind]
                ak(int(sig[name]))
                at(m.timestamp)  # the time last: a reader pairs by the shorter list

        threads = [threading.Thread(target=reader, args=(buses[b], ids), daemon=True) for b, ids in roles.items()]
        for th in threads:
            th.start()
        print(json.dumps({"ready": True, "buses": sorted(buses)}), flush=True)
        next_line = time.monotonic() + 1.0
        while True:
            r, _, _ = select.select([sys.stdin], [], [], max(0.0, next_line - time.monotonic()))
            if r and not os.read(sys.stdin.fileno(), 4096):
                break
            if time.monotonic() >= next_line:
                next_line += 1.0
                n = {k: len(v) for k, v in data.items()}
                # the last 5 s by time on every list (DAQ frames whose samples may lie before
                # the cut are left out), so that no pairing reaches outside the slices
                cut = time.time() - 5.0
                kp = bisect.bisect_left(data["press_t"], cut, 0, n["press_t"])
                k0 = bisect.bisect_left(data["gas_t"], cut + MAX_SAMPLE_AGE_S, 0, n["gas_t"])
                kd = bisect.bisect_left(data["demand_t"], cut, 0, n["demand_t"])
                lat = latencies(data["press_t"][kp:n["press_t"]], data["press_k"][kp:n["press_t"]],
                                data["gas_t"][k0:n["gas_t"]], data["gas_seq"][k0:n["gas_t"]],
                                data["demand_t"][kd:n["demand_t"]])
                print(json.dumps({"t": time.time(), **{k: n[k] for k in n}, "bad": bad["frames"],
                                  "latency_ms": pct(lat["latency_s"], 1e3)}), flush=True)
        stop.set()
        for th in threads:
            th.join(2.0)
    finally:
        stop.set()
        for b in buses.values():
            try:
                b.shutdown()
            except Exception:  # best effort at exit
                pass
    n = min(len(data["press_t"]), len(data["press_k"]))
    g = min(len(data["gas_t"]), len(data["gas_seq"]))
    tmp = out + ".tmp.npz"
    np.savez(tmp, press_t=np.array(data["press_t"][:n]), press_k=np.array(data["press_k"][:n], dtype=np.int64),
             gas_t=np.array(data["gas_t"][:g]), gas_seq=np.array(data["gas_seq"][:g], dtype=np.int64),
             demand_t=np.array(data["demand_t"]), bad=np.array([bad["frames"]]))
    os.replace(tmp, out)
    print(json.dumps({"done": True, "bad": bad["frames"]}), flush=True)
    return 0


class MonitorProcess:
    """The bench side of :func:`monitor`: start it, follow its status lines, stop it, load."""

    def __init__(self, config: Path, rig: str, directory: Path, prio: int = 0):
        self.out = directory / "monitor.npz"
        self.log = directory / "monitor.log"
        self.last: dict[str, Any] = {}
        self.ready = threading.Event()
        with open(self.log, "wb") as logf:
            self.proc = subprocess.Popen([sys.executable, "-m", "rig.bench", "--monitor", str(config), rig, str(self.out)],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=logf,
                                         preexec_fn=_fifo(prio))
        self._th = threading.Thread(target=self._follow, daemon=True)
        self._th.start()

    def _follow(self) -> None:
        for line in self.proc.stdout:
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if d.get("ready"):
                self.ready.set()
            self.last = d

    def wait_ready(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while not self.ready.wait(0.2):
            if self.proc.poll() is not None or time.monotonic() > end:
                tail = self.log.read_text(errors="replace").strip().splitlines()[-1:] if self.log.exists() else []
                raise RigError(f"rig bench: the bus monitor did not start within {timeout_s:g} s"
                               f"{': ' + tail[0] if tail else ''}")

    def stop(self, timeout_s: float = 30.0) -> dict[str, np.ndarray] | None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._th.join(2.0)
        if not self.out.exists():
            return None
        with np.load(self.out) as z:
            return {k: z[k] for k in z.files}


# =========================================================================== one rig
class RigSession:
    """One rig brought up with ``rig up`` and stopped with ``rig down`` (the CLI's own code,
    called in this process); it reads the rig's state while it runs."""

    def __init__(self, config: Path, rig: str, *, dump_dir: Path | None = None):
        from rig import paths
        from rig.config import load_config

        self.config = Path(config)
        self.cfg = load_config(self.config)
        self.rig = rig
        self.dump_dir = dump_dir
        self.run_dir = paths.run_dir(rig, self.cfg.rig.run_root, create=False)
        self.up_s: float | None = None
        self.is_up = False

    def _cli(self, argv: list[str]) -> tuple[int, str]:
        from rig.cli.main import main

        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
        if rc == 130:
            raise KeyboardInterrupt
        return rc, (out.getvalue() + err.getvalue()).strip()

    def up(self) -> None:
        t = time.monotonic()
        saved = os.environ.get("RIG_RUNTIME_DUMP")
        if self.dump_dir is not None:
            os.environ["RIG_RUNTIME_DUMP"] = str(self.dump_dir)
        else:
            os.environ.pop("RIG_RUNTIME_DUMP", None)
        try:
            rc, text = self._cli(["up", "--config", str(self.config), "--name", self.rig])
        finally:
            if saved is None:
                os.environ.pop("RIG_RUNTIME_DUMP", None)
            else:
                os.environ["RIG_RUNTIME_DUMP"] = saved
        self.up_s = round(time.monotonic() - t, 1)
        if rc != 0:
            lines = [ln for ln in text.splitlines() if ln.strip()]
            raise RigError(f"rig bench: rig up of {self.config.name} failed (exit {rc}): "
                           + " / ".join(ln.strip() for ln in lines[:4]))
        self.is_up = True

    def down(self) -> None:
        from rig.supervisor import supervisor_pid

        if supervisor_pid(self.run_dir) is None and not self.is_up:
            return
        self._cli(["down", "--name", self.rig, "--config", str(self.config)])
        self.is_up = False

    def remove(self) -> None:
        """Remove the run directory (logs and metrics) of a finished rig."""
        shutil.rmtree(self.run_dir, ignore_errors=True)

    def status(self) -> dict[str, Any]:
        from rig.supervisor import collect_status

        return collect_status(self.rig, self.run_dir)

    def pids(self, st: dict[str, Any] | None = None) -> dict[str, int]:
        st = st or self.status()
        out = {"supervisor": st["supervisor_pid"]}
        for kind in ("brokers", "nodes"):
            for n, p in st[kind].items():
                if p.get("pid"):
                    out[n] = p["pid"]
        return out

    def metrics(self, nodes: Sequence[str]) -> dict[str, dict[str, Any] | None]:
        from rig.metrics import read_metrics

        return {n: read_metrics(self.run_dir, n) for n in nodes}

    def broker_stats(self) -> dict[str, dict[str, Any] | None]:
        from rig.bus.control import rigbus_control
        from rig.processes import bus_backend

        out: dict[str, dict[str, Any] | None] = {}
        for b in self.cfg.bus:
            if bus_backend(self.cfg, b) != "rigbus":
                out[b] = None
                continue
            try:
                out[b] = rigbus_control(self.rig, b, {"op": "stats"}, run_root=self.cfg.rig.run_root)["stats"]
            except BusError:
                out[b] = None
        return out


def _scheduled(cfg: Any) -> tuple[Any, list[str]]:
    from rig.schedule import build_schedule

    sched = build_schedule(cfg)
    if sched is None:
        return None, []
    names = [n for n, nc in cfg.nodes.items() if nc.node_id and sched.bus in nc.buses and nc.autostart]
    return sched, names


def _counter(m: dict[str, Any] | None, key: str) -> int | None:
    if not m:
        return None
    v = m.get(key)
    if v is None:
        v = (m.get("counts") or {}).get(key)
    return int(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _delta(a: dict[str, Any] | None, b: dict[str, Any] | None, key: str) -> int | None:
    x, y = _counter(a, key), _counter(b, key)
    if x is None or y is None or (a or {}).get("pid") != (b or {}).get("pid"):
        return None
    return y - x


def _sum(xs) -> int | None:
    xs = list(xs)
    return None if any(x is None for x in xs) else int(sum(xs))


def _load_dump(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _window(dump: dict[str, Any] | None, key: str, t0: float, t1: float) -> tuple[np.ndarray, bool, float]:
    """Raw samples of ``key`` in [t0, t1] (scaled to microseconds), whether they reach back to
    t0, and the seconds they span."""
    if not dump or key not in dump:
        return np.zeros(0), False, 0.0
    t = np.asarray(dump[key]["t"], dtype=float)
    v = np.asarray(dump[key]["v"], dtype=float)
    sel = (t >= t0) & (t <= t1)
    covered = bool(t.size) and float(t.min()) < t0
    span = float(t[sel].max() - t[sel].min()) if sel.any() else 0.0
    return v[sel] * 1e6, covered, span


def measure_rig(config: Path, rig: str, *, measure_s: float, settle_s: float, prog: Progress,
                keep_raw: bool = False, label: str = "the rig") -> dict[str, Any]:
    """Phase 4: bring the rig up, measure it for ``measure_s`` seconds, bring it down.

    Returns the figures (see the module docstring); with ``keep_raw`` also ``raw``: the
    monitor's recording, the nodes' raw samples and the bare loop's wake-up errors.
    """
    work = Path(tempfile.mkdtemp(prefix="rigbench-"))
    dump_dir = work / "dump"
    dump_dir.mkdir()
    sess = RigSession(config, rig, dump_dir=dump_dir)
    cfg = sess.cfg
    sched, sched_nodes = _scheduled(cfg)
    nodes = [n for n, nc in cfg.nodes.items() if nc.autostart]
    plant = next((n for n in nodes if cfg.nodes[n].impl.startswith("nodes.plant")), None)
    realtime = bool(cfg.supervisor.realtime)
    node_prio = max((cfg.nodes[n].rt_priority for n in nodes), default=0) if realtime else 0
    cycle_s = sched.cycle_s if sched is not None else 0.010
    mon = None
    bare = None
    res: dict[str, Any] = {"rig": rig, "config": str(config), "measure_s": measure_s, "settle_s": settle_s}
    ok = False
    try:
        prog.start(f"{label}: rig up ({len(nodes)} nodes)")
        sess.up()
        res["up_s"] = sess.up_s
        prog.done(f"up in {sess.up_s:g} s")
        prog.start(f"{label}: monitor on both buses, settling {settle_s:g} s")
        mon = MonitorProcess(config, rig, work, prio=1 if realtime else 0)
        mon.wait_ready(60.0)
        t_set = time.monotonic()
        while time.monotonic() - t_set < settle_s:
            prog.bar(time.monotonic() - t_set, settle_s, "settling")
            time.sleep(0.2)
        prog.done("settled")

        st0 = sess.status()
        pids = sess.pids(st0)
        bare_out = work / "bare.json"
        bare = subprocess.Popen(
            [sys.executable, "-c", "import sys; from rig.schedule_bench import bare_loop; "
             f"sys.exit(bare_loop({measure_s!r}, {str(bare_out)!r}, period_s={cycle_s!r}))"],
            preexec_fn=_fifo(node_prio))
        bench_pids = {"monitor": mon.proc.pid, "bare_loop": bare.pid}
        m0 = sess.metrics(nodes)
        b0 = sess.broker_stats()
        ours = set(pids.values()) | set(bench_pids.values()) | {os.getpid()}
        foreign_rt = len(realtime_processes(ours))
        c0 = {k: proc_cpu_s(p) for k, p in {**pids, **bench_pids}.items()}
        busy0 = machine_busy_s()
        t0 = time.time()
        snapshots: list[tuple[float, dict[str, Any]]] = []
        next_snap = t0 + 60.0
        prog.start(f"{label}: measuring {measure_s:g} s")
        while True:
            now = time.time()
            if now - t0 >= measure_s:
                break
            time.sleep(min(0.5, max(0.0, t0 + measure_s - now)))
            now = time.time()
            if now >= next_snap:
                snapshots.append((now, sess.metrics(nodes)))
                next_snap = now + SNAPSHOT_PERIOD_S
            mm = sess.metrics(sched_nodes + ([plant] if plant else []))
            lost = _sum(_delta(m0.get(n), mm.get(n), "lost_slots") for n in sched_nodes)
            ov = _delta(m0.get(plant), mm.get(plant), "overruns") if plant else None
            lat = (mon.last.get("latency_ms") or {}).get("p99")
            so = max((((mm.get(n) or {}).get("slot_offset_us") or {}).get("p99") or 0.0) for n in sched_nodes) \
                if sched_nodes else None
            prog.bar(now - t0, measure_s, f"lost slots {lost}  plant overruns {ov}  slot p99 {so} us  "
                                         f"latency p99 {lat} ms")
        t1 = time.time()
        busy1 = machine_busy_s()
        c1 = {k: proc_cpu_s(p) for k, p in {**pids, **bench_pids}.items()}
        foreign_rt = max(foreign_rt, len(realtime_processes(ours)))
        m1 = sess.metrics(nodes)
        b1 = sess.broker_stats()
        st1 = sess.status()
        prog.done(f"{t1 - t0:.1f} s")
        prog.start(f"{label}: stopping")
        # down first: the nodes write their raw samples at exit, and their rings hold only the
        # last 16384 of each kind, so every second after t1 pushes samples of the window out
        sess.down()
        rec = mon.stop()
        mon = None
        try:
            bare.wait(max(30.0, 0.2 * measure_s))
        except subprocess.TimeoutExpired:
            bare.kill()
            bare.wait(5)
        prog.done("down")

        # ------------------------------------------------------------ figures
        dumps = {n: _load_dump(dump_dir / f"{n}.samples.json") for n in nodes}
        per: dict[str, Any] = {}
        slot_all, ref_all, slot_win, ref_win = [], [], [], []
        slot_cov = ref_cov = True
        for n in nodes:
            p: dict[str, Any] = {}
            keys = (("slot_offset_us", "slot_offset"), ("ref_jitter_us", "ref_jitter"), ("tet_us", "tet")) \
                if n in sched_nodes else (("tet_us", "tet"),)
            for key, attr in keys:
                vals, covered, span = _window(dumps[n], attr, t0, t1)
                wins = [s[n][key] for _, s in snapshots if s.get(n) and isinstance(s[n].get(key), dict)]
                if dumps[n] is None and isinstance((m1.get(n) or {}).get(key), dict):
                    wins.append(m1[n][key])  # no raw samples: the last metrics window
                p[key] = merge_windows(vals, covered, wins)
                p[key]["exact_s"] = round(span, 1)
                if key == "slot_offset_us":
                    slot_all.append(vals)
                    slot_win.extend(wins)
                    slot_cov &= covered
                elif key == "ref_jitter_us":
                    ref_all.append(vals)
                    ref_win.extend(wins)
                    ref_cov &= covered
            for k in ("lost_slots", "late_steps", "overruns", "guardian_refusals"):
                p[k] = _delta(m0.get(n), m1.get(n), k)
            p["restarted"] = (m0.get(n) or {}).get("pid") != (m1.get(n) or {}).get("pid")
            per[n] = p
        cpu = cpu_pct(c0, c1, t1 - t0)
        rig_cpu = {k: cpu[k] for k in pids}
        known = [v for v in rig_cpu.values() if v is not None]
        bare_err = np.asarray(json.loads(bare_out.read_text()) if bare_out.exists() else [], dtype=float) * 1e6
        slot = merge_windows(np.concatenate(slot_all) if slot_all else np.zeros(0), slot_cov and bool(slot_all),
                             slot_win)
        base = pct(bare_err)
        lat = latencies(*(rec[k] for k in ("press_t", "press_k", "gas_t", "gas_seq", "demand_t"))) if rec else None
        if lat is not None:
            sel = (lat["gas_t"] >= t0) & (lat["gas_t"] <= t1)
            lat_ms = pct(lat["latency_s"][sel], 1e3)
            lat_ms.update({"matched": int(sel.sum()), "unmatched": lat["unmatched"],
                           "bad_frames": int(rec["bad"][0]) if "bad" in rec else 0})
        else:
            lat_ms = {"p50": None, "p99": None, "max": None, "n": 0, "matched": 0, "unmatched": None}
        loads: dict[str, float | None] = {}
        for b in cfg.bus:
            x, y = b0.get(b), b1.get(b)
            if x and y and y["t"] > x["t"] and x.get("pid") == y.get("pid"):
                loads[b] = round(100.0 * (y["busy_s"] - x["busy_s"]) / (y["t"] - x["t"]), 2)
            else:
                loads[b] = None
        restarts = {n: (st1["nodes"].get(n) or {}).get("restarts", 0) - (st0["nodes"].get(n) or {}).get("restarts", 0)
                    for n in st0["nodes"]}
        plant_status0 = ((m0.get(plant) or {}).get("status") or {}) if plant else {}
        plant_status1 = ((m1.get(plant) or {}).get("status") or {}) if plant else {}
        res.update({
            "t0": t0, "t1": t1, "window_s": round(t1 - t0, 2),
            "nodes": per,
            "scheduled_nodes": sched_nodes,
            "slot_offset_us": slot,
            "baseline_wake_us": base,
            "ratio_p99": _r(slot["p99"] / base["p99"], 2) if slot["p99"] is not None and base["p99"] else None,
            "ratio_p50": _r(slot["p50"] / base["p50"], 2) if slot["p50"] is not None and base["p50"] else None,
            "ref_jitter_us": merge_windows(np.concatenate(ref_all) if ref_all else np.zeros(0),
                                           ref_cov and bool(ref_all), ref_win),
            "latency_ms": lat_ms,
            "plant": plant,
            "plant_overruns": per[plant]["overruns"] if plant else None,
            "plant_tet_us": per[plant]["tet_us"] if plant else {"p50": None, "p99": None, "max": None, "n": 0},
            "plant_lost_steps": (int(plant_status1["lost_steps"]) - int(plant_status0["lost_steps"])
                                 if "lost_steps" in plant_status0 and "lost_steps" in plant_status1 else None),
            "lost_slots": _sum(per[n]["lost_slots"] for n in sched_nodes),
            "late_steps": _sum(per[n]["late_steps"] for n in nodes),
            "cpu_pct": {**rig_cpu, "total": round(sum(known), 1) if known else None},
            "cpu_pct_bench": {k: cpu[k] for k in bench_pids},
            "cpu_pct_machine": _r(100.0 * (busy1 - busy0) / (t1 - t0)) if busy0 is not None and busy1 else None,
            "foreign_realtime_processes": foreign_rt,
            "cpu_complete": len(known) == len(rig_cpu),
            "bus_load_pct": loads,
            "restarts": {n: r for n, r in restarts.items() if r},
            "membership_full": bool(st1.get("membership_full")),
            "realtime": realtime,
            "basic_cycle_ms": round(cycle_s * 1e3, 3),
        })
        if res["cpu_pct_machine"] is not None and res["cpu_pct"]["total"] is not None:
            mine = res["cpu_pct"]["total"] + sum(v for v in res["cpu_pct_bench"].values() if v is not None)
            res["cpu_pct_others"] = _r(max(0.0, res["cpu_pct_machine"] - mine))
        else:
            res["cpu_pct_others"] = None
        if keep_raw:
            res["raw"] = {"monitor": rec, "dumps": dumps, "bare_wake_us": bare_err, "pids": {**pids, **bench_pids}}
        ok = True
        return res
    finally:
        if mon is not None:
            mon.stop(10.0)
        if bare is not None and bare.poll() is None:
            bare.kill()
            bare.wait(5)
        try:
            sess.down()
        finally:
            if ok:
                sess.remove()
            shutil.rmtree(work, ignore_errors=True)


def hold_cycle(config: Path, rig: str, *, hold_s: float, settle_s: float, prog: Progress,
               label: str) -> dict[str, Any]:
    """Phase 5, one step: bring up the rig of ``config``, count lost slots over ``hold_s``
    seconds after ``settle_s``, bring it down. Held: no lost slot, no restart, full membership."""
    sess = RigSession(config, rig)
    sched, sched_nodes = _scheduled(sess.cfg)
    out: dict[str, Any] = {"cycle_ms": round(sched.cycle_s * 1e3, 3), "hold_s": hold_s}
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
        t_set = time.monotonic()
        while time.monotonic() - t_set < settle_s:
            prog.bar(time.monotonic() - t_set, settle_s, "settling")
            time.sleep(0.2)
        m0 = sess.metrics(sched_nodes)
        st0 = sess.status()
        t0 = time.time()
        lost = 0
        while time.time() - t0 < hold_s:
            time.sleep(min(0.5, max(0.0, t0 + hold_s - time.time())))
            mm = sess.metrics(sched_nodes)
            lost = _sum(_delta(m0.get(n), mm.get(n), "lost_slots") for n in sched_nodes)
            prog.bar(time.time() - t0, hold_s, f"lost slots {lost}")
        m1 = sess.metrics(sched_nodes)
        st1 = sess.status()
        lost = _sum(_delta(m0.get(n), m1.get(n), "lost_slots") for n in sched_nodes)
        restarts = sum((st1["nodes"].get(n) or {}).get("restarts", 0) - (st0["nodes"].get(n) or {}).get("restarts", 0)
                       for n in st0["nodes"])
        p99 = [((m1.get(n) or {}).get("slot_offset_us") or {}).get("p99") for n in sched_nodes]
        out.update({
            "lost_slots": lost,
            "lost_by_node": {n: _delta(m0.get(n), m1.get(n), "lost_slots") for n in sched_nodes},
            "late_steps": _sum(_delta(m0.get(n), m1.get(n), "late_steps") for n in sched_nodes),
            "restarts": restarts,
            "membership_full": bool(st1.get("membership_full")),
            "slot_p99_us_worst_node": max((x for x in p99 if x is not None), default=None),
        })
        out["held"] = lost == 0 and restarts == 0 and out["membership_full"]
        if not out["held"]:
            why = []
            if lost is None:
                why.append("a node restarted (its counters restarted)")
            elif lost:
                why.append(f"{lost} lost slot(s)")
            if restarts:
                why.append(f"{restarts} restart(s)")
            if not out["membership_full"]:
                why.append("membership not full")
            out["reason"] = ", ".join(why)
        prog.done("held" if out["held"] else f"NOT held: {out['reason']}")
        ok = True
        return out
    finally:
        try:
            sess.down()
        finally:
            if ok:
                sess.remove()


# =========================================================================== the whole benchmark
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
    def make(cls, quick: bool = False, soak_s: float | None = None) -> "Plan":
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


def _goal(value: Any, limit: float, le: bool = True, checkable: bool = True) -> dict[str, Any]:
    if not checkable:
        return {"value": value, "goal": limit, "met": None}
    met = None if value is None else (value <= limit if le else value >= limit)
    return {"value": value, "goal": limit, "met": met}


def goals(res: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each goal of issue 9 with its value and whether it is met (None: not checked)."""
    window = res.get("window_s") or 0.0
    return {
        "slot_p99_us": _goal(res["slot_offset_us"]["p99"], GOAL_SLOT_P99_US),
        "ratio_p99": _goal(res["ratio_p99"], GOAL_RATIO_P99),
        "latency_p99_ms": _goal(res["latency_ms"]["p99"], GOAL_LATENCY_P99_MS),
        "cpu_total_pct": _goal(res["cpu_pct"].get("total"), GOAL_CPU_PCT),
        "lockstep_x_realtime": _goal(res["lockstep_x_realtime"], GOAL_LOCKSTEP_X, le=False),
        "plant_overruns_10min": _goal(res["plant_overruns"], 0, checkable=window >= GOAL_OVERRUN_WINDOW_S - 1.0),
    }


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
    sched, sched_nodes = _scheduled(src)
    if sched is None:
        raise ConfigError(f"{src.path}: [schedule].bus is empty; rig bench measures a scheduled rig")
    t_begin = time.time()
    res: dict[str, Any] = {"quick": quick, "soak": plan.soak, "plan": plan.__dict__ | {"cycles_ms": list(plan.cycles_ms)},
                           "machine": machine(), "source_config": str(Path(src.path).resolve())}
    work = Path(tempfile.mkdtemp(prefix="rigbench-cfg-"))
    tag = f"bench{os.getpid()}"
    n_phases = 5
    try:
        # 1. the schedule check
        prog.start(f"[1/{n_phases}] schedule check")
        frames_s, laid_s = sched.min_cycle_s()
        res["min_cycle_ms_bus_limit"] = _r(frames_s * 1e3, 3)
        res["min_cycle_ms_layout"] = _r(laid_s * 1e3, 3)
        res["schedule_load_pct"] = _r(sched.load() * 100, 1)
        res["latency_floor_ms"] = latency_floor_ms(sched)
        prog.done(f"bus-limited minimum basic cycle {frames_s * 1e3:.3f} ms ({laid_s * 1e3:.3f} ms with this "
                  f"layout's Tx enable intervals)")

        # 2. lockstep
        from rig.schedule_bench import lockstep_speed

        prog.start(f"[2/{n_phases}] lockstep: {plan.lockstep_sim_s:g} simulated s of the rig in one process")
        ls = lockstep_speed(plan.lockstep_sim_s, str(src.path))
        res["lockstep"] = ls
        res["lockstep_x_realtime"] = ls["x_wall"]
        prog.done(f"{ls['x_wall']}x real time ({ls['x_cpu']}x per CPU second)")

        # 3. the broker
        if plan.broker:
            from rig.bus import bench as bus_bench

            sub = Progress(prog.stream, prog.quiet, prefix=f"[3/{n_phases}] broker: ")
            b = bus_bench.run(quick=True, progress=sub)
            res["broker"] = {
                "pingpong_off_us": {k: _r(b["pingpong_off"][k + "_us"]) for k in ("p50", "p99", "max")},
                "pingpong_on_us": {k: _r(b["pingpong_on"][k + "_us"]) for k in ("p50", "p99", "max")},
                "raw_socket_us": {k: _r(b["raw"][k + "_us"]) for k in ("p50", "p99", "max")},
                "throughput_off_fps": _r(b["throughput_off"]["frames_per_s"], 0),
                "throughput_off_lossless": b["throughput_off"]["lossless"],
                "throughput_on_fps": _r(b["throughput_on"]["frames_per_s"], 0),
                "throughput_on_pct_of_capacity": _r(b["throughput_on"].get("pct_of_capacity")),
                "goals_met": b["goals"],
            }
        else:
            res["broker"] = None

        # 4. the rig
        base = base_config(src, work)
        m = measure_rig(base, f"{tag}-rig", measure_s=plan.measure_s, settle_s=plan.settle_s, prog=prog,
                        keep_raw=keep_raw, label=f"[4/{n_phases}] {'soak' if plan.soak else 'the rig'}")
        res.update(m)

        # 5. the smallest cycle held
        c0 = round(sched.cycle_s * 1e3, 6)
        results = [{"cycle_ms": c0, "hold_s": m["window_s"], "lost_slots": m["lost_slots"],
                    "restarts": sum(m["restarts"].values()), "membership_full": m["membership_full"],
                    "slot_p99_us_worst_node": max((p["slot_offset_us"]["p99"] or 0.0
                                                   for n, p in m["nodes"].items() if n in sched_nodes), default=None),
                    "held": m["lost_slots"] == 0 and not m["restarts"] and m["membership_full"],
                    "source": "the measurement window"}]
        if not results[0]["held"]:
            results[0]["reason"] = (f"{m['lost_slots']} lost slot(s)" if m["lost_slots"] else
                                    "restart or membership not full")
        held = c0 if results[0]["held"] else None
        if held is not None:
            for c in [c for c in plan.cycles_ms if c < c0 - 1e-9]:
                label = f"[5/{n_phases}] minimum cycle: {c:g} ms for {plan.hold_s:g} s"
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
        res["cycles"] = results
        res["min_cycle_ms_held"] = held
    except BaseException as exc:
        res["error"] = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        res["machine"]["loadavg_end"] = _loadavg()
        res["elapsed_s"] = round(time.time() - t_begin, 1)
        if "slot_offset_us" in res:
            res["goals"] = goals(res)
        shutil.rmtree(work, ignore_errors=True)
        if out is not None:
            out.write_text(json.dumps({k: v for k, v in res.items() if k != "raw"}, indent=1, default=_json_default)
                           + "\n")
    return res


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# =========================================================================== the report
def _f(v: Any, nd: int = 1) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _met(g: dict[str, Any]) -> str:
    return {True: "met", False: "NOT met", None: "not checked"}[g["met"]]


def report(res: dict[str, Any]) -> str:
    """The figures as a table, each goal with met / NOT met beside it."""
    mc = res["machine"]
    kind = f"soak of {res['window_s']:g} s" if res.get("soak") else ("--quick" if res.get("quick") else "full")
    g = res.get("goals") or goals(res)
    lines = [f"rig bench ({kind}): {mc['date']}, {mc['nproc']} cores ({mc['arch']}), Python {mc['python']}, "
             f"load average {' '.join(map(str, mc['loadavg'] or []))} at the start, "
             f"{' '.join(map(str, mc.get('loadavg_end') or []))} at the end; {res['elapsed_s']:g} s",
             f"rig: {len(res['nodes'])} node processes, basic cycle {res['basic_cycle_ms']:g} ms, measured "
             f"{res['window_s']:g} s after {res['settle_s']:g} s settling"
             f"{', SCHED_FIFO' if res.get('realtime') else ''}", ""]
    lines.append(f"{'figure':<36}{'p50':>9}{'p99':>9}{'max':>10}{'n':>8}   goal")
    rows = [("slot offset error, all nodes (us)", res["slot_offset_us"],
             f"p99 <= {GOAL_SLOT_P99_US:g} us: {_met(g['slot_p99_us'])}"),
            ("bare loop wake-up error (us)", res["baseline_wake_us"], ""),
            ("REF jitter (us)", res["ref_jitter_us"], ""),
            ("sensor-to-demand latency (ms)", res["latency_ms"],
             f"p99 <= {GOAL_LATENCY_P99_MS:g} ms: {_met(g['latency_p99_ms'])}"),
            ("plant TET (us)", res["plant_tet_us"], "")]
    for title, d, goal in rows:
        note = "" if d.get("exact", True) else " *"
        lines.append(f"{title:<36}{_f(d['p50']):>9}{_f(d['p99']):>9}{_f(d['max']):>10}{d['n']:>8}{note}  {goal}")
    lines.append(f"ratio slot p99 / bare loop p99: {_f(res['ratio_p99'], 2)} (p50 {_f(res.get('ratio_p50'), 2)})   "
                 f"goal <= {GOAL_RATIO_P99:g}: {_met(g['ratio_p99'])}")
    lat = res["latency_ms"]
    lines.append(f"latency: {SAMPLE_MSG} (harness) -> {DAQ_MSG} -> next {DEMAND_MSG} (dcs), broker timestamps; "
                 f"{lat.get('matched')} matched, {lat.get('unmatched')} unmatched; the schedule alone: "
                 f"{_f(res.get('latency_floor_ms'), 2)} ms for a sample just before the DAQ's step")
    partial = [res[k] for k in ("slot_offset_us", "ref_jitter_us", "plant_tet_us") if not res[k].get("exact", True)]
    if partial:
        spans = [p.get("exact_s") for p in res["nodes"].values() for p in p.values()
                 if isinstance(p, dict) and p.get("exact") is False and p.get("exact_s")]
        note = (f"* the nodes keep their last 16384 samples of each kind: raw samples of the last "
                f"{min(spans):.0f} s or more" if spans else "* not from raw samples")
        if any(p.get("windows") for p in partial):
            note += ", merged with one-minute windows of the metrics files before (max exact, p99 the worst " \
                    "window's, an upper bound; p50 the median window's)"
        lines.append(note)
    lines += ["", f"{'node':<10}{'slot p50':>9}{'p99':>8}{'max':>9}{'REF jit p99':>12}{'TET p99':>9}{'TET max':>9}"
                  f"{'lost':>6}{'late':>6}{'overr':>7}{'CPU %':>7}"]
    for n, p in res["nodes"].items():
        so = p.get("slot_offset_us") or {}
        rj = p.get("ref_jitter_us") or {}
        lines.append(f"{n:<10}{_f(so.get('p50')):>9}{_f(so.get('p99')):>8}{_f(so.get('max')):>9}"
                     f"{_f(rj.get('p99')):>12}{_f(p['tet_us']['p99']):>9}{_f(p['tet_us']['max']):>9}"
                     f"{_f(p['lost_slots']):>6}{_f(p['late_steps']):>6}{_f(p['overruns']):>7}"
                     f"{_f(res['cpu_pct'].get(n)):>7}")
    cpu = res["cpu_pct"]
    others = ", ".join(f"{k} {_f(v)}" for k, v in cpu.items() if k not in res["nodes"] and k != "total")
    lines += ["", f"CPU (% of one core): total {_f(cpu.get('total'))}   goal <= {GOAL_CPU_PCT:g}: "
                  f"{_met(g['cpu_total_pct'])}   ({others}; bench's own monitor "
                  f"{_f(res['cpu_pct_bench'].get('monitor'))}, bare loop {_f(res['cpu_pct_bench'].get('bare_loop'))})"]
    lines.append(f"machine during the window: {_f(res.get('cpu_pct_machine'))} % of one core busy in all, "
                 f"{_f(res.get('cpu_pct_others'))} % by other work ({_f(res.get('foreign_realtime_processes'))} "
                 f"other SCHED_FIFO/RR processes)")
    lines.append("bus load: " + ", ".join(f"{b} {_f(v, 2)} %" for b, v in res["bus_load_pct"].items())
                 + f" (schedule: {_f(res.get('schedule_load_pct'))} % worst case on the scheduled bus)")
    ov = g["plant_overruns_10min"]
    lines.append(f"plant: {_f(res['plant_overruns'])} overruns, {_f(res.get('plant_lost_steps'))} lost steps in "
                 f"{res['window_s']:g} s   goal 0 in 10 min: "
                 + (_met(ov) if ov["met"] is not None else "not checked (only in a soak of >= 600 s)"))
    lines.append(f"lost slots {_f(res['lost_slots'])}, late steps {_f(res['late_steps'])}, restarts "
                 f"{res['restarts'] or 'none'}")
    ls = res["lockstep"]
    lines.append(f"lockstep: {_f(res['lockstep_x_realtime'], 2)}x real time ({ls['x_cpu']}x per CPU second, "
                 f"{ls['sim_s']:g} simulated s)   goal >= {GOAL_LOCKSTEP_X:g}x: {_met(g['lockstep_x_realtime'])}")
    b = res.get("broker")
    if b:
        lines.append(f"broker: ping-pong p50 {_f(b['pingpong_off_us']['p50'])} us, p99 "
                     f"{_f(b['pingpong_off_us']['p99'])} us (bit timing off; raw socket p50 "
                     f"{_f(b['raw_socket_us']['p50'])} us), on {_f(b['pingpong_on_us']['p50'])} us; "
                     f"{_f(b['throughput_off_fps'], 0)} frames/s lossless to 3 receivers "
                     f"({_f(b['throughput_on_fps'], 0)} with bit timing)")
    lines.append(f"minimum basic cycle: bus limit {_f(res['min_cycle_ms_bus_limit'], 3)} ms (frames back to back; "
                 f"{_f(res.get('min_cycle_ms_layout'), 3)} ms with the layout's Tx enable), held without lost "
                 f"slots: {_f(res['min_cycle_ms_held'], 3) if res['min_cycle_ms_held'] is not None else 'none'}"
                 f"{' ms' if res['min_cycle_ms_held'] is not None else ''}")
    for c in res.get("cycles") or []:
        lines.append(f"  {c['cycle_ms']:g} ms: {'held' if c['held'] else 'NOT held'}"
                     + (f" for {c['hold_s']:g} s" if c.get("hold_s") else "")
                     + (f", lost slots {c['lost_slots']}" if c.get("lost_slots") is not None else "")
                     + (f", worst node slot p99 {_f(c.get('slot_p99_us_worst_node'))} us"
                        if c.get("slot_p99_us_worst_node") is not None else "")
                     + (f" ({c['reason']})" if c.get("reason") else ""))
    return "\n".join(lines)


def markdown(res: dict[str, Any]) -> str:
    """The figures as a Markdown table (figure | value | goal | met), for a README."""
    g = res.get("goals") or goals(res)
    mc = res["machine"]

    def trio(d: dict[str, Any], unit: str) -> str:
        return f"p50 {_f(d['p50'])}, p99 {_f(d['p99'])}, max {_f(d['max'])} {unit}" + ("" if d.get("exact", True) else " *")

    def met(key: str) -> str:
        return {True: "met", False: "**not met**", None: "not checked"}[g[key]["met"]]

    kind = f"soak, {res['window_s']:g} s" if res.get("soak") else ("quick" if res.get("quick") else "full")
    rows = [
        ("run", f"`rig bench{' --quick' if res.get('quick') else ''}"
                f"{' --soak ' + format(res['plan']['measure_s'], 'g') if res.get('soak') else ''}` ({kind}), "
                f"{mc['date']}, {res['elapsed_s']:g} s in all", "", ""),
        ("machine", f"{mc['nproc']} cores, {mc['arch']}, Linux {mc['kernel']}, Python {mc['python']}", "", ""),
        ("load average (1, 5, 15 min)", f"{' '.join(map(str, mc['loadavg'] or []))} at the start, "
                                        f"{' '.join(map(str, mc.get('loadavg_end') or []))} at the end", "", ""),
        ("rig", f"{len(res['nodes'])} node processes, basic cycle {res['basic_cycle_ms']:g} ms, "
                f"{'SCHED_FIFO' if res.get('realtime') else 'normal scheduling'}, measured {res['window_s']:g} s", "", ""),
        ("slot offset error, all nodes", trio(res["slot_offset_us"], "us"), f"p99 <= {GOAL_SLOT_P99_US:g} us",
         met("slot_p99_us")),
        ("bare absolute-deadline loop, wake-up error", trio(res["baseline_wake_us"], "us"), "", ""),
        ("ratio of the p99s", _f(res["ratio_p99"], 2), f"<= {GOAL_RATIO_P99:g}", met("ratio_p99")),
    ]
    for n in res.get("scheduled_nodes") or []:
        p = res["nodes"][n]
        rows.append((f"slot offset error, {n}", trio(p["slot_offset_us"], "us") + f"; lost slots {_f(p['lost_slots'])}",
                     "", ""))
    rows += [
        ("REF jitter", trio(res["ref_jitter_us"], "us"), "", ""),
        ("sensor-to-demand latency", trio(res["latency_ms"], "ms") + f" (n {res['latency_ms']['n']}; the schedule "
         f"alone {_f(res.get('latency_floor_ms'), 2)} ms)", f"p99 <= {GOAL_LATENCY_P99_MS:g} ms", met("latency_p99_ms")),
        ("plant TET", trio(res["plant_tet_us"], "us"), "", ""),
        ("plant overruns", f"{_f(res['plant_overruns'])} in {res['window_s']:g} s "
                           f"({_f(res.get('plant_lost_steps'))} lost steps)", "0 in 10 min", met("plant_overruns_10min")),
        ("lost slots / late steps", f"{_f(res['lost_slots'])} / {_f(res['late_steps'])}", "", ""),
        ("CPU, whole rig", f"{_f(res['cpu_pct'].get('total'))} % of one core", f"<= {GOAL_CPU_PCT:g} %",
         met("cpu_total_pct")),
        ("machine busy during the window", f"{_f(res.get('cpu_pct_machine'))} % of one core in all, "
                                           f"{_f(res.get('cpu_pct_others'))} % by other work "
                                           f"({_f(res.get('foreign_realtime_processes'))} other real-time processes)",
         "", ""),
        ("CPU per process", ", ".join(f"{k} {_f(v)}" for k, v in res["cpu_pct"].items() if k != "total") + " %", "", ""),
        ("bus load", ", ".join(f"{b} {_f(v, 2)} %" for b, v in res["bus_load_pct"].items()), "", ""),
    ]
    b = res.get("broker")
    if b:
        rows.append(("broker ping-pong round trip (bit timing off)",
                     f"p50 {_f(b['pingpong_off_us']['p50'])}, p99 {_f(b['pingpong_off_us']['p99'])} us "
                     f"(raw Unix socket p50 {_f(b['raw_socket_us']['p50'])} us)", "", ""))
        rows.append(("broker throughput to 3 receivers, lossless",
                     f"{_f(b['throughput_off_fps'], 0)} frames/s (bit timing on: {_f(b['throughput_on_fps'], 0)})", "", ""))
    rows += [
        ("lockstep speed", f"{_f(res['lockstep_x_realtime'], 2)}x real time ({res['lockstep']['x_cpu']}x per CPU s)",
         f">= {GOAL_LOCKSTEP_X:g}x", met("lockstep_x_realtime")),
        ("minimum basic cycle, bus limit", f"{_f(res['min_cycle_ms_bus_limit'], 3)} ms (with the layout's Tx enable "
                                           f"{_f(res.get('min_cycle_ms_layout'), 3)} ms)", "", ""),
        ("smallest cycle held without lost slots",
         (f"{_f(res['min_cycle_ms_held'], 3)} ms" if res["min_cycle_ms_held"] is not None else "none") + "; "
         + "; ".join(f"{c['cycle_ms']:g} ms {'held' if c['held'] else 'not held'}"
                     + (f" ({c['lost_slots']} lost)" if c.get("lost_slots") else "") for c in res.get("cycles") or []),
         "", ""),
    ]
    out = ["| figure | value | goal | |", "|---|---|---|---|"]
    out += [f"| {a} | {b_} | {c} | {d} |" for a, b_, c, d in rows]
    if any(not res[k].get("exact", True) for k in ("slot_offset_us", "ref_jitter_us", "plant_tet_us")):
        out.append("")
        out.append("\\* not all raw samples: the nodes keep their last 16384 samples of each kind; over the rest of "
                   "the window the figures merge one-minute windows of the metrics files (max exact, p99 the worst "
                   "window's, an upper bound)")
    return "\n".join(out)


# =========================================================================== entry
def main(argv: list[str] | None = None) -> int:
    """``python -m rig.bench --monitor CONFIG RIG OUT`` (the monitor process), or the benchmark
    with the arguments of ``rig bench``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--monitor"]:
        if len(argv) != 4:
            print("error: python -m rig.bench --monitor CONFIG RIG OUT", file=sys.stderr)
            return 2
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the bench stops it through stdin
        return monitor(argv[1], argv[2], argv[3])
    from rig.cli.main import main as cli

    return cli(["bench", *argv])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
