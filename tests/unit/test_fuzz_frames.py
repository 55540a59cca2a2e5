"""The bad-frame generator (rig.fuzz) and what the rig's receive side makes of its frames.

- every kind is refused for its own reason by the DBC codec (CRC, length, MAC, unknown id), and a
  bad counter is the only thing wrong with a ``bad_counter`` frame;
- a replayed authenticated frame is a replay at once and stale later;
- the whole rig in lockstep (plant, DAQ, actuators, core on simulated buses) takes 1,000 fuzzed
  frames per second on each bus without a node error, counts them, and holds pi_t;
- :func:`rig.fuzz.blast` keeps its rate on absolute deadlines and learns from the bus.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from rig.config import load_config
from rig.dbc import Codec, RxTracker
from rig.errors import UsageError
from rig.fuzz import KINDS, FrameFuzzer, blast
from rig.lockstep import Lockstep
from rig.node import Rx
from rig.secoc import SecOC

ROOT = Path(__file__).resolve().parents[2]
DCS = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
HARNESS = Codec(ROOT / "dbc" / "harness.dbc", "harness")
KEY = bytes(range(32))


def test_same_seed_same_frames_and_another_seed_others():
    def frames(seed):  # forged MACs carry the freshness of the clock: the same clock too
        fz = FrameFuzzer(DCS, seed=seed, clock=lambda: 1_800_000_000.0)
        return [(f.kind, f.msg.arbitration_id, bytes(f.msg.data)) for f in fz.take(300)]

    a, b, c = frames(5), frames(5), frames(6)
    assert a == b and a != c


@pytest.mark.parametrize("codec", [DCS, HARNESS], ids=["dcs", "harness"])
def test_every_kind_is_refused_for_its_reason(codec):
    now_ms = 1_800_000_000_000
    sec = SecOC(KEY)
    fz = FrameFuzzer(codec, seed=1, clock=lambda: now_ms / 1000)
    seen = collections.defaultdict(collections.Counter)
    for f in fz.take(6000):
        d = codec.decode(f.msg, sec, now_ms)
        seen[f.kind][d.status] += 1
        if f.kind != "random":
            assert f.msg.arbitration_id < 0x800 and not f.msg.is_extended_id
    assert dict(seen["unknown_id"]) == {"unknown": sum(seen["unknown_id"].values())}
    assert dict(seen["bad_length"]) == {"length": sum(seen["bad_length"].values())}
    assert dict(seen["forged_mac"]) == {"auth": sum(seen["forged_mac"].values())}
    if codec is DCS:
        assert dict(seen["bad_crc"]) == {"crc": sum(seen["bad_crc"].values())}
    else:
        assert "bad_crc" not in seen  # no CRC on the harness: the kind is left out
    # bad counters carry a good CRC: only the alive counter can tell
    assert set(seen["bad_counter"]) == {"ok"}
    # random frames: mostly unknown ids, some extended, a few remote
    assert seen["random"]["unknown"] > 0.9 * sum(seen["random"].values())
    kinds = {k for k in seen if sum(seen[k].values())}
    assert kinds == set(fz.kinds) - {"replayed_mac"} and sum(fz.counts.values()) == 6000


def test_random_frames_cover_ids_dlcs_extended_and_remote():
    fz = FrameFuzzer(DCS, seed=2, weights={"random": 1})
    frames = [f.msg for f in fz.take(3000)]
    assert {len(m.data) for m in frames if not m.is_remote_frame} == set(range(9))
    assert 0.05 < sum(m.is_extended_id for m in frames) / len(frames) < 0.15
    assert any(m.is_remote_frame for m in frames)
    assert len({m.arbitration_id for m in frames if not m.is_extended_id}) > 1200  # of 2048 (draws repeat)


def test_a_bad_counter_is_counted_and_everything_else_is_the_real_frame():
    enc = DCS.encoder("DAQ_GASPATH")
    tr = RxTracker(DCS, ["DAQ_GASPATH"])
    fz = FrameFuzzer(DCS, seed=3, weights={"bad_counter": 1})
    t, injected = 0.0, 0
    for k in range(400):
        real = enc.encode({"PI_T_VALID": 1, "PI_T": 4.0 + 0.001 * (k % 7), "P_IN_KPA": 1000.0, "T_GAS_K": 1050.0,
                           "SAMPLE_SEQ": k % 256})
        t += 0.01
        assert tr.update(t, real).status in ("ok", "counter")
        fz.observe(real)
        if k % 10 == 5:
            f = fz.next()
            if f.name != "DAQ_GASPATH":
                continue
            d = tr.update(t + 0.001, f.msg)
            injected += 1
            # the same signals as the last real frame, a good CRC: only the counter differs
            assert d.signals["PI_T"] == pytest.approx(DCS.decode(real).signals["PI_T"])
            assert d.signals["COUNTER"] != (DCS.decode(real).signals["COUNTER"] + 1) % 16
            assert DCS.decode(f.msg).status == "ok"
    st = tr.states["DAQ_GASPATH"]
    assert injected >= 3
    assert st.counter_errors >= injected and st.crc_errors == 0


def test_a_replayed_command_is_a_replay_then_stale():
    sec_tx, sec_rx = SecOC(KEY), SecOC(KEY)
    now_ms = 1_800_000_000_000
    real = DCS.encode("MON_CMD", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": 1.0}, freshness=now_ms, secoc=sec_tx)
    assert DCS.decode(real, sec_rx, now_ms + 2).status == "ok"
    fz = FrameFuzzer(DCS, seed=4, weights={"replayed_mac": 1})
    assert fz.next().kind == "forged_mac"  # nothing seen yet
    fz.observe(real)
    f = fz.next()
    assert f.kind == "replayed_mac" and bytes(f.msg.data) == bytes(real.data)
    assert DCS.decode(f.msg, sec_rx, now_ms + 20).status == "replay"
    assert DCS.decode(f.msg, sec_rx, now_ms + 1500).status == "stale"


def test_forged_commands_near_the_clock_epoch_are_refused_not_raised():
    # lockstep clocks start at 0: the search for a stale MAC must not reach negative freshness values
    sec = SecOC(KEY)
    fz = FrameFuzzer(DCS, seed=5, weights={"forged_mac": 1}, clock=lambda: 0.5)
    for f in fz.take(50):
        assert DCS.decode(f.msg, sec, 500).status == "auth"


def test_an_undecodable_command_is_never_taken_as_authentic():
    # a MON_CMD of the wrong length never had its MAC checked: it is refused as unknown, whatever
    # its first byte says (before the fix it went through the command checks as "ok")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_core_node import Feed

    f = Feed()
    f.run(0.1)
    for dlc, cmd in ((7, 1), (5, 2), (4, 3)):
        raw = bytes([cmd, 0x20, 0x01, 0x50 + dlc]) + bytes(dlc - 4)
        f.extra.append(Rx(f.t, "dcs", "MON_CMD", {}, "length", can.Message(arbitration_id=512, data=raw,
                                                                           is_extended_id=False)))
        f.run(0.05)
    assert f.answers() == [(0x57 & 0xF, "unknown"), (0x55 & 0xF, "unknown"), (0x54 & 0xF, "unknown")]
    assert f.node.status()["commands"]["results"] == {"unknown": 3}
    assert f.node.sp == (0.0, 0.0)


def test_bad_weights_are_one_line_usage_errors():
    with pytest.raises(UsageError, match="unknown frame kind 'bogus'"):
        FrameFuzzer(DCS, weights={"bogus": 1})
    with pytest.raises(UsageError, match="weight of random: expected a number >= 0"):
        FrameFuzzer(DCS, weights={"random": -1})
    with pytest.raises(UsageError, match="no frame kind with a weight > 0 applies to harness.dbc"):
        FrameFuzzer(HARNESS, weights={"bad_crc": 1})
    assert set(KINDS) == set(FrameFuzzer(DCS).counts)


def test_the_rig_in_lockstep_counts_fuzzed_frames_and_holds_pi_t():
    """1 s settling, then 2 s of 1,000 fuzzed frames/s on each bus (seeded, deterministic)."""
    cfg = load_config(ROOT / "config" / "rig.toml")
    ls = Lockstep(cfg, seed=11)
    fz = {b: FrameFuzzer(ls.codec(b), seed=20 + i, clock=lambda: ls.t) for i, b in enumerate(ls.buses)}
    ours: set[int] = set()
    pi_t: list[tuple[float, float]] = []
    gas = ls.codec("dcs").message("DAQ_GASPATH").frame_id

    def watch(bus: str, t: float, msg: can.Message) -> None:
        if id(msg) in ours:  # one of ours back from the simulated bus
            ours.discard(id(msg))
            return
        fz[bus].observe(msg)
        if bus == "dcs" and msg.arbitration_id == gas:
            d = ls.codec("dcs").decode(msg)
            if d.status == "ok":
                pi_t.append((t, d.signals["PI_T"]))

    ls.add_recorder(watch)
    rate_hz, t_fuzz, dur_s = 1000.0, 1.0, 2.0

    def inject() -> None:
        for b in ls.buses:
            m = fz[b].next().msg
            ours.add(id(m))
            ls.inject(b, m)

    for k in range(int(rate_hz * dur_s)):
        ls.at(t_fuzz + k / rate_hz, inject)
    ls.run_until(t_fuzz)
    before = {n: ls.metrics(n) for n in ls.nodes}
    ls.run_until(t_fuzz + dur_s + 0.3)
    after = {n: ls.metrics(n) for n in ls.nodes}
    for n, m in after.items():
        assert m["counts"]["step_errors"] == 0, n
        assert m["counts"]["steps"] > before[n]["counts"]["steps"] + 0.9 * dur_s * m["rate_hz"], n
        rej = {k: m["rx"][k] - before[n]["rx"][k] for k in ("crc", "counter", "length", "auth")}
        assert rej["counter"] > 0 and rej["length"] > 0 and rej["auth"] > 0, (n, rej)
        if n != "plant":  # the harness has no CRC
            assert rej["crc"] > 0, (n, rej)
        assert m["counts"]["cmd_refused"] > before[n]["counts"]["cmd_refused"], n
    core = ls.nodes["core"].status()
    assert core["commands"]["results"].get("bad_mac", 0) > 0 and "accepted" not in core["commands"]["results"]
    assert core["setpoints"] == {"nh_dpct": 0.0, "pi_t_dpct": 0.0}
    plant = ls.nodes["plant"].status()
    assert plant["refused_by_reason"].get("bad_status", 0) > 0 and plant["active_faults"] == 0
    # pi_t on the bus stays within +-1 % of design throughout the fuzzing
    design = cfg.plant.engine.pi_t_design
    P = np.array([p for p in pi_t if p[0] >= t_fuzz])
    assert len(P) > 0.9 * dur_s * 100
    assert np.abs(P[:, 1] / design - 1.0).max() < 0.01


class _Pair:
    """Two clients of one python-can virtual channel."""

    def __init__(self, channel: str):
        self.tx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

    def close(self):
        self.tx.shutdown()
        self.rx.shutdown()


def test_blast_keeps_its_rate_and_learns_from_the_bus():
    pair = _Pair(f"fuzz-{time.monotonic_ns()}")
    try:
        enc = DCS.encoder("DAQ_SPOOL")
        real = enc.encode({"NH_VALID": 1, "NH_PCT": 100.0})
        pair.rx.send(real)  # a "real" frame the fuzzer's bus sees
        fz = FrameFuzzer(DCS, seed=7, weights={"bad_counter": 1})
        stats = blast([("dcs", pair.tx)], {"dcs": fz}, rate_hz=500.0, duration_s=1.0, rotate_s=0.0)
        got = []
        while (m := pair.rx.recv(0.0)) is not None:
            got.append(m)
    finally:
        pair.close()
    d = stats.as_dict()
    assert d["observed"]["dcs"] == 1 and d["errors"]["dcs"] == 0
    # generous sanity bounds (timing is for benchmarks)
    assert 300 <= d["total"] <= 520 and len(got) == d["total"]
    spool = [m for m in got if m.arbitration_id == real.arbitration_id]
    assert spool and all(DCS.decode(m).status == "ok" for m in spool)
    assert all(bytes(m.data)[2:] == bytes(real.data)[2:] for m in spool)  # the real signals, another counter


def test_blast_refuses_a_bad_rate():
    with pytest.raises(UsageError, match="rate"):
        blast([], {}, rate_hz=0.0, duration_s=1.0)


def test_blast_learns_one_message_at_a_time_when_it_rotates():
    pair = _Pair(f"fuzz-rot-{time.monotonic_ns()}")
    try:
        fz = FrameFuzzer(DCS, seed=8, weights={"unknown_id": 1})
        ids = fz.learnable()
        assert (DCS.message("REF").frame_id, False) in ids and (DCS.message("MON_CMD").frame_id, False) in ids
        assert (DCS.message("CORE_SMC").frame_id, False) not in ids  # nothing to learn: no counter, CRC, MAC
        stop = threading.Event()
        on_bus = [0]

        def traffic():  # four of the learnable messages, again and again
            encs = {n: DCS.encoder(n) for n in ("REF", "DAQ_SPOOL", "DAQ_GASPATH", "CORE_DEMAND")}
            while not stop.is_set():
                for e in encs.values():
                    pair.rx.send(e.encode({}))
                    on_bus[0] += 1
                time.sleep(0.001)

        t = threading.Thread(target=traffic, daemon=True)
        t.start()
        try:
            stats = blast([("dcs", pair.tx)], {"dcs": fz}, rate_hz=200.0, duration_s=1.5, rotate_s=0.02)
        finally:
            stop.set()
            t.join(2)
    finally:
        pair.close()
    learnt = {lay.name for lay in fz.layouts.values() if lay.last is not None}
    assert {"REF", "DAQ_SPOOL", "DAQ_GASPATH", "CORE_DEMAND"} <= learnt
    # one message of the DBC at a time: far fewer frames read than were on the bus
    assert 0 < stats.observed["dcs"] < 0.6 * on_bus[0], (stats.observed, on_bus)


def test_observed_only_bad_counters_carry_a_real_payload_only():
    fz = FrameFuzzer(DCS, seed=12, weights={"bad_counter": 1}, observed_only=True)
    assert {f.kind for f in fz.take(20)} == {"bad_length"}  # nothing seen yet
    real = DCS.encoder("DAQ_GASPATH").encode({"PI_T_VALID": 1, "PI_T": 4.0, "P_IN_KPA": 1000.0, "T_GAS_K": 1050.0})
    fz.observe(real)
    frames = fz.take(50)
    assert {f.kind for f in frames} == {"bad_counter"} and {f.name for f in frames} == {"DAQ_GASPATH"}
    for f in frames:
        d = DCS.decode(f.msg)
        assert d.status == "ok" and d.signals["PI_T"] == pytest.approx(4.0)
