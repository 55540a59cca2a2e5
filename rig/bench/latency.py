"""The sensor-to-demand latency probe: a monitor process on the buses, and the pairing.

The chain measured is the profile's :class:`rig.profile.LatencyProbe`: a sample frame on the
plant's bus (with a counter), the DAQ frame that carries that sample's sequence number, and the
first demand frame after it. With the engine's profile: ``HS_PRESS`` with COUNTER k on the
harness bus, the ``DAQ_GASPATH`` whose SAMPLE_SEQ is k and the next ``CORE_DEMAND`` on the dcs
bus. The monitor (``python -m rig.bench --monitor CONFIG RIG OUT``) takes the broker
timestamps; :func:`latencies` pairs them.
"""

from __future__ import annotations

import bisect
import json
import os
import select
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.bench.figures import NO_SAMPLES, pct, rounded
from rig.bench.machine import bench_child
from rig.rtprio import realtime_env
from rig.errors import ConfigError, RigError
from rig.profile import LatencyProbe

#: A DAQ frame whose matching sample is older than this is not matched (COUNTER wraps at 256).
MAX_SAMPLE_AGE_S = 0.25
#: The arrays of a recording (``.npz``), broker timestamps in seconds.
RECORDING_KEYS = ("sample_t", "sample_k", "daq_t", "daq_seq", "demand_t")


