"""``rig vcan up`` / ``down`` on a kernel that has vcan (root): create, bring up, remove."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="rig vcan up/down need root")

NAMES = ("rigtest0", "rigtest1")


def run(argv):
    return subprocess.run(argv, capture_output=True, text=True, timeout=120)


def flags(name: str) -> int:
    return int(Path(f"/sys/class/net/{name}/flags").read_text(), 16)


def test_up_creates_and_down_removes(rig_cmd):
    try:
        r = run(rig_cmd("vcan", "up", *NAMES, "--txqueuelen", "500"))
        assert r.returncode == 0, r.stderr
        assert r.stdout.splitlines() == [f"{n}: created, up, txqueuelen 500" for n in NAMES]
        for n in NAMES:
            assert Path(f"/sys/class/net/{n}/type").read_text().strip() == "280"  # ARPHRD_CAN
            assert Path(f"/sys/class/net/{n}/tx_queue_len").read_text().strip() == "500"
            assert flags(n) & 0x1, f"{n} is not up"
        r = run(rig_cmd("vcan", "up", *NAMES))
        assert r.returncode == 0, r.stderr
        assert r.stdout.splitlines() == [f"{n}: up, txqueuelen 1000" for n in NAMES]
        r = run(rig_cmd("vcan", "down", *NAMES))
        assert r.returncode == 0, r.stderr
        assert r.stdout.splitlines() == [f"{n}: removed" for n in NAMES]
        assert not any(Path(f"/sys/class/net/{n}").exists() for n in NAMES)
        r = run(rig_cmd("vcan", "down", NAMES[0]))
        assert (r.returncode, r.stdout.strip()) == (0, f"{NAMES[0]}: not present")
    finally:
        for n in NAMES:
            if Path(f"/sys/class/net/{n}").exists():
                subprocess.run(["ip", "link", "delete", "dev", n], check=False)


def test_refuses_to_touch_other_interfaces(rig_cmd):
    for action in ("up", "down"):
        r = run(rig_cmd("vcan", action, "lo"))
        assert r.returncode == 2
        assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: lo: ")
        assert "not a vcan interface" in r.stderr
    assert flags("lo") & 0x1
