"""The node runtime with time fed in (NodeShell), the real-time runner on python-can's virtual bus,
and the process entry point."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from rig.dbc import Encoder
from rig.faults import catalogue_for_config, encode_request
from rig.metrics import Rolling, write_json_atomic
from rig.rundir import RunDir
from rig.node import Node, Tx
from rig.runtime import NodeShell, RealTimeRunner
from rig.schedule import build_schedule, frame_time_s
from rig.secoc import SecOC
from test_runtime_toy import RUNTIME_LAUNCHER, ToyNode, load_toy, write_toy

KEY = bytes(range(32))
HERE = Path(__file__).resolve().parent


@pytest.fixture
def cfg(tmp_path):
    return load_toy(write_toy(tmp_path))


def shell(cfg, name, **kw):
    node = ToyNode(name, cfg, **kw)
    node.name = name
    return NodeShell(node, cfg, key=KEY, t0=0.0)


class Ref:
    """REF frames as the master m1 sends them, stamped at the end of their transmission."""

    def __init__(self, sh: NodeShell, master_id: int = 1):
        self.enc = Encoder(sh.bus["tt"].codec, "REF")
        self.n = 0
        self.master_id = master_id

    def at(self, start: float, cc: int | None = None, gap: int = 0, membership: int = 0) -> can.Message:
        cc = self.n % 4 if cc is None else cc
        msg = self.enc.encode({"CYCLE_COUNT": cc, "MASTER_ID": self.master_id, "GAP": gap, "MEMBERSHIP": membership},
                              counter=self.n % 16)
        self.n += 1
        msg.timestamp = start + frame_time_s(msg, 500_000)
        return msg


def counts(sh: NodeShell, now: float = 0.0) -> dict[str, int]:
    """The shell's counters, as its metrics (the ``counts`` of the metrics file) give them."""
    return sh.snapshot(now)["counts"]


def synced(sh: NodeShell, start: float = 1.0) -> tuple[Ref, float]:
    """Feed the integration REF and one more: returns the REF maker and the start of the armed cycle."""
    ref = Ref(sh)
    sh.on_frame("tt", ref.at(start - 0.010))
    sh.on_frame("tt", ref.at(start))
    return ref, start


def test_first_ref_only_synchronises_then_slots_are_armed(cfg):
    sh = shell(cfg, "n3")
    ref = Ref(sh)
    sh.on_frame("tt", ref.at(0.99))
    assert sh.synced and sh.tx.triggers == []  # integration cycle
    sh.on_frame("tt", ref.at(1.0))
    (trig,) = sh.tx.triggers
    assert trig.window.name == "T3_DATA" and trig.t == trig.planned == pytest.approx(1.0 + 2300e-6)


def test_slot_sends_latest_buffer_value_within_tx_enable(cfg):
    sh = shell(cfg, "n3")
    ref, start = synced(sh)
    sh.node.steps = 41
    sh.run(start + 0.0005)  # steps before the window buffer T3_DATA (the latest value wins)
    sh.run(start + 0.0013)
    trig = start + 2300e-6
    outs = sh.run(trig + 100e-6)
    assert [(o.kind, o.window.name) for o in outs] == [("slot", "T3_DATA")]
    o = outs[0]
    assert o.planned == pytest.approx(trig)
    data = sh.bus["tt"].codec.decode(o.msg)
    assert data.status == "ok" and data.signals["VALUE"] == sh.node.steps
    sh.record_send(o, trig + 100e-6)
    assert sh.run(trig + 200e-6) == []  # the slot is served once
    assert sh.snapshot(trig + 1)["slot_offset_us"]["max"] == pytest.approx(100.0)


def test_missed_trigger_is_lost_not_sent_late(cfg):
    sh = shell(cfg, "n3")
    ref, start = synced(sh)
    sh.run(start + 0.0013)
    outs = sh.run(start + 2300e-6 + 401e-6)  # beyond the 400 us Tx enable
    assert [o for o in outs if o.kind == "slot"] == []
    assert counts(sh)["lost_slots"] == 1
    # the value is not discarded: it goes out in the next cycle's slot
    sh.on_frame("tt", ref.at(start + 0.010))
    outs = sh.run(start + 0.010 + 2300e-6)
    assert [o.kind for o in outs if o.kind == "slot"] == ["slot"]


