"""The supervisor with real processes: ``rig up / status / kill / logs / down`` on the embedded bus.

The nodes are toy nodes (``toy_nodes.py``) run by the real ``python -m rig.runtime`` with its real
schedule, guardian and metrics, so membership, heartbeats and restarts are the real thing.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig.supervisor import pid_alive
from toy_nodes import write_toy_config

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

HERE = Path(__file__).resolve().parent


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return e


def rig(*args: str, timeout: float = 150.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          env=env(), timeout=timeout)


def force_down(name: str | None = None) -> subprocess.CompletedProcess:
    """``rig down``; if the CLI itself fails, stop the supervisor directly (SIGTERM), so that a
    broken command elsewhere cannot leave this test's processes running."""
    r = rig("down", *(["--name", name] if name else []))
    if r.returncode not in (0, 2) or "Traceback" in r.stderr:
        from rig import paths
        from rig.supervisor import supervisor_pid

        d = paths.run_dir(name, create=False)
        pid = supervisor_pid(d)
        if pid and pid > 0:
            os.kill(pid, signal.SIGTERM)
            deadline = time.monotonic() + 30
            while supervisor_pid(d) is not None and time.monotonic() < deadline:
                time.sleep(0.1)
    return r


def status(*args: str) -> dict:
    r = rig("status", "--json", *args)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def wait_for(pred, timeout_s: float, what: str, *args: str) -> dict:
    deadline = time.monotonic() + timeout_s
    st = status(*args)
    while not pred(st):
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not seen within {timeout_s} s; last status: {json.dumps(st)[:3000]}")
        time.sleep(0.3)
        st = status(*args)
    return st


def wait_members(nodes, timeout_s: float, what: str, *args: str) -> dict:
    """Wait until each of ``nodes`` has been seen in the master's membership vector (each vector
    is one cycle's: on a loaded machine a slot is lost now and then, so not all at once)."""
    seen: set[str] = set()

    def pred(s: dict) -> bool:
        seen.update(n for n, v in s["membership"].items() if v)
        return set(nodes) <= seen

    return wait_for(pred, timeout_s, what, *args)


def no_rig_files(run_dir: Path) -> list[str]:
    """Sockets, pid files and the state file left in a run directory."""
    pats = ("*.sock", "*.pid", "supervisor.json")
    return sorted(str(p.name) for pat in pats for p in run_dir.glob(pat))


@pytest.fixture
def toy_config(tmp_path) -> Path:
    """The toy rig, with the kernel's RT throttling off while it runs (rig.rtthrottle is tested here)."""
    p = write_toy_config(tmp_path / "toy.toml")
    p.write_text(p.read_text().replace("[supervisor]\n", '[supervisor]\nrt_throttling = "off"\n', 1))
    return p


@pytest.fixture
def up(toy_config):
    """A toy rig that is up; brought down afterwards whatever the test did."""
    r = rig("up", "--config", str(toy_config))
    assert r.returncode == 0, f"rig up failed: {r.stdout}{r.stderr}"
    try:
        yield r
    finally:
        force_down()


