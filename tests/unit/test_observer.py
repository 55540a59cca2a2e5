"""Sliding-mode observer and effectiveness reconstruction (nodes.core.observer)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from nodes.core.controller import Controller
from nodes.core.design import design_observer
from nodes.core.observer import SlidingModeObserver
from nodes.core.params import ControllerParams, ObserverParams
from nodes.core.sim import FIG4_PROFILE, discretise, run_fig4

A45 = np.array([[-6.746, -0.306], [0.128, -6.594]])
B45 = np.array([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])


def a8_observer(**kw) -> SlidingModeObserver:
    d = design_observer(A45, B45[:, [1]], [[0.0, 1.0]], [[-1.0]], [[1.0]], rho=4.0, delta=0.0008)
    kw.setdefault("filter_tau_s", 0.0)
    return SlidingModeObserver(d, B45[:, [0, 2]], **kw)


def open_loop(obs, dt, t_end, f_of_t, u, x0=None, xhat0=None):
    """Plant eq. 45 (exact ZOH) with A8 effectiveness f_of_t(t); returns t, f, f_hat, e1, held."""
    Ad, Bd = discretise(A45, B45, dt)
    x = np.zeros(2) if x0 is None else np.array(x0, float)
    obs.reset(x if xhat0 is None else xhat0)
    u = np.asarray(u, float)
    out = []
    for k in range(int(round(t_end / dt))):
        f = f_of_t(k * dt)
        x = Ad @ x + Bd @ (np.array([1.0, f, 1.0]) * u)
        obs.step(dt, [x[1]], [u[1]], [u[0], u[2]])
        z1_true = (obs.design.cf.T @ x)[0]
        out.append(((k + 1) * dt, f, obs.f_hat[0], obs.z1[0] - z1_true, obs.held, obs.w[0]))
    return np.array(out, dtype=float)


@pytest.mark.parametrize("dt", [0.001, 0.002])
def test_reconstruction_error_below_1e3_on_the_fig4_profile(dt):
    res = run_fig4(ControllerParams(), dt=dt)
    assert res.reconstruction_max_abs < 1e-3
    assert res.reconstruction_rms < 3e-4
    # and the figure's data follow the profile (the score excludes 0.3 s after each step only)
    full = res.full
    assert set(np.unique(full["f"])) == {v for _, v in FIG4_PROFILE}


def test_reconstruction_at_the_core_rate_matches_a_fine_step_reference():
    prof = lambda t: 1.0 if t < 1.0 else 0.3  # noqa: E731
    coarse = open_loop(a8_observer(max_step_s=0.002), 0.002, 2.0, prof, [0.05, 0.1, -0.05])
    fine = open_loop(a8_observer(max_step_s=1e-5), 0.002, 2.0, prof, [0.05, 0.1, -0.05])
    late = coarse[:, 0] > 1.3
    assert np.max(np.abs(coarse[late, 2] - fine[late, 2])) < 3e-4
    assert np.max(np.abs(coarse[late, 2] - 0.3)) < 1e-3


def test_stiff_channel_is_stable_without_numerical_chatter_at_2ms():
    obs = a8_observer()
    gain = obs.design.boundary_gain
    assert 0.002 * gain > 2  # explicit Euler would be unstable at this step (ERRATA 8)
    out = open_loop(obs, 0.002, 3.0, lambda t: 0.6, [0.0, 0.2, 0.0])
    w_late = out[out[:, 0] > 2.0, 5]
    assert np.ptp(w_late) < 1e-6  # smooth: no step-to-step sign flips
    assert np.all(np.abs(out[:, 5]) <= obs._c + 1e-12)  # |w| <= rho ||B2|| always


def test_implicit_step_solves_the_backward_euler_equation():
    obs = a8_observer()
    c, delta, P2 = obs._c, obs._delta, obs._P2[0][0]
    rng = np.random.default_rng(3)
    for h in (1e-4, 1e-3, 2e-3, 1e-2):
        I_hA = np.array([[1.0 + h]])  # 1 - h A22s with A22s = -1
        for q in rng.normal(scale=[1e-5, 1e-3, 1e-1, 10.0], size=(25, 4)).ravel():
            e = obs._implicit(h, [q], I_hA)[0]
            w = -c * P2 * e / (abs(P2 * e) + delta)
            assert e - (q + h * (-e + w)) == pytest.approx(0.0, abs=1e-12 * (1 + abs(q)))


def test_output_error_and_e1_follow_the_designed_error_dynamics():
    """e1 obeys e1' = A11 e1 whatever the fault (eq. 11), and e_y reaches the sliding mode."""
    obs = a8_observer()
    a11 = obs.design.cf.A11[0, 0]
    out = open_loop(obs, 0.001, 1.0, lambda t: 0.3, [0.0, 0.2, 0.0], x0=[0.0, 0.0], xhat0=[0.05, 0.0])
    e1 = out[:, 3]
    expected = e1[0] * np.exp(a11 * (out[:, 0] - out[0, 0]))
    assert np.max(np.abs(e1 - expected)) < 1e-3 * abs(e1[0])
    assert abs(e1[-1]) < 1e-2 * abs(e1[0])


