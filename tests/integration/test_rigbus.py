"""The embedded CAN bus with real processes: delivery, order, timestamps, filters, bit timing,
restart, concurrent starts, python-can tools, frame kinds, idle exit and file modes.

Run as a script, this file is the worker the tests start (``python test_rigbus.py ROLE ...``).
"""

from __future__ import annotations

import json
import os
import signal
import stat
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve()
pytestmark = pytest.mark.integration


# ============================================================================ workers
def _worker(argv: list[str]) -> int:
    import can

    role = argv[0]
    if role == "recv":
        # recv CHANNEL OUT N [KWARGS-JSON]: receive N frames (or stop after 10 s of silence)
        channel, out, n = argv[1], argv[2], int(argv[3])
        kw = json.loads(argv[4]) if len(argv) > 4 else {}
        rows = []
        with can.Bus(interface="rigbus", channel=channel, **kw) as bus:
            print("ready", flush=True)
            while len(rows) < n:
                m = bus.recv(10.0)
                if m is None:
                    break
                rows.append([m.arbitration_id, m.is_extended_id, bytes(m.data).hex(), m.timestamp, m.is_rx,
                             m.is_error_frame, m.is_remote_frame, m.is_fd, m.bitrate_switch, m.dlc])
        Path(out).write_text(json.dumps(rows))
        return 0
    if role == "send":
        # send CHANNEL N SENDER [KWARGS-JSON]: wait for "go" on stdin, send N counted frames
        channel, n, sender = argv[1], int(argv[2]), int(argv[3])
        kw = json.loads(argv[4]) if len(argv) > 4 else {}
        with can.Bus(interface="rigbus", channel=channel, receive=False, **kw) as bus:
            print("ready", flush=True)
            sys.stdin.readline()
            msg = can.Message(arbitration_id=0x100 + sender, is_extended_id=False, data=bytes(8))
            for i in range(n):
                msg.data = struct.pack("<BxxxI", sender, i)
                bus.send(msg)
            print("done", flush=True)
        return 0
    if role == "open":
        # open CHANNEL: open the bus, print the broker's pid, hold it until stdin closes
        with can.Bus(interface="rigbus", channel=argv[1]) as bus:
            print(bus.broker_pid, flush=True)
            sys.stdin.read()
        return 0
    print(f"unknown role {role}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(_worker(sys.argv[1:]))


# ============================================================================ helpers
import can  # noqa: E402

from rig.bus import bits, control, open_bus  # noqa: E402
from rig.bus.rigbus import RigBus  # noqa: E402
from rig.config import BusConfig  # noqa: E402


@pytest.fixture(autouse=True)
def quick_idle(monkeypatch):
    """Brokers exit 0.3 s after their last client, so tests end fast and leak nothing."""
    monkeypatch.setenv("RIG_BUS_IDLE_S", "0.3")


def rig() -> str:
    return os.environ["RIG_NAME"]


def chan(bus: str = "dcs") -> str:
    return f"{rig()}/{bus}"


def start(*args: str, stdin=subprocess.DEVNULL) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(HERE), *args], stdout=subprocess.PIPE, stdin=stdin, text=True)


def wait_line(p: subprocess.Popen, expect: str | None = None, timeout: float = 20.0) -> str:
    import select

    r, _, _ = select.select([p.stdout], [], [], timeout)
    assert r, f"worker {p.args[2:]} said nothing within {timeout} s"
    line = p.stdout.readline().strip()
    if expect is not None:
        assert line == expect, f"worker {p.args[2:]}: expected {expect!r}, got {line!r}"
    return line


def finish(procs, timeout: float = 60.0) -> None:
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            raise AssertionError(f"worker {p.args[2:]} did not finish in {timeout} s") from None
        finally:
            if p.stdout:
                p.stdout.close()
            if p.stdin:
                p.stdin.close()
        assert p.returncode == 0, f"worker {p.args[2:]} exited {p.returncode}"


