"""Bus monitoring: candump-compatible text, cansend parsing, DBC decoding, schedule annotation, statistics.

Everything here is a pure function or a small object fed with frames (``can.Message``) and the
name of the bus they came from; nothing opens a socket. ``rig dump``, ``rig send``, the recorder
and the scenario runner share it.

Formats follow can-utils (``lib.c`` and ``candump.c``) byte for byte:

- **Screen line** (``candump``): ``" " + [timestamp + " "] + " " + IFACE + "  " + FRAME`` with the
  interface right-aligned to the longest name, for example ``"  vcan0  123   [8]  11 22 33"``.
  ``FRAME`` is ``sprint_long_canframe``: a standard id as 3 hex digits (indented by 5 once an
  extended frame has been seen), an extended id as 8; ``[n]`` for classic CAN, ``[nn]`` for CAN FD;
  ``remote request``; error frames as ``2000XXXX`` with ``ERRORFRAME``; ``-a`` ASCII and ``-i`` binary.
- **Log line** (``candump -L``): ``(1436509052.249713) vcan0 123#1122334455667788``; ``#R`` remote
  frames with an optional length, ``##F`` CAN FD with its flags nibble (BRS = 1, ESI = 2, as
  python-can writes and reads them).
- **Timestamps** ``-t a|A|d|z``: ``(%010u.%06u)``, ``(YYYY-MM-DD HH:MM:SS.uuuuuu)``, ``(%03u.%06u)``.
- **Filters** ``id:mask`` (match when ``rx_id & mask == id & mask``) and ``id~mask`` (inverted),
  as CAN_RAW applies them to the SocketCAN id word (EFF bit 31, RTR bit 30); an id written with
  8 digits is extended. ``#mask`` sets the error-class mask.

Error frames are shown by default (python-can's SocketCAN backend and the embedded bus deliver
them); ``#0`` hides them, ``#MASK`` keeps only those classes.
"""

from __future__ import annotations

import math
import re
import statistics
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import can

from rig.bus.bits import frame_time_s
from rig.errors import UsageError

# --------------------------------------------------------------------------- SocketCAN id word

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CAN_ERR_MASK = 0x1FFFFFFF
CAN_ERR_BUSERROR = 0x00000080

CANFD_BRS = 0x01
CANFD_ESI = 0x02

CAN_MAX_DLEN = 8
CANFD_MAX_DLEN = 64
#: Data lengths a CAN FD frame can have.
CANFD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def can_id_word(msg: can.Message) -> int:
    """The SocketCAN ``can_id`` of a frame: identifier plus EFF/RTR/ERR flag bits."""
    if msg.is_error_frame:
        return CAN_ERR_FLAG | (msg.arbitration_id & CAN_ERR_MASK)
    word = msg.arbitration_id & (CAN_EFF_MASK if msg.is_extended_id else CAN_SFF_MASK)
    if msg.is_extended_id:
        word |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        word |= CAN_RTR_FLAG
    return word


def _error_class(msg: can.Message) -> int:
    """Error class bits of an error frame; an error frame without any is a bus error."""
    cls = msg.arbitration_id & CAN_ERR_MASK
    return cls or CAN_ERR_BUSERROR


def _length(msg: can.Message) -> int:
    if msg.is_remote_frame:
        return min(int(msg.dlc or 0), CAN_MAX_DLEN)
    n = len(msg.data) if msg.data is not None else 0
    return min(n, CANFD_MAX_DLEN if msg.is_fd else CAN_MAX_DLEN)


def _fd_flags(msg: can.Message) -> int:
    return (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)


# --------------------------------------------------------------------------- cansend syntax

_HEX = set("0123456789abcdefABCDEF")
_FRAME_SYNTAX = "<can_id>#{data} | <can_id>#R{len} | <can_id>##<flags>{data}"


