"""RunDir: the one reader of a run directory, on run directories built in tmp_path."""

from __future__ import annotations

import json
import os
import stat
import time

import pytest

from rig.rundir import (
    AlreadyUp,
    FaultReport,
    NotUp,
    RunDir,
    pick_time_master,
    write_json_atomic,
)


def node(pid: int, **kw) -> dict:
    return {"kind": "node", "pid": pid, "state": "running", "suspended": False, "restarts": 0,
            "scheduled": True, "node_id": 1, **kw}


def metrics(pid: int, **kw) -> dict:
    return {"pid": pid, "t": time.time(), "started": time.time() - 5, "time_master": False, "faults": [], **kw}


@pytest.fixture
def live(tmp_path):
    """A RunDir whose supervisor is 'live' (this test holds the pid-file lock)."""
    rd = RunDir("t", tmp_path)
    fd = rd.lock_pid_file()
    try:
        yield rd
    finally:
        os.close(fd)


def write_rig(rd: RunDir, procs: dict, ms: dict, **state) -> None:
    write_json_atomic(rd.state_path, {"phase": "up", "started": time.time(), "processes": procs,
                                      "supervisor": {"watchdog_s": 2.0}, "buses": {}, **state}, indent=1)
    for n, m in ms.items():
        write_json_atomic(rd.metrics_path(n), m)


def test_write_json_atomic_compact_with_nulls_or_indented_and_private(tmp_path):
    p = tmp_path / "metrics" / "core.json"
    write_json_atomic(p, {"a": float("nan"), "b": [1.0, float("inf")]})
    assert p.read_text() == '{"a":null,"b":[1.0,null]}'
    s = tmp_path / "supervisor.json"
    write_json_atomic(s, {"p": tmp_path, "n": 1}, indent=1, mode=0o600)
    assert s.read_text() == json.dumps({"p": str(tmp_path), "n": 1}, indent=1) + "\n"
    assert stat.S_IMODE(s.stat().st_mode) == 0o600
    assert sorted(x.name for x in tmp_path.iterdir()) == ["metrics", "supervisor.json"]  # no .tmp left


def test_the_pid_lock_is_the_rig_being_up(tmp_path):
    rd = RunDir("r", tmp_path)
    assert rd.supervisor_pid() is None and rd.live_state() is None
    fd = rd.lock_pid_file()
    try:
        assert rd.supervisor_pid() == os.getpid()
        with pytest.raises(AlreadyUp, match=r'rig "r" is already up \(supervisor pid \d+\)'):
            RunDir("r", tmp_path).lock_pid_file()
    finally:
        os.close(fd)
    assert rd.pid_path.exists() and rd.supervisor_pid() is None


def test_pick_time_master_takes_the_latest_claim():
    assert pick_time_master([]) is None
    assert pick_time_master([("a", {"time_master": False, "t": 9.0})]) is None
    claims = [("a", {"time_master": True, "t": 5.0}), ("b", {"time_master": True, "t": 7.0}),
              ("c", {"time_master": True, "t": 7.0}), ("d", {"t": 99.0})]
    assert pick_time_master(claims) == "b"  # the latest; on a tie the first


def test_time_master_skips_stale_suspended_and_old_metrics_then_falls_back_to_what_was_heard(live):
    procs = {"a": node(11), "b": node(12), "c": node(13, suspended=True), "d": node(14)}
    ms = {"a": metrics(11, time_master=True, t=time.time() - 1), "b": metrics(12, master="a"),
          "c": metrics(13, time_master=True, master="c"), "d": metrics(99, time_master=True, master="a")}
    write_rig(live, procs, ms)
    assert live.time_master() == "a"
    old = time.time() - 10
    os.utime(live.metrics_path("a"), (old, old))  # heartbeat older than watchdog_s
    assert live.time_master() == "a"  # no fresh claim: the master most nodes last heard
    ms["b"]["master"] = ms["d"]["master"] = "c"
    write_rig(live, procs, ms)
    os.utime(live.metrics_path("a"), (old, old))
    assert live.time_master() == "c"