def wait_broker_gone(bus: str = "dcs", timeout: float = 5.0) -> None:
    p = control.bus_paths(rig(), bus, create=False)
    deadline = time.monotonic() + timeout
    while (p.sock.exists() or p.pid.exists()) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not p.sock.exists(), f"{p.sock} still exists {timeout} s after the last client left"


def rb(bus: str = "dcs", **kw) -> RigBus:
    return can.Bus(interface="rigbus", channel=chan(bus), **kw)


def recv_n(bus, n: int, timeout: float = 5.0) -> list:
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        m = bus.recv(max(0.0, deadline - time.monotonic()))
        if m is not None:
            out.append(m)
    return out


# ============================================================================ tests
@pytest.mark.parametrize("bit_timing", [False, True], ids=["timing-off", "timing-on"])
def test_two_senders_three_receivers_no_loss_one_order_one_timestamp(tmp_path, bit_timing):
    n_each = 5000
    kw = json.dumps({"bit_timing": bit_timing, "bitrate": 1_000_000})
    outs = [tmp_path / f"r{i}.json" for i in range(3)]
    receivers = [start("recv", chan(), str(o), str(2 * n_each), kw) for o in outs]
    for p in receivers:
        wait_line(p, "ready")
    senders = [start("send", chan(), str(n_each), str(s), kw, stdin=subprocess.PIPE) for s in (1, 2)]
    for p in senders:
        wait_line(p, "ready")
    for p in senders:
        p.stdin.write("go\n")
        p.stdin.flush()
    for p in senders:
        wait_line(p, "done", timeout=60)
    finish(senders + receivers)
    rows = [json.loads(o.read_text()) for o in outs]
    for i, r in enumerate(rows):
        assert len(r) == 2 * n_each, f"receiver {i} got {len(r)} of {2 * n_each} frames"
        seen = {1: [], 2: []}
        for cid, _ext, data, *_ in r:
            s, k = struct.unpack("<BxxxI", bytes.fromhex(data))
            assert cid == 0x100 + s
            seen[s].append(k)
        for s in (1, 2):
            assert seen[s] == list(range(n_each)), f"receiver {i}: frames of sender {s} lost or out of order"
    # one total order and identical timestamps: the three receivers saw exactly the same sequence
    assert rows[0] == rows[1] == rows[2]
    ts = [row[3] for row in rows[0]]
    assert ts == sorted(ts)
    if bit_timing:
        # on an emulated bus two frames never end at the same instant
        assert all(b - a >= 44 / 1e6 for a, b in zip(ts, ts[1:]))


def _matches(cid: int, ext: bool, filters) -> bool:
    for f in filters:
        if "extended" in f and f["extended"] != ext:
            continue
        if cid & f["can_mask"] == f["can_id"] & f["can_mask"]:
            return True
    return False


def test_filters_are_applied_by_the_broker(tmp_path):
    fa = [{"can_id": 0x100, "can_mask": 0x7F0, "extended": False},
          {"can_id": 0x18DA0000, "can_mask": 0x1FFF0000, "extended": True}]
    fb = [{"can_id": 0x7, "can_mask": 0xF}]
    frames = [(i, False) for i in range(0, 0x800, 7)] + [(0x18DA0000 | i, True) for i in range(0, 0x3000, 97)] + \
             [(0x100 + i, True) for i in range(16)] + [(i << 13, True) for i in range(64)]
    wanted_a = [f for f in frames if _matches(*f, fa)]
    wanted_b = [f for f in frames if _matches(*f, fb)]
    assert wanted_a and wanted_b and len(wanted_a) < len(frames) and len(wanted_b) < len(frames)
    oa, ob = tmp_path / "a.json", tmp_path / "b.json"
    ra = start("recv", chan(), str(oa), str(len(wanted_a) + 1), json.dumps({"can_filters": fa}))
    rb_ = start("recv", chan(), str(ob), str(len(wanted_b) + 1), json.dumps({"can_filters": fb}))
    wait_line(ra, "ready")
    wait_line(rb_, "ready")
    with rb(receive=False) as tx:
        for cid, ext in frames:
            tx.send(can.Message(arbitration_id=cid, is_extended_id=ext, data=b"\x01"))
        # the end marker passes both filters
        tx.send(can.Message(arbitration_id=0x107, is_extended_id=False, data=b"\xee"))
    finish([ra, rb_])
    got_a = [(r[0], r[1]) for r in json.loads(oa.read_text())]
    got_b = [(r[0], r[1]) for r in json.loads(ob.read_text())]
    assert got_a == wanted_a + [(0x107, False)]
    assert got_b == wanted_b + [(0x107, False)]


