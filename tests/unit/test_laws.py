"""Control laws and the Controller (nodes.core.laws, nodes.core.controller)."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.core.controller import Controller
from nodes.core.design import smc_design
from nodes.core.laws import ETA0_CLIP, Allocation, AsmcLaw, CaLaw, LqrLaw, SmcLaw
from nodes.core.params import ControllerParams
from nodes.core.sim import discretise, run_case
from rig.errors import DesignError, RigError, UsageError

A45 = np.array([[-6.746, -0.306], [0.128, -6.594]])
B45 = np.array([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])
S1 = -2.0 * np.eye(2)
PHI = 5.0 * np.eye(2)
SMC = smc_design(A45, B45, S1, PHI)

finite = st.floats(-1.0, 1.0, allow_nan=False)
vec2 = st.lists(finite, min_size=2, max_size=2)
fhats = st.lists(st.floats(0.2, 1.0), min_size=3, max_size=3)


def paper_M(name, fhat):
    F = np.diag(fhat)
    if name == "eq34":
        return np.linalg.inv(F) @ B45.T @ np.linalg.inv(B45 @ B45.T)
    return F @ B45.T @ np.linalg.inv(B45 @ F @ F @ B45.T)


@settings(max_examples=60, deadline=None)
@given(x_r=vec2, x=vec2, r=vec2, fhat=fhats, name=st.sampled_from(["eq34", "min_effort"]),
       eta0=st.floats(0.0, 0.3), eps=st.sampled_from([1e-9, 0.01, 0.1]))
def test_theorem3_ca_form_equals_direct_smc(x_r, x, r, fhat, name, eta0, eps):
    """Theorem 3: with the same B*, eqs. 36-37 + 34 give the command of eqs. 24-25 (to 1e-9)."""
    alloc = Allocation(name, B45, [1, 1, 1], fhat)
    smc = SmcLaw(SMC, eta0=eta0, epsilon=eps)
    ca = CaLaw(SMC, eta0=eta0, epsilon=eps)
    smc.x_r = list(x_r)
    ca.x_r = list(x_r)
    u1 = smc.command(x, r, alloc)
    u2 = ca.command(x, r, alloc)
    assert np.allclose(u1, u2, rtol=0, atol=1e-9)
    assert np.allclose(smc.v, ca.v, atol=1e-9) and smc.rho == pytest.approx(ca.rho, abs=1e-9)


def test_theorem3_same_closed_loop():
    p = ControllerParams()
    a = run_case(p, "smc", [1, 0.3, 1], [1, 0.5, 1], t_end=3.0)
    b = run_case(p, "ca", [1, 0.3, 1], [1, 0.5, 1], t_end=3.0)
    assert np.max(np.abs(a.u_cmd - b.u_cmd)) < 1e-9
    assert np.max(np.abs(a.x - b.x)) < 1e-9


@settings(max_examples=40, deadline=None)
@given(x_r=vec2, x=vec2, r=vec2, fhat=fhats, name=st.sampled_from(["eq34", "min_effort"]))
def test_smc_implements_eqs_22_to_25(x_r, x, r, fhat, name):
    """Independent numpy evaluation of eqs. 19, 22, 24, 25 against the law."""
    eta0, eps = 0.2, 0.01
    law = SmcLaw(SMC, eta0=eta0, epsilon=eps)
    law.x_r = list(x_r)
    alloc = Allocation(name, B45, [1, 1, 1], fhat)
    u = np.array(law.command(x, r, alloc))
    x_r, x, r = map(np.array, (x_r, x, r))
    M = paper_M(name, fhat)
    s = S1 @ x_r + x
    As = A45 - S1
    Ax = -As @ S1
    u_l = M @ (-(As + PHI) @ s - Ax @ x_r - S1 @ r)
    nB, nM = np.linalg.norm(B45, 2), np.linalg.norm(M, 2)
    if eta0 < ETA0_CLIP / (nB * nM):
        rho2 = eta0 * nB / (1 - eta0 * nB * nM) * np.linalg.norm(u_l)
        assert np.allclose(u, u_l - rho2 * M @ s / (np.linalg.norm(s) + eps), atol=1e-12)
        assert not law.eta0_clipped
    assert np.allclose(law.s, s)
    # with F = F-hat the sliding dynamics are s' = -Phi s + v_n (eq. 22 with eq. 24)
    F = np.diag(fhat)
    s_dot = S1 @ (r - x) + A45 @ x + B45 @ F @ u
    assert np.allclose(s_dot, -PHI @ s - law.rho * s / (np.linalg.norm(s) + eps), atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(x_r=vec2, x=vec2, r=vec2, fhat=st.lists(st.floats(0.5, 1.0), min_size=3, max_size=3),
       ft=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
def test_theorem2_reaching_condition_with_bounded_residual(x_r, x, r, fhat, ft):
    """Eq. 26: for ||F-tilde|| <= eta0 < eq. 27 bound, s^T s' <= -s^T Phi s (pure switching)."""
    alloc = Allocation("eq34", B45, [1, 1, 1], fhat)
    bound = 1 / (np.linalg.norm(B45, 2) * alloc.norm_M)
    eta0 = 0.7 * bound
    law = SmcLaw(SMC, eta0=eta0, epsilon=1e-12)
    law.x_r = list(x_r)
    u = np.array(law.command(x, r, alloc))
    s = np.array(law.s)
    ftilde = np.clip(np.array(ft) * eta0, -np.array(fhat), 1 - np.array(fhat))  # F stays in [0, 1]
    F = np.diag(np.array(fhat) + ftilde)
    s_dot = S1 @ (np.array(r) - x) + A45 @ np.array(x) + B45 @ F @ u
    assert s @ s_dot <= -s @ PHI @ s + 1e-9 * (1 + np.linalg.norm(u))


