"""candump text: the SocketCAN id word, cansend parsing, frame formatting, timestamps, candump lines.

Formats follow can-utils (``lib.c`` and ``candump.c``) byte for byte; see :mod:`rig.monitor`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from collections.abc import Callable, Sequence

import can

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


def error_class(msg: can.Message) -> int:
    """Error class bits of an error frame; an error frame without any is a bus error."""
    cls = msg.arbitration_id & CAN_ERR_MASK
    return cls or CAN_ERR_BUSERROR


def _length(msg: can.Message) -> int:
    if msg.is_remote_frame:
        return min(int(msg.dlc or 0), CAN_MAX_DLEN)
    n = len(msg.data) if msg.data is not None else 0
    return min(n, CANFD_MAX_DLEN if msg.is_fd else CAN_MAX_DLEN)


def fd_flags(msg: can.Message) -> int:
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
    word, extended, error = _parse_id(s, hash_at, bad)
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
    data = _parse_data(rest, maxlen, fd, bad)
    if fd and len(data) not in CANFD_LENGTHS:
        raise bad(f"CAN FD: {len(data)} data bytes; expected one of {', '.join(map(str, CANFD_LENGTHS))}")
    if error:
        return can.Message(arbitration_id=word & CAN_ERR_MASK, is_extended_id=False, is_error_frame=True,
                           data=bytes(data), dlc=len(data))
    return can.Message(arbitration_id=word, is_extended_id=extended, is_fd=fd, data=bytes(data),
                       bitrate_switch=bool(flags & CANFD_BRS), error_state_indicator=bool(flags & CANFD_ESI))


def _parse_id(s: str, hash_at: int, bad: Callable[[str], UsageError]) -> tuple[int, bool, bool]:
    """The id before the ``#`` at ``hash_at``: (id word, extended, error frame)."""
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
    return word, extended, error


def _parse_data(rest: str, maxlen: int, fd: bool, bad: Callable[[str], UsageError]) -> bytearray:
    """Hex data bytes, '.' separators allowed, at most ``maxlen``."""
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
    return data


# --------------------------------------------------------------------------- frame text


def format_short(msg: can.Message) -> str:
    """``sprint_canframe`` without separators: ``123#1122``, ``12345678#R2``, ``123##1AABB``."""
    if msg.is_error_frame:
        head = f"{CAN_ERR_FLAG | error_class(msg):08X}#"
    elif msg.is_extended_id:
        head = f"{msg.arbitration_id & CAN_EFF_MASK:08X}#"
    else:
        head = f"{msg.arbitration_id & CAN_SFF_MASK:03X}#"
    n = _length(msg)
    if msg.is_remote_frame and not msg.is_fd and not msg.is_error_frame:
        return head + (f"R{n}" if n else "R")
    if msg.is_fd:
        head += f"#{fd_flags(msg):X}"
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
        buf = f"{CAN_ERR_FLAG | error_class(msg):08X}  "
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
    cls = error_class(msg)
    data = bytes(msg.data or b"").ljust(8, b"\0")
    parts = []
    for i, name in enumerate(_ERROR_CLASSES):
        mask = 1 << i
        if not cls & mask:
            continue
        text = name
        if mask == _CAN_ERR_LOSTARB:
            text += f"{{at bit {data[0]}}}"
        elif mask == _CAN_ERR_CRTL:
            text += "{" + _bits(data[1], _CONTROLLER_PROBLEMS) + "}"
        elif mask == _CAN_ERR_PROT:
            loc = _PROTOCOL_LOCATIONS[data[3]] if 0 < data[3] < len(_PROTOCOL_LOCATIONS) else ""
            text += "{{" + _bits(data[2], _PROTOCOL_TYPES) + "}{" + loc + "}}"
        elif mask == _CAN_ERR_CNT:
            text += f"{{{{{data[6]}}}{{{data[7]}}}}}"
        parts.append(text)
    out = sep.join(parts)
    if not cls & _CAN_ERR_CNT and (data[6] or data[7]):
        out += sep + f"error-counter-tx-rx{{{{{data[6]}}}{{{data[7]}}}}}"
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
            extra = ("  RX " if msg.is_rx else "  TX ") + self._EXTRA[fd_flags(msg) & 3]
        return f" {self.ts.text(msg.timestamp)} {iface}{extra}  {format_long(msg, self.view, indent_sff=self.indent_sff)}"