def test_up_status_logs_down(up, toy_config):
    name = os.environ["RIG_NAME"]
    assert f'rig "{name}" up in' in up.stdout and "membership 2/2" in up.stdout
    wait_members(["core", "daq1"], 30, "core and daq1 in the membership")
    # the broker publishes the load of the last second, once a second: its first figure may
    # cover a second before the nodes were sending
    st = wait_for(lambda s: isinstance(s["bus_load_pct"]["dcs"], float) and s["bus_load_pct"]["dcs"] > 0.0, 10,
                  "a dcs bus load")
    assert set(st["membership"]) == {"core", "daq1"}
    assert st["rig"] == name and st["phase"] == "up"
    assert set(st["nodes"]) == {"core", "daq1", "quiet"}
    assert set(st["brokers"]) == {"bus-dcs", "bus-harness"}
    for n, row in st["nodes"].items():
        assert row["state"] == "running" and row["restarts"] == 0 and isinstance(row["pid"], int), (n, row)
        for k in ("lost_slots", "guardian_refusals", "overruns"):
            assert isinstance(row[k], int), (n, k, row)
        assert set(row["slot_offset_us"]) == {"p50", "p99", "max"} and set(row["tet_us"]) >= {"p50", "max"}
    assert st["time_master"] == "core" and st["law"] == "toy-smc"
    assert isinstance(st["bus_load_pct"]["dcs"], float) and 0.0 < st["bus_load_pct"]["dcs"] < 100.0
    assert st["faults"] == []

    text = rig("status")
    assert text.returncode == 0
    assert "NODE" in text.stdout and "membership: " in text.stdout and "core" in text.stdout
    assert "time master: core    law: toy-smc (normal)" in text.stdout

    logs = rig("logs", "core", "-n", "5")
    assert logs.returncode == 0 and logs.stdout
    bad = rig("logs", "cor")
    assert bad.returncode == 2 and bad.stderr == 'error: rig logs: no node "cor" (did you mean "core"?)\n'

    run_dir = Path(st["run_dir"])
    pids = [row["pid"] for row in st["nodes"].values()] + [b["pid"] for b in st["brokers"].values()]
    down = rig("down")
    assert down.returncode == 0, down.stderr
    assert f'rig "{name}" down' in down.stdout
    assert no_rig_files(run_dir) == []
    for pid in [*pids, st["supervisor_pid"]]:
        assert not pid_alive(pid)
    gone = rig("status")
    assert gone.returncode == 2
    assert gone.stderr == f'error: rig "{name}" is not up (no supervisor in {run_dir})\n'
    again = rig("down")
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "is not up" in again.stderr
    # logs outlive the rig
    assert rig("logs", "daq1").returncode == 0


def test_node_death_is_detected_and_restarted_with_backoff(up):
    st = status()
    old = st["nodes"]["daq1"]["pid"]
    t_kill = time.monotonic()
    os.kill(old, signal.SIGKILL)
    st = wait_for(lambda s: s["nodes"]["daq1"]["restarts"] == 1 and s["nodes"]["daq1"]["state"] == "running",
                  60, "daq1 restarted")
    wait_members(["daq1"], 30, "daq1 back in the membership")
    row = st["nodes"]["daq1"]
    assert row["pid"] != old
    assert row["last_exit"]["signal"] == "SIGKILL" and row["last_exit"]["code"] is None
    # the configured backoff (0.5 s) was kept before the new start
    assert row["last_exit"]["t"] is not None
    assert time.monotonic() - t_kill >= 0.5
    assert st["nodes"]["core"]["restarts"] == 0 and st["nodes"]["core"]["state"] == "running"

    # the same through the control socket: a KILL "fault" is a death like any other
    r = rig("kill", "core")
    assert r.returncode == 0 and "SIGKILL sent" in r.stdout
    st = wait_for(lambda s: s["nodes"]["core"]["restarts"] == 1 and s["nodes"]["core"]["state"] == "running",
                  60, "core restarted")
    assert st["nodes"]["core"]["last_exit"]["signal"] == "SIGKILL"


def test_a_warm_standby_takes_a_dead_nodes_place_and_is_replaced(tmp_path):
    cfg = write_toy_config(tmp_path / "toy.toml", backoff=(2.0,), standby=("core", "daq1"))
    r = rig("up", "--config", str(cfg))
    assert r.returncode == 0, f"rig up failed: {r.stdout}{r.stderr}"
    try:
        st = wait_for(lambda s: all(s["nodes"][n]["standby"]["ready"] for n in ("core", "daq1")), 180,
                      "both standbys ready")
        assert st["nodes"]["quiet"]["standby"] is None  # not configured
        old, spare = st["nodes"]["daq1"]["pid"], st["nodes"]["daq1"]["standby"]["pid"]
        assert isinstance(spare, int) and spare != old and pid_alive(spare)
        t_kill = time.monotonic()
        os.kill(old, signal.SIGKILL)
        st = wait_for(lambda s: s["nodes"]["daq1"]["pid"] == spare and s["nodes"]["daq1"]["state"] == "running",
                      30, "daq1's standby running in its place")
        # no backoff (2 s configured) before the standby took over: it was told at once
        assert time.monotonic() - t_kill < 2.0 + 3.0
        row = st["nodes"]["daq1"]
        assert row["restarts"] == 1 and row["last_exit"]["signal"] == "SIGKILL"
        wait_members(["daq1"], 30, "daq1 back in the membership")
        st = wait_for(lambda s: s["nodes"]["daq1"]["standby"]["ready"], 180, "a new standby for daq1")
        assert st["nodes"]["daq1"]["standby"]["pid"] not in (old, spare)
        logs = rig("logs", "daq1", "-n", "200").stdout
        assert "a warm standby" in logs and "takes over" in logs and "ms after the takeover" in logs
        spares = [st["nodes"][n]["standby"]["pid"] for n in ("core", "daq1")]
    finally:
        force_down()
    for pid in spares:  # unused standbys go down with the rig
        assert not pid_alive(pid)