def test_faults_in_order_with_sources(live):
    procs = {"a": node(11), "b": node(12, suspended=True), "gone": node(13)}
    ms = {"a": metrics(11, faults=[{"name": "slot_slip"}, "babble"],
                       status={"faults": [{"name": "lock_in_place"}], "fault_mask": 1}),
          "b": metrics(12, t=time.time() - 10),
          "gone": metrics(99, faults=[{"name": "silence"}])}  # an earlier process's: not reported
    write_rig(live, procs, ms)
    write_json_atomic(live.path / "faults-live.json", {"faults": {
        "stop/b": {"fault": "stop", "supervisor_pid": os.getpid()},
        "drop/dcs": {"fault": "drop"},
        "old/x": {"fault": "old", "supervisor_pid": 1}}}, indent=1)
    got = live.faults()
    assert [(f.source, f.node, f.entry.get("name"), f.key) for f in got] == [
        ("runtime", "a", "slot_slip", None), ("runtime", "a", "babble", None), ("node", "a", "lock_in_place", None),
        ("supervisor", "b", "stop", None), ("registry", None, None, "stop/b"), ("registry", None, None, "drop/dcs")]
    assert got[2].status == {"faults": [{"name": "lock_in_place"}], "fault_mask": 1}
    assert not any(f.stale for f in got)
    assert got[3].as_status() == {"node": "b", "source": "supervisor", "name": "stop", "signal": "SIGSTOP"}
    assert isinstance(got[0], FaultReport)


def test_stale_metrics_are_flagged(live):
    write_rig(live, {"a": node(11)}, {"a": metrics(11, t=time.time() - 5, faults=[{"name": "silence"}])})
    (f,) = live.faults()
    assert f.stale is True


def test_status_law_comes_from_the_profile_status_order_first(live, monkeypatch):
    procs = {"aux": node(11), "core": node(12)}
    ms = {"aux": metrics(11, status={"law": "pid", "mode": "m1"}),
          "core": metrics(12, time_master=True, status={"law": "smc", "mode": "normal"})}
    write_rig(live, procs, ms)
    monkeypatch.setenv("RIG_PROFILE", "vce")
    st = live.status()
    assert (st["law"], st["law_node"], st["mode"]) == ("smc", "core", "normal")
    monkeypatch.setenv("RIG_PROFILE", "generic")  # no status order: the state file's order
    st = live.status()
    assert (st["law"], st["law_node"], st["mode"]) == ("pid", "aux", "m1")


def test_status_of_a_rig_that_is_not_up(tmp_path):
    rd = RunDir("x", tmp_path)
    write_json_atomic(rd.state_path, {"processes": {}}, indent=1)
    with pytest.raises(NotUp, match=r'rig "x" is not up \(no supervisor in '):
        rd.status()
    assert rd.state() == {"processes": {}} and rd.processes() == {}


def test_find_takes_the_environment_it_is_given(tmp_path):
    rd = RunDir.find(None, None,
                     environ={"RIG_NAME": "envrig", "RIG_RUN_ROOT": str(tmp_path)})
    assert rd == RunDir("envrig", tmp_path / "envrig")
    assert not rd.path.exists()
    assert RunDir.find("given", environ={"RIG_RUN_ROOT": str(tmp_path)}).path == tmp_path / "given"


def test_remove_runtime_files_keeps_logs_and_metrics(live):
    write_rig(live, {}, {"a": metrics(1)})
    live.sock_path.write_text("")
    (live.path / "bus-dcs.pid").write_text("1\n")
    live.logs_dir.mkdir()
    live.log_path("a").write_text("x\n")
    gone = live.remove_runtime_files()
    assert sorted(gone) == ["bus-dcs.pid", "supervisor.json", "supervisor.pid", "supervisor.sock"]
    assert live.metrics("a") is not None and live.log_names() == ["a"]
