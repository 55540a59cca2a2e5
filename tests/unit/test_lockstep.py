"""The lockstep harness with the toy rig: schedule, windows, masters, membership, faults, determinism."""

from __future__ import annotations

import can
import cantools
import pytest

from rig.faults import catalogue_for_config, encode_clear, encode_request
from rig.lockstep import Lockstep
from rig.schedule import build_schedule, frame_time_s
from test_runtime_toy import ToyNode, load_toy, write_toy

CYCLE = 0.010


@pytest.fixture
def cfg(tmp_path):
    return load_toy(write_toy(tmp_path))


def record(ls):
    frames = []
    ls.add_recorder(lambda bus, t, m: frames.append((bus, t, m.arbitration_id, bytes(m.data))))
    return frames


def refs(cfg, frames):
    """(start, master id, cycle count, gap, membership) of every REF on the bus."""
    db = cantools.database.load_file(str(cfg.bus["tt"].dbc_path))
    out = []
    for bus, t, fid, data in frames:
        if bus == "tt" and fid == 0x10:
            s = db.decode_message(fid, data)
            msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False)
            out.append((t - frame_time_s(msg, 500_000), s["MASTER_ID"], s["CYCLE_COUNT"], s["GAP"], s["MEMBERSHIP"]))
    return out


def window_violations(cfg, frames):
    """Frames of exclusive windows that do not lie inside their window, as (name, offset_us)."""
    sched = build_schedule(cfg)
    by_id = {sl.frame_id: (sl.name, w) for w in sched.exclusive for sl in w.slots}
    ref_start = None
    bad = []
    n = 0
    for bus, t, fid, data in frames:
        if bus != "tt":
            continue
        msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False)
        d = frame_time_s(msg, 500_000)
        if fid == sched.ref.frame_id:
            ref_start = t - d
            continue
        if fid in by_id and ref_start is not None:
            name, w = by_id[fid]
            n += 1
            rel = t - d - ref_start
            if not w.contains(rel, d):
                bad.append((name, round(rel * 1e6)))
    return bad, n


def test_toy_rig_runs_with_no_lost_slot_and_every_frame_in_its_window(cfg):
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.run_until(3.0)
    bad, n = window_violations(cfg, frames)
    assert n > 800 and bad == []
    for name in ("m1", "m2", "n3", "n4"):
        m = ls.metrics(name)
        assert m["lost_slots"] == 0 and m["guardian_refusals"] == 0, (name, m["counts"])
        assert m["master"] == "m1" and m["time_master"] is (name == "m1")
        assert m["membership"] == {"m1": True, "m2": True, "n3": True, "n4": True}
        assert m["rx"]["crc"] == m["rx"]["counter"] == m["rx"]["auth"] == 0
        assert m["slot_offset_us"]["max"] == 0.0 and m["ref_jitter_us"]["max"] == 0.0
    # one REF per basic cycle from m1, cycle count modulo the matrix
    r = refs(cfg, frames)
    assert {x[1] for x in r} == {1}
    assert all(abs((b[0] - a[0]) - CYCLE) < 1e-9 for a, b in zip(r, r[1:]))
    assert all(b[2] == (a[2] + 1) % 4 for a, b in zip(r, r[1:]))
    # T4_DATA has repeat factor 2: only in odd basic cycles
    cycles = {}
    for _bus, _t, fid, data in frames:
        if fid == 0x10:
            cc = cantools.database.load_file(str(cfg.bus["tt"].dbc_path)).decode_message(fid, data)["CYCLE_COUNT"]
        elif fid == 0x103:
            cycles[cc] = cycles.get(cc, 0) + 1
    assert set(cycles) == {1, 3}


def test_untimed_bus_frames_are_sent_at_once(cfg):
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.run_until(1.0)
    ticks = [t for bus, t, fid, _ in frames if bus == "io"]
    assert len(ticks) == pytest.approx(500, abs=2)  # every step of n4
    assert ls.nodes["m1"].rx_log and any(x[1] == "IO_TICK" for x in ls.nodes["m1"].rx_log)


