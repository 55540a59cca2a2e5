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
  counted (``disconnects.stalled``); the rest of the bus goes on. A client that says
  ``lossy`` at hello (a monitor, such as ``rig console``, that must never slow the system under
  test) is the exception: over the mark it loses its oldest frames instead (counted per client,
  ``shed_frames``, and in the statistics, ``lossy_shed_frames``), as a slow SocketCAN
  reader's receive queue overflows.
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

Rooms
-----
This module is the sockets and the control requests. The bus itself (transmit FIFOs, bit
timing, faults, bus time) is :mod:`rig.bus.emulation`, which runs the pure arbiter of
:mod:`rig.bus.arbiter` (equal identifiers go in arrival order); the clients' book is
:mod:`rig.bus.clients`, the bus-level faults :mod:`rig.bus.busfaults`, the load history
:mod:`rig.bus.busload` and the hand-out of each round's frames :mod:`rig.bus.fanout`.
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import json
import os
import select
import signal
import socket
import sys
import time
from pathlib import Path

from rig.bus import wire
from rig.bus.busfaults import local_error_record
from rig.bus.busload import MAX_WINDOW_S
from rig.bus.clients import Conn, match_clients, parse_filters
from rig.bus.emulation import TXQ_FRAMES, EmulatedBus
from rig.bus.control import BusPaths, unix_address
from rig.metrics import helper_writer

RECORD = wire.RECORD
FRAME, CTRL = wire.FRAME, wire.CTRL

