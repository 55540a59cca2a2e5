"""DBC files, the codec, end-to-end protection and receive-side validity."""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import pytest

from rig.dbc import Codec, RxTracker, crc8_j1850, e2e_crc, load_dbc
from rig.errors import DbcError
from rig.secoc import SecOC

ROOT = Path(__file__).resolve().parents[2]
DCS = ROOT / "dbc" / "dcs.dbc"
HARNESS = ROOT / "dbc" / "harness.dbc"
DCS_NODES = {"core", "daq1", "daq2", "act_wf", "act_a8", "act_a125", "monitor"}


@pytest.mark.parametrize("path", [DCS, HARNESS], ids=["dcs", "harness"])
def test_dbc_loads_strict_and_is_complete(path):
    db = cantools.database.load_file(str(path), strict=True)
    assert db.nodes, "BU_ node list"
    node_names = {n.name for n in db.nodes}
    for m in db.messages:
        assert m.senders, f"{m.name} has a sender"
        assert set(m.senders) <= node_names
        names = {s.name for s in m.signals}
        if m.send_type == "Cyclic" or m.cycle_time:
            assert m.cycle_time, f"{m.name}: periodic message without GenMsgCycleTime"
        for s in m.signals:
            assert s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name} range"
        if path == DCS and m.cycle_time and m.name not in ("CORE_SMC",):
            # safety-relevant periodic DCS frames carry an alive counter and a CRC-8
            assert {"COUNTER", "CRC"} <= names, m.name


def test_dcs_message_plan_matches_design():
    db = load_dbc(str(DCS))
    plan = {m.name: (m.senders, m.cycle_time) for m in db.messages}
    assert plan["REF"] == (["core", "daq1"], 10)
    assert plan["DAQ_SPOOL"] == (["daq1"], 10)
    assert plan["DAQ_GASPATH"] == (["daq2"], 10)
    for a, n in (("WF", "act_wf"), ("A8", "act_a8"), ("A125", "act_a125")):
        assert plan[f"ACT_{a}_STATUS"] == ([n], 10)
    assert plan["CORE_DEMAND"] == (["core"], 10)
    assert plan["CORE_STATUS"] == (["core"], 10)
    assert plan["MON_CMD"][1] is None and plan["TEST_CMD"][1] is None
    units = {s.name: s.unit for s in db.get_message_by_name("CORE_DEMAND").signals}
    assert units["WF_DEMAND"] == "kg/s" and units["A8_DEMAND"] == "m2"


@pytest.mark.parametrize("path", [DCS, HARNESS], ids=["dcs", "harness"])
def test_canmatrix_independent_parser_agrees(path):
    canmatrix_formats = pytest.importorskip("canmatrix.formats")
    dbs = canmatrix_formats.loadp(str(path))
    cm = next(iter(dbs.values()))
    ct = cantools.database.load_file(str(path), strict=True)
    cm_msgs = {f.name: f for f in cm.frames}
    assert set(cm_msgs) == {m.name for m in ct.messages}
    for m in ct.messages:
        f = cm_msgs[m.name]
        assert f.arbitration_id.id == m.frame_id
        assert f.size == m.length
        assert {s.name for s in f.signals} == {s.name for s in m.signals}, m.name
        for s in m.signals:
            cs = f.signal_by_name(s.name)
            assert int(cs.size) == s.length, (m.name, s.name)
            assert float(cs.factor) == pytest.approx(s.scale), (m.name, s.name)
            assert bool(cs.is_signed) == s.is_signed, (m.name, s.name)
    assert {n.name for n in ct.nodes} == set(cm.ecus and [e.name for e in cm.ecus])


def test_crc8_j1850_check_value():
    # SAE J1850 CRC-8 check value over "123456789"
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(b"") == 0x00


def test_encode_fills_counter_and_crc_and_decodes():
    c = Codec(DCS, "dcs")
    enc = c.encoder("CORE_DEMAND", ["WF_DEMAND", "A8_DEMAND", "A125_DEMAND"])
    frames = [enc.encode({"WF_DEMAND": 1.2, "A8_DEMAND": 0.09712, "A125_DEMAND": 0.0137}) for _ in range(17)]
    counters = [c.decode(f).signals["COUNTER"] for f in frames]
    assert counters == [i % 16 for i in range(17)]
    d = c.decode(frames[0])
    assert d.status == "ok" and d.name == "CORE_DEMAND"
    assert d.signals["WF_DEMAND"] == pytest.approx(1.2, abs=5e-5)
    assert frames[0].data[0] == e2e_crc(0x130, frames[0].data, 0)


def test_corrupted_payload_fails_crc():
    c = Codec(DCS, "dcs")
    f = c.encode("CORE_DEMAND", {"WF_DEMAND": 1.0})
    data = bytearray(f.data)
    data[3] ^= 0x04
    bad = can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=bytes(data))
    assert c.decode(bad).status == "crc"


def test_out_of_range_values_are_clamped_and_counted():
    c = Codec(DCS, "dcs")
    enc = c.encoder("CORE_DEMAND")
    f = enc.encode({"WF_DEMAND": 99.0, "A8_DEMAND": -1.0, "A125_DEMAND": float("nan")})
    s = c.decode(f).signals
    assert s["WF_DEMAND"] == pytest.approx(3.27675)
    assert s["A8_DEMAND"] == 0
    assert enc.clamped == 3