def test_identical_outputs_on_two_runs(cfg):
    def run(seed, jitter_us=0.0):
        ls = Lockstep(cfg, seed=seed, jitter_us=jitter_us)
        frames = record(ls)
        ls.at(0.5, lambda: ls.send("T_EVENT", {"CODE": 7}, bus="tt"))
        ls.run_until(1.5)
        logs = {n: (list(node.log), list(node.rx_log)) for n, node in ls.nodes.items()}
        return frames, logs, {n: ls.metrics(n)["counts"] for n in ls.shells}

    a, b = run(3), run(3)
    assert a[0] == b[0] and a[1] == b[1] and a[2] == b[2]
    ja, jb = run(3, jitter_us=150.0), run(3, jitter_us=150.0)
    assert ja[0] == jb[0] and ja[1] == jb[1]
    jc = run(4, jitter_us=150.0)
    assert jc[0] != ja[0]  # the seed drives the jitter


def test_jitter_beyond_tx_enable_loses_slots_never_sends_late(cfg):
    ls = Lockstep(cfg, seed=2, jitter_us=250.0)
    frames = record(ls)
    ls.run_until(3.0)
    lost = sum(ls.metrics(n)["lost_slots"] for n in ls.shells)
    assert lost > 0
    bad, n = window_violations(cfg, frames)
    assert bad == []  # a slot is dropped, not sent late


def test_recorded_trace_is_a_python_can_log_decoded_by_the_dbc(cfg, tmp_path):
    ls = Lockstep(cfg, seed=1)
    path = tmp_path / "trace.log"
    with ls.record(path):
        ls.run_until(0.2)
    db = cantools.database.load_file(str(cfg.bus["tt"].dbc_path))
    names = set()
    with can.LogReader(str(path)) as reader:
        msgs = list(reader)
    for m in msgs:
        if m.channel == "tt":
            names.add(db.get_message_by_frame_id(m.arbitration_id).name)
    assert {"REF", "T1_DATA", "T2_DATA", "T3_DATA", "T4_DATA"} <= names
    assert any(m.channel == "io" for m in msgs)


def test_killing_the_master_makes_the_backup_take_over_within_two_cycles(cfg):
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.at(1.0043, lambda: ls.kill("m1"))
    ls.run_until(1.5)
    r = refs(cfg, frames)
    last_m1 = max(x[0] for x in r if x[1] == 1)
    m2 = [x for x in r if x[1] == 2]
    assert m2, "m2 never sent REF"
    assert m2[0][0] - last_m1 <= 2 * CYCLE
    assert m2[0][3] == 1  # GAP: the timing was discontinuous
    assert all(x[3] == 0 for x in m2[1:])
    # membership: m1's bit drops (from the second REF of m2 at the latest), the others stay
    assert not m2[2][4] & 0b10 and m2[2][4] & 0b11100 == 0b11100
    for n in ("m2", "n3", "n4"):
        m = ls.metrics(n)
        assert m["master"] == "m2" and m["membership"]["m1"] is False and m["membership"]["n3"] is True
    assert ls.metrics("m2")["time_master"] is True
    assert ls.metrics("m2")["counts"]["takeovers"] == 1


def test_returning_master_takes_the_role_back_without_two_masters_in_a_cycle(cfg):
    sched = build_schedule(cfg)
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.at(0.5043, lambda: ls.kill("m1"))
    ls.at(0.8071, lambda: ls.restart("m1"))
    ls.run_until(1.5)
    r = refs(cfg, frames)
    masters = [x[1] for x in r]
    first_back = next(i for i, x in enumerate(r) if x[1] == 1 and x[0] > 0.8)
    assert set(masters[first_back:]) == {1}  # m1 for good, m2 yielded
    assert 2 in masters[:first_back]
    assert r[first_back][3] == 1  # GAP on the handover REF
    # every cycle ran all its windows before the next REF: no cycle had two masters
    gaps = [b[0] - a[0] for a, b in zip(r, r[1:])]
    assert min(gaps) >= sched.handover_s - 1e-9
    # the handover happened after m1 listened for a full cycle, ending that cycle in its free tail
    assert gaps[first_back - 1] == pytest.approx(sched.handover_s, abs=1e-4)
    assert ls.metrics("m2")["time_master"] is False and ls.metrics("m2")["counts"]["yields"] == 1
    assert ls.metrics("m1")["time_master"] is True
    for n in ("m1", "m2", "n3", "n4"):
        assert ls.metrics(n)["membership"] == {"m1": True, "m2": True, "n3": True, "n4": True}
    bad, _ = window_violations(cfg, frames)
    assert bad == []


