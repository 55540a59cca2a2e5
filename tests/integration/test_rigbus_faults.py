"""The embedded bus under faults: a stalled receiver, bus-level fault injection, control errors."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from rig.bus import control, rigbus_control
from rig.errors import BusError

pytestmark = pytest.mark.integration
WORKER = Path(__file__).resolve().with_name("test_rigbus.py")


@pytest.fixture(autouse=True)
def quick(monkeypatch):
    monkeypatch.setenv("RIG_BUS_IDLE_S", "0.3")
    monkeypatch.setenv("RIG_BUS_STALL_S", "0.5")


def chan() -> str:
    return f"{os.environ['RIG_NAME']}/dcs"


def rb(**kw):
    return can.Bus(interface="rigbus", channel=chan(), **kw)


def ctl(req: dict) -> dict:
    return rigbus_control(os.environ["RIG_NAME"], "dcs", req)


def recv_n(bus, n: int, timeout: float = 5.0) -> list:
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        m = bus.recv(max(0.0, deadline - time.monotonic()))
        if m is not None:
            out.append(m)
    return out


def test_a_stalled_receiver_is_disconnected_and_the_bus_goes_on(tmp_path):
    n = 15000
    with rb() as healthy, rb(receive=False) as tx:
        stalled = subprocess.Popen([sys.executable, str(WORKER), "recv", chan(), str(tmp_path / "x.json"), str(n)],
                                   stdout=subprocess.PIPE, text=True)
        try:
            assert stalled.stdout.readline().strip() == "ready"
            os.kill(stalled.pid, signal.SIGSTOP)
            got = 0
            t0 = time.monotonic()
            msg = can.Message(arbitration_id=0x55, is_extended_id=False, data=bytes(8))
            for i in range(n):
                msg.data = struct.pack("<Q", i)
                tx.send(msg)
                # the healthy receiver keeps reading meanwhile
                while True:
                    m = healthy.recv(0)
                    if m is None:
                        break
                    assert struct.unpack("<Q", bytes(m.data))[0] == got
                    got += 1
            rest = recv_n(healthy, n - got, timeout=20)
            for m in rest:
                assert struct.unpack("<Q", bytes(m.data))[0] == got
                got += 1
            elapsed = time.monotonic() - t0
            assert got == n, f"the healthy receiver got {got} of {n}"
            st = healthy.stats()
            assert st["disconnects"]["stalled"] == 1
            assert st["backpressure"]["events"] >= 1
            assert elapsed >= 0.5, "the stalled receiver should have held the bus back for the stall bound"
        finally:
            os.kill(stalled.pid, signal.SIGKILL)
            stalled.wait()
            stalled.stdout.close()


def test_a_lossy_receiver_that_stops_reading_never_holds_the_bus_back(tmp_path):
    """A monitor (``lossy=True``, as rig console's clients) that falls behind loses its oldest
    frames; the bus never waits for it, and the rest get every frame."""
    import json

    n = 15000
    with rb() as healthy, rb(receive=False) as tx:
        mon = subprocess.Popen([sys.executable, str(WORKER), "recv", chan(), str(tmp_path / "x.json"), str(n),
                                json.dumps({"lossy": True, "client_name": "monitor"})], stdout=subprocess.PIPE, text=True)
        try:
            assert mon.stdout.readline().strip() == "ready"
            os.kill(mon.pid, signal.SIGSTOP)
            got = 0
            msg = can.Message(arbitration_id=0x55, is_extended_id=False, data=bytes(8))
            for i in range(n):
                msg.data = struct.pack("<Q", i)
                tx.send(msg)
                while (m := healthy.recv(0)) is not None:
                    assert struct.unpack("<Q", bytes(m.data))[0] == got
                    got += 1
            for m in recv_n(healthy, n - got, timeout=20):
                assert struct.unpack("<Q", bytes(m.data))[0] == got
                got += 1
            assert got == n, f"the healthy receiver got {got} of {n}"
            st = healthy.stats()
            assert st["backpressure"]["events"] == 0 and st["disconnects"]["stalled"] == 0, st
            assert st["lossy_shed_frames"] > 0, st
            (info,) = [c for c in ctl({"op": "clients"})["clients"] if c["name"] == "monitor"]
            assert info["lossy"] and info["shed_frames"] == st["lossy_shed_frames"]
            # it reads again: what it gets is whole frames, in order, the newest ones
            os.kill(mon.pid, signal.SIGCONT)
            tx.send(can.Message(arbitration_id=0x56, is_extended_id=False, data=b"end"))
            mon.wait(timeout=30)
            rows = json.loads((tmp_path / "x.json").read_text())
            seq = [struct.unpack("<Q", bytes.fromhex(r[2]))[0] for r in rows if r[0] == 0x55]
            assert seq == sorted(seq) and len(seq) < n and seq[-1] == n - 1, (len(seq), seq[:3], seq[-3:])
            assert rows[-1][0] == 0x56
        finally:
            if mon.poll() is None:
                os.kill(mon.pid, signal.SIGKILL)
                mon.wait()
            mon.stdout.close()


def test_drop_and_corrupt_faults_are_counted():
    with rb() as rx, rb(receive=False) as tx:
        ctl({"op": "fault", "drop_pct": 100})
        for _ in range(50):
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"\x01"))
        ctl({"op": "ping"})
        time.sleep(0.1)
        assert rx.recv(0.1) is None
        assert ctl({"op": "stats"})["stats"]["errors"]["dropped"] == 50

        f = ctl({"op": "fault", "drop_pct": 30, "seed": 42})["faults"]
        assert f == {"drop_pct": 30.0, "corrupt_pct": 0.0, "delay_ms": 0.0, "seed": 42}
        for i in range(2000):
            tx.send(can.Message(arbitration_id=0x11, is_extended_id=False, data=struct.pack("<I", i)))
        tx.send(can.Message(arbitration_id=0x12, is_extended_id=False))  # may be dropped too
        time.sleep(0.3)
        got = []
        while (m := rx.recv(0.2)) is not None:
            got.append(m)
        kept = [struct.unpack("<I", bytes(m.data))[0] for m in got if m.arbitration_id == 0x11]
        assert kept == sorted(kept)
        dropped = ctl({"op": "stats"})["stats"]["errors"]["dropped"] - 50
        assert len(got) + dropped == 2001
        assert 450 <= 2000 - len(kept) <= 750

        ctl({"op": "fault", "clear": True, "corrupt_pct": 100})
        payloads = [bytes([i, 0x5A, 0xA5, i ^ 0xFF]) for i in range(100)] + [b""]
        for p in payloads:
            tx.send(can.Message(arbitration_id=0x20, is_extended_id=False, data=p))
        got = recv_n(rx, len(payloads))
        assert len(got) == len(payloads)
        for p, m in zip(payloads, got):
            diff = sum(bin(a ^ b).count("1") for a, b in zip(p, bytes(m.data)))
            assert diff == (1 if p else 0)
        assert ctl({"op": "stats"})["stats"]["errors"]["corrupted"] == 100
        ctl({"op": "fault", "clear": True})


def test_delay_fault_delivers_later_and_keeps_the_order():
    with rb() as rx, rb(receive=False) as tx:
        ctl({"op": "fault", "delay_ms": 80})
        t0 = time.time()
        for i in range(5):
            tx.send(can.Message(arbitration_id=0x30, is_extended_id=False, data=bytes([i])))
        got = recv_n(rx, 5)
        t1 = time.time()
        assert [m.data[0] for m in got] == [0, 1, 2, 3, 4]
        assert t1 - t0 >= 0.08
        assert all(m.timestamp - t0 >= 0.079 for m in got)
        ctl({"op": "fault", "delay_ms": 0})
        tx.send(can.Message(arbitration_id=0x31, is_extended_id=False))
        m = rx.recv(1.0)
        assert m is not None and m.arbitration_id == 0x31


def test_injected_error_frames_reach_every_client_that_wants_them():
    with rb() as a, rb(ignore_rx_error_frames=True) as quiet:
        assert ctl({"op": "error_frames", "count": 3}) == {"ok": True, "injected": 3}
        got = recv_n(a, 3)
        assert [(m.is_error_frame, m.arbitration_id) for m in got] == [(True, 0x88)] * 3
        assert quiet.recv(0.2) is None
        e = ctl({"op": "stats"})["stats"]["errors"]
        assert e["error_frames"] == 3 and e["injected_error_frames"] == 3


def test_forced_bus_off_and_recovery():
    with rb(client_name="victim") as victim, rb(receive_own_messages=True) as other:
        r = ctl({"op": "bus_off", "target": "victim", "on": True})
        assert r["ok"] and r["clients"] == [victim.client_id]
        m = victim.recv(2.0)
        assert m is not None and m.is_error_frame and m.arbitration_id == 0x40  # CAN_ERR_BUSOFF
        assert victim.state == can.BusState.ERROR
        with pytest.raises(can.CanOperationError, match="bus-off"):
            victim.send(can.Message(arbitration_id=0x1, is_extended_id=False))
        other.send(can.Message(arbitration_id=0x2, is_extended_id=False))
        assert [x.arbitration_id for x in recv_n(other, 1)] == [0x2]
        assert victim.recv(0.2) is None, "a bus-off node must not receive"
        ctl({"op": "bus_off", "target": victim.client_id, "on": False})
        m = victim.recv(2.0)
        assert m is not None and m.is_error_frame and m.arbitration_id == 0x100  # CAN_ERR_RESTARTED
        assert victim.state == can.BusState.ACTIVE
        victim.send(can.Message(arbitration_id=0x3, is_extended_id=False))
        assert [x.arbitration_id for x in recv_n(other, 1)] == [0x3]


def test_control_errors_are_one_line():
    with pytest.raises(BusError, match=r"rigbus .*/dcs: no broker is running"):
        ctl({"op": "stats"})
    with rb():
        with pytest.raises(BusError, match="unknown op 'frobnicate'"):
            ctl({"op": "frobnicate"})
        with pytest.raises(BusError, match=r"drop_pct: expected a number in \[0, 100\], got 150"):
            ctl({"op": "fault", "drop_pct": 150})
        with pytest.raises(BusError, match="no client matches 'nobody'"):
            ctl({"op": "bus_off", "target": "nobody"})
        with pytest.raises(BusError, match="count: expected an integer 1..10000"):
            ctl({"op": "error_frames", "count": 0})
        # the broker survived all of that
        assert ctl({"op": "ping"}) == {"ok": True}


def test_garbage_on_the_socket_is_counted_not_fatal():
    import socket

    with rb() as a, rb(receive=False) as tx:
        p = control.bus_paths(os.environ["RIG_NAME"], "dcs")
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(p.sock))
        s.sendall(b"\x07" * 88)  # not a hello: dropped
        s.close()
        # a frame record with a standard id out of range from a real client
        from rig.bus import wire

        with tx._tx_lock:
            tx._sock.send(wire.frame_record(0x900, 0, 1, b"\x00"))
        tx.send(can.Message(arbitration_id=0x7, is_extended_id=False))
        m = a.recv(2.0)
        assert m is not None and m.arbitration_id == 0x7
        st = ctl({"op": "stats"})["stats"]
        assert st["errors"]["bad_records"] == 2
        assert st["disconnects"]["refused"] == 1
