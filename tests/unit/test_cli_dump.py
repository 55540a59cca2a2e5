"""Golden CLI tests of rig dump / send / cmd / record / replay / plot: argv in, exact text out.

Live paths run on python-can's in-process ``virtual`` backend (a configuration with
``backend = "virtual"``), with the command running in a thread of the test process; the
multi-process paths on the embedded bus are in tests/integration.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import pytest

from rig import faults, monitor, secoc
from rig.cli.main import main
from rig.dbc import Codec
from rig.recorder import Recorder, read_recording

ROOT = Path(__file__).resolve().parents[2]
DCS = ROOT / "dbc" / "dcs.dbc"
HARNESS = ROOT / "dbc" / "harness.dbc"
T0 = 1436509052.249713


@pytest.fixture
def vconfig(tmp_path) -> Path:
    """A rig configuration whose buses are python-can virtual buses (one process)."""
    p = tmp_path / "virtual.toml"
    p.write_text(f'[bus.dcs]\nbackend = "virtual"\ndbc = "{DCS}"\n\n'
                 f'[bus.harness]\nbackend = "virtual"\ndbc = "{HARNESS}"\nbitrate = 1000000\nfd = true\n')
    return p


@pytest.fixture
def recording(tmp_path) -> Path:
    """A .log recording of REF and DAQ_SPOOL on dcs and HS_SPEED on harness, 10 ms apart."""
    dcs, har = Codec(DCS, "dcs"), Codec(HARNESS, "harness")
    path = tmp_path / "run.log"
    with Recorder(path) as rec:
        for i in range(10):
            t = T0 + 0.01 * i
            rec.record(dcs.encode("REF", {"MASTER_ID": 1, "CYCLE_COUNT": i % 4, "MEMBERSHIP": 0x7E}, timestamp=t), "dcs")
            rec.record(har.encode("HS_SPEED", {"NH_FREQ_RAW": 1000 + i, "TC_RAW": 5}, timestamp=t + 0.0002), "harness")
            rec.record(dcs.encode("DAQ_SPOOL", {"NH_VALID": 1, "NH_PCT": 100.0 + i / 100, "SAMPLE_SEQ": i},
                                  timestamp=t + 0.0009), "dcs")
        rec.stamp("fault-inject", {"fault": "lock", "target": "a8", "auth": "ok"}, t=T0 + 0.03)
        rec.stamp("fault-clear", {"fault": "lock", "target": "a8", "auth": "ok"}, t=T0 + 0.07)
    return path


def run_cli(capsys, *argv):
    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse errors (one line, exit 2) leave through SystemExit
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def frames_of(path):
    return read_recording(path).frames


# --------------------------------------------------------------------------- rig dump (from a file)

def test_dump_recording_default_format(capsys, recording):
    rc, out, err = run_cli(capsys, "dump", "-r", str(recording))
    assert rc == 0 and err == ""
    expected = []
    for m in frames_of(recording):
        iface = str(m.channel).rjust(len("harness"))
        ident = f"{m.arbitration_id:03X}"
        data = "".join(f" {b:02X}" for b in m.data)
        expected.append(f"  {iface}  {ident}   [{len(m.data)}] {data}")
    assert out.splitlines() == expected
    assert out.splitlines()[0] == "      dcs  010   [5]  03 10 00 7E 00"


def test_dump_recording_log_format_with_filter_and_count(capsys, recording):
    rc, out, _ = run_cli(capsys, "dump", "-r", str(recording), "-L", "dcs,100:7FF", "-n", "3")
    assert rc == 0
    want = [m for m in frames_of(recording) if m.channel == "dcs" and m.arbitration_id == 0x100][:3]
    assert out.splitlines() == [f"({m.timestamp:.6f}) dcs 100#{bytes(m.data).hex().upper()}" for m in want]


def test_dump_recording_timestamps_zero_and_inverted_filter(capsys, recording):
    rc, out, _ = run_cli(capsys, "dump", "-r", str(recording), "-t", "z", "010~7FF", "-n", "2")
    lines = out.splitlines()
    assert lines[0].startswith(" (000.000000)  harness  090   [5] ")
    assert lines[1].startswith(" (000.000700)      dcs  100   [5] ")


def test_dump_recording_decode_matches_cantools_format(capsys, recording):
    rc, out, _ = run_cli(capsys, "dump", "-r", str(recording), "dcs", "--decode", "-n", "2")
    assert out.splitlines() == [
        "  dcs  010   [5]  03 10 00 7E 00 :: REF(CRC: 3, COUNTER: 0, MASTER_ID: 1, CYCLE_COUNT: 0, GAP: 0, MEMBERSHIP: 126)",
        "  dcs  100   [5]  36 10 50 C3 00 :: DAQ_SPOOL(CRC: 54, COUNTER: 0, NH_VALID: 1, NH_STATUS: ok, NH_PCT: 100.0 %, SAMPLE_SEQ: 0)",
    ]


def test_dump_recording_schedule(capsys, recording, project_root):
    cfg = project_root / "config" / "rig.toml"
    rc, out, _ = run_cli(capsys, "dump", "-r", str(recording), "dcs", "--schedule", "-n", "4", "--config", str(cfg))
    lines = out.splitlines()
    assert lines[0].endswith(" :: cycle=0 window=REF")
    # DAQ_SPOOL's window (offset and Tx enable from the shipped schedule); the frame is received
    # 900 us after REF, and the offset is start of frame to start of frame (each receive time
    # minus its frame's length)
    from rig.config import load_config
    from rig.schedule import build_schedule

    w = next(w for w in build_schedule(load_config(cfg)).windows if w.name == "DAQ_SPOOL")
    planned, enable = w.offset_s * 1e6, w.tx_enable_s * 1e6
    ref, daq = [m for m in frames_of(recording) if m.channel == "dcs"][:2]
    off = 900 - (monitor.frame_time_s(daq, 500_000) - monitor.frame_time_s(ref, 500_000)) * 1e6
    late = " late" if off - planned > enable else ""
    assert lines[1].endswith(f" :: cycle=0 window=DAQ_SPOOL offset_us={off:.0f} err_us={off - planned:+.0f}{late}")
    assert lines[2].endswith(" :: cycle=1 window=REF")


def test_dump_recording_stats(capsys, recording, project_root):
    rc, out, _ = run_cli(capsys, "dump", "-r", str(recording), "--stats", "--config",
                         str(project_root / "config" / "rig.toml"))
    assert rc == 0
    assert "dcs: load" in out and "harness: load" in out
    ref = next(line for line in out.splitlines() if " REF " in line)
    cols = ref.split()
    assert cols[0] == "010" and cols[2] == "10" and float(cols[3]) == pytest.approx(100.0, rel=1e-3)
    assert float(cols[4]) == pytest.approx(10.0) and cols[5] == "10"


# --------------------------------------------------------------------------- live, virtual bus

def _in_thread(fn):
    box = {}

    def target():
        box["rc"] = fn()

    t = threading.Thread(target=target)
    t.start()
    return t, box


def test_dump_live_virtual_bus(capsys, vconfig, monkeypatch):
    rig = "tv" + str(time.monotonic_ns())[-6:]
    monkeypatch.setenv("RIG_NAME", rig)
    th, box = _in_thread(lambda: main(["dump", "dcs", "harness", "100:700", "-n", "4", "-L", "--config", str(vconfig)]))
    tx = {b: can.Bus(interface="virtual", channel=f"{rig}/{b}") for b in ("dcs", "harness")}
    try:
        deadline = time.monotonic() + 10
        sent = 0
        while th.is_alive() and time.monotonic() < deadline:
            tx["dcs"].send(can.Message(arbitration_id=0x010, data=b"\x00", is_extended_id=False))  # filtered out
            tx["dcs"].send(can.Message(arbitration_id=0x123, data=bytes([sent % 256]), is_extended_id=False))
            tx["harness"].send(can.Message(arbitration_id=0x18FF0123, data=b"\xAA", is_extended_id=True))
            sent += 1
            time.sleep(0.02)
    finally:
        th.join(timeout=5)
        for b in tx.values():
            b.shutdown()
    out, err = capsys.readouterr()
    assert box.get("rc") == 0, err
    lines = out.splitlines()
    assert len(lines) == 4
    for line in lines:
        stamp, iface, frame = line.split()
        assert stamp.startswith("(") and iface in ("dcs", "harness")
        assert frame.startswith("123#") or frame == "18FF0123#AA"


def test_send_on_virtual_bus(capsys, vconfig, monkeypatch):
    rig = "ts" + str(time.monotonic_ns())[-6:]
    monkeypatch.setenv("RIG_NAME", rig)
    rx = {b: can.Bus(interface="virtual", channel=f"{rig}/{b}") for b in ("dcs", "harness")}
    try:
        cases = [
            (["send", "123#DEADBEEF"], "dcs", dict(arbitration_id=0x123, data=bytes.fromhex("DEADBEEF"))),
            (["send", "harness", "1F334455#R2"], "harness", dict(arbitration_id=0x1F334455, is_remote_frame=True, dlc=2)),
            (["send", "321##1112233", "harness", "-v"], "harness", dict(is_fd=True, bitrate_switch=True, data=b"\x11\x22\x33")),
        ]
        for argv, bus, want in cases:
            rc, out, err = run_cli(capsys, *argv, "--config", str(vconfig))
            assert rc == 0, err
            m = rx[bus].recv(2.0)
            assert m is not None
            for k, v in want.items():
                assert (bytes(getattr(m, k)) if k == "data" else getattr(m, k)) == v
        assert out == "  harness  321  [03]  11 22 33\n"
    finally:
        for b in rx.values():
            b.shutdown()


def _responder(rig: str, run_dir: Path, result: str, stop: threading.Event, seen: list):
    """A core stand-in on the virtual bus: checks MON_CMD's MAC, answers CORE_STATUS every 10 ms."""
    codec = Codec(DCS, "dcs")
    sec = secoc.SecOC(secoc.load_or_create_key(run_dir))
    results = {str(v): int(k) for k, v in codec.message("CORE_STATUS").get_signal_by_name("CMD_RESULT").choices.items()}
    bus = can.Bus(interface="virtual", channel=f"{rig}/dcs")
    seq, res = 0, 0
    try:
        next_t = time.monotonic()
        while not stop.is_set():
            m = bus.recv(max(0.0, next_t - time.monotonic()))
            if m is not None and m.arbitration_id == 0x200:
                d = codec.decode(m, sec, int(time.time() * 1000))
                seen.append(d)
                seq = int(d.signals["FRESHNESS"]) & 0xF
                res = results[result] if d.status == "ok" else results["bad_mac"]
            if time.monotonic() >= next_t:
                next_t += 0.01
                bus.send(codec.encode("CORE_STATUS", {"MODE": 1, "LAW": 1, "CMD_SEQ": seq, "CMD_RESULT": res}))
    finally:
        bus.shutdown()


