"""Fault survival on the whole rig (issue 9, item 1): the rig keeps going through the faults it
exists to inject, and the engine stays within bounds.

Each test brings the shipped rig up on the embedded bus (``rig up --bus rigbus``: the plant, the
DAQ, actuator and core nodes as real processes under the supervisor, SCHED_FIFO as configured),
records the dcs bus raw from the test process (:class:`_rig.Capture`: the broker's timestamps),
injects one fault the way an operator does (the supervisor's control socket, ``rig fault
inject``, a SIGKILL to a broker), and measures from the recorded frames:

- **SIGKILL the core** (the time master) while it holds pi_t 1.85 % above design: the backup
  master (daq1) sends REF, with GAP set, within 2 basic cycles of the core's last REF; the
  actuators hold (demand_lost_hold, never the safe position; the demand their servos follow
  does not change, and the pistons settle on it within HOLD_BOUND_PCT); the supervisor restarts
  the core (new pid), whose first CORE_DEMAND comes within 2 s of the kill and which takes the
  time master role back; it resumes bumplessly (a warm start from the held actuators, no demand
  step above ``[core].max_restart_step_pct`` from its predecessor's last demand through its
  watch window, no bump counted by the core itself); pi_t stays within ±1 % of its setpoint
  from a second before the kill to the end.
- **SIGKILL an actuator node / a DAQ node**: the core goes to degraded_hold and holds its demand
  unchanged, then comes back to normal bumplessly after the supervisor's restart.
- **SIGSTOP a node for 500 ms**, then SIGCONT, through the supervisor's control (which knows a
  suspended node from a dead one): its slots are lost (no frame of it on the bus, its bit
  cleared in every REF.MEMBERSHIP, its runtime's lost_slots counter up), it is not restarted
  (same pid), and its bit is back within 1 s of the SIGCONT.
- **SIGKILL the dcs broker**: every client reconnects (each node's bus_reconnects), REF frames
  and the full membership are back within 1 s of the broker's return, no node process restarts,
  the new broker runs at the brokers' real-time priority, and a ``rig record`` running through
  it marks the gap in its .log.
- **A babbling idiot** (``rig fault inject babble act_a125`` at the catalogue's full rate with
  the lowest identifier above the scheduled ones, so it outranks every event message of the
  arbitrating window and floods the bus): the time master's REF still opens (nearly) every cycle
  on time, and the wait from each runtime's send to the slot's start on the bus (the nodes' raw
  samples, ``$RIG_RUNTIME_DUMP``) grows by less than one frame's time: the schedule wins
  arbitration. That every other node's slots also still arrive (as often as without the
  babbler) and inside their windows, with the slot offset error p99 within the benchmark's
  goal (300 us) plus one babble frame (the one on the wire when a slot comes), is the second
  test. The babbler sends a burst per millisecond and, when its transmit queue is full, refills
  it 16 frame times later (it floods the bus, not the CPU the nodes share). Its precondition:
  without the babbler the frames are inside their windows (all
  but STALL_FRACTION, sporadic stalls of a loaded machine).

The machine these run on may be loaded by other work: the bounds the issue states (2 cycles,
2 s, 1 s, ±1 %) are asserted as stated; the rest are generous sanity bounds, and the measured
figures are printed (``pytest -s``) for the report.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

from rig.processes import broker_priority
from rig.schedule import worst_frame_s

from _rig import (
    Rig,
    bus_delays_us,
    bus_seen,
    demand_steps_pct,
    design_values,
    mode_code,
    pct,
    rig_cli,
    slot_offsets,
)

pytestmark = [pytest.mark.system, pytest.mark.slow, pytest.mark.timeout(600)]

#: An actuator that holds stays this close to its last demand once its servo has settled on
#: it (HOLD_SETTLE_S after the last demand), % of its design value.
HOLD_BOUND_PCT = 0.3
HOLD_SETTLE_S = 0.3
#: pi_t stays within this of its setpoint, % (issue 9).
PI_T_BAND_PCT = 1.0
#: The core is restarted and sends CORE_DEMAND again within this, s (issue 9).
CORE_RESTART_S = 2.0
#: After a broker's return, REF and the full membership are back within this, s (issue 9).
BROKER_RESUME_S = 1.0
#: A stopped node's membership bit is set again within this after SIGCONT, s.
STOP_RECOVER_S = 1.0
#: Sanity bounds where the machine's load decides (generous; the figures are reported).
#: The core holds within its own timeout (act_hold_ms or sensor_timeout_ms) plus this, s.
DEGRADE_MARGIN_S = 0.25
NODE_BACK_WITHIN_S = 15.0
#: Exclusive frames a loaded machine pushes out of their windows with no fault at all (a stall
#: of every real-time process at once: the kernel's RT throttling, other rigs on the machine),
#: as a fraction of the frames checked; a babbler that broke the schedule would move most.
STALL_FRACTION = 0.01


def report(what: str, **figures) -> None:
    print(f"\n[fault-survival] {what}: " + ", ".join(f"{k}={v}" for k, v in figures.items()))


def _core_normal_after(rig: Rig, cap, t: float) -> bool:
    """A CORE_DEMAND in normal mode after ``t`` (MODE: bits 12..15, the high nibble of byte 1)."""
    normal = mode_code(rig.cfg, "CORE_DEMAND", "normal")
    return bus_seen(cap, rig.frame_id("CORE_DEMAND"), t, lambda d: (d[1] >> 4) == normal)


def _core_status(rig: Rig) -> dict:
    m = rig.metrics("core") or {}
    return m.get("status") or {}


# --------------------------------------------------------------------------- the core
def test_core_sigkill_backup_master_hold_restart_bumpless(tmp_path):
    with Rig(tmp_path) as rig:
        cfg = rig.cfg
        design = design_values(cfg)
        cap = rig.capture("dcs")
        r = rig_cli("cmd", "setpoint", "--pi-t", "+1.85%", "--nh", "0%", "--name", rig.name, "--timeout", "3")
        assert r.returncode == 0, r.stdout + r.stderr
        t_cmd = time.time()
        time.sleep(7.0)  # settled within 4 s (Fig. 13); hold it a while
        before = rig.processes()["core"]
        t_kill = time.time()
        rig.control.signal("core", "KILL")
        rig.wait_for(lambda: (p := rig.processes()["core"])["restarts"] == before["restarts"] + 1
                     and p["state"] == "running", 30, "core restarted")
        rig.wait_for(lambda: _core_normal_after(rig, cap, t_kill + 0.05), 30, "CORE_DEMAND in normal mode again")
        time.sleep(cfg.core.restart_watch_s + 1.0)
        after = rig.processes()["core"]
        st = _core_status(rig)
    fr = rig.frames(cap)
    sched = rig.sched
    core_id, backup_id = rig.node_id("core"), rig.node_id(sched.masters[1])

    # the backup master takes over within 2 basic cycles of the core's last REF
    refs = fr.of("REF", t_cmd)
    first_backup = next(x for x in refs if x.t > t_kill and x.signals["MASTER_ID"] == backup_id)
    last_core = [x for x in refs if x.t < first_backup.t and x.signals["MASTER_ID"] == core_id][-1]
    takeover_s = first_backup.t - last_core.t
    assert takeover_s <= 2 * sched.cycle_s, f"backup REF {takeover_s * 1e3:.1f} ms after the core's last REF"
    assert first_backup.signals["GAP"] == 1
    back_master = next((x for x in refs if x.t > first_backup.t and x.signals["MASTER_ID"] == core_id), None)
    assert back_master is not None, "the restarted core never took the time master role back"

    # the supervisor restarted it: new pid, CORE_DEMAND again within 2 s of the kill
    assert after["pid"] != before["pid"] and after["last_exit"]["signal"] == "SIGKILL", after
    init = mode_code(cfg, "CORE_DEMAND", "init")
    dem = fr.of("CORE_DEMAND", t_cmd)
    old = [d for d in dem if d.t <= last_core.t + sched.cycle_s]
    new = [d for d in dem if d.t > first_backup.t]
    assert old and new
    restart_s = new[0].t - t_kill
    new_followed = [d for d in new if d.signals["MODE"] != init]
    assert restart_s <= CORE_RESTART_S, f"first CORE_DEMAND {restart_s:.2f} s after the kill"
    assert new_followed, "the restarted core never left init"
    resume_s = new_followed[0].t - t_kill

    # the actuators held while no demand came: demand_lost_hold, never the safe position, and
    # the positions stayed where they were (a momentary lvdt_fault is a loaded machine's late
    # LVDT samples: the node then drives its learned null current, the piston stays put)
    safe = mode_code(cfg, "ACT_WF_STATUS", "safe_position")
    lost_hold = mode_code(cfg, "ACT_WF_STATUS", "demand_lost_hold")
    names = {v: k for k, v in ((n, mode_code(cfg, "ACT_WF_STATUS", n)) for n in
                               ("ok", "tracking_error", "lock_in_place", "hard_over", "lvdt_fault", "demand_lost_hold",
                                "safe_position", "init"))}
    drift, seen = {}, {}
    for a in ("wf", "a8", "a125"):
        msgs = fr.of(f"ACT_{a.upper()}_STATUS", t_cmd)
        pos0 = [s for s in msgs if s.t <= old[-1].t][-1].signals["POSITION"]
        # (from one basic cycle after the last demand: a status sent within a cycle of it may
        # still show the demand before it, the actuator's step having come first)
        gap = [s for s in msgs if old[-1].t + sched.cycle_s < s.t <= new_followed[0].t]
        assert gap, a
        seen[a] = sorted({names.get(s.signals["HEALTH"], "?") for s in gap})
        assert not any(s.signals["HEALTH"] == safe for s in gap), f"{a} went to its safe position"
        assert any(s.signals["HEALTH"] == lost_hold for s in gap), f"{a}: never reported demand_lost_hold"
        # the servo keeps following the last demand it had, and nothing else: the piston goes
        # from where it was (the loop's tracking error) to that demand and stays on it
        held = {s.signals["DEMAND"] for s in gap}
        assert len(held) == 1, f"{a}: the demand it follows changed while no CORE_DEMAND came: {sorted(held)}"
        target = held.pop()
        b = HOLD_BOUND_PCT / 100.0 * design[a]
        lo, hi = min(pos0, target) - b, max(pos0, target) + b
        assert all(lo <= s.signals["POSITION"] <= hi for s in gap), f"{a} left [{lo:g}, {hi:g}] while holding"
        settled = [s for s in gap if s.t > old[-1].t + HOLD_SETTLE_S]
        drift[a] = max((abs(s.signals["POSITION"] - target) / design[a] * 100.0 for s in settled), default=0.0)
        assert drift[a] <= HOLD_BOUND_PCT, f"{a} {drift[a]:.3f} % of design off its held demand"

    # bumpless: from the dead core's last demand through the new one's watch window
    span = [old[-1]] + [d for d in new_followed if d.t <= new_followed[0].t + cfg.core.restart_watch_s]
    steps = demand_steps_pct(span, design)
    normal_steps = demand_steps_pct([d for d in old if d.t > old[-1].t - 2.0], design)
    bound = cfg.core.max_restart_step_pct
    assert max(steps) <= bound, f"demand step {max(steps):.3f} % > [core].max_restart_step_pct = {bound:g} %"
    assert st.get("warm_starts") == 1 and st.get("bumps") == 0, {k: st.get(k) for k in ("warm_starts", "bumps", "starts")}

    # pi_t within ±1 % of its setpoint from a second before the kill to the end
    target = design["pi_t"] * 1.0185
    pis = [x.signals["PI_T"] for x in fr.of("DAQ_GASPATH", t_kill - 1.0) if x.signals["PI_T_VALID"]]
    dev = max(abs(p / target - 1.0) * 100.0 for p in pis)
    assert len(pis) > 300 and dev <= PI_T_BAND_PCT, f"pi_t {dev:.3f} % off its setpoint"
    report("core SIGKILL", takeover_ms=round(takeover_s * 1e3, 2), first_demand_s=round(restart_s, 3),
           first_normal_demand_s=round(resume_s, 3), master_back_s=round(back_master.t - t_kill, 3),
           max_restart_step_pct=round(max(steps), 4), normal_step_p99_pct=round(pct(normal_steps, 99), 4),
           hold_drift_pct={a: round(v, 4) for a, v in drift.items()}, hold_health=seen, pi_t_max_dev_pct=round(dev, 3),
           max_ref_gap_while_down_ms=round(1e3 * max(b.t - a.t for a, b in zip(refs, refs[1:])
                                                     if last_core.t <= a.t and b.t <= back_master.t), 1),
           core_setpoint_after=st.get("setpoints"), rig_up_s=round(rig.up_s, 1))


def _mode_runs(cs, t0) -> list[tuple[int, float, float]]:
    """CORE_STATUS MODE as runs: (mode, start, end), seconds from ``t0``."""
    runs: list[list] = []
    for x in cs:
        m = int(x.signals["MODE"])
        if runs and runs[-1][0] == m:
            runs[-1][2] = x.t - t0
        else:
            runs.append([m, x.t - t0, x.t - t0])
    return [(m, round(a, 3), round(b, 3)) for m, a, b in runs][:40]


# --------------------------------------------------------------------------- actuator / DAQ
@pytest.mark.parametrize("node", ["act_a8", "daq2"])
def test_node_sigkill_core_degrades_holds_and_recovers(tmp_path, node):
    with Rig(tmp_path) as rig:
        cfg = rig.cfg
        design = design_values(cfg)
        own = rig.sched.windows_of_node(node)[0].slots[0]  # the node's message on the dcs bus
        cap = rig.capture("dcs")
        time.sleep(2.0)
        before = rig.processes()[node]
        t_kill = time.time()
        rig.control.signal(node, "KILL")
        rig.wait_for(lambda: (p := rig.processes()[node])["restarts"] == before["restarts"] + 1
                     and p["state"] == "running", 30, f"{node} restarted")
        t_run = time.time()
        rig.wait_for(lambda: bus_seen(cap, own.frame_id, t_run), 30, f"{own.name} on the bus again")
        rig.wait_for(lambda: _core_normal_after(rig, cap, t_run), 30, "core back in normal mode")
        time.sleep(cfg.core.restart_watch_s + 0.5)
        after = rig.processes()[node]
        st = _core_status(rig)
    fr = rig.frames(cap)
    assert after["pid"] != before["pid"] and after["last_exit"]["signal"] == "SIGKILL", after
    # the node's outage on the bus: its last frame before the kill and its first after the restart
    msgs = fr.of(own.name, t_kill - 1.0)
    t_last, t_back = next((a.t, b.t) for a, b in zip(msgs, msgs[1:]) if b.t > t_kill and b.t - a.t > 0.3)
    hold, normal = mode_code(cfg, "CORE_STATUS", "degraded_hold"), mode_code(cfg, "CORE_STATUS", "normal")
    cs = fr.of("CORE_STATUS", t_last - 1.0)
    timeline = _mode_runs(cs, t_last)
    cs = [x for x in cs if x.t >= t_last]
    timeout_s = (cfg.core.act_hold_ms if node.startswith("act_") else cfg.core.sensor_timeout_ms) / 1000.0
    # The core cannot know before timeout_s that the node is away (a hold before it, from a sensor
    # dropout say, may end again); from timeout_s + margin after its last frame until it is back,
    # degraded_hold all the time, the demand held unchanged.
    t_must = t_last + timeout_s + DEGRADE_MARGIN_S
    away = [x for x in cs if t_must <= x.t <= t_back]
    assert away and all(x.signals["MODE"] == hold for x in away), \
        f"MODE while {node} was away (t from its last frame, s; back at {t_back - t_last:.3f}): {timeline}"
    # the hold in force then began within timeout_s + margin of the node's silence
    pre = [x for x in cs if x.t < t_must]
    t_deg = away[0].t
    for x in reversed(pre):
        if x.signals["MODE"] != hold:
            break
        t_deg = x.t
    degrade_s = t_deg - t_last
    assert degrade_s <= timeout_s + DEGRADE_MARGIN_S, f"degraded_hold {degrade_s:.3f} s after the node fell silent: {timeline}"
    dem = fr.of("CORE_DEMAND", t_last)
    held = [d for d in dem if t_deg <= d.t <= t_back]
    assert len(held) >= 5
    values = {tuple(d.signals[f"{a.upper()}_DEMAND"] for a in ("wf", "a8", "a125")) for d in held}
    assert len(values) == 1, f"the demand moved while held: {sorted(values)[:4]}"
    # normal again after the restart, bumplessly from the held demand
    t_norm = next((x.t for x in cs if x.t > t_back and x.signals["MODE"] == normal), None)
    assert t_norm is not None, "the core never left degraded_hold"
    recover_s = t_norm - t_kill
    assert recover_s <= NODE_BACK_WITHIN_S, f"normal again {recover_s:.2f} s after the kill"
    span = [held[-1]] + [d for d in dem if t_norm <= d.t <= t_norm + cfg.core.restart_watch_s]
    steps = demand_steps_pct(span, design)
    assert max(steps) <= cfg.core.max_restart_step_pct, f"demand step {max(steps):.3f} % at the return"
    assert st.get("bumps") == 0, st.get("bumps")
    # pi_t while the core held (reported: with a dead actuator the engine is open loop)
    pis = [x.signals["PI_T"] for x in fr.of("DAQ_GASPATH", t_kill) if x.signals["PI_T_VALID"]]
    report(f"{node} SIGKILL", degraded_after_silent_s=round(degrade_s, 3), node_back_s=round(t_back - t_kill, 3),
           normal_after_kill_s=round(recover_s, 3), normal_after_node_back_s=round(t_norm - t_back, 3),
           held_frames=len(held), max_return_step_pct=round(max(steps), 4),
           pi_t_max_dev_pct=round(max(abs(p / design["pi_t"] - 1) * 100 for p in pis), 3) if pis else None,
           rig_up_s=round(rig.up_s, 1))


# --------------------------------------------------------------------------- SIGSTOP
def test_sigstop_500ms_slots_lost_membership_shows_it_and_recovers(tmp_path):
    node, stop_s = "act_wf", 0.5
    with Rig(tmp_path) as rig:
        cycle = rig.sched.cycle_s
        bit = 1 << rig.node_id(node)
        own = rig.sched.windows_of_node(node)[0].slots[0]
        cap = rig.capture("dcs")
        time.sleep(2.0)
        before = rig.processes()[node]
        m0 = rig.metrics(node) or {}
        # through the supervisor's control, which knows a stopped node from a dead one
        ctl = rig.control
        ctl.signal(node, "STOP")
        t_stopped = time.time()  # the SIGSTOP has been sent
        time.sleep(stop_s)
        t_cont = time.time()  # SIGCONT goes out after this
        ctl.signal(node, "CONT")
        time.sleep(2.5)
        after = rig.processes()[node]
        m1 = rig.metrics(node) or {}
    fr = rig.frames(cap)
    # not a crash: same process, no restart
    assert after["pid"] == before["pid"] and after["restarts"] == before["restarts"], (before, after)
    assert after["state"] == "running" and not after["suspended"], after
    # its slots are lost: not one frame of it while it was stopped, and the master's REF says so
    # (the bit is for the previous cycle: from the second cycle of the stop on)
    stopped = [x for x in fr.of("REF", t_stopped + 2 * cycle, t_cont)]
    assert len(stopped) >= 0.5 * (t_cont - t_stopped) / cycle, f"only {len(stopped)} REFs during the stop"
    assert all(not x.signals["MEMBERSHIP"] & bit for x in stopped), "membership bit set while the node was stopped"
    sent = fr.of(own.name, t_stopped + cycle, t_cont)
    assert sent == [], f"{len(sent)} {own.name} frames while the node was stopped"
    # and it recovers: its bit is set again within a second of the SIGCONT, and stays
    later = fr.of("REF", t_cont)
    back = next((x for x in later if x.signals["MEMBERSHIP"] & bit), None)
    assert back is not None, "membership bit never set again"
    recover_s = back.t - t_cont
    assert recover_s <= STOP_RECOVER_S, f"membership back {recover_s:.3f} s after SIGCONT"
    rest = [x for x in later if x.t > back.t]
    assert sum(1 for x in rest if x.signals["MEMBERSHIP"] & bit) >= 0.9 * len(rest)
    lost = (m1.get("lost_slots") or 0) - (m0.get("lost_slots") or 0)
    # the node's runtime counts the triggers it slept through as lost, not sent late
    assert lost >= 0.8 * stop_s / cycle, f"lost_slots rose by {lost} over a {stop_s:g} s stop"
    cleared = sum(1 for x in fr.of("REF", t_stopped, back.t) if not x.signals["MEMBERSHIP"] & bit)
    report(f"{node} SIGSTOP {stop_s:g} s", refs_cleared=cleared, back_after_cont_s=round(recover_s, 3),
           lost_slots_delta=lost, rig_up_s=round(rig.up_s, 1))


# --------------------------------------------------------------------------- broker
def test_broker_sigkill_clients_reconnect_rig_resumes_recording_marks_gap(tmp_path):
    with Rig(tmp_path) as rig:
        cap = rig.capture("dcs")
        log_path = tmp_path / "through-broker-kill.log"
        rec = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "record", str(log_path), "dcs",
                                "--name", rig.name, "-q", "--events-inline"],  # the gap stamp in the .log
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            # recording (its start stamp and frames flushed to the file) before the fault
            rig.wait_for(lambda: log_path.exists() and " rig recording " in log_path.read_text()
                         and log_path.read_text().count("\n") > 500, 60, "rig record writing frames")
            time.sleep(1.0)
            before = rig.processes()
            bpid = before["bus-dcs"]["pid"]
            t_kill = time.time()
            os.kill(bpid, signal.SIGKILL)
            rig.wait_for(lambda: cap.gaps, 15, "the capture's reconnection")
            time.sleep(3.0)
            after = rig.processes()
            new = after["bus-dcs"]["pid"]
            sched = (os.sched_getscheduler(new), os.sched_getparam(new).sched_priority)
            prio = broker_priority(rig.cfg, "dcs")  # the bus's own, as the supervisor gives it
            metrics = {n: rig.metrics(n) or {} for n in rig.cfg.nodes if "dcs" in rig.cfg.nodes[n].buses}
        finally:
            rec.send_signal(signal.SIGINT)
            try:
                out, err = rec.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                rec.kill()
                out, err = rec.communicate()
    assert rec.returncode in (0, 130) and "Traceback" not in err, err  # stopped by Ctrl-C, cleanly
    fr = rig.frames(cap)
    t_lost, t_back = cap.gaps[0]
    refs = fr.of("REF", t_back)
    assert refs, "no REF after the broker's return"
    first_ref_s = refs[0].t - t_back
    full = rig.full_membership()
    first_full = next((x for x in refs if x.signals["MEMBERSHIP"] & full == full), None)
    assert first_full is not None, "never full membership again"
    full_s = first_full.t - t_back
    assert first_ref_s <= BROKER_RESUME_S, f"first REF {first_ref_s:.3f} s after the broker's return"
    assert full_s <= BROKER_RESUME_S, f"full membership {full_s:.3f} s after the broker's return"
    # no process crash: no node restarted; the broker was replaced
    for n in rig.cfg.nodes:
        assert (after[n]["pid"], after[n]["restarts"]) == (before[n]["pid"], before[n]["restarts"]), (n, after[n])
    assert after["bus-dcs"]["state"] == "running" and after["bus-dcs"]["pid"] != bpid, after["bus-dcs"]
    if prio:  # whoever started the new broker, it serves at the brokers' real-time priority
        assert sched == (os.SCHED_FIFO, prio), (sched, after["bus-dcs"].get("reason"))
    # every client of the bus reconnected
    for n, m in metrics.items():
        assert (m.get("bus_reconnects") or 0) >= 1, (n, m.get("bus_reconnects"))
    # the recording marks the gap
    text = log_path.read_text()
    gaps = [ln for ln in text.splitlines() if ln.startswith("#") and " rig gap " in ln]
    assert gaps, "no gap stamped in the recording"
    assert "bus=dcs" in gaps[0]
    t_gap = float(gaps[0].split("(", 1)[1].split(")", 1)[0])
    assert t_kill - 0.5 <= t_gap <= t_back + 1.0, (t_gap - t_kill, gaps[0])
    # and it went on recording after the gap: REF frames (id 010) stamped after it
    assert any(ln.startswith("(") and " dcs 010#" in ln and float(ln[1:ln.index(")")]) > t_back
               for ln in text.splitlines()[-200:]), "nothing recorded after the gap"
    report("dcs broker SIGKILL", broker_back_s=round(t_back - t_kill, 3), first_ref_after_back_s=round(first_ref_s, 3),
           full_membership_after_back_s=round(full_s, 3), kill_to_first_ref_s=round(refs[0].t - t_kill, 3),
           broker=f"{bpid}->{after['bus-dcs']['pid']} (restarts {after['bus-dcs']['restarts']})",
           gap_line=gaps[0][:120], rig_up_s=round(rig.up_s, 1))


# --------------------------------------------------------------------------- babbling idiot
BABBLER = "act_a125"
def _babble_run(tmp_path, monkeypatch, babble_s: float = 4.0, base_s: float = 3.0) -> dict:
    """The shipped rig, ``base_s`` quiet, then BABBLER babbling at the catalogue's full rate for
    ``babble_s`` with the lowest identifier above the scheduled ones; the measures of both.
    The nodes write their raw timing samples when they stop (``$RIG_RUNTIME_DUMP``, as for the
    benchmark), so each slot's send time can be set against its start on the bus."""
    dump_dir = tmp_path / "samples"
    dump_dir.mkdir()
    monkeypatch.setenv("RIG_RUNTIME_DUMP", str(dump_dir))
    with Rig(tmp_path) as rig:
        cfg, sched = rig.cfg, rig.sched
        from rig.faults import catalogue_for_config

        spec = catalogue_for_config(cfg).fault("babble")
        rate = max(p.hi for p in spec.params if p.name == "value")  # the catalogue's full rate
        scheduled_ids = [s.frame_id for w in sched.windows for s in w.slots]
        babble_id = max(scheduled_ids) + 1  # outranks every event message, not the schedule
        cap = rig.capture("dcs")
        time.sleep(base_s)
        m0 = {n: rig.metrics(n) or {} for n in sched.owners()}
        t_b = time.time()
        r = rig_cli("fault", "inject", "babble", BABBLER, f"{rate:g}", "--value2", str(babble_id),
                    "--for", f"{babble_s:g}", "--name", rig.name)
        assert r.returncode == 0, r.stdout + r.stderr
        time.sleep(babble_s + 1.0)
        m = {n: rig.metrics(n) or {} for n in sched.owners()}
    fr = rig.frames(cap)
    n_babble = fr.other.get(babble_id, 0)
    assert n_babble > 0, "no babble frame on the bus"
    b0, b1 = fr.first_other[babble_id], fr.last_other[babble_id]
    # the flood: the babbler's frames alone keep the bus busy most of the time
    share = fr.other_busy_s[babble_id] / max(b1 - b0, 1e-9)
    assert share >= 0.5, f"babble occupies only {share:.0%} of the bus"
    base = slot_offsets(fr, sched, t_b - base_s + 0.5, t_b, exclude=(BABBLER,))
    during = slot_offsets(fr, sched, b0 + 0.05, b1 - 0.05, exclude=(BABBLER,))
    own = slot_offsets(fr, sched, b0 + 0.05, b1 - 0.05)
    n_cycles = (b1 - b0 - 0.1) / sched.cycle_s
    delays = {}
    for o in sched.owners():
        if o == BABBLER:
            continue
        try:
            dump = json.loads((dump_dir / f"{o}.samples.json").read_text())
        except (OSError, ValueError):
            dump = None
        delays[o] = (bus_delays_us(fr, sched, dump, o, t_b - base_s + 0.5, t_b),
                     bus_delays_us(fr, sched, dump, o, b0 + 0.05, b1 - 0.05))
    def delta(n: str, key: str):
        a, b = (m0[n].get("counts") or {}).get(key), (m[n].get("counts") or {}).get(key)
        return None if a is None or b is None else b - a

    delivered = {o: (round(len(base.offset_err_us.get(o, [])) / max(base.cycles, 1), 3),
                     round(len(v) / max(during.cycles, 1), 3)) for o, v in during.offset_err_us.items()}
    figures = dict(node=BABBLER, rate_hz=rate, can_id=hex(babble_id), babble_frames=n_babble,
                   babble_bus_share=f"{share:.0%}", cycles_checked=during.cycles, cycles_disturbed=during.disturbed,
                   frames_checked=during.frames, outside=len(during.outside), baseline_outside=len(base.outside),
                   baseline_frames=base.frames,
                   offset_err_p50_us=round(pct(during.all_errors(), 50), 1),
                   offset_err_p99_us=round(pct(during.all_errors(), 99), 1),
                   offset_err_max_us=round(max(during.all_errors(), default=math.nan), 1),
                   baseline_p50_us=round(pct(base.all_errors(), 50), 1),
                   baseline_p99_us=round(pct(base.all_errors(), 99), 1),
                   per_owner_p50_us={o: (round(pct(base.offset_err_us.get(o, []), 50), 1), round(pct(v, 50), 1))
                                     for o, v in during.offset_err_us.items()},
                   bus_delay_us={o: {"base": (round(pct(d0, 50)), round(pct(d0, 99))),
                                     "babble": (round(pct(d1, 50)), round(pct(d1, 99)), round(max(d1, default=math.nan)))}
                                 for o, (d0, d1) in delays.items()},
                   slots_delivered_base_babble=delivered,
                   lost_empty_slots={n: (delta(n, "lost_slots"), delta(n, "empty_slots")) for n in m},
                   babbler_own_frames=len(own.offset_err_us.get(BABBLER, [])),
                   runtime_slot_p99_us={n: (m[n].get("slot_offset_us") or {}).get("p99") for n in m},
                   babbler_counts=(m[BABBLER].get("counts") or {}).get("babble_frames"), rig_up_s=round(rig.up_s, 1))
    return dict(sched=sched, base=base, during=during, n_cycles=n_cycles, figures=figures, delays=delays,
                delivered=delivered)