def parse_frame(text: str) -> can.Message:
    """Parse a frame in cansend syntax.

    ``123#DEADBEEF`` (standard id, 3 hex digits), ``12345678#11.22`` (extended id, 8 digits, '.'
    separators allowed), ``123#R`` / ``123#R3`` (remote frame with optional length 0..8),
    ``123##1AABB`` (CAN FD, flags nibble: 1 = BRS, 2 = ESI, then up to 64 bytes), and 8 digits with
    the error flag (``200000XX#...``) for an error frame.

    Raises
    ------
    UsageError
        ``bad frame "TEXT": REASON (expected ...)``: one line naming what is wrong.

    Examples
    --------
    >>> m = parse_frame("123#1122")
    >>> hex(m.arbitration_id), bytes(m.data).hex(), m.is_extended_id
    ('0x123', '1122', False)
    """
    s = text.strip()

    def bad(reason: str) -> UsageError:
        return UsageError(f'bad frame "{text}": {reason} (expected {_FRAME_SYNTAX})')

    hash_at = s.find("#")
    if hash_at < 0:
        raise bad("no '#' after the CAN id")
    id_text = s[:hash_at]
    if hash_at not in (3, 8):
        raise bad(f"the CAN id has {len(id_text)} hex digits; expected 3 (standard) or 8 (extended)")
    for c in id_text:
        if c not in _HEX:
            raise bad(f"CAN id: {c!r} is not a hex digit")
    word = int(id_text, 16)
    extended = hash_at == 8
    error = False
    if extended:
        if word & CAN_ERR_FLAG:
            error = True
        elif word > CAN_EFF_MASK:
            raise bad(f"extended id 0x{word:08X} is above 0x1FFFFFFF")
    elif word > CAN_SFF_MASK:
        raise bad(f"standard id 0x{word:03X} is above 0x7FF (use 8 digits for an extended id)")
    rest = s[hash_at + 1:]

    if rest[:1] in ("R", "r"):
        if error:
            raise bad("an error frame cannot be a remote frame")
        tail = rest[1:]
        dlc = 0
        if tail:
            if len(tail) != 1 or not tail.isdigit() or int(tail) > CAN_MAX_DLEN:
                raise bad(f"remote frame length {tail!r}: expected one digit 0..8")
            dlc = int(tail)
        return can.Message(arbitration_id=word, is_extended_id=True if extended else False,
                           is_remote_frame=True, dlc=dlc, data=None)

    fd = False
    flags = 0
    maxlen = CAN_MAX_DLEN
    if rest[:1] == "#":
        if error:
            raise bad("an error frame cannot be a CAN FD frame")
        fd = True
        maxlen = CANFD_MAX_DLEN
        if len(rest) < 2 or rest[1] not in _HEX:
            raise bad("CAN FD: expected a flags nibble (0..F) after '##'")
        flags = int(rest[1], 16)
        rest = rest[2:]
    data = bytearray()
    i = 0
    while i < len(rest):
        if rest[i] == ".":
            i += 1
            continue
        pair = rest[i:i + 2]
        if len(pair) < 2:
            raise bad("data: odd number of hex digits")
        for c in pair:
            if c not in _HEX:
                raise bad(f"data: {c!r} is not a hex digit")
        data.append(int(pair, 16))
        i += 2
        if len(data) > maxlen:
            more = " (use ## for CAN FD)" if not fd else ""
            raise bad(f"data: more than {maxlen} bytes{more}")
    if fd and len(data) not in CANFD_LENGTHS:
        raise bad(f"CAN FD: {len(data)} data bytes; expected one of {', '.join(map(str, CANFD_LENGTHS))}")
    if error:
        return can.Message(arbitration_id=word & CAN_ERR_MASK, is_extended_id=False, is_error_frame=True,
                           data=bytes(data), dlc=len(data))
    return can.Message(arbitration_id=word, is_extended_id=extended, is_fd=fd, data=bytes(data),
                       bitrate_switch=bool(flags & CANFD_BRS), error_state_indicator=bool(flags & CANFD_ESI))


# --------------------------------------------------------------------------- frame text


def format_short(msg: can.Message) -> str:
    """``sprint_canframe`` without separators: ``123#1122``, ``12345678#R2``, ``123##1AABB``."""
    if msg.is_error_frame:
        head = f"{CAN_ERR_FLAG | _error_class(msg):08X}#"
    elif msg.is_extended_id:
        head = f"{msg.arbitration_id & CAN_EFF_MASK:08X}#"
    else:
        head = f"{msg.arbitration_id & CAN_SFF_MASK:03X}#"
    n = _length(msg)
    if msg.is_remote_frame and not msg.is_fd and not msg.is_error_frame:
        return head + ("R%d" % n if n else "R")
    if msg.is_fd:
        head += f"#{_fd_flags(msg):X}"
    return head + bytes(msg.data[:n]).hex().upper()


