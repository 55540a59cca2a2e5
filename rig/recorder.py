"""The recording engine: python-can writers by file suffix, stamped events, crash-safe flushing.

A :class:`Recorder` is a ``can.Listener`` (so a ``can.Notifier`` can drive it) that writes every
frame it is given through python-can's own writer for the file's suffix:

=========  ============================  =================================================
suffix     writer                        events (fault injections, clearances, gaps, marks)
=========  ============================  =================================================
``.log``   ``can.CanutilsLogWriter``     ``# (1436509052.249713) rig fault-inject ...``
                                         comment lines (canplayer skips them as comments)
``.asc``   ``can.ASCWriter``             event lines ``  12.345678 rig fault-inject ...``
``.blf``   ``can.BLFWriter``             GLOBAL_MARKER objects (``log_event``)
``.mf4``   ``can.MF4Writer`` (asammdf)   ``FILE.events.log`` beside it (MF4 has no marks
                                         in python-can's writer)
=========  ============================  =================================================

Channels keep the bus names ("dcs", "harness") in ``.log`` files. ``.asc``, ``.blf`` and
``.mf4`` number their channels; the recorder numbers the buses in order of first appearance
(1, 2, ...) and records the map as a ``channels`` event (``dcs=1 harness=2``), which
:func:`read_recording` uses to give the frames their names back.

An event is one line of text: ``rig KIND key=value ...`` (values quoted when they contain
spaces), for example ``rig fault-inject fault=loe target=a8 value=0.4 duration_ms=2000 bus=dcs
auth=ok``. Kinds: ``start``, ``stop``, ``channels``, ``fault-inject``, ``fault-clear``,
``fault-clear-all``, ``fault-refused``, ``gap`` (a bus reconnected: frames may be missing),
``mark`` (free text from a caller).

Faults are stamped from the bus: every TEST_CMD frame the recorder sees is decoded
(:class:`rig.faults.TestCmdDecoder`), authenticated with the rig's key when its run directory
has one, de-duplicated across buses, and stamped. A caller in the same process (the scenario
runner) may also call :meth:`Recorder.stamp` directly.

Crash safety: text formats are written through a line buffer that reaches the file only in
whole lines, and everything is flushed every ``flush_interval_s`` (default 0.5 s), so a
SIGKILLed recorder leaves a file that python-can reads up to its last flush. ``stop()`` (on
SIGINT/SIGTERM) writes the format's trailer.
"""

from __future__ import annotations

import copy
import heapq
import io
import math
import logging
import os
import shlex
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import can

from rig.errors import RigError, UsageError

log = logging.getLogger("rig.recorder")

SUFFIXES = (".log", ".asc", ".blf", ".mf4")
EVENT_PREFIX = "rig "


# --------------------------------------------------------------------------- events


@dataclass
class Event:
    """One stamped event.

    Attributes
    ----------
    t : float
        Time in seconds, on the same clock as the frames of the recording.
    kind : str
        ``fault-inject``, ``fault-clear``, ``gap``, ...
    fields : dict of str -> str
    """

    t: float
    kind: str
    fields: dict[str, str] = field(default_factory=dict)

    def text(self) -> str:
        return format_event(self.kind, self.fields)

    def get_float(self, key: str, default: float | None = None) -> float | None:
        try:
            return float(self.fields[key])
        except (KeyError, ValueError):
            return default


def format_event(kind: str, fields: Mapping[str, Any] | None = None) -> str:
    """``rig KIND k=v ...``; values with spaces or quotes are shell-quoted."""
    parts = [EVENT_PREFIX + kind]
    for k, v in (fields or {}).items():
        if v is None:
            continue
        if isinstance(v, float):
            v = f"{v:.6g}"
        parts.append(f"{k}={shlex.quote(str(v))}")
    return " ".join(parts)


def parse_event(text: str, t: float) -> Event | None:
    """The event in ``text`` (``rig KIND k=v ...``), or None when the text is not a rig event."""
    text = text.strip()
    if not text.startswith(EVENT_PREFIX):
        return None
    try:
        words = shlex.split(text[len(EVENT_PREFIX):])
    except ValueError:
        return None
    if not words:
        return None
    fields = {}
    for w in words[1:]:
        k, sep, v = w.partition("=")
        if sep:
            fields[k] = v
    return Event(t, words[0], fields)


# --------------------------------------------------------------------------- files


