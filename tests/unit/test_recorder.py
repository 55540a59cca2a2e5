"""rig.recorder: formats by suffix, events, TEST_CMD fault stamps, fault intervals, crash safety."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import cantools
import pytest

from rig import faults, secoc
from rig.dbc import Codec
from rig.errors import UsageError
from rig.recorder import (
    Event,
    Recorder,
    event_json,
    events_path,
    fault_intervals,
    format_event,
    parse_event,
    parse_event_json,
    read_recording,
)

ROOT = Path(__file__).resolve().parents[2]
DCS = ROOT / "dbc" / "dcs.dbc"
HARNESS = ROOT / "dbc" / "harness.dbc"
T0 = 1_700_000_000.0


def frames(n=20):
    out = []
    for i in range(n):
        out.append(("dcs", can.Message(timestamp=T0 + 0.01 * i, arbitration_id=0x100 + (i % 3), data=bytes([i] * 5),
                                       is_extended_id=False)))
        out.append(("harness", can.Message(timestamp=T0 + 0.01 * i + 0.002, arbitration_id=0x18FF50E5,
                                           data=bytes([i, 255 - i]), is_extended_id=True)))
    out.append(("dcs", can.Message(timestamp=T0 + 1.0, arbitration_id=0x2AB, is_remote_frame=True, dlc=3,
                                   is_extended_id=False)))
    out.append(("dcs", can.Message(timestamp=T0 + 1.001, arbitration_id=0x100, is_error_frame=True,
                                   data=bytes(8))))
    return out


@pytest.mark.parametrize("suffix, inline", [(".log", False), (".log", True), (".asc", False), (".blf", False),
                                            (".mf4", False)], ids=["log", "log-inline", "asc", "blf", "mf4"])
def test_formats_round_trip_frames_channels_and_events(tmp_path, suffix, inline):
    path = tmp_path / f"run{suffix}"
    clock = iter(T0 + 0.5 + 0.001 * k for k in range(1000)).__next__
    with Recorder(path, clock=clock, events_inline=inline) as rec:
        for bus, m in frames():
            rec.record(m, bus)
        rec.stamp("fault-inject", {"fault": "lock", "target": "a8", "auth": "ok"}, t=T0 + 0.05)
        rec.mark("operator note: spool up", t=T0 + 0.06)
        rec.mark_gap("dcs", "reconnect", t=T0 + 0.07)
    back = read_recording(path)
    want = frames()
    assert back.bad_lines == 0
    assert len(back.frames) == len(want)
    base = back.frames[0].timestamp - want[0][1].timestamp  # .asc keeps times relative to its start
    for (bus, a), b in zip(want, back.frames):
        assert b.channel == bus
        assert b.is_error_frame == a.is_error_frame
        if a.is_error_frame and suffix == ".asc":
            continue  # an ASC "ErrorFrame" line has no error class and no data
        assert (b.arbitration_id, b.is_extended_id, b.is_remote_frame) == \
            (a.arbitration_id, a.is_extended_id, a.is_remote_frame)
        if not a.is_remote_frame and not a.is_error_frame:
            assert bytes(b.data) == bytes(a.data)
        assert b.timestamp - base == pytest.approx(a.timestamp, abs=2e-6)
    kinds = [e.kind for e in back.events]
    assert kinds[0] == "start" and kinds[-1] == "stop"
    ev = {e.kind: e for e in back.events}
    assert ev["fault-inject"].fields == {"fault": "lock", "target": "a8", "auth": "ok"}
    assert ev["fault-inject"].t - base == pytest.approx(T0 + 0.05, abs=2e-6)
    assert ev["mark"].fields["text"] == "operator note: spool up"
    assert ev["gap"].fields == {"bus": "dcs", "reason": "reconnect"}
    assert back.channels == ["dcs", "harness"]
    # the events are beside a .log (unless inline) and an .mf4, in the file for the others
    assert events_path(path).is_file() == (suffix in (".log", ".mf4") and not inline)


def test_log_file_is_pure_candump_log_with_its_events_beside_it(tmp_path):
    path = tmp_path / "run.log"
    with Recorder(path) as rec:
        for bus, m in frames(3):
            rec.record(m, bus)
        rec.stamp("fault-clear", {"fault": "lock", "target": "a8"}, t=T0 + 0.015)
    lines = path.read_text().splitlines()
    assert all(line.startswith("(") for line in lines)
    assert "(1700000000.000000) dcs 100#0000000000 R" in lines
    assert "(1700000001.001000) dcs 20000100#0000000000000000" in lines
    # every python-can reader reads the file as it is, and cantools' log parser too
    assert len(list(can.LogReader(str(path)))) == len(list(can.CanutilsLogReader(str(path)))) == len(frames(3))
    # (cantools reads data and remote frames; an error frame's id has more than 29 bits)
    n_data = len([m for _, m in frames(3) if not m.is_error_frame])
    assert sum(1 for _ in cantools.logreader.Parser(io.StringIO(path.read_text()))) == n_data
    side = tmp_path / "run.events.jsonl"
    assert events_path(path) == side
    objs = [json.loads(line) for line in side.read_text().splitlines()]
    assert {"t": 1700000000.015, "kind": "fault-clear", "fields": {"fault": "lock", "target": "a8"}} in objs
    assert [o["kind"] for o in objs][0] == "start" and objs[-1] == {"t": objs[-1]["t"], "kind": "stop",
                                                                    "fields": {"frames": str(len(frames(3)))}}


def test_inline_events_replace_a_stale_events_file(tmp_path):
    path = tmp_path / "run.log"
    with Recorder(path) as rec:
        rec.mark("first recording")
    assert events_path(path).is_file()
    with Recorder(path, events_inline=True) as rec:
        rec.mark("second recording", t=T0)
    assert not events_path(path).exists()
    assert [e.fields["text"] for e in read_recording(path).events if e.kind == "mark"] == ["second recording"]


def test_events_file_lines_round_trip_and_torn_lines_are_counted(tmp_path):
    ev = Event(1797623147.260486, "fault-inject", {"fault": "loe", "target": "a8", "value": "0.4"})
    assert parse_event_json(event_json(ev)) == ev
    for bad in ('{"t": "x", "kind": "mark"}', '{"t": 1.0}', '[1, 2]', '{"t": NaN, "kind": "mark"}', '{"t": 1.0, "k'):
        assert parse_event_json(bad) is None, bad
    path = tmp_path / "run.log"
    with Recorder(path) as rec:
        rec.record(can.Message(timestamp=T0, arbitration_id=0x100, data=b"\x01", is_extended_id=False), "dcs")
        rec.mark("kept", t=T0 + 0.5)
    with open(events_path(path), "a") as f:
        f.write('{"t": 1700000001.0, "kind": "ma')  # a recorder killed mid-line
    back = read_recording(path)
    assert back.bad_lines == 1 and [e.kind for e in back.events] == ["start", "mark", "stop"]


def test_events_inline_is_for_log_only(tmp_path):
    with pytest.raises(UsageError, match=r"\.mf4 cannot hold the events inline; they go to x\.events\.jsonl"):
        Recorder(tmp_path / "x.mf4", events_inline=True)


def test_log_file_with_inline_events_is_candump_log_with_comment_lines(tmp_path):
    path = tmp_path / "run.log"
    with Recorder(path, events_inline=True) as rec:
        for bus, m in frames(3):
            rec.record(m, bus)
        rec.stamp("fault-clear", {"fault": "lock", "target": "a8"}, t=T0 + 0.015)
    lines = path.read_text().splitlines()
    assert all(line.startswith("(") or line.startswith("# (") for line in lines)
    assert "# (1700000000.015000) rig fault-clear fault=lock target=a8" in lines
    assert "(1700000000.000000) dcs 100#0000000000 R" in lines
    assert "(1700000000.012000) harness 18FF50E5#01FE R" in lines
    # error frames keep their class and data, as candump -L writes them
    assert "(1700000001.001000) dcs 20000100#0000000000000000" in lines
    # frame lines (without the comments) are python-can's own format
    body = "".join(line + "\n" for line in lines if not line.startswith("#"))
    assert len(list(can.CanutilsLogReader(io.StringIO(body)))) == len(frames(3))


def test_blf_and_asc_read_by_python_can(tmp_path):
    for suffix, reader in ((".blf", can.BLFReader), (".asc", can.ASCReader)):
        path = tmp_path / f"run{suffix}"
        with Recorder(path) as rec:
            for bus, m in frames(5):
                rec.record(m, bus)
            rec.stamp("fault-inject", {"fault": "loe", "target": "a8", "value": 0.4})
        data = [m for m in reader(str(path)) if not m.is_error_frame]
        assert len(data) == len([m for _, m in frames(5) if not m.is_error_frame])
        assert {m.channel for m in data} == {0, 1}  # python-can numbers channels from 0


def test_event_text_round_trip():
    text = format_event("mark", {"text": "a b 'c'", "value": 0.4, "none": None})
    assert text == "rig mark text='a b '\"'\"'c'\"'\"'' value=0.4"
    ev = parse_event(text, 1.0)
    assert ev.kind == "mark" and ev.fields == {"text": "a b 'c'", "value": "0.4"}
    assert parse_event("not an event", 1.0) is None
    assert parse_event("rig", 1.0) is None


def test_unknown_suffix_and_missing_file(tmp_path):
    with pytest.raises(UsageError, match=r"unknown recording format '\.txt'; expected one of \.log, \.asc, \.blf, \.mf4"):
        Recorder(tmp_path / "x.txt")
    with pytest.raises(UsageError, match="no such recording"):
        read_recording(tmp_path / "nothing.log")


def test_mf4_is_asam_bus_logging_that_asammdf_decodes(tmp_path):
    """The .mf4 opens in asammdf as CAN bus logging (CAN_DataFrame channels, bus channels from 1)
    and asammdf's own extract_bus_logging decodes it with the DBC."""
    asammdf = pytest.importorskip("asammdf", reason="the [mdf] extra (in [test]) installs asammdf")
    path = tmp_path / "x.mf4"
    codec = Codec(DCS, "dcs")
    sent = []
    with Recorder(path) as rec:
        for i in range(50):
            m = codec.encode("REF", {"CYCLE_COUNT": i % 4})
            m.timestamp = T0 + 0.01 * i
            rec.record(m, "dcs")
            sent.append(i % 4)
        rec.record(can.Message(timestamp=T0 + 0.6, arbitration_id=0x18FF50E5, data=b"\x01\x02", is_extended_id=True),
                   "harness")
        rec.mark("in the events file", t=T0 + 0.1)
    mdf = asammdf.MDF(path)
    try:
        names = {c.name for g in mdf.groups for c in g.channels}
        assert {"CAN_DataFrame", "CAN_DataFrame.ID", "CAN_DataFrame.DataBytes", "CAN_DataFrame.BusChannel"} <= names
        bus_ch = mdf.get("CAN_DataFrame.BusChannel", 0).samples
        assert sorted(set(bus_ch.tolist())) == [1, 2]  # dcs, then harness
        assert mdf.header.start_time.timestamp() == pytest.approx(T0)
        dec = mdf.extract_bus_logging({"CAN": [(str(DCS), 1)]})
        try:
            got = [name for g in dec.groups for name in (c.name for c in g.channels)]
            sig = next(n for n in got if n.endswith("CYCLE_COUNT"))
            cc = dec.get(sig)
            assert cc.samples.tolist() == sent
            assert cc.timestamps[0] == pytest.approx(0.0) and cc.timestamps[-1] == pytest.approx(0.49)
        finally:
            dec.close()
    finally:
        mdf.close()
    back = read_recording(path)
    assert [str(m.channel) for m in back.frames] == ["dcs"] * 50 + ["harness"]
    assert any(e.kind == "mark" and e.fields["text"] == "in the events file" for e in back.events)


