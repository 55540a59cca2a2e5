"""The embedded bus's record format: rig.bus.wire."""

from __future__ import annotations

import json

from rig.bus import wire


def test_frame_record_layout():
    rec = wire.frame_record(0x1ABCDEF0, wire.EXT | wire.FD | wire.BRS, 0, bytes(range(12)))
    assert len(rec) == wire.RECORD == 88
    kind, flags, ln, dlc, cid, ts, src, aux, seq = wire.FULL.unpack_from(rec)
    assert (kind, flags, ln, dlc, cid, ts, src, aux, seq) == (wire.FRAME, wire.EXT | wire.FD | wire.BRS, 12, 0, 0x1ABCDEF0, 0.0, 0, 0, 0)
    assert rec[24:36] == bytes(range(12)) and rec[36:] == bytes(52)


def test_control_messages_split_into_records_and_reassemble():
    msg = {"op": "stats", "payload": "x" * 1000, "n": [1, 2, 3]}
    raw = wire.ctrl_records(msg, serial=7)
    assert len(raw) % wire.RECORD == 0 and len(raw) // wire.RECORD > 10
    kinds = raw[0 :: wire.RECORD]
    assert set(kinds) == {wire.CTRL}
    asm = wire.CtrlAssembler()
    out = [asm.feed(raw, off) for off in range(0, len(raw), wire.RECORD)]
    assert out[:-1] == [None] * (len(out) - 1)
    assert out[-1] == msg


def test_malformed_control_message_is_reported_not_raised():
    bad = bytearray(wire.ctrl_records({"op": "x"}))
    bad[24] = ord("!")
    assert wire.CtrlAssembler().feed(bad, 0)["op"] == "malformed"
    not_obj = bytearray(wire.ctrl_records({"op": "x"}))
    payload = json.dumps([1, 2]).encode()
    not_obj[2] = len(payload)
    not_obj[24 : 24 + len(payload)] = payload
    assert wire.CtrlAssembler().feed(not_obj, 0)["op"] == "malformed"


def test_id_text_as_candump():
    assert wire.id_text(0x12, False) == "012"
    assert wire.id_text(0x12, True) == "00000012"