class _LineFile(io.TextIOBase):
    """A text file that reaches the disk only in whole lines, on :meth:`flush`.

    python-can's text writers call ``write`` with whole lines; buffering them here (instead of
    in a TextIOWrapper, which spills at 8 KiB wherever it is) means a killed process leaves no
    half line behind, except when it dies inside the one ``os.write`` of a flush.
    """

    def __init__(self, path: Path, append: bool = False):
        flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC)
        self._fd = os.open(path, flags, 0o644)
        self._parts: list[str] = []
        self._lock = threading.Lock()
        self.name = str(path)

    def writable(self) -> bool:
        return True

    def write(self, s: str) -> int:  # type: ignore[override]
        with self._lock:
            self._parts.append(s)
        return len(s)

    def flush(self) -> None:
        with self._lock:
            if not self._parts or self._fd < 0:
                return
            text = "".join(self._parts)
            cut = text.rfind("\n") + 1
            self._parts = [text[cut:]] if cut < len(text) else []
            data = text[:cut].encode()
        while data:
            n = os.write(self._fd, data)
            data = data[n:]

    def close(self) -> None:
        if self._fd >= 0:
            with self._lock:
                if self._parts and not "".join(self._parts).endswith("\n"):
                    self._parts.append("\n")
            self.flush()
            os.close(self._fd)
            self._fd = -1
        super().close()

    @property
    def closed(self) -> bool:  # type: ignore[override]
        return self._fd < 0

    def tell(self) -> int:
        return os.lseek(self._fd, 0, os.SEEK_CUR) if self._fd >= 0 else 0


def _suffix(path: Path) -> str:
    return path.suffix.lower()


def check_suffix(path: str | Path) -> str:
    """The recording format of ``path`` by suffix; UsageError for an unknown or unavailable one."""
    p = Path(path)
    s = _suffix(p)
    if s not in SUFFIXES:
        raise UsageError(f"{p}: unknown recording format {s or '(no suffix)'!r}; expected one of {', '.join(SUFFIXES)}")
    if s == ".mf4":
        try:
            import asammdf  # noqa: F401
        except ImportError:
            raise UsageError(f"{p}: .mf4 needs the asammdf package (pip install asammdf); use .log, .asc or .blf") from None
    return s


# --------------------------------------------------------------------------- recorder


class _LogWriter(can.CanutilsLogWriter):
    """python-can's candump -L writer, with error frames written as candump writes them.

    python-can writes every error frame as ``20000080#`` (bus error, no data); candump keeps the
    error class in the id and the 8 data bytes (``20000100#0000000000000000`` for a controller
    restart), which :func:`read_recording` reads back.
    """

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame:
            return super().on_message_received(msg)
        from rig.monitor import format_short

        if self.last_timestamp is None:
            self.last_timestamp = msg.timestamp or 0.0
        ts = msg.timestamp if msg.timestamp and msg.timestamp >= self.last_timestamp else self.last_timestamp
        channel = msg.channel if msg.channel is not None else self.channel
        self.file.write(f"({ts:f}) {channel} {format_short(msg)}\n")