@dataclass
class View:
    """What ``sprint_long_canframe`` shows besides id, length and data (candump -a, -i, -e)."""

    ascii: bool = False
    binary: bool = False
    errors: bool = False


def format_long(msg: can.Message, view: View | None = None, *, indent_sff: bool = False) -> str:
    """``sprint_long_canframe``: ``123   [8]  11 22 33 44 55 66 77 88``.

    Parameters
    ----------
    msg : can.Message
    view : View, optional
        ASCII (``-a``), binary (``-i``) and error details (``-e``).
    indent_sff : bool
        Indent standard ids by 5 columns (candump does once it has seen an extended frame).
    """
    view = view or View()
    n = _length(msg)
    if msg.is_error_frame:
        buf = f"{CAN_ERR_FLAG | _error_class(msg):08X}  "
    elif msg.is_extended_id:
        buf = f"{msg.arbitration_id & CAN_EFF_MASK:08X}  "
    elif indent_sff:
        buf = f"     {msg.arbitration_id & CAN_SFF_MASK:03X}  "
    else:
        buf = f"{msg.arbitration_id & CAN_SFF_MASK:03X}  "
    if not msg.is_fd:
        buf += f" [{n}] "
        if msg.is_remote_frame and not msg.is_error_frame:
            return buf + " remote request"
    else:
        buf += f"[{n:02d}] "
    data = bytes(msg.data[:n]) if msg.data is not None else b""
    if view.binary:
        dlen = 9
        buf += "".join(" " + format(b, "08b") for b in data)
    else:
        dlen = 3
        buf += "".join(f" {b:02X}" for b in data)
    if n <= CAN_MAX_DLEN:
        if msg.is_error_frame:
            buf += "ERRORFRAME".rjust(dlen * (8 - n) + 13)
        elif view.ascii:
            buf += "'".rjust(dlen * (8 - n) + 4)
            buf += "".join(chr(b) if 0x1F < b < 0x7F else "." for b in data) + "'"
    if view.errors and msg.is_error_frame:
        buf += "\n\t" + error_frame_text(msg, "\n\t")
    return buf


_ERROR_CLASSES = (
    "tx-timeout", "lost-arbitration", "controller-problem", "protocol-violation", "transceiver-status",
    "no-acknowledgement-on-tx", "bus-off", "bus-error", "restarted-after-bus-off", "error-counter-tx-rx",
)
_CONTROLLER_PROBLEMS = (
    "rx-overflow", "tx-overflow", "rx-error-warning", "tx-error-warning", "rx-error-passive",
    "tx-error-passive", "back-to-error-active",
)
_PROTOCOL_TYPES = (
    "single-bit-error", "frame-format-error", "bit-stuffing-error", "tx-dominant-bit-error",
    "tx-recessive-bit-error", "bus-overload", "active-error", "error-on-tx",
)
_PROTOCOL_LOCATIONS = (
    "unspecified", "unspecified", "id.28-to-id.21", "start-of-frame", "bit-srtr", "bit-ide",
    "id.20-to-id.18", "id.17-to-id.13", "crc-sequence", "reserved-bit-0", "data-field",
    "data-length-code", "bit-rtr", "reserved-bit-1", "id.4-to-id.0", "id.12-to-id.5", "unspecified",
    "active-error-flag", "intermission", "tolerate-dominant-bits", "unspecified", "unspecified",
    "passive-error-flag", "error-delimiter", "crc-delimiter", "acknowledge-slot", "end-of-frame",
    "acknowledge-delimiter", "overload-flag", "unspecified", "unspecified", "unspecified",
)
_CAN_ERR_LOSTARB, _CAN_ERR_CRTL, _CAN_ERR_PROT, _CAN_ERR_CNT = 0x02, 0x04, 0x08, 0x200


def _bits(value: int, names: Sequence[str]) -> str:
    return ",".join(name for i, name in enumerate(names) if value & (1 << i))


