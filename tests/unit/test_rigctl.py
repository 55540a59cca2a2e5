"""rigctl: the library behind rig up / down / status / kill / logs, without starting a rig."""

from __future__ import annotations

import os

import pytest

from rig import paths, rigctl
from rig.errors import UsageError
from rig.rundir import AlreadyUp, NotUp, RunDir, write_json_atomic


def test_asking_a_rig_that_is_not_up_raises_and_creates_nothing():
    rd = rigctl.locate("nosuchrig")
    assert rd.path == paths.run_dir("nosuchrig", create=False)
    for call in (lambda: rigctl.status("nosuchrig"), lambda: rigctl.down("nosuchrig"),
                 lambda: rigctl.control("nosuchrig", "restart", "core")):
        with pytest.raises(NotUp, match=r'rig "nosuchrig" is not up'):
            call()
    assert not rd.path.exists()


def test_control_checks_the_action_and_the_node():
    with pytest.raises(UsageError, match="expected ping, status, down, restart, stop, start or signal"):
        rigctl.control("r", "explode", "core")
    with pytest.raises(UsageError, match="restart: expected a node name"):
        rigctl.control("r", "restart")


def test_up_refuses_a_bad_backend_and_a_rig_that_is_up(tmp_path, project_root):
    cfg = project_root / "config" / "rig.toml"
    env = {**os.environ, "RIG_RUN_ROOT": str(tmp_path / "root"), "RIG_NAME": "envrig"}
    before = dict(os.environ)
    with pytest.raises(UsageError, match='did you mean "socketcan"'):
        rigctl.up(cfg, bus="sockectan", env=env)
    assert not (tmp_path / "root").exists()
    rd = RunDir("envrig", paths.run_dir("envrig", environ=env))
    assert rd.path == tmp_path / "root" / "envrig"
    fd = rd.lock_pid_file()
    try:
        with pytest.raises(AlreadyUp, match=r'rig "envrig" is already up \(supervisor pid \d+\)'):
            rigctl.up(cfg, env=env)
    finally:
        os.close(fd)
    assert dict(os.environ) == before  # the environment is passed, never set


def test_down_without_a_supervisor_cleans_up_what_is_left(tmp_path):
    rd = RunDir("stale", tmp_path / "stale")
    rd.path.mkdir()
    write_json_atomic(rd.state_path, {"supervisor": {"grace_s": 0.1}, "processes": {"a": {"pid": None}}}, indent=1)
    rd.pid_path.write_text("12345\n")  # not locked: its supervisor is dead
    rd.sock_path.write_text("")
    s = rigctl.down(rd)
    assert s == rigctl.DownSummary("stale", False, 0, False, (), tuple(s.files))
    assert sorted(s.files) == ["supervisor.json", "supervisor.pid", "supervisor.sock"]
    with pytest.raises(NotUp):
        rigctl.down(rd)


def test_a_failed_up_names_each_process_and_why():
    report = {"ok": False, "rig": "r", "elapsed_s": 3.21, "timed_out": False, "up_timeout_s": 20.0,
              "processes": {"bus-dcs": {"state": "running", "pid": 5},
                            "core": {"state": "failed", "pid": None, "reason": "exited with code 2"},
                            "daq1": {"state": "restarting", "pid": 7, "reason": "restarting"}}}
    exc = rigctl.UpFailed(report)
    assert exc.report is report
    assert str(exc) == ('rig "r" did not come up after 3.2 s: 2 of 3 processes failed; tearing it down\n'
                        "  core (failed): exited with code 2\n  daq1 (restarting pid 7): restarting")
    assert rigctl.report_lines(report)[0].startswith('error: rig "r" did not come up')


def test_log_path_refuses_unknown_nodes_with_a_hint(tmp_path):
    rd = RunDir("r", tmp_path)
    rd.logs_dir.mkdir()
    rd.log_path("core").write_text("hello\n")
    assert rigctl.log_path(rd, "core") == tmp_path / "logs" / "core.log"
    with pytest.raises(UsageError, match=r'no node "cor" \(did you mean "core"\?\)'):
        rigctl.log_path(rd, "cor")
    with pytest.raises(UsageError, match=r'node "core" of rig "r" has no log yet'):
        rigctl.log_path(rd, "core", previous=True)