class Recorder(can.Listener):
    """Write frames and stamped events to one file; format by suffix.

    Parameters
    ----------
    path : str or Path
        ``.log``, ``.asc``, ``.blf`` or ``.mf4`` (needs asammdf).
    codecs : mapping of bus name -> rig.dbc.Codec, optional
        Used to decode TEST_CMD frames into fault stamps (buses without a TEST_CMD message are
        skipped).
    run_dir : Path, optional
        The rig's run directory; when it holds the command key, TEST_CMD frames are
        authenticated and the stamp says ``auth=ok`` or the failure.
    flush_interval_s : float
        Flush to disk at least this often (when frames or events arrive, and from
        :meth:`tick`); 0 flushes after every frame.
    catalogue : rig.faults.FaultCatalogue, optional
        To name fault and target codes (default: the rig's catalogue).
    clock : callable
        Time source for stamps without a time (``time.time``).
    holdback_s : float
        Items are written in time order after waiting this long, so that frames of several
        buses interleave by timestamp (python-can's writers move an out-of-order timestamp up).

    Notes
    -----
    Thread safe: a ``can.Notifier`` over several buses calls :meth:`on_message_received` from
    one thread per bus.
    """

    def __init__(self, path: str | Path, *, codecs: Mapping[str, Any] | None = None, run_dir: Path | None = None,
                 flush_interval_s: float = 0.5, catalogue: Any = None, clock: Callable[[], float] = time.time,
                 holdback_s: float = 0.1):
        self.path = Path(path)
        self.format = check_suffix(self.path)
        self.flush_interval_s = float(flush_interval_s)
        self.clock = clock
        self.frames = 0
        self.events: list[Event] = []
        self.errors = 0
        self._lock = threading.RLock()
        self._stopped = False
        self._channels: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._last_t: float | None = None
        self._sidecar: _LineFile | None = None
        #: Frames and events wait this long (seconds, on their own clock) to be written in order.
        self.holdback_s = float(holdback_s)
        self._pending: list = []
        self._seq = 0
        self._max_t: float | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self.format in (".log", ".asc"):
                self._file = _LineFile(self.path)
                self.writer = (_LogWriter(self._file) if self.format == ".log"
                               else can.ASCWriter(self._file))
            elif self.format == ".blf":
                self._file = None
                self.writer = can.BLFWriter(self.path)
            else:
                self._file = None
                self.writer = can.Logger(str(self.path))
                self._sidecar = _LineFile(Path(str(self.path) + ".events.log"))
        except OSError as exc:
            raise RigError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        # fault stamping from TEST_CMD frames
        self._tc: dict[str, tuple[Any, int]] = {}
        self._secoc = None
        self._tc_decoders: dict[str, Any] = {}
        self._tc_seen: dict[bytes, float] = {}
        if codecs:
            from rig import faults

            cat = catalogue or faults.CATALOGUE
            for bus, codec in codecs.items():
                if codec.has("TEST_CMD"):
                    self._tc[bus] = (codec, codec.message("TEST_CMD").frame_id)
                    self._tc_decoders[bus] = faults.TestCmdDecoder(cat)
        self._run_dir = Path(run_dir) if run_dir is not None else None
        self._key_warned = False
        self._started = False

    def _load_key(self) -> None:
        """The rig's command key, once its run directory has one (it may appear after we start)."""
        if self._secoc is not None or self._run_dir is None:
            return
        from rig import secoc

        if not (self._run_dir / secoc.KEY_FILE).is_file():
            return
        try:
            self._secoc = secoc.SecOC(secoc.load_or_create_key(self._run_dir))
        except RigError as exc:
            if not self._key_warned:
                self._key_warned = True
                log.warning("recorder: %s; TEST_CMD frames are stamped unauthenticated", exc)

    def _start(self, t: float) -> None:
        """Stamp ``start`` at the time of the first item, so the file's time base is its first
        frame or event (.asc and .blf count times from their first object)."""
        if not self._started:
            self._started = True
            self._write_event(Event(t, "start", {"file": self.path.name}))

    # ------------------------------------------------------------------ channels
    def _channel_no(self, name: str, t: float) -> int:
        no = self._channels.get(name)
        if no is None:
            no = self._channels[name] = len(self._channels) + 1
            self._write_event(Event(t, "channels", {k: str(v) for k, v in self._channels.items()}))
        return no

    # ------------------------------------------------------------------ frames
    def on_message_received(self, msg: can.Message) -> None:
        """Write one frame; ``msg.channel`` names its bus. Never raises (errors are counted)."""
        self.record(msg, msg.channel if isinstance(msg.channel, str) else None)

    def record(self, msg: can.Message, bus: str | None = None) -> None:
        """Write ``msg`` as a frame of ``bus`` (its channel name in the file). Never raises."""
        try:
            with self._lock:
                if self._stopped:
                    return
                name = bus or (str(msg.channel) if msg.channel is not None else "can0")
                t = msg.timestamp or self.clock()
                out = copy.copy(msg)
                out.timestamp = t
                self._push(t, out, name)
                self.frames += 1
                self._release()
                self._maybe_flush()
        except Exception as exc:  # a bad frame or a full disk must not stop the recording
            self._count_error(exc)

    def _count_error(self, exc: Exception) -> None:
        self.errors += 1
        if self.errors == 1 or self.errors % 1000 == 0:
            log.warning("recorder: %s: frame not written (%d so far): %s", self.path, self.errors, exc)

    # ------------------------------------------------------------------ time order
    def _push(self, t: float, item: Any, bus: str | None) -> None:
        heapq.heappush(self._pending, (t, self._seq, item, bus))
        self._seq += 1
        if self._max_t is None or t > self._max_t:
            self._max_t = t

    def _release(self, everything: bool = False) -> None:
        """Write pending items older than the hold-back, in time order (all when ``everything``).

        Frames of several buses arrive from several threads, a little out of time order; the
        writers would move an earlier timestamp up to the last one written, so they get them in
        order.
        """
        limit = math.inf if everything else max(self._max_t or -math.inf, self.clock()) - self.holdback_s
        pend = self._pending
        while pend and pend[0][0] <= limit:
            t, _, item, bus = heapq.heappop(pend)
            try:
                self._emit(t, item, bus)
            except Exception as exc:  # a writer error on one item: counted, the rest goes on
                self._count_error(exc)

    def _emit(self, t: float, item: Any, bus: str | None) -> None:
        self._start(t)
        if isinstance(item, Event):
            self._write_event(item)
            return
        if self.format == ".log":
            item.channel = bus
        else:
            item.channel = self._channel_no(bus, t) - 1  # python-can writers add 1
        self.writer.on_message_received(item)
        self._last_t = t
        if bus in self._tc and item.arbitration_id == self._tc[bus][1] and not item.is_error_frame:
            self._test_cmd(bus, item, t)

    # ------------------------------------------------------------------ events
    def stamp(self, kind: str, fields: Mapping[str, Any] | None = None, t: float | None = None) -> Event:
        """Stamp an event (``fault-inject``, ``mark``, ...) at time ``t`` (default: now).

        It reaches the file in time order with the frames, within the hold-back and the flush
        interval.
        """
        ev = Event(self.clock() if t is None else float(t), kind,
                   {k: (f"{v:.6g}" if isinstance(v, float) else str(v)) for k, v in (fields or {}).items() if v is not None})
        with self._lock:
            if not self._stopped:
                self._push(ev.t, ev, None)
                self._release()
                self._maybe_flush(force=True)
        return ev

    def mark(self, text: str, t: float | None = None) -> Event:
        """Stamp a free-text mark."""
        return self.stamp("mark", {"text": text}, t)

    def mark_gap(self, bus: str, reason: str = "reconnect", t: float | None = None, **fields: Any) -> Event:
        """Stamp a gap on ``bus``: frames may be missing around ``t`` (a broker restart)."""
        return self.stamp("gap", {"bus": bus, "reason": reason, **fields}, t)

    def _write_event(self, ev: Event) -> None:
        self.events.append(ev)
        text = ev.text()
        w = self.writer
        if self.format == ".log":
            us = int(round(ev.t * 1e6))
            sec, usec = divmod(us, 1_000_000)
            self._file.write(f"# ({sec:010d}.{usec:06d}) {text}\n")
        elif self.format == ".asc":
            w.log_event(text, ev.t)
        elif self.format == ".blf":
            w.log_event(text.encode("ascii", "replace").decode(), ev.t)
        elif self._sidecar is not None:
            us = int(round(ev.t * 1e6))
            sec, usec = divmod(us, 1_000_000)
            self._sidecar.write(f"# ({sec:010d}.{usec:06d}) {text}\n")

    # ------------------------------------------------------------------ TEST_CMD
    def _test_cmd(self, bus: str, msg: can.Message, t: float) -> None:
        self._load_key()
        codec, _ = self._tc[bus]
        data = bytes(msg.data)
        # the same command is often sent on both buses: stamp it once
        for k in [k for k, t0 in self._tc_seen.items() if t - t0 > 2.0]:
            del self._tc_seen[k]
        if data in self._tc_seen:
            return
        self._tc_seen[data] = t
        d = codec.decode(msg, self._secoc, int(round(t * 1000)) if self._secoc else None)
        auth = d.status if self._secoc is not None else "unchecked"
        if d.status in ("length", "unknown", "crc"):
            self._write_event(Event(t, "fault-refused", {"bus": bus, "reason": d.status}))
            return
        status = "ok" if d.status in ("ok", "auth") and auth in ("ok", "unchecked") else d.status
        res = self._tc_decoders[bus].feed(t, d.signals, status)
        if res.op == "param" and res.ok:
            return
        if not res.ok:
            self._write_event(Event(t, "fault-refused", {"bus": bus, "op": res.op or "?", "reason": res.reason,
                                                         "auth": auth, "message": res.message}))
            return
        if res.op == "inject":
            r = res.request
            f = {"fault": r.fault.name, "code": str(r.fault.code), "target": r.target.name,
                 "owner": r.fault.owner}
            for k in ("value", "value2", "on_ms", "off_ms"):
                v = getattr(r, k)
                if v is not None:
                    f[k] = f"{v:.6g}"
            if r.duration_ms:
                f["duration_ms"] = f"{r.duration_ms:.6g}"
            f.update(bus=bus, auth=auth)
            self._write_event(Event(t, "fault-inject", f))
        elif res.op == "clear":
            self._write_event(Event(t, "fault-clear", {"fault": res.fault.name, "code": str(res.fault.code),
                                                       "target": res.target.name, "bus": bus, "auth": auth}))
        elif res.op == "clear_all":
            self._write_event(Event(t, "fault-clear-all", {"bus": bus, "auth": auth}))

    # ------------------------------------------------------------------ flushing
    def _maybe_flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_flush >= self.flush_interval_s:
            self._flush_locked()
            self._last_flush = now

    def _flush_locked(self, everything: bool = False) -> None:
        self._release(everything)
        w = self.writer
        if self.format == ".blf":
            # python-can keeps BLF objects in memory until a 128 KiB container is full and writes
            # the file header (start time, object count) only in stop(): do both now, so that a
            # killed recorder leaves a readable file
            w._flush()
            pos = w.file.tell()
            w.file.seek(0)
            w._write_header(pos)
            w.file.seek(pos)
            w.file.flush()
        elif self._file is not None:
            self._file.flush()
        else:
            flush = getattr(w, "flush", None) or getattr(getattr(w, "file", None), "flush", None)
            if flush is not None:
                flush()
        if self._sidecar is not None:
            self._sidecar.flush()

    def flush(self) -> None:
        """Write everything received so far to disk."""
        with self._lock:
            if not self._stopped:
                self._flush_locked(everything=True)
                self._last_flush = time.monotonic()

    def tick(self) -> None:
        """Flush when the interval has passed (call from an idle loop)."""
        with self._lock:
            if not self._stopped:
                self._maybe_flush()

    def stop(self) -> None:
        """Stamp ``stop``, write the format's trailer and close the file (idempotent)."""
        with self._lock:
            if self._stopped:
                return
            self._release(everything=True)
            t = max(self.clock(), self._last_t or 0.0) if self._started else self.clock()
            self._start(t)
            self._write_event(Event(t, "stop", {"frames": str(self.frames)}))
            self._stopped = True
            try:
                self.writer.stop()
            finally:
                if self._file is not None:
                    self._file.close()
                if self._sidecar is not None:
                    self._sidecar.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# --------------------------------------------------------------------------- reading


