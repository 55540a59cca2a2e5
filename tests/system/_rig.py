"""The whole rig for system tests: bring it up, record a bus raw from the test process, take it down.

:class:`Rig` runs the shipped configuration (config/rig.toml) with ``rig up --bus rigbus`` as real
processes under the supervisor, and ``rig down`` (or SIGTERM to the supervisor when the CLI
fails) in :meth:`Rig.down`, so a test that uses it as a context manager never leaves a process
behind. :class:`Capture` is a client of one embedded bus that keeps every frame with the broker's
timestamp (the end of the frame's emulated transmission); it reconnects by itself after a
broker restart (:class:`rig.bus.rigbus.RigBus`), and its :attr:`Capture.gaps` say when.

:class:`Frames` decodes a capture through the bus's DBC, and the functions below measure what
the fault-survival tests assert: frame start times, REF cycles and master ids, membership bits,
window offsets (:func:`slot_offsets`), demand steps (:func:`demand_steps_pct`).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Iterable, Sequence

import can

from rig import paths
from rig.config import load_config
from rig.dbc import Codec
from rig.processes import absolutise_paths, dump_toml
from rig.schedule import Schedule, build_schedule, frame_time_s

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"
#: SCHED_FIFO priority of the capture thread (below every node and broker of the rig, as the
#: scenario runner's recorder), so that a loaded machine does not hold the test's reader back.
CAPTURE_RT_PRIORITY = 10
ACTUATORS = ("wf", "a8", "a125")


def rig_cli(*args: str, timeout: float = 200.0) -> subprocess.CompletedProcess:
    """``rig ARGS...`` as a process of the test (the operator's command line)."""
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout)


def shipped_config(directory: Path, **supervisor: Any) -> Path:
    """The shipped configuration with [supervisor] keys replaced (file names made absolute)."""
    data = absolutise_paths(tomllib.loads(CONFIG.read_text()), CONFIG.parent)
    data["supervisor"].update(supervisor)
    p = directory / "rig.toml"
    p.write_text(dump_toml(data))
    return p


# --------------------------------------------------------------------------- capture
class Capture:
    """Every frame of one bus, kept raw as ``(t, id, data, is_error_frame)`` by a reader thread.

    Parameters
    ----------
    cfg : RigConfig
        The running rig's configuration (``RUN_DIR/rig.toml``).
    bus : str
        The bus to record (``dcs``).
    rig : str
        The rig's name.
    """

    def __init__(self, cfg: Any, bus: str, rig: str):
        from rig.bus import open_bus

        self.bus_name = bus
        self.bitrate = float(cfg.bus[bus].bitrate)
        self.bus = open_bus(bus, cfg, rig=rig, client_name="fault-survival-capture")
        self.frames: list[tuple[float, int, bytes, bool]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"capture-{bus}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        add = self.frames.append
        recv = self.bus.recv
        while not self._stop.is_set():
            try:
                m = recv(0.05)
            except can.CanError:  # disconnected: the bus reconnects by itself
                time.sleep(0.01)
                continue
            if m is not None:
                add((m.timestamp, m.arbitration_id, bytes(m.data), bool(m.is_error_frame)))

    @property
    def gaps(self) -> list[tuple[float, float]]:
        """``(t_lost, t_restored)`` of every reconnection of this client (``time.time()``)."""
        return list(getattr(self.bus, "gaps", None) or ())

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        try:
            self.bus.shutdown()
        except Exception:  # noqa: BLE001 - shutting down: nothing more to do with the bus
            pass


@dataclass
class Decoded:
    t: float  #: broker timestamp: end of the frame on the bus
    start: float  #: start of the frame on the bus (t minus its length at the bit rate)
    name: str
    signals: dict[str, Any]
    frame_id: int


class Frames:
    """A capture decoded through the bus's DBC: ``frames.of("REF")`` in time order."""

    def __init__(self, raw: Iterable[tuple[float, int, bytes, bool]], codec: Codec, bitrate: float):
        self.by_name: dict[str, list[Decoded]] = {}
        self.errors: list[tuple[float, int]] = []
        self.other: dict[int, int] = {}  #: frames of ids the DBC does not know, by id
        self.first_other: dict[int, float] = {}
        self.last_other: dict[int, float] = {}
        self.other_busy_s: dict[int, float] = {}
        self.bad = 0
        for t, fid, data, err in raw:
            if err:
                self.errors.append((t, fid))
                continue
            msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=t)
            length = frame_time_s(msg, bitrate)
            d = codec.decode(msg)
            if d.status not in ("ok", "auth", "replay", "stale"):
                if d.name is None or d.status == "unknown":
                    self.other[fid] = self.other.get(fid, 0) + 1
                    self.first_other.setdefault(fid, t)
                    self.last_other[fid] = t
                    self.other_busy_s[fid] = self.other_busy_s.get(fid, 0.0) + length
                else:
                    self.bad += 1
                continue
            self.by_name.setdefault(d.name, []).append(Decoded(t, t - length, d.name, d.signals, fid))

    def of(self, name: str, t0: float = -math.inf, t1: float = math.inf) -> list[Decoded]:
        return [d for d in self.by_name.get(name, ()) if t0 <= d.t <= t1]


