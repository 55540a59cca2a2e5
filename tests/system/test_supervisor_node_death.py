"""Node death on the whole rig (issue 6, item 5): killing any node is detected and the supervisor
restarts it; the rig stays up, and ``rig down`` leaves nothing behind.

The rig is the shipped configuration (config/rig.toml: the plant, the DAQ, actuator and core
nodes) on the embedded bus (``rig up --bus rigbus``), as real processes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from rig.processes import absolutise_paths, dump_toml

pytestmark = [pytest.mark.system, pytest.mark.slow, pytest.mark.timeout(600)]

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"


def rig(*args: str, timeout: float = 200.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout)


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


def status() -> dict:
    r = rig("status", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def wait_for(pred, timeout_s: float, what: str) -> dict:
    deadline = time.monotonic() + timeout_s
    st = status()
    while not pred(st):
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not seen within {timeout_s} s; last status: {json.dumps(st)[:4000]}")
        time.sleep(0.5)
        st = status()
    return st


def shipped_config(tmp_path: Path, standby: bool = False, **supervisor) -> Path:
    """The shipped configuration with [supervisor] keys replaced (file names made absolute) and
    every node's ``standby`` set as given."""
    data = absolutise_paths(tomllib.loads(CONFIG.read_text()), CONFIG.parent)
    data["supervisor"].update(supervisor)
    for nc in data["nodes"].values():
        nc["standby"] = standby
    p = tmp_path / "rig.toml"
    p.write_text(dump_toml(data))
    return p


@pytest.mark.parametrize("standby", [False, True], ids=["cold", "warm-standby"])
def test_killing_any_node_is_detected_and_restarted(tmp_path, standby):
    # seven Python node processes on a machine shared with other work: allow them time to come up
    cfg = shipped_config(tmp_path, standby, up_timeout_s=120.0)
    r = rig("up", "--config", str(cfg), "--bus", "rigbus")
    assert r.returncode == 0, r.stdout + r.stderr
    spares: list[int] = []
    prio = {n: int(nc.get("rt_priority", 0)) for n, nc in tomllib.loads(cfg.read_text())["nodes"].items()}
    try:
        st = status()
        nodes = list(st["nodes"])
        assert set(nodes) >= {"core", "daq1", "daq2", "act_wf", "act_a8", "act_a125", "plant"}
        scheduled = [n for n in nodes if st["nodes"][n]["scheduled"]]
        for name in nodes:
            if standby:  # each node's standby is up and waiting before its node dies
                wait_for(lambda s, name=name: (s["nodes"][name]["standby"] or {}).get("ready"), 120,
                         f"{name}'s warm standby ready")
            before = status()["nodes"][name]
            assert before["state"] == "running", (name, before)
            if standby and prio.get(name) and os.sched_getscheduler(before["pid"]) == os.SCHED_FIFO:
                # built, the standby waits (blocked) at its node's own priority, so that the word to
                # take over wakes it at once, not behind every process that wants a CPU
                sb = before["standby"]["pid"]
                assert (os.sched_getscheduler(sb), os.sched_getparam(sb).sched_priority) == \
                    (os.SCHED_FIFO, prio[name]), (name, sb)
            os.kill(before["pid"], signal.SIGKILL)
            st = wait_for(lambda s, name=name, before=before: s["nodes"][name]["restarts"] == before["restarts"] + 1
                          and s["nodes"][name]["state"] == "running", 120, f"{name} restarted")
            row = st["nodes"][name]
            assert row["pid"] != before["pid"]
            assert row["last_exit"]["signal"] == "SIGKILL", row
            if standby:  # the standby took its place, and its own last line is not the dead node's
                assert row["pid"] == before["standby"]["pid"], (name, before["standby"], row)
                spares.append(row["pid"])
            else:
                assert before["standby"] is None
            if name in scheduled:
                # back on the bus: the time master hears it in its slot again
                wait_for(lambda s, name=name: s["membership"].get(name) is True, 120, f"{name} back in the membership")
        st = status()
        assert all(st["nodes"][n]["restarts"] == 1 for n in nodes), {n: st["nodes"][n]["restarts"] for n in nodes}
        if standby:  # and each has a new one again
            st = wait_for(lambda s: all((s["nodes"][n]["standby"] or {}).get("ready") for n in nodes), 120,
                          "a new standby for every node")
            spares += [st["nodes"][n]["standby"]["pid"] for n in nodes]
        assert st["phase"] == "up" and st["time_master"] in scheduled
        run_dir = Path(st["run_dir"])
    finally:
        down = force_down()
    assert down.returncode == 0, down.stderr
    assert sorted(p.name for pat in ("*.sock", "*.pid", "supervisor.json") for p in run_dir.glob(pat)) == []
    from rig.supervisor import pid_alive

    assert [p for p in spares if pid_alive(p)] == []
