"""The broker's book of its clients: one :class:`Conn` per connection, acceptance filters.

Nothing here reads or writes a socket; the broker (:mod:`rig.bus.broker`) does, and keeps a
:class:`Conn` for each connection with what it learnt at hello, its queues and its counters.
"""

from __future__ import annotations

import socket
import time
from collections import deque
from collections.abc import Iterable

from rig.bus import wire


class Conn:
    """One connection to the broker (a data client or a control client)."""

    __slots__ = (
        "sock", "fd", "id", "name", "pid", "role", "hello", "own", "fdok", "err", "receive", "lossy",
        "filters", "cache", "partial", "out", "written", "shed", "asm", "bus_off", "txq", "txfull", "last_progress",
        "full_since", "connected_at", "tx_frames", "rx_frames", "bad",
    )

    def __init__(self, sock: socket.socket, now: float):
        self.sock = sock
        self.fd = sock.fileno()
        self.id = 0
        self.name = ""
        self.pid = 0
        self.role = ""
        self.hello = False
        self.own = False
        self.fdok = False
        self.err = True
        self.receive = False
        #: a monitor that loses its oldest frames rather than hold the bus back (see the broker)
        self.lossy = False
        self.filters: list[tuple[int, int, int]] | None = None
        self.cache: dict[int, bool] = {}
        self.partial = b""
        self.out = bytearray()
        #: bytes of ``out`` written to the socket so far (where the next whole record starts)
        self.written = 0
        #: frames a lossy receiver lost to its backlog
        self.shed = 0
        self.asm = wire.CtrlAssembler()
        self.bus_off = False
        #: the emulated controller's transmit FIFO (:class:`rig.bus.arbiter.Pending` frames)
        self.txq: deque = deque()
        self.txfull = False
        self.last_progress = time.monotonic()
        self.full_since = None
        self.connected_at = now
        self.tx_frames = 0
        self.rx_frames = 0
        self.bad = 0

    def accepts(self, key: int) -> bool:
        """Whether the identifier filters pass ``key`` (= can_id | EXT << 29)."""
        r = self.cache.get(key)
        if r is None:
            can_id = key & 0x1FFFFFFF
            ext = 1 if key >> 29 else 0
            r = False
            for fid, mask, fext in self.filters or ():
                if fext >= 0 and fext != ext:
                    continue
                if (fid ^ can_id) & mask == 0:
                    r = True
                    break
            if len(self.cache) > 4096:
                self.cache.clear()
            self.cache[key] = r
        return r

    def shed_frames(self, keep_bytes: int) -> int:
        """Drop the oldest whole frame records of the backlog until at most ``keep_bytes`` are
        left (the record being written and control parts stay); how many were dropped."""
        out = self.out
        R = wire.RECORD
        head = (-self.written) % R  # the rest of a record the socket took a part of
        excess = (len(out) - keep_bytes) // R + 1
        n = min(excess, (len(out) - head) // R)
        if n <= 0:
            return 0
        kinds = bytes(out[head : head + n * R : R])
        if kinds.count(wire.FRAME) == n:  # the usual case: one slice
            del out[head : head + n * R]
        else:
            kept = bytearray()
            for k in range(n):
                if kinds[k] != wire.FRAME:
                    kept += out[head + k * R : head + (k + 1) * R]
            out[head : head + n * R] = kept
            n = kinds.count(wire.FRAME)
        self.shed += n
        return n

    def set_filters(self, raw) -> None:
        """New acceptance filters from a request (see :func:`parse_filters`)."""
        self.filters = parse_filters(raw)
        self.cache = {}

    def info(self, now: float) -> dict:
        """The client as the ``clients`` request lists it."""
        return {
            "id": self.id, "name": self.name, "pid": self.pid, "receive_own_messages": self.own, "fd": self.fdok,
            "error_frames": self.err, "receive": self.receive, "lossy": self.lossy, "shed_frames": self.shed,
            "filters": [list(f) for f in self.filters] if self.filters else None,
            "bus_off": self.bus_off, "tx_frames": self.tx_frames, "rx_frames": self.rx_frames,
            "bad_records": self.bad, "backlog_frames": len(self.out) // wire.RECORD, "txq_frames": len(self.txq),
            "connected_s": now - self.connected_at,
        }


def parse_filters(raw) -> list[tuple[int, int, int]] | None:
    """Filters from a hello or set_filters request: [[can_id, can_mask, extended(-1/0/1)], ...]."""
    if not raw:
        return None
    out = []
    for f in raw:
        if not (isinstance(f, list) and len(f) == 3 and all(isinstance(x, int) for x in f)):
            raise ValueError(f"filter {f!r}: expected [can_id, can_mask, extended]")
        out.append((f[0] & 0x1FFFFFFF, f[1] & 0x1FFFFFFF, f[2]))
    return out


def match_clients(conns: Iterable[Conn], target) -> list[Conn]:
    """The data clients a request's ``target`` names: a client id, a pid or a client name.

    Raises ValueError naming the clients there are when none matches.
    """
    if isinstance(target, bool) or not isinstance(target, (int, str)) or target == "":
        raise ValueError(f"target: expected a client id, a pid or a client name, got {target!r}")
    data = [c for c in conns if c.role == "data"]
    hit = [c for c in data if (isinstance(target, int) and target in (c.id, c.pid))
           or (isinstance(target, str) and target == c.name)]
    if not hit:
        names = ", ".join(f"{c.id}:{c.name}" for c in data) or "none"
        raise ValueError(f"no client matches {target!r} (clients: {names})")
    return hit


__all__ = ["Conn", "match_clients", "parse_filters"]
