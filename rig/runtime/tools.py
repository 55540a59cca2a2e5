"""Helpers for tools that are not nodes (the CLI's ``rig send`` and ``rig fault``)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import can

from rig.schedule import Schedule, frame_time_s, worst_frame_s

def send_in_arbitrating_window(bus: can.BusABC, sched: Schedule, msgs: Sequence[can.Message], *,
                               timeout_s: float = 1.0, clock: Callable[[], float] = time.time) -> int:
    """Send event frames inside the next arbitrating window of the scheduled bus.

    For a tool that is not a node (the CLI's ``rig send``/``rig fault``): it waits for a REF on
    ``bus`` (which must accept REF), sleeps until the start of the cycle's first arbitrating
    window, and sends as many frames as fit; the rest go in the following cycles. Returns the
    number of frames sent (fewer than given when ``timeout_s`` runs out).
    """
    pending = list(msgs)
    if not sched.arbitrating:
        return 0
    deadline = clock() + timeout_s
    ref_id = sched.ref.frame_id
    sent = 0
    while pending and clock() < deadline:
        msg = bus.recv(max(0.0, min(0.05, deadline - clock())))
        if msg is None or msg.arbitration_id != ref_id or msg.is_extended_id:
            continue
        start = msg.timestamp - frame_time_s(msg, sched.bitrate)
        for w in sched.arbitrating:
            t_open = start + w.offset_s
            t_close = start + w.end_s
            wait = t_open - clock()
            if wait > 0:
                time.sleep(wait)
            while pending and clock() + worst_frame_s(len(pending[0].data), bool(pending[0].is_extended_id),
                                                      sched.bitrate) <= t_close:
                bus.send(pending.pop(0), timeout=0.1)
                sent += 1
            if not pending:
                break
    return sent