def error_frame_text(msg: can.Message, sep: str = ",") -> str:
    """Human-readable error classes of an error frame (``snprintf_can_error_frame``)."""
    cls = _error_class(msg)
    data = bytes(msg.data or b"").ljust(8, b"\0")
    parts = []
    for i, name in enumerate(_ERROR_CLASSES):
        mask = 1 << i
        if not cls & mask:
            continue
        text = name
        if mask == _CAN_ERR_LOSTARB:
            text += "{at bit %d}" % data[0]
        elif mask == _CAN_ERR_CRTL:
            text += "{" + _bits(data[1], _CONTROLLER_PROBLEMS) + "}"
        elif mask == _CAN_ERR_PROT:
            loc = _PROTOCOL_LOCATIONS[data[3]] if 0 < data[3] < len(_PROTOCOL_LOCATIONS) else ""
            text += "{{" + _bits(data[2], _PROTOCOL_TYPES) + "}{" + loc + "}}"
        elif mask == _CAN_ERR_CNT:
            text += "{{%d}{%d}}" % (data[6], data[7])
        parts.append(text)
    out = sep.join(parts)
    if not cls & _CAN_ERR_CNT and (data[6] or data[7]):
        out += sep + "error-counter-tx-rx{{%d}{%d}}" % (data[6], data[7])
    return out


# --------------------------------------------------------------------------- timestamps

TIMESTAMP_MODES = ("a", "A", "d", "z")


class Timestamps:
    """candump's ``-t`` column: ``a`` absolute, ``A`` with date, ``d`` delta, ``z`` from zero.

    ``text(t)`` returns the column with its trailing space, or "" when no mode is set.
    """

    def __init__(self, mode: str | None):
        if mode not in (None, "", *TIMESTAMP_MODES):
            raise UsageError(f"timestamp mode {mode!r}: expected one of a, A, d, z")
        self.mode = mode or None
        self._last_us: int | None = None

    @staticmethod
    def _us(t: float) -> int:
        return int(round((t or 0.0) * 1e6))

    def text(self, t: float) -> str:
        if self.mode is None:
            return ""
        us = self._us(t)
        if self.mode == "a":
            sec, usec = divmod(us, 1_000_000)
            return f"({sec:010d}.{usec:06d}) "
        if self.mode == "A":
            sec, usec = divmod(us, 1_000_000)
            return "(" + time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(sec)) + f".{usec:06d}) "
        if self._last_us is None:
            self._last_us = us
        diff = max(us - self._last_us, 0)
        if self.mode == "d":
            self._last_us = us
        sec, usec = divmod(diff, 1_000_000)
        return f"({sec:03d}.{usec:06d}) "


# --------------------------------------------------------------------------- filters

_FILTER_RE = re.compile(r"^([0-9A-Fa-f]{1,8})([:~])([0-9A-Fa-f]{1,8})$")
_ERRMASK_RE = re.compile(r"^#([0-9A-Fa-f]{1,8})$")


@dataclass(frozen=True)
class IdFilter:
    """One CAN_RAW filter: ``rx & mask == can_id & mask`` (or ``!=`` when inverted)."""

    can_id: int
    mask: int
    inverted: bool = False

    def matches(self, word: int) -> bool:
        hit = (word & self.mask) == (self.can_id & self.mask)
        return hit != self.inverted

    def as_python_can(self) -> dict:
        """The python-can ``can_filters`` entry (positive filters only)."""
        d = {"can_id": self.can_id & CAN_EFF_MASK, "can_mask": self.mask & CAN_EFF_MASK}
        if self.mask & CAN_EFF_FLAG:
            d["extended"] = bool(self.can_id & CAN_EFF_FLAG)
        return d


def is_filter_spec(text: str) -> bool:
    """Is ``text`` a filter (``id:mask``, ``id~mask`` or ``#errmask``) rather than a bus name?"""
    return bool(_FILTER_RE.match(text) or _ERRMASK_RE.match(text))