def test_set_filters_at_run_time_reaches_the_broker():
    with rb(receive_own_messages=True) as r, rb(receive=False) as tx:
        tx.send(can.Message(arbitration_id=0x200, is_extended_id=False))
        assert recv_n(r, 1)[0].arbitration_id == 0x200
        r.set_filters([{"can_id": 0x300, "can_mask": 0x7FF, "extended": False}])
        # our own frame after the filter change comes back through the broker in order: the
        # broker has the new filter before anything the other client sends after this
        r.send(can.Message(arbitration_id=0x300, is_extended_id=False, data=b"\x01"))
        assert recv_n(r, 1)[0].arbitration_id == 0x300
        tx.send(can.Message(arbitration_id=0x200, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x300, is_extended_id=False, data=b"\x02"))
        got = recv_n(r, 1)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x300, b"\x02")]
        assert r.recv(0.1) is None


def test_back_to_back_frames_take_their_bus_time_and_load_is_reported():
    n = 1000
    payloads = [struct.pack("<IHBB", i * 2654435761 & 0xFFFFFFFF, i, 0x55, i & 0xFF) for i in range(n)]
    dur = [bits.reference_classic_bits(0x123, False, False, 8, p) / 500_000 for p in payloads]
    theory = sum(dur)
    with rb(bitrate=500_000, bit_timing=True) as rx, rb(bitrate=500_000, bit_timing=True, receive=False) as tx:
        t0 = time.time()
        for p in payloads:
            tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=p))
        got = recv_n(rx, n, timeout=30)
        t1 = time.time()
        st = rx.stats(window_s=1.5)
    assert len(got) == n
    assert [bytes(m.data) for m in got] == payloads
    ts = [m.timestamp for m in got]
    # never faster than the bus: each frame ends at least its own length after the previous one
    gaps = [b - a for a, b in zip(ts, ts[1:])]
    assert all(g >= d - 2e-6 for g, d in zip(gaps, dur[1:])), min(g - d for g, d in zip(gaps, dur[1:]))
    assert ts[-1] - ts[0] >= sum(dur[1:]) - 1e-5
    assert t1 - t0 >= theory * 0.999
    assert abs(st["busy_s"] - theory) / theory < 0.05
    expect_load = 100.0 * theory / 1.5
    assert abs(st["bus_load_pct"] - expect_load) / expect_load < 0.05, (st["bus_load_pct"], expect_load)
    assert st["per_id"] == {"0x123": n}
    assert st["frames"] == n


def test_pending_frames_arbitrate_by_identifier():
    with rb(bitrate=125_000, bit_timing=True) as rx, \
            rb(bitrate=125_000, bit_timing=True, receive=False) as low, \
            rb(bitrate=125_000, bit_timing=True, receive=False) as high:
        for i in range(200):  # about 0.18 s of bus time at 125 kbit/s
            low.send(can.Message(arbitration_id=0x700, is_extended_id=False, data=struct.pack("<Q", i)))
        time.sleep(0.02)
        high.send(can.Message(arbitration_id=0x010, is_extended_id=False, data=b"\x01"))
        got = recv_n(rx, 201, timeout=10)
    ids = [m.arbitration_id for m in got]
    assert len(ids) == 201
    pos = ids.index(0x010)
    # it waited only for the frame in transmission when it arrived, not for the 0x700 backlog
    assert pos < 150, f"the high-priority frame came out at position {pos} of 201"
    low_order = [struct.unpack("<Q", bytes(m.data))[0] for m in got if m.arbitration_id == 0x700]
    assert low_order == list(range(200)), "one node's frames must leave in FIFO order"


