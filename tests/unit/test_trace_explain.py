"""rig trace --explain's rule on small kernel traces: each cause, and the cases that must not pass
for another (a busy node is not the plant's fault; a FIFO 99 kernel thread is not the host).

Every trace is two CPUs; daq1's main thread is pid 1001 (SCHED_FIFO 20: kernel prio 79), its
clock is the trace's + 1000 s, and its slot DAQ_SPOOL has its Tx trigger at 100.001000 with a
520 us Tx enable window, so the window is [100.001000, 100.001520] on the trace's clock.
"""

from __future__ import annotations

import json

import pytest

from rig.trace.explain import blame, explain, render
from rig.trace.parse import parse_text
from rig.trace.timeline import NodeInfo, Recording, Task, Timeline

TASKS = {
    1001: Task("daq1", "rig", "daq1"),
    1005: Task("daq1:child", "rig", "daq1"),
    1002: Task("plant", "rig", "plant"),
    1003: Task("bus-harness", "rig", "bus-harness"),
    1004: Task("core", "rig", "core"),
    950: Task("rig-trace probe cpu0", "tracer", "rig-trace"),
}

START = "       rig-trace-900   [000] ...1.   100.000000: tracing_mark_write: rig trace ev=start\n"
STOP = "       rig-trace-900   [000] ...1.   100.004000: tracing_mark_write: rig trace ev=stop\n"
LOST = ("         python3-1001  [000] ...1.   100.002600: tracing_mark_write: rig node=daq1 ev=lost "
        "now=1100.002600 win=DAQ_SPOOL cc=2 planned=1100.001000 late_us=1600 enable_us=520\n")

#: daq1 runs, the plant preempts it for 2 ms (daq1 waits), cpu1 has the harness broker, then core.
PREEMPTED = START + """\
          <idle>-0     [000] d..2.   100.000100: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
          <idle>-0     [001] d..2.   100.000150: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1003 next_prio=69
         python3-1001  [000] dN.4.   100.000500: sched_wakeup: comm={comm} pid={pid} prio={prio} target_cpu=000
         python3-1001  [000] d..2.   100.000505: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=R+ ==> next_comm={comm} next_pid={pid} next_prio={prio}
         python3-1003  [001] d..2.   100.001400: sched_switch: prev_comm=python3 prev_pid=1003 prev_prio=69 prev_state=S ==> next_comm=python3 next_pid=1004 next_prio=74
    {comm:>12}-{pid:<5} [000] d..2.   100.002500: sched_switch: prev_comm={comm} prev_pid={pid} prev_prio={prio} prev_state=S ==> next_comm=python3 next_pid=1001 next_prio=79
""" + LOST + """\
         python3-1004  [001] d..2.   100.002800: sched_switch: prev_comm=python3 prev_pid=1004 prev_prio=74 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
         python3-1001  [000] d..2.   100.002900: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
""" + STOP

#: daq1 sleeps from 100.000300 to 100.002400 (its timer was set late): both CPUs idle.
SLEPT = START + """\
          <idle>-0     [000] d..2.   100.000100: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
         python3-1001  [000] d..2.   100.000300: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
          <idle>-0     [001] d..2.   100.000350: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1003 next_prio=69
         python3-1003  [001] d..2.   100.000360: sched_switch: prev_comm=python3 prev_pid=1003 prev_prio=69 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
          <idle>-0     [000] dNh4.   100.002400: sched_wakeup: comm=python3 pid=1001 prio=79 target_cpu=000
          <idle>-0     [000] d..2.   100.002410: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
""" + LOST + STOP

#: daq1 runs from 100.000100 to 100.002900 (busy with its own work); cpu1 has the broker.
BUSY = START + """\
          <idle>-0     [000] d..2.   100.000100: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
          <idle>-0     [001] d..2.   100.000150: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1003 next_prio=69
{probe}""" + LOST + """\
         python3-1001  [000] d..2.   100.002900: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
         python3-1003  [001] d..2.   100.003000: sched_switch: prev_comm=python3 prev_pid=1003 prev_prio=69 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
""" + STOP