@dataclass
class FilterSet:
    """The filters of one bus: frames pass when any id filter matches (all pass without filters).

    ``err_mask`` selects the error classes shown (default: all).
    """

    filters: list[IdFilter] = field(default_factory=list)
    err_mask: int = CAN_ERR_MASK

    @classmethod
    def parse(cls, specs: Iterable[str]) -> "FilterSet":
        """Parse ``id:mask``, ``id~mask`` and ``#errmask`` specs (candump syntax, hex)."""
        fs = cls()
        for spec in specs:
            m = _FILTER_RE.match(spec)
            if m:
                can_id, kind, mask = int(m.group(1), 16), m.group(2), int(m.group(3), 16)
                if len(m.group(1)) == 8:
                    can_id |= CAN_EFF_FLAG
                fs.filters.append(IdFilter(can_id, mask & ~CAN_ERR_FLAG & 0xFFFFFFFF, kind == "~"))
                continue
            m = _ERRMASK_RE.match(spec)
            if m:
                fs.err_mask = int(m.group(1), 16) & CAN_ERR_MASK
                continue
            raise UsageError(f"filter {spec!r}: expected <can_id>:<can_mask>, <can_id>~<can_mask> or #<error_mask> (hex)")
        return fs

    def matches(self, msg: can.Message) -> bool:
        if msg.is_error_frame:
            return bool(_error_class(msg) & self.err_mask)
        if not self.filters:
            return True
        word = can_id_word(msg)
        return any(f.matches(word) for f in self.filters)

    def python_can_filters(self) -> list[dict] | None:
        """Filters a python-can bus can apply itself, or None when software filtering is needed."""
        if not self.filters or any(f.inverted for f in self.filters):
            return None
        return [f.as_python_can() for f in self.filters]


# --------------------------------------------------------------------------- candump lines


class CandumpFormatter:
    """Turns (bus name, frame) into candump's screen or log line.

    Parameters
    ----------
    names : sequence of str
        The interface names shown; the column is right-aligned to the longest.
    timestamp : {None, "a", "A", "d", "z"}
        ``-t`` mode.
    log : bool
        ``-L``: log-file format (absolute timestamps, or from zero with ``-t z``).
    view : View
        ``-a``, ``-i``, ``-e``.
    extra : bool
        ``-x``: RX/TX and the BRS/ESI flags.
    """

    _EXTRA = ("- -", "B -", "- E", "B E")

    def __init__(self, names: Sequence[str], *, timestamp: str | None = None, log: bool = False,
                 view: View | None = None, extra: bool = False):
        self.width = max((len(n) for n in names), default=0)
        self.log = log
        self.view = view or View()
        self.extra = extra
        if log:
            self.ts = Timestamps("z" if timestamp == "z" else "a")
        else:
            self.ts = Timestamps(timestamp)
        self.indent_sff = False

    def line(self, name: str, msg: can.Message) -> str:
        if len(name) > self.width:
            self.width = len(name)
        if msg.is_extended_id and not msg.is_error_frame:
            self.indent_sff = True
        iface = name.rjust(self.width)
        if self.log:
            tail = (" R" if msg.is_rx else " T") if self.extra else ""
            return f"{self.ts.text(msg.timestamp)}{iface} {format_short(msg)}{tail}"
        extra = ""
        if self.extra:
            extra = ("  RX " if msg.is_rx else "  TX ") + self._EXTRA[_fd_flags(msg) & 3]
        return f" {self.ts.text(msg.timestamp)} {iface}{extra}  {format_long(msg, self.view, indent_sff=self.indent_sff)}"


# --------------------------------------------------------------------------- DBC decoding


def _format_value(sig, value) -> str:
    if sig.unit is None or isinstance(value, str) or type(value).__name__ == "NamedSignalValue":
        return f"{sig.name}: {value}"
    return f"{sig.name}: {value} {sig.unit}"


class DbcDecoder:
    """Appends ``:: MSG(sig: value unit, ...)`` exactly as ``cantools decode --single-line`` does.

    A frame whose E2E CRC is wrong gets `` !CRC`` after the decoded text, so corrupted frames stand
    out; on good traffic the line equals cantools' output.

    Parameters
    ----------
    db : cantools Database
        The bus's DBC (``rig.dbc.load_dbc``).
    check_e2e : bool
        Check the CRC of E2E-protected messages.
    """

    def __init__(self, db, *, check_e2e: bool = True):
        self.db = db
        self.check_e2e = check_e2e
        self._crc_pos: dict[int, int] = {}
        for m in db.messages:
            names = {s.name for s in m.signals}
            if "CRC" in names and "COUNTER" in names:
                sig = m.get_signal_by_name("CRC")
                if sig.length == 8 and sig.start % 8 == 0:
                    self._crc_pos[m.frame_id] = sig.start // 8

    def suffix(self, msg: can.Message) -> str:
        """The text to append to a candump line ("" for an error frame, as cantools does)."""
        if msg.is_error_frame:
            return ""
        frame_id = msg.arbitration_id
        try:
            message = self.db.get_message_by_frame_id(frame_id)
        except KeyError:
            return f" :: Unknown frame id {frame_id} (0x{frame_id:x})"
        data = b"" if msg.is_remote_frame else bytes(msg.data)
        try:
            decoded = message.decode(data, decode_choices=True, scaling=True, allow_truncated=False,
                                     allow_excess=False)
        except Exception as exc:  # cantools DecodeError and friends: print like cantools does
            return f" :: {exc}"
        parts = [_format_value(sig, decoded[sig.name]) for sig in message.signals if sig.name in decoded]
        text = f" :: {message.name}({', '.join(parts)})"
        if self.check_e2e:
            pos = self._crc_pos.get(message.frame_id)
            if pos is not None and len(data) == message.length:
                from rig.dbc import e2e_crc

                if data[pos] != e2e_crc(message.frame_id, data, pos):
                    text += " !CRC"
        return text