def test_while_the_broker_is_down_the_bus_offers_no_dead_socket():
    # A node's runtime waits on the bus's socket with select(); a socket whose broker died is
    # readable (end of file) for ever, so offering it would make the runtime spin at its
    # real-time priority for as long as the broker is away (measured: 90 % of a core, which
    # starved the other nodes and their reconnections). Hold the bus lock so that no client
    # can start a new broker: the bus stays down until the test lets go.
    import fcntl
    import select

    with rb() as b:
        p = control.bus_paths(rig(), "dcs")
        pid1 = int(p.pid.read_text())
        lk = open(p.lock, "a+")
        try:
            fcntl.flock(lk, fcntl.LOCK_EX)
            os.kill(pid1, signal.SIGKILL)
            deadline = time.monotonic() + 5
            while b.connected and time.monotonic() < deadline:
                time.sleep(0.005)
            assert not b.connected
            time.sleep(0.2)
            assert b._sock is None, "a lost connection's socket is still the bus's socket"
            assert b.recv(0.05) is None  # and receiving waits instead of failing or spinning
            t0 = time.monotonic()
            r, _, _ = select.select([s for s in (b._sock,) if s is not None] or [], [], [], 0.1)
            assert r == [] and time.monotonic() - t0 >= 0.09
        finally:
            fcntl.flock(lk, fcntl.LOCK_UN)
            lk.close()
        deadline = time.monotonic() + 10
        while not b.connected and time.monotonic() < deadline:
            time.sleep(0.01)
        assert b.connected and b._sock is not None and b.reconnects == 1
        b.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))
    wait_broker_gone()


def test_broker_restart_clients_reconnect_and_send_while_down_raises():
    flt = [{"can_id": 0x321, "can_mask": 0x7FF, "extended": False}]
    with rb(can_filters=flt) as r, rb(receive_own_messages=True) as s:
        p = control.bus_paths(rig(), "dcs")
        pid1 = int(p.pid.read_text())
        assert r.broker_pid == s.broker_pid == pid1
        os.kill(pid1, signal.SIGKILL)
        deadline = time.monotonic() + 5
        while Path(f"/proc/{pid1}").exists() and time.monotonic() < deadline:
            time.sleep(0.005)
        with pytest.raises(can.CanOperationError, match="not connected|lost the broker"):
            s.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01"))
        deadline = time.monotonic() + 10
        while not (r.connected and s.connected) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert r.connected and s.connected, "clients did not reconnect within 10 s"
        assert r.reconnects == 1 and s.reconnects == 1
        assert r.broker_pid == s.broker_pid != pid1
        assert len(r.gaps) == 1 and r.gaps[0][0] <= r.gaps[0][1]
        # the gap marker comes first: an error frame "controller restarted"
        first = r.recv(2.0)
        assert first is not None and first.is_error_frame and first.arbitration_id == 0x100
        s.send(can.Message(arbitration_id=0x111, is_extended_id=False))  # filtered out by r
        s.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x02"))
        m = r.recv(2.0)
        assert m is not None and m.arbitration_id == 0x321 and bytes(m.data) == b"\x02", "filters not re-applied"
        assert r.recv(0.1) is None
        echo = [x for x in recv_n(s, 3, timeout=1.0) if not x.is_error_frame]
        assert [x.arbitration_id for x in echo] == [0x111, 0x321] and not any(x.is_rx for x in echo)
    wait_broker_gone()


def test_ten_concurrent_starts_give_one_broker():
    procs = [start("open", chan(), stdin=subprocess.PIPE) for _ in range(10)]
    try:
        pids = {int(wait_line(p, timeout=60)) for p in procs}
        assert len(pids) == 1, f"clients attached to {len(pids)} brokers: {pids}"
        marker = f"RIG_RUN_ROOT={os.environ['RIG_RUN_ROOT']}".encode()
        brokers = []
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                cmd = Path(f"/proc/{d}/cmdline").read_bytes()
                env = Path(f"/proc/{d}/environ").read_bytes()
            except OSError:
                continue
            if b"rig.bus.broker" in cmd and marker in env:
                brokers.append(int(d))
        assert brokers == list(pids), f"broker processes: {brokers}"
        st = control.rigbus_control(rig(), "dcs", {"op": "stats"})["stats"]
        assert st["clients"] == 10
    finally:
        for p in procs:
            p.stdin.close()
        finish(procs)
    wait_broker_gone()


