"""Bad input on a running rig: seeded random frames into both buses (issue 9, item 2).

The shipped rig (config/rig.toml: plant, DAQ, actuator and core nodes, ``rig up --bus rigbus``)
holds its design point. Two ``rig fuzz`` processes (one per bus, :mod:`rig.fuzz`) then send
frames at a target of 1,000 per second each (2,000 in all): random ids, DLCs and payloads, ids
of the DBC with a bad CRC, a bad alive counter (the real payload, the counter repeated or
skipped) or a bad length, forged MACs on MON_CMD and TEST_CMD, and replays. Throughout:

- no node crashes: the supervisor restarted nothing, every pid is the same, no node's step
  raised;
- the rejection counters rise (metrics files: rx crc, counter, length, auth; refused commands;
  the core's bad_mac answers; the plant's refused TEST_CMDs);
- pi_t holds: every DAQ_GASPATH.PI_T on the bus that passes its checks is within +-1 % of design,
  and so is the plant's own pi_t;
- no forged command got through: the setpoints are unchanged and no fault is active.

The rate actually reached depends on the machine (the senders share 2 cores with the rig); it
is printed, and only a generous floor is asserted. A 3 s run is the quick variant; the issue's
30 s run is marked slow.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import can
import pytest

from rig import paths
from rig.dbc import Codec
from rig.processes import absolutise_paths, dump_toml

pytestmark = [pytest.mark.system, pytest.mark.timeout(600)]

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"
DCS = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
NODES = ("core", "daq1", "daq2", "act_wf", "act_a8", "act_a125", "plant")
RATE_HZ = 1000.0  # per bus


def rig(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def force_down() -> subprocess.CompletedProcess:
    """``rig down``; if the CLI fails, SIGTERM the supervisor directly."""
    r = rig("down")
    if r.returncode not in (0, 2) or "Traceback" in r.stderr:
        from rig.supervisor import supervisor_pid

        d = paths.run_dir(create=False)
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


def metrics(node: str) -> dict:
    return json.loads((paths.run_dir(create=False) / "metrics" / f"{node}.json").read_text())


def shipped_config(tmp_path: Path) -> Path:
    data = absolutise_paths(tomllib.loads(CONFIG.read_text()), CONFIG.parent)
    # seven Python nodes on a 2-core machine shared with other work: allow them time to come up,
    # and do not take a node starved of CPU for a few seconds for a hung one (that is the
    # watchdog's business, tested elsewhere; here a restart would mean a crash)
    data["supervisor"]["up_timeout_s"] = 120.0
    data["supervisor"]["watchdog_s"] = 15.0
    p = tmp_path / "rig.toml"
    p.write_text(dump_toml(data))
    return p


class PiTWatch:
    """DAQ_GASPATH.PI_T as the core sees it: frames on dcs that pass their E2E checks."""

    def __init__(self):
        gas = DCS.message("DAQ_GASPATH").frame_id
        self.bus = can.Bus(interface="rigbus", channel="dcs",
                           can_filters=[{"can_id": gas, "can_mask": 0x7FF, "extended": False}])
        self.samples: list[tuple[float, float, bool]] = []
        self.rejected = 0
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            m = self.bus.recv(0.1)
            if m is None or m.is_error_frame:
                continue
            d = DCS.decode(m)
            if d.status == "ok" and d.name == "DAQ_GASPATH":
                self.samples.append((m.timestamp, d.signals["PI_T"], bool(d.signals["PI_T_VALID"])))
            else:
                self.rejected += 1

    def close(self) -> None:
        self.stop.set()
        self.t.join(5)
        self.bus.shutdown()


def _rx(m: dict) -> dict:
    return {k: m["rx"][k] for k in ("crc", "counter", "length", "auth")}


def fuzz_the_running_rig(tmp_path: Path, seconds: float) -> dict:
    cfg = shipped_config(tmp_path)
    up = rig("up", "--config", str(cfg), "--bus", "rigbus")
    assert up.returncode == 0, up.stdout + up.stderr
    procs: list[subprocess.Popen] = []
    watch = None
    try:
        design = tomllib.loads(CONFIG.read_text())["plant"]["engine"]["pi_t_design"]
        # the rig settles on its design point before the fuzzing starts (the core in normal mode:
        # on a machine loaded by other work it may hold for a while first)
        time.sleep(3.0)
        deadline = time.monotonic() + 90
        while metrics("core")["status"]["mode"] != "normal":
            assert time.monotonic() < deadline, f"the core never reached normal mode: {metrics('core')['status']}"
            time.sleep(0.5)
        before_st = status()
        before = {n: metrics(n) for n in NODES}
        watch = PiTWatch()
        t0 = time.time()
        for i, bus in enumerate(("dcs", "harness")):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "rig.cli.main", "fuzz", bus, "--rate", str(RATE_HZ), "--duration", str(seconds),
                 "--seed", str(100 + i), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT))
        sent = {}
        for bus, p in zip(("dcs", "harness"), procs):
            out, err = p.communicate(timeout=seconds + 180)
            assert p.returncode == 0, err
            sent[bus] = json.loads(out)
        t1 = time.time()
        time.sleep(1.5)  # metrics files are rewritten 4 times a second
        watch.close()
        after_st = status()
        after = {n: metrics(n) for n in NODES}
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
        if watch is not None and not watch.stop.is_set():
            watch.close()
        down = force_down()
    assert down.returncode == 0, down.stderr

    # ---- no node crashed
    for n in NODES:
        b, a = before_st["nodes"][n], after_st["nodes"][n]
        assert a["state"] == "running" and a["restarts"] == b["restarts"] == 0 and a["pid"] == b["pid"], (n, b, a)
        assert after[n]["pid"] == before[n]["pid"], n
        assert after[n]["counts"]["step_errors"] == 0, (n, after[n]["counts"])
        assert after[n]["counts"]["steps"] > before[n]["counts"]["steps"], n
    # ---- rejection counters rose
    rej = {n: {k: _rx(after[n])[k] - _rx(before[n])[k] for k in ("crc", "counter", "length", "auth")} for n in NODES}
    refused = {n: after[n]["counts"]["cmd_refused"] - before[n]["counts"]["cmd_refused"] for n in NODES}
    for n in NODES:
        assert rej[n]["auth"] > 0 and refused[n] > 0, (n, rej[n], refused[n])  # forged TEST_CMDs reach every node
        assert rej[n]["length"] > 0 and rej[n]["counter"] > 0, (n, rej[n])
        if n != "plant":  # the plant is on the harness only, which has no CRC
            assert rej[n]["crc"] > 0, (n, rej[n])
    core_b, core_a = before["core"]["status"], after["core"]["status"]
    bad_mac = core_a["commands"]["results"].get("bad_mac", 0) - core_b["commands"]["results"].get("bad_mac", 0)
    assert bad_mac > 0 and "accepted" not in core_a["commands"]["results"], core_a["commands"]
    assert core_a["setpoints"] == core_b["setpoints"] == {"nh_dpct": 0.0, "pi_t_dpct": 0.0}
    assert core_a["mode"] in ("normal", "degraded_hold"), core_a["mode"]
    plant_refused = after["plant"]["status"]["refused_by_reason"].get("bad_status", 0) - \
        before["plant"]["status"]["refused_by_reason"].get("bad_status", 0)
    assert plant_refused > 0 and after["plant"]["status"]["active_faults"] == 0, after["plant"]["status"]
    # ---- pi_t held its band
    # (a sample the DAQ flags invalid, PI_T_VALID = 0 with PI_T = 0, is not a measurement: the core
    # holds on it; the DAQ flags its input when the fuzzed harness frames hit its checks)
    during = [s for s in watch.samples if t0 <= s[0] <= t1]
    valid = [v for _, v, ok in during if ok]
    assert len(valid) > 0.3 * 100 * (t1 - t0), f"only {len(valid)} valid DAQ_GASPATH frames in {t1 - t0:.1f} s"
    worst = max(abs(v / design - 1.0) for v in valid)
    assert worst < 0.01, f"pi_t left +-1 % of design: worst {worst * 100:.3f} %"
    plant_pi_t = after["plant"]["status"]["engine"]["pi_t"]
    assert abs(plant_pi_t / design - 1.0) < 0.01, plant_pi_t
    # ---- the load reached (sanity floor only: the senders share the machine with the rig)
    rate = sum(s["total"] / max(s["duration_s"], 1e-9) for s in sent.values())
    assert rate > 0.1 * 2 * RATE_HZ, json.dumps({b: {"total": x["total"], "duration_s": x["duration_s"],
                                                     "late_s_max": x["late_s_max"]} for b, x in sent.items()})
    lost = {n: after[n]["lost_slots"] - before[n]["lost_slots"] for n in NODES}
    report = {"seconds": round(t1 - t0, 2), "rate_hz": round(rate), "sent": {b: s["sent"] for b, s in sent.items()},
              "rejected": rej, "cmd_refused": refused, "core_bad_mac": bad_mac, "plant_refused": plant_refused,
              "pi_t_worst_pct": round(worst * 100, 4), "pi_t_samples": len(during), "pi_t_invalid": len(during) - len(valid), "lost_slots": lost,
              "core_mode": core_a["mode"]}
    print("\nbad input:", json.dumps(report, sort_keys=True))
    return report


def test_random_frames_for_3_s_no_crash_counted_pi_t_held(tmp_path):
    fuzz_the_running_rig(tmp_path, 3.0)


@pytest.mark.slow
def test_random_frames_at_2000_per_s_for_30_s(tmp_path):
    fuzz_the_running_rig(tmp_path, 30.0)
