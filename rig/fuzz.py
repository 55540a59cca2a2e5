"""Seeded bad-input frames for a bus: random frames, and valid ids with one thing wrong.

:class:`FrameFuzzer` makes frames for one bus's DBC (a :class:`rig.dbc.Codec`) from a seed, so a
run that found a problem can be repeated frame for frame. Each frame has a *kind*:

``random``
    any identifier (standard, a share extended), any DLC 0..8, random bytes, a share of remote
    frames. Mostly ids the DBC does not have; sometimes a DBC id with a wrong length or CRC.
``unknown_id``
    a standard id that is not in the DBC, random DLC and bytes.
``bad_crc``
    a message with an E2E ``CRC``: the right length, a real payload (the last one seen of that
    id, see :meth:`FrameFuzzer.observe`) or random signal values, and a CRC that is certainly
    wrong.
``bad_counter``
    a message with an alive ``COUNTER``: a good CRC, and a counter that repeats the last one seen
    or skips ahead (never the next one). With an observed frame the rest of the payload is the
    real one, so only the counter is wrong; without, the signals are random values in their
    ranges and the counter is random (it may then be right by chance, and the frame a valid one
    with made-up values); with ``observed_only`` the fuzzer makes bad counters only for messages
    it has seen (a ``bad_length`` frame until it has seen one).
``bad_length``
    a DBC id with any DLC but the message's length.
``forged_mac``
    an authenticated message (``FRESHNESS`` and ``MAC``): a valid layout (a multiplexer value the
    DBC defines, signal values in range), the freshness of the current time, and the MAC of a
    key that is not the rig's: what a process without the key can make.
``replayed_mac``
    an authenticated frame seen on the bus, sent again unchanged (a replay at once, stale after
    the receiver's window). Falls back to ``forged_mac`` until one has been seen.

Kinds that a DBC cannot give (no CRC on the harness bus) are left out and their weight shared
by the others. :func:`blast` sends a fuzzer's frames onto a bus at a fixed rate on absolute
deadlines and feeds what it receives back to :meth:`FrameFuzzer.observe`; ``rig fuzz`` is the
operator's command around it.

>>> from rig.config import PROJECT_ROOT
>>> from rig.dbc import Codec
>>> fz = FrameFuzzer(Codec(PROJECT_ROOT / "dbc" / "dcs.dbc"), seed=1)
>>> [f.kind for f in fz.take(3)] == [f.kind for f in FrameFuzzer(fz.codec, seed=1).take(3)]
True
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field
from collections.abc import Callable, Iterator, Mapping, Sequence

import can

from rig.dbc import Codec, e2e_crc
from rig.errors import UsageError
from rig.secoc import SecOC

#: Every kind, in a fixed order (the seed's sequence depends on it).
KINDS = ("random", "unknown_id", "bad_crc", "bad_counter", "bad_length", "forged_mac", "replayed_mac")
#: Default weights of the kinds (normalised over the kinds a DBC can give).
DEFAULT_WEIGHTS = {
    "random": 0.25, "unknown_id": 0.10, "bad_crc": 0.20, "bad_counter": 0.15, "bad_length": 0.15,
    "forged_mac": 0.10, "replayed_mac": 0.05,
}
#: Share of ``random`` frames with a 29-bit id, and of remote frames.
EXTENDED_SHARE = 0.1
REMOTE_SHARE = 0.02


@dataclass(frozen=True)
class FuzzFrame:
    """One generated frame: its kind, the DBC message it imitates ("" for none) and the frame."""

    kind: str
    name: str
    msg: can.Message


@dataclass
class _Layout:
    """What the fuzzer needs of one DBC message."""

    name: str
    frame_id: int
    extended: bool
    length: int
    counter: tuple[int, int] | None = None  # (start bit, length), little endian
    crc_byte: int = -1
    mac: bool = False
    mux_values: tuple[int, ...] = ()
    last: bytes | None = None
    last_counter: int | None = None


def _le_get(data: bytes, start: int, length: int) -> int:
    return (int.from_bytes(data, "little") >> start) & ((1 << length) - 1)


def _le_set(data: bytes, start: int, length: int, value: int) -> bytes:
    n = int.from_bytes(data, "little")
    mask = ((1 << length) - 1) << start
    n = (n & ~mask) | ((value << start) & mask)
    return n.to_bytes(len(data), "little")


class FrameFuzzer:
    """Seeded generator of bad frames for one bus (see the module docstring for the kinds).

    Parameters
    ----------
    codec : rig.dbc.Codec
        The bus's DBC.
    seed : int
        Same seed, same frames (given the same observed frames).
    weights : mapping of kind -> float, optional
        Relative weights; missing kinds get 0 when given. Default :data:`DEFAULT_WEIGHTS`.
    clock : callable
        Wall-clock seconds (the freshness of forged frames: ``time.time``).
    observed_only : bool
        ``bad_counter`` frames only from observed payloads (see the module docstring).

    Raises
    ------
    UsageError
        An unknown kind, a negative weight, or no kind left with a weight for this DBC.
    """

    def __init__(self, codec: Codec, *, seed: int = 0, weights: Mapping[str, float] | None = None,
                 clock: Callable[[], float] = time.time, observed_only: bool = False):
        self.codec = codec
        self.observed_only = bool(observed_only)
        self.rng = random.Random(seed)
        self.clock = clock
        # the attacker's key: valid layout, wrong MAC
        self._forger = SecOC(bytes(self.rng.getrandbits(8) for _ in range(32)))
        self.layouts: dict[tuple[int, bool], _Layout] = {}
        for m in codec.db.messages:
            if m.is_fd or m.length > 8:
                continue
            lay = _Layout(m.name, m.frame_id, bool(m.is_extended_frame), int(m.length))
            names = {s.name: s for s in m.signals}
            c = names.get("COUNTER")
            if c is not None and c.byte_order == "little_endian" and c.multiplexer_ids is None:
                lay.counter = (c.start, c.length)
            crc = names.get("CRC")
            if crc is not None and crc.length == 8 and crc.start % 8 == 0 and lay.counter is not None:
                lay.crc_byte = crc.start // 8
            lay.mac = "MAC" in names and "FRESHNESS" in names
            mux = next((s for s in m.signals if s.is_multiplexer), None)
            if mux is not None:
                lay.mux_values = tuple(sorted({i for s in m.signals for i in (s.multiplexer_ids or ())}))
            self.layouts[(m.frame_id, lay.extended)] = lay
        self._all = list(self.layouts.values())
        self._crc = [x for x in self._all if x.crc_byte >= 0]
        self._counter = [x for x in self._all if x.counter is not None]
        self._mac = [x for x in self._all if x.mac]
        self._seen_mac: list[bytes] = []
        self._seen_mac_lay: list[_Layout] = []
        w = dict(DEFAULT_WEIGHTS) if weights is None else {k: 0.0 for k in KINDS} | dict(weights)
        for k, v in w.items():
            if k not in KINDS:
                raise UsageError(f"fuzz: unknown frame kind {k!r}; expected one of {', '.join(KINDS)}")
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise UsageError(f"fuzz: weight of {k}: expected a number >= 0, got {v!r}")
        possible = {"random": True, "unknown_id": True, "bad_crc": bool(self._crc),
                    "bad_counter": bool(self._counter), "bad_length": bool(self._all),
                    "forged_mac": bool(self._mac), "replayed_mac": bool(self._mac)}
        self.kinds = [k for k in KINDS if possible[k] and w.get(k, 0.0) > 0]
        if not self.kinds:
            raise UsageError(f"fuzz: no frame kind with a weight > 0 applies to {codec.path.name}")
        self.weights = [float(w[k]) for k in self.kinds]
        self.counts = {k: 0 for k in KINDS}

    # ------------------------------------------------------------------ observing the bus
    def observe(self, msg: can.Message) -> None:
        """Learn a frame seen on the bus: the last payload and counter of its id, and
        authenticated frames to replay. Never raises."""
        if msg.is_error_frame or msg.is_remote_frame:
            return
        lay = self.layouts.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if lay is None or len(msg.data) != lay.length:
            return
        data = bytes(msg.data)
        if lay.crc_byte >= 0 and data[lay.crc_byte] != e2e_crc(lay.frame_id, data, lay.crc_byte):
            return  # a corrupted frame (perhaps one of ours): not a model of the real sender
        lay.last = data
        if lay.counter is not None:
            lay.last_counter = _le_get(data, *lay.counter)
        if lay.mac:
            self._seen_mac.append(data)
            self._seen_mac_lay.append(lay)
            if len(self._seen_mac) > 64:
                del self._seen_mac[0], self._seen_mac_lay[0]

    def learnable(self) -> list[tuple[int, bool]]:
        """(id, extended) of the messages :meth:`observe` learns from (counter, CRC or MAC)."""
        return sorted((lay.frame_id, lay.extended) for lay in self._all
                      if lay.counter is not None or lay.crc_byte >= 0 or lay.mac)

    # ------------------------------------------------------------------ generating
    def take(self, n: int) -> list[FuzzFrame]:
        """The next ``n`` frames."""
        return [self.next() for _ in range(n)]

    def __iter__(self) -> Iterator[FuzzFrame]:
        while True:
            yield self.next()

    def next(self) -> FuzzFrame:
        """The next frame."""
        kind = self.rng.choices(self.kinds, self.weights)[0]
        f = getattr(self, "_" + kind)()
        self.counts[f.kind] += 1
        return f

    def _bytes(self, n: int) -> bytes:
        return self.rng.randbytes(n)

    def _frame(self, kind: str, name: str, fid: int, ext: bool, data: bytes, *, remote: bool = False,
               dlc: int | None = None) -> FuzzFrame:
        msg = can.Message(arbitration_id=fid, is_extended_id=ext, data=b"" if remote else data,
                          is_remote_frame=remote, dlc=len(data) if dlc is None else dlc, timestamp=0.0)
        return FuzzFrame(kind, name, msg)

    def _random(self) -> FuzzFrame:
        r = self.rng
        ext = r.random() < EXTENDED_SHARE
        fid = r.getrandbits(29 if ext else 11)
        dlc = r.randint(0, 8)
        lay = self.layouts.get((fid, ext))
        if r.random() < REMOTE_SHARE:
            return self._frame("random", lay.name if lay else "", fid, ext, b"", remote=True, dlc=dlc)
        return self._frame("random", lay.name if lay else "", fid, ext, self._bytes(dlc))

    def _unknown_id(self) -> FuzzFrame:
        r = self.rng
        while True:
            fid = r.getrandbits(11)
            if (fid, False) not in self.layouts:
                break
        dlc = r.randint(0, 8)
        return self._frame("unknown_id", "", fid, False, self._bytes(dlc))

    def _signal_payload(self, lay: _Layout) -> bytes:
        """Random signal values in range for ``lay`` (a defined multiplexer value if any)."""
        m = self.codec.message(lay.name)
        r = self.rng
        mux = r.choice(lay.mux_values) if lay.mux_values else None
        data = {}
        for s in m.signals:
            if s.multiplexer_ids is not None and mux not in s.multiplexer_ids:
                continue
            if s.is_multiplexer:
                data[s.name] = mux
                continue
            if s.choices:
                data[s.name] = int(r.choice(list(s.choices)))
                continue
            lo = s.minimum if s.minimum is not None else s.offset
            hi = s.maximum if s.maximum is not None else s.offset + s.scale * ((1 << s.length) - 1)
            v = r.uniform(lo, hi)
            if s.scale == 1 and s.offset == 0 and not s.is_float:
                v = int(round(v))
            data[s.name] = v
        try:
            return bytes(m.encode(data, scaling=True, padding=False, strict=False))
        except Exception:  # cantools rounding at a range edge: random bytes keep the length
            return self._bytes(lay.length)

    def _base(self, lay: _Layout) -> bytes:
        return lay.last if lay.last is not None else self._signal_payload(lay)

    def _bad_crc(self) -> FuzzFrame:
        lay = self.rng.choice(self._crc)
        data = bytearray(self._base(lay))
        good = e2e_crc(lay.frame_id, data, lay.crc_byte)
        data[lay.crc_byte] = good ^ self.rng.randint(1, 255)
        return self._frame("bad_crc", lay.name, lay.frame_id, lay.extended, bytes(data))

    def _bad_counter(self) -> FuzzFrame:
        if self.observed_only:
            seen = [x for x in self._counter if x.last is not None]
            if not seen:
                return self._bad_length()
            lay = self.rng.choice(seen)
        else:
            lay = self.rng.choice(self._counter)
        start, length = lay.counter
        mod = 1 << length
        data = self._base(lay)
        if lay.last_counter is not None:
            # repeat the last counter, or skip ahead: never the one the receiver expects next
            step = self.rng.choice([0] + list(range(2, mod)))
            c = (lay.last_counter + step) % mod
        else:
            c = self.rng.randrange(mod)
        data = bytearray(_le_set(data, start, length, c))
        if lay.crc_byte >= 0:
            data[lay.crc_byte] = e2e_crc(lay.frame_id, data, lay.crc_byte)
        return self._frame("bad_counter", lay.name, lay.frame_id, lay.extended, bytes(data))

    def _bad_length(self) -> FuzzFrame:
        lay = self.rng.choice(self._all)
        dlc = self.rng.choice([n for n in range(9) if n != lay.length])
        return self._frame("bad_length", lay.name, lay.frame_id, lay.extended, self._bytes(dlc))

    def _forged_mac(self) -> FuzzFrame:
        lay = self.rng.choice(self._mac)
        m = self.codec.message(lay.name)
        payload = bytearray(self._signal_payload(lay))
        fresh = int(self.clock() * 1000)
        sig = {s.name: s for s in m.signals}
        payload = bytearray(_le_set(bytes(payload), sig["FRESHNESS"].start, sig["FRESHNESS"].length,
                                    fresh % (1 << sig["FRESHNESS"].length)))
        mac = sig["MAC"]
        mb, ml = mac.start // 8, mac.length // 8
        payload[mb:mb + ml] = bytes(ml)
        tag = self._forger.mac(lay.frame_id, bytes(payload), fresh)
        payload[mb:mb + ml] = (tag & ((1 << (8 * ml)) - 1)).to_bytes(ml, "little")
        return self._frame("forged_mac", lay.name, lay.frame_id, lay.extended, bytes(payload))

    def _replayed_mac(self) -> FuzzFrame:
        if not self._seen_mac:
            f = self._forged_mac()
            return FuzzFrame("forged_mac", f.name, f.msg)
        i = self.rng.randrange(len(self._seen_mac))
        lay = self._seen_mac_lay[i]
        return self._frame("replayed_mac", lay.name, lay.frame_id, lay.extended, self._seen_mac[i])


# --------------------------------------------------------------------------- sending


@dataclass
class BlastStats:
    """What :func:`blast` did: frames sent per bus and kind, send errors, frames observed."""

    sent: dict[str, dict[str, int]] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)
    observed: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    late_s_max: float = 0.0

    def total(self) -> int:
        return sum(sum(v.values()) for v in self.sent.values())

    def as_dict(self) -> dict:
        return {"sent": {b: dict(v) for b, v in self.sent.items()}, "errors": dict(self.errors),
                "observed": dict(self.observed), "duration_s": self.duration_s, "total": self.total(),
                "rate_hz": self.total() / self.duration_s if self.duration_s > 0 else 0.0,
                "late_s_max": self.late_s_max}


def _check_blast_args(rate_hz: float, duration_s: float) -> None:
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise UsageError(f"fuzz: rate: expected frames per second > 0, got {rate_hz!r}")
    if not (duration_s >= 0 and math.isfinite(duration_s)):
        raise UsageError(f"fuzz: duration: expected seconds >= 0, got {duration_s!r}")


class _Rotation:
    """The one message of its DBC that each bus receives at a time, moved on every ``rotate_s``."""

    def __init__(self, ids: dict[str, list[tuple[int, bool]]], rotate_s: float, t0: float):
        self.ids = ids
        self.turn = {n: -1 for n in ids}
        self.rotate_s = rotate_s
        self.next_turn = t0

    def advance(self, buses: Sequence[tuple[str, can.BusABC]], now: float) -> None:
        """Move every bus's filter on to its next message once the turn is over."""
        if not self.ids or now < self.next_turn:
            return
        self.next_turn = now + self.rotate_s
        for name, bus in buses:
            ids = self.ids[name]
            if not ids:
                continue
            self.turn[name] = (self.turn[name] + 1) % len(ids)
            fid, ext = ids[self.turn[name]]
            try:
                bus.set_filters([{"can_id": fid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}])
            except (can.CanError, OSError, ValueError, NotImplementedError):
                self.ids[name] = []  # the bus cannot filter: it receives everything