def test_a_standby_without_the_supervisor_socket_is_one_error_line(toy_config):
    p = subprocess.run([sys.executable, "-m", "rig.runtime", "--config", str(toy_config), "--node", "daq1",
                        "--standby"], capture_output=True, text=True, env=env(), timeout=60, stdin=subprocess.DEVNULL)
    assert p.returncode == 2
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "--standby needs the supervisor's socket" in err[0], p.stderr


def test_a_node_whose_metrics_writer_is_held_off_is_not_taken_for_a_hung_one(up):
    # the node's heartbeat file is written by its helper at SCHED_FIFO 1, which a busy machine can
    # hold off for seconds; the node's loop pulses on its own (rig.runtime.pulse)
    st = wait_for(lambda s: s["nodes"]["daq1"]["state"] == "running", 30, "daq1 running")
    node = st["nodes"]["daq1"]["pid"]
    kids = [int(k) for k in Path(f"/proc/{node}/task/{node}/children").read_text().split()]
    writers = [k for k in kids if b"-S" in Path(f"/proc/{k}/cmdline").read_bytes().split(b"\0")]
    assert len(writers) == 1, kids
    metrics = Path(st["run_dir"]) / "metrics" / "daq1.json"
    os.kill(writers[0], signal.SIGSTOP)
    try:
        t_end = time.monotonic() + 5.0  # longer than watchdog_s = 3
        while time.monotonic() < t_end:
            time.sleep(0.5)
        assert time.time() - metrics.stat().st_mtime > 4.0  # its metrics file did go stale
        st = status()
        assert st["nodes"]["daq1"]["restarts"] == 0 and st["nodes"]["daq1"]["pid"] == node, st["nodes"]["daq1"]
        assert st["nodes"]["daq1"]["state"] == "running"
    finally:
        os.kill(writers[0], signal.SIGCONT)


def test_stop_continue_is_not_a_death_but_a_hang_is(up):
    r = rig("kill", "daq1", "-s", "STOP")
    assert r.returncode == 0, r.stderr
    st = status()
    assert st["nodes"]["daq1"]["state"] == "stopped" and st["nodes"]["daq1"]["suspended"] is True
    assert {"node": "daq1", "source": "supervisor", "name": "stop", "signal": "SIGSTOP"} in st["faults"]
    # silent on the bus: the master drops it from the membership; the watchdog leaves it alone
    wait_for(lambda s: s["membership"].get("daq1") is False, 30, "daq1 out of the membership")
    t_end = time.monotonic() + 3.5  # longer than watchdog_s = 3
    while time.monotonic() < t_end:
        st = status()
        assert st["membership"]["daq1"] is False and st["nodes"]["daq1"]["state"] == "stopped"
        time.sleep(0.5)
    assert st["nodes"]["daq1"]["restarts"] == 0
    assert rig("kill", "daq1", "-s", "CONT").returncode == 0
    st = wait_for(lambda s: s["nodes"]["daq1"]["state"] == "running", 10, "daq1 continued")
    wait_members(["daq1"], 30, "daq1 back in the membership")
    assert st["nodes"]["daq1"]["restarts"] == 0 and st["faults"] == []

    # a SIGSTOP from outside the supervisor is a hung node: the watchdog restarts it
    pid = st["nodes"]["core"]["pid"]
    os.kill(pid, signal.SIGSTOP)
    st = wait_for(lambda s: s["nodes"]["core"]["restarts"] == 1 and s["nodes"]["core"]["state"] == "running",
                  60, "hung core restarted by the watchdog")
    assert "heartbeat" in (st["nodes"]["core"]["last_exit"] or {}).get("reason", "") or \
        st["nodes"]["core"]["pid"] != pid

    r = rig("kill", "quiet", "--restart")
    assert r.returncode == 0
    wait_for(lambda s: s["nodes"]["quiet"]["restarts"] == 1 and s["nodes"]["quiet"]["state"] == "running",
             60, "quiet restarted on request")
    bad = rig("kill", "qiet")
    assert bad.returncode == 2 and 'did you mean "quiet"?' in bad.stderr


