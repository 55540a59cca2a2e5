"""python-can's socketcan backend and can-utils on a real vcan0, between separate processes."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

import can

from vcanutil import TRAFFIC, dump_traffic, needs_can_utils, open_vcan, recv_id

ECHO = r"""
import socket, sys, can
bus = can.Bus(interface="socketcan", channel="vcan0", can_filters=[{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}])
bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
print("ready", flush=True)
try:
    for _ in range(int(sys.argv[1])):
        m = bus.recv(60.0)
        if m is None:
            sys.exit(3)
        bus.send(can.Message(arbitration_id=0x201, data=m.data, is_extended_id=False))
finally:
    bus.shutdown()
"""

BLAST = r"""
import sys, time, can
bus = can.Bus(interface="socketcan", channel="vcan0")
try:
    for i in range(int(sys.argv[1])):
        msg = can.Message(arbitration_id=0x300, data=i.to_bytes(4, "little"), is_extended_id=False)
        while True:
            try:
                bus.send(msg, timeout=5.0)
                break
            except can.CanOperationError:
                time.sleep(0.001)  # ENOBUFS: the queue is full, try again
finally:
    bus.shutdown()
"""


def test_round_trip_between_processes(spawn, child_env):
    n = 100
    bus = open_vcan(can_filters=[{"can_id": 0x201, "can_mask": 0x7FF, "extended": False}])
    try:
        echo = spawn([sys.executable, "-c", ECHO, str(n)], env=child_env)
        echo.read_until(lambda line: line == "ready")
        rtt_ms = []
        for i in range(n):
            payload = i.to_bytes(4, "little") + b"\xa5\x5a"
            t0 = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x200, data=payload, is_extended_id=False))
            reply = recv_id(bus, 0x201, 30.0)
            rtt_ms.append((time.perf_counter() - t0) * 1e3)
            assert reply is not None, f"no echo of frame {i} within 30 s"
            assert bytes(reply.data) == payload, f"frame {i}: sent {payload.hex()}, echoed {bytes(reply.data).hex()}"
            assert reply.channel == "vcan0"
        assert echo.p.wait(30.0) == 0
        print(f"round trip over vcan0: median {statistics.median(rtt_ms):.2f} ms, max {max(rtt_ms):.2f} ms (n={n})")
    finally:
        bus.shutdown()


def test_stream_between_processes_loses_nothing(spawn, child_env):
    n = 2000
    bus = open_vcan(can_filters=[{"can_id": 0x300, "can_mask": 0x7FF, "extended": False}])
    try:
        t0 = time.perf_counter()
        blaster = spawn([sys.executable, "-c", BLAST, str(n)], env=child_env)
        got = []
        deadline = time.monotonic() + 120.0
        while len(got) < n and time.monotonic() < deadline:
            m = bus.recv(1.0)
            if m is not None:
                got.append(int.from_bytes(m.data, "little"))
        assert blaster.p.wait(60.0) == 0
        elapsed_s = time.perf_counter() - t0
        assert got == list(range(n)), f"received {len(got)} of {n} frames; first gap at {next((i for i, v in enumerate(got) if v != i), len(got))}"
        print(f"stream over vcan0: {n} frames in {elapsed_s:.2f} s ({n / elapsed_s:.0f} frames/s incl. start-up), none lost")
    finally:
        bus.shutdown()


@needs_can_utils
def test_cansend_frames_reach_python_can():
    bus = open_vcan()
    try:
        cases = [
            ("123#DEADBEEF", 0x123, False, False, bytes.fromhex("DEADBEEF")),
            ("1F334455#1122334455667788", 0x1F334455, True, False, bytes.fromhex("1122334455667788")),
            ("321#", 0x321, False, False, b""),
            ("456#R", 0x456, False, True, b""),
        ]
        for text, arb_id, ext, rtr, data in cases:
            subprocess.run(["cansend", "vcan0", text], check=True, timeout=60)
            m = bus.recv(30.0)
            assert m is not None, f"cansend {text}: nothing received"
            assert (m.arbitration_id, m.is_extended_id, m.is_remote_frame) == (arb_id, ext, rtr), f"cansend {text}: got {m}"
            if not rtr:
                assert bytes(m.data) == data, f"cansend {text}: got data {bytes(m.data).hex()}"
    finally:
        bus.shutdown()


@needs_can_utils
def test_candump_log_captures_python_can_traffic(spawn):
    bus = open_vcan()
    try:
        dump = spawn(["candump", "-L", "vcan0"])
        (lines,) = dump_traffic(bus, dump)
        assert lines == [text for _, text in TRAFFIC]
    finally:
        bus.shutdown()