def test_empty_slot_when_the_node_produced_nothing(cfg):
    sh = shell(cfg, "n3")
    ref, start = synced(sh)
    sh.step_due = float("inf")  # no step before the window
    assert sh.run(start + 2300e-6) == []
    assert counts(sh)["empty_slots"] == 1 and counts(sh)["lost_slots"] == 0


def test_guardian_refuses_and_counts_messages_without_a_window(tmp_path):
    cfg = load_toy(write_toy(tmp_path, node_args={"n4": "rogue = true"}))
    sh = shell(cfg, "n4", rogue=True)
    ref, start = synced(sh)
    for k in range(5):
        outs = sh.run(start + 0.002 * k)
        assert all(o.msg.arbitration_id != 0x102 for o in outs)
    assert counts(sh)["guardian_refusals"] == counts(sh)["steps"] >= 4


def test_events_wait_for_the_arbitrating_window(cfg):
    sh = shell(cfg, "n3", event_every=1)
    ref, start = synced(sh)
    outs = sh.run(start + 0.004)
    assert all(o.kind != "event" for o in outs)
    n = len(sh.events)
    assert n >= 1
    outs = sh.run(start + 0.005)
    ev = [o for o in outs if o.kind == "event"]
    assert len(ev) == n and all(o.msg.arbitration_id == 0x200 for o in ev) and not sh.events


def test_event_queue_is_bounded(cfg):
    sh = shell(cfg, "n3", event_every=1)
    for k in range(100):
        sh.run(0.002 * (k + 1))
    assert counts(sh)["steps"] >= 99
    assert len(sh.events) == 64 and counts(sh)["event_overflow"] == counts(sh)["steps"] - 64


def test_overruns_and_late_steps(cfg):
    sh = shell(cfg, "n3")
    p = sh.period
    sh.run(p)
    assert counts(sh)["steps"] == 1 and counts(sh)["overruns"] == 0
    sh.run(2 * p + 3.6 * p)  # three deadlines missed, and the one kept starts 0.6 period late
    assert counts(sh)["steps"] == 2 and counts(sh)["overruns"] == 3 and counts(sh)["late_steps"] == 1
    assert sh.step_due == pytest.approx(6 * p)


def test_a_node_that_raises_is_counted_not_fatal(cfg):
    class Bad(Node):
        def step(self, t, inputs):
            raise ZeroDivisionError("boom")

    node = Bad()
    node.name = "n3"
    sh = NodeShell(node, cfg, key=KEY)
    for k in range(3):
        assert sh.run(0.002 * (k + 1)) == []
    assert counts(sh)["step_errors"] == 3 and counts(sh)["steps"] == 3


def test_bad_tx_is_counted(cfg):
    class Odd(Node):
        subscriptions = {}

        def step(self, t, inputs):
            return [Tx("NO_SUCH", {}), "garbage", Tx("T3_DATA", {"VALUE": 1e9})]

    node = Odd()
    node.name = "n3"
    sh = NodeShell(node, cfg, key=KEY)
    sh.run(0.002)
    assert counts(sh)["tx_errors"] == 2  # unknown message, not a Tx; the huge value is clamped by the encoder


def test_unknown_and_unsubscribed_frames_are_counted_not_passed(cfg):
    sh = shell(cfg, "n3")
    sh.on_frame("tt", can.Message(arbitration_id=0x7EE, data=b"\x01", is_extended_id=False, timestamp=0.1))
    sh.on_frame("tt", can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False, timestamp=0.1))
    assert counts(sh)["unknown_frames"] == 1
    assert counts(sh)["bad_refs"] == 1  # a REF of the wrong length is not followed
    assert sh.inputs == []
    snap = sh.snapshot(0.2)
    assert snap["rx"]["unknown"] == 1 and snap["rx"]["length"] == 1


def test_subscriptions_are_checked_at_construction(cfg):
    from rig.errors import DbcError

    class Wrong(Node):
        subscriptions = {"tt": ["T9_DATA"]}

    node = Wrong()
    node.name = "n3"
    with pytest.raises(DbcError, match="no message 'T9_DATA'"):
        NodeShell(node, cfg, key=KEY)
    node.subscriptions = {"io": ["IO_TICK"]}
    with pytest.raises(DbcError, match="subscribes to bus 'io', which it is not attached to"):
        NodeShell(node, cfg, key=KEY)