def test_bus_guardian_refuses_a_message_without_a_window(tmp_path):
    cfg = load_toy(write_toy(tmp_path, node_args={"n4": "rogue = true"}))
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.run_until(1.0)
    m = ls.metrics("n4")
    assert m["guardian_refusals"] == ls.metrics("n4")["counts"]["steps"] > 400
    t3 = [x for x in frames if x[2] == 0x102]
    assert len(t3) == ls.metrics("n3")["tx"]["frames"]  # every T3_DATA on the bus is n3's own
    assert all(int.from_bytes(f[3][2:4], "little") != 1 or f[1] < 0.01 for f in t3)  # n4's VALUE=1 never
    bad, _ = window_violations(cfg, frames)
    assert bad == []


def test_event_messages_wait_for_the_arbitrating_window(tmp_path):
    cfg = load_toy(write_toy(tmp_path, node_args={"n3": "event_every = 3"}))
    sched = build_schedule(cfg)
    arb = sched.arbitrating[0]
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.run_until(1.0)
    ref_start = None
    inside = 0
    for _bus, t, fid, data in frames:
        msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False)
        if fid == 0x10:
            ref_start = t - frame_time_s(msg, 500_000)
        elif fid == 0x200:
            assert arb.contains(t - frame_time_s(msg, 500_000) - ref_start, frame_time_s(msg, 500_000))
            inside += 1
    assert inside == ls.metrics("n3")["counts"]["events_sent"] > 100
    got = [x for x in ls.nodes["m1"].rx_log if x[1] == "T_EVENT"]
    assert len(got) == inside and all(x[2] == "ok" for x in got)


def test_step_phases_keep_out_of_the_other_nodes_triggers(cfg):
    sched = build_schedule(cfg)
    p = 0.002
    for node in sched.owners():
        ph = sched.step_phase_s(node) % p
        for w in sched.windows:
            if w.kind == "exclusive" and w.owner != node:
                t = w.offset_s % p
                d = min((ph - t) % p, (t - ph) % p)
                assert d >= 100e-6 - 1e-9, (node, w.name)


def test_steps_are_phase_locked_before_the_nodes_window(cfg):
    sched = build_schedule(cfg)
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.run_until(1.0)
    starts = [x[0] for x in refs(cfg, frames)]
    w = sched.windows_of_node("n3")[0]
    phase = sched.step_phase_s("n3")
    assert 400e-6 - 1e-9 <= w.offset_s - phase <= sched.step_lead_s + 1e-9  # fresh data in its slot
    step_times = [t for t, _, _ in ls.nodes["n3"].log if t > 0.2]
    for s in starts[30:60]:
        want = s + phase
        assert min(abs(t - want) for t in step_times) < 1e-9


def test_silence_by_authenticated_test_cmd_and_clear(cfg):
    cat = catalogue_for_config(cfg)
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    req = cat.request("silence", "n3")

    def inject():
        for sig in encode_request(req):
            ls.send("TEST_CMD", sig, bus="tt")

    ls.at(0.5, inject)
    ls.at(1.0, lambda: ls.send("TEST_CMD", encode_clear(req.fault, req.target), bus="tt"))
    ls.run_until(1.5)
    t3 = [t for bus, t, fid, _ in frames if fid == 0x102]
    assert any(t < 0.5 for t in t3) and any(t > 1.02 for t in t3)
    assert not any(0.52 < t < 1.0 for t in t3)
    m = ls.metrics("n3")
    assert m["counts"]["silenced_slots"] >= 45 and m["faults"] == []
    # during the silence the master's REF showed n3 missing
    r = refs(cfg, frames)
    assert any(0.55 < x[0] < 1.0 and not x[4] & 0b1000 for x in r)
    assert all(x[4] & 0b1000 for x in r if x[0] > 1.05)


def test_forged_test_cmd_is_refused(cfg):
    # t0 = 20 s: rig.secoc searches 10 s of history for a stale MAC (it needs t >= 10 s)
    ls = Lockstep(cfg, seed=1, t0=20.0)
    cat = catalogue_for_config(cfg)
    req = cat.request("silence", "n3")
    enc_db = cantools.database.load_file(str(cfg.bus["tt"].dbc_path))

    def forge():
        for sig in encode_request(req):
            data = enc_db.encode_message("TEST_CMD", {**{"PARAM": 0, "PARAM_EXP": 0, "PARAM_MANT": 0, "FAULT": 0,
                                                         "TARGET": 0, "CLR_FAULT": 0, "CLR_TARGET": 0},
                                                      **sig, "FRESHNESS": 1, "MAC": 0xDEADBEEF}, strict=False)
            ls.inject("tt", can.Message(arbitration_id=528, data=data, is_extended_id=False))

    ls.at(20.5, forge)
    ls.run_until(21.0)
    m = ls.metrics("n3")
    assert m["faults"] == [] and m["counts"]["silenced_slots"] == 0
    assert m["rx"]["auth"] >= 1 and m["counts"]["cmd_refused"] >= 1