# --------------------------------------------------------------------------- fault stamps from TEST_CMD


def _test_cmds(codec: Codec, sec: secoc.SecOC, fresh0: int, reqs, t0: float):
    out = []
    k = 0
    for sigs in reqs:
        k += 1
        m = codec.encode("TEST_CMD", sigs, freshness=fresh0 + k, secoc=sec)
        m.timestamp = t0 + (fresh0 + k - fresh0) / 1000.0
        out.append(m)
    return out


def test_test_cmd_frames_are_stamped_once_and_authenticated(tmp_path):
    run_dir = tmp_path / "rd"
    run_dir.mkdir(mode=0o700)
    key = secoc.load_or_create_key(run_dir)
    sec = secoc.SecOC(key)
    dcs, harness = Codec(DCS, "dcs"), Codec(HARNESS, "harness")
    now_ms = int(time.time() * 1000)
    t0 = now_ms / 1000.0
    req = faults.CATALOGUE.request("loe", "a8", value=0.4, duration_ms=2000)
    sigs = faults.encode_request(req) + [faults.encode_clear(req.fault, req.target), faults.encode_clear_all()]
    d_frames = _test_cmds(dcs, sec, now_ms, sigs, t0)
    # the same commands on the harness bus (byte-identical): stamped once
    h_frames = [can.Message(timestamp=m.timestamp + 0.0002, arbitration_id=m.arbitration_id, data=m.data,
                            is_extended_id=False) for m in d_frames]
    forged = can.Message(timestamp=t0 + 0.1, arbitration_id=0x210,
                         data=bytes(d_frames[-3].data[:4]) + b"\x00\x00\x00\x00", is_extended_id=False)
    path = tmp_path / "run.log"
    with Recorder(path, codecs={"dcs": dcs, "harness": harness}, run_dir=run_dir) as rec:
        for a, b in zip(d_frames, h_frames):
            rec.record(a, "dcs")
            rec.record(b, "harness")
        rec.record(forged, "dcs")
    ev = [e for e in read_recording(path).events if e.kind.startswith("fault")]
    assert [e.kind for e in ev] == ["fault-inject", "fault-clear", "fault-clear-all", "fault-refused"]
    inj = ev[0].fields
    assert inj == {"fault": "loe", "code": "1", "target": "a8", "owner": "plant", "value": "0.4",
                   "duration_ms": "2000", "bus": "dcs", "auth": "ok"}
    assert ev[1].fields["fault"] == "loe" and ev[1].fields["target"] == "a8"
    assert ev[3].fields["reason"] == "bad_status" and ev[3].fields["auth"] == "auth"
    (line,) = [json.loads(ln) for ln in events_path(path).read_text().splitlines() if '"fault-inject"' in ln]
    assert line["fields"] == inj


