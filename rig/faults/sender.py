"""TEST_CMD frames onto a running rig's buses: opened buses, signing, sends in arbitrating windows.

:class:`TestCmdSender` opens each bus on first use and keeps it drained by a
:class:`BusListener` (a client of the embedded bus that stops reading is disconnected by the
broker), which also keeps the newest REF (to find the schedule's arbitrating windows) and the
plant's recent fault-status frames (the profile's :class:`rig.profile.FaultStatus`, for the
read-back of plant faults). Frames are signed with the rig's key and freshness counter.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any
from collections.abc import Mapping

from rig.errors import BusError, RigError, UsageError

#: How long to wait for a REF before sending on the scheduled bus without a window.
REF_WAIT_S = 0.25


@dataclass(frozen=True)
class StatusSample:
    """One fault-status frame of the plant: its timestamp, fault mask and active-fault count."""

    t: float
    mask: int
    active: int


class BusListener:
    """Keeps one open bus drained: the newest REF and the recent plant fault-status frames.

    It receives only REF and the status message, by acceptance filter.
    """

    def __init__(self, name: str, bus: Any, codec: Any, ref_id: int | None, status_id: int | None,
                 fault_status: Any = None):
        self.name = name
        self.bus = bus
        self.codec = codec
        self.ref_id = ref_id
        self.status_id = status_id
        self.fault_status = fault_status
        self.last_ref: Any = None
        #: The plant's status samples of the last ~20 s.
        self.status: deque[StatusSample] = deque(maxlen=400)
        self.rx_errors = 0
        self.cond = threading.Condition()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"rig-fault-rx-{name}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.bus.recv(0.1)
            except Exception:  # the bus reconnects on its own; count, wait, retry
                self.rx_errors += 1
                if self._stop.wait(0.05):
                    return
                continue
            if m is None or m.is_error_frame or m.is_remote_frame or m.is_extended_id:
                continue
            if m.arbitration_id == self.ref_id:
                with self.cond:
                    self.last_ref = m
                    self.cond.notify_all()
            elif m.arbitration_id == self.status_id:
                self._on_status(m)

    def _on_status(self, m: Any) -> None:
        fs = self.fault_status
        d = self.codec.decode(m)
        if d.name == fs.message and d.status == "ok":
            with self.cond:
                self.status.append(StatusSample(m.timestamp, int(d.signals.get(fs.mask, 0)),
                                                int(d.signals.get(fs.active, 0))))
                self.cond.notify_all()

    def wait_ref(self, max_age_s: float, wait_s: float):
        """The newest REF if younger than ``max_age_s``, else the next one within ``wait_s``."""
        deadline = time.monotonic() + wait_s
        with self.cond:
            while True:
                r = self.last_ref
                if r is not None and time.time() - r.timestamp < max_age_s:
                    return r
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def wait_status(self, after_t: float, wait_s: float) -> StatusSample | None:
        """The first status sample with a timestamp after ``after_t`` (waiting up to ``wait_s``)."""
        deadline = time.monotonic() + wait_s
        with self.cond:
            while True:
                for st in self.status:
                    if st.t > after_t:
                        return st
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def statuses_after(self, t: float) -> list[StatusSample]:
        with self.cond:
            return [st for st in self.status if st.t > t]

    def latest_status(self) -> StatusSample | None:
        with self.cond:
            return self.status[-1] if self.status else None

    def recent_status(self, wait_s: float) -> StatusSample | None:
        """The newest status sample if younger than 0.5 s, else the next one within ``wait_s``."""
        st = self.latest_status()
        if st is None or time.time() - st.t > 0.5:
            st = self.wait_status(time.time() - 0.5, wait_s)
        return st

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=1.0)
        try:
            self.bus.shutdown()
        except Exception:  # a bus that is already gone
            pass


class TestCmdSender:
    """Sends signed TEST_CMD frames on a running rig's buses.

    Parameters
    ----------
    state : rig.faults.state.RigState
    sched : rig.schedule.Schedule or None
    fault_status : rig.profile.FaultStatus or None
        The plant's fault-status message (listened to on the buses that have it).
    """

    __test__ = False  # not a pytest test class

    def __init__(self, state: Any, sched: Any, fault_status: Any = None):
        from rig.secoc import SecOC, load_or_create_key

        self.state = state
        self.cfg = state.cfg
        self.rig = state.rig
        self.run_dir = state.run_dir
        self.sched = sched
        self.fault_status = fault_status
        self._key_loader = lambda: SecOC(load_or_create_key(self.run_dir))
        self._secoc = None
        self._buses: dict[str, BusListener] = {}
        self._codecs: dict[str, Any] = {}
        self._tx_lock = threading.RLock()

    # ----------------------------------------------------------------- codecs
    def codec(self, bus: str):
        c = self._codecs.get(bus)
        if c is None:
            from rig.dbc import Codec

            bc = self.cfg.bus.get(bus)
            if bc is None or bc.dbc_path is None:
                raise UsageError(f"bus {bus!r}: not configured with a DBC in {self.cfg.path}")
            c = self._codecs[bus] = Codec(bc.dbc_path, bus)
        return c

    def has(self, bus: str, message: str) -> bool:
        """Whether ``bus``'s DBC has ``message`` (False for a bus without a DBC)."""
        try:
            return self.codec(bus).has(message)
        except RigError:
            return False

    def has_test_cmd(self, bus: str) -> bool:
        return self.has(bus, "TEST_CMD")

    def has_fault_status(self, bus: str) -> bool:
        return self.fault_status is not None and self.has(bus, self.fault_status.message)

    # ----------------------------------------------------------------- buses
    def listener(self, bus: str) -> BusListener:
        """The open bus ``bus`` and its listener (opened on first use)."""
        with self._tx_lock:
            b = self._buses.get(bus)
            if b is None:
                codec = self.codec(bus)
                ref_id = self.sched.ref.frame_id if self._scheduled(bus) else None
                status_id = codec.message(self.fault_status.message).frame_id if self.has_fault_status(bus) else None
                b = self._buses[bus] = BusListener(bus, self._open(bus), codec, ref_id, status_id, self.fault_status)
            return b

    def _scheduled(self, bus: str) -> bool:
        return self.sched is not None and bus == self.sched.bus

    def _filters(self, bus: str) -> list[dict[str, Any]]:
        codec = self.codec(bus)
        names = ((self.fault_status.message,) if self.fault_status is not None else ()) + \
            ((self.sched.ref.name,) if self._scheduled(bus) else ())
        filters = []
        for name in names:
            if codec.has(name):
                m = codec.message(name)
                filters.append({"can_id": m.frame_id, "can_mask": 0x1FFFFFFF if m.is_extended_frame else 0x7FF,
                                "extended": bool(m.is_extended_frame)})
        return filters

    def _open(self, bus: str):
        if not self.state.reachable(bus):
            raise BusError(f'bus {bus} of rig "{self.rig}" is not running (no broker or interface to attach to)')
        from rig.bus import open_bus

        filters = self._filters(bus)
        kw: dict[str, Any] = {}
        if self.state.backend(bus) == "rigbus":
            kw.update(client_name="rig-fault", ignore_rx_error_frames=True)
            if not filters:
                kw["receive"] = False
        elif not filters:  # receive nothing: an extended id no DBC of the rig uses
            filters = [{"can_id": 0x1FFFFFFF, "can_mask": 0x1FFFFFFF, "extended": True}]
        try:
            return open_bus(bus, self.cfg, rig=self.rig, can_filters=filters or None, **kw)
        except RigError:
            raise
        except Exception as exc:  # python-can raises CanError, OSError... per backend
            raise BusError(f'cannot open bus {bus} of rig "{self.rig}": {exc}') from None

    # ----------------------------------------------------------------- frames
    def _sec(self):
        if self._secoc is None:
            self._secoc = self._key_loader()
        return self._secoc

    def _encode(self, bus: str, signals: Mapping[str, int]):
        from rig import secoc

        enc = self.codec(bus).encoder("TEST_CMD")
        return enc.encode(signals, secoc=self._sec(), freshness=secoc.next_freshness(self.run_dir), timestamp=time.time())

    def send(self, bus: str, frames: list[dict[str, int]]) -> int:
        """Send TEST_CMD frames (signed now) on ``bus``; in arbitrating windows on the scheduled bus.

        Returns the number of frames sent; raises :class:`BusError` when the bus refuses them.
        """
        with self._tx_lock:
            lst = self.listener(bus)
            if self._scheduled(bus) and self.sched.arbitrating:
                return self._send_scheduled(lst, frames)
            for f in frames:
                self._send_one(lst.bus, bus, f)
            return len(frames)

    def _send_one(self, b, bus: str, signals: Mapping[str, int]) -> None:
        msg = self._encode(bus, signals)
        try:
            b.send(msg, timeout=1.0)
        except Exception as exc:  # CanOperationError while the broker is away, OSError on SocketCAN
            raise BusError(f'rig "{self.rig}": TEST_CMD not sent on {bus}: {exc}') from None

    def _send_scheduled(self, lst: BusListener, frames: list[dict[str, int]]) -> int:
        s = self.sched
        pending = list(frames)
        deadline = time.monotonic() + 1.0
        while pending:
            ref = lst.wait_ref(4 * s.cycle_s, REF_WAIT_S)
            if ref is None or time.monotonic() > deadline:
                break  # no time master: nothing to keep out of the way of
            self._send_in_windows(lst, ref, pending)
        n = len(frames) - len(pending)
        for f in pending:  # no REF on the bus: send them as they are
            self._send_one(lst.bus, s.bus, f)
        return n + len(pending)

    def _send_in_windows(self, lst: BusListener, ref: Any, pending: list[dict[str, int]]) -> None:
        """Send from ``pending`` in the arbitrating windows of the cycles after ``ref`` (up to
        three cycles, stopping after the first that took some)."""
        from rig.schedule import frame_time_s, worst_frame_s

        s = self.sched
        worst = worst_frame_s(8, False, s.bitrate)
        start = ref.timestamp - frame_time_s(ref, s.bitrate)
        k = max(0, math.floor((time.time() - start) / s.cycle_s))
        sent_here = False
        for _ in range(3):
            for w in s.arbitrating:
                t_open = start + k * s.cycle_s + w.offset_s
                t_close = start + k * s.cycle_s + w.end_s
                if time.time() + worst > t_close:
                    continue
                wait = t_open - time.time()
                if wait > 0:
                    time.sleep(wait)
                while pending and time.time() + worst <= t_close:
                    self._send_one(lst.bus, s.bus, pending.pop(0))
                    sent_here = True
                if not pending:
                    break
            if not pending or sent_here:
                break
            k += 1

    def close(self) -> None:
        for lst in self._buses.values():
            lst.close()
        self._buses.clear()


__all__ = ["BusListener", "REF_WAIT_S", "StatusSample", "TestCmdSender"]