def test_python_can_logger_records_frames(tmp_path):
    out = tmp_path / "out.log"
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "rigbus", "-c", chan(), "-f", str(out)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                cl = control.rigbus_control(rig(), "dcs", {"op": "clients"})["clients"]
                if any(c["pid"] == logger.pid for c in cl):
                    break
            except Exception:  # noqa: BLE001 - the broker may not be up yet
                pass
            assert logger.poll() is None, f"can.logger exited: {logger.stderr.read()}"
            time.sleep(0.05)
        else:
            raise AssertionError("can.logger did not attach within 20 s")
        sent = [can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes([i] * (i % 9))) for i in range(20)]
        sent.append(can.Message(arbitration_id=0x1ABCDE00, is_extended_id=True, data=b"\xde\xad"))
        with rb(receive=False) as tx:
            for m in sent:
                tx.send(m)
            # the logger has them when the broker has handed them over and it has read them
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                cl = control.rigbus_control(rig(), "dcs", {"op": "clients"})["clients"]
                me = [c for c in cl if c["pid"] == logger.pid]
                if me and me[0]["rx_frames"] >= len(sent) and me[0]["backlog_frames"] == 0:
                    break
                time.sleep(0.05)
            time.sleep(0.3)
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            logger.wait(15)
        except subprocess.TimeoutExpired:
            logger.kill()
            logger.wait()
        logger.stderr.close()
    got = list(can.LogReader(str(out)))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == \
        [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]
    assert all(m.channel == "dcs" for m in got)
    wait_broker_gone()


def test_receive_own_messages_rules():
    with rb(receive_own_messages=True) as own, rb() as plain, rb() as other:
        own.send(can.Message(arbitration_id=0x1, is_extended_id=False))
        plain.send(can.Message(arbitration_id=0x2, is_extended_id=False))
        a = recv_n(own, 2)
        b = recv_n(plain, 1)
        c = recv_n(other, 2)
        assert [(m.arbitration_id, m.is_rx) for m in a] == [(0x1, False), (0x2, True)]
        assert [(m.arbitration_id, m.is_rx) for m in b] == [(0x1, True)]
        assert plain.recv(0.1) is None, "a bus without receive_own_messages got its own frame"
        assert [(m.arbitration_id, m.is_rx) for m in c] == [(0x1, True), (0x2, True)]
        # the echo carries the same timestamp as everyone else's copy
        assert a[0].timestamp == b[0].timestamp == c[0].timestamp


def test_send_batch_delivers_in_order_as_separate_sends_would():
    with rb(receive_own_messages=True) as tx, rb() as rx:
        frames = [can.Message(arbitration_id=0x80 + i, is_extended_id=False, data=bytes([i] * (i + 1))) for i in range(5)]
        tx.send_batch(frames)
        tx.send(can.Message(arbitration_id=0x90, is_extended_id=False, data=b"\x09"))
        got = recv_n(rx, 6)
        echo = recv_n(tx, 6)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
            [(f.arbitration_id, bytes(f.data)) for f in frames] + [(0x90, b"\x09")]
        assert [m.arbitration_id for m in echo] == [m.arbitration_id for m in got]
        assert all(a.timestamp <= b.timestamp for a, b in zip(got, got[1:]))
        # a frame that cannot be encoded: nothing of the batch is written
        bad = can.Message(arbitration_id=0x800, is_extended_id=False)
        with pytest.raises(can.CanOperationError, match="identifier 0x800"):
            tx.send_batch([frames[0], bad])
        assert rx.recv(0.2) is None


