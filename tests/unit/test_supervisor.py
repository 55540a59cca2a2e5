"""The supervisor's decisions with time fed in: backoff, failure window, config errors; the registry."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from rig.config import load_config
from rig.errors import UsageError
from rig.processes import (
    LaunchContext,
    NodeProcess,
    dump_toml,
    node_processes,
    parse_only,
    rig_processes,
    write_effective_config,
)
from rig.rundir import acquire_pid_file, pid_alive
from rig.supervisor import (
    AlreadyUp,
    Proc,
    Supervisor,
    last_log_line,
    parse_signal,
    supervisor_pid,
)

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"


def config(tmp_path: Path, **supervisor) -> Path:
    data = tomllib.loads(CONFIG.read_text())
    data["supervisor"].update(supervisor)
    for b in data["bus"].values():
        b["dbc"] = str((CONFIG.parent / b["dbc"]).resolve())
    p = tmp_path / "rig.toml"
    p.write_text(dump_toml(data))
    return p


def proc_for(sup: Supervisor, name: str = "core") -> Proc:
    spec = NodeProcess(name, node_id=1)
    return Proc(spec, sup.run_dir / "logs" / f"{name}.log", sup.run_dir / "metrics" / f"{name}.json")


def test_registry_declares_every_autostart_node_in_file_order():
    cfg = load_config(CONFIG)
    ctx = LaunchContext(cfg, CONFIG, "r", Path("/nonexistent"))
    nodes = [p for p in rig_processes(ctx) if p.kind == "node"]
    assert [p.name for p in nodes] == list(cfg.nodes)
    core = nodes[0]
    assert core.argv(ctx)[1:] == ["-m", "rig.runtime", "--config", str(CONFIG), "--name", "r", "--node", "core"]
    assert core.scheduled and not next(p for p in nodes if p.name == "plant").scheduled


def test_only_selects_nodes_and_refuses_unknown_with_a_hint():
    cfg = load_config(CONFIG)
    only = parse_only(["core,daq1", "plant"], cfg)
    ctx = LaunchContext(cfg, CONFIG, "r", Path("/x"), only=only)
    assert [p.name for p in rig_processes(ctx) if p.kind == "node"] == ["core", "daq1", "plant"]
    with pytest.raises(UsageError, match=r'no node "daq3".*did you mean "daq[12]"'):
        parse_only("daq3", cfg)
    assert parse_only(None, cfg) is None
    assert [n.name for n in node_processes(cfg)] == list(cfg.nodes)


def test_dump_toml_round_trips_the_shipped_config():
    data = tomllib.loads(CONFIG.read_text())
    assert tomllib.loads(dump_toml(data)) == data
    tricky = {"a": {"s": 'q"uo\\te\n', "f": 1e-300, "i": -3, "l": [1.5, "x"], "e": {}},
              "aot": [{"k": 1}, {"k": 2}], "top": True}
    assert tomllib.loads(dump_toml(tricky)) == tricky


def test_bus_override_writes_a_config_the_strict_loader_accepts(tmp_path):
    cfg = load_config(CONFIG)
    eff = write_effective_config(cfg, tmp_path, bus_backend_override="rigbus")
    assert eff.path == tmp_path / "rig.toml"
    assert {b.backend for b in eff.bus.values()} == {"rigbus"}
    assert eff.bus["dcs"].dbc_path == cfg.bus["dcs"].dbc_path
    assert write_effective_config(cfg, tmp_path, bus_backend_override=None) is cfg
    with pytest.raises(UsageError, match='did you mean "socketcan"'):
        write_effective_config(cfg, tmp_path, bus_backend_override="sockectan")


def test_crash_restarts_follow_the_backoff_then_fail(tmp_path):
    cfg = load_config(config(tmp_path, restart_backoff_s=[0.1, 0.5, 2.0], max_restarts=4, restart_window_s=10.0))
    sup = Supervisor(cfg, "unit")
    p = proc_for(sup)
    p.ever_ran = True
    t = 100.0
    delays = []
    for _ in range(4):
        sup.process_exited(p, -signal.SIGKILL, t)
        assert p.state == "restarting"
        delays.append(round(p.next_start - t, 3))
        t += 1.0
    assert delays == [0.1, 0.5, 2.0, 2.0]  # the last delay repeats
    assert p.last_exit["signal"] == "SIGKILL" and p.last_exit["code"] is None
    sup.process_exited(p, 1, t)
    assert p.state == "failed"
    assert "4 restarts within 10 s" in p.reason and "exited with code 1" in p.reason


def test_crashes_outside_the_window_are_forgotten(tmp_path):
    cfg = load_config(config(tmp_path, restart_backoff_s=[0.1, 0.5], max_restarts=2, restart_window_s=5.0))
    sup = Supervisor(cfg, "unit")
    p = proc_for(sup)
    p.ever_ran = True
    for t in (0.0, 10.0, 20.0, 30.0):  # one crash every 10 s: never two within 5 s
        sup.process_exited(p, -signal.SIGSEGV, t)
        assert p.state == "restarting"
        assert p.next_start - t == pytest.approx(0.1)


def test_config_error_at_start_fails_at_once_and_names_the_log_line(tmp_path):
    cfg = load_config(config(tmp_path))
    sup = Supervisor(cfg, "unit")
    p = proc_for(sup)
    p.log_path.parent.mkdir(exist_ok=True)
    p.log_path.write_text("--- rig supervisor: start core\nerror: config/rig.toml: schedule.x: expected y, got z\n")
    sup.process_exited(p, 2, 1.0)
    assert p.state == "failed"
    assert p.reason == "exited with code 2 (last log line: error: config/rig.toml: schedule.x: expected y, got z)"
    # the same exit code after the node has run is a crash like any other
    q = proc_for(sup)
    q.ever_ran = True
    sup.process_exited(q, 2, 1.0)
    assert q.state == "restarting"


def test_no_restart_when_the_node_says_so_and_requested_stops_are_not_crashes(tmp_path):
    cfg = load_config(config(tmp_path))
    sup = Supervisor(cfg, "unit")
    spec = NodeProcess("plant", restart=False)
    p = Proc(spec, sup.run_dir / "logs" / "plant.log", None)
    p.ever_ran = True
    sup.process_exited(p, -signal.SIGKILL, 0.0)
    assert p.state == "failed" and "restart = false" in p.reason
    q = proc_for(sup, "daq1")
    q.stopping = "stop"
    sup.process_exited(q, 0, 0.0)
    assert q.state == "stopped" and q.restarts == 0


def test_pid_file_lock_says_whether_a_rig_is_up(tmp_path):
    assert supervisor_pid(tmp_path) is None
    fd = acquire_pid_file(tmp_path / "supervisor.pid", "r")
    try:
        assert supervisor_pid(tmp_path) == os.getpid()
        with pytest.raises(AlreadyUp, match=r'rig "r" is already up \(supervisor pid \d+\)'):
            acquire_pid_file(tmp_path / "supervisor.pid", "r")
    finally:
        os.close(fd)
    # a pid file whose lock is released (its supervisor died) is not a live rig
    assert (tmp_path / "supervisor.pid").exists()
    assert supervisor_pid(tmp_path) is None


def test_signal_names_and_log_tails(tmp_path):
    assert parse_signal("KILL") == signal.SIGKILL
    assert parse_signal("sigstop") == signal.SIGSTOP
    assert parse_signal("18") == signal.SIGCONT
    with pytest.raises(UsageError, match="expected a signal name"):
        parse_signal("KIL")
    log = tmp_path / "x.log"
    assert last_log_line(log) == ""
    log.write_text("a\n\nTraceback...\nValueError: boom\n--- rig supervisor: start x\n\n")
    assert last_log_line(log) == "ValueError: boom"


def test_control_requests_are_checked(tmp_path):
    cfg = load_config(config(tmp_path))
    sup = Supervisor(cfg, "unit")
    sup.cfg = cfg
    assert sup.handle({"cmd": "nope"})["ok"] is False
    r = sup.handle({"cmd": "signal", "node": "zzz", "signal": "KILL"})
    assert r == {"ok": False, "error": 'rig "unit": no process "zzz"'}
    assert sup.handle({"cmd": "ping"})["ok"] is True
    assert sup.handle({"cmd": "down"})["ok"] is True and sup.stop_request == "down request"


def test_restart_policy_alone_with_time_as_input(tmp_path):
    from types import SimpleNamespace

    from rig.proctable import ExitEvent, RestartPolicy

    policy = RestartPolicy(SimpleNamespace(restart_backoff_s=[0.2, 1.0], max_restarts=2, restart_window_s=5.0))
    p = Proc(NodeProcess("core", node_id=1), tmp_path / "core.log", None)
    p.ever_ran = True
    crash = ExitEvent(-signal.SIGKILL, "killed by SIGKILL", "", None)
    assert policy.after_crash(p, crash, 0.0) == "core killed by SIGKILL; restarting in 0.20 s"
    assert (p.state, p.next_start) == ("restarting", 0.2)
    policy.after_crash(p, crash, 1.0)
    assert p.next_start == 2.0
    assert policy.after_crash(p, crash, 2.0).startswith("core failed: 2 restarts within 5 s; last killed by SIGKILL")
    assert p.state == "failed"
    p.reason = "heartbeat 9.0 s old (watchdog_s = 3)"
    q = Proc(NodeProcess("daq1", node_id=2), tmp_path / "daq1.log", None)
    q.reason = p.reason
    policy.after_crash(q, ExitEvent(-signal.SIGKILL, "killed by SIGKILL", "x", "watchdog"), 0.0)
    assert (q.state, q.reason) == ("restarting", "heartbeat 9.0 s old (watchdog_s = 3)")


def supervised(tmp_path, code: str):
    """A supervisor of one node, act_a8, whose running process is ``python -c code``:
    ``(supervisor, proc, popen)``."""
    sup = Supervisor(load_config(config(tmp_path)), "unit")
    p = proc_for(sup, "act_a8")
    sup.procs = {p.name: p}
    popen = subprocess.Popen([sys.executable, "-c", code])
    p.took_over(popen, time.time())
    p.state, p.ever_ran = "running", True
    return sup, p, popen


@pytest.mark.parametrize("first_poller", ["watchdog", "alive"])
def test_a_death_another_check_polled_first_is_still_handled_by_the_reaper(tmp_path, first_poller):
    """``Proc.alive()`` polls the Popen, and a poll that sees the exit reaps the child and sets its
    returncode. A node that died between ``_reap``'s poll and the watchdog's ``alive()`` in the same
    loop pass was then skipped by every later ``_reap`` (returncode already set): its death was never
    recorded, its state stayed "running" (pid None) and it was never restarted."""
    sup, p, popen = supervised(tmp_path, "import time; time.sleep(60)")
    try:
        sup._reap(time.monotonic())  # the loop's reaper: alive
        assert p.state == "running" and p.last_exit is None
        popen.kill()  # it dies now, after the reaper's poll of it
        deadline = time.monotonic() + 10.0
        while pid_alive(popen.pid) and time.monotonic() < deadline:  # until it is a zombie
            time.sleep(0.01)
        if first_poller == "watchdog":  # later in the same pass, the watchdog polls it first
            sup._watchdog(time.monotonic())
        else:
            assert not p.alive()
        assert popen.returncode == -signal.SIGKILL  # reaped by that poll
        sup._reap(time.monotonic())  # the next pass
        assert p.state == "restarting", (p.state, p.last_exit)
        assert p.last_exit["signal"] == "SIGKILL"
        sup._reap(time.monotonic())  # and only once
        assert p.crash_times and len(p.crash_times) == 1
    finally:
        if popen.returncode is None:
            popen.kill()
            popen.wait()


def test_a_node_that_stops_within_the_grace_time_is_recorded_stopped(tmp_path, caplog):
    """``rig down``: a node that ends on its SIGINT during the grace wait was reaped by that wait's
    ``alive()`` polls, and the shutdown skipped it (returncode already set): no "stopped" line, and
    its state stayed "running"."""
    sup, p, popen = supervised(tmp_path, "import time\ntry:\n    time.sleep(60)\nexcept KeyboardInterrupt:\n    pass")
    try:
        time.sleep(0.5)  # (its SIGINT handler in place)
        with caplog.at_level(logging.INFO, logger="rig.supervisor"):
            sup._stop_group([p])
        assert popen.returncode == 0
        assert p.state == "stopped" and p.last_exit is not None and p.last_exit["code"] == 0, (p.state, p.last_exit)
        assert any("act_a8 stopped" in r.getMessage() for r in caplog.records), [r.getMessage() for r in caplog.records]
    finally:
        if popen.returncode is None:
            popen.kill()
            popen.wait()