def test_slot_slip_moves_the_nodes_frames_out_of_its_window(cfg):
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.at(0.5, lambda: ls.fault("n3", "slot_slip", value=1.0, duration_s=0.3))
    ls.run_until(1.2)
    bad, _ = window_violations(cfg, frames)
    # planned at 2300 + 1000 us; when T4_DATA (3200 us) is on the bus, the slipped frame waits for it
    assert bad and all(name == "T3_DATA" and 3290 <= off <= 3450 for name, off in bad)
    r = refs(cfg, frames)
    assert any(0.52 < x[0] < 0.8 and not x[4] & 0b1000 for x in r)  # not heard in its window
    assert all(x[4] & 0b1000 for x in r if x[0] > 0.85)
    assert ls.metrics("n3")["slot_offset_us"]["max"] == pytest.approx(1000.0)


def test_babble_floods_the_bus_with_the_given_identifier(cfg):
    ls = Lockstep(cfg, seed=1)
    frames = record(ls)
    ls.at(0.5, lambda: ls.fault("n4", "babble", value=2000.0, value2=7.0, duration_s=0.25))
    ls.run_until(1.0)
    babble = [t for bus, t, fid, _ in frames if fid == 7]
    assert len(babble) == pytest.approx(500, rel=0.05)
    assert 0.5 <= min(babble) and max(babble) < 0.752
    assert ls.metrics("n4")["counts"]["babble_frames"] == len(babble)


def test_bad_crc_is_flagged_to_the_node_not_acted_on(cfg):
    ls = Lockstep(cfg, seed=1)
    db = cantools.database.load_file(str(cfg.bus["tt"].dbc_path))
    data = bytearray(db.encode_message("T2_DATA", {"CRC": 0, "COUNTER": 0, "VALUE": 999, "ECHO": 0}))
    ls.at(0.5, lambda: ls.inject("tt", can.Message(arbitration_id=0x101, data=bytes(data), is_extended_id=False)))
    ls.at(0.6, lambda: ls.inject("tt", can.Message(arbitration_id=0x101, data=b"\x00", is_extended_id=False)))
    ls.run_until(0.7)
    statuses = [x[2] for x in ls.nodes["n3"].rx_log if x[1] == "T2_DATA"]
    assert "crc" in statuses and "length" in statuses
    m = ls.metrics("n3")
    assert m["rx"]["crc"] == 1 and m["rx"]["length"] == 1
    assert 999 not in [v for _, _, v in ls.nodes["n3"].log]


def test_metrics_have_every_key_of_the_contract(cfg):
    ls = Lockstep(cfg, seed=1)
    ls.run_until(0.3)
    m = ls.metrics("m1")
    for key in ("node", "t", "node_id", "rate_hz", "scheduled", "cycle", "cycle_count", "time_master", "master",
                "membership", "lost_slots", "guardian_refusals", "late_steps", "slot_offset_us", "ref_jitter_us",
                "tet_us", "overruns", "rx", "tx", "faults", "bus_reconnects", "status"):
        assert key in m, key
    assert set(m["slot_offset_us"]) == {"p50", "p99", "max", "n"} and set(m["tet_us"]) == {"p50", "p99", "max"}
    assert set(m["rx"]) == {"frames", "crc", "counter", "length", "auth", "timeouts", "unknown"}
    assert m["status"] == {"steps": ls.nodes["m1"].steps, "prev_value": ls.nodes["m1"].prev_value}


def test_nodes_can_be_given_as_objects_and_a_subset(cfg):
    nodes = {"m1": ToyNode("m1", cfg), "n3": ToyNode("n3", cfg)}
    ls = Lockstep(cfg, nodes=nodes)
    ls.run_until(0.5)
    assert ls.nodes["n3"] is nodes["n3"] and abs(nodes["n3"].steps - 250) <= 1
    assert ls.metrics("m1")["membership"] == {"m1": True, "m2": False, "n3": True, "n4": False}
