"""The broker's emulated bus: transmit FIFOs, arbitration, bit timing, bus faults, bus time.

Time is an input and nothing here touches a socket: the broker (:mod:`rig.bus.broker`) reads
frame records from its clients and hands them to an :class:`EmulatedBus`, which queues them in
each client's emulated CAN controller (bit timing) or sends them at once (no bit timing), runs
the bus with an :class:`~rig.bus.arbiter.Arbiter`, applies the bus-level faults
(:mod:`rig.bus.busfaults`) and emits every transmitted frame, stamped once, into the round
(:class:`~rig.bus.fanout.Round`) the broker then hands out.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable

from rig.bus import bits, wire
from rig.bus.arbiter import Arbiter, Pending, record_bits, record_key
from rig.bus.busfaults import INJECTED_ERROR_DATA, INJECTED_ERROR_ID, BusFaults, error_record
from rig.bus.busload import LoadHistory
from rig.bus.clients import Conn
from rig.bus.fanout import Round

RECORD = wire.RECORD
HEAD = wire.HEAD
STAMP = wire.STAMP
EXT, RTR, ERR, FD, BRS, ESI = wire.EXT, wire.RTR, wire.ERR, wire.FD, wire.BRS, wire.ESI

#: Frames a client's emulated CAN controller holds in its transmit FIFO.
TXQ_FRAMES = 64


def check_record(flags: int, ln: int, dlc: int, cid: int, fd_ok: bool) -> str | None:
    """Why a frame record is malformed (None: it is fine); ``fd_ok``: the client enabled CAN FD."""
    if flags & ~0x3F:
        return f"unknown flags 0x{flags:02X}"
    if flags & (EXT | ERR):
        if cid > 0x1FFFFFFF:
            return f"identifier 0x{cid:X} > 0x1FFFFFFF"
    elif cid > 0x7FF:
        return f"standard identifier 0x{cid:X} > 0x7FF"
    if flags & FD:
        if not fd_ok:
            return "CAN FD frame from a client that did not enable fd"
        if flags & RTR:
            return "CAN FD has no remote frames"
        if ln > 64:
            return f"FD data length {ln} > 64"
    else:
        if flags & (BRS | ESI):
            return "BRS/ESI set on a classical frame"
        if ln > 8:
            return f"data length {ln} > 8"
        if dlc > 15:
            return f"DLC {dlc} > 15"
    return None


class EmulatedBus:
    """One bus as the broker emulates it.

    Parameters
    ----------
    bitrate, data_bitrate : int
        Nominal and CAN FD data bit rates, bit/s.
    bit_timing : bool
        Emulate frame length and arbitration (else frames go out as they arrive).
    on_bad : callable(Conn, str)
        Told of each malformed frame record (the broker counts and logs it).
    on_fifo : callable()
        Told when a client's transmit FIFO became full or half empty again (the broker then
        stops or resumes reading that client).
    """

    def __init__(self, bitrate: int, data_bitrate: int, bit_timing: bool, *,
                 on_bad: Callable[[Conn, str], None], on_fifo: Callable[[], None]):
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.bit_timing = bit_timing
        self.on_bad = on_bad
        self.on_fifo = on_fifo
        #: records emitted in this loop iteration, stamped with the bus's sequence numbers
        self.round = Round()
        #: the arbiter decides order and times; the queues hold Pending frames
        self.arbiter = Arbiter()
        self.tx_seq = 0
        #: the broker's own transmit queue (injected error frames)
        self.broker_q: deque = deque()
        #: transmit FIFOs of clients that have left (a controller's queue still goes out)
        self.orphans: list[deque] = []
        #: clients with frames in their transmit FIFO
        self.tx_active: set[Conn] = set()
        self.faults = BusFaults()
        self.load = LoadHistory()
        #: frames sent without bit timing whose bus time is still to be counted
        self.unaccounted: list = []
        self.frames = 0
        self.frames_in = 0
        self.bytes = 0
        self.nbits = 0
        self.busy_s = 0.0
        self.per_id: dict[int, int] = {}
        self.n_error_frames = 0
        self.n_injected = 0

    # ------------------------------------------------------------------ state
    @property
    def idle(self) -> bool:
        """Nothing on the bus, in the delay line or in a left client's FIFO."""
        return self.arbiter.current is None and not self.faults.delayq and not any(self.orphans)

    def next_event_s(self) -> float | None:
        """When the frame on the bus ends or the next delayed frame is due (None: neither)."""
        t = None
        on_bus = self.arbiter.current
        if on_bus is not None:
            t = on_bus.end_s
        if self.faults.delayq:
            due = self.faults.delayq[0][0]
            t = due if t is None else min(t, due)
        return t

    def pending_frames(self, conns: Iterable[Conn]) -> int:
        """Frames in the clients' FIFOs, left clients' FIFOs, on the bus and in the delay line."""
        return sum(len(c.txq) for c in conns) + sum(len(q) for q in self.orphans) \
            + (1 if self.arbiter.busy else 0) + len(self.faults.delayq)

    # ------------------------------------------------------------------ clients
    def leave(self, c: Conn) -> None:
        """A client disconnected: frames its controller has queued still go out."""
        self.tx_active.discard(c)
        if c.role == "data" and c.txq:
            self.orphans.append(c.txq)

    def bus_off(self, c: Conn) -> int:
        """A client's controller goes bus-off: its FIFO is emptied; returns how many frames it held."""
        n = len(c.txq)
        if c.txq:
            c.txq.clear()
        self.tx_active.discard(c)
        if c.txfull:
            c.txfull = False
            self.on_fifo()
        return n

    # ------------------------------------------------------------------ frames in
    def duration(self, flags: int, cid: int, dlc: int, payload: bytes) -> float:
        """Seconds the frame occupies the bus (and count its bits)."""
        nom, dat = record_bits(flags, cid, dlc, payload)
        self.nbits += nom + dat
        return bits.bits_time_s(nom, dat, bool(flags & BRS), self.bitrate, self.data_bitrate)

    def frame_in(self, c: Conn, data, off: int, now: float) -> None:
        """Bit timing: queue a frame in the client's transmit FIFO."""
        kind, flags, ln, dlc, cid = HEAD.unpack_from(data, off)
        self.frames_in += 1
        why = check_record(flags, ln, dlc, cid, c.fdok)
        if why is not None:
            self.on_bad(c, why)
            return
        c.tx_frames += 1
        dur = self.duration(flags, cid, dlc, bytes(data[off + 24 : off + 24 + ln]))
        self.tx_seq += 1
        c.txq.append(Pending(now, record_key(flags, cid), self.tx_seq, dur, bytes(data[off : off + RECORD]),
                             c.id << 40 | flags << 32 | cid))
        self.tx_active.add(c)
        if not c.txfull and len(c.txq) >= TXQ_FRAMES:
            c.txfull = True
            self.on_fifo()

    def frames_direct(self, c: Conn, data, n: int, now: float) -> None:
        """No bit timing: the frames of one read are transmitted at once, in order.

        Their bus time (bit stuffing) only feeds the statistics, so it is computed later, off
        the latency path (:meth:`account`). Plain classical frames with no fault active take
        an inlined path; everything else goes through :meth:`transmit`.
        """
        unpack = HEAD.unpack_from
        src = c.id
        later = self.unaccounted
        fast = not self.faults.active
        rnd = self.round
        R = rnd.records
        metas = rnd.metas
        per_id = self.per_id
        pack = STAMP.pack_into
        seq = rnd.seq
        k = 0
        nbytes = 0
        for off in range(0, n, RECORD):
            kind, flags, ln, dlc, cid = unpack(data, off)
            if fast and (flags == 0 and cid <= 0x7FF or flags == EXT and cid <= 0x1FFFFFFF) and ln <= 8 and dlc <= 15:
                meta = src << 40 | flags << 32 | cid
                later.append((flags, cid, dlc, data[off + 24 : off + 24 + ln], now))
                key = cid | flags << 29
                per_id[key] = per_id.get(key, 0) + 1
                nbytes += ln
                o = len(R)
                R += data[off : off + RECORD]
                seq = (seq + 1) & 0xFFFFFFFF
                pack(R, o + 8, now, src, 0, seq)
                metas.append(meta)
                k += 1
                continue
            if k:
                self._fast_done(src, k, nbytes, seq, c)
                k = nbytes = 0
            self.frames_in += 1
            why = check_record(flags, ln, dlc, cid, c.fdok)
            if why is not None:
                self.on_bad(c, why)
                seq = rnd.seq
                continue
            c.tx_frames += 1
            later.append((flags, cid, dlc, data[off + 24 : off + 24 + ln], now))
            self.transmit(data, off, src << 40 | flags << 32 | cid, 0.0, now)
            seq = rnd.seq
        if k:
            self._fast_done(src, k, nbytes, seq, c)

    def _fast_done(self, src: int, k: int, nbytes: int, seq: int, c: Conn) -> None:
        """Book ``k`` frames that took the inlined path of :meth:`frames_direct`."""
        self.round.seq = seq
        self.round.srcs.add(src)
        self.frames += k
        self.frames_in += k
        self.bytes += nbytes
        c.tx_frames += k

    def account(self) -> None:
        """Add the bus time of frames sent without bit timing to the statistics."""
        later = self.unaccounted
        if not later:
            return
        add = self.load.add
        busy = 0.0
        for flags, cid, dlc, payload, t_end in later:
            dur = self.duration(flags, cid, dlc, payload)
            busy += dur
            add(t_end, dur)
        self.busy_s += busy
        later.clear()

    def inject_errors(self, n: int, now: float) -> None:
        """Put ``n`` error frames (a stuff error) on the bus now."""
        rec = error_record(INJECTED_ERROR_ID, INJECTED_ERROR_DATA)
        meta = ERR << 32 | INJECTED_ERROR_ID
        dur = bits.ERROR_FRAME_BITS / self.bitrate
        self.n_injected += n
        for _ in range(n):
            if self.bit_timing:
                self.tx_seq += 1
                self.broker_q.append(Pending(now, -1, self.tx_seq, dur, rec, meta))
            else:
                self.transmit(rec, 0, meta, dur, now)

    # ------------------------------------------------------------------ the bus
    def advance(self, now: float) -> None:
        """Run the emulated bus and the delay line up to ``now``."""
        if self.bit_timing:
            arb = self.arbiter
            while True:
                if arb.busy:
                    done = arb.finish(now)
                    if done is None:
                        break
                    p = done.pending
                    self.transmit(p.frame, 0, p.meta, p.dur_s, done.end_s)
                queues = self._tx_queues()
                if not queues:
                    break
                i = arb.start([q[0] for _, q in queues])
                owner, q = queues[i]
                q.popleft()
                if owner is not None:
                    if not q:
                        self.tx_active.discard(owner)
                    if owner.txfull and len(q) <= TXQ_FRAMES // 2:
                        owner.txfull = False
                        self.on_fifo()
        for due, rec, meta in self.faults.due(now):
            self.round.emit(rec, 0, meta, due)

    def _tx_queues(self) -> list:
        """``(owner, queue)`` of every transmit queue with a frame waiting: the clients' FIFOs,
        the broker's own (injected error frames), and those of clients that have left."""
        queues = [(c, c.txq) for c in self.tx_active]
        if self.broker_q:
            queues.append((None, self.broker_q))
        if self.orphans:
            self.orphans = [q for q in self.orphans if q]
            queues += [(None, q) for q in self.orphans]
        return queues

    def transmit(self, data, off: int, meta: int, dur: float, t_end: float) -> None:
        """A frame has been sent on the bus, ending at ``t_end``: count it, apply faults, emit."""
        self.frames += 1
        if dur:
            self.busy_s += dur
            self.load.add(t_end, dur)
        flags = (meta >> 32) & 0xFF
        if flags & ERR:
            self.n_error_frames += 1
        else:
            k = (meta & 0x1FFFFFFF) | (flags & EXT) << 29
            self.per_id[k] = self.per_id.get(k, 0) + 1
            self.bytes += data[off + 2]
        faults = self.faults
        if faults.drops():
            return
        corrupt = faults.corrupts(flags, data[off + 2])
        if faults.delay_s:
            rec = bytearray(data[off : off + RECORD])
            if corrupt:
                faults.flip(rec, 0)
            faults.delay(rec, meta, t_end)
            return
        o = self.round.emit(data, off, meta, t_end)
        if corrupt:
            faults.flip(self.round.records, o)


__all__ = ["EmulatedBus", "TXQ_FRAMES", "check_record"]
