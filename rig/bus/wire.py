"""The embedded bus's wire format between clients and the broker (Unix stream socket).

Everything on the socket is a sequence of fixed-size 88-byte records, so that a reader can find
every record's kind with one C-speed slice (``buf[0::RECORD]``) and handle whole batches:

====== ====== ===============================================================================
offset size   field
====== ====== ===============================================================================
0      u8     kind: ``FRAME`` (1), ``CTRL`` (2: a part of a JSON control message), ``SKIP`` (0)
1      u8     flags: ``EXT``, ``RTR``, ``ERR``, ``FD``, ``BRS``, ``ESI`` (frames);
              ``LAST`` (control parts)
2      u8     data length in bytes (0..64; control parts: bytes of JSON in this part)
3      u8     DLC as the sender gave it (classical frames may say 9..15 for 8 bytes)
4      u32    arbitration id (control parts: the message's serial number)
8      f64    timestamp, seconds since the epoch (set by the broker)
16     u16    source client id (set by the broker; 0 = the broker itself)
18     u16    control parts: index of the part
20     u32    broker sequence number (one total order per broker run)
24     64 B   data (frames) or JSON (control parts)
====== ====== ===============================================================================

All fields are little-endian. This module imports nothing heavy, so the broker starts fast.
"""

from __future__ import annotations

import json
import struct

RECORD = 88
HEADER = 24
DATA_MAX = 64

SKIP, FRAME, CTRL = 0, 1, 2

EXT, RTR, ERR, FD, BRS, ESI = 1, 2, 4, 8, 16, 32
LAST = 1

#: kind, flags, length, dlc, can_id
HEAD = struct.Struct("<BBBBI")
#: timestamp, src, aux, seq (at offset 8)
STAMP = struct.Struct("<dHHI")
#: the whole header
FULL = struct.Struct("<BBBBIdHHI")

#: SocketCAN error classes used by the embedded bus (linux/can/error.h).
CAN_ERR_PROT = 0x008
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_PROT_STUFF = 0x04

PROTOCOL_VERSION = 1


def frame_record(can_id: int, flags: int, dlc: int, data: bytes) -> bytes:
    """One FRAME record as a client sends it (timestamp, source and sequence left 0)."""
    n = len(data)
    return FULL.pack(FRAME, flags, n, dlc, can_id, 0.0, 0, 0, 0) + bytes(data).ljust(DATA_MAX, b"\0")


def ctrl_records(obj: dict, serial: int = 0) -> bytes:
    """A control message (JSON) split into CTRL records of at most 64 bytes each."""
    raw = json.dumps(obj, separators=(",", ":")).encode()
    parts = [raw[i : i + DATA_MAX] for i in range(0, len(raw), DATA_MAX)] or [b""]
    out = bytearray()
    last = len(parts) - 1
    for i, p in enumerate(parts):
        out += FULL.pack(CTRL, LAST if i == last else 0, len(p), 0, serial & 0xFFFFFFFF, 0.0, 0, i & 0xFFFF, 0)
        out += p.ljust(DATA_MAX, b"\0")
    return bytes(out)


class CtrlAssembler:
    """Collects CTRL parts of one connection into whole JSON messages."""

    __slots__ = ("parts",)

    def __init__(self) -> None:
        self.parts = bytearray()

    def feed(self, buf, off: int) -> dict | None:
        """Take the CTRL record at ``off``; return the message when its last part arrived.

        A malformed message returns ``{"op": "malformed"}`` rather than raising.
        """
        flags = buf[off + 1]
        n = min(buf[off + 2], DATA_MAX)
        self.parts += buf[off + HEADER : off + HEADER + n]
        if len(self.parts) > 1 << 20:
            self.parts.clear()
            return {"op": "malformed", "error": "control message longer than 1 MiB"}
        if not flags & LAST:
            return None
        raw = bytes(self.parts)
        self.parts.clear()
        try:
            obj = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as exc:
            return {"op": "malformed", "error": f"bad JSON: {exc}"}
        if not isinstance(obj, dict):
            return {"op": "malformed", "error": "control message is not a JSON object"}
        return obj


def id_text(can_id: int, extended: bool) -> str:
    """An identifier as candump writes it: 3 hex digits (standard) or 8 (extended)."""
    return f"{can_id:08X}" if extended else f"{can_id:03X}"