#: The host probe on cpu0 wakes 450 us late at 100.001450 (nothing above it ran): the host had cpu0.
PROBE = """\
         python3-1001  [000] dNh4.   100.001440: sched_wakeup: comm=python3 pid=950 prio=0 target_cpu=000
         python3-1001  [000] d..2.   100.001450: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=R+ ==> next_comm=python3 next_pid=950 next_prio=0
         python3-950   [000] ...1.   100.001455: tracing_mark_write: rig probe cpu=0 planned=100.001000 late_us=450
         python3-950   [000] d..2.   100.001460: sched_switch: prev_comm=python3 prev_pid=950 prev_prio=0 prev_state=S ==> next_comm=python3 next_pid=1001 next_prio=79
"""

#: The same late probe, but migration/0 (a guest thread at FIFO 99 too) held cpu0 then.
PROBE_BEHIND_MIGRATION = """\
         python3-1001  [000] dNh4.   100.000990: sched_wakeup: comm=migration/0 pid=23 prio=0 target_cpu=000
         python3-1001  [000] d..2.   100.001000: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=R+ ==> next_comm=migration/0 next_pid=23 next_prio=0
     migration/0-23    [000] d..2.   100.001450: sched_switch: prev_comm=migration/0 prev_pid=23 prev_prio=0 prev_state=S ==> next_comm=python3 next_pid=950 next_prio=0
         python3-950   [000] ...1.   100.001455: tracing_mark_write: rig probe cpu=0 planned=100.001000 late_us=450
         python3-950   [000] d..2.   100.001460: sched_switch: prev_comm=python3 prev_pid=950 prev_prio=0 prev_state=S ==> next_comm=python3 next_pid=1001 next_prio=79
"""


def timeline(text: str, cpus=(0, 1), pid: int = 1001, rt_throttling: bool | None = None) -> Timeline:
    rec = Recording("t", 0.004, (0, 1), parse_text(text), TASKS, {"daq1": NodeInfo("daq1", pid, tuple(cpus))},
                    rt_throttling=rt_throttling)
    return Timeline(rec)


def one_lost(text: str, **kw):
    ex = explain(timeline(text, **kw))
    assert len(ex.lost) == 1, ex.lost
    return ex.lost[0]


def test_a_slot_lost_while_the_plant_held_the_node_s_cpu_is_rig_plant():
    f = one_lost(PREEMPTED.format(comm="python3", pid=1002, prio=74))
    assert (f.cause, f.culprit) == ("rig", "plant")
    assert f.window == "DAQ_SPOOL" and f.cycle == 2 and f.late_us == 1600 and f.enable_us == 520
    assert f.t == pytest.approx(0.001)
    assert f.state_us == pytest.approx({"waiting": 520.0})
    # both CPUs share the waiting time: the plant 520/2, the broker 400/2, core 120/2
    assert f.blame_us == pytest.approx({"rig:plant": 260.0, "rig:bus-harness": 200.0, "rig:core": 60.0})
    occ = {(o.cpu, o.name): o.us for o in f.occupants}
    assert occ == pytest.approx({(0, "plant"): 520.0, (1, "bus-harness"): 400.0, (1, "core"): 120.0})
    # in the millisecond before the window daq1 waited from 100.000505 on, both CPUs busy
    assert f.before_us == pytest.approx({"rig:plant": 247.5, "rig:bus-harness": 247.5})
    assert f.in_step_us == 0.0


def test_a_process_outside_the_rig_is_other_and_named_by_its_comm():
    f = one_lost(PREEMPTED.format(comm="burn", pid=2000, prio=49))
    assert (f.cause, f.culprit) == ("other", "burn")
    assert any(o.name == "burn" and o.pid == 2000 and o.us == pytest.approx(520) for o in f.occupants)


def test_the_node_s_own_child_holding_the_cpu_is_self():
    f = one_lost(PREEMPTED.format(comm="python3", pid=1005, prio=120))
    assert (f.cause, f.culprit) == ("self", "daq1")
    assert f.blame_us == pytest.approx({"self:daq1": 260.0, "rig:bus-harness": 200.0, "rig:core": 60.0})