# --------------------------------------------------------------------------- schedule annotation


@dataclass(frozen=True)
class Window:
    """One window of the schedule matrix, as the monitor needs it.

    Parameters
    ----------
    name : str
        The window's name (its owner node for an exclusive window).
    offset_us : float
        Start of the window after the start of REF.
    length_us : float
        Length of the window (its Tx_Enable interval for an exclusive window).
    exclusive : bool
        An exclusive window (one owner) rather than an arbitrating one.
    messages : mapping of frame id -> (repeat, cycle_offset)
        Messages planned in this window: sent in basic cycles where
        ``cycle % repeat == cycle_offset``.
    tx_enable_us : float, optional
        How long after the window's start a planned frame may start; later is ``late``
        (default: the whole window).
    """

    name: str
    offset_us: float
    length_us: float
    exclusive: bool = True
    messages: Mapping[int, tuple[int, int]] = field(default_factory=dict)
    tx_enable_us: float | None = None

    def plans(self, frame_id: int, cycle: int | None) -> bool:
        rc = self.messages.get(frame_id)
        if rc is None:
            return False
        repeat, off = rc
        return cycle is None or repeat <= 1 or cycle % repeat == off % repeat


class ScheduleAnnotator:
    """Annotates each frame with its basic cycle, window and offset error, from the REF frames seen.

    The cycle count comes from REF.CYCLE_COUNT; the offset of a frame is the time between the start
    of the last REF and the start of the frame (receive timestamps minus the frame's own duration
    on the bus when ``frame_time_s`` is given). A frame planned in an exclusive window gets
    ``err_us`` = offset - planned offset, flagged `` early`` (before the window) or `` late``
    (after its Tx enable interval); a frame in an arbitrating window gets the window's name, one
    in another node's exclusive window `` unplanned``; elsewhere ``window=none``.

    Parameters
    ----------
    ref_id : int
        CAN id of REF.
    windows : sequence of Window
        The schedule matrix (may be empty: then only cycle and offset are shown).
    decode_cycle : callable(bytes) -> int
        Reads CYCLE_COUNT from a REF payload.
    frame_time_s : callable(can.Message) -> float, optional
        Duration of a frame on the bus (bit timing); None: receive times are used as they are.
    tolerance_us : float
        Timestamp resolution allowed before a frame counts as early or late.
    """

    def __init__(self, ref_id: int, windows: Sequence[Window], decode_cycle: Callable[[bytes], int],
                 frame_time_s: Callable[[can.Message], float] | None = None, tolerance_us: float = 2.0):
        self.ref_id = ref_id
        self.tolerance_us = tolerance_us
        self.windows = list(windows)
        self.decode_cycle = decode_cycle
        self.frame_time_s = frame_time_s or (lambda m: 0.0)
        self.t_ref: float | None = None
        self.cycle: int | None = None
        self._planned: dict[int, list[Window]] = {}
        for w in self.windows:
            for fid in w.messages:
                self._planned.setdefault(fid, []).append(w)

    def _start(self, msg: can.Message) -> float:
        return (msg.timestamp or 0.0) - self.frame_time_s(msg)

    def annotate(self, msg: can.Message) -> str:
        if msg.is_error_frame:
            return ""
        if msg.arbitration_id == self.ref_id and not msg.is_extended_id and not msg.is_remote_frame:
            try:
                self.cycle = int(self.decode_cycle(bytes(msg.data)))
            except Exception:  # a malformed REF: keep the timing, lose the count
                self.cycle = None
            self.t_ref = self._start(msg)
            return f" :: cycle={self.cycle if self.cycle is not None else '?'} window=REF"
        cyc = self.cycle if self.cycle is not None else "?"
        if self.t_ref is None:
            return f" :: cycle={cyc} window=? (no REF yet)"
        off_us = (self._start(msg) - self.t_ref) * 1e6
        for w in self._planned.get(msg.arbitration_id, ()):
            if w.plans(msg.arbitration_id, self.cycle):
                err = off_us - w.offset_us
                enable = w.tx_enable_us if w.tx_enable_us is not None else w.length_us
                flag = " early" if err < -self.tolerance_us else (" late" if err > enable + self.tolerance_us else "")
                return f" :: cycle={cyc} window={w.name} offset_us={off_us:.0f} err_us={err:+.0f}{flag}"
        for w in self.windows:
            if w.offset_us <= off_us <= w.offset_us + w.length_us:
                kind = "" if not w.exclusive else " unplanned"
                return f" :: cycle={cyc} window={w.name} offset_us={off_us:.0f}{kind}"
        return f" :: cycle={cyc} window=none offset_us={off_us:.0f}"