KNOB = Path("/proc/sys/kernel/sched_rt_runtime_us")
#: the supervisor can turn the kernel's RT throttling off here (root, writable /proc)
CAN_UNTHROTTLE = os.geteuid() == 0 and os.access(KNOB, os.W_OK)


def rt_runtime() -> int | None:
    return int(KNOB.read_text()) if CAN_UNTHROTTLE else None


def test_a_killed_supervisor_takes_its_processes_along(up):
    from rig.rtthrottle import state_dir

    # the value the rig found, which it saved before it turned RT throttling off (none: it was off)
    saved = state_dir() / "saved"
    found = int(saved.read_text()) if CAN_UNTHROTTLE and saved.exists() else None
    st = status()
    pids = [n["pid"] for n in st["nodes"].values()] + [b["pid"] for b in st["brokers"].values()]
    os.kill(st["supervisor_pid"], signal.SIGKILL)
    deadline = time.monotonic() + 30
    alive = lambda: [p for p in pids if pid_alive(p)]  # noqa: E731
    while alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert alive() == []  # no orphans: every child dies with its supervisor
    r = rig("status")
    assert r.returncode == 2 and "is not up" in r.stderr
    # the socket, state and pid files it could not remove: `rig down` clears them, exit 0
    d = rig("down")
    assert d.returncode == 0 and "no supervisor" in d.stdout, d.stdout + d.stderr
    assert no_rig_files(Path(st["run_dir"])) == []
    # it could not put the kernel's RT throttling back either: `rig down` did (no rig holds it off)
    if found is not None:
        assert rt_runtime() == found and "RT throttling restored" in d.stdout, d.stdout
    again = rig("up", "--config", str(Path(st["config"])))
    assert again.returncode == 0, again.stderr


def test_two_rigs_side_by_side_and_up_twice_is_refused(tmp_path, toy_config):
    # the second rig's config asks for SocketCAN, which this machine lacks: --bus rigbus overrides it
    found = rt_runtime()
    sc = tmp_path / "socketcan.toml"
    sc.write_text(toy_config.read_text().replace('backend = "rigbus"', 'backend = "socketcan"'))
    a, b = "rig-a-" + os.environ["RIG_NAME"], "rig-b-" + os.environ["RIG_NAME"]
    try:
        ra = rig("up", "--config", str(toy_config), "--name", a)
        assert ra.returncode == 0, ra.stderr
        rb = rig("up", "--config", str(sc), "--name", b, "--bus", "rigbus")
        assert rb.returncode == 0, rb.stderr
        twice = rig("up", "--config", str(toy_config), "--name", a)
        assert twice.returncode == 2
        assert twice.stderr.count("\n") == 1 and f'error: rig "{a}" is already up (supervisor pid' in twice.stderr
        sa = wait_members(["core", "daq1"], 30, "rig a members", "--name", a)
        sb = wait_members(["core", "daq1"], 30, "rig b members", "--name", b)
        assert sa["supervisor_pid"] != sb["supervisor_pid"] and sa["run_dir"] != sb["run_dir"]
        assert sb["buses"]["dcs"]["backend"] == "rigbus" and sb["config"].endswith("rig.toml")
        assert not set(map(str, (n["pid"] for n in sa["nodes"].values()))) & set(map(str, (n["pid"] for n in sb["nodes"].values())))
        # one rig's death leaves the other alone
        os.kill(sa["nodes"]["core"]["pid"], signal.SIGKILL)
        wait_for(lambda s: s["nodes"]["core"]["restarts"] == 1 and s["nodes"]["core"]["state"] == "running",
                 60, "core of rig a restarted", "--name", a)
        assert status("--name", b)["nodes"]["core"]["restarts"] == 0
        if found is not None:  # RT throttling is off while either rig runs, as found after both
            assert rt_runtime() == -1
        assert rig("down", "--name", a).returncode == 0
        assert status("--name", b)["phase"] == "up"
        if found is not None:
            assert rt_runtime() == -1
        assert rig("down", "--name", b).returncode == 0
        assert rt_runtime() == found
    finally:
        force_down(a)
        force_down(b)