@dataclass
class Recording:
    """A recording read back: frames (``msg.channel`` = bus name), events, and problems met."""

    path: Path
    frames: list[can.Message]
    events: list[Event]
    bad_lines: int = 0

    @property
    def channels(self) -> list[str]:
        seen: dict[str, None] = {}
        for m in self.frames:
            seen.setdefault(str(m.channel), None)
        return list(seen)

    def span(self) -> tuple[float, float]:
        ts = [m.timestamp for m in self.frames] + [e.t for e in self.events]
        return (min(ts), max(ts)) if ts else (0.0, 0.0)


_LOG_EVENT_HEAD = "# ("
_CAN_ERR_FLAG = 0x20000000


def _iter_log(path: Path, counters: dict) -> Iterator[can.Message | Event]:
    """A .log file: frames through python-can's reader line by line, ``#`` lines as events."""
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for line in f:
            s = line.strip()
            if not s:
                continue
            if s.startswith("#"):
                if s.startswith(_LOG_EVENT_HEAD):
                    close = s.find(")")
                    try:
                        t = float(s[3:close])
                    except ValueError:
                        continue
                    ev = parse_event(s[close + 1:], t)
                    if ev is not None:
                        yield ev
                continue
            try:
                msgs = list(can.CanutilsLogReader(io.StringIO(line)))
            except Exception:  # a torn last line after a crash, or a foreign line
                counters["bad"] += 1
                continue
            words = s.split()
            ident = words[2].partition("#")[0] if len(words) >= 3 else ""
            if len(ident) == 8 and msgs and int(ident, 16) & _CAN_ERR_FLAG:
                # an error frame of any class (python-can's reader knows only the bus-error class)
                m = msgs[0]
                msgs = [can.Message(timestamp=m.timestamp, arbitration_id=int(ident, 16) & 0x1FFFFFFF,
                                    is_error_frame=True, data=m.data, channel=m.channel, is_rx=m.is_rx)]
            yield from msgs


