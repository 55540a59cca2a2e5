"""rig trace's parser and timeline on kernel trace text as tracefs prints it (lines taken from a
trace of the rig on a 6.x kernel, `trace_clock` mono, irq-info on)."""

from __future__ import annotations

import pytest

from rig.trace.parse import Mark, ProbeMark, Switch, TracerMark, Wakeup, parse_line, parse_text
from rig.trace.timeline import (RUNNING, SLEEPING, STOPPED, WAITING, NodeInfo, Recording, Task, Timeline, cpu_slices,
                                node_tracks, task_states)

REAL = """\
# tracer: nop
#
# entries-in-buffer/entries-written: 14/14   #P:2
#
#                                _-----=> irqs-off/BH-disabled
#                               / _----=> need-resched
#                              | / _---=> hardirq/softirq
#                              || / _--=> preempt-depth
#                              ||| / _-=> migrate-disable
#                              |||| /     delay
#           TASK-PID     CPU#  |||||  TIMESTAMP  FUNCTION
#              | |         |   |||||     |         |
         rig-trace-900     [000] ...1. 12185.570000: tracing_mark_write: rig trace ev=start
            bash-18129   [001] d..2. 12039.637122: sched_switch: prev_comm=bash prev_pid=18129 prev_prio=120 prev_state=S ==> next_comm=bash next_pid=18133 next_prio=120
           sleep-18133   [001] dN.4. 12039.637256: sched_wakeup: comm=migration/1 pid=23 prio=0 target_cpu=001
           sleep-18133   [001] d..2. 12039.637261: sched_switch: prev_comm=bash prev_pid=18133 prev_prio=120 prev_state=R+ ==> next_comm=migration/1 next_pid=23 next_prio=0
          <idle>-0       [001] dNh4. 12039.637472: sched_wakeup: comm=memfd:sealed-91 pid=17447 prio=120 target_cpu=001
 memfd:sealed-91-17447   [001] d..2. 12039.637509: sched_switch: prev_comm=memfd:sealed-91 prev_pid=17447 prev_prio=120 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
          <idle>-0       [000] d..2. 12185.573261: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=18701 next_prio=79
         python3-18697   [000] ...1. 12185.651047: tracing_mark_write: rig node=daq1 ev=lost now=1797786006.413467 win=DAQ_SPOOL cc=2 planned=1797786006.411142 late_us=1485 enable_us=520
         python3-18696   [000] ...1. 12185.578150: tracing_mark_write: rig node=core ev=ref now=1797786006.340569 start=1797786006.340456 cc=3 master=1
   rig-trace-pro-950     [000] ...1. 12185.600000: tracing_mark_write: rig probe cpu=0 planned=12185.599500 late_us=500
 Web Content-3000        [001] d..2. 12185.600100: sched_switch: prev_comm=Web Content prev_pid=3000 prev_prio=120 prev_state=D ==> next_comm=Web Content next_pid=3001 next_prio=120
CPU:1 [LOST 42 EVENTS]
            bash-18129 (  18129) [001] d..2. 12185.600200: sched_switch: prev_comm=bash prev_pid=18129 prev_prio=120 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
          <idle>-0       [001] d..2. 12185.600300: sched_foo: something we do not read
         rig-trace-900     [000] ...1. 12185.700000: tracing_mark_write: rig trace ev=stop
"""


def test_parse_line_reads_a_switch_a_wakeup_and_each_kind_of_mark():
    s = parse_line("  python3-1234  [001] d..2. 123.456789: sched_switch: prev_comm=python3 prev_pid=1234 "
                   "prev_prio=79 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120")
    assert s == Switch(123.456789, 1, "python3", 1234, 79, "S", "swapper/1", 0, 120)
    assert not s.preempted
    w = parse_line("<idle>-0      [000] dNh4. 123.456800: sched_wakeup: comm=python3 pid=1234 prio=79 target_cpu=000")
    assert w == Wakeup(123.4568, 0, "python3", 1234, 79, 0)
    m = parse_line("python3-1234  [001] ...1. 123.456900: tracing_mark_write: rig node=daq1 ev=slot "
                   "now=1000.5 win=DAQ_SPOOL cc=3 planned=1000.4 go=1000.45 enable_us=520")
    assert isinstance(m, Mark) and m.node == "daq1" and m.ev == "slot" and m.pid == 1234 and m.cpu == 1
    assert m.fields["win"] == "DAQ_SPOOL" and m.fields["cc"] == 3 and m.fields["enable_us"] == 520
    p = parse_line("python3-950 [000] ...1. 123.5: tracing_mark_write: rig probe cpu=0 planned=123.499 late_us=150")
    assert p == ProbeMark(123.5, 0, 950, 123.499, 150)
    assert parse_line("python3-9 [000] ...1. 123.5: tracing_mark_write: rig trace ev=stop") == TracerMark(123.5, "stop")
    assert parse_line("# tracer: nop") is None
    assert parse_line("python3-9 [000] ...1. 123.5: tracing_mark_write: hello from someone else") is None