def test_a_node_waiting_while_one_of_its_cpus_was_idle_is_self():
    # the broker leaves cpu1 at 100.001200: from then on a CPU sat idle for daq1
    text = PREEMPTED.format(comm="python3", pid=1002, prio=74).replace(
        "100.001400: sched_switch: prev_comm=python3 prev_pid=1003 prev_prio=69 prev_state=S ==> next_comm=python3 "
        "next_pid=1004 next_prio=74",
        "100.001200: sched_switch: prev_comm=python3 prev_pid=1003 prev_prio=69 prev_state=S ==> next_comm=swapper/1 "
        "next_pid=0 next_prio=120").replace(
        "         python3-1004  [001] d..2.   100.002800: sched_switch: prev_comm=python3 prev_pid=1004 prev_prio=74 "
        "prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120\n", "")
    f = one_lost(text)
    assert (f.cause, f.culprit) == ("self", "daq1")
    assert f.blame_us == pytest.approx({"self:daq1": 320.0, "rig:plant": 100.0, "rig:bus-harness": 100.0})


def test_a_node_that_slept_through_its_window_while_the_cpus_were_idle_is_self():
    f = one_lost(SLEPT)
    assert (f.cause, f.culprit) == ("self", "daq1")
    assert f.state_us == pytest.approx({"sleeping": 520.0})
    assert {o.name for o in f.occupants} == {"idle"}


#: The host probe on the idle cpu0 wakes 450 us late at 100.001450, inside daq1's window.
IDLE_PROBE = """\
          <idle>-0     [000] dNh4.   100.001440: sched_wakeup: comm=python3 pid=950 prio=0 target_cpu=000
          <idle>-0     [000] d..2.   100.001450: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=950 next_prio=0
         python3-950   [000] ...1.   100.001455: tracing_mark_write: rig probe cpu=0 planned=100.001000 late_us=450
         python3-950   [000] d..2.   100.001460: sched_switch: prev_comm=python3 prev_pid=950 prev_prio=0 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
"""
SLEPT_THROUGH_STALL = SLEPT.replace("          <idle>-0     [000] dNh4.   100.002400", IDLE_PROBE + "          <idle>-0     [000] dNh4.   100.002400")


def test_a_node_asleep_through_a_host_stall_is_the_host_s():
    # its timer may have been due in the stall: the machine did not serve it
    f = one_lost(SLEPT_THROUGH_STALL)
    assert (f.cause, f.culprit) == ("host", "host")
    assert f.state_us == pytest.approx({"sleeping": 520.0})


def test_a_stopped_node_is_self_even_through_a_host_stall():
    # SIGSTOP: it would not have run whatever the machine did; SIGCONT's wake-up ends the stop
    text = SLEPT_THROUGH_STALL.replace("prev_pid=1001 prev_prio=79 prev_state=S", "prev_pid=1001 prev_prio=79 prev_state=T")
    f = one_lost(text)
    assert (f.cause, f.culprit) == ("self", "daq1")
    assert f.state_us == pytest.approx({"stopped": 520.0})
    assert f.blame_us == pytest.approx({"self:daq1": 520.0})


#: daq1 sleeps, is woken to cpu0 at 100.000200 and left there, runnable, while cpu0 sits idle
#: until 100.002000 (the kernel's RT throttling holds the CPU's real-time tasks back); cpu1 has
#: the plant throughout.
THROTTLED = START + """\
          <idle>-0     [000] d..2.   100.000010: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
          <idle>-0     [001] d..2.   100.000020: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1002 next_prio=74
         python3-1001  [000] d..2.   100.000050: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
          <idle>-0     [000] dNh4.   100.000200: sched_wakeup: comm=python3 pid=1001 prio=79 target_cpu=000
          <idle>-0     [000] d..2.   100.002000: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
""" + LOST + """\
         python3-1001  [000] d..2.   100.002900: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
""" + STOP


def test_a_node_left_runnable_on_an_idle_cpu_with_rt_throttling_on_is_held_back_by_the_kernel():
    f = one_lost(THROTTLED, rt_throttling=True)
    assert (f.cause, f.culprit) == ("kernel", "rt-throttling")
    assert f.state_us == pytest.approx({"waiting": 520.0})
    # until 1 ms after its wake-up (100.001200) it may be a halted vCPU the host was slow to run:
    # no probe proved that, so the idle CPU makes it the node's own
    assert f.blame_us == pytest.approx({"kernel:rt-throttling": 320.0, "self:daq1": 200.0})
    assert "kernel 1 (rt-throttling 1)" in render(explain(timeline(THROTTLED, rt_throttling=True)))
    # with throttling off (the supervisor's default) the kernel is not blamed
    f = one_lost(THROTTLED, rt_throttling=False)
    assert (f.cause, f.culprit) == ("self", "daq1") and "kernel:rt-throttling" not in f.blame_us