def _iter_asc(path: Path, counters: dict) -> Iterator[can.Message | Event]:
    """A .asc file: python-can's reader for frames (relative times), event lines by hand."""
    events = []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for line in f:
            s = line.strip()
            head, _, rest = s.partition(" ")
            if rest.startswith(EVENT_PREFIX):
                try:
                    t = float(head)
                except ValueError:
                    continue
                ev = parse_event(rest, t)
                if ev is not None:
                    events.append(ev)
    frames = []
    try:
        for m in can.ASCReader(str(path), relative_timestamp=True):
            frames.append(m)
    except Exception:  # a file cut short by a crash: keep what was read
        counters["bad"] += 1
    # merge by time (events first at equal times)
    i = 0
    for m in frames:
        while i < len(events) and events[i].t <= m.timestamp:
            yield events[i]
            i += 1
        yield m
    yield from events[i:]


from can.io.blf import GLOBAL_MARKER as _GLOBAL_MARKER  # noqa: E402
from can.io.blf import GLOBAL_MARKER_STRUCT as _MARKER  # noqa: E402
from can.io.blf import LOG_CONTAINER as _LOG_CONTAINER  # noqa: E402
from can.io.blf import LOG_CONTAINER_STRUCT as _CONTAINER  # noqa: E402
from can.io.blf import OBJ_HEADER_BASE_STRUCT as _OBJ_BASE  # noqa: E402
from can.io.blf import OBJ_HEADER_V1_STRUCT as _OBJ_V1  # noqa: E402
from can.io.blf import ZLIB_DEFLATE as _ZLIB  # noqa: E402


