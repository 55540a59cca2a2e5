"""DBC decoding of candump lines: `` :: MSG(sig: value unit, ...)`` as ``cantools decode`` prints it."""

from __future__ import annotations

import can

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