def test_filters_cover_subscriptions_and_the_runtimes_own_needs(cfg):
    ids = {f["can_id"] for f in shell(cfg, "n3").filters("tt")}
    assert ids == {0x10, 0x100, 0x101, 0x102, 0x103, 0x210}  # REF, others' data, own echo, TEST_CMD
    m1 = shell(cfg, "m1")
    assert {f["can_id"] for f in m1.filters("tt")} == {0x10, 0x100, 0x101, 0x102, 0x103, 0x200, 0x210}
    assert {f["can_id"] for f in m1.filters("io")} == {0x40}


def test_master_refines_its_cycle_from_the_echo_of_its_ref(cfg):
    sh = shell(cfg, "m1")
    sh.bus["tt"].echo = True
    sent = sh.watch_due
    outs = sh.run(sent)
    ref = next(o for o in outs if o.kind == "ref")
    sh.record_send(ref, sent)
    assert sh.is_master and sh.cycle_start == sent
    t1 = sh.tx.next_trigger.t
    echo = ref.msg
    echo.timestamp = sent + 150e-6 + frame_time_s(echo, 500_000)  # on the bus 150 us after the send
    sh.on_frame("tt", echo)
    assert sh.cycle_start == pytest.approx(sent + 150e-6)
    assert sh.tx.next_trigger.t == pytest.approx(t1 + 150e-6)
    assert sh.next_event(sent)[0] == pytest.approx(t1 + 150e-6)
    assert sh.inputs == [] and counts(sh, sent)["foreign_refs"] == 0


def test_ref_jitter_and_membership_from_ref(cfg):
    sh = shell(cfg, "n3")
    ref = Ref(sh)
    for _k, dt in enumerate((0.0, 0.0101, 0.0201, 0.0300)):
        sh.on_frame("tt", ref.at(1.0 + dt, membership=0b01110))
    s = sh.snapshot(2.0)["ref_jitter_us"]
    assert s["n"] == 3 and s["max"] == pytest.approx(100.0, abs=0.2)
    assert sh.membership() == {"m1": True, "m2": True, "n3": True, "n4": False}
    assert sh.snapshot(1.1)["master"] == "m1"


def test_test_cmd_silence_for_this_node_only(cfg):
    sh3, sh4 = shell(cfg, "n3"), shell(cfg, "n4")
    cat = catalogue_for_config(cfg)
    secoc = SecOC(KEY)
    enc = Encoder(sh3.bus["tt"].codec, "TEST_CMD")
    t = 20.0
    for i, sig in enumerate(encode_request(cat.request("silence", "n3", duration_ms=500))):
        msg = enc.encode(sig, freshness=int(t * 1000) + i, secoc=secoc, timestamp=t)
        sh3.on_frame("tt", msg)
        sh4.on_frame("tt", msg)
    assert [f["name"] for f in sh3.snapshot(t)["faults"]] == ["silence"] and sh4.snapshot(t)["faults"] == []
    assert sh3.faults.silenced(t + 0.1) and not sh3.faults.silenced(t + 0.6)
    f = sh3.snapshot(t + 0.1)["faults"][0]
    assert f["name"] == "silence" and f["code"] == 22 and f["until"] == pytest.approx(t + 0.5) and f["active"]
    assert sh3.snapshot(t + 0.7)["faults"] == []