@pytest.mark.parametrize("argv, result, out", [
    (["cmd", "setpoint", "--pi-t", "+1.85%", "--nh", "0%"], "accepted", "accepted\n"),
    (["cmd", "law", "asmc"], "accepted", "accepted\n"),
    (["cmd", "fhat", "A8=0.4"], "envelope", "refused: envelope\n"),
    (["cmd", "fhat", "observer"], "busy", "refused: busy\n"),
])
def test_cmd_reads_back_the_answer(capsys, vconfig, monkeypatch, argv, result, out):
    from rig import paths

    rig = "tc" + str(time.monotonic_ns())[-6:]
    monkeypatch.setenv("RIG_NAME", rig)
    run_dir = paths.run_dir(rig)
    stop, seen = threading.Event(), []
    th = threading.Thread(target=_responder, args=(rig, run_dir, result, stop, seen))
    th.start()
    try:
        time.sleep(0.05)
        rc, o, err = run_cli(capsys, *argv, "--config", str(vconfig))
    finally:
        stop.set()
        th.join(5)
    assert (rc, o, err) == (0 if result == "accepted" else 1, out, "")
    (d,) = seen
    assert d.status == "ok" and d.name == "MON_CMD"
    sig = d.signals
    if argv[1] == "setpoint":
        assert sig["CMD"] == 1 and sig["SP_PI_T_DPCT"] == pytest.approx(1.85) and sig["SP_NH_DPCT"] == 0
    elif argv[1] == "law":
        assert sig["CMD"] == 2 and sig["LAW"] == 3
    elif argv[2] == "observer":
        assert sig["CMD"] == 3 and sig["FHAT_OBSERVER"] == 1
    else:
        assert sig["CMD"] == 3 and sig["FHAT_ACT"] == 1 and sig["FHAT_VALUE"] == pytest.approx(0.4)


