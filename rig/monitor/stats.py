"""Bus statistics (frames, rates, periods, jitter, load per id) and the live progress line."""

from __future__ import annotations

import math
import statistics
import time
from collections import deque
from dataclasses import dataclass, field
from collections.abc import Callable, Mapping, Sequence

import can

from rig.bus.bits import frame_time_s

# --------------------------------------------------------------------------- statistics


@dataclass
class IdStats:
    """Frames of one id on one bus, over the current interval and in total."""

    bus: str
    frame_id: int
    extended: bool
    name: str = ""
    total: int = 0
    count: int = 0
    first_t: float | None = None
    last_t: float | None = None
    periods_s: list[float] = field(default_factory=list)
    last_data: bytes = b""


@dataclass
class StatsRow:
    """One line of the statistics table."""

    bus: str
    frame_id: int
    extended: bool
    name: str
    total: int
    rate_hz: float
    period_ms: float | None
    jitter_ms: float | None
    max_dev_ms: float | None
    nominal_ms: float | None


class BusStats:
    """Per-id rate and period jitter and per-bus load, refreshed per interval (canbusload, cansniffer).

    Feed frames with :meth:`add` (bus time from ``msg.timestamp``); :meth:`snapshot` closes the
    interval at ``now`` (same clock) and returns the rows and the bus loads; :meth:`render` makes
    the table.

    Parameters
    ----------
    bitrates : mapping of bus -> bit/s
    names : mapping of bus -> callable(frame id, extended) -> (message name, nominal period ms or None)
    """

    def __init__(self, bitrates: Mapping[str, float], names: Mapping[str, Callable[[int, bool], tuple[str, float | None]]] | None = None,
                 data_bitrates: Mapping[str, float] | None = None):
        self.bitrates = dict(bitrates)
        self.data_bitrates = dict(data_bitrates or {})
        self.names = dict(names or {})
        self.ids: dict[tuple[str, int, bool], IdStats] = {}
        self.busy_s: dict[str, float] = {b: 0.0 for b in self.bitrates}
        self.frames: dict[str, int] = {b: 0 for b in self.bitrates}
        self.errors: dict[str, int] = {b: 0 for b in self.bitrates}
        self.t0: float | None = None

    def add(self, bus: str, msg: can.Message) -> None:
        t = msg.timestamp or 0.0
        if self.t0 is None:
            self.t0 = t
        rate = self.bitrates.get(bus) or 500_000
        self.busy_s[bus] = self.busy_s.get(bus, 0.0) + frame_time_s(msg, rate, self.data_bitrates.get(bus))
        self.frames[bus] = self.frames.get(bus, 0) + 1
        if msg.is_error_frame:
            self.errors[bus] = self.errors.get(bus, 0) + 1
            return
        key = (bus, msg.arbitration_id, bool(msg.is_extended_id))
        st = self.ids.get(key)
        if st is None:
            name = ""
            lookup = self.names.get(bus)
            if lookup is not None:
                name = lookup(msg.arbitration_id, bool(msg.is_extended_id))[0]
            st = self.ids[key] = IdStats(bus, msg.arbitration_id, bool(msg.is_extended_id), name)
        if st.last_t is not None and t >= st.last_t:
            st.periods_s.append(t - st.last_t)
        st.last_t = t
        if st.count == 0:
            st.first_t = t
        st.total += 1
        st.count += 1
        st.last_data = bytes(msg.data or b"")

    def snapshot(self, now: float) -> tuple[list[StatsRow], dict[str, float], dict[str, float]]:
        """Close the interval ending at ``now``: rows, bus load % and frames/s per bus."""
        start = self.t0 if self.t0 is not None else now
        span = max(now - start, 1e-9)
        rows = []
        for key in sorted(self.ids):
            st = self.ids[key]
            per = st.periods_s
            mean = statistics.fmean(per) if per else None
            jit = statistics.pstdev(per) if len(per) > 1 else (0.0 if per else None)
            dev = max(abs(p - mean) for p in per) if per else None
            nominal = None
            lookup = self.names.get(st.bus)
            if lookup is not None:
                nominal = lookup(st.frame_id, st.extended)[1]
            # the rate from the frames' own spacing when there are two or more, else per interval
            if st.count >= 2 and st.last_t > st.first_t:
                rate = (st.count - 1) / (st.last_t - st.first_t)
            else:
                rate = st.count / span
            rows.append(StatsRow(st.bus, st.frame_id, st.extended, st.name, st.total, rate,
                                 mean * 1e3 if mean is not None else None,
                                 jit * 1e3 if jit is not None else None,
                                 dev * 1e3 if dev is not None else None, nominal))
            st.count = 0
            st.periods_s = []
        load = {b: 100.0 * self.busy_s.get(b, 0.0) / span for b in self.frames}
        fps = {b: self.frames.get(b, 0) / span for b in self.frames}
        for b in self.frames:
            self.busy_s[b] = 0.0
            self.frames[b] = 0
        self.t0 = now
        return rows, load, fps

    def render(self, rows: Sequence[StatsRow], load: Mapping[str, float], fps: Mapping[str, float]) -> str:
        out = []
        for bus in sorted(set(load) | {r.bus for r in rows}):
            rate = self.bitrates.get(bus, 0)
            errs = self.errors.get(bus, 0)
            out.append(f"{bus}: load {load.get(bus, 0.0):5.1f} % at {rate / 1000:g} kbit/s, "
                       f"{fps.get(bus, 0.0):7.1f} frames/s, {errs} error frames")
            out.append(f"  {'id':>8}  {'message':<16} {'total':>8} {'rate_hz':>8} {'period_ms':>9} "
                       f"{'nominal':>7} {'jitter_ms':>9} {'maxdev_ms':>9}")
            for r in rows:
                if r.bus != bus:
                    continue
                ident = f"{r.frame_id:08X}" if r.extended else f"{r.frame_id:03X}"

                def f(v, fmt):
                    return format(v, fmt) if v is not None else "-"

                out.append(f"  {ident:>8}  {r.name[:16]:<16} {r.total:>8d} {r.rate_hz:>8.1f} "
                           f"{f(r.period_ms, '9.3f'):>9} {f(r.nominal_ms, '7g'):>7} "
                           f"{f(r.jitter_ms, '9.3f'):>9} {f(r.max_dev_ms, '9.3f'):>9}")
        return "\n".join(out)