def test_a_node_busy_on_its_cpu_is_self_even_with_another_rig_process_on_the_other_cpu():
    step = ("         python3-1001  [000] ...1.   100.002550: tracing_mark_write: rig node=daq1 ev=step "
            "now=1100.002550 start=1100.000200 end=1100.002500 due=1100.000200\n")
    f = one_lost(BUSY.format(probe=step))
    assert (f.cause, f.culprit) == ("self", "daq1")
    assert f.state_us == pytest.approx({"running": 520.0})
    assert f.in_step_us == pytest.approx(520.0) and f.before_us == {}
    assert "-> self: daq1 (running 520; in its step 520)" in render(explain(timeline(BUSY.format(probe=step))))


def test_a_node_restarted_while_recording_is_followed_by_the_pid_that_marked_the_lost_slot():
    # the recording began with daq1 at pid 4242; the process that lost the slot (and marked it) is 1001
    f = one_lost(BUSY.format(probe=""), pid=4242)
    assert (f.cause, f.culprit) == ("self", "daq1")
    assert f.state_us == pytest.approx({"running": 520.0})


def test_a_probe_that_woke_late_with_nothing_above_it_makes_the_host_the_cause():
    tl = timeline(BUSY.format(probe=PROBE))
    assert [(s.cpu, s.host) for s in tl.stalls[0]] == [(0, True)]
    f = explain(tl).lost[0]
    assert (f.cause, f.culprit) == ("host", "host")
    # from the probe's deadline to its wake-up (100.001440): the CPU did not serve its timer
    assert f.blame_us["host:host"] == pytest.approx(440.0)


#: The kernel does not preempt (preempt=none): qemu stays inside a system call on cpu0 from
#: 100.000900 to 100.001450 although daq1 (woken at 100.000950) and the probe (woken on time at
#: 100.001005) outrank it; the probe is 450 us late, but the host served its timer on time.
NOT_PREEMPTED = START + """\
          <idle>-0     [000] d..2.   100.000100: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
         python3-1001  [000] d..2.   100.000900: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=S ==> next_comm=qemu-system-x86 next_pid=3000 next_prio=120
 qemu-system-x86-3000  [000] dNh2.   100.000950: sched_wakeup: comm=python3 pid=1001 prio=79 target_cpu=000
 qemu-system-x86-3000  [000] dNh2.   100.001005: sched_wakeup: comm=python3 pid=950 prio=0 target_cpu=000
 qemu-system-x86-3000  [000] d..2.   100.001450: sched_switch: prev_comm=qemu-system-x86 prev_pid=3000 prev_prio=120 prev_state=R+ ==> next_comm=python3 next_pid=950 next_prio=0
         python3-950   [000] ...1.   100.001455: tracing_mark_write: rig probe cpu=0 planned=100.001000 late_us=450
         python3-950   [000] d..2.   100.001460: sched_switch: prev_comm=python3 prev_pid=950 prev_prio=0 prev_state=S ==> next_comm=python3 next_pid=1001 next_prio=79
""" + LOST + """\
         python3-1001  [000] d..2.   100.002900: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
""" + STOP


def test_a_probe_woken_on_time_that_ran_late_is_the_guest_s_not_the_host_s():
    tl = timeline(NOT_PREEMPTED, cpus=(0,))
    assert [s.host for s in tl.stalls[0]] == [False]
    f = explain(tl).lost[0]
    assert (f.cause, f.culprit) == ("other", "qemu-system-x86")
    assert f.blame_us == pytest.approx({"other:qemu-system-x86": 450.0, "other:rig-trace probe cpu0": 10.0,
                                        "self:daq1": 60.0})