def test_cmd_without_a_core_times_out(capsys, vconfig):
    rc, out, err = run_cli(capsys, "cmd", "law", "smc", "--timeout", "0.3", "--config", str(vconfig))
    assert (rc, out, err) == (2, "", "error: no answer from the core in 0.3 s (is the rig up?)\n")


def test_record_virtual_bus_stamps_faults(capsys, vconfig, monkeypatch, tmp_path):
    from rig import paths

    rig = "tr" + str(time.monotonic_ns())[-6:]
    monkeypatch.setenv("RIG_NAME", rig)
    run_dir = paths.run_dir(rig)
    sec = secoc.SecOC(secoc.load_or_create_key(run_dir))
    out_path = tmp_path / "rec.log"
    th, box = _in_thread(lambda: main(["record", str(out_path), "--duration", "1.0", "--config", str(vconfig)]))
    codec = Codec(DCS, "dcs")
    tx = can.Bus(interface="virtual", channel=f"{rig}/dcs")
    try:
        time.sleep(0.3)
        for i in range(10):
            tx.send(codec.encode("REF", {"CYCLE_COUNT": i % 4}))
        req = faults.CATALOGUE.request("lock", "a8")
        for sigs in faults.encode_request(req):
            m = codec.encode("TEST_CMD", sigs, freshness=secoc.next_freshness(run_dir), secoc=sec)
            tx.send(m)
    finally:
        th.join(10)
        tx.shutdown()
    out, err = capsys.readouterr()
    assert box.get("rc") == 0, err
    rec = read_recording(out_path)
    assert len([m for m in rec.frames if m.arbitration_id == 0x10]) == 10
    (inj,) = [e for e in rec.events if e.kind == "fault-inject"]
    assert inj.fields["fault"] == "lock" and inj.fields["target"] == "a8" and inj.fields["auth"] == "ok"
    assert err.strip().endswith(f"to {out_path}")


