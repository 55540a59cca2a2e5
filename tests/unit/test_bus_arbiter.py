"""rig.bus.arbiter: pure CAN arbitration, time as input."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.bus import bits
from rig.bus.arbiter import Arbiter, Pending, pick, record_key
from rig.bus import wire


def P(t_s: float, can_id: int, seq: int, dur_s: float = 1e-4, ext: bool = False, remote: bool = False) -> Pending:
    return Pending(t_s, bits.arbitration_key(can_id, ext, remote), seq, dur_s, can_id, None)


def test_lowest_identifier_wins_among_frames_ready_when_the_bus_frees():
    heads = [P(0.0, 0x300, 1), P(0.0, 0x100, 2), P(0.0, 0x200, 3)]
    assert pick(heads, 0.0) == (1, 0.0)


def test_a_frame_not_ready_when_the_bus_frees_does_not_compete():
    # the bus is free at 1.0: 0x7FF (ready at 1.0) starts, 0x001 (ready at 1.5) must wait
    assert pick([P(1.5, 0x001, 1), P(1.0, 0x7FF, 2)], 0.5) == (1, 1.0)
    # but a frame ready before the bus frees competes with one ready at that instant
    assert pick([P(0.9, 0x7FF, 1), P(1.0, 0x001, 2)], 1.0) == (1, 1.0)


def test_idle_bus_starts_at_the_first_ready_frame_not_earlier():
    i, t0 = pick([P(2.0, 0x10, 1), P(3.0, 0x01, 2)], 0.0)
    assert (i, t0) == (0, 2.0)


def test_equal_keys_go_in_ready_order_then_queue_order():
    assert pick([P(0.2, 0x100, 1), P(0.1, 0x100, 2)], 0.5) == (1, 0.5)
    assert pick([P(0.1, 0x100, 5), P(0.1, 0x100, 4)], 0.5) == (1, 0.5)


def test_error_frames_win_and_standard_beats_extended_of_the_same_base():
    err = Pending(0.0, -1, 3, 17 / 500_000, "err", None)
    assert pick([P(0.0, 0x000, 1), err], 0.0)[0] == 1
    std = P(0.0, 0x123, 1)
    ext = P(0.0, 0x123 << 18, 2, ext=True)
    rtr = P(0.0, 0x123, 3, remote=True)
    assert pick([ext, rtr, std], 0.0)[0] == 2
    assert pick([ext, rtr], 0.0)[0] == 1


def test_record_key_matches_the_identifier_key():
    assert record_key(wire.ERR, 0x80) == -1
    assert record_key(wire.EXT, 0x18DAF110) == bits.arbitration_key(0x18DAF110, True, False)
    assert record_key(wire.RTR, 0x7DF) == bits.arbitration_key(0x7DF, False, True)


def test_the_arbiter_keeps_the_bus_busy_for_the_frames_length():
    arb = Arbiter()
    assert not arb.busy
    assert arb.start([P(1.0, 0x100, 1, dur_s=0.25)]) == 0
    assert arb.busy and arb.current.start_s == 1.0 and arb.current.end_s == 1.25
    with pytest.raises(RuntimeError, match="busy"):
        arb.start([P(1.0, 0x050, 2)])
    assert arb.finish(1.2499) is None and arb.busy
    done = arb.finish(1.25)
    assert done.pending.frame == 0x100 and not arb.busy and arb.free_s == 1.25
    # the next frame, ready during the first, starts back to back
    arb.start([P(1.1, 0x200, 2, dur_s=0.5)])
    assert (arb.current.start_s, arb.current.end_s) == (1.25, 1.75)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 20), st.integers(0, 0x7FF), st.integers(1, 30)), min_size=1, max_size=30))
def test_a_drained_bus_never_overlaps_and_always_sends_the_highest_priority_ready_frame(frames):
    """Every frame goes out once, frames never overlap, none starts before it is ready, and each
    start sends the smallest key among the frames ready then (time in integer ticks)."""
    waiting = [Pending(float(t), cid, seq, float(d), (cid, seq), None) for seq, (t, cid, d) in enumerate(frames)]
    arb = Arbiter()
    sent = []
    end = float("-inf")
    while waiting:
        i = arb.start(waiting)
        p = waiting.pop(i)
        cur = arb.current
        assert cur.start_s >= p.t_s and cur.start_s >= end
        ready = [w for w in waiting if w.t_s <= cur.start_s]
        assert all((p.key, p.t_s, p.seq) < (w.key, w.t_s, w.seq) for w in ready)
        assert arb.finish(cur.end_s) is cur
        end = cur.end_s
        sent.append(p.frame)
    assert sorted(sent, key=lambda f: f[1]) == [(cid, seq) for seq, (_, cid, _) in enumerate(frames)]
