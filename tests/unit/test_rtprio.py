"""A real-time child starts at normal scheduling and takes its priority itself (rig.rtprio).

The supervisor passes a node its SCHED_FIFO priority in $RIG_RT_PRIORITY instead of applying it
before exec: at that priority the node's start-up (a second of CPU) held up every process below
it on its CPU, the metrics writers too, and the watchdog restarted healthy nodes.
"""

from __future__ import annotations

import json
import os
import sys

import pytest

from rig.processes import BrokerProcess, NodeProcess
from rig.proctable import Proc, popen_logged
from rig.rtprio import RT_PRIORITY_ENV, START_NICE, priority_from_env, realtime_env
from rig.runtime.osrt import deferred_realtime

#: what these tests start inherits this process's scheduling: they need it normal (not under
#: ``chrt --idle`` or ``chrt --fifo``)
needs_normal = pytest.mark.skipif(os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) != os.SCHED_OTHER,
                                reason="the test process itself is not under normal scheduling")

_PROBE = ("import json, os; print(json.dumps([os.sched_getscheduler(0) & ~getattr(os, 'SCHED_RESET_ON_FORK', 0), "
          f"os.sched_getparam(0).sched_priority, os.environ.get({RT_PRIORITY_ENV!r}), os.nice(0)]))")


def test_realtime_env_sets_and_clears_the_variable():
    base = {"A": "1", RT_PRIORITY_ENV: "7"}
    assert realtime_env(20, base) == {"A": "1", RT_PRIORITY_ENV: "20"}
    assert realtime_env(0, base) == {"A": "1"}
    assert base == {"A": "1", RT_PRIORITY_ENV: "7"}  # (a copy)


@pytest.mark.parametrize("raw, want", [("20", 20), ("99", 99), ("1", 1), ("0", 0), ("100", 0), ("x", 0), ("", 0)])
def test_the_passed_priority_is_read_once_and_checked(monkeypatch, raw, want):
    monkeypatch.setenv(RT_PRIORITY_ENV, raw)
    assert priority_from_env() == want
    assert RT_PRIORITY_ENV not in os.environ  # the process's own children do not take it
    assert priority_from_env() == 0


@needs_normal
def test_deferred_realtime_prefers_the_passed_priority(monkeypatch):
    monkeypatch.setenv(RT_PRIORITY_ENV, "33")
    assert deferred_realtime() == 33
    assert os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_OTHER


def _started(tmp_path, spec):
    p = Proc(spec, log_path=tmp_path / f"{spec.name}.log", metrics_path=None)
    popen = popen_logged(p, [sys.executable, "-c", _PROBE], dict(os.environ), tmp_path, "(test)")
    assert popen.wait(60) == 0
    return json.loads(p.log_path.read_text().splitlines()[-1])


@needs_normal
def test_a_node_starts_at_normal_scheduling_with_its_priority_passed(tmp_path):
    policy, prio, passed, nice = _started(tmp_path, NodeProcess("act_a8", rt_priority=40, nice=3))
    assert (policy, prio, passed) == (os.SCHED_OTHER, 0, "40")
    if os.geteuid() == 0:  # (raising a niceness needs the privilege)
        assert nice == os.nice(0) + START_NICE  # its start-up above the tools, below the rig
    policy, prio, passed, nice = _started(tmp_path, NodeProcess("daq1", rt_priority=0, nice=3))
    assert (policy, passed, nice) == (os.SCHED_OTHER, None, os.nice(0) + 3)  # not real-time: as configured


@needs_normal
def test_a_broker_still_starts_at_its_priority(tmp_path):
    policy, prio, passed, _ = _started(tmp_path, BrokerProcess("bus-dcs", bus="dcs", rt_priority=45))
    if policy == os.SCHED_OTHER:
        pytest.skip("SCHED_FIFO not permitted here")
    assert (policy, prio, passed) == (os.SCHED_FIFO, 45, None)


_ALL_THREADS = """
import json, os, sys, threading
from rig.runtime.osrt import set_realtime
hold = threading.Event()
t = threading.Thread(target=hold.wait, daemon=True)
t.start()
ok = set_realtime(3)
tids = [int(x) for x in os.listdir("/proc/self/task")]
print(json.dumps({"ok": ok, "threads": {str(i): [os.sched_getscheduler(i), os.sched_getparam(i).sched_priority] for i in tids}}))
hold.set()
"""


def test_set_realtime_gives_every_thread_of_the_process_the_priority():
    """Not only the calling thread: a SIGKILLed node's memory is freed by whichever of its threads
    exits last, and at normal priority the buses' monitor threads made that wait behind the rig."""
    import subprocess

    r = subprocess.run([sys.executable, "-c", _ALL_THREADS], capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    if not out["ok"]:
        pytest.skip("SCHED_FIFO not permitted here")
    assert len(out["threads"]) >= 2
    assert all(v == [os.SCHED_FIFO, 3] for v in out["threads"].values()), out


_BURN = ("import os, json, time\n"
         "os.sched_setaffinity(0, {{{cpu}}})\n"
         "t0 = time.process_time()\n"
         "while time.process_time() - t0 < 0.4:\n"
         "    pass\n"
         "from rig.runtime.osrt import startup_account\n"
         "print(json.dumps(startup_account()))\n")


@needs_normal
def test_startup_account_tells_cpu_work_from_waiting_for_a_cpu():
    """The "running" line's start-up account: two processes that each burn 0.4 s of CPU on one
    shared CPU must each show that CPU time and, since they took turns, time spent waiting."""
    import subprocess

    cpu = sorted(os.sched_getaffinity(0))[0]
    procs = [subprocess.Popen([sys.executable, "-c", _BURN.format(cpu=cpu)], stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    got = []
    for p in procs:
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 0
        got.append(json.loads(out))
    for a in got:
        assert set(a) == {"wall_s", "cpu_s", "wait_s"}
        assert 0.35 <= a["cpu_s"] <= 2.0, a
        assert 0.0 <= a["wait_s"] <= a["wall_s"] + 0.05, a
        assert a["wall_s"] >= a["cpu_s"] - 0.05, a  # one thread: no more CPU than wall time
    assert max(a["wait_s"] for a in got) >= 0.1, got  # one of them waited for the other