def test_replay_keeps_timing_and_maps_channels(capsys, vconfig, monkeypatch, recording):
    rig = "tp" + str(time.monotonic_ns())[-6:]
    monkeypatch.setenv("RIG_NAME", rig)
    rx = can.Bus(interface="virtual", channel=f"{rig}/harness")
    got = []
    stop = threading.Event()

    def listen():
        while not stop.is_set():
            m = rx.recv(0.05)
            if m is not None:
                got.append((time.monotonic(), m))

    lt = threading.Thread(target=listen)
    lt.start()
    try:
        rc, out, err = run_cli(capsys, "replay", str(recording), "--bus", "harness", "--speed", "0.5", "-q",
                               "--config", str(vconfig))
        time.sleep(0.1)
    finally:
        stop.set()
        lt.join(5)
        rx.shutdown()
    assert rc == 0, err
    src = frames_of(recording)
    assert [m.arbitration_id for _, m in got] == [m.arbitration_id for m in src]
    span_rec = (src[-1].timestamp - src[0].timestamp) / 0.5
    span_got = got[-1][0] - got[0][0]
    assert span_got == pytest.approx(span_rec, abs=0.05)


def test_plot_writes_a_png_with_fault_intervals(capsys, recording, tmp_path, project_root):
    out_png = tmp_path / "p.png"
    rc, out, err = run_cli(capsys, "plot", str(recording), "NH_PCT", "REF.CYCLE_COUNT", "HS_SPEED.NH_FREQ_RAW",
                           "-o", str(out_png), "--config", str(project_root / "config" / "rig.toml"))
    assert rc == 0, err
    assert err == f"wrote {out_png}: 3 signals, 30 points, 1 fault intervals\n"
    data = out_png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


# --------------------------------------------------------------------------- errors: one line, exit 2

