"""Closed loop in the lockstep harness: plant + DAQ + actuator + core nodes on simulated buses.

The paper's HIL case (Fig. 13), shortened: the core starts bumplessly, at t = 1 s the operator
commands pi_t +1.85 % while holding n_h, once fault-free (F-hat = I) and once with the A8 piston
locked in place and F-hat = diag(1, 0.4, 1) set by MON_CMD. Every frame goes through the DBC
(E2E, SecOC), the time-triggered schedule and the runtime shells (:mod:`rig.lockstep`).

The steady state is checked against the physics of the design model, computed here from
[controller] (not copied numbers): fault-free, the allocation's command for v = -A x*; locked,
the two working actuators alone must produce -A x*.

HIL_EPSILON: the SMC boundary layer. The rig's loop has about 40 ms more lag than the ideal
sampled loop (servo bandwidth ~30 rad/s, 10 ms TT cycle, sensor lags); with the configured
[controller].epsilon below about 0.05 the fault-free run keeps oscillating (pi_t +-0.5 % around
its setpoint after 4 s), so the test runs with 0.1, the value these runs need.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from rig.config import load_config
from rig.lockstep import Lockstep

ROOT = Path(__file__).resolve().parents[2]
HIL_EPSILON = 0.1
T_CMD = 1.0
T_SETTLE = 4.0  # pi_t within 5 % of the step this long after the command
STEP_PCT = 1.85


def config():
    raw = tomllib.loads((ROOT / "config" / "rig.toml").read_text())
    raw["controller"]["epsilon"] = max(raw["controller"].get("epsilon", 0.0), HIL_EPSILON)
    return load_config(ROOT / "config" / "rig.toml", data=raw)


def expected_steady_state(cfg, locked: bool) -> np.ndarray:
    """% changes of Wf, A8, A125 that hold x* = [0, 0.1] in the design model."""
    c = cfg.controller
    A, B = np.array(c.model_a), np.array(c.model_b)
    x = np.array([0.0, STEP_PCT / c.norm_unit_pct])
    v = -A @ x
    if locked:
        u = np.zeros(3)
        u[[0, 2]] = np.linalg.solve(B[:, [0, 2]], v)
    else:
        W = np.diag(c.weights)
        u = W @ B.T @ np.linalg.solve(B @ W @ B.T, v)  # eq. 34-35 with F-hat = I
    return u * c.norm_unit_pct


@pytest.mark.slow
@pytest.mark.parametrize("case", ["fault_free", "a8_locked"])
def test_pi_t_step_settles_in_the_closed_loop(case):
    locked = case == "a8_locked"
    cfg = config()
    ls = Lockstep(cfg, seed=3)
    plant, core = ls.nodes["plant"], ls.nodes["core"]
    if locked:
        ls.at(0.3, lambda: plant.inject("lock", "a8"))
        ls.at(0.5, lambda: ls.send("MON_CMD", {"CMD": 3, "FHAT_ACT": 1, "FHAT_OBSERVER": 0, "FHAT_VALUE": 0.4}))
    ls.at(T_CMD, lambda: ls.send("MON_CMD", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": STEP_PCT}))
    e = cfg.plant.engine
    unit = e.unit_fraction * 100.0
    design = np.array([e.wf_design_kg_s, e.a8_design_m2, e.a125_design_m2])
    rows, modes, a8_health = [], set(), set()
    t_end = T_CMD + T_SETTLE + 0.5
    t = 0.0
    while t < t_end - 1e-9:
        t = round(t + 0.01, 6)
        ls.run_until(t)
        eng = plant.engineering()
        x = plant.x_norm
        u = np.array([eng["wf_kg_s"], eng["a8_m2"], eng["a125_m2"]]) / design * 100.0 - 100.0
        rows.append((t, x[0] * unit, x[1] * unit, *u))
        if t > 0.2:
            modes.add(core.mode)
        a8_health.add(ls.nodes["act_a8"].health)
    R = np.array(rows)
    st = core.status()
    # the start was bumpless and the core never lost its data
    assert st["starts"] == 1 and modes == {"normal"}
    assert st["commands"]["results"] == {"accepted": 2 if locked else 1}
    if locked:
        assert st["fhat"] == pytest.approx([1.0, 0.4, 1.0])
        assert "lock_in_place" in a8_health
    # n_h held within +-0.5 % of design throughout; pi_t settled within 5 % of the step
    assert np.abs(R[:, 1]).max() < 0.5
    late = R[R[:, 0] >= T_CMD + T_SETTLE]
    assert np.abs(late[:, 2] - STEP_PCT).max() < 0.05 * STEP_PCT
    # steady-state actuator changes against the design model's physics, within 5 % of each
    ss = late[:, 3:].mean(axis=0)
    want = expected_steady_state(cfg, locked)
    for got, exp, name in zip(ss, want, ("wf", "a8", "a125")):
        if exp == 0.0:
            assert abs(got) < 0.05, name  # the locked A8 does not move
        else:
            assert abs(got - exp) < 0.05 * abs(exp), (name, got, exp)
    # every node kept its slots
    for n in ls.nodes:
        assert ls.metrics(n)["lost_slots"] == 0, n