def test_rolling_window_and_atomic_metrics_file(tmp_path):
    r = Rolling(1.0, 100)
    for i in range(300):
        r.add(i * 0.01, float(i))
    s = r.summary(2.99)
    assert s["n"] == 100 and s["max"] == 299.0 and s["p50"] == 249.0 and s["p99"] == 298.0
    assert Rolling().summary(0.0) == {"p50": None, "p99": None, "max": None, "n": 0}
    p = tmp_path / "metrics" / "x.json"
    write_json_atomic(p, {"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2}})
    assert json.loads(p.read_text()) == {"a": None, "b": [1.0, None], "c": {"d": 2}}
    assert not (tmp_path / "metrics" / ".x.tmp").exists()
    rd = RunDir("r", tmp_path)
    assert rd.metrics("x")["c"] == {"d": 2} and rd.metrics("y") is None


# --------------------------------------------------------------------------- real time, virtual bus


def on_virtual_bus(cfg, name: str, tmp_path, bus_names=("tt", "io")):
    """Node ``name`` of the toy rig in real time on python-can's virtual bus: ``(shell, runner,
    chan)``; ``chan`` prefixes the buses' channels (``f"{chan}/tt"``)."""
    chan = f"rt-{os.getpid()}-{time.monotonic_ns()}"
    node = ToyNode(name, cfg)
    node.name = name
    sh = NodeShell(node, cfg, key=KEY, t0=time.time(), echo={"tt": True}, realtime=True)
    buses = {b: can.Bus(interface="virtual", channel=f"{chan}/{b}", receive_own_messages=(b == "tt"),
                        can_filters=sh.filters(b)) for b in bus_names}
    return sh, RealTimeRunner(sh, buses, metrics_path=tmp_path / "m" / f"{name}.json"), chan


def run_then_read(runner, duration_s: float, spy, *others) -> list[can.Message]:
    """Run ``runner`` for ``duration_s`` in a thread, shut its buses and ``others`` down, and
    return what ``spy`` received (then shut down too)."""
    th = threading.Thread(target=runner.run, kwargs={"duration_s": duration_s})
    try:
        th.start()
        th.join(10)
    finally:
        runner.close()
        for b in (*runner.buses.values(), *others):
            b.shutdown()
    frames = []
    while (m := spy.recv(0)) is not None:
        frames.append(m)
    spy.shutdown()
    return frames


def test_real_time_runner_on_the_virtual_bus(cfg, tmp_path):
    """m1 alone: it takes the master role and keeps a 10 ms REF on absolute deadlines (sanity
    bounds only: timing is measured by the benchmark)."""
    sh, runner, chan = on_virtual_bus(cfg, "m1", tmp_path)
    spy = can.Bus(interface="virtual", channel=f"{chan}/tt")
    frames = run_then_read(runner, 1.0, spy)
    ref_t = [m.timestamp for m in frames if m.arbitration_id == 0x10]
    assert 30 <= len(ref_t) <= 101  # sanity only: the machine may be loaded
    periods = [b - a for a, b in zip(ref_t, ref_t[1:])]
    assert sorted(periods)[len(periods) // 2] == pytest.approx(0.010, abs=0.002)
    assert sum(1 for m in frames if m.arbitration_id == 0x100) >= 20
    m = json.loads((tmp_path / "m" / "m1.json").read_text())
    assert m["node"] == "m1" and m["time_master"] is True and m["pid"] == os.getpid() and m["cycle"] >= 30
    assert m["slot_offset_us"]["n"] >= 40 and m["tet_us"]["max"] is not None


def test_a_master_takes_a_last_look_before_its_ref_and_yields_to_a_ref_that_came_during_its_spin(cfg, tmp_path):
    """m2, the backup, is the time master; m1's handover REF reaches the bus while m2 spins up to
    its own REF. m2 must see it before it sends (one REF per cycle), and yield: without the last
    look it sent its REF 0.5 ms behind m1's in every handover of a cold-restarted core."""
    sh, runner, chan = on_virtual_bus(cfg, "m2", tmp_path, ("tt",))
    spy = can.Bus(interface="virtual", channel=f"{chan}/tt")
    m1 = can.Bus(interface="virtual", channel=f"{chan}/tt")
    ref = Ref(sh, master_id=1)
    clock, injected = runner.clock, []

    def clock_m1_speaks_in_the_spin() -> float:
        now = clock()
        cy = sh.cycle
        if (not injected and cy.is_master and cy.cycles_seen >= 10 and cy.ref_due is not None
                and 0 < cy.ref_due - now < 100e-6 and sys._getframe(1).f_code.co_name == "_serve_precise"):
            msg = ref.at(now - 200e-6, gap=1)  # its frame ended just now
            msg.timestamp = now
            m1.send(msg)
            injected.append(now)
        return now

    runner.clock = clock_m1_speaks_in_the_spin
    frames = run_then_read(runner, 0.6, spy, m1)
    assert injected, "m2 never spun up to a REF as the master (a loaded machine?)"
    refs = [(m.timestamp, m.data[1] >> 4) for m in frames if m.arbitration_id == 0x10]
    t_m1 = next(t for t, mid in refs if mid == 1)
    second = [t for t, mid in refs if mid == 2 and t_m1 < t < t_m1 + 0.005]
    assert second == [], f"m2 sent a REF {1e3 * (second[0] - t_m1):.2f} ms after m1's, in the same cycle"
    assert counts(sh, time.time())["yields"] == 1


def _run_runtime(tmp_path, *args, timeout=60):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-c", RUNTIME_LAUNCHER, *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=tmp_path)


def test_entry_point_runs_a_node_and_writes_its_metrics(tmp_path):
    path = write_toy(tmp_path)
    r = _run_runtime(tmp_path, "--config", str(path), "--name", "rtx", "--node", "n3", "--duration", "0.6")
    assert r.returncode == 0, r.stderr
    from rig.paths import run_dir

    m = json.loads((run_dir("rtx") / "metrics" / "n3.json").read_text())
    assert m["node"] == "n3" and m["scheduled"] is True and m["synced"] is False  # alone: nobody sends REF
    assert m["counts"]["steps"] >= 50  # sanity only: the machine may be loaded


def test_entry_point_errors_are_one_line_and_exit_2(tmp_path):
    path = write_toy(tmp_path)
    r = _run_runtime(tmp_path, "--config", str(path), "--name", "rtx", "--node", "n9")
    assert r.returncode == 2 and r.stderr == "error: node 'n9': not in [nodes] (expected one of m1, m2, n3, n4)\n"
    text = path.read_text().replace("offset_us = 1400", "offset_us = 1300")
    path.write_text(text)
    r = _run_runtime(tmp_path, "--config", str(path), "--name", "rtx", "--node", "n3")
    assert r.returncode == 2
    assert r.stderr == "error: window T2_DATA (1300 .. 2200 us) overlaps window T1_DATA (500 .. 1400 us)\n"


def test_schedule_of_the_shell_is_the_configs(cfg):
    sh = shell(cfg, "m2")
    assert sh.sched.masters == build_schedule(cfg).masters and sh.rank == 1 and sh.potential_master
    assert sh.watch_due == pytest.approx(0.010 + 0.001 + 0.002)


def test_send_in_arbitrating_window_waits_for_ref_and_the_window(cfg):
    from rig.runtime import send_in_arbitrating_window

    sched = build_schedule(cfg)
    chan = f"arb-{os.getpid()}-{time.monotonic_ns()}"
    tool = can.Bus(interface="virtual", channel=chan)
    master = can.Bus(interface="virtual", channel=chan)
    spy = can.Bus(interface="virtual", channel=chan)
    ref = Ref(shell(cfg, "n3"))

    stop = threading.Event()

    def send_refs():  # a master: REF every 10 ms
        time.sleep(0.02)
        while not stop.is_set():
            master.send(ref.at(time.time()))
            time.sleep(0.01)

    th = threading.Thread(target=send_refs)
    try:
        th.start()
        cmd = can.Message(arbitration_id=0x200, data=b"\x01\x00", is_extended_id=False)
        assert send_in_arbitrating_window(tool, sched, [cmd], timeout_s=5.0) == 1
        stop.set()
        th.join()
        got = [m for m in iter(lambda: spy.recv(0.2), None)]
    finally:
        stop.set()
        for b in (tool, master, spy):
            b.shutdown()
    i = next(k for k, m in enumerate(got) if m.arbitration_id == 0x200)
    start = max(m.timestamp for m in got[:i] if m.arbitration_id == 0x10)  # the REF it waited for
    arb = sched.arbitrating[0]
    assert arb.offset_s - 1e-3 <= got[i].timestamp - start  # not before the window (sanity on timing)


def test_writer_process_writes_files_and_log_lines_then_ends(tmp_path, capfd):
    from rig.metrics import WriterProcess

    w = WriterProcess()
    try:
        assert w.write_file(tmp_path / "m" / "a.json", '{"x": 1}')
        assert w.write_file(tmp_path / "m" / "a.json", '{"x": 2}')  # the latest wins
        assert w.log_line("hello from the loop\n")
    finally:
        w.close()
    assert w.proc.returncode == 0 and w.dropped == 0
    assert json.loads((tmp_path / "m" / "a.json").read_text()) == {"x": 2}
    assert not (tmp_path / "m" / ".a.tmp").exists()
    assert "hello from the loop" in capfd.readouterr().err


def test_a_babbler_sends_a_burst_per_tick_and_backs_off_when_the_bus_refuses(cfg):
    """A babbling controller offers its full rate in one burst per tick (one send, one wake-up,
    not one per frame); when the bus refuses (the transmit queue is full) it refills the queue
    BABBLE_BACKOFF_FRAMES frame times later instead of spinning on refused sends: it costs the
    bus, not the CPU the other nodes share."""
    from rig.runtime import BABBLE_BACKOFF_FRAMES, BABBLE_TICK_S
    from rig.schedule import worst_frame_s

    sh = shell(cfg, "n4")
    ref, start = synced(sh)
    sh.insert_fault("babble", now=start, value=20_000.0, value2=7.0, duration_s=1.0)
    sent, refused = [], []
    room = [3]  # the bus takes three, then refuses

    def emit(out):
        if out.kind != "babble":
            sh.record_send(out, out.msg.timestamp)
            return
        ok = len(sent) < room[0]
        (sent if ok else refused).append(out)
        sh.record_send(out, start, ok=ok)

    t = start + 0.008  # in the arbitrating window
    sh.run(t, emit=emit)  # the fault's first frame, then one burst per tick
    assert len(sent) == 1 and sh.faults.babble_due == pytest.approx(t + BABBLE_TICK_S)
    sh.run(t + BABBLE_TICK_S, emit=emit)
    assert len(sent) == 3 and len(refused) == 1  # frame by frame, the burst stops at the first refusal
    # at the next tick it backs off, sending nothing
    t2 = t + 2 * BABBLE_TICK_S
    sh.run(t2, emit=emit)
    assert len(sent) == 3 and len(refused) == 1 and counts(sh)["babble_backoffs"] == 1
    assert sh.faults.babble_due == pytest.approx(t2 + BABBLE_BACKOFF_FRAMES * worst_frame_s(8, False, 500_000))
    # while the bus accepts, each tick's burst carries that tick's frames at the fault's rate
    room[0] = 10**6
    t3 = sh.faults.babble_due
    sh.run(t3, emit=emit)
    n = len(sent)
    sh.run(t3 + BABBLE_TICK_S, emit=emit)
    assert 19 <= len(sent) - n <= 20  # 1 ms at 20 kHz (the last one on the tick boundary)
    assert sh.faults.babble_due == pytest.approx(t3 + 2 * BABBLE_TICK_S)
    assert counts(sh)["babble_backoffs"] == 1 and len(refused) == 1


def test_an_intermittent_node_fault_follows_the_catalogues_duty_cycle(cfg):
    """The runtime's node faults share the catalogue's one duty cycle (FaultRequest.in_effect)."""
    sh = shell(cfg, "n3")
    cat = catalogue_for_config(cfg)
    req = cat.request("silence", "n3", duration_ms=1000, on_ms=100, off_ms=300)
    enc = Encoder(sh.bus["tt"].codec, "TEST_CMD")
    t = 20.0
    for i, sig in enumerate(encode_request(req)):
        sh.on_frame("tt", enc.encode(sig, freshness=int(t * 1000) + i, secoc=SecOC(KEY), timestamp=t))
    pattern = [(0.05, True), (0.15, False), (0.39, False), (0.45, True), (0.75, False), (0.85, True), (1.05, False)]
    assert [sh.faults.silenced(t + dt) for dt, _ in pattern] == [on for _, on in pattern]
    assert [req.in_effect(t + dt, t) for dt, _ in pattern] == [on for _, on in pattern]
    (f,) = sh.snapshot(t + 0.15)["faults"]
    assert f["name"] == "silence" and f["on_ms"] == 100 and f["off_ms"] == 300 and f["active"] is False


def test_a_shell_has_its_encoders_ready_before_its_first_frame_goes_out(cfg, monkeypatch):
    """The encoders of the messages a node sends are compiled when its shell is built, not inside
    the first step or Tx trigger that sends one (about 1 ms each: a restarted node's first slot)."""
    import rig.dbc as dbc

    compiled: list[object] = []
    real = dbc._compile_packer
    monkeypatch.setattr(dbc, "_compile_packer", lambda layout: compiled.append(layout) or real(layout))
    sh = shell(cfg, "m1")
    built = len(compiled)
    assert built >= 2  # m1 sends T1_DATA and, as time master, REF
    sent = []
    for k in range(1, 400):  # 0.2 s of the toy schedule: REFs of its own (it takes the master role) and its slots
        sent += sh.run(0.0005 * k)
    names = {o.msg.arbitration_id for o in sent}
    assert len(names) >= 2 and len(compiled) == built, (names, len(compiled), built)