#: A receiver's backlog in the broker above which senders are held back.
HWM_BYTES = 256 * 1024
#: Largest single read from a client.
READ_BYTES = 256 * 1024
#: Socket send buffer towards each client.
SNDBUF_BYTES = 256 * 1024
HELLO_TIMEOUT_S = 5.0
DEFAULT_IDLE_S = 3.0
DEFAULT_STALL_S = 2.0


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
        self.started = time.time()
        self.stopping = False
        self.listener: socket.socket | None = None
        self.sock_ino = None
        #: the bus itself: FIFOs, arbitration, bit timing, faults, bus time (no sockets)
        self.bus = EmulatedBus(self.bitrate, self.data_bitrate, self.bit_timing,
                               on_bad=self._bad_frame, on_fifo=self._fifo_changed)
        # statistics of the connections
        self.n_bad = 0
        self.n_bus_off_dropped = 0
        self.disc_closed = 0
        self.disc_stalled = 0
        #: frames lossy receivers lost to their backlog (see the module docstring)
        self.lossy_shed = 0
        self.disc_bad = 0
        self.clients_total = 0
        self.bp_events = 0
        self.bp_s = 0.0
        self.bp_since = None
        self.blocked = False
        self.last_log = {}
        self._writer = None
        self._stats_writes = 0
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
        try:
            self._serve(rpipe)
        finally:
            self._shutdown()
            os.close(rpipe)
            os.close(wpipe)
        return 0

    def _serve(self, rpipe: int) -> None:
        """The select loop: read clients, run the bus, hand out and write frames, until stopped."""
        next_stats = time.monotonic()
        lfd = self.listener.fileno()
        rl: list[int] = []
        bus = self.bus
        while not self.stopping:
            mono = time.monotonic()
            if mono >= next_stats:
                self._write_stats(time.time())
                next_stats = mono + self.stats_period_s
            timeout = self._timeout(mono, next_stats - mono)
            if timeout is None:
                break
            if self.rl_dirty:
                rl = self._read_list(lfd, rpipe)
            wl = [c.fd for c in self.waiting] if self.waiting else []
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
            if self.bit_timing or bus.faults.delayq:
                bus.advance(now)
            if bus.round.metas:
                self._flush()
            if self.touched or w:
                self._write_out(w)
            # bus time of frames sent without bit timing: in idle time, or in batches, so that
            # it never competes with the clients for the CPU while a frame is on its way
            if bus.unaccounted and (not r or len(bus.unaccounted) >= 256):
                bus.account()
            if self.waiting or self.blocked:
                self._check_pressure(time.monotonic())

    def _timeout(self, mono: float, timeout: float) -> float | None:
        """How long select may wait (at most ``timeout``); None: idle long enough, exit now."""
        t_next = self.bus.next_event_s()
        if t_next is not None:
            timeout = min(timeout, t_next - time.time())
        if not self.conns and self.bus.idle:
            left = self.idle_s - (mono - self.idle_since)
            if left <= 0:
                if self._idle_exit():
                    return None
                left = 0.2
            timeout = min(timeout, left)
        if self.blocked:
            timeout = min(timeout, 0.1)
        if self.bus.unaccounted:
            timeout = min(timeout, 0.002)
        return timeout if timeout >= 0 else 0

    def _read_list(self, lfd: int, rpipe: int) -> list[int]:
        """Who may be read: everyone, except senders while the bus holds them back and (bit
        timing) clients whose transmit FIFO is full (until it is half empty)."""
        rl = [lfd, rpipe]
        blocked = self.blocked
        for c in self.conns.values():
            if c.role == "data" and c.hello:
                if not blocked and not c.txfull:
                    rl.append(c.fd)
            else:
                rl.append(c.fd)
        self.rl_dirty = False
        return rl

    def _write_out(self, w: list[int]) -> None:
        """Write to the clients given output this round and those select found writable."""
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
        w, self._writer = self._writer, None
        if w is not None:
            w.close()  # what it holds is written before the last statistics are
        self._write_stats(time.time(), running=False)
        self.log(f"stopped after {self.bus.frames} frames")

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
        self.bus.leave(c)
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
                self.bus.frames_in += k
                return
            if self.bit_timing:
                for off in range(0, n, RECORD):
                    self.bus.frame_in(c, data, off, now)
            else:
                self.bus.frames_direct(c, data, n, now)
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
                    self.bus.frames_in += 1
                elif self.bit_timing:
                    self.bus.frame_in(c, data, off, now)
                else:
                    self.bus.frames_direct(c, data[off:off + RECORD], RECORD, now)
            else:
                self.n_bad += 1
                c.bad += 1
                self.log(f"client {c.id} ({c.name}): record of kind {kind} not expected here", key="kind")
                if not c.hello:
                    self._drop(c, "protocol error before hello")
                    return

    def _fifo_changed(self) -> None:
        """A transmit FIFO filled up or drained to half: who may be read changes."""
        self.rl_dirty = True

    def _bad_frame(self, c: Conn, why: str) -> None:
        self.n_bad += 1
        c.bad += 1
        self.log(f"client {c.id} ({c.name}, pid {c.pid}): bad frame record: {why}", key="bad")

    # ------------------------------------------------------------------ output
    def _flush(self) -> None:
        """Hand this round's frames to every receiver whose rules and filters pass them."""
        self.bus.round.deliver(self.receivers, self.touched)

    def _write(self, c: Conn) -> None:
        try:
            n = c.sock.send(c.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(c, "closed" if exc.errno in (errno.EPIPE, errno.ECONNRESET) else f"error: {exc}")
            return
        if n:
            c.written += n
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
            if c.lossy and len(c.out) > HWM_BYTES:
                self.lossy_shed += c.shed_frames(HWM_BYTES // 2)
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
            filters = parse_filters(msg.get("filters"))
        except ValueError as exc:
            return refuse(str(exc))
        c.role = role
        c.name = str(msg.get("name", ""))[:64]
        c.pid = int(msg.get("pid", 0) or 0)
        c.own = bool(msg.get("own", False))
        c.fdok = bool(msg.get("fd", False))
        c.err = bool(msg.get("err", True))
        c.receive = role == "data" and bool(msg.get("receive", True))
        c.lossy = bool(msg.get("lossy", False))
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
            c.set_filters(msg.get("filters"))
            return None
        if op == "ping":
            return {"ok": True}
        if op == "stats":
            w = msg.get("window_s", 1.0)
            if not isinstance(w, (int, float)) or not 0.01 <= w <= MAX_WINDOW_S:
                raise ValueError(f"window_s: expected a number in [0.01, {MAX_WINDOW_S:g}], got {w!r}")
            return {"ok": True, "stats": self.stats(now, float(w))}
        if op == "clients":
            return {"ok": True, "clients": self.clients(now)}
        if op == "fault":
            return {"ok": True, "faults": self._set_faults(msg)}
        if op == "error_frames":
            n = msg.get("count", 1)
            if not isinstance(n, int) or not 1 <= n <= 10000:
                raise ValueError(f"count: expected an integer 1..10000, got {n!r}")
            self.bus.inject_errors(n, now)
            return {"ok": True, "injected": n}
        if op == "bus_off":
            return self._bus_off(msg, now)
        if op == "stop":
            self.log(f"stop requested by {c.name or 'a client'} (pid {c.pid})")
            self.stopping = True
            return {"ok": True}
        raise ValueError(f"unknown op {op!r} (expected stats, clients, fault, error_frames, bus_off, stop or ping)")

    def _set_faults(self, msg: dict) -> dict:
        faults = self.bus.faults
        if faults.configure(msg):
            self.log(f"faults: {faults.as_dict()}")
        return faults.as_dict()

    def _local_error(self, c: Conn, can_id: int, now: float) -> None:
        """An error frame for one client only (its controller's own state), sequence 0."""
        c.out += local_error_record(can_id, now)
        self.touched.add(c)

    def _bus_off(self, msg: dict, now: float) -> dict:
        target = msg.get("target")
        on = msg.get("on", True)
        if not isinstance(on, bool):
            raise ValueError(f"on: expected true or false, got {on!r}")
        hit = match_clients(self.conns.values(), target)
        for c in hit:
            if c.bus_off == on:
                continue
            c.bus_off = on
            if on:
                self.n_bus_off_dropped += self.bus.bus_off(c)
                self._local_error(c, wire.CAN_ERR_BUSOFF, now)
            else:
                self._local_error(c, wire.CAN_ERR_RESTARTED, now)
            self._send_ctrl(c, {"op": "state", "bus_off": on})
            self.log(f"client {c.id} ({c.name}, pid {c.pid}) forced {'bus-off' if on else 'back on the bus'}")
        return {"ok": True, "clients": [c.id for c in hit], "bus_off": on}

    # ------------------------------------------------------------------ statistics
    def bus_load(self, now: float, window_s: float = 1.0) -> float:
        """Per cent of the last ``window_s`` seconds the bus was busy (10 ms resolution)."""
        return self.bus.load.load_pct(now, window_s)

    def stats(self, now: float, window_s: float = 1.0) -> dict:
        """The statistics: see ``rig.bus`` for the keys."""
        bus = self.bus
        bus.account()
        per_id = {("0x%08X" if k >> 29 else "0x%03X") % (k & 0x1FFFFFFF): v for k, v in sorted(bus.per_id.items())}
        up = now - self.started
        bp = self.bp_s + (time.monotonic() - self.bp_since if self.bp_since is not None else 0.0)
        return {
            "rig": self.paths.rig, "bus": self.paths.bus, "pid": os.getpid(), "running": True,
            "t": now, "started": self.started, "uptime_s": up,
            "bitrate": self.bitrate, "data_bitrate": self.data_bitrate, "bit_timing": self.bit_timing,
            "frames": bus.frames, "frames_in": bus.frames_in, "bytes": bus.bytes, "bits": bus.nbits,
            "busy_s": bus.busy_s, "bus_load_pct": self.bus_load(now, window_s), "load_window_s": window_s,
            "bus_load_avg_pct": 100.0 * bus.busy_s / up if up > 0 else 0.0,
            "per_id": per_id,
            "errors": {
                "error_frames": bus.n_error_frames, "injected_error_frames": bus.n_injected,
                "corrupted": bus.faults.n_corrupted, "dropped": bus.faults.n_dropped, "bad_records": self.n_bad,
                "bus_off_dropped": self.n_bus_off_dropped,
            },
            "clients": sum(1 for c in self.conns.values() if c.role == "data"),
            "clients_total": self.clients_total,
            "disconnects": {"closed": self.disc_closed, "stalled": self.disc_stalled, "refused": self.disc_bad},
            "backpressure": {"events": self.bp_events, "held_s": bp, "active": self.blocked},
            "lossy_shed_frames": self.lossy_shed,
            "pending_frames": bus.pending_frames(self.conns.values()),
            "faults": bus.faults.as_dict(),
        }

    def clients(self, now: float) -> list[dict]:
        return [c.info(now) for c in self.conns.values() if c.role == "data"]

    def _write_stats(self, now: float, running: bool = True) -> None:
        """The statistics file. While serving, a helper process writes it (:class:`WriterProcess`):
        a file write can block on the disk for milliseconds (a trace showed the dcs broker 4.3 ms
        in uninterruptible sleep in this write, once a second, and every frame waited, the time
        master's REF too, so a backup master took over and slots were lost on every node)."""
        st = self.stats(now)
        st["running"] = running
        w = self._writer
        if w is None and running and self._stats_writes:
            # (the first file is written at once; the helper starts with the second, a second in)
            w = self._writer = helper_writer()
        self._stats_writes += 1
        if w is not None:
            if not w.write_file(self.paths.stats, json.dumps(st, indent=1)):
                self.log(f"statistics for {self.paths.stats} dropped (its writer is behind)", key="stats-dropped")
            return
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
    from rig import cpuprofile

    sampler = cpuprofile.from_env()
    try:
        return b.run()
    finally:
        cpuprofile.finish(sampler, f"bus-{a.bus}")


if __name__ == "__main__":
    sys.exit(main())