# --------------------------------------------------------------------------- statistics


@dataclass
class IdStats:
    """Frames of one id on one bus, over the current interval and in total."""

    bus: str
    frame_id: int
    extended: bool
    name: str = ""
    total: int = 0
    count: int = 0
    first_t: float | None = None
    last_t: float | None = None
    periods_s: list[float] = field(default_factory=list)
    last_data: bytes = b""


@dataclass
class StatsRow:
    """One line of the statistics table."""

    bus: str
    frame_id: int
    extended: bool
    name: str
    total: int
    rate_hz: float
    period_ms: float | None
    jitter_ms: float | None
    max_dev_ms: float | None
    nominal_ms: float | None


class BusStats:
    """Per-id rate and period jitter and per-bus load, refreshed per interval (canbusload, cansniffer).

    Feed frames with :meth:`add` (bus time from ``msg.timestamp``); :meth:`snapshot` closes the
    interval at ``now`` (same clock) and returns the rows and the bus loads; :meth:`render` makes
    the table.

    Parameters
    ----------
    bitrates : mapping of bus -> bit/s
    names : mapping of bus -> callable(frame id, extended) -> (message name, nominal period ms or None)
    """

    def __init__(self, bitrates: Mapping[str, float], names: Mapping[str, Callable[[int, bool], tuple[str, float | None]]] | None = None,
                 data_bitrates: Mapping[str, float] | None = None):
        self.bitrates = dict(bitrates)
        self.data_bitrates = dict(data_bitrates or {})
        self.names = dict(names or {})
        self.ids: dict[tuple[str, int, bool], IdStats] = {}
        self.busy_s: dict[str, float] = {b: 0.0 for b in self.bitrates}
        self.frames: dict[str, int] = {b: 0 for b in self.bitrates}
        self.errors: dict[str, int] = {b: 0 for b in self.bitrates}
        self.t0: float | None = None

    def add(self, bus: str, msg: can.Message) -> None:
        t = msg.timestamp or 0.0
        if self.t0 is None:
            self.t0 = t
        rate = self.bitrates.get(bus) or 500_000
        self.busy_s[bus] = self.busy_s.get(bus, 0.0) + frame_time_s(msg, rate, self.data_bitrates.get(bus))
        self.frames[bus] = self.frames.get(bus, 0) + 1
        if msg.is_error_frame:
            self.errors[bus] = self.errors.get(bus, 0) + 1
            return
        key = (bus, msg.arbitration_id, bool(msg.is_extended_id))
        st = self.ids.get(key)
        if st is None:
            name = ""
            lookup = self.names.get(bus)
            if lookup is not None:
                name = lookup(msg.arbitration_id, bool(msg.is_extended_id))[0]
            st = self.ids[key] = IdStats(bus, msg.arbitration_id, bool(msg.is_extended_id), name)
        if st.last_t is not None and t >= st.last_t:
            st.periods_s.append(t - st.last_t)
        st.last_t = t
        if st.count == 0:
            st.first_t = t
        st.total += 1
        st.count += 1
        st.last_data = bytes(msg.data or b"")

    def snapshot(self, now: float) -> tuple[list[StatsRow], dict[str, float], dict[str, float]]:
        """Close the interval ending at ``now``: rows, bus load % and frames/s per bus."""
        start = self.t0 if self.t0 is not None else now
        span = max(now - start, 1e-9)
        rows = []
        for key in sorted(self.ids):
            st = self.ids[key]
            per = st.periods_s
            mean = statistics.fmean(per) if per else None
            jit = statistics.pstdev(per) if len(per) > 1 else (0.0 if per else None)
            dev = max(abs(p - mean) for p in per) if per else None
            nominal = None
            lookup = self.names.get(st.bus)
            if lookup is not None:
                nominal = lookup(st.frame_id, st.extended)[1]
            # the rate from the frames' own spacing when there are two or more, else per interval
            if st.count >= 2 and st.last_t > st.first_t:
                rate = (st.count - 1) / (st.last_t - st.first_t)
            else:
                rate = st.count / span
            rows.append(StatsRow(st.bus, st.frame_id, st.extended, st.name, st.total, rate,
                                 mean * 1e3 if mean is not None else None,
                                 jit * 1e3 if jit is not None else None,
                                 dev * 1e3 if dev is not None else None, nominal))
            st.count = 0
            st.periods_s = []
        load = {b: 100.0 * self.busy_s.get(b, 0.0) / span for b in self.frames}
        fps = {b: self.frames.get(b, 0) / span for b in self.frames}
        for b in self.frames:
            self.busy_s[b] = 0.0
            self.frames[b] = 0
        self.t0 = now
        return rows, load, fps

    def render(self, rows: Sequence[StatsRow], load: Mapping[str, float], fps: Mapping[str, float]) -> str:
        out = []
        for bus in sorted(set(load) | {r.bus for r in rows}):
            rate = self.bitrates.get(bus, 0)
            errs = self.errors.get(bus, 0)
            out.append(f"{bus}: load {load.get(bus, 0.0):5.1f} % at {rate / 1000:g} kbit/s, "
                       f"{fps.get(bus, 0.0):7.1f} frames/s, {errs} error frames")
            out.append(f"  {'id':>8}  {'message':<16} {'total':>8} {'rate_hz':>8} {'period_ms':>9} "
                       f"{'nominal':>7} {'jitter_ms':>9} {'maxdev_ms':>9}")
            for r in rows:
                if r.bus != bus:
                    continue
                ident = f"{r.frame_id:08X}" if r.extended else f"{r.frame_id:03X}"

                def f(v, fmt):
                    return format(v, fmt) if v is not None else "-"

                out.append(f"  {ident:>8}  {r.name[:16]:<16} {r.total:>8d} {r.rate_hz:>8.1f} "
                           f"{f(r.period_ms, '9.3f'):>9} {f(r.nominal_ms, '7g'):>7} "
                           f"{f(r.jitter_ms, '9.3f'):>9} {f(r.max_dev_ms, '9.3f'):>9}")
        return "\n".join(out)


