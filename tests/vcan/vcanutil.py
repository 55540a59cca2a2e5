"""Helpers shared by the vcan tests: a python-can peer on vcan0 and candump-style traffic checks."""

from __future__ import annotations

import queue
import shutil
import socket
import time

import can
import pytest

RCVBUF_BYTES = 4 * 1024 * 1024
SYNC_ID = 0x7FF
END_ID = 0x7FE

needs_can_utils = pytest.mark.skipif(shutil.which("candump") is None or shutil.which("cansend") is None, reason="can-utils is not installed (apt-get install can-utils)")


def open_vcan(channel: str = "vcan0", **kw) -> can.BusABC:
    bus = can.Bus(interface="socketcan", channel=channel, **kw)
    bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
    return bus


def recv_id(bus: can.BusABC, arb_id: int, timeout_s: float) -> can.Message | None:
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        m = bus.recv(left)
        if m is not None and m.arbitration_id == arb_id:
            return m
    return None


def sync_with(bus: can.BusABC, *procs) -> None:
    """Send SYNC frames until every process in ``procs`` has printed one: they are listening."""
    deadline = time.monotonic() + 60.0
    pending = list(procs)
    while pending:
        assert time.monotonic() < deadline, f"{pending[0].argv}: never saw a frame within 60 s"
        bus.send(can.Message(arbitration_id=SYNC_ID, data=b"SYNC", is_extended_id=False))
        for p in list(pending):
            try:
                line = p.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            p.seen.append(line)
            if f"{SYNC_ID:03X}#" in line:
                pending.remove(p)


#: Frames python-can sends, and how candump -L writes them (interface, then ID#DATA).
TRAFFIC = [
    (can.Message(arbitration_id=0x010, data=bytes.fromhex("0102030405"), is_extended_id=False), "vcan0 010#0102030405"),
    (can.Message(arbitration_id=0x110, data=bytes.fromhex("5A13A861CB02B007"), is_extended_id=False), "vcan0 110#5A13A861CB02B007"),
    (can.Message(arbitration_id=0x18FF50E5, data=bytes.fromhex("AABB"), is_extended_id=True), "vcan0 18FF50E5#AABB"),
    (can.Message(arbitration_id=0x7A, data=b"", is_extended_id=False), "vcan0 07A#"),
    (can.Message(arbitration_id=0x2AB, is_remote_frame=True, dlc=0, is_extended_id=False), "vcan0 2AB#R"),
]


def strip_stamp(line: str) -> str:
    """``(1436509052.249713) vcan0 123#11`` -> ``vcan0 123#11``; checks the stamp's form."""
    assert line.startswith("(") and ") " in line, f"not a candump -L line: {line!r}"
    stamp, _, rest = line.partition(") ")
    float(stamp[1:])
    assert len(stamp[1:].partition(".")[2]) == 6, f"expected 6 decimals in the stamp: {line!r}"
    return rest


def dump_traffic(bus: can.BusABC, *procs) -> list[list[str]]:
    """Sync, send :data:`TRAFFIC` and an END frame, and return each process's lines (SYNC/END dropped)."""
    sync_with(bus, *procs)
    for msg, _ in TRAFFIC:
        bus.send(msg)
    bus.send(can.Message(arbitration_id=END_ID, data=b"END", is_extended_id=False))
    out = []
    for p in procs:
        p.read_until(lambda line: f"{END_ID:03X}#" in line)
        lines = [strip_stamp(ln) for ln in p.seen if ln.strip()]
        out.append([ln for ln in lines if f" {SYNC_ID:03X}#" not in ln and f" {END_ID:03X}#" not in ln])
    return out