def test_robust_gain_is_clipped_outside_eq27_and_says_so():
    alloc = Allocation("eq34", B45, [1, 1, 1], [1, 0.2, 1])
    law = SmcLaw(SMC, eta0=0.25)
    bound = 1 / (np.linalg.norm(B45, 2) * alloc.norm_M)
    assert 0.25 > bound
    g = law.robust_gain(alloc.norm_M)
    assert law.eta0_clipped and np.isfinite(g) and g > 0


def test_asmc_update_is_the_diagonal_of_eq40_projected():
    law = AsmcLaw(SMC, gamma=30.0, fhat_min=0.1)
    law.seed(Allocation("eq34", B45, [1, 1, 1], [1, 0.5, 1]))
    law.x_r = [0.03, -0.02]
    x, r = [0.01, 0.05], [0.0, 0.1]
    u = law.command(x, r, law.alloc)
    s = np.array(law.s)
    f0 = np.array(law.fhat)
    dt = 0.001
    law.advance(dt, x, r, u)
    full = 30.0 * np.outer(B45.T @ s, u)  # eq. 40: gamma (s^T B)^T u^T
    assert np.allclose(np.array(law.fhat), np.clip(f0 + dt * np.diag(full), 0.1, 1.0))
    for _ in range(2000):  # a large persistent s drives F-hat to its box and keeps it there
        law.s = [5.0, -5.0]
        law.advance(0.01, x, r, [1.0, 1.0, 1.0])
        assert all(0.1 <= f <= 1.0 for f in law.fhat)


@pytest.mark.parametrize("allocation", ["eq34", "min_effort"])
def test_asmc_with_projection_converges_for_a_locked_actuator(allocation):
    p = dataclasses.replace(ControllerParams(), allocation=allocation)
    tr = run_case(p, "asmc", [1.0, 0.0, 1.0], [1.0, 0.5, 1.0], t_end=10.0)
    assert np.max(np.abs(tr.x[-500:] - [0.0, 0.1])) < 1e-3
    assert tr.summary["settling_time_s"] is not None
    assert np.all((tr.fhat_t >= p.fhat_min - 1e-12) & (tr.fhat_t <= 1.0 + 1e-12))
    assert np.all(np.isfinite(tr.u_cmd))
    # the adaptation has stopped: F-hat is constant at the end, so is the command
    assert np.ptp(tr.fhat_t[-500:], axis=0).max() < 1e-3
    assert np.ptp(tr.u_cmd[-500:], axis=0).max() < 1e-3


@pytest.mark.parametrize("law", ["lqr", "smc", "ca", "asmc"])
@pytest.mark.parametrize("allocation", ["eq34", "min_effort"])
def test_reset_is_bumpless(law, allocation):
    p = dataclasses.replace(ControllerParams(), law=law, allocation=allocation, fhat=[1.0, 0.6, 0.9])
    ctrl = Controller.from_params(p)
    rng = np.random.default_rng(7)
    for _ in range(5):
        y, r, u_now = rng.normal(scale=0.05, size=2), rng.normal(scale=0.05, size=2), rng.normal(scale=0.2, size=3)
        ctrl.reset(y, r, u_now)
        u = ctrl.update(0.002, y, r)
        assert np.allclose(u, u_now, atol=1e-12)


