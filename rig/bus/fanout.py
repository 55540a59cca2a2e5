"""The broker's fan-out: the frames transmitted in one loop round, stamped once, handed to every
receiver whose rules pass them.

Each frame gets its sequence number and timestamp once, in the record every receiver gets
(one total order, one timestamp). A receiver gets a frame unless it is its own (and it did not
ask for ``receive_own_messages``), a CAN FD frame it cannot take, an error frame it asked to
ignore, or a frame its acceptance filters refuse. Nothing here touches a socket: receivers'
output buffers (``Conn.out``) are filled and the broker writes them.
"""

from __future__ import annotations

from collections.abc import Iterable

from rig.bus import wire
from rig.bus.clients import Conn

RECORD = wire.RECORD
EXT, ERR, FD = wire.EXT, wire.ERR, wire.FD


class Round:
    """The frame records of one loop round and their meta words (``src << 40 | flags << 32 | can_id``)."""

    def __init__(self) -> None:
        self.records = bytearray()
        self.metas: list[int] = []
        #: client ids that sent a frame this round
        self.srcs: set[int] = set()
        #: flags of the frames this round, or-ed
        self.flags = 0
        #: the bus's sequence number of the last frame (32 bits, wrapping)
        self.seq = 0

    def emit(self, data, off: int, meta: int, ts: float) -> int:
        """Append one frame record, stamped ``ts``; return its offset in the round."""
        R = self.records
        o = len(R)
        R += data[off : off + RECORD] if (off or len(data) != RECORD) else data
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        wire.STAMP.pack_into(R, o + 8, ts, meta >> 40, 0, self.seq)
        self.metas.append(meta)
        self.srcs.add(meta >> 40)
        self.flags |= (meta >> 32) & 0xFF
        return o

    def deliver(self, receivers: Iterable[Conn], touched: set) -> None:
        """Append this round's frames to each receiver's output (adding it to ``touched`` when
        it got any) and start a new round."""
        metas = self.metas
        if not metas:
            return
        R = self.records
        srcs = self.srcs
        rflags = self.flags
        with memoryview(R) as mv:
            for c in receivers:
                if c.bus_off:
                    continue
                if (c.filters is None and (c.own or c.id not in srcs) and (c.fdok or not rflags & FD)
                        and (c.err or not rflags & ERR)):
                    c.out += mv
                    c.rx_frames += len(metas)
                    touched.add(c)
                    continue
                k = _deliver_some(c, metas, mv)
                c.rx_frames += k
                if k:
                    touched.add(c)
        R.clear()
        metas.clear()
        srcs.clear()
        self.flags = 0


def _deliver_some(c: Conn, metas: list[int], mv: memoryview) -> int:
    """Append the frames of the round that ``c`` takes, one by one; return how many."""
    cid_self = c.id
    own = c.own
    fdok = c.fdok
    err = c.err
    filt = c.filters
    out = c.out
    k = 0
    o = 0
    for m in metas:
        src = m >> 40
        flags = (m >> 32) & 0xFF
        if (src != cid_self or own) and (fdok or not flags & FD):
            if flags & ERR:
                ok = err
            elif filt is None:
                ok = True
            else:
                ok = c.accepts((m & 0x1FFFFFFF) | (flags & EXT) << 29)
            if ok:
                out += mv[o : o + RECORD]
                k += 1
        o += RECORD
    return k


__all__ = ["Round"]