# --------------------------------------------------------------------------- the rig
class Rig:
    """The shipped rig, up on the embedded bus under this test's $RIG_NAME and $RIG_RUN_ROOT.

    Use as a context manager; ``rig down`` runs on exit whatever happened.
    """

    def __init__(self, directory: Path, **supervisor: Any):
        self.name = paths.rig_name(None)
        self.directory = directory
        # seven Python node processes on a machine shared with other work: time to come up
        supervisor.setdefault("up_timeout_s", 120.0)
        # the heartbeat is the metrics file's mtime, written by a normal-priority helper of each
        # node: on a machine loaded by other work it can be seconds late although the node runs.
        # These tests inject their own faults; a watchdog restart would only blur what they
        # measure (tests/system/test_supervisor_node_death.py covers the watchdog).
        supervisor.setdefault("watchdog_s", 10.0)
        self.config_path = shipped_config(directory, **supervisor)
        self.run_dir: Path | None = None
        self.cfg: Any = None
        self.sched: Schedule | None = None
        self.captures: list[Capture] = []
        self.up_s: float | None = None
        self._sched: tuple | None = None

    # ------------------------------------------------------------------ up / down
    def __enter__(self) -> Rig:
        t0 = time.monotonic()
        r = rig_cli("up", "--config", str(self.config_path), "--bus", "rigbus", "--name", self.name)
        self.up_s = time.monotonic() - t0
        if r.returncode != 0:
            self.down()
            raise AssertionError(f"rig up failed (exit {r.returncode}): {r.stdout}{r.stderr}")
        self.run_dir = paths.run_dir(self.name, create=False)
        self.cfg = load_config(self.run_dir / "rig.toml")
        self.sched = build_schedule(self.cfg)
        return self

    def __exit__(self, *exc: Any) -> None:
        import pickle

        for i, c in enumerate(self.captures):
            c.stop()
            # kept beside the test's files for a post-mortem: (t, id, data, is_error) per frame
            with open(self.directory / f"capture{i}-{c.bus_name}.pickle", "wb") as f:
                pickle.dump({"bus": c.bus_name, "frames": c.frames, "gaps": c.gaps}, f)
        self.captures = []
        try:
            self.down()
        finally:
            if self._sched is not None:
                try:
                    os.sched_setscheduler(0, self._sched[0], self._sched[1])
                except OSError:
                    pass
                self._sched = None

    def down(self) -> subprocess.CompletedProcess:
        """``rig down``; if the CLI fails, SIGTERM to the supervisor, so nothing is left running."""
        r = rig_cli("down", "--name", self.name, timeout=120.0)
        if r.returncode not in (0, 2) or "Traceback" in r.stderr:
            from rig.supervisor import supervisor_pid

            d = paths.run_dir(self.name, create=False)
            pid = supervisor_pid(d)
            if pid and pid > 0:
                os.kill(pid, signal.SIGTERM)
                deadline = time.monotonic() + 30
                while supervisor_pid(d) is not None and time.monotonic() < deadline:
                    time.sleep(0.1)
        return r

    # ------------------------------------------------------------------ views
    @property
    def control(self):
        from rig.supervisor import Control

        return Control.for_rig(self.name)

    def processes(self) -> dict[str, dict[str, Any]]:
        """The supervisor's process table (pid, state, restarts, last_exit, ...)."""
        return self.control.status()["processes"]

    def metrics(self, node: str) -> dict[str, Any] | None:
        assert self.run_dir is not None
        try:
            return json.loads((self.run_dir / "metrics" / f"{node}.json").read_text())
        except (OSError, ValueError):
            return None

    def capture(self, bus: str = "dcs") -> Capture:
        """Record ``bus`` from this process. The process (every thread it starts from now on: the
        reader, the bus's reconnect monitor, and the commands it runs) goes to SCHED_FIFO
        CAPTURE_RT_PRIORITY until the rig is down, as the scenario runner's recorder does: a
        receiver that falls behind holds the embedded bus back (no loss, by backpressure), and
        a normal-priority thread holding the interpreter lock would stall the reader."""
        if self._sched is None and self.cfg.supervisor.realtime:
            try:
                self._sched = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(CAPTURE_RT_PRIORITY))
            except (OSError, AttributeError):
                self._sched = None
        c = Capture(self.cfg, bus, self.name)
        self.captures.append(c)
        return c

    def frames(self, cap: Capture) -> Frames:
        return Frames(list(cap.frames), Codec(self.cfg.bus[cap.bus_name].dbc_path, cap.bus_name), cap.bitrate)

    def frame_id(self, message: str, bus: str = "dcs") -> int:
        return int(Codec(self.cfg.bus[bus].dbc_path, bus).message(message).frame_id)

    def node_id(self, node: str) -> int:
        return int(self.cfg.nodes[node].node_id)

    def scheduled(self) -> list[str]:
        assert self.sched is not None
        return self.sched.owners()

    def full_membership(self) -> int:
        bits = 0
        for n in self.scheduled():
            bits |= 1 << self.node_id(n)
        return bits

    def wait_for(self, pred, timeout_s: float, what: str, period_s: float = 0.2) -> Any:
        """Poll ``pred()`` until it returns something true; fail the test after ``timeout_s``."""
        return wait_for(pred, timeout_s, what, period_s)