def test_babbling_idiot_loses_arbitration_to_every_exclusive_frame(tmp_path, monkeypatch):
    run = _babble_run(tmp_path, monkeypatch)
    sched, base, during, f = run["sched"], run["base"], run["during"], run["figures"]
    report("babbling idiot (arbitration)", **f)
    # the time master's REF wins against the babbler: (nearly) every cycle opens on time; a REF
    # much later than one babble frame means the machine held the master back (left out)
    assert during.cycles >= 0.5 * run["n_cycles"], (f"only {during.cycles} of ~{run['n_cycles']:.0f} cycles had "
                                                    f"their REF on time (baseline: {base.cycles} kept, "
                                                    f"{base.disturbed} disturbed)")
    # and, from its runtime's send to its start on the bus, waits for one babble frame at most
    # (the one on the wire when it came; on average half of it): the typical wait of each
    # node's slots grows by less than one frame's time. (Were the babbler's frames to win, or
    # the bus to serve them in arrival order, a slot would wait for the babbler's whole queue.)
    one_frame_us = worst_frame_s(8, False, sched.bitrate) * 1e6
    for o, (d0, d1) in run["delays"].items():
        assert len(d0) >= 50 and len(d1) >= 50, (o, len(d0), len(d1))
        shift = pct(d1, 50) - pct(d0, 50)
        assert shift <= one_frame_us, (f"{o}: the babble delays its slots on the bus by {shift:.0f} us (p50), "
                                       f"one frame is {one_frame_us:.0f} us")


