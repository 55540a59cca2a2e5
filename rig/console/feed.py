"""What the console reads from the buses: the named quantities of its charts, the membership
matrix, the plant's fault status and the fault stamps, gathered into batches for the page.

:class:`Feed` opens one client per bus with acceptance filters for the frames it needs only (the
brokers drop the rest: the harness bus's raw counts never reach the console), decodes those
through the bus's DBC, and keeps the last :data:`HISTORY_S` seconds of each quantity so that a
page opened late starts with full charts. :meth:`Feed.take` hands over what came since the last
call; the server calls it at :data:`rig.console.server.BATCH_HZ`.

The quantities, their scaling (% change from the design value) and validity bits are the
profile's (:attr:`rig.profile.Profile.signals`, :attr:`rig.profile.Profile.console_panels`);
the fault stamps are :class:`rig.recorder.stamps.TestCmdStamper`'s, their intervals
:func:`rig.recorder.events.fault_intervals`, as ``rig plot`` shades them.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import can

from rig.console.cycles import CycleRow, CycleTracker

log = logging.getLogger("rig.console")

#: Seconds of each quantity kept for a page that connects.
HISTORY_S = 30.0
#: Samples of each quantity's history sent to a page that connects.
HISTORY_POINTS = 600
#: Fault stamps kept (the oldest go first), for the shaded fault intervals.
EVENTS_KEPT = 1000
#: Rows of the membership matrix kept.
CYCLES_KEPT = 100
#: Frames read from one bus in one go of the event loop.
DRAIN_MAX = 2000
#: Frames older than this when read are skipped (not decoded): the page shows the present.
STALE_S = 1.0


@dataclass(frozen=True)
class Quantity:
    """A named quantity as the feed reads it."""

    key: str
    bus: str
    message: str
    signal: str
    design: float | None  #: the design value it is scaled by (None: shown as decoded)
    validity: str | None
    choices: dict[int, str] | None  #: VAL_ names of the signal


class _Series:
    """Pending samples of one quantity and its history."""

    __slots__ = ("pending", "history")

    def __init__(self) -> None:
        self.pending: list[tuple[float, float]] = []
        self.history: collections.deque[tuple[float, float]] = collections.deque()


def quantities(cfg: Any, prof: Any, codecs: dict[str, Any]) -> dict[str, Quantity]:
    """Every named quantity of the profile whose message one of the buses carries."""
    design = prof.design_values(cfg) if prof.signals else {}
    out: dict[str, Quantity] = {}
    for key, ref in prof.signals.items():
        bus = next((b for b, c in codecs.items() if c.has(ref.message)), None)
        if bus is None:
            continue
        sig = codecs[bus].message(ref.message).get_signal_by_name(ref.signal)
        choices = {int(k): str(v) for k, v in sig.choices.items()} if sig.choices else None
        out[key] = Quantity(key, bus, ref.message, ref.signal, design.get(ref.design) if ref.design else None,
                            ref.validity, choices)
    return out


class Feed:
    """Bus clients, decoding and batching for the console (see the module docstring).

    Parameters
    ----------
    cfg : RigConfig
        The running rig's configuration.
    rig : str
        Its name.
    prof : rig.profile.Profile
        The system under test's profile.
    run_dir : Path
        The rig's run directory (the command key, to authenticate the fault stamps).
    schedule : rig.schedule.Schedule or None
        The matrix of the scheduled bus (None: no membership matrix).
    """

    def __init__(self, cfg: Any, rig: str, prof: Any, run_dir: Any, schedule: Any = None):
        from rig.dbc import Codec
        from rig.faults import catalogue_for_config
        from rig.recorder.stamps import TestCmdStamper

        self.cfg, self.rig = cfg, rig
        self.codecs = {b: Codec(cfg.bus[b].dbc_path, b) for b in cfg.bus if cfg.bus[b].dbc_path}
        self.quantities = quantities(cfg, prof, self.codecs)
        self.schedule = schedule
        self.tracker = CycleTracker(schedule) if schedule is not None else None
        self.fault_status = prof.fault_status
        self.stamper = TestCmdStamper(self.codecs, run_dir, catalogue_for_config(cfg))
        self._by_msg: dict[tuple[str, str], list[Quantity]] = {}
        for q in self.quantities.values():
            self._by_msg.setdefault((q.bus, q.message), []).append(q)
        self._series = {k: _Series() for k in self.quantities}
        self._readouts: dict[str, Any] = {}
        self._cycles: list[CycleRow] = []
        self.cycle_history: collections.deque[CycleRow] = collections.deque(maxlen=CYCLES_KEPT)
        self._events: list[Any] = []
        self.fault_mask: int | None = None
        self.active_faults: int | None = None
        self.frames = {b: 0 for b in self.codecs}
        #: frames read too late to show (see :data:`STALE_S`)
        self.skipped = 0
        self.last_frame_t: float | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._buses: dict[str, can.BusABC] = {}
        self._timing: dict[str, Any] = {}
        self._threads: list[threading.Thread] = []
        self._loop: Any = None
        self._fds: dict[str, int] = {}

    # ------------------------------------------------------------------ what to listen to
    def wanted(self, bus: str) -> dict[int, str]:
        """Frame id -> message name of the frames the feed needs from ``bus``."""
        codec = self.codecs[bus]
        names = {m for (b, m) in self._by_msg if b == bus}
        if codec.has("TEST_CMD"):
            names.add("TEST_CMD")
        if self.fault_status is not None and codec.has(self.fault_status.message):
            names.add(self.fault_status.message)
        ids = {codec.message(n).frame_id: n for n in names}
        if self.schedule is not None and bus == self.schedule.bus:
            ids[self.schedule.ref.frame_id] = "REF"
            for w in self.schedule.exclusive:
                ids.update({s.frame_id: s.name for s in w.slots})
        return ids

    def start(self, threads: bool = True) -> Feed:
        """Open the buses and read them in threads; ``threads`` false: do nothing yet, the
        buses are opened by :meth:`attach`, in the loop that reads them (so that no backlog
        gathers in between)."""
        if threads:
            self._open()
            for b in self._buses:
                self._thread(b)
        return self

    def _open(self) -> None:
        from rig.bus import open_bus

        for b in self.codecs:
            ids = self.wanted(b)
            if not ids or b in self._buses:
                continue
            filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(ids)]
            # lossy: a console that falls behind (a normal-priority process on a busy machine) loses
            # frames; it never holds the rig's bus back
            self._buses[b] = open_bus(b, self.cfg, rig=self.rig, can_filters=filters, client_name="console",
                                      lossy=True)
            self._timing[b] = self._frame_timing(b)

    def _thread(self, name: str) -> None:
        th = threading.Thread(target=self._read, args=(name,), name=f"console-{name}", daemon=True)
        th.start()
        self._threads.append(th)

    def _frame_timing(self, name: str):
        """``start_of(msg)``: when a frame of bus ``name`` started (its broker stamp is its end)."""
        from rig.bus.bits import frame_time_s

        bc = self.cfg.bus[name]
        if not getattr(bc, "bit_timing", False):
            return lambda m: m.timestamp
        rate, drate = bc.bitrate, getattr(bc, "data_bitrate", None)
        return lambda m: m.timestamp - frame_time_s(m, rate, drate)

    # ------------------------------------------------------------------ reading in an event loop
    def attach(self, loop: Any) -> None:
        """Read the buses in the asyncio ``loop`` (one thread for the server and the buses: no
        reader thread holds the interpreter lock while the machine keeps it from running). A
        bus without a ``fileno()`` gets a reader thread."""
        self._loop = loop
        self._open()
        for name, bus in self._buses.items():
            try:
                fd = bus.fileno()
            except (NotImplementedError, AttributeError, OSError):
                fd = None
            if fd is None:
                self._thread(name)
            else:
                self._fds[name] = -1
        self.check_readers()

    def check_readers(self) -> None:
        """Follow the buses' descriptors (a reconnected embedded bus has a new one); call it
        now and then from the loop."""
        loop = self._loop
        for name, old in list(self._fds.items()):
            fd = self._buses[name].fileno()
            if fd == old:
                continue
            if old >= 0:
                loop.remove_reader(old)
            if fd >= 0:
                loop.add_reader(fd, self._drain, name)
            self._fds[name] = fd

    def detach(self) -> None:
        if self._loop is not None:
            for fd in self._fds.values():
                if fd >= 0:
                    self._loop.remove_reader(fd)
        self._fds.clear()
        self._loop = None

    def _drain(self, name: str) -> None:
        """What bus ``name`` has now (a bounded number, so that the loop stays responsive)."""
        bus, start_of = self._buses[name], self._timing[name]
        scheduled = self.tracker is not None and name == self.schedule.bus
        stale = time.time() - STALE_S
        with self._lock:
            for _ in range(DRAIN_MAX):
                try:
                    m = bus.recv(0)
                except can.CanError:  # the broker restarts: check_readers follows the bus
                    self.check_readers()
                    return
                if m is None:
                    return
                if m.timestamp < stale:  # fallen behind (a busy machine): catch up, unread
                    self.skipped += 1
                elif not m.is_error_frame:
                    self.on_frame(name, m, start_of(m), scheduled)

    def stop(self) -> None:
        self.detach()
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads = []
        for bus in self._buses.values():
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - shutting down: nothing more to do with the bus
                pass
        self._buses.clear()

    def _read(self, name: str) -> None:
        bus, start_of = self._buses[name], self._timing[name]
        scheduled = self.tracker is not None and name == self.schedule.bus
        while not self._stop.is_set():
            try:
                m = bus.recv(0.1)
            except can.CanError:  # the broker restarts: the client reconnects by itself
                time.sleep(0.05)
                continue
            if m is None or m.is_error_frame:
                continue
            with self._lock:
                self.on_frame(name, m, start_of(m), scheduled)

    # ------------------------------------------------------------------ one frame (time as input)
    def on_frame(self, bus: str, msg: can.Message, t_start: float, scheduled: bool = False) -> None:
        """A frame of ``bus`` that started at ``t_start`` (call with the lock held, or alone)."""
        self.frames[bus] = self.frames.get(bus, 0) + 1
        self.last_frame_t = msg.timestamp
        if self.stamper.watches(bus, msg):
            self._events.extend(self.stamper.events(bus, msg, msg.timestamp))
            return
        if scheduled and self.tracker.watches(msg.arbitration_id) and msg.arbitration_id != self.tracker.ref_id:
            self.tracker.on_frame(msg.arbitration_id, t_start)
        d = self.codecs[bus].decode(msg)
        if d.status not in ("ok", "auth"):
            return
        if scheduled and d.frame_id == self.tracker.ref_id:
            self._on_ref(d.signals, t_start)
        fs = self.fault_status
        if fs is not None and d.name == fs.message:
            self.fault_mask = int(d.signals.get(fs.mask, 0))
            self.active_faults = int(d.signals.get(fs.active, 0))
        for q in self._by_msg.get((bus, d.name), ()):
            self._sample(q, msg.timestamp, d.signals)

    def _on_ref(self, signals: dict[str, float], t_start: float) -> None:
        row = self.tracker.on_ref(t_start, int(signals.get("CYCLE_COUNT", 0)), int(signals.get("MASTER_ID", 0)))
        if row is not None:
            self._cycles.append(row)
            self.cycle_history.append(row)

    def _sample(self, q: Quantity, t: float, signals: dict[str, float]) -> None:
        v = signals.get(q.signal)
        if v is None or (q.validity is not None and not signals.get(q.validity, 1)):
            return
        v = float(v)
        if q.choices is not None:
            self._readouts[q.key] = q.choices.get(int(v), int(v))
        if q.design is not None:
            v = (v / q.design - 1.0) * 100.0
        s = self._series[q.key]
        s.pending.append((t, v))
        s.history.append((t, v))
        while s.history and s.history[0][0] < t - HISTORY_S:
            s.history.popleft()
        if q.choices is None:
            self._readouts[q.key] = v

    # ------------------------------------------------------------------ hand-over
    def take(self, keys: set[str] | None = None) -> dict[str, Any]:
        """What came since the last call: new samples of the quantities ``keys`` (default all),
        new rows of the membership matrix, the readouts, the plant's fault status and the fault
        intervals of the last :data:`HISTORY_S` seconds."""
        now = time.time()
        with self._lock:
            series = {}
            for k, s in self._series.items():
                if s.pending and (keys is None or k in keys):
                    series[k] = [(round(t, 4), _r(v)) for t, v in s.pending]
                s.pending = []
            cycles, self._cycles = self._cycles, []
            readouts = dict(self._readouts)
            if len(self._events) > EVENTS_KEPT:
                del self._events[:-EVENTS_KEPT]
            events = list(self._events)
            mask, active = self.fault_mask, self.active_faults
        return {"t": round(now, 4), "series": series, "cycles": [c.as_json() for c in cycles],
                "readouts": readouts, "fault_mask": mask, "active_faults": active,
                "intervals": self.intervals(events, now)}

    def history(self, points: int = HISTORY_POINTS) -> dict[str, list[tuple[float, float]]]:
        """The last :data:`HISTORY_S` seconds of each quantity, at most ``points`` samples each
        (evenly thinned: a chart is a few hundred pixels wide)."""
        with self._lock:
            hist = {k: list(s.history) for k, s in self._series.items()}
        out = {}
        for k, h in hist.items():
            step = max(1, -(-len(h) // points))
            out[k] = [(round(t, 4), _r(v)) for t, v in h[::step]]
        return out

    def cycles(self) -> list[dict[str, Any]]:
        with self._lock:
            return [c.as_json() for c in self.cycle_history]

    @staticmethod
    def intervals(events: list[Any], now: float) -> list[dict[str, Any]]:
        from rig.recorder.events import fault_intervals

        out = []
        for iv in fault_intervals(events, now):
            if iv.t1 < now - HISTORY_S:
                continue
            out.append({"t0": round(iv.t0, 3), "t1": round(iv.t1, 3), "label": iv.label, "open": iv.open_end,
                        "intermittent": iv.intermittent})
        return out


def _r(v: float) -> float:
    return float(f"{v:.6g}")


__all__ = ["CYCLES_KEPT", "EVENTS_KEPT", "Feed", "HISTORY_S", "Quantity", "quantities"]