def test_up_names_the_node_that_failed_and_tears_down(tmp_path):
    extra = """
[nodes.broken]
impl = "toy_nodes:Broken"
buses = ["harness"]
rate_hz = 50.0
node_id = 0
"""
    cfg = write_toy_config(tmp_path / "broken.toml", extra_nodes=extra)
    r = rig("up", "--config", str(cfg))
    assert r.returncode == 1, r.stdout + r.stderr
    lines = r.stderr.splitlines()
    assert lines[0].startswith(f'error: rig "{os.environ["RIG_NAME"]}" did not come up')
    broken = [ln for ln in lines if ln.strip().startswith("broken")]
    assert broken and "failed" in broken[0] and "exited with code 2" in broken[0] and "broken on purpose" in broken[0]
    assert not any(ln.strip().startswith(("core", "daq1")) for ln in lines[1:])
    assert rig("status").returncode == 2


def test_up_timeout_names_the_node_missing_from_the_membership(tmp_path):
    # daq1 runs but never sends in its window: the master never sees it
    cfg = write_toy_config(tmp_path / "mute.toml", daq1_messages=(), up_timeout_s=10.0)
    t0 = time.monotonic()
    r = rig("up", "--config", str(cfg))
    assert r.returncode == 1, r.stdout + r.stderr
    assert time.monotonic() - t0 >= 10.0
    lines = r.stderr.splitlines()
    assert re.search(r"did not come up within up_timeout_s = 10 s: 1 of 5 processes not up; tearing it down$", lines[0])
    assert len(lines) == 2, lines
    assert re.fullmatch(r"  daq1 \(running pid \d+\): running, but not in the membership of time master core", lines[1])
    assert rig("status").returncode == 2


def test_foreground_up_stops_on_ctrl_c(toy_config):
    p = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "up", "--foreground", "--config", str(toy_config),
                          "--only", "core,daq1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        line = p.stdout.readline()
        assert " up in " in line, line + p.stderr.read() if p.poll() is not None else line
        st = status()
        assert set(st["nodes"]) == {"core", "daq1"} and set(st["brokers"]) == {"bus-dcs"}
        run_dir = Path(st["run_dir"])
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=30) == 0
        assert no_rig_files(run_dir) == []
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=30)
        p.stdout.close()
        p.stderr.close()


def test_bad_arguments_are_one_line():
    r = rig("up", "--only", "cor")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and 'did you mean "core"?' in r.stderr
    r = rig("up", "--bus", "rigbuss")
    assert r.returncode == 2 and 'did you mean "rigbus"?' in r.stderr
    r = rig("down", "--name", "nope")
    assert r.returncode == 2 and r.stderr.startswith('error: rig "nope" is not up')


def test_rigctl_brings_a_rig_up_and_down_for_a_library_caller(toy_config):
    """What a bench or a scenario calls: the environment passed, not set; the RunDir returned."""
    from rig import rigctl

    before = dict(os.environ)
    events = []
    rd = rigctl.up(toy_config, env=env(), progress=lambda ev, report: events.append((ev, report)))
    try:
        assert dict(os.environ) == before
        assert [ev for ev, _ in events] == ["ready"] and events[0][1]["ok"] is True
        assert rd.rig == os.environ["RIG_NAME"] and rd.supervisor_pid() == events[0][1]["pid"]
        st = rigctl.status(rd)
        assert st["phase"] == "up" and set(st["nodes"]) == {"core", "daq1", "quiet"}
        assert rigctl.control(rd, "ping")["rig"] == rd.rig
        with pytest.raises(rigctl.AlreadyUp):
            rigctl.up(toy_config, env=env())
    finally:
        s = rigctl.down(rd)
    assert s.supervisor and s.processes == 5 and not s.forced
    assert no_rig_files(rd.path) == [] and not pid_alive(events[0][1]["pid"])