ERRORS = [
    (["dump", "dsc"], "error: rig dump: no bus or CAN interface named 'dsc'; configured buses: dcs, harness (did you mean 'dcs'?)"),
    (["dump", "-n", "0"], "error: rig dump: -n: expected a count >= 1, got 0"),
    (["dump", "-n", "x"], "error: rig dump: argument -n: invalid int value: 'x'"),
    (["dump", "-t", "q"], "error: rig dump: argument -t: invalid choice: 'q' (choose from 'a', 'A', 'd', 'z')"),
    (["dump", "dcs", "12G:7FF"], "error: rig dump: filter '12G:7FF': expected <can_id>:<can_mask>, <can_id>~<can_mask> or #<error_mask> (hex)"),
    (["dump", "dcs,7FF"], "error: rig dump: filter '7FF': expected <can_id>:<can_mask>, <can_id>~<can_mask> or #<error_mask> (hex)"),
    (["dump", "-L", "-a"], "error: rig dump: -L (log format) cannot be combined with -a or -i"),
    (["dump", "-r", "nosuch.log"], "error: rig dump: nosuch.log: no such recording"),
    (["dump", "--name", "bad name"], "error: rig name 'bad name': expected letters, digits, '_', '.' or '-' (at most 64), starting with a letter or digit"),
    (["send", "123#12G4"], 'error: rig send: bad frame "123#12G4": data: \'G\' is not a hex digit (expected <can_id>#{data} | <can_id>#R{len} | <can_id>##<flags>{data})'),
    (["send", "1234#11"], 'error: rig send: bad frame "1234#11": the CAN id has 4 hex digits; expected 3 (standard) or 8 (extended) (expected <can_id>#{data} | <can_id>#R{len} | <can_id>##<flags>{data})'),
    (["send", "123#11", "dsc"], "error: rig send: no bus or CAN interface named 'dsc'; configured buses: dcs, harness (did you mean 'dcs'?)"),
    (["send", "11", "22"], "error: rig send: no frame given (expected ID#DATA, got '11 22')"),
    (["send", "123##1112233"], "error: rig send: bus dcs is not configured for CAN FD (bus.dcs.fd = false)"),
    (["cmd", "law", "smcc"], "error: rig cmd law: unknown law 'smcc'; expected one of asmc, ca, lqr, smc (did you mean 'smc'?)"),
    (["cmd", "lwa", "smc"], "error: rig cmd: argument COMMAND: invalid choice: 'lwa' (choose from 'setpoint', 'law', 'fhat')"),
    (["cmd", "setpoint", "--pi-t", "abc"], "error: rig cmd setpoint: --pi-t: expected a percentage like +1.85%, got 'abc'"),
    (["cmd", "setpoint", "--pi-t", "+12%"], "error: rig cmd setpoint: --pi-t: expected -10.24 .. 10.23 %, got 12 %"),
    (["cmd", "setpoint"], "error: rig cmd setpoint: give --pi-t and/or --nh (e.g. --pi-t +1.85%)"),
    (["cmd", "fhat", "A9=0.4"], "error: rig cmd fhat: unknown actuator 'a9'; expected one of wf, a8, a125"),
    (["cmd", "fhat", "a8=2"], "error: rig cmd fhat: a8: expected 0 .. 1.275, got 2"),
    (["cmd", "fhat", "obsrver"], "error: rig cmd fhat: expected ACT=VALUE (wf, a8, a125) or 'observer', got 'obsrver' (did you mean 'observer'?)"),
    (["cmd", "law", "smc", "--timeout", "0"], "error: rig cmd law: --timeout: expected seconds > 0 (at most 3600), got 0"),
    (["record", "out.txt"], "error: rig record: out.txt: unknown recording format '.txt'; expected one of .log, .asc, .blf, .mf4"),
    (["record", "x.log", "--duration", "0"], "error: rig record: --duration: expected seconds > 0, got 0"),
    (["record", "x.log", "--duration", "nan"], "error: rig record: --duration: expected seconds > 0, got nan"),
    (["record", "x.log", "--flush-interval", "inf"], "error: rig record: --flush-interval: expected seconds >= 0, got inf"),
    (["dump", "--stats", "--interval", "nan"], "error: rig dump: --interval: expected seconds > 0, got nan"),
    (["record", "x.log", "dsc"], "error: rig record: no bus or CAN interface named 'dsc'; configured buses: dcs, harness (did you mean 'dcs'?)"),
    (["replay", "nosuch.log"], "error: rig replay: nosuch.log: no such recording"),
    (["plot", "nosuch.log", "NH_PCT", "-o", "x.png"], "error: rig plot: nosuch.log: no such recording"),
]