def test_law_switch_and_fhat_change_are_bumpless_mid_transient():
    p = ControllerParams()
    ctrl = Controller.from_params(p)
    ctrl.reset([0.0, 0.0])
    dt = 0.002
    Ad, Bd = discretise(A45, B45, dt)
    F = np.array([1.0, 0.5, 1.0])
    x = np.zeros(2)
    u_last = np.zeros(3)
    plan = {150: ("law", "lqr"), 300: ("law", "asmc"), 450: ("fhat", [1.0, 0.5, 1.0]), 600: ("law", "ca"),
            750: ("alloc", "min_effort"), 900: ("fhat", None), 1050: ("law", "smc")}
    jumps = []
    for k in range(1500):
        if k in plan:
            what, arg = plan[k]
            {"law": ctrl.set_law, "fhat": ctrl.set_fhat, "alloc": ctrl.set_allocation}[what](arg)
        u = np.array(ctrl.update(dt, x.tolist(), [0.0, 0.1] if k >= 100 else [0.0, 0.0]))
        if k in plan:
            jumps.append(np.max(np.abs(u - u_last)))
        u_last = u
        x = Ad @ x + Bd @ (F * u)
    assert max(jumps) < 0.01  # without the bumpless reset they jump by 0.02 to 0.4
    assert np.max(np.abs(x - [0.0, 0.1])) < 2e-3
    st_ = ctrl.status()
    assert st_["law"] == "smc" and st_["allocation"] == "min_effort" and st_["fhat_source"] == "observer"
    assert st_["fhat_observer"]["a8"] == pytest.approx(0.5, abs=5e-3)


def test_controller_status_and_start_report(caplog):
    with caplog.at_level(logging.INFO, logger="nodes.core"):
        ctrl = Controller.from_params(dataclasses.replace(ControllerParams(), fhat=[1.0, 0.5, 1.0]))
        ctrl.reset([0.0, 0.0])
    assert any("eq. 27" in r.getMessage() for r in caplog.records)
    assert "needs ||F-tilde|| < 0.3198" in ctrl.start_report and "inside" in ctrl.start_report
    st_ = ctrl.status()
    for key in ("s", "fhat", "fhat_held", "inside_eq27", "law", "allocation", "eq27_bound", "u"):
        assert key in st_
    assert st_["inside_eq27"] is True and st_["eq27_bound"] == pytest.approx(0.3198, abs=1e-4)
    rep = ctrl.eq27(f_true=[1.0, 0.0, 1.0])
    assert not rep.inside and rep.ftilde_norm == pytest.approx(0.5)


def test_bad_run_time_input_is_refused_and_leaves_the_controller_unchanged():
    ctrl = Controller.from_params(ControllerParams())
    ctrl.reset([0.0, 0.0])
    before = ctrl.status()
    with pytest.raises(UsageError, match="expected one of lqr, smc, ca, asmc"):
        ctrl.set_law("pid")
    with pytest.raises(UsageError, match="F-hat a8: expected a number in \\[0, 1\\]"):
        ctrl.set_fhat(1.5, actuator="a8")
    with pytest.raises(DesignError, match="eq34"):
        ctrl.set_fhat([1.0, 0.0, 1.0])  # F-hat^-1 does not exist
    with pytest.raises(RigError):
        ctrl.set_fhat(0.5, actuator="a9")
    assert ctrl.status() == before
    ctrl.set_allocation("min_effort")
    ctrl.set_fhat([1.0, 0.0, 1.0])  # fine with min_effort
    assert ctrl.status()["fhat"] == [1.0, 0.0, 1.0]
    # non-finite measurements hold the last command and are counted, never raised
    u = ctrl.update(0.002, [0.0, 0.0], [0.0, 0.1])
    assert ctrl.update(0.002, [float("nan"), 0.0], [0.0, 0.1]) == u
    assert ctrl.update(0.002, [0.0], [0.0, 0.1]) == u
    assert ctrl.status()["bad_inputs"] == 2


def test_command_limit_saturates_and_flags():
    p = dataclasses.replace(ControllerParams(), u_limit=[0.0, 0.05, 0.0])
    ctrl = Controller.from_params(p)
    ctrl.reset([0.0, 0.0])
    u = ctrl.update(0.002, [0.0, 0.0], [0.0, 0.1])
    assert abs(u[1]) <= 0.05 and ctrl.status()["saturated"]


def test_lqr_virtual_control_is_minus_K_z():
    ctrl = Controller.from_params(dataclasses.replace(ControllerParams(), law="lqr"))
    law = ctrl.law
    assert isinstance(law, LqrLaw)
    law.x_r = [0.02, -0.01]
    x = [0.01, 0.03]
    u = np.array(law.command(x, [0.0, 0.1], ctrl.alloc))
    z = np.array(law.x_r + x)
    assert np.allclose(law.v, -ctrl.lqr_K @ z)
    assert np.allclose(B45 @ np.diag(ctrl.alloc.fhat) @ u, law.v)
