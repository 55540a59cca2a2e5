"""A short whole-rig run on real SocketCAN: DCS on vcan0, harness on vcan1.

``rig up --bus socketcan`` with a slower configuration that suits the VM (where Python is about
15x slower) must reach full membership; a ``rig cmd setpoint --pi-t +1.85%`` step must then move
the measured pressure ratio (DAQ_GASPATH.PI_T on vcan0) towards the new setpoint, while harness
frames flow on vcan1. The bounds are loose on purpose: this checks that the loop closes over real
SocketCAN, not how well (the system tests on the embedded bus do that).
"""

from __future__ import annotations

import json
import re
import statistics
import subprocess
import time
from pathlib import Path

import cantools
import pytest

from vcanutil import open_vcan

VCAN1 = Path("/sys/class/net/vcan1")
STEP_FRACTION = 0.0185
#: Node step rates in the VM (the shipped config runs nodes at 500 Hz, the plant at 1 kHz).
NODE_RATE_HZ = 100.0
PLANT_RATE_HZ = 200.0


def missing_subcommands(names: list[str]) -> list[str]:
    from rig.cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return [n for n in names if n not in sub.choices]


def slow_config(project_root: Path, tmp_path: Path) -> Path:
    """config/rig.toml with slower node rates, a longer `rig up` wait and absolute DBC paths."""
    text = (project_root / "config" / "rig.toml").read_text()
    text = re.sub(r'(?m)^(dbc\s*=\s*)"\.\./dbc/', lambda m: f'{m.group(1)}"{project_root}/dbc/', text)
    text = re.sub(r"(?m)^rate_hz\s*=\s*1000\.0\s*$", f"rate_hz = {PLANT_RATE_HZ}", text)
    text = re.sub(r"(?m)^rate_hz\s*=\s*500\.0\s*$", f"rate_hz = {NODE_RATE_HZ}", text)
    text = re.sub(r"(?m)^up_timeout_s\s*=.*$", "up_timeout_s = 240.0", text)
    text = re.sub(r"(?m)^watchdog_s\s*=.*$", "watchdog_s = 20.0", text)
    out = tmp_path / "rig-vm.toml"
    out.write_text(text)
    return out


def run(argv, timeout_s=300.0):
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)


def pi_t_samples(bus, msg, duration_s: float) -> list[float]:
    vals = []
    deadline = time.monotonic() + duration_s
    while (left := deadline - time.monotonic()) > 0:
        m = bus.recv(min(left, 1.0))
        if m is not None and m.arbitration_id == msg.frame_id:
            try:
                vals.append(float(msg.decode(bytes(m.data), decode_choices=False)["PI_T"]))
            except (ValueError, KeyError, cantools.database.errors.DecodeError):
                continue
    return vals


@pytest.mark.skipif(not VCAN1.exists(), reason="no vcan1 (the harness bus)")
def test_whole_rig_on_vcan_closes_the_loop(rig_cmd, project_root, tmp_path):
    missing = missing_subcommands(["up", "status", "down", "cmd"])
    if missing:
        pytest.skip(f"rig {', '.join(missing)} (issues 6 and 7) not there yet")
    cfg = slow_config(project_root, tmp_path)
    r = run(rig_cmd("config", "check", str(cfg)))
    assert r.returncode == 0, f"the slowed configuration does not load: {r.stderr.strip()}"
    db = cantools.database.load_file(str(project_root / "dbc" / "dcs.dbc"))
    harness = cantools.database.load_file(str(project_root / "dbc" / "harness.dbc"))
    gaspath = db.get_message_by_name("DAQ_GASPATH")
    dcs = open_vcan("vcan0", can_filters=[{"can_id": gaspath.frame_id, "can_mask": 0x7FF, "extended": False}])
    hs = open_vcan("vcan1")
    up = None
    try:
        up = run(rig_cmd("up", "--config", str(cfg), "--bus", "socketcan"), timeout_s=300.0)
        assert up.returncode == 0, f"rig up failed: {up.stderr.strip()[-800:]}"
        st = run(rig_cmd("status", "--json"), timeout_s=120.0)
        assert st.returncode == 0, st.stderr
        status = json.loads(st.stdout)
        membership = status["membership"]
        assert membership and all(membership.values()), f"membership not full: {membership}"
        hs_ids = {m.frame_id for m in harness.messages}
        seen_hs = set()
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and len(seen_hs) < 2:
            m = hs.recv(1.0)
            if m is not None and m.arbitration_id in hs_ids:
                seen_hs.add(m.arbitration_id)
        assert len(seen_hs) >= 2, f"harness traffic on vcan1: saw only {sorted(seen_hs)}"
        before = pi_t_samples(dcs, gaspath, 5.0)
        assert len(before) >= 10, f"DAQ_GASPATH on vcan0: {len(before)} frames in 5 s"
        base = statistics.mean(before[len(before) // 2 :])
        cmd = run(rig_cmd("cmd", "setpoint", "--pi-t", "+1.85%"), timeout_s=120.0)
        assert cmd.returncode == 0, f"rig cmd setpoint refused or failed: {cmd.stdout.strip()} {cmd.stderr.strip()}"
        target = base * (1 + STEP_FRACTION)
        reached = None
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            window = pi_t_samples(dcs, gaspath, 2.0)
            if window and statistics.mean(window) >= base + 0.5 * (target - base):
                reached = statistics.mean(window)
                break
        assert reached is not None, f"PI_T did not rise towards {target:.4f} from {base:.4f} within 60 s"
        assert reached <= base + 2.0 * (target - base), f"PI_T overshot: {reached:.4f} for a step from {base:.4f} to {target:.4f}"
        print(f"whole rig on vcan0/vcan1: PI_T {base:.4f} -> {reached:.4f} (target {target:.4f})")
    finally:
        down = run(rig_cmd("down"), timeout_s=120.0)
        dcs.shutdown()
        hs.shutdown()
        if up is not None and up.returncode == 0:
            assert down.returncode == 0, f"rig down failed: {down.stderr.strip()}"
