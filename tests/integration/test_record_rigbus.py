"""rig record / replay as processes on the embedded bus: nothing lost, clean stop on SIGTERM, a
readable file after SIGKILL, fault stamps from TEST_CMD frames, a gap stamped when the broker
restarts, and replay with the recorded timing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from rig import faults, paths, secoc
from rig.dbc import Codec
from rig.recorder import Recorder, events_path, read_events_file, read_recording

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_dump_rigbus import ROOT, Proc, rig_cmd, wait_clients  # noqa: E402

pytestmark = pytest.mark.integration
DCS = ROOT / "dbc" / "dcs.dbc"


def send_burst(n: int, start: int = 0) -> list[tuple[str, int]]:
    """Send ``n`` numbered frames alternating over dcs and harness; return (bus, number)."""
    sent = []
    with can.Bus(interface="rigbus", channel="dcs", receive=False) as dcs, \
            can.Bus(interface="rigbus", channel="harness", receive=False) as har:
        for i in range(start, start + n):
            bus, name = (dcs, "dcs") if i % 2 == 0 else (har, "harness")
            bus.send(can.Message(arbitration_id=0x300 + (i % 16), data=i.to_bytes(4, "little"), is_extended_id=False))
            sent.append((name, i))
    return sent


def numbered(rec):
    return [(str(m.channel), int.from_bytes(bytes(m.data), "little")) for m in rec.frames
            if 0x300 <= m.arbitration_id < 0x310]


def test_record_sigterm_keeps_everything_and_stamps_faults(tmp_path):
    out = tmp_path / "run.log"
    p = subprocess.Popen(rig_cmd("record", "--wait", str(out), "dcs", "harness"), cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        wait_clients("dcs", 1)
        wait_clients("harness", 1)
        sent = send_burst(4000)
        run_dir = paths.run_dir()
        sec = secoc.SecOC(secoc.load_or_create_key(run_dir))
        codec = Codec(DCS, "dcs")
        req = faults.CATALOGUE.request("loe", "a8", value=0.4)
        with can.Bus(interface="rigbus", channel="dcs", receive=False) as bus:
            for sigs in faults.encode_request(req):
                bus.send(codec.encode("TEST_CMD", sigs, freshness=secoc.next_freshness(run_dir), secoc=sec))
            bus.send(codec.encode("TEST_CMD", faults.encode_clear(req.fault, req.target),
                                  freshness=secoc.next_freshness(run_dir), secoc=sec))
        time.sleep(0.5)
    finally:
        p.send_signal(signal.SIGTERM)
        so, se = p.communicate(timeout=20)
    assert p.returncode == 0, se
    rec = read_recording(out)
    got = numbered(rec)
    for bus in ("dcs", "harness"):
        assert [x for x in got if x[0] == bus] == [x for x in sent if x[0] == bus], f"every {bus} frame, in order"
    ts = [m.timestamp for m in rec.frames]
    assert ts == sorted(ts), "frames of both buses interleaved by timestamp"
    kinds = [e.kind for e in rec.events]
    assert kinds[-1] == "stop" and "fault-inject" in kinds and "fault-clear" in kinds
    inj = next(e for e in rec.events if e.kind == "fault-inject")
    assert inj.fields["fault"] == "loe" and inj.fields["value"] == "0.4" and inj.fields["auth"] == "ok"
    assert se.strip().endswith(f"events to {out}")
    # the .log is pure candump -L, which python-can reads as it is; the events are beside it
    text = out.read_text().splitlines()
    assert all(line.startswith("(") for line in text)
    assert len(list(can.LogReader(str(out)))) == len(text) == len(rec.frames)
    assert [e.kind for e in read_events_file(events_path(out))] == kinds


def test_record_sigkill_leaves_a_readable_blf(tmp_path):
    out = tmp_path / "killed.blf"
    p = subprocess.Popen(rig_cmd("record", "--wait", str(out), "dcs", "harness", "--flush-interval", "0.2"), cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_clients("dcs", 1)
        wait_clients("harness", 1)
        sent = send_burst(2000)

        def on_disk() -> int:
            try:
                return len([m for m in can.BLFReader(str(out)) if 0x300 <= m.arbitration_id < 0x310])
            except Exception:  # a container being written right now
                return -1

        deadline = time.monotonic() + 30
        while on_disk() < len(sent):  # the recorder's periodic flushes put them on disk
            assert time.monotonic() < deadline, f"only {on_disk()} of {len(sent)} frames flushed"
            time.sleep(0.1)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(20)
    assert len([m for m in can.BLFReader(str(out)) if 0x300 <= m.arbitration_id < 0x310]) == len(sent)
    assert sorted(numbered(read_recording(out))) == sorted(sent)


def test_broker_restart_is_stamped_as_a_gap(tmp_path):
    out = tmp_path / "gap.log"
    p = subprocess.Popen(rig_cmd("record", "--wait", str(out), "dcs"), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        wait_clients("dcs", 1)
        with can.Bus(interface="rigbus", channel="dcs", receive=False) as bus:
            bus.send(can.Message(arbitration_id=0x301, data=b"\x01", is_extended_id=False))
        deadline = time.monotonic() + 10
        while " 301#01" not in (out.read_text() if out.exists() else ""):  # the recorder has it on disk
            assert time.monotonic() < deadline, "the first frame never reached the file"
            time.sleep(0.05)
        pid_file = paths.run_dir() / "bus-dcs.pid"
        broker = int(pid_file.read_text().split()[0])
        os.kill(broker, signal.SIGKILL)  # the broker this test's first client started
        t_kill = time.time()
        # the recorder's bus reconnects by itself (starting a new broker); then traffic goes on
        deadline = time.monotonic() + 20
        while True:
            try:
                if int(pid_file.read_text().split()[0]) != broker:
                    wait_clients("dcs", 1, timeout=10)
                    break
            except (OSError, ValueError):
                pass
            assert time.monotonic() < deadline, "no new broker"
            time.sleep(0.05)
        with can.Bus(interface="rigbus", channel="dcs", receive=False) as bus:
            bus.send(can.Message(arbitration_id=0x302, data=b"\x02", is_extended_id=False))
        time.sleep(0.5)
    finally:
        p.send_signal(signal.SIGTERM)
        so, se = p.communicate(timeout=20)
    assert p.returncode == 0, se
    rec = read_recording(out)
    gaps = [e for e in rec.events if e.kind == "gap"]
    assert gaps and gaps[0].fields["bus"] == "dcs"
    assert gaps[0].t >= t_kill - 1.0
    ids = [m.arbitration_id for m in rec.frames if not m.is_error_frame]
    assert ids == [0x301, 0x302]


@pytest.mark.parametrize("suffix", [".log", ".mf4"])
def test_replay_onto_the_bus_keeps_timing(tmp_path, suffix):
    src = tmp_path / f"src{suffix}"
    t0 = 1_700_000_000.0
    with Recorder(src) as rec:
        for i in range(40):
            rec.record(can.Message(timestamp=t0 + 0.025 * i, arbitration_id=0x400 + i % 4, data=bytes([i]),
                                   is_extended_id=False), "dcs" if i % 2 == 0 else "harness")
    dump = Proc(rig_cmd("dump", "--wait", "-L", "dcs", "harness", "-n", "40"))
    try:
        wait_clients("dcs", 1)
        wait_clients("harness", 1)
        r = subprocess.run(rig_cmd("replay", str(src)), cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert r.stderr.strip().endswith(f"replayed 40 frames from {src}")
        lines = [dump.line() for _ in range(40)]
    finally:
        dump.stop()
    got = [(float(line.split(")")[0][1:]), line.split()[1], line.split()[2]) for line in lines]
    want = [("dcs" if i % 2 == 0 else "harness", f"{0x400 + i % 4:03X}#{i:02X}") for i in range(40)]
    # every frame once, and each bus's frames in their order
    assert sorted(g[1:] for g in got) == sorted(want), got
    for bus in ("dcs", "harness"):
        assert [g[1:] for g in got if g[1] == bus] == [w for w in want if w[0] == bus], (bus, got)
    # across the two buses too, but for two frames the replay sent together (catching up after a
    # stall of its own): the dump reads each bus's socket as it comes, and the dcs bus emulates
    # its frames' time on the wire, the harness bus does not
    for a, b in zip(got, got[1:]):
        if int(b[2].split("#")[1], 16) < int(a[2].split("#")[1], 16):
            assert abs(b[0] - a[0]) < 2e-3, ("out of order, and not sent together", a, b, got)
    # generous sanity bounds (timing is for benchmarks): the recorded 25 ms spacing is kept
    spacing = sorted(b[0] - a[0] for a, b in zip(got, got[1:]))
    assert sum(spacing) == pytest.approx(0.025 * 39, abs=0.2)
    assert spacing[len(spacing) // 2] == pytest.approx(0.025, abs=0.005)
