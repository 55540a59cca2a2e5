"""One CAN bus's arbitration, pure: frames waiting in, their order and times on the bus out.

The embedded bus's broker (:mod:`rig.bus.broker`, real time) and the lockstep's simulated bus
(:class:`rig.lockstep.SimBus`, simulated time) both run their bus with an :class:`Arbiter`;
neither decides the order or the timing itself. Time is an input: nothing here reads a clock
or touches a socket.

The rules, as a CAN bus applies them:

- the bus carries one frame at a time, for its length on the wire (:mod:`rig.bus.bits`);
- when the bus is free, the next frame starts at the later of "the bus became free" and "the
  earliest waiting frame became ready"; every frame ready by then arbitrates;
- the smallest arbitration key wins (:func:`rig.bus.bits.arbitration_key`; error frames use
  -1 and win); equal keys (two senders of one identifier, a design error on a real bus) go in
  the order they became ready, then in the order they were queued (``seq``).

Which frames compete is the caller's: the broker offers the head of each client's transmit
FIFO (a controller's queue), the lockstep every frame waiting.

>>> arb = Arbiter()
>>> i = arb.start([Pending(0.0, 0x200, 1, 1e-4, "B", None), Pending(0.0, 0x100, 2, 1e-4, "A", None)])
>>> i, arb.current.start_s, arb.current.end_s
(1, 0.0, 0.0001)
>>> arb.finish(5e-5) is None, arb.finish(1e-4).pending.frame
(True, 'A')
"""

from __future__ import annotations

from typing import Any, NamedTuple
from collections.abc import Sequence

from rig.bus import bits, wire


class Pending(NamedTuple):
    """A frame waiting for the bus."""

    #: When the frame became ready to send, seconds.
    t_s: float
    #: Arbitration key: the smallest wins (-1 for an error frame).
    key: int
    #: Queueing order: breaks ties of equal keys and ready times.
    seq: int
    #: Time the frame occupies the bus, seconds.
    dur_s: float
    #: What the caller transmits (a wire record, a ``can.Message``).
    frame: Any
    #: What the caller needs back with it (the broker's meta word, the lockstep's sender).
    meta: Any


class OnBus(NamedTuple):
    """A frame on the bus: it occupies it from ``start_s`` to ``end_s``."""

    pending: Pending
    start_s: float
    end_s: float


def pick(heads: Sequence[Pending], free_s: float) -> tuple[int, float]:
    """Arbitrate: the index in ``heads`` of the frame that wins, and the time it starts.

    ``free_s`` is when the bus became free. ``heads`` must not be empty.

    >>> pick([Pending(2.0, 0x100, 1, 0.1, None, None), Pending(1.0, 0x7FF, 2, 0.1, None, None)], 0.5)
    (1, 1.0)
    """
    if len(heads) == 1:  # the common case (a bus mostly has one frame waiting): no contest
        return 0, max(free_s, heads[0].t_s)
    t0 = max(free_s, min([h.t_s for h in heads]))
    # the smallest (key, ready time, seq) of those ready by t0; the index last, so that of equal
    # ranks the first wins
    return min([(h.key, h.t_s, h.seq, i) for i, h in enumerate(heads) if h.t_s <= t0])[3], t0


class Arbiter:
    """The state of one bus: the frame on it, and when it last became free."""

    def __init__(self, free_s: float = float("-inf")) -> None:
        self.current: OnBus | None = None
        #: When the bus last became free, seconds (-inf: it has carried nothing yet).
        self.free_s = free_s

    @property
    def busy(self) -> bool:
        """Is a frame on the bus?"""
        return self.current is not None

    def start(self, heads: Sequence[Pending]) -> int:
        """Put the winner of ``heads`` on the bus (which must be free); return its index."""
        if self.current is not None:
            raise RuntimeError("arbiter: the bus is busy until "
                               f"{self.current.end_s!r}; expected finish() before start()")
        i, t0 = pick(heads, self.free_s)
        p = heads[i]
        self.current = OnBus(p, t0, t0 + p.dur_s)
        return i

    def finish(self, now_s: float) -> OnBus | None:
        """The frame on the bus if it has ended by ``now_s`` (the bus is then free), else None."""
        cur = self.current
        if cur is None or cur.end_s > now_s:
            return None
        self.current = None
        self.free_s = cur.end_s
        return cur


def record_bits(flags: int, can_id: int, dlc: int, payload: bytes) -> tuple[int, int]:
    """:func:`rig.bus.bits.frame_bits` of an embedded-bus frame record's fields (:mod:`rig.bus.wire`)."""
    return bits.frame_bits(can_id, extended=bool(flags & wire.EXT), remote=bool(flags & wire.RTR),
                           error=bool(flags & wire.ERR), fd=bool(flags & wire.FD), brs=bool(flags & wire.BRS),
                           esi=bool(flags & wire.ESI), dlc=dlc, data=payload)


def record_key(flags: int, can_id: int) -> int:
    """Arbitration key of a frame record: -1 for an error frame (it wins), else the identifier's."""
    if flags & wire.ERR:
        return -1
    return bits.arbitration_key(can_id, bool(flags & wire.EXT), bool(flags & wire.RTR))


__all__ = ["Arbiter", "OnBus", "Pending", "pick", "record_bits", "record_key"]
