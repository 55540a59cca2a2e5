"""The embedded CAN bus's broker: one process per bus, a single-threaded ``select`` loop.

Run as ``python -m rig.bus.broker --dir RUN_DIR --bus NAME [...]``; clients normally start it
(see :mod:`rig.bus.control`). It listens on ``RUN_DIR/bus-NAME.sock`` (mode 0600) and writes
``bus-NAME.pid``, ``bus-NAME.stats.json`` (every second, atomically replaced) and logs to its
stderr (``bus-NAME.log`` when a client started it).

What the broker guarantees
--------------------------
- **One total order, one timestamp.** Every frame gets one sequence number and one timestamp
  (``time.time()`` at the end of its emulated transmission), written once into the record that
  all receivers get.
- **Acceptance filters in the broker**, as a CAN controller applies them in hardware, with
  python-can's rules (``id & mask == can_id & mask``, optional ``extended``). Error frames pass
  regardless of identifier filters (as with SocketCAN's error mask) unless the client asked to
  ignore them.
- **Own messages** are echoed to their sender only if it asked for ``receive_own_messages``;
  the echo comes when the frame has been transmitted, with the same timestamp as everyone's.
- **No loss.** A receiver whose backlog in the broker exceeds ``HWM_BYTES`` holds every sender
  back: the broker stops reading senders (their sends block) until it has drained. A receiver
  that is over the mark and has taken no data for ``stall_s`` seconds is disconnected and
  counted (``disconnects.stalled``); the rest of the bus goes on.
- **Bit timing** (``--bit-timing on``, the default): each client is a CAN controller with a
  transmit FIFO of ``TXQ_FRAMES`` frames; when the bus is free, the heads of all FIFOs that are
  pending arbitrate by identifier (:mod:`rig.bus.arbiter`), and the winner occupies the bus
  for its length with its actual bit stuffing (:mod:`rig.bus.bits`). A full
  FIFO stops the broker reading that client, so a sender cannot outrun the bus. Frames still
  in a FIFO when its client disconnects are sent all the same, as a controller's queue is.
- **Statistics** and **fault injection** through control requests (:mod:`rig.bus.control`).
- **Idle exit**: ``idle_s`` seconds after the last connection closed and the last pending frame
  was sent, the broker removes its
  socket and pid file (under the bus lock, so that a client starting at that moment either
  reaches this broker or starts a new one) and exits.
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import json
import os
import random
import select
import signal
import socket
import sys
import time
from collections import deque
from pathlib import Path

from rig.bus import bits, wire
from rig.bus.arbiter import Arbiter, Pending, record_bits, record_key
from rig.bus.control import BusPaths, unix_address

RECORD = wire.RECORD
HEAD = wire.HEAD
STAMP = wire.STAMP
FRAME, CTRL = wire.FRAME, wire.CTRL
EXT, RTR, ERR, FD, BRS, ESI = wire.EXT, wire.RTR, wire.ERR, wire.FD, wire.BRS, wire.ESI

#: A receiver's backlog in the broker above which senders are held back.
HWM_BYTES = 256 * 1024
#: Frames a client's emulated CAN controller holds in its transmit FIFO.
TXQ_FRAMES = 64
#: Largest single read from a client.
READ_BYTES = 256 * 1024
#: Socket send buffer towards each client.
SNDBUF_BYTES = 256 * 1024
HELLO_TIMEOUT_S = 5.0
DEFAULT_IDLE_S = 3.0
DEFAULT_STALL_S = 2.0
#: Bins of the bus-load history: 10 ms each, 2 s kept.
BIN_S = 0.01
NBINS = 200

_FD_LEN_OK = frozenset(bits.FD_LENGTHS)


class Conn:
    """One connection to the broker (a data client or a control client)."""

    __slots__ = (
        "sock", "fd", "id", "name", "pid", "role", "hello", "own", "fdok", "err", "receive",
        "filters", "cache", "partial", "out", "asm", "bus_off", "txq", "txfull", "last_progress", "full_since",
        "connected_at", "tx_frames", "rx_frames", "bad",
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
        self.filters: list[tuple[int, int, int]] | None = None
        self.cache: dict[int, bool] = {}
        self.partial = b""
        self.out = bytearray()
        self.asm = wire.CtrlAssembler()
        self.bus_off = False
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


def _parse_filters(raw) -> list[tuple[int, int, int]] | None:
    """Filters from a hello or set_filters request: [[can_id, can_mask, extended(-1/0/1)], ...]."""
    if not raw:
        return None
    out = []
    for f in raw:
        if not (isinstance(f, list) and len(f) == 3 and all(isinstance(x, int) for x in f)):
            raise ValueError(f"filter {f!r}: expected [can_id, can_mask, extended]")
        out.append((f[0] & 0x1FFFFFFF, f[1] & 0x1FFFFFFF, f[2]))
    return out


class Broker:
    """The broker of one bus. See the module docstring for what it guarantees."""

    def __init__(self, paths: BusPaths, *, bitrate: int = 500_000, data_bitrate: int = 2_000_000,
                 bit_timing: bool = True, idle_s: float = DEFAULT_IDLE_S, stall_s: float = DEFAULT_STALL_S,
                 locked: bool = False, stats_period_s: float = 1.0):
        self.paths = paths
        self.bitrate = int(bitrate)
        self.data_bitrate = int(data_bitrate)
        self.bit_timing = bool(bit_timing)
        self.idle_s = float(idle_s)
        self.stall_s = float(stall_s)
        self.locked = locked
        self.stats_period_s = stats_period_s
        self.conns: dict[int, Conn] = {}
        self.receivers: list[Conn] = []
        #: connections given output this round, and connections with output left to write
        self.touched: set[Conn] = set()
        self.waiting: set[Conn] = set()
        self.rl_dirty = True
        self.next_id = 1
        self.seq = 0
        self.started = time.time()
        self.stopping = False
        self.listener: socket.socket | None = None
        self.sock_ino = None
        # round buffer: records emitted in this loop iteration, and their meta words
        self.R = bytearray()
        self.metas: list[int] = []
        self.round_srcs: set[int] = set()
        self.round_flags = 0
        # bus emulation: the arbiter decides order and times, the queues hold Pending frames
        self.arbiter = Arbiter()
        self.tx_seq = 0
        self.broker_q: deque = deque()
        self.orphans: list[deque] = []
        #: clients with frames in their transmit FIFO
        self.tx_active: set[Conn] = set()
        # faults
        self.drop_pct = 0.0
        self.corrupt_pct = 0.0
        self.delay_s = 0.0
        self.seed = None
        self.rng = random.Random()
        self.delayq: deque = deque()
        self.last_due = 0.0
        self.unaccounted: list = []
        # statistics
        self.frames = 0
        self.frames_in = 0
        self.bytes = 0
        self.nbits = 0
        self.busy_s = 0.0
        self.per_id: dict[int, int] = {}
        self.n_error_frames = 0
        self.n_injected = 0
        self.n_corrupted = 0
        self.n_dropped = 0
        self.n_bad = 0
        self.n_bus_off_dropped = 0
        self.disc_closed = 0
        self.disc_stalled = 0
        self.disc_bad = 0
        self.clients_total = 0
        self.bp_events = 0
        self.bp_s = 0.0
        self.bp_since = None
        self.blocked = False
        self.bins = [0.0] * NBINS
        self.bin_ids = [-1] * NBINS
        self.last_log = {}
        self.idle_since = time.monotonic()

    # ------------------------------------------------------------------ logging
    def log(self, msg: str, key: str | None = None) -> None:
        """One line on stderr; with ``key``, at most once a second per key."""
        if key is not None:
            now = time.monotonic()
            if now - self.last_log.get(key, -10.0) < 1.0:
                return
            self.last_log[key] = now
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
        try:
            sys.stderr.write(f"{stamp} rigbus {self.paths.rig}/{self.paths.bus}[{os.getpid()}]: {msg}\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass

    # ------------------------------------------------------------------ setup / teardown
    def _bind(self) -> None:
        path = self.paths.sock
        os.umask(0o077)
        if path.exists():
            # a live broker answers; a stale socket (a killed broker) refuses
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                with unix_address(path) as addr:
                    probe.connect(addr)
                raise SystemExit(f"rigbus {self.paths.rig}/{self.paths.bus}: a broker is already running at {path}")
            except (ConnectionRefusedError, FileNotFoundError):
                try:
                    path.unlink()
                except FileNotFoundError:
                    pass
            finally:
                probe.close()
        ls = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        with unix_address(path) as addr:
            ls.bind(addr)
        os.chmod(path, 0o600)
        self.sock_ino = os.stat(path).st_ino
        ls.listen(128)
        ls.setblocking(False)
        self.listener = ls
        tmp = self.paths.pid.with_suffix(".pid.tmp")
        tmp.write_text(f"{os.getpid()}\n")
        os.replace(tmp, self.paths.pid)

    def _unlink_own(self) -> None:
        try:
            if os.stat(self.paths.sock).st_ino == self.sock_ino:
                self.paths.sock.unlink()
        except FileNotFoundError:
            pass
        try:
            if self.paths.pid.read_text().strip() == str(os.getpid()):
                self.paths.pid.unlink()
        except (FileNotFoundError, ValueError):
            pass

    def _try_lock(self, wait_s: float):
        f = open(self.paths.lock, "a+b")
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return f
            except BlockingIOError:
                if time.monotonic() > deadline:
                    f.close()
                    return None
                time.sleep(0.005)

    # ------------------------------------------------------------------ main loop
    def run(self) -> int:
        """Serve until idle or stopped. Returns the exit code."""
        lk = None
        if not self.locked:
            lk = self._try_lock(5.0)
            if lk is None:
                self.log("the bus lock is held by another process; not starting")
                return 1
        try:
            self._bind()
        except SystemExit as exc:
            self.log(str(exc))
            return 1
        finally:
            if lk is not None:
                fcntl.flock(lk, fcntl.LOCK_UN)
                lk.close()
        rpipe, wpipe = os.pipe()
        os.set_blocking(rpipe, False)
        os.set_blocking(wpipe, False)
        signal.set_wakeup_fd(wpipe)
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            signal.signal(sig, self._on_signal)
        signal.signal(signal.SIGPIPE, signal.SIG_IGN)
        if self.bit_timing:
            _low_timer_slack()
        self.log(f"serving {self.paths.sock} at {self.bitrate} bit/s, bit timing {'on' if self.bit_timing else 'off'}")
        next_stats = time.monotonic()
        lfd = self.listener.fileno()
        rl: list[int] = []
        try:
            while not self.stopping:
                mono = time.monotonic()
                if mono >= next_stats:
                    self._write_stats(time.time())
                    next_stats = mono + self.stats_period_s
                timeout = next_stats - mono
                on_bus = self.arbiter.current
                if on_bus is not None or self.delayq:
                    now = time.time()
                    if on_bus is not None:
                        timeout = min(timeout, on_bus.end_s - now)
                    if self.delayq:
                        timeout = min(timeout, self.delayq[0][0] - now)
                if not self.conns and on_bus is None and not self.delayq and not any(self.orphans):
                    left = self.idle_s - (mono - self.idle_since)
                    if left <= 0:
                        if self._idle_exit():
                            break
                        left = 0.2
                    timeout = min(timeout, left)
                if self.blocked:
                    timeout = min(timeout, 0.1)
                if self.unaccounted:
                    timeout = min(timeout, 0.002)
                if self.rl_dirty:
                    # who may be read: everyone, except senders while the bus holds them back and
                    # (bit timing) clients whose transmit FIFO is full (until it is half empty)
                    rl = [lfd, rpipe]
                    blocked = self.blocked
                    for c in self.conns.values():
                        if c.role == "data" and c.hello:
                            if not blocked and not c.txfull:
                                rl.append(c.fd)
                        else:
                            rl.append(c.fd)
                    self.rl_dirty = False
                wl = [c.fd for c in self.waiting] if self.waiting else []
                if timeout < 0:
                    timeout = 0
                try:
                    r, w, _ = select.select(rl, wl, [], timeout)
                except InterruptedError:
                    continue
                now = time.time()
                for fd in r:
                    if fd == rpipe:
                        try:
                            os.read(rpipe, 512)
                        except BlockingIOError:
                            pass
                    elif fd == lfd:
                        self._accept(now)
                    else:
                        c = self.conns.get(fd)
                        if c is not None:
                            self._read(c, now)
                if self.bit_timing or self.delayq:
                    self._advance(now)
                if self.metas:
                    self._flush()
                if self.touched or w:
                    touched = self.touched
                    for fd in w:
                        c = self.conns.get(fd)
                        if c is not None:
                            touched.add(c)
                    waiting = self.waiting
                    conns = self.conns
                    for c in touched:
                        if c.out and conns.get(c.fd) is c:
                            self._write(c)
                            if c.out and conns.get(c.fd) is c:
                                waiting.add(c)
                            else:
                                waiting.discard(c)
                        else:
                            waiting.discard(c)
                    touched.clear()
                # bus time of frames sent without bit timing: in idle time, or in batches, so that
                # it never competes with the clients for the CPU while a frame is on its way
                if self.unaccounted and (not r or len(self.unaccounted) >= 256):
                    self._account()
                if self.waiting or self.blocked:
                    self._check_pressure(time.monotonic())
        finally:
            self._shutdown()
            os.close(rpipe)
            os.close(wpipe)
        return 0

    def _on_signal(self, signum, frame) -> None:
        self.stopping = True

    def _idle_exit(self) -> bool:
        """Exit if still idle, under the bus lock. False: a client arrived, or the lock is busy."""
        lk = self._try_lock(0.5)
        if lk is None:
            return False
        try:
            self._accept(time.time())
            if self.conns:
                self.idle_since = time.monotonic()
                return False
            self._unlink_own()
            self.listener.close()
            self.listener = None
            self.log(f"idle for {self.idle_s:g} s with no client: exiting")
            return True
        finally:
            fcntl.flock(lk, fcntl.LOCK_UN)
            lk.close()

    def _shutdown(self) -> None:
        for c in list(self.conns.values()):
            try:
                c.sock.close()
            except OSError:
                pass
        self.conns.clear()
        self.receivers = []
        if self.listener is not None:
            lk = self._try_lock(1.0)
            try:
                self._unlink_own()
                self.listener.close()
                self.listener = None
            finally:
                if lk is not None:
                    fcntl.flock(lk, fcntl.LOCK_UN)
                    lk.close()
        self._write_stats(time.time(), running=False)
        self.log(f"stopped after {self.frames} frames")

    # ------------------------------------------------------------------ connections
    def _accept(self, now: float) -> None:
        while True:
            try:
                s, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.log(f"accept failed: {exc}", key="accept")
                return
            s.setblocking(False)
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF_BYTES)
            except OSError:
                pass
            c = Conn(s, now)
            self.conns[c.fd] = c
            self.rl_dirty = True

    def _drop(self, c: Conn, why: str) -> None:
        if self.conns.pop(c.fd, None) is None:
            return
        self.rl_dirty = True
        self.waiting.discard(c)
        if c in self.receivers:
            self.receivers.remove(c)
        self.tx_active.discard(c)
        if c.role == "data" and c.txq:
            # frames a controller has queued still go out after its socket closed
            self.orphans.append(c.txq)
        if why == "stalled":
            self.disc_stalled += 1
        elif why == "closed" or why.startswith("error"):
            if c.role == "data":
                self.disc_closed += 1
        else:
            self.disc_bad += 1  # refused at hello, or a protocol error
        if why not in ("closed",):
            self.log(f"client {c.id} ({c.name}, pid {c.pid}) disconnected: {why}")
        try:
            c.sock.close()
        except OSError:
            pass
        if not self.conns:
            self.idle_since = time.monotonic()

    def _read(self, c: Conn, now: float) -> None:
        want = READ_BYTES
        if c.role == "data" and self.bit_timing:
            want = max(RECORD, (TXQ_FRAMES - len(c.txq)) * RECORD)
        try:
            data = c.sock.recv(want)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(c, "closed" if exc.errno in (errno.ECONNRESET, errno.EPIPE) else f"error: {exc}")
            return
        if not data:
            self._drop(c, "closed")
            return
        if c.partial:
            data = c.partial + data
            c.partial = b""
        n = len(data) - len(data) % RECORD
        if n != len(data):
            c.partial = data[n:]
        if not n:
            return
        kinds = data[0:n:RECORD]
        if c.role == "data" and c.hello and kinds.count(FRAME) == len(kinds):
            if c.bus_off:
                k = n // RECORD
                self.n_bus_off_dropped += k
                self.frames_in += k
                return
            if self.bit_timing:
                for off in range(0, n, RECORD):
                    self._frame_in(c, data, off, now)
            else:
                self._frames_direct(c, data, n, now)
            return
        for off in range(0, n, RECORD):
            if self.conns.get(c.fd) is not c:
                return
            kind = data[off]
            if kind == CTRL:
                msg = c.asm.feed(data, off)
                if msg is not None:
                    self._control(c, msg, now)
            elif kind == FRAME and c.role == "data" and c.hello:
                if c.bus_off:
                    self.n_bus_off_dropped += 1
                    self.frames_in += 1
                elif self.bit_timing:
                    self._frame_in(c, data, off, now)
                else:
                    self._frames_direct(c, data[off:off + RECORD], RECORD, now)
            else:
                self.n_bad += 1
                c.bad += 1
                self.log(f"client {c.id} ({c.name}): record of kind {kind} not expected here", key="kind")
                if not c.hello:
                    self._drop(c, "protocol error before hello")
                    return

    def _check(self, c: Conn, flags: int, ln: int, dlc: int, cid: int) -> str | None:
        """Why a frame record is malformed (None: it is fine)."""
        if flags & ~0x3F:
            return f"unknown flags 0x{flags:02X}"
        if flags & (EXT | ERR):
            if cid > 0x1FFFFFFF:
                return f"identifier 0x{cid:X} > 0x1FFFFFFF"
        elif cid > 0x7FF:
            return f"standard identifier 0x{cid:X} > 0x7FF"
        if flags & FD:
            if not c.fdok:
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

    def _duration(self, flags: int, cid: int, dlc: int, payload: bytes) -> float:
        """Seconds the frame occupies the bus (and count its bits)."""
        nom, dat = record_bits(flags, cid, dlc, payload)
        self.nbits += nom + dat
        return bits.bits_time_s(nom, dat, bool(flags & BRS), self.bitrate, self.data_bitrate)

    def _frames_direct(self, c: Conn, data, n: int, now: float) -> None:
        """No bit timing: the frames of one read are transmitted at once, in order.

        Their bus time (bit stuffing) only feeds the statistics, so it is computed later, off
        the latency path (:meth:`_account`). Plain classical frames with no fault active take
        an inlined path; everything else goes through :meth:`_transmit`.
        """
        unpack = HEAD.unpack_from
        src = c.id
        later = self.unaccounted
        fast = not (self.drop_pct or self.corrupt_pct or self.delay_s)
        R = self.R
        metas = self.metas
        per_id = self.per_id
        pack = STAMP.pack_into
        seq = self.seq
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
            why = self._check(c, flags, ln, dlc, cid)
            if why is not None:
                self._bad_frame(c, why)
                seq = self.seq
                continue
            c.tx_frames += 1
            later.append((flags, cid, dlc, data[off + 24 : off + 24 + ln], now))
            self._transmit(data, off, src << 40 | flags << 32 | cid, 0.0, now)
            seq = self.seq
        if k:
            self._fast_done(src, k, nbytes, seq, c)

    def _fast_done(self, src: int, k: int, nbytes: int, seq: int, c: Conn) -> None:
        """Book ``k`` frames that took the inlined path of :meth:`_frames_direct`."""
        self.seq = seq
        self.frames += k
        self.frames_in += k
        self.bytes += nbytes
        c.tx_frames += k
        self.round_srcs.add(src)

    def _account(self) -> None:
        """Add the bus time of frames sent without bit timing to the statistics."""
        later = self.unaccounted
        if not later:
            return
        bins, ids = self.bins, self.bin_ids
        busy = 0.0
        for flags, cid, dlc, payload, t_end in later:
            dur = self._duration(flags, cid, dlc, payload)
            busy += dur
            b = int(t_end / BIN_S)
            j = b % NBINS
            if ids[j] != b:
                ids[j] = b
                bins[j] = 0.0
            bins[j] += dur
        self.busy_s += busy
        later.clear()

    def _frame_in(self, c: Conn, data, off: int, now: float) -> None:
        """Bit timing: queue a frame in the client's transmit FIFO."""
        kind, flags, ln, dlc, cid = HEAD.unpack_from(data, off)
        self.frames_in += 1
        why = self._check(c, flags, ln, dlc, cid)
        if why is not None:
            self._bad_frame(c, why)
            return
        c.tx_frames += 1
        dur = self._duration(flags, cid, dlc, bytes(data[off + 24 : off + 24 + ln]))
        self.tx_seq += 1
        c.txq.append(Pending(now, record_key(flags, cid), self.tx_seq, dur, bytes(data[off : off + RECORD]),
                             c.id << 40 | flags << 32 | cid))
        self.tx_active.add(c)
        if not c.txfull and len(c.txq) >= TXQ_FRAMES:
            c.txfull = True
            self.rl_dirty = True

    def _bad_frame(self, c: Conn, why: str) -> None:
        self.n_bad += 1
        c.bad += 1
        self.log(f"client {c.id} ({c.name}, pid {c.pid}): bad frame record: {why}", key="bad")

    # ------------------------------------------------------------------ the bus
    def _advance(self, now: float) -> None:
        """Run the emulated bus and the delay line up to ``now``."""
        if self.bit_timing:
            arb = self.arbiter
            while True:
                if arb.busy:
                    done = arb.finish(now)
                    if done is None:
                        break
                    p = done.pending
                    self._transmit(p.frame, 0, p.meta, p.dur_s, done.end_s)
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
                        self.rl_dirty = True
        while self.delayq and self.delayq[0][0] <= now:
            due, rec, meta = self.delayq.popleft()
            self._emit(rec, 0, meta, due)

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

    def _transmit(self, data, off: int, meta: int, dur: float, t_end: float) -> None:
        """A frame has been sent on the bus, ending at ``t_end``: count it, apply faults, emit."""
        self.frames += 1
        if dur:
            self.busy_s += dur
            b = int(t_end / BIN_S)
            j = b % NBINS
            if self.bin_ids[j] != b:
                self.bin_ids[j] = b
                self.bins[j] = 0.0
            self.bins[j] += dur
        flags = (meta >> 32) & 0xFF
        if flags & ERR:
            self.n_error_frames += 1
        else:
            k = (meta & 0x1FFFFFFF) | (flags & EXT) << 29
            self.per_id[k] = self.per_id.get(k, 0) + 1
            self.bytes += data[off + 2]
        if self.drop_pct and self.rng.random() * 100.0 < self.drop_pct:
            self.n_dropped += 1
            return
        corrupt = bool(self.corrupt_pct) and not flags & ERR and data[off + 2] > 0 and \
            self.rng.random() * 100.0 < self.corrupt_pct
        if self.delay_s:
            rec = bytearray(data[off : off + RECORD])
            if corrupt:
                self._flip(rec, 0)
            due = max(t_end + self.delay_s, self.last_due)
            self.last_due = due
            self.delayq.append((due, rec, meta))
            return
        o = self._emit(data, off, meta, t_end)
        if corrupt:
            self._flip(self.R, o)

    def _flip(self, buf: bytearray, off: int) -> None:
        n = buf[off + 2]
        bit = self.rng.randrange(n * 8)
        buf[off + 24 + (bit >> 3)] ^= 1 << (bit & 7)
        self.n_corrupted += 1

    def _emit(self, data, off: int, meta: int, ts: float) -> int:
        """Append one frame to this round's output, stamped; return its offset in the round."""
        R = self.R
        o = len(R)
        R += data[off : off + RECORD] if (off or len(data) != RECORD) else data
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        STAMP.pack_into(R, o + 8, ts, meta >> 40, 0, self.seq)
        self.metas.append(meta)
        self.round_srcs.add(meta >> 40)
        self.round_flags |= (meta >> 32) & 0xFF
        return o

    def _flush(self) -> None:
        """Hand this round's frames to every receiver whose rules and filters pass them."""
        metas = self.metas
        if not metas:
            return
        R = self.R
        srcs = self.round_srcs
        rflags = self.round_flags
        with memoryview(R) as mv:
            for c in self.receivers:
                if c.bus_off:
                    continue
                if (c.filters is None and (c.own or c.id not in srcs) and (c.fdok or not rflags & FD)
                        and (c.err or not rflags & ERR)):
                    c.out += mv
                    c.rx_frames += len(metas)
                    self.touched.add(c)
                    continue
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
                c.rx_frames += k
                if k:
                    self.touched.add(c)
        R.clear()
        metas.clear()
        srcs.clear()
        self.round_flags = 0

    def _write(self, c: Conn) -> None:
        try:
            n = c.sock.send(c.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(c, "closed" if exc.errno in (errno.EPIPE, errno.ECONNRESET) else f"error: {exc}")
            return
        if n:
            c.last_progress = time.monotonic()
            if n == len(c.out):
                c.out.clear()
            else:
                del c.out[:n]

    def _check_pressure(self, mono: float) -> None:
        """Hold senders back while a receiver is over the mark; drop one stalled beyond the bound."""
        blocked = False
        for c in list(self.waiting):
            if not c.receive:
                continue
            if len(c.out) > HWM_BYTES:
                if c.full_since is None:
                    c.full_since = mono
                # stalled: holding the bus back, and no data taken, for the whole bound
                if mono - max(c.full_since, c.last_progress) > self.stall_s:
                    self.log(f"client {c.id} ({c.name}, pid {c.pid}) took no data for {self.stall_s:g} s "
                             f"with {len(c.out) // RECORD} frames waiting: disconnecting it")
                    self._drop(c, "stalled")
                    continue
                blocked = True
            else:
                c.full_since = None
        if blocked and not self.blocked:
            self.bp_events += 1
            self.bp_since = mono
        elif not blocked and self.blocked and self.bp_since is not None:
            self.bp_s += mono - self.bp_since
            self.bp_since = None
        if blocked != self.blocked:
            self.rl_dirty = True
        self.blocked = blocked

    # ------------------------------------------------------------------ control
    def _send_ctrl(self, c: Conn, obj: dict, serial: int = 0) -> None:
        c.out += wire.ctrl_records(obj, serial)
        self.touched.add(c)

    def _control(self, c: Conn, msg: dict, now: float) -> None:
        op = msg.get("op")
        if not c.hello:
            if op != "hello":
                self._send_ctrl(c, {"ok": False, "error": f"expected a hello first, got {op!r}"})
                self._write(c)
                self._drop(c, "protocol error before hello")
                return
            self._hello(c, msg, now)
            return
        try:
            reply = self._request(c, msg, now)
        except (ValueError, TypeError, KeyError) as exc:
            reply = {"ok": False, "error": str(exc)}
        if reply is not None:
            self._send_ctrl(c, reply, 1)

    def _hello(self, c: Conn, msg: dict, now: float) -> None:
        def refuse(why: str) -> None:
            self._send_ctrl(c, {"ok": False, "error": why})
            self._write(c)
            self._drop(c, "refused")

        if msg.get("v") != wire.PROTOCOL_VERSION:
            return refuse(f"protocol version {msg.get('v')!r}, this broker speaks {wire.PROTOCOL_VERSION}")
        role = msg.get("role", "data")
        if role not in ("data", "control"):
            return refuse(f"role {role!r}: expected 'data' or 'control'")
        for key, have in (("bitrate", self.bitrate), ("data_bitrate", self.data_bitrate), ("bit_timing", self.bit_timing)):
            want = msg.get(key)
            if want is not None and want != have:
                return refuse(f"{key} {want!r} asked, the bus runs with {have!r} (broker pid {os.getpid()})")
        try:
            filters = _parse_filters(msg.get("filters"))
        except ValueError as exc:
            return refuse(str(exc))
        c.role = role
        c.name = str(msg.get("name", ""))[:64]
        c.pid = int(msg.get("pid", 0) or 0)
        c.own = bool(msg.get("own", False))
        c.fdok = bool(msg.get("fd", False))
        c.err = bool(msg.get("err", True))
        c.receive = role == "data" and bool(msg.get("receive", True))
        c.filters = filters
        c.hello = True
        self.rl_dirty = True
        if role == "data":
            c.id = self._new_id()
            self.clients_total += 1
            if c.receive:
                self.receivers.append(c)
        self._send_ctrl(c, {
            "ok": True, "op": "welcome", "client": c.id, "broker_pid": os.getpid(), "epoch": self.started,
            "bitrate": self.bitrate, "data_bitrate": self.data_bitrate, "bit_timing": self.bit_timing,
        })

    def _new_id(self) -> int:
        used = {c.id for c in self.conns.values()}
        while True:
            i = self.next_id
            self.next_id = self.next_id % 65535 + 1
            if i not in used:
                return i

    def _request(self, c: Conn, msg: dict, now: float) -> dict | None:
        op = msg.get("op")
        if op == "set_filters":
            c.filters = _parse_filters(msg.get("filters"))
            c.cache = {}
            return None
        if op == "ping":
            return {"ok": True}
        if op == "stats":
            w = msg.get("window_s", 1.0)
            if not isinstance(w, (int, float)) or not 0.01 <= w <= BIN_S * (NBINS - 1):
                raise ValueError(f"window_s: expected a number in [0.01, {BIN_S * (NBINS - 1):g}], got {w!r}")
            return {"ok": True, "stats": self.stats(now, float(w))}
        if op == "clients":
            return {"ok": True, "clients": self.clients(now)}
        if op == "fault":
            return {"ok": True, "faults": self._set_faults(msg)}
        if op == "error_frames":
            n = msg.get("count", 1)
            if not isinstance(n, int) or not 1 <= n <= 10000:
                raise ValueError(f"count: expected an integer 1..10000, got {n!r}")
            self._inject_errors(n, now)
            return {"ok": True, "injected": n}
        if op == "bus_off":
            return self._bus_off(msg, now)
        if op == "stop":
            self.log(f"stop requested by {c.name or 'a client'} (pid {c.pid})")
            self.stopping = True
            return {"ok": True}
        raise ValueError(f"unknown op {op!r} (expected stats, clients, fault, error_frames, bus_off, stop or ping)")

    def _set_faults(self, msg: dict) -> dict:
        if msg.get("clear"):
            self.drop_pct = self.corrupt_pct = self.delay_s = 0.0
        new = {}
        for key in ("drop_pct", "corrupt_pct"):
            if key in msg:
                v = msg[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 100:
                    raise ValueError(f"{key}: expected a number in [0, 100], got {v!r}")
                new[key] = float(v)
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
        if new or msg.get("clear"):
            self.log(f"faults: {self.faults()}")
        return self.faults()

    def faults(self) -> dict:
        return {"drop_pct": self.drop_pct, "corrupt_pct": self.corrupt_pct,
                "delay_ms": self.delay_s * 1000.0, "seed": self.seed}

    def _error_record(self, can_id: int, data: bytes) -> bytes:
        return wire.frame_record(can_id, ERR, len(data), data)

    def _inject_errors(self, n: int, now: float) -> None:
        rec = self._error_record(wire.CAN_ERR_PROT | wire.CAN_ERR_BUSERROR,
                                 bytes([0, 0, wire.CAN_ERR_PROT_STUFF, 0, 0, 0, 0, 0]))
        meta = ERR << 32 | (wire.CAN_ERR_PROT | wire.CAN_ERR_BUSERROR)
        dur = bits.ERROR_FRAME_BITS / self.bitrate
        self.n_injected += n
        for _ in range(n):
            if self.bit_timing:
                self.tx_seq += 1
                self.broker_q.append(Pending(now, -1, self.tx_seq, dur, rec, meta))
            else:
                self._transmit(rec, 0, meta, dur, now)

    def _local_error(self, c: Conn, can_id: int, now: float) -> None:
        """An error frame for one client only (its controller's own state), sequence 0."""
        rec = bytearray(self._error_record(can_id, bytes(8)))
        STAMP.pack_into(rec, 8, now, 0, 0, 0)
        c.out += rec
        self.touched.add(c)

    def _bus_off(self, msg: dict, now: float) -> dict:
        target = msg.get("target")
        on = msg.get("on", True)
        if not isinstance(on, bool):
            raise ValueError(f"on: expected true or false, got {on!r}")
        if isinstance(target, bool) or not isinstance(target, (int, str)) or target == "":
            raise ValueError(f"target: expected a client id, a pid or a client name, got {target!r}")
        hit = [c for c in self.conns.values() if c.role == "data" and (
            (isinstance(target, int) and target in (c.id, c.pid)) or (isinstance(target, str) and target == c.name))]
        if not hit:
            names = ", ".join(f"{c.id}:{c.name}" for c in self.conns.values() if c.role == "data") or "none"
            raise ValueError(f"no client matches {target!r} (clients: {names})")
        for c in hit:
            if c.bus_off == on:
                continue
            c.bus_off = on
            if on:
                if c.txq:
                    self.n_bus_off_dropped += len(c.txq)
                    c.txq.clear()
                self.tx_active.discard(c)
                if c.txfull:
                    c.txfull = False
                    self.rl_dirty = True
                self._local_error(c, wire.CAN_ERR_BUSOFF, now)
            else:
                self._local_error(c, wire.CAN_ERR_RESTARTED, now)
            self._send_ctrl(c, {"op": "state", "bus_off": on})
            self.log(f"client {c.id} ({c.name}, pid {c.pid}) forced {'bus-off' if on else 'back on the bus'}")
        return {"ok": True, "clients": [c.id for c in hit], "bus_off": on}

    # ------------------------------------------------------------------ statistics
    def bus_load(self, now: float, window_s: float = 1.0) -> float:
        """Per cent of the last ``window_s`` seconds the bus was busy (10 ms resolution)."""
        b_now = int(now / BIN_S)
        nb = max(1, int(round(window_s / BIN_S)))
        first = b_now - nb + 1
        busy = 0.0
        for j in range(NBINS):
            if first <= self.bin_ids[j] <= b_now:
                busy += self.bins[j]
        span = now - first * BIN_S
        return 100.0 * busy / span if span > 0 else 0.0

    def stats(self, now: float, window_s: float = 1.0) -> dict:
        """The statistics: see ``rig.bus`` for the keys."""
        self._account()
        per_id = {("0x%08X" if k >> 29 else "0x%03X") % (k & 0x1FFFFFFF): v for k, v in sorted(self.per_id.items())}
        up = now - self.started
        bp = self.bp_s + (time.monotonic() - self.bp_since if self.bp_since is not None else 0.0)
        return {
            "rig": self.paths.rig, "bus": self.paths.bus, "pid": os.getpid(), "running": True,
            "t": now, "started": self.started, "uptime_s": up,
            "bitrate": self.bitrate, "data_bitrate": self.data_bitrate, "bit_timing": self.bit_timing,
            "frames": self.frames, "frames_in": self.frames_in, "bytes": self.bytes, "bits": self.nbits,
            "busy_s": self.busy_s, "bus_load_pct": self.bus_load(now, window_s), "load_window_s": window_s,
            "bus_load_avg_pct": 100.0 * self.busy_s / up if up > 0 else 0.0,
            "per_id": per_id,
            "errors": {
                "error_frames": self.n_error_frames, "injected_error_frames": self.n_injected,
                "corrupted": self.n_corrupted, "dropped": self.n_dropped, "bad_records": self.n_bad,
                "bus_off_dropped": self.n_bus_off_dropped,
            },
            "clients": sum(1 for c in self.conns.values() if c.role == "data"),
            "clients_total": self.clients_total,
            "disconnects": {"closed": self.disc_closed, "stalled": self.disc_stalled, "refused": self.disc_bad},
            "backpressure": {"events": self.bp_events, "held_s": bp, "active": self.blocked},
            "pending_frames": sum(len(c.txq) for c in self.conns.values()) + sum(len(q) for q in self.orphans)
            + (1 if self.arbiter.busy else 0) + len(self.delayq),
            "faults": self.faults(),
        }

    def clients(self, now: float) -> list[dict]:
        out = []
        for c in self.conns.values():
            if c.role != "data":
                continue
            out.append({
                "id": c.id, "name": c.name, "pid": c.pid, "receive_own_messages": c.own, "fd": c.fdok,
                "error_frames": c.err, "receive": c.receive,
                "filters": [list(f) for f in c.filters] if c.filters else None,
                "bus_off": c.bus_off, "tx_frames": c.tx_frames, "rx_frames": c.rx_frames,
                "bad_records": c.bad, "backlog_frames": len(c.out) // RECORD, "txq_frames": len(c.txq),
                "connected_s": now - c.connected_at,
            })
        return out

    def _write_stats(self, now: float, running: bool = True) -> None:
        st = self.stats(now)
        st["running"] = running
        tmp = self.paths.stats.with_name(self.paths.stats.name + f".{os.getpid()}.tmp")
        try:
            tmp.write_text(json.dumps(st, indent=1))
            os.replace(tmp, self.paths.stats)
        except OSError as exc:
            self.log(f"cannot write {self.paths.stats}: {exc}", key="stats")


def _low_timer_slack() -> None:
    """Ask Linux for 1 ns timer slack (default 50 us), so an emulated frame ends on time.

    Frames are stamped with their computed end of transmission in any case; this only makes
    their delivery closer to it. Best effort: nothing happens where prctl is missing.
    """
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError, TypeError):
        pass


def _env_float(name: str, default: float) -> float:
    v = os.environ.get(name)
    if not v:
        return default
    try:
        return float(v)
    except ValueError:
        return default


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rig.bus.broker", description="The embedded CAN bus's broker for one bus.")
    ap.add_argument("--dir", required=True, help="the rig's run directory (mode 0700)")
    ap.add_argument("--bus", required=True, help="bus name (the socket is bus-NAME.sock)")
    ap.add_argument("--rig", default="", help="rig name, for messages and statistics")
    ap.add_argument("--bitrate", type=int, default=500_000, help="nominal bit rate, bit/s")
    ap.add_argument("--data-bitrate", type=int, default=2_000_000, help="CAN FD data bit rate, bit/s")
    ap.add_argument("--bit-timing", choices=("on", "off"), default="on", help="emulate frame length and arbitration")
    ap.add_argument("--idle-s", type=float, default=_env_float("RIG_BUS_IDLE_S", DEFAULT_IDLE_S),
                    help="exit this long after the last client left ($RIG_BUS_IDLE_S)")
    ap.add_argument("--stall-s", type=float, default=_env_float("RIG_BUS_STALL_S", DEFAULT_STALL_S),
                    help="disconnect a receiver that took no data this long while holding the bus back ($RIG_BUS_STALL_S)")
    ap.add_argument("--locked", action="store_true", help="the starting client holds the bus lock")
    a = ap.parse_args(argv)
    if a.bitrate <= 0 or a.data_bitrate <= 0:
        print("error: --bitrate and --data-bitrate must be positive", file=sys.stderr)
        return 2
    d = Path(a.dir)
    if not d.is_dir():
        print(f"error: --dir {d}: no such directory", file=sys.stderr)
        return 2
    p = BusPaths(a.rig or d.name, a.bus, d)
    b = Broker(p, bitrate=a.bitrate, data_bitrate=a.data_bitrate, bit_timing=a.bit_timing == "on",
               idle_s=a.idle_s, stall_s=a.stall_s, locked=a.locked)
    return b.run()


if __name__ == "__main__":
    sys.exit(main())
