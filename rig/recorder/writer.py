"""The recording engine: :class:`Recorder`, python-can writers by suffix, crash-safe flushing
(see :mod:`rig.recorder`)."""

from __future__ import annotations

import copy
import heapq
import io
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping

import can

from rig.errors import RigError, UsageError
from rig.recorder.events import Event, event_json
from rig.recorder.formats import check_suffix, events_path
from rig.recorder.stamps import TestCmdStamper

log = logging.getLogger("rig.recorder")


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


class _BLFWriter(can.BLFWriter):
    """python-can's BLF writer that can leave a readable file at any moment (:meth:`checkpoint`)."""

    def checkpoint(self) -> None:
        """Write the objects held so far and the file header, and flush.

        python-can keeps BLF objects in memory until a 128 KiB container is full and writes the
        file header (start time, object count) only in stop(): do both now, so that a killed
        recorder leaves a readable file.
        """
        self._flush()
        pos = self.file.tell()
        self.file.seek(0)
        self._write_header(pos)
        self.file.seek(pos)
        self.file.flush()


class Recorder(can.Listener):
    """Write frames and stamped events to one file; format by suffix.

    Parameters
    ----------
    path : str or Path
        ``.log``, ``.asc``, ``.blf`` or ``.mf4`` (needs asammdf).
    events_inline : bool
        ``.log`` only: write the events into the file as ``# (T) rig ...`` comment lines
        (can-utils skips them; python-can's reader does not) instead of into ``FILE.events.jsonl``
        beside it. ``.asc`` and ``.blf`` always hold their events; ``.mf4`` never does (its
        events always go to ``FILE.events.jsonl``), so True is refused for it.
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
                 holdback_s: float = 0.1, events_inline: bool = False):
        self.path = Path(path)
        self.format = check_suffix(self.path)
        if events_inline and self.format == ".mf4":
            raise UsageError(f"{self.path}: .mf4 cannot hold the events inline; they go to {events_path(self.path).name}")
        self.events_inline = bool(events_inline) or self.format in (".asc", ".blf")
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
        #: ``FILE.events.jsonl``, where the events of a .log (unless inline) or .mf4 go; else None
        self.events_path: Path | None = None if self.events_inline else events_path(self.path)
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
                self.writer = _BLFWriter(self.path)
            else:
                from rig.recorder.mdf import MF4Writer  # (asammdf: imported for .mf4 only)

                self._file = None
                self.writer = MF4Writer(self.path)
            if self.events_path is not None:
                self._sidecar = _LineFile(self.events_path)
            elif self.format == ".log":
                events_path(self.path).unlink(missing_ok=True)  # a stale one would be read with this file
        except OSError as exc:
            raise RigError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        #: fault stamps from the TEST_CMD frames written
        self._stamper = TestCmdStamper(codecs, run_dir, catalogue)
        self._started = False

    def _start(self, t: float) -> None:
        """Stamp ``start`` at the time of the first item, so the file's time base is its first
        frame or event (.asc and .blf count times from their first object)."""
        if not self._started:
            self._started = True
            if self.format == ".mf4":
                self.writer.rebase(t)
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
        elif self.format == ".mf4":
            item.channel = self._channel_no(bus, t)  # MDF's bus channels count from 1, as written
        else:
            item.channel = self._channel_no(bus, t) - 1  # python-can's .asc and .blf writers add 1
        self.writer.on_message_received(item)
        self._last_t = t
        if self._stamper.watches(bus, item):
            for ev in self._stamper.events(bus, item, t):
                self._write_event(ev)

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
        if self._sidecar is not None:
            self._sidecar.write(event_json(ev) + "\n")
        elif self.format == ".log":
            us = int(round(ev.t * 1e6))
            sec, usec = divmod(us, 1_000_000)
            self._file.write(f"# ({sec:010d}.{usec:06d}) {text}\n")
        elif self.format == ".asc":
            w.log_event(text, ev.t)
        elif self.format == ".blf":
            w.log_event(text.encode("ascii", "replace").decode(), ev.t)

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
            w.checkpoint()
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

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


__all__ = ["Recorder"]