def test_test_cmd_without_key_is_stamped_unchecked(tmp_path):
    dcs = Codec(DCS, "dcs")
    req = faults.CATALOGUE.request("lock", "a8")
    ms = _test_cmds(dcs, secoc.SecOC(b"k" * 32), 1000, faults.encode_request(req), T0)
    with Recorder(tmp_path / "r.log", codecs={"dcs": dcs}) as rec:
        for m in ms:
            rec.record(m, "dcs")
    (inj,) = [e for e in rec.events if e.kind == "fault-inject"]
    assert inj.fields["auth"] == "unchecked" and inj.fields["fault"] == "lock"


def test_test_cmd_stamper_alone_time_as_input():
    """The stamper without a file: a repeat within 2 s (another bus) is stamped once, later again."""
    from rig.recorder import TestCmdStamper

    dcs = Codec(DCS, "dcs")
    st = TestCmdStamper({"dcs": dcs, "harness": Codec(HARNESS, "harness")})
    req = faults.CATALOGUE.request("lock", "a8")
    (m,) = _test_cmds(dcs, secoc.SecOC(b"k" * 32), 1000, faults.encode_request(req), T0)
    assert st.watches("dcs", m) and st.watches("harness", m) and not st.watches("nobus", m)
    assert not st.watches("dcs", can.Message(arbitration_id=m.arbitration_id, is_error_frame=True))
    (ev,) = st.events("dcs", m, T0)
    assert (ev.t, ev.kind, ev.fields["fault"], ev.fields["auth"]) == (T0, "fault-inject", "lock", "unchecked")
    assert st.events("harness", m, T0 + 0.5) == []
    assert [e.kind for e in st.events("dcs", m, T0 + 2.6)] == ["fault-inject"]