@pytest.mark.parametrize("argv, line", ERRORS, ids=[" ".join(a) for a, _ in ERRORS])
def test_errors_are_one_line_and_exit_2(capsys, project_root, monkeypatch, argv, line):
    monkeypatch.chdir(project_root)
    rc, out, err = run_cli(capsys, *argv)
    assert (rc, out, err) == (2, "", line + "\n")


def test_errors_that_need_a_recording(capsys, recording, tmp_path, project_root, monkeypatch):
    monkeypatch.chdir(project_root)
    cases = [
        (["replay", str(recording), "--speed", "0"], "error: rig replay: --speed: expected a factor > 0, got 0"),
        (["replay", str(recording), "--bus", "can9=dcs"],
         "error: rig replay: --bus can9=...: the recording has no channel 'can9' (it has dcs, harness)"),
        (["plot", str(recording), "NH_PC", "-o", "x.png"], "error: rig plot: no signal 'NH_PC' in the DBC (did you mean 'NH_PCT'?)"),
        (["plot", str(recording), "COUNTER", "-o", "x.png"],
         "error: rig plot: signal 'COUNTER' is in REF, DAQ_SPOOL, DAQ_GASPATH, ACT_WF_STATUS, ACT_A8_STATUS, "
         "ACT_A125_STATUS, CORE_DEMAND, CORE_STATUS, HS_LVDT_WF, HS_LVDT_A8, HS_LVDT_A125, HS_DRIVE_WF, HS_DRIVE_A8, "
         "HS_DRIVE_A125, HS_SPEED, HS_PRESS, PLANT_STATUS; write MSG.SIGNAL, e.g. REF.COUNTER"),
        (["plot", str(recording), "REF.CYCLE_CONT", "-o", "x.png"],
         "error: rig plot: REF.CYCLE_CONT: message REF has no signal 'CYCLE_CONT' (did you mean 'REF.CYCLE_COUNT'?)"),
        (["plot", str(recording), "NH_PCT", "-o", "x.pdf"], "error: rig plot: -o x.pdf: expected a .png file"),
        (["plot", str(recording), "DAQ_GASPATH.PI_T", "-o", str(tmp_path / "x.png")],
         f"error: rig plot: {recording}: none of DAQ_GASPATH.PI_T was found in the recording"),
    ]
    foreign = tmp_path / "foreign.log"
    foreign.write_text("(1.000000) vcan9 123#11\n")
    cases.append((["replay", str(foreign)], "error: rig replay: recorded channel 'vcan9' is not a bus of the rig "
                                           "(dcs, harness); map it with --bus vcan9=BUS or send all with --bus BUS"))
    for argv, line in cases:
        rc, out, err = run_cli(capsys, *argv)
        assert (rc, out, err) == (2, "", line + "\n"), argv


def test_dump_timeout_ends_a_silent_dump(capsys, vconfig):
    t0 = time.monotonic()
    rc, out, err = run_cli(capsys, "dump", "dcs", "-T", "300", "--config", str(vconfig))
    took = time.monotonic() - t0
    assert (rc, out, err) == (0, "", "")
    assert 0.3 <= took < 5.0


def test_dump_live_stats_refreshes(capsys, vconfig, monkeypatch):
    rig = "tt" + str(time.monotonic_ns())[-6:]
    monkeypatch.setenv("RIG_NAME", rig)
    th, box = _in_thread(lambda: main(["dump", "dcs", "--stats", "--interval", "0.3", "-T", "400",
                                       "--config", str(vconfig)]))
    tx = can.Bus(interface="virtual", channel=f"{rig}/dcs")
    codec = Codec(DCS, "dcs")
    try:
        time.sleep(0.2)
        due = time.monotonic()
        for i in range(100):  # 1 s of REF at 100 Hz, on absolute deadlines
            tx.send(codec.encode("REF", {"CYCLE_COUNT": i % 4}, timestamp=time.time()))
            due += 0.01
            time.sleep(max(0.0, due - time.monotonic()))
    finally:
        th.join(10)
        tx.shutdown()
    out, err = capsys.readouterr()
    assert box.get("rc") == 0, err
    blocks = [b for b in out.split("\n\n") if b.strip()]
    assert len(blocks) >= 3, out  # refreshed every 0.3 s, plus the final table
    rates = [float(line.split()[3]) for b in blocks[1:-1] for line in b.splitlines() if " REF " in line]
    assert rates and all(50 < r < 150 for r in rates), rates