@dataclass(frozen=True)
class _Pace:
    period: float
    max_burst: int


def _send_due(name: str, bus: can.BusABC, fz: FrameFuzzer, stats: BlastStats, due: dict[str, float],
              now: float, pace: _Pace) -> None:
    """Send the frames of ``name`` that are due (at most a burst); drop the backlog beyond it."""
    n = 0
    k = stats.sent[name]
    while due[name] <= now and n < pace.max_burst:
        f = fz.next()
        f.msg.timestamp = time.time()
        try:
            bus.send(f.msg, timeout=0.05)
            k[f.kind] = k.get(f.kind, 0) + 1
        except (can.CanError, OSError, ValueError):
            stats.errors[name] += 1
        due[name] += pace.period
        n += 1
    if due[name] <= now:
        stats.late_s_max = max(stats.late_s_max, now - due[name])
        due[name] = now + pace.period


def _drain(name: str, bus: can.BusABC, fz: FrameFuzzer, stats: BlastStats, until: float,
           clock: Callable[[], float]) -> None:
    """Show what ``bus`` received to its fuzzer until it is empty or ``until`` (8 frames at least)."""
    for i in range(100_000):
        if i >= 8 and clock() >= until:  # sending first: read on in the next gap
            break
        try:
            m = bus.recv(0.0)
        except can.CanError:
            break
        if m is None:
            break
        fz.observe(m)
        stats.observed[name] += 1