def test_estimate_is_held_and_flagged_without_excitation():
    obs = a8_observer(excitation_min=0.02)
    # well excited: reconstructs 0.7
    out = open_loop(obs, 0.002, 1.0, lambda t: 0.7, [0.0, 0.1, 0.0])
    assert not out[-1, 4] and out[-1, 2] == pytest.approx(0.7, abs=1e-3)
    # now the A8 command is too small to see, and the true effectiveness changes: held, flagged
    Ad, Bd = discretise(A45, B45, 0.002)
    x = np.zeros(2)
    u = np.array([0.0, 0.01, 0.0])
    for _ in range(500):
        x = Ad @ x + Bd @ (np.array([1.0, 0.2, 1.0]) * u)
        obs.step(0.002, [x[1]], [u[1]], [u[0], u[2]])
        assert obs.held and obs.valid == [False]
        assert obs.f_hat[0] == pytest.approx(0.7, abs=1e-3)


def test_estimate_is_held_while_not_sliding():
    obs = a8_observer()
    obs.reset([0.0, 0.0])
    obs.step(0.002, [0.5], [0.1], [0.0, 0.0])  # output error far outside the boundary layer
    assert not obs.sliding and obs.held
    assert obs.f_hat == [1.0]


def test_filter_tau_smooths_the_estimate():
    slow = open_loop(a8_observer(filter_tau_s=0.1), 0.002, 1.5, lambda t: 1.0 if t < 1.0 else 0.5, [0, 0.1, 0])
    fast = open_loop(a8_observer(filter_tau_s=0.0), 0.002, 1.5, lambda t: 1.0 if t < 1.0 else 0.5, [0, 0.1, 0])
    i = np.searchsorted(slow[:, 0], 1.3)
    assert fast[i, 2] == pytest.approx(0.5, abs=1e-3)
    assert slow[i, 2] == pytest.approx(0.5 + 0.5 * math.exp(-3.0), abs=0.01)


def test_closed_loop_observer_uses_wf_and_a125_as_known_inputs():
    """In the loop all three commands move; the A8 observer must know Wf's and A125's part."""
    params = dataclasses.replace(ControllerParams(), fhat=[1.0, 1.0, 1.0], fhat_source="observer")
    ctrl = Controller.from_params(params)
    ctrl.reset([0.0, 0.0])
    dt = 0.002
    Ad, Bd = discretise(A45, B45, dt)
    F = np.array([1.0, 0.5, 1.0])
    x = np.zeros(2)
    ignorant = SlidingModeObserver(ctrl.obs_design, None, filter_tau_s=0.0)  # no known inputs
    ignorant.reset([0.0, 0.0])
    for k in range(int(6.0 / dt)):
        u = ctrl.update(dt, x.tolist(), [0.0, 0.1] if k * dt >= 0.5 else [0.0, 0.0])
        x = Ad @ x + Bd @ (F * np.array(u))
        ignorant.step(dt, [x[1]], [u[1]])
    st = ctrl.status()
    assert st["fhat_observer"]["a8"] == pytest.approx(0.5, abs=2e-3)
    assert st["fhat"][1] == pytest.approx(0.5, abs=2e-3) and not st["fhat_held"]
    assert abs(x[1] - 0.1) < 1e-3 and abs(x[0]) < 1e-3
    assert abs(ignorant.f_hat[0] - 0.5) > 0.1  # without them the estimate is wrong


def test_observer_params_shape_is_checked_at_load():
    from rig.config import Where

    with pytest.raises(Exception, match="a22s: expected a 1 x 1 matrix"):
        ObserverParams(a22s=[[-1.0, 0.0], [0.0, -1.0]])._check(Where("rig.toml", "controller.observer"))


def test_general_path_equals_the_scalar_fast_path():
    a, b = a8_observer(filter_tau_s=0.02), a8_observer(filter_tau_s=0.02)
    b._advance_scalar = lambda nsub, h, y, u_f, u_k: b._advance(nsub, h, y, u_f, u_k)  # force the general code
    Ad, Bd = discretise(A45, B45, 0.002)
    x = np.zeros(2)
    a.reset([0.01, 0.0])
    b.reset([0.01, 0.0])
    for k in range(1500):
        u = np.array([0.05 * math.sin(k / 50), 0.1 + 0.05 * math.cos(k / 70), -0.03])
        x = Ad @ x + Bd @ (np.array([1.0, 0.6 if k > 500 else 1.0, 1.0]) * u)
        for obs in (a, b):
            obs.step(0.002, [x[1]], [u[1]], [u[0], u[2]])
        assert a.z1 == pytest.approx(b.z1, abs=1e-13) and a.z2 == pytest.approx(b.z2, abs=1e-13)
        assert a.w == pytest.approx(b.w, abs=1e-10) and a.f_hat == pytest.approx(b.f_hat, abs=1e-10)
    assert a.f_hat[0] == pytest.approx(0.6, abs=1e-3)  # a moving command is reconstructed too


def test_jittery_period_is_handled():
    """A real-time core passes the measured period; the observer must follow it."""
    obs = a8_observer()
    rng = np.random.default_rng(5)
    x = np.zeros(2)
    obs.reset(x)
    u = np.array([0.02, 0.1, -0.05])
    periods = rng.uniform(0.0015, 0.0025, size=7)
    plants = {float(dt): discretise(A45, B45, float(dt)) for dt in periods}
    for _ in range(1500):
        dt = float(rng.choice(periods))
        Ad, Bd = plants[dt]
        x = Ad @ x + Bd @ (np.array([1.0, 0.4, 1.0]) * u)
        obs.step(dt, [x[1]], [u[1]], [u[0], u[2]])
    assert obs.sliding and obs.f_hat[0] == pytest.approx(0.4, abs=1e-3)
    assert len(obs._scalars) == 7