def _blf_markers(path: Path, start_ts: float) -> list[Event]:
    """GLOBAL_MARKER objects of a BLF file, as events (python-can's reader skips them)."""
    events = []
    with open(path, "rb") as f:
        header = f.read(8)
        if len(header) < 8 or header[:4] != b"LOGG":
            return events
        hsize = struct.unpack_from("<L", header, 4)[0]
        f.seek(hsize)
        tail = b""
        while True:
            base = f.read(_OBJ_BASE.size)
            if len(base) < _OBJ_BASE.size:
                break
            sig, _, _, size, typ = _OBJ_BASE.unpack(base)
            if sig != b"LOBJ":
                break
            body = f.read(size - _OBJ_BASE.size)
            f.read(size % 4)
            if typ != _LOG_CONTAINER or len(body) < _CONTAINER.size:
                continue
            method, _ = _CONTAINER.unpack_from(body)
            raw = body[_CONTAINER.size:]
            try:
                data = zlib.decompressobj().decompress(raw) if method == _ZLIB else raw
            except zlib.error:
                break
            data = tail + data
            pos = 0
            while pos + _OBJ_BASE.size <= len(data):
                at = data.find(b"LOBJ", pos, pos + 8)
                if at < 0:
                    break
                sig, hs, ver, osize, otyp = _OBJ_BASE.unpack_from(data, at)
                if at + osize > len(data):
                    break
                if otyp == _GLOBAL_MARKER and ver == 1:
                    flags, _, _, ts = _OBJ_V1.unpack_from(data, at + _OBJ_BASE.size)
                    factor = 1e-5 if flags == 1 else 1e-9
                    p = at + hs
                    m = _MARKER.unpack_from(data, p)
                    n_group = m[4]
                    text = data[p + _MARKER.size:p + _MARKER.size + n_group].decode("ascii", "replace")
                    ev = parse_event(text, start_ts + ts * factor)
                    if ev is not None:
                        events.append(ev)
                pos = at + osize
            tail = data[pos:]
    return events


def _iter_blf(path: Path, counters: dict) -> Iterator[can.Message | Event]:
    reader = can.BLFReader(str(path))
    start = reader.start_timestamp
    frames = []
    try:
        for m in reader:
            frames.append(m)
    except Exception:  # a container cut short by a crash
        counters["bad"] += 1
    events = _blf_markers(path, start)
    i = 0
    for m in frames:
        while i < len(events) and events[i].t <= m.timestamp:
            yield events[i]
            i += 1
        yield m
    yield from events[i:]


