"""Reading recordings back: frames with their bus names, events, bad lines (every format the
recorder writes; see :mod:`rig.recorder`). The one reader of the rig's recordings."""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Iterator

import can

from rig.errors import RigError, UsageError
from rig.recorder.events import EVENT_PREFIX, Event, parse_event, parse_event_json
from rig.recorder.formats import SIDECAR_FORMATS, check_suffix, events_path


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
    with open(path, encoding="utf-8", errors="replace") as f:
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
    with open(path, encoding="utf-8", errors="replace") as f:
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
    yield from _by_time(frames, events)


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
    yield from _by_time(frames, _blf_markers(path, start))


def _iter_mf4(path: Path, counters: dict) -> Iterator[can.Message | Event]:
    """An .mf4 file through python-can's MF4 reader (asammdf); its bus channels count from 1."""
    from rig.recorder.mf4support import mf4_module

    MF4Reader = mf4_module().MF4Reader

    with open(path, "rb") as f:
        head = f.read(8)
    if head != b"MDF     ":  # (asammdf would say so too, with a traceback of its own)
        raise RigError(f"{path}: not an ASAM MDF file (an .mf4 is written when its recording stops: "
                       f"a recorder that was killed leaves none)")
    try:
        reader = MF4Reader(str(path))
        try:
            frames = list(reader)
        finally:
            reader.stop()
    except (RigError, OSError):
        raise
    except Exception as exc:  # asammdf's MdfException and the like: a damaged file
        raise RigError(f"{path}: cannot read the MDF file: {exc}") from None
    for m in frames:
        if isinstance(m.channel, int):
            m.channel -= 1  # as python-can's .asc and .blf readers give them
    yield from frames


def read_events_file(path: Path, counters: dict | None = None) -> list[Event]:
    """The events of an events file (``run.events.jsonl``), in time order; lines that are not
    events (a torn last line after a crash) are counted in ``counters["bad"]``."""
    events = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if not line.strip():
                continue
            ev = parse_event_json(line)
            if ev is None:
                if counters is not None:
                    counters["bad"] = counters.get("bad", 0) + 1
                continue
            events.append(ev)
    return sorted(events, key=lambda e: e.t)


def _with_events_file(items: Iterator[can.Message | Event], path: Path, counters: dict) -> Iterator[can.Message | Event]:
    """``items`` merged by time with the events of the recording's events file, if it has one."""
    side = events_path(path)
    if not side.is_file():
        yield from items
        return
    events = read_events_file(side, counters)
    i = 0
    for item in items:
        t = item.t if isinstance(item, Event) else item.timestamp
        while i < len(events) and events[i].t <= t:
            yield events[i]
            i += 1
        yield item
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
        items = it(p, counters)
        if fmt in SIDECAR_FORMATS:
            items = _with_events_file(items, p, counters)
            if fmt == ".mf4" and events_path(p).is_file():
                # the channel map, before the frames: their times come back from MDF rounded to
                # the microsecond, and may fall just before the event that named their channel
                for ev in read_events_file(events_path(p)):
                    if ev.kind == "channels":
                        names.update({int(v) - 1: k for k, v in ev.fields.items() if v.isdigit()})
        for item in items:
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


def _by_time(frames: list, events: list) -> Iterator:
    """Frames and events merged by time, an event first at an equal time."""
    i = 0
    for m in frames:
        while i < len(events) and events[i].t <= m.timestamp:
            yield events[i]
            i += 1
        yield m
    yield from events[i:]