def test_a_probe_that_held_its_cpu_far_longer_than_a_wake_up_takes_was_held_up_by_the_host():
    # the probe (SCHED_FIFO 99) came on cpu0 at 100.000505 on time and stayed 2 ms: its work takes
    # microseconds, so from 200 us after it came on the CPU was the machine's, not the probe's
    tl = timeline(PREEMPTED.format(comm="python3", pid=950, prio=0))
    assert tl.stalls[0] == [] and not tl.host_at(0, 100.000600) and tl.host_at(0, 100.000800)
    f = explain(tl).lost[0]
    assert (f.cause, f.culprit) == ("host", "host")
    assert f.blame_us == pytest.approx({"host:host": 260.0, "rig:bus-harness": 200.0, "rig:core": 60.0})
    # the same stretch held by a process outside the rig is that process's
    f = one_lost(PREEMPTED.format(comm="burn", pid=2000, prio=0))
    assert (f.cause, f.culprit) == ("other", "burn")


def test_a_late_probe_behind_a_guest_fifo_99_thread_is_not_the_host():
    tl = timeline(BUSY.format(probe=PROBE_BEHIND_MIGRATION), cpus=(0,))
    assert [s.host for s in tl.stalls[0]] == [False]
    f = explain(tl).lost[0]
    assert (f.cause, f.culprit) == ("other", "migration/0")


def test_only_the_cpus_the_node_may_run_on_count():
    text = PREEMPTED.format(comm="python3", pid=1002, prio=74)
    reasons, _ = blame(timeline(text, cpus=(1,)), "daq1", 100.001, 100.00152)
    assert reasons == pytest.approx({"rig:bus-harness": 400.0, "rig:core": 120.0})


def test_a_late_step_is_explained_over_due_to_start():
    text = PREEMPTED.format(comm="python3", pid=1002, prio=74).replace(LOST, (
        "         python3-1001  [000] ...1.   100.002510: tracing_mark_write: rig node=daq1 ev=late_step "
        "now=1100.002510 start=1100.002500 due=1100.000600 late_us=1900\n"))
    ex = explain(timeline(text))
    assert not ex.lost and len(ex.late_steps) == 1
    f = ex.late_steps[0]
    assert (f.cause, f.culprit) == ("rig", "plant") and f.late_us == 1900
    assert f.as_json()["span_us"] == pytest.approx(1900.0)


def test_json_and_text_forms():
    ex = explain(timeline(PREEMPTED.format(comm="python3", pid=1002, prio=74)))
    d = json.loads(json.dumps(ex.as_json()))
    assert d["seconds"] == 0.004
    row = d["lost_slots"][0]
    assert {"node", "window", "cycle", "t", "late_us", "cause", "occupants"} <= set(row)
    assert set(row["occupants"][0]) == {"cpu", "name", "pid", "us"}
    assert d["summary"]["lost"] == 1 and d["summary"]["by_cause"] == {"rig": 1}
    text = render(ex)
    line = next(x for x in text.splitlines() if "DAQ_SPOOL" in x)
    assert "daq1" in line and "-> rig: plant" in line and "cpu0: plant 520" in line
    assert text.splitlines()[-1].startswith("summary: 1 lost: rig 1 (plant 1)")


def test_a_window_after_a_cpu_s_record_ended_is_unknown():
    tl = timeline(PREEMPTED.format(comm="python3", pid=1002, prio=74))
    tl.covered[1] = 100.0009  # the buffer of cpu1 was full from here on
    f = explain(tl).lost[0]
    assert f.cause == "unknown"


def test_the_steal_that_proc_stat_counted_while_recording_is_reported_not_blamed():
    rec = Recording("t", 0.004, (0, 1), parse_text(BUSY.format(probe="")), TASKS, {"daq1": NodeInfo("daq1", 1001, (0, 1))},
                    steal_s={0: 0.07, 1: 0.0})
    ex = explain(Timeline(rec))
    assert ex.steal_ms == {"cpu0": 70.0, "cpu1": 0.0} and ex.as_json()["steal_ms"] == {"cpu0": 70.0, "cpu1": 0.0}
    assert any(n.startswith("/proc/stat counted steal while recording") and "cpu0 70 ms, cpu1 0 ms" in n for n in ex.notes)
    # (a count for the whole recording says nothing of the lost slot's moment: daq1 was busy itself)
    assert (ex.lost[0].cause, ex.lost[0].culprit) == ("self", "daq1")
    quiet = explain(Timeline(Recording("t", 0.004, (0, 1), parse_text(BUSY.format(probe="")), TASKS,
                                       {"daq1": NodeInfo("daq1", 1001, (0, 1))}, steal_s={0: 0.0, 1: 0.0})))
    assert not [n for n in quiet.notes if "steal" in n]