def _iter_mf4(path: Path, counters: dict) -> Iterator[can.Message | Event]:
    side = Path(str(path) + ".events.log")
    events = list(e for e in _iter_log(side, counters) if isinstance(e, Event)) if side.is_file() else []
    frames = list(can.LogReader(str(path)))
    i = 0
    for m in frames:
        while i < len(events) and events[i].t <= m.timestamp:
            yield events[i]
            i += 1
        yield m
    yield from events[i:]


def iter_recording(path: str | Path, counters: dict | None = None) -> Iterator[can.Message | Event]:
    """Frames and events of a recording in time order; frames carry their bus name as channel.

    ``counters["bad"]`` counts lines or blocks that could not be read (a torn tail after a crash).
    """
    p = Path(path)
    fmt = check_suffix(p)
    if not p.is_file():
        raise UsageError(f"{p}: no such recording")
    counters = counters if counters is not None else {}
    counters.setdefault("bad", 0)
    it = {".log": _iter_log, ".asc": _iter_asc, ".blf": _iter_blf, ".mf4": _iter_mf4}[fmt]
    names: dict[int, str] = {}
    try:
        for item in it(p, counters):
            if isinstance(item, Event):
                if item.kind == "channels":
                    for k, v in item.fields.items():
                        if v.isdigit():
                            names[int(v) - 1] = k
                yield item
                continue
            if fmt != ".log" and isinstance(item.channel, int):
                item.channel = names.get(item.channel, f"can{item.channel}")
            yield item
    except (OSError, struct.error, ValueError) as exc:
        raise RigError(f"{p}: cannot read the recording: {exc}") from None


def read_recording(path: str | Path) -> Recording:
    """Read a whole recording (frames and events)."""
    counters: dict = {"bad": 0}
    frames, events = [], []
    for item in iter_recording(path, counters):
        (events if isinstance(item, Event) else frames).append(item)
    return Recording(Path(path), frames, events, counters["bad"])


# --------------------------------------------------------------------------- fault intervals


@dataclass
class FaultInterval:
    """A fault in effect from ``t0`` to ``t1`` (seconds, the recording's clock)."""

    t0: float
    t1: float
    fault: str
    target: str
    label: str
    intermittent: bool = False
    open_end: bool = False


def fault_intervals(events: Sequence[Event], t_end: float) -> list[FaultInterval]:
    """Fault intervals from stamped events: an inject opens one, a matching clear (or clear-all,
    or its ``duration_ms``) closes it; one still open at the end runs to ``t_end``.

    Refused or unauthenticated injections (``auth`` other than ok/unchecked) open nothing.
    """
    open_: dict[tuple[str, str], FaultInterval] = {}
    out: list[FaultInterval] = []

    def close(key, t):
        iv = open_.pop(key)
        iv.t1 = max(min(iv.t1, t), iv.t0)
        iv.open_end = False
        out.append(iv)

    for ev in sorted(events, key=lambda e: e.t):
        # expire timed faults before this event
        for key in [k for k, iv in open_.items() if not iv.open_end and iv.t1 <= ev.t]:
            out.append(open_.pop(key))
        if ev.kind == "fault-inject":
            if ev.fields.get("auth", "unchecked") not in ("ok", "unchecked"):
                continue
            key = (ev.fields.get("fault", "?"), ev.fields.get("target", "?"))
            if key in open_:
                close(key, ev.t)
            dur = ev.get_float("duration_ms", 0.0) or 0.0
            label = f"{key[0]} {key[1]}"
            if "value" in ev.fields:
                label += f" {ev.fields['value']}"
            iv = FaultInterval(ev.t, ev.t + dur / 1000.0 if dur else t_end, key[0], key[1], label,
                               intermittent="on_ms" in ev.fields, open_end=not dur)
            open_[key] = iv
        elif ev.kind == "fault-clear":
            key = (ev.fields.get("fault", "?"), ev.fields.get("target", "?"))
            if key in open_:
                close(key, ev.t)
        elif ev.kind == "fault-clear-all":
            for key in list(open_):
                close(key, ev.t)
    for key in list(open_):
        iv = open_.pop(key)
        iv.t1 = min(iv.t1, t_end) if not iv.open_end else t_end
        out.append(iv)
    return sorted(out, key=lambda iv: iv.t0)