# --------------------------------------------------------------------------- fault intervals


def test_fault_intervals():
    E = Event
    evs = [
        E(10.0, "fault-inject", {"fault": "lock", "target": "a8", "auth": "ok"}),
        E(12.0, "fault-clear", {"fault": "lock", "target": "a8"}),
        E(13.0, "fault-inject", {"fault": "loe", "target": "a8", "value": "0.4", "duration_ms": "500"}),
        E(14.0, "fault-inject", {"fault": "drop", "target": "dcs", "value": "5", "on_ms": "100", "off_ms": "100"}),
        E(15.0, "fault-inject", {"fault": "bias", "target": "nh", "value": "1"}),
        E(16.0, "fault-clear-all", {}),
        E(17.0, "fault-inject", {"fault": "stuck", "target": "nh", "auth": "auth"}),  # forged: ignored
        E(18.0, "fault-inject", {"fault": "noise", "target": "nh", "value": "0.1"}),
    ]
    iv = fault_intervals(evs, t_end=20.0)
    got = [(i.t0, i.t1, i.fault, i.target, i.intermittent) for i in iv]
    assert got == [
        (10.0, 12.0, "lock", "a8", False),
        (13.0, 13.5, "loe", "a8", False),
        (14.0, 16.0, "drop", "dcs", True),
        (15.0, 16.0, "bias", "nh", False),
        (18.0, 20.0, "noise", "nh", False),
    ]
    assert iv[1].label == "loe a8 0.4"


# --------------------------------------------------------------------------- crash safety