def test_unknown_names_raise_at_construction():
    c = Codec(DCS, "dcs")
    with pytest.raises(DbcError, match=r"no message 'CORE_DEMANDS' \(did you mean 'CORE_DEMAND'\?\)"):
        c.encoder("CORE_DEMANDS")
    with pytest.raises(DbcError, match=r"CORE_DEMAND: no signal 'WF_DEMANDX' \(did you mean 'WF_DEMAND'\?\)"):
        c.encoder("CORE_DEMAND", ["WF_DEMANDX"])
    with pytest.raises(DbcError):
        RxTracker(c, ["NOPE"])


def test_decode_never_raises_on_bad_frames():
    c = Codec(DCS, "dcs")
    assert c.decode(can.Message(arbitration_id=0x7FF, data=b"\x00")).status == "unknown"
    assert c.decode(can.Message(arbitration_id=0x130, is_extended_id=False, data=b"\x00\x01")).status == "length"
    assert c.decode(can.Message(arbitration_id=0x130, is_extended_id=False, is_remote_frame=True, dlc=8)).status == "unknown"
    # MON_CMD with an undefined multiplexer value
    assert c.decode(can.Message(arbitration_id=0x200, is_extended_id=False, data=bytes(8))).status in ("length", "auth")


def test_tracker_counter_hysteresis_and_timeout():
    c = Codec(DCS, "dcs")
    enc = c.encoder("DAQ_SPOOL")
    tr = RxTracker(c, ["DAQ_SPOOL"], timeout_periods=5, max_bad_counter=3)
    t = 0.0
    for _ in range(4):
        assert tr.update(t, enc.encode({"NH_PCT": 100.0})).status == "ok"
        t += 0.01
    assert tr.valid("DAQ_SPOOL", t)
    # a sender whose counter is stuck: each repeat is a counter error; after 3 the message is invalid
    stuck = enc.encode({"NH_PCT": 100.0})
    statuses = []
    for _ in range(4):
        statuses.append(tr.update(t, stuck).status)
        t += 0.01
    assert statuses[-1] == "counter"
    assert not tr.valid("DAQ_SPOOL", t)
    # good frames bring it back, one success at a time (hysteresis)
    goods = []
    for _ in range(4):
        tr.update(t, enc.encode({"NH_PCT": 100.0}))
        goods.append(tr.valid("DAQ_SPOOL", t))
        t += 0.01
    assert goods[0] is False and goods[-1] is True
    # silence for more than 5 periods: timed out, counted once
    assert tr.valid("DAQ_SPOOL", t)
    assert not tr.valid("DAQ_SPOOL", t + 0.06)
    assert not tr.valid("DAQ_SPOOL", t + 0.07)
    assert tr.counts()["timeouts"] == 1
    # after a timeout the counter resynchronises without an error
    before = tr.counts()["counter"]
    enc.counter = 9
    assert tr.update(t + 0.2, enc.encode({"NH_PCT": 100.0})).status == "ok"
    assert tr.counts()["counter"] == before


def test_tracker_counts_crc_and_unknown():
    c = Codec(DCS, "dcs")
    tr = RxTracker(c, ["CORE_DEMAND"])
    f = c.encode("CORE_DEMAND", {})
    data = bytearray(f.data)
    data[0] ^= 1
    assert tr.update(0.0, can.Message(arbitration_id=0x130, is_extended_id=False, data=bytes(data))).status == "crc"
    assert tr.update(0.0, can.Message(arbitration_id=0x555, is_extended_id=False, data=b"")).status == "unknown"
    assert not tr.valid("CORE_DEMAND", 0.0)
    n = tr.counts()
    assert n["crc"] == 1 and n["unknown"] == 1


def test_secoc_accepts_fresh_refuses_forged_replayed_and_stale():
    c = Codec(DCS, "dcs")
    key = SecOC(bytes(range(32)))
    rx = SecOC(bytes(range(32)))
    now = 1_700_000_000_000
    f = c.encode("MON_CMD", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": 1.85}, freshness=now, secoc=key)
    d = c.decode(f, rx, now + 4)
    assert d.status == "ok"
    assert d.signals["SP_PI_T_DPCT"] == pytest.approx(1.85)
    assert c.decode(f, rx, now + 8).status == "replay"  # the same frame again
    assert c.decode(f, rx, now + 2000).status == "stale"  # recorded and replayed later
    forged = bytearray(f.data)
    forged[1] ^= 0x10  # change the setpoint, keep the MAC
    ff = can.Message(arbitration_id=0x200, is_extended_id=False, data=bytes(forged))
    assert c.decode(ff, SecOC(bytes(range(32))), now + 4).status == "auth"
    wrong_key = SecOC(b"\x01" * 32)
    g = c.encode("MON_CMD", {"CMD": 2, "LAW": 1}, freshness=now + 10, secoc=wrong_key)
    assert c.decode(g, rx, now + 12).status == "auth"
    assert rx.counts == {"ok": 1, "auth": 1, "replay": 1, "stale": 1}
    with pytest.raises(DbcError):
        c.encode("MON_CMD", {"CMD": 2, "LAW": 1})  # no key: refused at the sender