# --------------------------------------------------------------------------- progress line


class Progress:
    """A live status line on a stream (stderr): frames, rate, elapsed; at most a few updates a second.

    Parameters
    ----------
    stream : file
        Where to write (usually ``sys.stderr``); nothing is written when it is not a terminal
        unless ``force`` is set.
    label : str
        First word of the line ("recording", "replaying").
    """

    def __init__(self, stream, label: str, *, force: bool = False, interval_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic):
        self.stream = stream
        self.label = label
        self.enabled = force or bool(getattr(stream, "isatty", lambda: False)())
        self.interval_s = interval_s
        self.clock = clock
        self.t0 = clock()
        self._last = -math.inf
        self._recent: deque[tuple[float, int]] = deque(maxlen=32)

    def text(self, frames: int, extra: str = "") -> str:
        now = self.clock()
        elapsed = now - self.t0
        self._recent.append((now, frames))
        t_old, f_old = self._recent[0]
        rate = (frames - f_old) / (now - t_old) if now > t_old else 0.0
        line = f"{self.label}: {frames} frames, {rate:.0f} frames/s, {elapsed:.1f} s"
        return line + (f", {extra}" if extra else "")

    def update(self, frames: int, extra: str = "", *, final: bool = False) -> None:
        now = self.clock()
        if not self.enabled or (not final and now - self._last < self.interval_s):
            return
        self._last = now
        self.stream.write("\r\x1b[K" + self.text(frames, extra) + ("\n" if final else ""))
        self.stream.flush()