def test_parse_text_reads_real_lines_comms_with_dashes_and_spaces_tgid_column_and_lost_events():
    p = parse_text(REAL)
    assert len(p.switches) == 6 and len(p.wakeups) == 2 and len(p.marks) == 2 and len(p.probes) == 1
    comms = {(s.prev_comm, s.prev_pid) for s in p.switches}
    assert ("memfd:sealed-91", 17447) in comms and ("Web Content", 3000) in comms and ("bash", 18129) in comms
    web = next(s for s in p.switches if s.prev_pid == 3000)
    assert web.next_comm == "Web Content" and web.next_pid == 3001 and web.prev_state == "D"
    mig = next(s for s in p.switches if s.next_pid == 23)
    assert mig.preempted and mig.prev_state == "R+" and mig.next_prio == 0
    assert p.lost_events == {1: 42}
    assert p.unreadable == 0
    assert p.span() == (12185.57, 12185.7)
    assert p.last_ts[1] == 12185.6002
    lost = next(m for m in p.marks if m.ev == "lost")
    assert lost.fields["late_us"] == 1485 and lost.fields["planned"] == pytest.approx(1797786006.411142)


def test_an_unreadable_scheduler_line_is_counted_not_dropped_silently():
    p = parse_text("  python3-1 [000] d..2. 1.000000: sched_switch: prev_comm=x garbled\n")
    assert p.unreadable == 1 and not p.switches


def test_cpu_slices_start_with_the_task_the_first_switch_takes_off():
    p = parse_text("""\
  python3-1001 [000] d..2. 10.000200: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=R+ ==> next_comm=python3 next_pid=1002 next_prio=74
  python3-1002 [000] d..2. 10.000700: sched_switch: prev_comm=python3 prev_pid=1002 prev_prio=74 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
""")
    sl = cpu_slices(p.switches, (0, 1), 10.0, 10.001)
    assert [(s.pid, s.start, s.end) for s in sl[0]] == [(1001, 10.0, 10.0002), (1002, 10.0002, 10.0007),
                                                        (0, 10.0007, 10.001)]
    assert sl[1] == []


def test_task_states_follow_switches_and_wakeups():
    p = parse_text("""\
  python3-1001 [000] d..2. 10.000200: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=R+ ==> next_comm=python3 next_pid=1002 next_prio=74
  python3-1002 [000] d..2. 10.000700: sched_switch: prev_comm=python3 prev_pid=1002 prev_prio=74 prev_state=S ==> next_comm=python3 next_pid=1001 next_prio=79
  python3-1001 [000] d..2. 10.000800: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120
   <idle>-0    [001] dNh4. 10.000900: sched_wakeup: comm=python3 pid=1001 prio=79 target_cpu=001
   <idle>-0    [001] d..2. 10.000950: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
""")
    st = task_states(p.switches, p.wakeups, [1001], 10.0, 10.001)[1001]
    assert [(s.state, s.start, s.end, s.cpu) for s in st] == [
        (RUNNING, 10.0, 10.0002, 0), (WAITING, 10.0002, 10.0007, 0), (RUNNING, 10.0007, 10.0008, 0),
        (SLEEPING, 10.0008, 10.0009, 0), (WAITING, 10.0009, 10.00095, 1), (RUNNING, 10.00095, 10.001, 1)]


def test_a_thread_stopped_by_a_signal_is_stopped_until_sigcont_wakes_it():
    p = parse_text("""\
  python3-1001 [000] d..2. 10.000200: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=T ==> next_comm=swapper/0 next_pid=0 next_prio=120
   <idle>-0    [000] dNh4. 10.000600: sched_wakeup: comm=python3 pid=1001 prio=79 target_cpu=000
   <idle>-0    [000] d..2. 10.000650: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=1001 next_prio=79
  python3-1001 [000] d..2. 10.000700: sched_switch: prev_comm=python3 prev_pid=1001 prev_prio=79 prev_state=t ==> next_comm=swapper/0 next_pid=0 next_prio=120
""")
    st = task_states(p.switches, p.wakeups, [1001], 10.0, 10.001)[1001]
    assert [(s.state, s.start, s.end) for s in st] == [
        (RUNNING, 10.0, 10.0002), (STOPPED, 10.0002, 10.0006), (WAITING, 10.0006, 10.00065),
        (RUNNING, 10.00065, 10.0007), (STOPPED, 10.0007, 10.001)]
    assert SLEEPING not in {s.state for s in st}


def test_node_times_move_to_the_trace_clock_by_the_median_offset():
    text = "".join(
        f"  python3-1001 [000] ...1. {ts:.6f}: tracing_mark_write: rig node=daq1 ev=step now={now:.6f} "
        f"start={now - 0.0001:.6f} end={now - 0.00005:.6f} due={now - 0.0002:.6f}\n"
        for ts, now in ((10.000010, 1010.0), (10.010020, 1010.01), (10.020500, 1010.02)))
    tr = node_tracks(parse_text(text).marks)["daq1"]
    assert tr.offset_s == pytest.approx(10.01002 - 1010.01)  # the median, not the mean: one slow write
    assert tr.steps[0].start == pytest.approx(10.0 - 0.0001 + 0.00002)


def test_timeline_names_rig_tasks_and_covers_only_up_to_a_dropping_cpu_s_last_event():
    p = parse_text(REAL)
    rec = Recording("r", 0.13, (0, 1), p, {18701: Task("act_wf", "rig", "act_wf")},
                    {"act_wf": NodeInfo("act_wf", 18701, (0, 1))}, dropped={1: 42})
    tl = Timeline(rec)
    assert tl.name_of(18701) == "act_wf" and tl.kind_of(18701) == "rig"
    assert tl.name_of(0) == "idle" and tl.name_of(3000, "Web Content") == "Web Content"
    assert tl.kind_of(3000) == "other"
    assert tl.covered[1] == p.last_ts[1] and tl.covered[0] == tl.t1
    assert tl.occupant_at(0, 12185.6).pid == 18701