def latencies(sample_t: Any, sample_k: Any, daq_t: Any, daq_seq: Any, demand_t: Any,
              max_age_s: float = MAX_SAMPLE_AGE_S) -> dict[str, np.ndarray | int]:
    """Sensor-to-demand latencies from bus timestamps.

    For each DAQ frame (time ``daq_t[i]``, ``daq_seq[i]`` = the counter of the sample frame it
    was computed from), the sample is the latest sample frame with that counter at or before the
    DAQ frame (and at most ``max_age_s`` before it), and the demand is the first demand frame
    after the DAQ frame. The latency is demand time minus sample time.

    Returns
    -------
    dict
        ``latency_s`` and ``daq_t`` (of the matched DAQ frames), ``sample_t`` and ``demand_t``
        (the frames matched), ``matched`` and ``unmatched`` (no sample with that counter, or no
        demand after it yet).

    Examples
    --------
    >>> r = latencies([0.000, 0.002], [7, 8], [0.003], [8], [0.001, 0.008])
    >>> round(float(r["latency_s"][0]), 6), r["matched"]
    (0.006, 1)
    """
    pt = np.asarray(sample_t, dtype=float)
    pk = np.asarray(sample_k, dtype=np.int64)
    gt = np.asarray(daq_t, dtype=float)
    gk = np.asarray(daq_seq, dtype=np.int64)
    dt = np.sort(np.asarray(demand_t, dtype=float))
    empty = np.zeros(0)
    if gt.size == 0 or pt.size == 0 or dt.size == 0:
        return {"latency_s": empty, "daq_t": empty, "sample_t": empty, "demand_t": empty, "matched": 0,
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
    return {"latency_s": (td - ts)[ok], "daq_t": gt[ok], "sample_t": ts[ok], "demand_t": td[ok],
            "matched": int(ok.sum()), "unmatched": int((~ok).sum())}


def latency_floor_ms(sched: Any, probe: LatencyProbe | None) -> float | None:
    """The sensor-to-demand latency the schedule alone imposes, in ms: from a sample that
    arrives just before the DAQ node's step (``step_lead_us`` before its window) to the end of
    the demand frame in the core's window (worst-case frame times). Samples are older by up
    to the plant's I/O period, and every delay of the real rig adds to it."""
    if probe is None:
        return None
    try:
        wd = sched.window_of[probe.daq_message]
        wc = sched.window_of[probe.demand_message]
    except (KeyError, AttributeError):
        return None
    end = wc.offset_s
    for sl in wc.slots:
        end += sl.worst_s
        if sl.name == probe.demand_message:
            break
    return rounded((end - (wd.offset_s - sched.step_lead_s)) * 1e3, 2)


def latency_figures(rec: dict[str, np.ndarray] | None, t0: float, t1: float, chain: dict[str, str] | None
                    ) -> dict[str, Any]:
    """The latency figures (ms) of the DAQ frames in [t0, t1] of a monitor's recording, with the
    chain measured (:meth:`Chain.describe`; None: not measured)."""
    if rec is None:
        return {**NO_SAMPLES, "matched": 0, "unmatched": None, "chain": chain}
    lat = latencies(*(rec[k] for k in RECORDING_KEYS))
    sel = (lat["daq_t"] >= t0) & (lat["daq_t"] <= t1)
    out = pct(lat["latency_s"][sel], 1e3)
    out.update({"matched": int(sel.sum()), "unmatched": lat["unmatched"],
                "bad_frames": int(rec["bad"][0]) if "bad" in rec else 0, "chain": chain})
    return out


# --------------------------------------------------------------------------- the chain on the buses
@dataclass(frozen=True)
class Role:
    """What one frame of the chain is: ``kind`` (sample, daq or demand), its DBC message, and the
    signal that carries the sample's counter (None for the demand)."""

    kind: str
    message: Any
    signal: str | None


@dataclass(frozen=True)
class Chain:
    """A latency probe found in a configuration's DBCs: ``{bus: {frame_id: Role}}``."""

    probe: LatencyProbe
    roles: dict[str, dict[int, Role]]

    def bus_of(self, kind: str) -> str:
        return next(b for b, ids in self.roles.items() for r in ids.values() if r.kind == kind)

    def describe(self) -> dict[str, str]:
        """The messages measured and the buses they are on (for the report)."""
        p = self.probe
        return {"sample": p.sample_message, "sample_bus": self.bus_of("sample"), "daq": p.daq_message,
                "demand": p.demand_message, "demand_bus": self.bus_of("demand")}


def find_chain(cfg: Any, probe: LatencyProbe) -> Chain:
    """The probe's messages in the configured buses' DBCs (each on the first bus that has it).

    Raises
    ------
    ConfigError
        When a message of the probe is in no bus's DBC.
    """
    import cantools

    want = {probe.sample_message: ("sample", probe.sample_counter), probe.daq_message: ("daq", probe.daq_sequence),
            probe.demand_message: ("demand", None)}
    roles: dict[str, dict[int, Role]] = {}
    found = set()
    for b, bc in cfg.bus.items():
        db = cantools.database.load_file(str(bc.dbc_path), strict=False)
        for m in db.messages:
            if m.name in want and m.name not in found:
                kind, sig = want[m.name]
                roles.setdefault(b, {})[m.frame_id] = Role(kind, m, sig)
                found.add(m.name)
    missing = sorted(set(want) - found)
    if missing:
        raise ConfigError(f"rig bench: message(s) {', '.join(missing)} not in any bus's DBC; expected "
                          f"{probe.sample_message}, {probe.daq_message} and {probe.demand_message} for the latency "
                          "measurement")
    return Chain(probe, roles)


# --------------------------------------------------------------------------- the monitor process
@dataclass
class Recording:
    """The monitor's frames so far: sample times and counters, DAQ times and sequence numbers,
    demand times; frames that did not decode are counted."""

    sample_t: list[float] = field(default_factory=list)
    sample_k: list[int] = field(default_factory=list)
    daq_t: list[float] = field(default_factory=list)
    daq_seq: list[int] = field(default_factory=list)
    demand_t: list[float] = field(default_factory=list)
    bad_frames: int = 0

    def add(self, role: Role, msg: Any) -> None:
        """One received frame of the chain."""
        if role.kind == "demand":
            self.demand_t.append(msg.timestamp)
            return
        try:
            sig = role.message.decode(bytes(msg.data), decode_choices=False, scaling=False)
        except Exception:  # a frame of the wrong length (a fuzzer): counted, not fatal
            self.bad_frames += 1
            return
        times, values = (self.sample_t, self.sample_k) if role.kind == "sample" else (self.daq_t, self.daq_seq)
        values.append(int(sig[role.signal]))
        times.append(msg.timestamp)  # the time last: a reader pairs by the shorter list

    def status(self, now: float) -> dict[str, Any]:
        """Counts, and the latency of the last 5 s by time on every list (DAQ frames whose
        samples may lie before the cut are left out, so that no pairing reaches outside)."""
        n = {k: len(getattr(self, k)) for k in RECORDING_KEYS}
        cut = now - 5.0
        kp = bisect.bisect_left(self.sample_t, cut, 0, n["sample_t"])
        k0 = bisect.bisect_left(self.daq_t, cut + MAX_SAMPLE_AGE_S, 0, n["daq_t"])
        kd = bisect.bisect_left(self.demand_t, cut, 0, n["demand_t"])
        lat = latencies(self.sample_t[kp:n["sample_t"]], self.sample_k[kp:n["sample_t"]],
                        self.daq_t[k0:n["daq_t"]], self.daq_seq[k0:n["daq_t"]], self.demand_t[kd:n["demand_t"]])
        return {"t": now, **n, "bad": self.bad_frames, "latency_ms": pct(lat["latency_s"], 1e3)}

    def save(self, out: str) -> None:
        """Write the recording as NumPy ``.npz`` (replacing ``out`` at once)."""
        n = min(len(self.sample_t), len(self.sample_k))
        g = min(len(self.daq_t), len(self.daq_seq))
        tmp = out + ".tmp.npz"
        np.savez(tmp, sample_t=np.array(self.sample_t[:n]), sample_k=np.array(self.sample_k[:n], dtype=np.int64),
                 daq_t=np.array(self.daq_t[:g]), daq_seq=np.array(self.daq_seq[:g], dtype=np.int64),
                 demand_t=np.array(self.demand_t), bad=np.array([self.bad_frames]))
        os.replace(tmp, out)


def _read(bus: Any, ids: dict[int, Role], rec: Recording, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            m = bus.recv(0.2)
        except Exception:  # a broker restart: the client reconnects; never fatal here
            time.sleep(0.05)
            continue
        if m is None or m.is_error_frame or m.is_remote_frame:
            continue
        role = ids.get(m.arbitration_id)
        if role is not None:
            rec.add(role, m)


def _open_buses(cfg: Any, rig: str, chain: Chain) -> dict[str, Any]:
    from rig.bus import open_bus
    from rig.processes import bus_backend

    buses = {}
    try:
        for b, ids in chain.roles.items():
            kw = {"client_name": "bench-monitor"} if bus_backend(cfg, b) == "rigbus" else {}
            buses[b] = open_bus(b, cfg, rig=rig, can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                                              for i in ids], **kw)
    except BaseException:
        _close(buses)
        raise
    return buses


def _close(buses: dict[str, Any]) -> None:
    for b in buses.values():
        try:
            b.shutdown()
        except Exception:  # best effort at exit
            pass


def monitor(config: str, rig: str, out: str) -> int:
    """The monitor process: record the frames of the profile's latency probe on the buses.

    One line of JSON on stdout when the buses are open (``{"ready": true}``), then one a second
    with the counts and the latency of the last seconds; on EOF of stdin the recording is
    written to ``out`` (NumPy ``.npz``: :data:`RECORDING_KEYS` and ``bad``) and the process exits.
    """
    from rig import profile
    from rig.config import load_config
    from rig.runtime.osrt import take_deferred_realtime

    probe = profile.load().latency_probe
    if probe is None:
        print(f"error: profile {profile.load().name!r} gives no latency probe: nothing to monitor", file=sys.stderr)
        return 2
    cfg = load_config(config)
    chain = find_chain(cfg, probe)
    rec = Recording()
    stop = threading.Event()
    buses = _open_buses(cfg, rig, chain)
    take_deferred_realtime()  # (its priority, passed by the bench, taken after the start-up)
    try:
        threads = [threading.Thread(target=_read, args=(buses[b], ids, rec, stop), daemon=True)
                   for b, ids in chain.roles.items()]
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
                print(json.dumps(rec.status(time.time())), flush=True)
        stop.set()
        for th in threads:
            th.join(2.0)
    finally:
        stop.set()
        _close(buses)
    rec.save(out)
    print(json.dumps({"done": True, "bad": rec.bad_frames}), flush=True)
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
                                         env=realtime_env(prio), preexec_fn=bench_child())
        self._th = threading.Thread(target=self._follow, daemon=True)
        self._th.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def last_latency_p99_ms(self) -> float | None:
        """The p99 of the latency of the last seconds, from the latest status line."""
        return (self.last.get("latency_ms") or {}).get("p99")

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