def blast(buses: Sequence[tuple[str, can.BusABC]], fuzzers: Mapping[str, FrameFuzzer], *, rate_hz: float,
          duration_s: float, observe: bool = True, rotate_s: float = 0.05,
          should_stop: Callable[[], bool] | None = None, clock: Callable[[], float] = time.monotonic,
          max_burst: int = 50) -> BlastStats:
    """Send fuzzed frames onto each bus at ``rate_hz`` for ``duration_s`` seconds.

    Frames go out on absolute deadlines (``due += period``); a sender that falls behind sends at
    most ``max_burst`` frames at once and then drops the backlog (the rate is a target, not a
    debt). Sending comes first: with ``observe``, the time left until the next deadline goes to
    draining the buses and showing what they received to their fuzzers (best effort: on a busy
    bus the fuzzer learns from the frames it has time to read). With ``rotate_s`` > 0 a bus
    receives one message of its DBC at a time (acceptance filters, moved on every ``rotate_s``
    seconds), so that learning costs a fraction of the bus's traffic: each message's last
    payload and counter are then at most a rotation round old. A failed send (the bus held back,
    the broker away) is counted, never raised.

    Parameters
    ----------
    buses : sequence of (name, bus)
        Open buses; a bus that should observe must receive (and should not receive its own).
    fuzzers : mapping of name -> FrameFuzzer
    rate_hz : float
        Frames per second per bus.
    duration_s : float
    should_stop : callable, optional
        Checked every loop; True ends the run early (a signal handler's flag).
    """
    _check_blast_args(rate_hz, duration_s)
    stats = BlastStats(sent={n: {} for n, _ in buses}, errors={n: 0 for n, _ in buses},
                       observed={n: 0 for n, _ in buses})
    pace = _Pace(period=1.0 / rate_hz, max_burst=max_burst)
    t0 = clock()
    end = t0 + duration_s
    due = {n: t0 for n, _ in buses}
    rotation = _Rotation({n: fuzzers[n].learnable() for n, _ in buses} if observe and rotate_s > 0 else {},
                         rotate_s, t0)
    while True:
        now = clock()
        if now >= end or (should_stop is not None and should_stop()):
            break
        rotation.advance(buses, now)
        for name, bus in buses:
            _send_due(name, bus, fuzzers[name], stats, due, now, pace)
        nxt = min(min(due.values()), end)
        if observe:
            for name, bus in buses:
                _drain(name, bus, fuzzers[name], stats, nxt, clock)
        wait = nxt - clock()
        if wait > 0:
            time.sleep(min(wait, 0.002))
    stats.duration_s = clock() - t0
    return stats


__all__ = ["BlastStats", "DEFAULT_WEIGHTS", "FrameFuzzer", "FuzzFrame", "KINDS", "blast"]