def test_babbling_idiot_exclusive_frames_stay_in_their_windows(tmp_path, monkeypatch):
    run = _babble_run(tmp_path, monkeypatch)
    sched, base, during, f = run["sched"], run["base"], run["during"], run["figures"]
    report("babbling idiot (windows)", **f)
    # precondition: without the babbler the machine keeps the schedule (else it is the machine
    # that is judged, not the rig: said so in the message)
    assert len(base.outside) <= STALL_FRACTION * base.frames, (
        f"without any fault, {len(base.outside)} of {base.frames} exclusive frames were outside their windows "
        f"(machine too loaded to judge a babbler): {base.outside[:5]}")
    assert during.cycles >= 0.5 * run["n_cycles"]
    # every other node still gets its slot onto the bus, as often as without the babbler
    for o, (d0, d1) in run["delivered"].items():
        assert d1 >= min(0.95, d0 - STALL_FRACTION), f"{o}: its slot on the bus in {d1:.0%} of the cycles ({d0:.0%} without the babbler)"
    assert len(during.outside) <= STALL_FRACTION * during.frames, (
        f"{len(during.outside)} of {during.frames} frames outside their windows during the babble: "
        f"{during.outside[:5]} (baseline: {len(base.outside)} of {base.frames})")
    # a frame of the schedule wins arbitration against the babbler: it waits for one babble
    # frame at most, on top of the benchmark's goal for the slot offset itself
    from rig.bench import GOAL_SLOT_P99_US

    bound = GOAL_SLOT_P99_US + worst_frame_s(8, False, sched.bitrate) * 1e6
    p99 = pct(during.all_errors(), 99)
    assert p99 <= bound, f"slot offset error p99 {p99:.0f} us during the babble > {bound:.0f} us"
