"""The CPU plan: collisions between steps, brokers and slots are refused at load, naming both;
`rig schedule check` prints each CPU's planned utilisation and refuses an overloaded CPU; the
supervisor's children get the planned CPU affinity."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import rig.config as rc
from rig import cpuplan
from rig.cli.main import main
from rig.errors import ScheduleError
from rig.proctable import child_setup
from rig.schedule import build_schedule

ROOT = Path(__file__).resolve().parents[2]
RIG_TOML = ROOT / "config" / "rig.toml"
GENERIC = ("rig", "bus", "nodes", "supervisor", "schedule")


@pytest.fixture(autouse=True)
def generic(monkeypatch):
    monkeypatch.setenv("RIG_PROFILE", "generic")


def base() -> dict:
    data = tomllib.loads(RIG_TOML.read_text())
    return {k: v for k, v in data.items() if k in GENERIC}


def load(data: dict):
    return rc.load_config(RIG_TOML, data=data)


def test_the_shipped_plan_has_no_collision_and_puts_every_slot_above_steps_and_brokers():
    cfg = load(base())
    rep = cpuplan.check(cfg, build_schedule(cfg), cpus=(0, 1))
    assert rep.realtime and rep.collisions == []
    triggers = [w for w in rep.works if w.kind == "trigger"]
    others = [w for w in rep.works if w.kind != "trigger" and w.process != "bus-dcs"]
    assert {w.process for w in triggers} == {"core", "daq1", "daq2", "act_wf", "act_a8", "act_a125"}
    assert min(t.priority for t in triggers) > max(o.priority for o in others)
    # the scheduled bus's broker carries the slots: above them
    dcs = next(w for w in rep.works if w.process == "bus-dcs")
    assert dcs.priority > max(t.priority for t in triggers)


def test_the_scheduled_buss_broker_below_the_slots_is_refused():
    data = base()
    data["bus"]["dcs"]["broker_rt_priority"] = 45
    with pytest.raises(ScheduleError, match=r"broker of bus-dcs \(FIFO 45.*must run above them"):
        load(data)


def test_a_broker_above_the_slots_is_refused_at_load_naming_both():
    data = base()
    data["supervisor"]["broker_rt_priority"] = 60
    with pytest.raises(ScheduleError) as e:
        load(data)
    msg = str(e.value)
    assert "CPU plan" in msg and "broker of bus-harness (FIFO 60" in msg and "Tx enable window of" in msg
    assert "must be below 50" in msg


def test_a_step_at_the_slot_priority_is_refused_and_a_lower_one_on_another_cpu_is_not():
    data = base()
    data["nodes"]["plant"]["rt_priority"] = 50
    with pytest.raises(ScheduleError, match=r"step of plant \(FIFO 50, CPUs [0-9,]+\) can hold CPU"):
        load(data)
    # the same step on a CPU no scheduled node may use cannot hold a slot's CPU (the scheduled
    # nodes all on the other one: with a step lead of 300 us their stretches do not meet)
    data["schedule"]["step_lead_us"] = 300.0
    data["nodes"]["plant"]["cpus"] = [1]
    for n in ("core", "daq1", "daq2", "act_wf", "act_a8", "act_a125"):
        data["nodes"][n]["cpus"] = [0]
    cfg = load(data)
    rep = cpuplan.check(cfg, build_schedule(cfg), cpus=(0, 1))
    assert rep.collisions == []


def test_two_tx_triggers_pinned_to_one_cpu_whose_stretches_overlap_collide():
    data = base()
    # DAQ_SPOOL's stretch (to 600 + 520 us) reaches into DAQ_GASPATH's, which opens with daq2's
    # phase-locked step (step_lead_us 1000 before its trigger at 1600 us)
    data["nodes"]["daq1"]["cpus"] = [0]
    data["nodes"]["daq2"]["cpus"] = [0]
    with pytest.raises(ScheduleError, match=r"Tx triggers of daq1's DAQ_SPOOL \(-400-1120 us\) and daq2's "
                                            r"DAQ_GASPATH \(600-2120 us\) overlap in time on CPU 0: 2 stretches"):
        load(data)
    data["nodes"]["daq2"]["cpus"] = [1]  # one CPU each: both can be served
    load(data)
    # a step lead shorter than the gap between the windows: they no longer meet on one CPU
    data["nodes"]["daq2"]["cpus"] = [0]
    data["schedule"]["step_lead_us"] = 400.0
    load(data)


def test_three_stretches_on_two_cpus_collide():
    data = base()
    data["schedule"]["step_lead_us"] = 1500.0  # REF, DAQ_SPOOL and DAQ_GASPATH stretches all open at 300 us
    with pytest.raises(ScheduleError, match="3 stretches at the slot priority, 2 CPU"):
        load(data)


def test_without_realtime_nothing_collides_but_the_utilisation_is_still_planned():
    data = base()
    data["supervisor"]["realtime"] = False
    data["supervisor"]["broker_rt_priority"] = 60
    cfg = load(data)
    rep = cpuplan.check(cfg, build_schedule(cfg), cpus=(0, 1))
    assert rep.collisions == [] and not rep.realtime
    # 500 Hz x 450 us (plant) + 4 x ... : every configured budget counts, spread over both CPUs
    total = sum(rep.utilisation.values())
    expect = sum(n["tet_budget_us"] * 1e-6 * n["rate_hz"] for n in data["nodes"].values())
    assert total > expect  # plus the Tx triggers' spins
    assert abs(rep.utilisation[0] - rep.utilisation[1]) < 1e-9


def test_schedule_check_prints_the_plan_and_refuses_an_overloaded_cpu(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RIG_PROFILE")  # the shipped file as it is, its engine sections included
    assert main(["schedule", "check", "--config", str(RIG_TOML)]) == 0
    out = capsys.readouterr().out
    assert "CPU plan (SCHED_FIFO" in out and "% planned" in out
    tets = tmp_path / "tets.json"
    tets.write_text(json.dumps({"nodes": {"plant": {"tet_p99_us": 2500.0, "rate_hz": 500.0, "cpu": 1.3}},
                                "brokers": {"bus-harness": {"cpu": 0.3}}}))
    assert main(["schedule", "check", "--config", str(RIG_TOML), "--tet", str(tets)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "CPU plan: CPU" in err[0] and "over 75 %" in err[0]
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert main(["schedule", "check", "--config", str(RIG_TOML), "--tet", str(bad)]) == 2
    assert "bad.json: expected" in capsys.readouterr().err


def test_the_supervisors_children_get_the_planned_cpu_affinity():
    cpus = sorted(os.sched_getaffinity(0))
    want = cpus[-1:]
    r = subprocess.run([sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
                       capture_output=True, text=True, timeout=30,
                       preexec_fn=child_setup(0, os.getpid(), 0, tuple(want)))
    assert r.returncode == 0 and r.stdout.strip() == str(want)


def test_a_bench_result_becomes_the_tet_file_that_schedule_check_reads(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RIG_PROFILE")
    cfg = rc.load_config(RIG_TOML)
    res = {"window_s": 15.0,
           "nodes": {"plant": {"tet_us": {"p50": 200.0, "p99": 600.0, "max": 900.0}},
                     "daq1": {"tet_us": {"p50": 40.0, "p99": 90.0, "max": 300.0}}},
           "cpu_pct": {"plant": 31.0, "daq1": 9.5, "bus-dcs": 12.0, "total": 52.5}}
    tets = cpuplan.tets_from_bench(res, cfg)
    assert tets["nodes"]["plant"] == {"tet_p99_us": 600.0, "tet_max_us": 900.0, "rate_hz": 500.0, "cpu": 0.31}
    assert tets["brokers"] == {"bus-dcs": {"cpu": 0.12}}
    f = tmp_path / "tets.json"
    f.write_text(json.dumps(tets))
    rep = cpuplan.check(cfg, build_schedule(cfg), cpuplan.load_tets(f), cpus=(0, 1))
    # plant: max(600 us x 500 Hz, 31 % measured) = 0.31 over two CPUs; daq1 0.095; bus-dcs 0.12
    by = {w.process: w.load for w in rep.works if w.kind != "trigger"}
    assert by["plant"] == pytest.approx(0.31) and by["daq1"] == pytest.approx(0.095) and by["bus-dcs"] == pytest.approx(0.12)
    assert "bus-harness" in rep.unknown
    assert main(["schedule", "check", "--config", str(RIG_TOML), "--tet", str(f)]) == 0
    assert f"step times from {f}" in capsys.readouterr().out


def test_a_supervisor_at_or_above_the_rigs_real_time_work_is_refused():
    data = base()
    data["supervisor"]["supervisor_rt_priority"] = 30  # the plant's and the actuators' steps
    with pytest.raises(ScheduleError, match=r"supervisor_rt_priority 30 must be below the rig's real-time work"):
        load(data)
    data["supervisor"]["supervisor_rt_priority"] = 1
    assert load(data).supervisor.supervisor_rt_priority == 1


def test_the_supervisor_runs_at_its_priority_and_its_children_start_at_normal_scheduling():
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        pytest.skip("the test process itself is not under normal scheduling")
    code = ("import os, subprocess, sys\n"
            "from rig.supervisor import own_priority\n"
            "own_priority(1)\n"
            "me = os.sched_getscheduler(0)\n"
            "child = subprocess.run([sys.executable, '-c', 'import os; print(os.sched_getscheduler(0))'],"
            " capture_output=True, text=True).stdout.strip()\n"
            "print(me, os.sched_getparam(0).sched_priority, child)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    me, prio, child = out.stdout.split()
    if int(me) & ~os.SCHED_RESET_ON_FORK == os.SCHED_OTHER:
        pytest.skip(f"SCHED_FIFO not permitted here: {out.stderr.strip()}")
    assert int(me) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO and int(prio) == 1
    assert int(child) == os.SCHED_OTHER
