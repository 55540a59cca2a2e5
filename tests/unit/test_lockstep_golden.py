"""Golden lockstep recording: the frames of the Fig. 13 scenario's lockstep twin, to the bit.

The lockstep harness is made faster (``rig campaign`` lives on its speed), but its frames must
stay the same: every frame's bus, delivery time (to the nanosecond), identifier and bytes (DBC
scaling, E2E counter and CRC, SecOC MAC, the schedule's timing). The fixture
(``tests/golden/lockstep/fig13-fault-free.json``) was recorded before the speed work; it holds a
SHA-256 per 100 ms of simulated time per bus (so that a difference is located in time) and the
frame counts. To accept an intended change of the frames, regenerate it with
``RIG_UPDATE_GOLDEN=1 python -m pytest tests/unit/test_lockstep_golden.py`` and say why in the
commit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path

from rig import scenario as scn
from rig.config import load_config

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "golden" / "lockstep" / "fig13-fault-free.json"
UPDATE = os.environ.get("RIG_UPDATE_GOLDEN") == "1"
#: Simulated seconds of the scenario recorded (the setpoint step is at 2 s).
DURATION_S = 3.0
BUCKET_S = 0.1


def _digest() -> dict:
    sc = scn.load_scenario(ROOT / "config" / "scenarios" / "fig13-fault-free.toml")
    sc = dataclasses.replace(sc, scenario=dataclasses.replace(sc.scenario, duration_s=DURATION_S))
    logging.getLogger("rig.runtime").setLevel(logging.ERROR)
    drv = scn.LockstepDriver(load_config(ROOT / "config" / "rig.toml"), seed=sc.scenario.seed)
    hashes: dict[str, dict[int, hashlib._Hash]] = {}
    counts: dict[str, int] = {}

    def rec(bus: str, t: float, msg) -> None:
        counts[bus] = counts.get(bus, 0) + 1
        h = hashes.setdefault(bus, {})
        k = int(t / BUCKET_S)
        if k not in h:
            h[k] = hashlib.sha256()
        h[k].update(f"{round(t * 1e9)} {msg.arbitration_id:x} {int(msg.is_extended_id)} {bytes(msg.data).hex()}\n"
                    .encode())

    drv.ls.add_recorder(rec)
    res = scn.run(sc, drv)
    return {"scenario": sc.name, "duration_s": DURATION_S, "bucket_s": BUCKET_S, "counts": counts,
            "passed": res.passed,
            "buckets": {bus: {str(k): v.hexdigest()[:16] for k, v in sorted(h.items())} for bus, h in hashes.items()}}


def test_lockstep_frames_are_as_recorded():
    got = _digest()
    if UPDATE:
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(GOLDEN.read_text())
    assert got["counts"] == want["counts"]
    for bus, buckets in want["buckets"].items():
        bad = [k for k, v in buckets.items() if got["buckets"][bus].get(k) != v]
        assert not bad, (f"bus {bus}: frames differ from the recording in {len(bad)} of {len(buckets)} "
                         f"buckets of {BUCKET_S:g} s, first at t = {int(bad[0]) * BUCKET_S:.1f} s")
    assert got["passed"] == want["passed"]