def wait_for(pred, timeout_s: float, what: str, period_s: float = 0.2, detail=None) -> Any:
    """Poll ``pred()`` until it returns something true (returned); fail after ``timeout_s``
    saying what was awaited, and ``detail()`` if given."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            more = f" ({detail()})" if detail is not None else ""
            raise AssertionError(f"{what}: not seen within {timeout_s:g} s{more}")
        time.sleep(period_s)


# --------------------------------------------------------------------------- measures
def bus_seen(cap: Capture, fid: int, after_t: float, pred=None) -> bool:
    """Has ``cap`` seen a frame with id ``fid`` (and raw data matching ``pred``) after ``after_t``?"""
    for t, i, data, err in reversed(cap.frames):
        if t <= after_t:
            return False
        if i == fid and not err and (pred is None or pred(data)):
            return True
    return False


def pct(values: Sequence[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


@dataclass
class SlotCheck:
    """Window check of the exclusive frames of the cycles opened by REFs in [t0, t1]."""

    frames: int = 0
    cycles: int = 0  #: cycles checked (opened by an on-time REF)
    disturbed: int = 0  #: cycles left out: their REF itself came late (the machine stalled)
    outside: list[tuple[str, float, float]] = field(default_factory=list)  #: (message, offset_us, length_us)
    #: by owner: start of the first frame of its window in each cycle minus the window's offset
    offset_err_us: dict[str, list[float]] = field(default_factory=dict)

    def all_errors(self, exclude: Sequence[str] = ()) -> list[float]:
        return [e for o, v in self.offset_err_us.items() if o not in exclude for e in v]


def slot_offsets(fr: Frames, sched: Schedule, t0: float, t1: float, exclude: Sequence[str] = (),
                 on_time_s: float = 500e-6) -> SlotCheck:
    """Each exclusive frame's start against the REF that opened its cycle.

    A frame belongs to the cycle of the last REF that started before it (a REF's start is its
    broker timestamp minus its length). Its offset is ``frame start - REF start``; it must lie
    in its window (:meth:`rig.schedule.Window.contains`). The offset error of a window in a
    cycle is its first frame's offset minus the window's offset: how long after its Tx trigger
    the slot started on the bus.

    Only cycles whose REF came on time are checked: REF within ``on_time_s`` of one basic cycle
    after the previous REF, from the same master, GAP 0. REF has the lowest identifier, so a
    frame of another node delays it by one frame at most; a REF much later than that means the
    time master itself (or the bus's broker) did not run, and nobody's slot timing says anything
    about the bus in that cycle.
    """
    import bisect

    refs = fr.of("REF", t0, t1)
    starts = [r.start for r in refs]
    ok = [k > 0 and abs(refs[k].start - refs[k - 1].start - sched.cycle_s) <= on_time_s and not refs[k].signals["GAP"]
          and refs[k].signals["MASTER_ID"] == refs[k - 1].signals["MASTER_ID"] for k in range(len(refs))]
    out = SlotCheck(cycles=sum(ok), disturbed=len(refs) - sum(ok))
    for w in sched.exclusive:
        if w.owner in exclude:
            continue
        first: dict[int, float] = {}
        frames = sorted((d for s in w.slots for d in fr.of(s.name, t0, t1 + sched.cycle_s)), key=lambda d: d.t)
        for d in frames:
            name = d.name
            k = bisect.bisect_right(starts, d.start) - 1
            if k < 0 or not ok[k]:
                continue
            off = d.start - starts[k]
            if off > sched.cycle_s:  # no REF for a whole cycle: not in a cycle of this window
                continue
            out.frames += 1
            if not w.contains(off, d.t - d.start, tol_s=2e-6):
                out.outside.append((name, round(off * 1e6, 1), round((d.t - d.start) * 1e6, 1)))
            first[k] = min(first.get(k, math.inf), off)
        out.offset_err_us.setdefault(w.owner, []).extend((v - w.offset_s) * 1e6 for v in first.values())
    return out


def bus_delays_us(fr: Frames, sched: Schedule, dump: dict, owner: str, t0: float, t1: float) -> list[float]:
    """How long ``owner``'s slots took from its runtime's send to their start on the bus, us.

    ``dump`` is the node's raw samples (``$RIG_RUNTIME_DUMP``, written when the node stops):
    ``slot_offset`` holds, per slot sent, the send time and its offset from the planned trigger.
    Each send in [t0, t1] is matched to the first frame of the owner's window that started after
    it, within the window (a REF the node sent as time master matches nothing: left out).
    """
    import bisect

    out: list[float] = []
    sample = (dump or {}).get("slot_offset") or {}
    for w in sched.windows_of_node(owner):
        frames = sorted((d for sl in w.slots for d in fr.of(sl.name)), key=lambda d: d.start)
        starts = [d.start for d in frames]
        for t_send, off in zip(sample.get("t", ()), sample.get("v", ())):
            if not t0 <= t_send <= t1:
                continue
            planned = t_send - off
            k = bisect.bisect_left(starts, t_send - 50e-6)
            if k < len(starts) and 0.0 <= starts[k] - planned <= w.width_s:
                out.append((starts[k] - t_send) * 1e6)
    return out


def demand_steps_pct(demands: Sequence[Decoded], design: dict[str, float]) -> list[float]:
    """Largest change of any demand (% of its design value) between successive CORE_DEMAND frames."""
    out = []
    for a, b in zip(demands, demands[1:]):
        out.append(max(abs(b.signals[f"{x.upper()}_DEMAND"] - a.signals[f"{x.upper()}_DEMAND"]) / design[x] * 100.0
                       for x in ACTUATORS))
    return out


def design_values(cfg: Any) -> dict[str, float]:
    e = cfg.plant.engine
    return {"wf": e.wf_design_kg_s, "a8": e.a8_design_m2, "a125": e.a125_design_m2, "pi_t": e.pi_t_design,
            "nh": e.nh_design_pct}


def mode_code(cfg: Any, message: str, name: str) -> int:
    """A VAL_ code of ``message``.MODE (or HEALTH) by name, from the DBC."""
    codec = Codec(cfg.bus["dcs"].dbc_path, "dcs")
    for sig in ("MODE", "HEALTH"):
        try:
            choices = codec.message(message).get_signal_by_name(sig).choices or {}
        except KeyError:
            continue
        for k, v in choices.items():
            if str(v) == name:
                return int(k)
    raise KeyError(f"{message}: no code {name!r}")