CHILD = textwrap.dedent("""
    import sys, time, can
    from rig.recorder import Recorder
    path, = sys.argv[1:]
    rec = Recorder(path, flush_interval_s=0.1)
    i = 0
    t = 1.7e9
    while True:
        rec.record(can.Message(timestamp=t + i * 1e-4, arbitration_id=i % 0x7FF, data=i.to_bytes(4, 'little'),
                               is_extended_id=False), 'dcs')
        i += 1
        if i % 50 == 0:
            rec.flush()
            print(i, flush=True)  # this many frames are on disk
            time.sleep(0.005)
""")


@pytest.mark.parametrize("suffix", [".log", ".blf", ".asc"])
def test_sigkilled_recorder_leaves_a_readable_file(tmp_path, suffix):
    path = tmp_path / f"killed{suffix}"
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        flushed = 0
        for line in p.stdout:
            flushed = int(line)
            if flushed >= 2000:
                break
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stdout.close()
    rec = read_recording(path)
    assert len(rec.frames) >= flushed >= 2000
    ids = [m.arbitration_id for m in rec.frames]
    assert ids == [i % 0x7FF for i in range(len(ids))], "frames in order, none lost before the last flush"
    if suffix == ".blf":
        # python-can's own reader reads it too
        assert len(list(can.BLFReader(str(path)))) >= flushed
    if suffix == ".log":
        body = [line for line in path.read_text().splitlines() if not line.startswith("#")]
        assert len(list(can.CanutilsLogReader(io.StringIO("\n".join(body) + "\n")))) >= flushed


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils is not installed (apt-get install can-utils)")
def test_can_utils_log2asc_converts_a_recorded_log(tmp_path):
    """log2asc needs no CAN interface: it reads the .log as it is (canplayer: tests/vcan, in the VM)."""
    path = tmp_path / "run.log"
    with Recorder(path) as rec:
        for bus, m in frames(10):
            rec.record(m, bus)
        rec.stamp("fault-inject", {"fault": "lock", "target": "a8"}, t=T0 + 0.05)
    asc = tmp_path / "run.asc"
    r = subprocess.run(["log2asc", "-I", str(path), "-O", str(asc), "dcs", "harness"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    want = [m for _, m in frames(10) if not m.is_error_frame]
    got = [m for m in can.ASCReader(str(asc)) if not m.is_error_frame]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in want]


def test_mf4_batches_hold_what_python_cans_own_writer_writes(tmp_path):
    """The rig's MF4 writer appends data frames in batches; record for record, the file is the
    one python-can's MF4Writer writes (read back by python-can's MF4Reader and asammdf)."""
    pytest.importorskip("asammdf", reason="the [mdf] extra (in [test]) installs asammdf")
    from can.io.mf4 import MF4Reader
    from can.io.mf4 import MF4Writer as PyCanMF4Writer

    from rig.recorder.mdf import BATCH, MF4Writer

    msgs = [can.Message(timestamp=T0 + 0.001 * i, arbitration_id=(0x18FF0000 + i) if i % 5 == 0 else 0x100 + i % 9,
                        is_extended_id=i % 5 == 0, data=bytes((i + k) % 256 for k in range(i % 9)), channel=1 + i % 2,
                        is_rx=i % 7 != 0)
            for i in range(BATCH + 500)]  # more than a batch: two appends and the rest at stop
    msgs.insert(10, can.Message(timestamp=T0 + 0.0105, arbitration_id=0x7FF, is_remote_frame=True, dlc=2, channel=1))
    ours, theirs = tmp_path / "ours.mf4", tmp_path / "theirs.mf4"
    w = MF4Writer(ours)
    w.rebase(T0)
    ref = PyCanMF4Writer(theirs)
    for m in msgs:
        w.on_message_received(m)
        ref.on_message_received(m)
    w.stop()
    ref.stop()

    def back(path):
        r = MF4Reader(str(path))
        try:
            return [(round(m.timestamp, 6), m.arbitration_id, m.is_extended_id, m.is_remote_frame, bytes(m.data), m.dlc,
                     m.channel, m.is_rx) for m in r]
        finally:
            r.stop()

    got, want = back(ours), back(theirs)
    assert len(got) == len(msgs)
    assert got == want


def test_an_mf4_that_was_never_written_is_one_error(tmp_path):
    """A killed .mf4 recorder leaves an empty file (MDF is written at the end): one clear error."""
    pytest.importorskip("asammdf", reason="the [mdf] extra (in [test]) installs asammdf")
    from rig.errors import RigError

    (tmp_path / "killed.mf4").write_bytes(b"")
    with pytest.raises(RigError, match=r"killed\.mf4: not an ASAM MDF file \(an \.mf4 is written when its recording stops"):
        read_recording(tmp_path / "killed.mf4")
