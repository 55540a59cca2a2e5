"""The paper's HIL case on the whole rig (issue 6, item 5), with real processes on the embedded bus.

Fig. 13: at t = 2 s, command pi_t +1.85 % while holding n_h; once fault-free with F-hat = I,
once with A8 locked in place (F = diag(1, 0, 1)) and F-hat = diag(1, 0.4, 1). In both runs pi_t
settles within 5 % of the step by 4 s after the command and n_h stays within ±0.5 % of design;
the steady-state changes of Wf, A8 and A125 match the same scenario in the lockstep harness
within 5 % of each value. Then the online observer: a loss of effectiveness f = 0.5 on A8,
excited by a pi_t step, is reconstructed by the core (F-hat_A8 = 0.5 ± 0.1 within 3 s, read
from CORE_STATUS).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from rig import scenario as scn
from rig.config import load_config
from rig.paths import rig_name

pytestmark = [pytest.mark.system, pytest.mark.timeout(400)]

ROOT = Path(__file__).resolve().parents[2]
SCEN = ROOT / "config" / "scenarios"


def run_both(name: str, tmp_path: Path):
    sc = scn.load_scenario(SCEN / f"{name}.toml")
    cfg = load_config(ROOT / "config" / "rig.toml")
    ls = scn.run(sc, scn.LockstepDriver(cfg, seed=sc.scenario.seed))
    hil = scn.run(sc, scn.LiveDriver(cfg, rig_name(None) + "-" + name.split("-")[-1], bus="rigbus",
                                     record=tmp_path / "hil.log"))
    return sc, ls, hil


def describe(r: scn.Result) -> str:
    return "; ".join(f"{c.name}: {'ok' if c.passed else 'FAIL'} {c.value}" for c in r.checks)


@pytest.mark.parametrize("name", ["fig13-fault-free", "fig13-a8-locked"])
def test_fig13_hil_matches_lockstep(name, tmp_path):
    sc, ls, hil = run_both(name, tmp_path)
    for r in (ls, hil):
        settle = next(c for c in r.checks if c.kind == "settle")
        band = next(c for c in r.checks if c.kind == "band" and "n_h" in c.name)
        assert settle.passed, f"{r.mode}: {describe(r)}"
        assert band.passed, f"{r.mode}: {describe(r)}"
    h, lk = hil.figures["steady_state_pct"], ls.figures["steady_state_pct"]
    for k in ("wf", "a8", "a125"):
        assert h[k] is not None and lk[k] is not None, (k, h, lk)
        # within 5 % of each value; a value at zero (the locked A8) within 0.1 % of design
        assert abs(h[k] - lk[k]) <= max(0.05 * abs(lk[k]), 0.1), f"{k}: HIL {h[k]:+.3f} vs lockstep {lk[k]:+.3f}"
    # the recording holds both buses' traffic, in candump -L format
    text = (tmp_path / "hil.log").read_text()
    assert " dcs 010#" in text and " harness 080#" in text


def test_online_observer_reconstructs_a8_loss(tmp_path):
    sc = scn.load_scenario(SCEN / "a8-observer.toml")
    cfg = load_config(ROOT / "config" / "rig.toml")
    hil = scn.run(sc, scn.LiveDriver(cfg, rig_name(None) + "-obs", bus="rigbus"))
    c = next(c for c in hil.checks if c.name.startswith("F-hat_A8"))
    assert c.passed, describe(hil)
    t, v = hil.trace.signal("fhat_a8")
    assert len(t) > 100  # read from CORE_STATUS frames on the bus