def test_fd_remote_error_and_extended_frames_pass():
    with rb(fd=True) as a, rb(fd=True) as b, rb() as classic:
        frames = [
            can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(range(64))),
            can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, is_fd=True, error_state_indicator=True, data=bytes(12)),
            can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=4),
            can.Message(arbitration_id=0x1234567, is_extended_id=True, is_remote_frame=True, dlc=8),
            can.Message(arbitration_id=0x20, is_error_frame=True, dlc=8, data=bytes([0, 0, 4, 0, 0, 0, 0, 0])),
            can.Message(arbitration_id=0x18FEF100, is_extended_id=True, dlc=8, data=b"\x01\x02\x03\x04\x05\x06\x07\x08"),
        ]
        for m in frames:
            a.send(m)
        got = recv_n(b, len(frames))
        assert len(got) == len(frames)
        for s, g in zip(frames, got):
            assert g.equals(s, timestamp_delta=None, check_channel=False, check_direction=False), (s, g)
        # a classical client sees no FD frames (as a SocketCAN socket without CAN_RAW_FD_FRAMES)
        cg = recv_n(classic, 4)
        assert [m.arbitration_id for m in cg] == [0x7FF, 0x1234567, 0x20, 0x18FEF100]
        with pytest.raises(can.CanOperationError, match="without fd=True"):
            classic.send(frames[0])
        with pytest.raises(can.CanOperationError, match="data length 9 > 8"):
            classic.send(can.Message(arbitration_id=1, data=bytes(9), check=False))
        with pytest.raises(can.CanOperationError, match="identifier 0x800"):
            classic.send(can.Message(arbitration_id=0x800, is_extended_id=False))


def test_broker_exits_after_idle_and_files_are_private():
    p = control.bus_paths(rig(), "dcs")
    with rb() as bus:
        assert stat.S_IMODE(os.stat(p.dir).st_mode) == 0o700
        assert stat.S_IMODE(os.stat(p.sock).st_mode) == 0o600
        assert stat.S_ISSOCK(os.stat(p.sock).st_mode)
        pid = bus.broker_pid
        assert int(p.pid.read_text()) == pid
        bus.send(can.Message(arbitration_id=0x5, is_extended_id=False))
        time.sleep(0.5)  # longer than the idle time: a client is attached, so it stays
        assert Path(f"/proc/{pid}").exists()
    wait_broker_gone()
    deadline = time.monotonic() + 5
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not Path(f"/proc/{pid}").exists()
    assert not p.pid.exists()
    st = control.read_stats_file(rig(), "dcs")
    assert st is not None and st["running"] is False and st["frames"] == 1


def test_auto_backend_without_the_interface_is_the_embedded_bus():
    cfg = BusConfig(dbc="x.dbc", backend="auto", interface="nosuchcan7", bitrate=250_000, bit_timing=False)
    with open_bus("harness", cfg) as b:
        assert isinstance(b, RigBus)
        assert b.bitrate == 250_000 and b.bit_timing is False
        assert b.channel_info == f"rigbus {rig()}/harness"
        # a node configured for another bit rate is refused, as on a real bus
        with pytest.raises(can.CanInitializationError, match="bitrate 500000 asked, the bus runs with 250000"):
            rb("harness", bitrate=500_000)
        # a tool that names no bit rate adopts the bus's
        with rb("harness") as tool:
            assert tool.bitrate == 250_000
    wait_broker_gone("harness")


def test_long_run_directory_paths_work(monkeypatch, tmp_path):
    long_root = Path(os.environ["RIG_RUN_ROOT"]) / ("x" * 60) / ("y" * 40)
    long_root.mkdir(parents=True)
    monkeypatch.setenv("RIG_RUN_ROOT", str(long_root))
    assert len(str(control.bus_paths(rig(), "dcs").sock)) > 108
    with rb() as a, rb() as b:
        a.send(can.Message(arbitration_id=0x42, is_extended_id=False))
        assert recv_n(b, 1)[0].arbitration_id == 0x42
    deadline = time.monotonic() + 5
    while control.bus_paths(rig(), "dcs").sock.exists() and time.monotonic() < deadline:
        time.sleep(0.02)


