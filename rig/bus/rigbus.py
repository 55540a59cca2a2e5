"""``rigbus``: the embedded CAN bus as a python-can interface.

Registered through the ``can.interface`` entry point, so that in any process::

    bus = can.Bus(interface="rigbus", channel="dcs")          # rig $RIG_NAME (or "default")
    bus = can.Bus(interface="rigbus", channel="bench/dcs")    # rig "bench"

and ``python -m can.logger -i rigbus -c dcs -f out.log`` records the bus. The first client of a
bus starts its broker (:mod:`rig.bus.broker`); see there for the delivery guarantees.

Gaps (broker restart)
---------------------
When the connection to the broker is lost, the bus notices it even if the application is idle
(a monitor thread waits for the socket's hang-up), reconnects by itself (starting a new broker
if needed) and re-applies its filters. While it is disconnected,
:meth:`RigBus.send` raises :class:`can.CanOperationError`; nothing is silently dropped on the
sending side. Frames on the bus during the gap are not received. A recorder learns about the
gap in two ways:

- :attr:`RigBus.reconnects` counts the reconnections and :attr:`RigBus.gaps` lists
  ``(t_lost, t_restored)`` pairs (``time.time()`` seconds);
- unless ``ignore_rx_error_frames`` is set, the first frame after a gap is an error frame with
  ``arbitration_id == 0x100`` (SocketCAN's ``CAN_ERR_RESTARTED``, "controller restarted"),
  stamped with the reconnection time, so that a candump-style log shows the gap.

Bus-off (fault injection): while the broker holds this client bus-off, it receives nothing,
:meth:`send` raises :class:`can.CanOperationError`, and :attr:`state` is ``BusState.ERROR``;
an error frame with ``CAN_ERR_BUSOFF`` (0x040) marks the start and ``CAN_ERR_RESTARTED`` the
end.

Receive queue: frames the broker has sent wait in the client's socket and, when the
application does not call :meth:`recv` for a while but keeps sending, in a local queue of up to
``rx_queue_bytes`` (default 8 MiB, about 95,000 frames). Beyond that the oldest frames are
dropped and counted in :attr:`rx_overflows`, as a SocketCAN socket's receive queue would. A
process that sends and never receives should pass ``receive=False``.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import sys
import threading
import time
from typing import Any
from collections.abc import Sequence

import can
from can import BusState, CanOperationError, CanProtocol, Message

from rig import paths
from rig.bus import control, wire
from rig.errors import BusError

log = logging.getLogger(__name__)

RECORD = wire.RECORD
FULL = wire.FULL
HEAD = wire.HEAD
_FRAME, _CTRL, _SKIP = wire.FRAME, wire.CTRL, wire.SKIP
EXT, RTR, ERR, FD, BRS, ESI = wire.EXT, wire.RTR, wire.ERR, wire.FD, wire.BRS, wire.ESI
RECV_BYTES = 256 * 1024
RCVBUF_BYTES = 1 << 20
#: Send buffer: with the broker's 64-frame FIFO this bounds how far a sender can run ahead of
#: an emulated bus (about 230 frames), like a controller's transmit queue; beyond, send() waits.
SNDBUF_BYTES = 64 * 1024
RECONNECT_BACKOFF_S = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
#: A send drains the receive socket at most this often (seconds), so a sender never blocks the bus.
DRAIN_PERIOD_S = 0.005


def _default_params(bus: str) -> dict:
    """Bit rate and timing of ``bus`` from the rig configuration, when it can be read."""
    try:
        from rig.config import load_config

        cfg = load_config()
        b = cfg.bus.get(bus)
    except Exception:  # noqa: BLE001 - any config problem: fall back to python-can defaults
        return {}
    if b is None:
        return {}
    return {"bitrate": b.bitrate, "data_bitrate": b.data_bitrate, "bit_timing": b.bit_timing}


class RigBus(can.BusABC):
    """A client of the embedded CAN bus.

    Parameters
    ----------
    channel : str
        ``"BUS"`` (rig $RIG_NAME, else "default") or ``"RIG/BUS"``.
    can_filters : list of dict, optional
        python-can acceptance filters; the broker applies them.
    receive_own_messages : bool
        Also receive this bus's own frames (``is_rx`` False), when they have been transmitted.
    fd : bool
        Send and receive CAN FD frames (as SocketCAN's ``CAN_RAW_FD_FRAMES``): without it FD
        frames are neither received nor accepted by :meth:`send`.
    bitrate, data_bitrate : int, optional
        Bit rates, bit/s. Used when this client starts the broker; when given and the running
        broker has another, the bus refuses to open (a node at the wrong bit rate). Unset: the
        rig configuration's ``[bus.BUS]`` if it can be read, else 500 kbit/s and 2 Mbit/s.
    bit_timing : bool, optional
        Emulate frame length and arbitration (default on); same rules as ``bitrate``.
    timing : can.BitTiming or can.BitTimingFd, optional
        Accepted for python-can tools (``--timing``): its bit rates are used.
    ignore_rx_error_frames : bool
        Do not receive error frames (nor gap markers).
    receive : bool
        False: a transmit-only client; the broker delivers it nothing.
    lossy : bool
        A monitor that must never hold the bus back: when it falls behind by more than the
        broker's mark, the broker drops its oldest frames (and counts them) instead of holding
        every sender back, as a slow SocketCAN reader loses frames. ``rig console`` is one.
    client_name : str, optional
        Name shown in the broker's client list and used by bus-off fault targets
        (default: the program name).
    run_root : str, optional
        Run root (``[rig].run_root``), if not from the environment.
    rx_queue_bytes : int
        Bound of the local receive queue (see the module docstring).
    connect_timeout_s : float
        How long opening may take, a broker start included.
    """

    def __init__(
        self,
        channel: Any = None,
        can_filters=None,
        receive_own_messages: bool = False,
        fd: bool = False,
        bitrate: int | None = None,
        data_bitrate: int | None = None,
        bit_timing: bool | None = None,
        timing: Any = None,
        ignore_rx_error_frames: bool = False,
        receive: bool = True,
        lossy: bool = False,
        client_name: str | None = None,
        run_root: str = "",
        rx_queue_bytes: int = 8 << 20,
        connect_timeout_s: float = control.START_TIMEOUT_S,
        **kwargs: Any,
    ):
        self._set_channel(channel, run_root)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd = bool(fd)
        self._own = bool(receive_own_messages)
        self._err = not ignore_rx_error_frames
        self._receive = bool(receive)
        self._lossy = bool(lossy)
        self._name = client_name or os.path.basename(sys.argv[0] or "python") or "python"
        self._asked = self._asked_params(channel, bitrate, data_bitrate, bit_timing, timing)
        self._rx_max = int(rx_queue_bytes)
        self._connect_timeout = float(connect_timeout_s)
        self._wire_filters = self._filters_to_wire(can_filters)
        self._init_state()
        self._connect_first()
        self._hello_filters = self._wire_filters
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self._monitor_thread = threading.Thread(target=self._monitor, name=f"rigbus-monitor-{self.bus_name}", daemon=True)
        self._monitor_thread.start()

    # ------------------------------------------------------------------ opening
    def _set_channel(self, channel: Any, run_root: str) -> None:
        """``rig``, ``bus_name``, the broker's paths and the channel's names, from ``channel``."""
        if channel is None or channel == "":
            raise can.CanInitializationError('rigbus: a channel is needed: "BUS" or "RIG/BUS"')
        try:
            self.rig, self.bus_name = paths.split_channel(str(channel))
            control.check_bus_name(self.bus_name)
            self._paths = control.bus_paths(self.rig, self.bus_name, run_root or "")
        except Exception as exc:  # RigError from names/paths
            raise can.CanInitializationError(f"rigbus channel {channel!r}: {exc}") from None
        self.channel = str(channel)
        self.channel_info = f"rigbus {self.rig}/{self.bus_name}"

    @staticmethod
    def _asked_params(channel: Any, bitrate: Any, data_bitrate: Any, bit_timing: Any, timing: Any) -> dict[str, Any]:
        """The bus parameters the caller asked for (None: not asked; the bit rates of a python-can
        ``timing`` object when one is given), refused when malformed."""
        if timing is not None:
            bitrate = int(getattr(timing, "nom_bitrate", None) or timing.bitrate)
            if getattr(timing, "data_bitrate", None):
                data_bitrate = int(timing.data_bitrate)
        for key, v in (("bitrate", bitrate), ("data_bitrate", data_bitrate)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v <= 0):
                raise can.CanInitializationError(f"rigbus {channel}: {key}: expected a positive integer (bit/s), got {v!r}")
        if bit_timing is not None and not isinstance(bit_timing, bool):
            raise can.CanInitializationError(f"rigbus {channel}: bit_timing: expected true or false, got {bit_timing!r}")
        return {"bitrate": bitrate, "data_bitrate": data_bitrate, "bit_timing": bit_timing}

    def _init_state(self) -> None:
        """Locks, the connection's and receive queue's state, and the public counters."""
        self._tx_lock = threading.Lock()
        self._rx_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._connected = threading.Event()
        self._closing = False
        self._sock: socket.socket | None = None
        #: sockets of lost connections, closed at the reconnection (or at shutdown)
        self._dead: list[socket.socket] = []
        self._gen = 0
        self._rxbuf = bytearray()
        self._rxoff = 0
        self._asm = wire.CtrlAssembler()
        self._bus_off = False
        self._lost_at = 0.0
        self._lost_why = ""
        self._markers: list[float] = []
        self._last_drain = 0.0
        #: Reconnections after a lost connection to the broker.
        self.reconnects = 0
        #: ``(t_lost, t_restored)`` of every gap, ``time.time()`` seconds.
        self.gaps: list[tuple[float, float]] = []
        #: Frames dropped because the local receive queue was full.
        self.rx_overflows = 0
        #: Client id the broker gave this bus (changes on reconnection).
        self.client_id = 0
        #: Pid of the broker this bus is attached to.
        self.broker_pid = 0

    def _connect_first(self) -> None:
        """Connect to the bus's broker (starting it if needed); failures are CanInitializationError."""
        try:
            sock, welcome, rest = self._open()
        except BusError as exc:
            raise can.CanInitializationError(str(exc)) from None
        except OSError as exc:
            raise can.CanInitializationError(f"{self.channel_info}: cannot reach or start the broker: {exc}") from None
        self._install(sock, welcome, rest)

    # ------------------------------------------------------------------ connection
    @staticmethod
    def _filters_to_wire(filters) -> list[list[int]] | None:
        if not filters:
            return None
        out = []
        for f in filters:
            try:
                ext = f.get("extended")
                out.append([int(f["can_id"]), int(f["can_mask"]), -1 if ext is None else int(bool(ext))])
            except (KeyError, TypeError, ValueError, AttributeError):
                raise ValueError(f"rigbus: bad filter {f!r}: expected a dict with can_id, can_mask and optional extended") from None
        return out

    def _hello(self) -> dict:
        h = {
            "op": "hello", "v": wire.PROTOCOL_VERSION, "role": "data", "pid": os.getpid(), "name": self._name,
            "own": self._own, "fd": self._fd, "err": self._err, "receive": self._receive,
            "filters": self._wire_filters,
        }
        if self._lossy:  # (only then: a broker of before lossy clients ignores the key)
            h["lossy"] = True
        h.update({k: v for k, v in self._asked.items() if v is not None})
        return h

    def _start_params(self) -> dict:
        params = {"bitrate": 500_000, "data_bitrate": 2_000_000, "bit_timing": True}
        if any(v is None for v in self._asked.values()):
            params.update(_default_params(self.bus_name))
        params.update({k: v for k, v in self._asked.items() if v is not None})
        return params

    def _open(self):
        return control.connect(self._paths, self._hello(), start=self._start_params, timeout=self._connect_timeout)

    def _install(self, sock: socket.socket, welcome: dict, rest: bytes) -> None:
        sock.setblocking(False)
        for opt, size in ((socket.SO_RCVBUF, RCVBUF_BYTES), (socket.SO_SNDBUF, SNDBUF_BYTES)):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, size)
            except OSError:
                pass
        # later connections (after a restart) must meet the same bus
        for k in ("bitrate", "data_bitrate", "bit_timing"):
            if self._asked[k] is None:
                self._asked[k] = welcome.get(k)
        self.bitrate = welcome.get("bitrate")
        self.data_bitrate = welcome.get("data_bitrate")
        self.bit_timing = welcome.get("bit_timing")
        self.client_id = welcome.get("client", 0)
        self.broker_pid = welcome.get("broker_pid", 0)
        self._rxbuf = bytearray(rest)
        self._rxoff = 0
        self._sock = sock
        self._gen += 1
        self._bus_off = False
        self._connected.set()
        if rest:
            self._scan(0)

    def _lost(self, gen: int, why: str) -> None:
        """The connection of generation ``gen`` is gone: mark it; the monitor reconnects."""
        with self._state_lock:
            if gen != self._gen or not self._connected.is_set():
                return
            self._connected.clear()
            self._lost_at = time.time()
            self._lost_why = why
            sock = self._sock
            if sock is not None:
                try:
                    sock.shutdown(socket.SHUT_RDWR)  # wakes the monitor and any blocked recv
                except OSError:
                    pass
                # A dead socket is readable (end of file) for ever: whoever waits on the bus's
                # socket (the node runtime selects on it) would spin. Until the reconnection
                # there is no socket; the old one is closed when the new one is in place.
                self._dead.append(sock)
                self._sock = None
        if not self._closing:
            log.warning("%s: lost the broker (%s); reconnecting", self.channel_info, why)

    def _monitor(self) -> None:
        """Background thread: notice a lost broker even when nobody sends or receives, and reconnect.

        It waits in ``poll()`` for hang-up only (POLLRDHUP/POLLHUP), so data on the socket does
        not wake it.
        """
        mask = select.POLLRDHUP | select.POLLHUP | select.POLLERR | select.POLLNVAL
        while not self._closing:
            if self._connected.is_set():
                sock, gen = self._sock, self._gen
                if sock is None:  # lost just now
                    continue
                try:
                    poller = select.poll()
                    poller.register(sock, mask)
                    events = poller.poll()
                except (OSError, ValueError):
                    events = [(0, select.POLLNVAL)]
                if self._closing:
                    return
                if events:
                    self._lost(gen, "the broker closed the connection")
                continue
            self._reconnect()

    def _reconnect(self) -> None:
        i = 0
        last = ""
        while not self._closing:
            time.sleep(RECONNECT_BACKOFF_S[min(i, len(RECONNECT_BACKOFF_S) - 1)])
            i += 1
            if self._closing:
                return
            try:
                sock, welcome, rest = self._open()
            except (BusError, OSError) as exc:
                text = str(exc)
                if text != last:
                    log.warning("%s: reconnect failed: %s", self.channel_info, text)
                    last = text
                continue
            with self._tx_lock, self._rx_lock, self._state_lock:
                if self._closing:
                    sock.close()
                    return
                for old in [*self._dead, self._sock]:
                    if old is not None:
                        try:
                            old.close()
                        except OSError:
                            pass
                self._dead.clear()
                t_back = time.time()
                self.gaps.append((self._lost_at, t_back))
                self.reconnects += 1
                if self._err:
                    self._markers.append(t_back)
                self._install(sock, welcome, rest)
            log.warning("%s: reconnected to broker pid %s", self.channel_info, self.broker_pid)
            return

    # ------------------------------------------------------------------ receive
    def _scan(self, start: int) -> None:
        """Handle control records among the bytes from ``start`` (frames stay for recv)."""
        buf = self._rxbuf
        end = len(buf) - (len(buf) - start) % RECORD
        kinds = buf[start:end:RECORD]
        if kinds.count(_FRAME) == len(kinds):
            return
        for i, k in enumerate(kinds):
            if k == _FRAME:
                continue
            off = start + i * RECORD
            if k == _CTRL:
                msg = self._asm.feed(buf, off)
                if msg is not None and msg.get("op") == "state":
                    self._bus_off = bool(msg.get("bus_off"))
            buf[off] = _SKIP

    def _fill(self, data: bytes) -> None:
        """Append received bytes to the local queue (bounded) and scan them."""
        buf = self._rxbuf
        if self._rxoff and self._rxoff >= len(buf) // 2:
            del buf[: self._rxoff]
            self._rxoff = 0
        # only whole records are scanned: start at the first record boundary not yet scanned
        start = len(buf) - (len(buf) - self._rxoff) % RECORD
        buf += data
        self._scan(start)
        excess = len(buf) - self._rxoff - self._rx_max
        if excess > 0:
            k = (excess + RECORD - 1) // RECORD
            kinds = buf[self._rxoff : self._rxoff + k * RECORD : RECORD]
            self.rx_overflows += kinds.count(_FRAME)
            self._rxoff += k * RECORD

    def _next(self) -> Message | None:
        """The next frame from the local queue, or None."""
        if self._markers:
            t = self._markers.pop(0)
            return Message(timestamp=t, arbitration_id=wire.CAN_ERR_RESTARTED, is_error_frame=True,
                           dlc=8, data=bytes(8), channel=self.bus_name, is_rx=True)
        buf = self._rxbuf
        off = self._rxoff
        end = len(buf)
        while end - off >= RECORD:
            kind, flags, ln, dlc, cid, ts, src, _aux, _seq = FULL.unpack_from(buf, off)
            if kind != _FRAME:
                off += RECORD
                continue
            self._rxoff = off + RECORD
            fd = bool(flags & FD)
            return Message(
                timestamp=ts, arbitration_id=cid, is_extended_id=bool(flags & EXT),
                is_remote_frame=bool(flags & RTR), is_error_frame=bool(flags & ERR),
                is_fd=fd, bitrate_switch=bool(flags & BRS), error_state_indicator=bool(flags & ESI),
                dlc=ln if fd else dlc, data=buf[off + 24 : off + 24 + ln], channel=self.bus_name,
                is_rx=src != self.client_id, check=False,
            )
        self._rxoff = off
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._rx_lock:
                msg = self._next()
                if msg is not None:
                    return msg, True
                if self._connected.is_set() and self._sock is not None:
                    sock, gen = self._sock, self._gen
                    left = None if deadline is None else max(0.0, deadline - time.monotonic())
                    try:
                        r, _, _ = select.select([sock], [], [], left)
                    except (OSError, ValueError):
                        r = [sock]  # closed under us: let recv() say so
                    if not r:
                        return None, True
                    try:
                        data = sock.recv(RECV_BYTES)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except (OSError, ValueError) as exc:
                        data, why = b"", f"receive failed: {exc}"
                    else:
                        why = "the broker closed the connection"
                    if data:
                        self._fill(data)
                        continue
                    self._lost(gen, why)
                    continue
            if self._closing:
                return None, True
            # disconnected: wait for the reconnection, outside the lock
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None, True
            self._connected.wait(0.5 if left is None else min(left, 0.5))

    def recv_pending(self) -> list[Message]:
        """Every frame the broker has sent so far, at once and without waiting: the batch form
        of ``recv(0)`` (one read of the socket for all of them, not a ``select`` and a read per
        frame). The broker has applied the acceptance filters already, as :meth:`recv` relies on."""
        self._drain()
        out: list[Message] = []
        if not self._rx_lock.acquire(blocking=False):
            return out
        try:
            nxt = self._next
            while True:
                msg = nxt()
                if msg is None:
                    return out
                out.append(msg)
        finally:
            self._rx_lock.release()

    # ------------------------------------------------------------------ send
    def _drain(self) -> None:
        """Move whatever the broker has sent into the local queue (never blocks)."""
        if not self._rx_lock.acquire(blocking=False):
            return
        try:
            sock = self._sock
            if sock is None:
                return
            while True:
                try:
                    data = sock.recv(RECV_BYTES)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError as exc:
                    self._lost(self._gen, str(exc))
                    return
                if not data:
                    self._lost(self._gen, "the broker closed the connection")
                    return
                self._fill(data)
                if len(data) < RECV_BYTES:
                    return
        finally:
            self._rx_lock.release()

    def _record(self, msg: Message) -> bytes:
        flags = 0
        can_id = msg.arbitration_id
        if msg.is_extended_id:
            flags |= EXT
        if msg.is_remote_frame:
            flags |= RTR
        if msg.is_error_frame:
            flags |= ERR
        data = bytes(msg.data or b"")
        n = len(data)
        if msg.is_fd:
            if not self._fd:
                raise CanOperationError(f"{self.channel_info}: a CAN FD frame on a bus opened without fd=True")
            if msg.is_remote_frame:
                raise CanOperationError(f"{self.channel_info}: CAN FD has no remote frames")
            if n > 64:
                raise CanOperationError(f"{self.channel_info}: FD data length {n} > 64")
            flags |= FD
            if msg.bitrate_switch:
                flags |= BRS
            if msg.error_state_indicator:
                flags |= ESI
            dlc = n
        else:
            if n > 8:
                raise CanOperationError(f"{self.channel_info}: data length {n} > 8 on a classical frame")
            dlc = msg.dlc if msg.dlc is not None else n
            if msg.is_remote_frame:
                data = b""
                n = 0
            if not 0 <= dlc <= 15:
                raise CanOperationError(f"{self.channel_info}: DLC {dlc} out of 0..15")
        limit = 0x1FFFFFFF if (msg.is_extended_id or msg.is_error_frame) else 0x7FF
        if not 0 <= can_id <= limit:
            raise CanOperationError(f"{self.channel_info}: identifier 0x{can_id:X} out of 0..0x{limit:X}")
        return FULL.pack(_FRAME, flags, n, dlc, can_id, 0.0, 0, 0, 0) + data.ljust(64, b"\0")

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Transmit ``msg``. Raises :class:`can.CanOperationError` when disconnected, bus-off or timed out.

        ``timeout``: seconds to wait while the bus holds senders back (None: wait as long as it
        takes; the broker disconnects a stalled receiver after a bound, so the wait is bounded).
        """
        self._send_records(self._record(msg), timeout)

    def send_batch(self, msgs: Sequence[Message], timeout: float | None = None) -> None:
        """Transmit ``msgs`` in order with one write: the broker takes them in as one batch (one
        wake-up instead of one per frame). All or none are sent, as for :meth:`send`; a frame
        that cannot be encoded raises before anything is written."""
        recs = b"".join([self._record(m) for m in msgs])
        if recs:
            self._send_records(recs, timeout)

    def _send_records(self, rec: bytes, timeout: float | None) -> None:
        now = time.monotonic()
        if now - self._last_drain > DRAIN_PERIOD_S:
            self._last_drain = now
            self._drain()
        if self._closing:
            raise CanOperationError(f"{self.channel_info}: the bus is shut down; frame not sent")
        if self._bus_off:
            raise CanOperationError(f"{self.channel_info}: this node is bus-off (fault injection); frame not sent")
        if not self._connected.is_set():
            raise CanOperationError(
                f"{self.channel_info}: not connected to the broker ({self._lost_why}); reconnecting; frame not sent")
        with self._tx_lock:
            sock = self._sock
            gen = self._gen
            if sock is None:
                raise CanOperationError(f"{self.channel_info}: the bus is shut down; frame not sent")
            try:
                n = sock.send(rec)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                self._lost(gen, str(exc))
                raise CanOperationError(f"{self.channel_info}: lost the broker ({exc}); frame not sent") from None
            if n == len(rec):
                return
            self._send_slow(sock, gen, rec, n, timeout)

    def _send_slow(self, sock: socket.socket, gen: int, rec: bytes, n: int, timeout: float | None) -> None:
        """The bus holds us back: wait for room, draining our own receive side meanwhile.

        A record is never left half-written: once its first byte is out, the rest follows
        regardless of ``timeout``.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        view = memoryview(rec)
        size = len(rec)
        while n < size:
            wait = 0.05
            if deadline is not None and n == 0:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CanOperationError(f"{self.channel_info}: send timed out after {timeout} s: the transmit queue is full (bus busy or held back)")
                wait = min(wait, left)
            try:
                r, w, _ = select.select([sock], [sock], [], wait)
            except (OSError, ValueError):
                raise CanOperationError(f"{self.channel_info}: lost the broker; frame not sent") from None
            if r:
                self._drain()
                if not self._connected.is_set() or self._gen != gen:
                    raise CanOperationError(f"{self.channel_info}: lost the broker ({self._lost_why}); frame not sent")
            if w:
                try:
                    n += sock.send(view[n:])
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError as exc:
                    self._lost(gen, str(exc))
                    raise CanOperationError(f"{self.channel_info}: lost the broker ({exc}); frame not sent") from None

    # ------------------------------------------------------------------ filters, state, shutdown
    def _apply_filters(self, filters) -> None:
        self._wire_filters = self._filters_to_wire(filters)
        if getattr(self, "_hello_filters", "unset") == self._wire_filters:
            self._hello_filters = "unset"  # the hello carried these; later calls are sent
            return
        self._hello_filters = "unset"
        if not self._connected.is_set():
            return  # the reconnection's hello carries them
        data = wire.ctrl_records({"op": "set_filters", "filters": self._wire_filters})
        with self._tx_lock:
            if self._sock is None:
                return
            try:
                self._send_slow(self._sock, self._gen, data, 0, None)
            except CanOperationError:
                pass  # lost: the reconnection's hello carries the new filters

    @property
    def state(self) -> BusState:
        """``BusState.ERROR`` while bus-off (fault injection), else ``BusState.ACTIVE``."""
        return BusState.ERROR if self._bus_off else BusState.ACTIVE

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise NotImplementedError("rigbus: the bus state is set by the broker's fault injection")

    @property
    def connected(self) -> bool:
        """Whether the bus is attached to a broker right now."""
        return self._connected.is_set()

    def fileno(self) -> int:
        """The descriptor of the connection to the broker, for ``select`` (as python-can's
        backends have): readable when the broker has sent something; -1 while disconnected.
        It changes when the bus reconnects (:attr:`reconnects`): ask again before each wait."""
        sock = self._sock
        return sock.fileno() if sock is not None else -1

    def stats(self, window_s: float = 1.0) -> dict:
        """The broker's statistics for this bus (see :mod:`rig.bus`)."""
        return control.rigbus_control(self.rig, self.bus_name, {"op": "stats", "window_s": window_s},
                                      run_root=str(self._paths.dir.parent))["stats"]

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._closing = True
        with self._state_lock:
            sock = self._sock
            self._connected.clear()
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        with self._tx_lock, self._rx_lock:
            for old in [*self._dead, sock]:
                if old is not None:
                    try:
                        old.close()
                    except OSError:
                        pass
            self._dead.clear()
            self._sock = None
        t = getattr(self, "_monitor_thread", None)
        if t is not None and t is not threading.current_thread():
            t.join(2.0)
        super().shutdown()

    @staticmethod
    def _detect_available_configs():
        out = []
        try:
            name = paths.rig_name(None)
            d = paths.run_dir(name, create=False)
            for p in sorted(d.glob("bus-*.sock")):
                out.append({"interface": "rigbus", "channel": f"{name}/{p.name[4:-5]}"})
        except (OSError, Exception):  # noqa: BLE001 - detection must never fail
            return out
        return out


__all__ = ["RigBus"]
