"""rig.cli._buses.Pump: one reader per bus, from the first frame to the last one drained.

``rig record`` and ``rig dump`` stop their pump with a drain: what the bus had already received
when Ctrl-C came still goes into the file. The frames must reach the callback in the bus's order
even when the callback is slow at that moment (an .mf4 recorder appends a batch of 4096 frames
inside it): a second reader draining beside a thread held up in the callback would hand them on
out of order.
"""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest

from rig.cli._buses import Pump


@pytest.fixture
def pair():
    """A sender and a receiver on one python-can virtual channel of this test's own."""
    channel = f"pump-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def send_ids(tx: can.BusABC, n: int) -> None:
    for i in range(n):
        tx.send(can.Message(arbitration_id=i, data=b"", is_extended_id=False))


def test_a_pump_stopped_while_its_callback_is_held_up_hands_on_every_frame_in_order(pair):
    tx, rx = pair
    got: list[int] = []
    inside = threading.Event()

    def take(name: str, msg: can.Message) -> None:
        if not got:
            inside.set()
            time.sleep(1.5)  # held up inside the callback when stop() comes
        got.append(msg.arbitration_id)

    pump = Pump([("dcs", rx)], take).start()
    send_ids(tx, 500)
    assert inside.wait(5.0)
    n = pump.stop(drain_s=5.0)
    assert not any(t.is_alive() for t in pump.threads)
    assert got == list(range(500))
    assert n == pump.drained["dcs"] and 0 < n < 500


def test_a_pump_stopped_without_a_drain_leaves_the_rest_in_the_bus(pair):
    tx, rx = pair
    got: list[int] = []
    inside = threading.Event()

    def take(name: str, msg: can.Message) -> None:
        inside.set()
        time.sleep(0.3)
        got.append(msg.arbitration_id)

    pump = Pump([("dcs", rx)], take).start()
    send_ids(tx, 50)
    assert inside.wait(5.0)
    assert pump.stop() == 0
    assert got == list(range(len(got))) and 1 <= len(got) < 50
    assert rx.recv(1.0).arbitration_id == len(got)
