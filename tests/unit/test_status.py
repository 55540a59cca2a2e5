"""``rig status`` from a run directory: the supervisor's state file plus the nodes' metrics files."""

from __future__ import annotations

import json
import os
import time

import pytest

from rig import paths
from rig.cli.main import main
from rig.cli.status import render
from rig.rundir import NotUp, RunDir, write_json_atomic
from rig.supervisor import collect_status


def metrics(node: str, pid: int, **kw) -> dict:
    now = time.time()
    m = {
        "node": node, "pid": pid, "t": now, "started": now - 10, "node_id": 1, "rate_hz": 500.0,
        "scheduled": True, "cycle": 1000, "cycle_count": 3, "time_master": False, "master": "core",
        "membership": {}, "lost_slots": 0, "guardian_refusals": 0, "late_steps": 0,
        "slot_offset_us": {"p50": 12.0, "p99": 40.0, "max": 85.0, "n": 100},
        "ref_jitter_us": {"p50": 3.0, "p99": 9.0, "max": 11.0, "n": 100},
        "tet_us": {"p50": 120.0, "p99": 300.0, "max": 410.0}, "overruns": 0,
        "rx": {"frames": 10, "crc": 0, "counter": 0, "length": 0, "auth": 0, "timeouts": 0, "unknown": 0},
        "tx": {"frames": 9, "errors": 0}, "faults": [], "bus_reconnects": 0, "status": {},
    }
    m.update(kw)
    return m


@pytest.fixture
def rig_dir():
    """A run directory with a 'live' supervisor (this test holds its pid-file lock)."""
    name = paths.rig_name()
    d = paths.run_dir(name)
    (d / "metrics").mkdir()
    fd = RunDir(name, d).lock_pid_file()
    procs = {
        "core": {"kind": "node", "pid": 1001, "state": "running", "suspended": False, "restarts": 0,
                 "node_id": 1, "scheduled": True, "last_exit": None, "reason": None},
        "daq1": {"kind": "node", "pid": 1002, "state": "running", "suspended": False, "restarts": 1,
                 "node_id": 2, "scheduled": True, "reason": None,
                 "last_exit": {"code": None, "signal": "SIGKILL", "t": 1.0, "reason": "killed by SIGKILL"}},
        "act_a8": {"kind": "node", "pid": 1003, "state": "stopped", "suspended": True, "restarts": 0,
                   "node_id": 5, "scheduled": True, "last_exit": None, "reason": None},
        "plant": {"kind": "node", "pid": 1004, "state": "running", "suspended": False, "restarts": 0,
                  "node_id": 0, "scheduled": False, "last_exit": None, "reason": None},
    }
    write_json_atomic(d / "supervisor.json", {
        "rig": name, "pid": os.getpid(), "phase": "up", "started": time.time() - 12, "config": "/x/rig.toml",
        "supervisor": {"watchdog_s": 2.0, "grace_s": 2.0},
        "buses": {"dcs": {"backend": "socketcan", "bitrate": 500000}},
        "processes": procs,
    })
    mem = {"core": True, "daq1": True, "act_a8": False}
    write_json_atomic(d / "metrics" / "core.json", metrics(
        "core", 1001, time_master=True, membership=mem,
        status={"law": "smc", "mode": "normal", "faults": []}))
    write_json_atomic(d / "metrics" / "daq1.json", metrics("daq1", 1002, faults=[{"name": "slot_slip", "offset_us": 300}]))
    write_json_atomic(d / "metrics" / "plant.json", metrics(
        "plant", 1004, scheduled=False, status={"faults": [{"name": "lock_in_place", "target": "a8"}]}))
    old = metrics("act_a8", 1003, time_master=False)
    write_json_atomic(d / "metrics" / "act_a8.json", old)
    os.utime(d / "metrics" / "act_a8.json", (time.time() - 30, time.time() - 30))
    try:
        yield name, d
    finally:
        os.close(fd)


def test_status_json_has_the_documented_keys(rig_dir):
    name, d = rig_dir
    st = collect_status(name, d)
    assert st["rig"] == name and st["time_master"] == "core" and st["law"] == "smc" and st["mode"] == "normal"
    assert set(st["nodes"]) == {"core", "daq1", "act_a8", "plant"}
    core = st["nodes"]["core"]
    for k in ("pid", "state", "restarts", "lost_slots", "guardian_refusals", "slot_offset_us", "tet_us", "overruns"):
        assert k in core
    assert core["slot_offset_us"] == {"p50": 12.0, "p99": 40.0, "max": 85.0}
    assert core["tet_us"] == {"p50": 120.0, "p99": 300.0, "max": 410.0}
    assert st["nodes"]["daq1"]["restarts"] == 1 and st["nodes"]["daq1"]["last_exit"]["signal"] == "SIGKILL"
    assert st["nodes"]["act_a8"]["state"] == "stopped" and st["nodes"]["act_a8"]["heartbeat_age_s"] > 20
    # membership from the master, for every scheduled node; the plant is off the schedule
    assert st["membership"] == {"core": True, "daq1": True, "act_a8": False}
    assert st["membership_full"] is False
    assert st["bus_load_pct"] == {"dcs": None}  # SocketCAN: not measured
    names = {(f["node"], f["name"], f["source"]) for f in st["faults"]}
    assert names == {("daq1", "slot_slip", "runtime"), ("plant", "lock_in_place", "node"), ("act_a8", "stop", "supervisor")}
    json.dumps(st)


def test_status_text_is_a_table(rig_dir):
    name, d = rig_dir
    text = render(collect_status(name, d))
    lines = text.splitlines()
    header = next(ln for ln in lines if ln.startswith("NODE"))
    for col in ("PID", "STATE", "RESTARTS", "LOST", "GUARD", "OFFSET p50/p99/max us", "TET p50/max us", "OVERRUNS"):
        assert col in header
    core = next(ln for ln in lines if ln.startswith("core*"))
    assert "1001" in core and "running" in core and "12/40/85" in core and "120/410" in core
    assert "time master: core    law: smc (normal)" in text
    assert "membership: 2/3  core+ daq1+ act_a8-" in text
    assert "bus load: dcs - (socketcan)" in text
    assert "act_a8: stop (supervisor)" in text


def test_status_cli_json_and_missing_rig(rig_dir, capsys):
    name, d = rig_dir
    assert main(["status", "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["nodes"]["core"]["pid"] == 1001
    assert main(["status", "--name", "nosuchrig"]) == 2
    err = capsys.readouterr().err
    nd = paths.run_dir("nosuchrig", create=False)
    assert err == f'error: rig "nosuchrig" is not up (no supervisor in {nd})\n'
    assert not nd.exists()  # asking does not create a run directory


def test_a_dead_supervisor_is_not_up(tmp_path):
    (tmp_path / "supervisor.json").write_text("{}")
    (tmp_path / "supervisor.pid").write_text("12345\n")
    with pytest.raises(NotUp):
        collect_status("x", tmp_path)
