"""Fault injection at the bus level, for the broker: drop, corrupt and delay frames (seeded),
and the error frames the broker puts on the bus or hands one client.

The broker asks this room what happens to each frame it has transmitted (:meth:`BusFaults.drops`,
:meth:`BusFaults.corrupts`, :meth:`BusFaults.delay`); the random draws come in the same order
for the same seed, so a seeded fault run repeats.
"""

from __future__ import annotations

import random
from collections import deque
from collections.abc import Iterator

from rig.bus import wire

#: The error frame the ``error_frames`` request injects: a protocol error (stuff error).
INJECTED_ERROR_ID = wire.CAN_ERR_PROT | wire.CAN_ERR_BUSERROR
INJECTED_ERROR_DATA = bytes([0, 0, wire.CAN_ERR_PROT_STUFF, 0, 0, 0, 0, 0])


def error_record(can_id: int, data: bytes) -> bytes:
    """A wire record of an error frame with error class ``can_id``."""
    return wire.frame_record(can_id, wire.ERR, len(data), data)


def local_error_record(can_id: int, now: float) -> bytearray:
    """An error frame for one client only (its controller's own state), stamped ``now``, sequence 0."""
    rec = bytearray(error_record(can_id, bytes(8)))
    wire.STAMP.pack_into(rec, 8, now, 0, 0, 0)
    return rec


def _pct(msg: dict, key: str) -> float:
    v = msg[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 100:
        raise ValueError(f"{key}: expected a number in [0, 100], got {v!r}")
    return float(v)


class BusFaults:
    """Drop, corrupt and delay settings of one bus, their random source and the delay line."""

    def __init__(self) -> None:
        self.drop_pct = 0.0
        self.corrupt_pct = 0.0
        self.delay_s = 0.0
        self.seed: int | None = None
        self.rng = random.Random()
        #: delayed frames: (due, record, meta), due times never decreasing
        self.delayq: deque = deque()
        self.last_due = 0.0
        self.n_dropped = 0
        self.n_corrupted = 0

    @property
    def active(self) -> bool:
        """Is any of drop, corrupt or delay set?"""
        return bool(self.drop_pct or self.corrupt_pct or self.delay_s)

    def configure(self, msg: dict) -> bool:
        """Apply a ``fault`` request (``clear``, ``drop_pct``, ``corrupt_pct``, ``delay_ms``, ``seed``).

        ``clear`` comes first; a bad value then raises ValueError before drop, corrupt or delay
        change. Returns whether a setting was given or cleared (the broker then logs them).
        """
        if msg.get("clear"):
            self.drop_pct = self.corrupt_pct = self.delay_s = 0.0
        new = {}
        for key in ("drop_pct", "corrupt_pct"):
            if key in msg:
                new[key] = _pct(msg, key)
        if "delay_ms" in msg:
            v = msg["delay_ms"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 10000:
                raise ValueError(f"delay_ms: expected a number in [0, 10000], got {v!r}")
            new["delay_ms"] = float(v)
        if "seed" in msg:
            v = msg["seed"]
            if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
                raise ValueError(f"seed: expected an integer or null, got {v!r}")
            self.seed = v
            self.rng.seed(v)
        self.drop_pct = new.get("drop_pct", self.drop_pct)
        self.corrupt_pct = new.get("corrupt_pct", self.corrupt_pct)
        if "delay_ms" in new:
            self.delay_s = new["delay_ms"] / 1000.0
        return bool(new or msg.get("clear"))

    def as_dict(self) -> dict:
        return {"drop_pct": self.drop_pct, "corrupt_pct": self.corrupt_pct,
                "delay_ms": self.delay_s * 1000.0, "seed": self.seed}

    def drops(self) -> bool:
        """Is this frame lost (counted)?"""
        if self.drop_pct and self.rng.random() * 100.0 < self.drop_pct:
            self.n_dropped += 1
            return True
        return False

    def corrupts(self, flags: int, length: int) -> bool:
        """Is this frame (``flags``, ``length`` data bytes) to be corrupted? Never an error frame
        or one without data."""
        return bool(self.corrupt_pct) and not flags & wire.ERR and length > 0 and \
            self.rng.random() * 100.0 < self.corrupt_pct

    def flip(self, buf: bytearray, off: int) -> None:
        """Flip one random data bit of the record at ``buf[off:]`` (counted)."""
        n = buf[off + 2]
        bit = self.rng.randrange(n * 8)
        buf[off + 24 + (bit >> 3)] ^= 1 << (bit & 7)
        self.n_corrupted += 1

    def delay(self, rec: bytearray, meta: int, t_end: float) -> None:
        """Hold a frame ended at ``t_end`` for ``delay_s`` (never overtaking an earlier one)."""
        due = max(t_end + self.delay_s, self.last_due)
        self.last_due = due
        self.delayq.append((due, rec, meta))

    def due(self, now: float) -> Iterator[tuple[float, bytearray, int]]:
        """The delayed frames due by ``now``, in order: (due time, record, meta)."""
        q = self.delayq
        while q and q[0][0] <= now:
            yield q.popleft()


__all__ = ["BusFaults", "INJECTED_ERROR_DATA", "INJECTED_ERROR_ID", "error_record", "local_error_record"]
