"""The core's resume after a hold (degraded_hold) goes on from the controller's own state.

``config/scenarios/a8-locked-hold.toml`` is Fig. 13 with A8 locked (F-hat 0.4) and a 150 ms
silence of daq2 at t = 5 s, 3 s after the pi_t step: the core loses pi_t, holds the demand and
resumes. The law's integrator holds the integral of the tracking error the plant really had
(the locked actuator's share included); rebuilding it from the held demand through the model
and F-hat, as a cold start does, made the loop run away (Wf +6.8 %, pi_t +2.5 %, n_h +1.5 %).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

ROOT = Path(__file__).resolve().parents[2]
#: fig13-a8-locked's steady state in lockstep (% of design), from its own run in the same test
CASES = ("fig13-a8-locked", "a8-locked-hold")


def _run(name: str, out: Path) -> dict:
    p = subprocess.run([sys.executable, "-m", "rig.cli.main", "run", "--lockstep",
                        str(ROOT / "config" / "scenarios" / f"{name}.toml"), "--json", str(out / f"{name}.json"),
                        "--report", str(out / name)], capture_output=True, text=True, timeout=600)
    assert p.returncode in (0, 1), p.stdout + p.stderr
    return json.loads((out / f"{name}.json").read_text())


@pytest.mark.timeout(900)
def test_the_loop_resumes_after_a_hold_as_if_there_had_been_none(tmp_path):
    base, hold = (_run(n, tmp_path) for n in CASES)
    assert hold["passed"], [c for c in hold["checks"] if not c["passed"]]
    a, b = base["figures"]["steady_state_pct"], hold["figures"]["steady_state_pct"]
    for k in ("wf", "a125", "pi_t", "nh"):
        assert abs(a[k] - b[k]) <= 0.1, (k, a[k], b[k])
    # the core did hold and resume: CORE_STATUS MODE went to degraded_hold and back to normal
    db = cantools.database.load_file(str(ROOT / "dbc" / "dcs.dbc"))
    msg = db.get_message_by_name("CORE_STATUS")
    rec = next((tmp_path / "a8-locked-hold").rglob("*.blf"))
    modes = []
    for m in can.BLFReader(str(rec)):
        if m.arbitration_id == msg.frame_id:
            modes.append((m.timestamp, str(msg.decode(m.data, decode_choices=True)["MODE"])))
    held = [t for t, mode in modes if mode == "degraded_hold"]
    assert held, sorted({mode for _, mode in modes})
    t0 = modes[0][0]
    assert 5.0 <= held[0] - t0 <= 6.0 and modes[-1][1] == "normal", (held[0] - t0, modes[-1])