# --------------------------------------------------------------------------- progress line


class Progress:
    """A live status line on a stream (stderr): frames, rate, elapsed; at most a few updates a second.

    Parameters
    ----------
    stream : file
        Where to write (usually ``sys.stderr``); nothing is written when it is not a terminal
        unless ``force`` is set.
    label : str
        First word of the line ("recording", "replaying").
    """

    def __init__(self, stream, label: str, *, force: bool = False, interval_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic):
        self.stream = stream
        self.label = label
        self.enabled = force or bool(getattr(stream, "isatty", lambda: False)())
        self.interval_s = interval_s
        self.clock = clock
        self.t0 = clock()
        self._last = -math.inf
        self._recent: deque[tuple[float, int]] = deque(maxlen=32)

    def text(self, frames: int, extra: str = "") -> str:
        now = self.clock()
        elapsed = now - self.t0
        self._recent.append((now, frames))
        t_old, f_old = self._recent[0]
        rate = (frames - f_old) / (now - t_old) if now > t_old else 0.0
        line = f"{self.label}: {frames} frames, {rate:.0f} frames/s, {elapsed:.1f} s"
        return line + (f", {extra}" if extra else "")

    def update(self, frames: int, extra: str = "", *, final: bool = False) -> None:
        now = self.clock()
        if not self.enabled or (not final and now - self._last < self.interval_s):
            return
        self._last = now
        self.stream.write("\r\x1b[K" + self.text(frames, extra) + ("\n" if final else ""))
        self.stream.flush()
