"""The FMU plant live: ``rig fmu build``, then a reduced real rig on it (``rig up --only plant,daq1
--bus rigbus --config build/rig-fmu.toml``): the plant process steps the FMU inside its TET, and
an FMU whose ``doStep`` fails mid-run is a plant fault (PLANT_STATUS FAULT_MASK bit 0, the reason
in the status and the log) while every process keeps running."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("fmpy")

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]


def rig(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def ok(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 0, f"exit {r.returncode}\nstdout: {r.stdout}\nstderr: {r.stderr}"
    assert "Traceback" not in r.stderr
    return r.stdout


def run_dir() -> Path:
    return Path(os.environ["RIG_RUN_ROOT"]) / os.environ["RIG_NAME"]


def plant_status() -> dict:
    return json.loads((run_dir() / "metrics" / "plant.json").read_text())["status"]


def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            v = pred()
        except (OSError, ValueError, KeyError):
            v = None
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not seen within {timeout_s} s")
        time.sleep(0.2)


@pytest.fixture
def fmu_up(tmp_path):
    out = ok(rig("fmu", "build", "-o", str(tmp_path / "engine.fmu"), "--config", str(ROOT / "config" / "rig.toml")))
    assert "fmpy validate: no problems" in out
    r = rig("up", "--only", "plant,daq1", "--bus", "rigbus", "--config", str(tmp_path / "rig-fmu.toml"), timeout=180)
    try:
        assert r.returncode == 0, r.stdout + r.stderr
        yield tmp_path
    finally:
        d = rig("down")
        if d.returncode != 0:  # the CLI itself failed: stop the supervisor directly
            from rig.supervisor import supervisor_pid

            pid = supervisor_pid(run_dir())
            if pid and pid > 0:
                os.kill(pid, signal.SIGTERM)
                deadline = time.monotonic() + 30
                while supervisor_pid(run_dir()) is not None and time.monotonic() < deadline:
                    time.sleep(0.1)


def test_the_fmu_plant_runs_live_and_a_failing_dostep_is_a_plant_fault(fmu_up):
    eng = wait_for(lambda: plant_status()["engine_model"]["step_calls"] > 1000 and plant_status()["engine_model"],
                   30, "the plant stepping its FMU")
    assert eng["model"] == "fmu" and eng["fmi_version"] == "2.0" and eng["failure"] is None
    assert eng["step_us_mean"] > 0  # the FMU's step is timed inside the plant's step (its TET)
    st = json.loads(ok(rig("status", "--json")))
    plant = st["nodes"]["plant"]
    assert plant["state"] == "running" and plant["tet_us"]["p50"] is not None

    # what the engine sees of the fuel flow drifts below zero: the FMU refuses the step
    ok(rig("fault", "inject", "drift", "wf", "-0.3"))
    why = wait_for(lambda: plant_status()["engine_model"]["failure"], 30, "the FMU failing")
    assert "doStep" in why and "fuel flow >= 0" in why
    fs = wait_for(lambda: (lambda s: s if s["plant_status"]["fault_mask"] & 1 else None)(
        json.loads(ok(rig("fault", "status", "--json")))), 10, "PLANT_STATUS FAULT_MASK bit 0")
    assert any(r["fault"] == "engine_model" and r["target"] == "engine" and r["detail"] == why for r in fs["faults"])
    assert "bit 0" in fs["plant_status"]["faults"]
    st = json.loads(ok(rig("status", "--json")))
    assert any(f.get("fault") == "engine_model" and f.get("reason") == why and f["source"] == "node"
               for f in st["faults"] if f["node"] == "plant")
    for node in ("plant", "daq1"):  # nothing crashed or restarted; the plant keeps its period
        assert st["nodes"][node]["state"] == "running" and st["nodes"][node]["restarts"] == 0, st["nodes"][node]
    steps = plant_status()["steps"]
    wait_for(lambda: plant_status()["steps"] > steps + 500, 10, "the plant stepping on")
    log = (run_dir() / "logs" / "plant.log").read_text()
    assert log.count("plant engine failed") == 1 and "fuel flow >= 0" in log