def test_bad_channel_is_one_line():
    with pytest.raises(can.CanInitializationError, match="rigbus channel 'a/b/c'"):
        can.Bus(interface="rigbus", channel="a/b/c")
    with pytest.raises(can.CanInitializationError, match="a channel is needed"):
        can.Bus(interface="rigbus", channel="")


def test_send_after_shutdown_is_a_clear_error():
    b = rb()
    b.shutdown()
    with pytest.raises(can.CanOperationError, match="the bus is shut down"):
        b.send(can.Message(arbitration_id=0x1, is_extended_id=False))
    b.shutdown()  # a second shutdown is harmless
    wait_broker_gone()


def wait_process_gone(pid: int, timeout: float = 10.0) -> None:
    from rig.rundir import pid_alive

    deadline = time.monotonic() + timeout
    while pid_alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)


def test_a_broker_started_with_rig_cpu_profile_writes_its_samples_when_it_exits(tmp_path, monkeypatch):
    out = tmp_path / "prof"
    monkeypatch.setenv("RIG_CPU_PROFILE", str(out))
    with can.Bus(interface="rigbus", channel=chan(), receive_own_messages=True) as bus:
        end = time.process_time() + 1.0
        n = 0
        while time.process_time() < end:  # the broker handles each one: it uses CPU too
            bus.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
            n += 1
            while bus.recv(0.0) is not None:
                pass
        pid = bus.broker_pid
    wait_broker_gone()
    from rig import cpuprofile

    wait_process_gone(pid)  # the profile is written as the process exits, after its socket is gone
    stacks = cpuprofile.read_folded(out / "bus-dcs.folded")
    # the broker's work is under Broker.run; a sample may fall in main() just before it or in the
    # sampler's own stop after it (the timer ticks on CPU time, wherever the process is)
    under_run = {s: any(f.startswith("Broker.run (rig/bus/broker.py:") for f in s) for s in stacks}
    inside = sum(k for s, k in stacks.items() if under_run[s])
    outside = {s[-1]: k for s, k in stacks.items() if not under_run[s]}
    assert inside >= 5, (n, stacks)
    assert inside >= 0.9 * sum(stacks.values()), (inside, outside)


def test_the_broker_hands_its_statistics_file_to_a_helper_that_ends_with_it():
    # a file write that blocks on the disk must not hold up every frame (a trace showed the dcs
    # broker 4.3 ms in uninterruptible sleep in it, once a second)
    p = control.bus_paths(rig(), "dcs", create=False)
    with can.Bus(interface="rigbus", channel=chan()) as bus:
        stamps = []
        deadline = time.monotonic() + 10
        while len(set(stamps)) < 3 and time.monotonic() < deadline:
            bus.send(can.Message(arbitration_id=0x10, data=b"\1", is_extended_id=False))
            try:
                stamps.append(json.loads(p.stats.read_text())["t"])
            except (OSError, ValueError):
                pass
            time.sleep(0.1)
        assert len(set(stamps)) >= 3, stamps  # it goes on being written, once a second
        kids = Path(f"/proc/{bus.broker_pid}/task/{bus.broker_pid}/children").read_text().split()
        helpers = [k for k in kids if b"-S" in Path(f"/proc/{k}/cmdline").read_bytes().split(b"\0")]
        assert len(helpers) == 1, kids
        helper = (helpers[0], Path(f"/proc/{helpers[0]}/stat").read_bytes().rpartition(b")")[2].split()[19])
        broker = bus.broker_pid
    wait_broker_gone()
    wait_process_gone(broker)  # its last statistics are written as it exits, after its socket is gone

    def same_helper_alive() -> bool:
        try:
            f = Path(f"/proc/{helper[0]}/stat").read_bytes().rpartition(b")")[2].split()
        except OSError:
            return False
        return f[19] == helper[1] and f[0] != b"Z"

    deadline = time.monotonic() + 5  # it ends with the broker: when it sees its pipe close
    while same_helper_alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not same_helper_alive()
    st = json.loads(p.stats.read_text())
    assert st["running"] is False and st["frames"] >= 3
