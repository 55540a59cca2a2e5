"""The engine model: eq. 45 exactly, exact ZOH discretisation, engineering outputs, swap point."""

from __future__ import annotations

import dataclasses
import doctest

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

import nodes.plant.engine as engmod
from nodes.plant.engine import OUTPUTS, EngineModel, LinearEngine, build_engine, zoh
from nodes.plant.node import PlantNode
from nodes.plant.params import EngineParams, PlantParams
from rig.errors import ConfigError

# eq. 45 as printed in the paper (Sec. 3)
A45 = np.array([[-6.746, -0.306], [0.128, -6.594]])
B45 = np.array([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])


def analytic_step(u: np.ndarray, t: float) -> np.ndarray:
    """x(t) of eq. 45 from x(0) = 0 for a constant input: A^-1 (e^{At} - I) B u."""
    return np.linalg.solve(A45, (expm(A45 * t) - np.eye(2)) @ B45 @ u)


def test_doctests():
    assert doctest.testmod(engmod).failed == 0


def test_default_matrices_are_eq45():
    p = EngineParams()
    np.testing.assert_array_equal(p.a, A45)
    np.testing.assert_array_equal(p.b, B45)
    assert p.unit_fraction == 0.185  # ERRATA 11


def test_zoh_is_the_matrix_exponential():
    ad, bd = zoh(A45, B45, 0.001)
    np.testing.assert_allclose(ad, expm(A45 * 0.001), rtol=0, atol=1e-15)
    # B_d = integral_0^h e^{As} ds B = A^-1 (e^{Ah} - I) B
    np.testing.assert_allclose(bd, np.linalg.solve(A45, (expm(A45 * 0.001) - np.eye(2)) @ B45), atol=1e-15)


@pytest.mark.parametrize("u", [[0.0, 0.1, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, -0.1], [-0.0924, 0.1973, -0.2951]])
def test_step_response_matches_analytic_solution(u):
    u = np.array(u)
    eng = LinearEngine.from_params(EngineParams())
    h = 0.001
    worst = 0.0
    for k in range(1, 3001):
        x = eng.step(h, u)
        if k % 50 == 0:
            worst = max(worst, float(np.max(np.abs(x - analytic_step(u, k * h)))))
    assert worst < 1e-6
    np.testing.assert_allclose(eng.x, eng.steady_state(u), atol=1e-6)  # settled after 3 s


def test_piecewise_constant_input_matches_an_ode_solver():
    eng = LinearEngine.from_params(EngineParams())
    h = 0.001
    rng = np.random.default_rng(3)
    us = rng.uniform(-0.2, 0.2, size=(200, 3))
    xs = [eng.step(h, u) for u in us]
    x = np.zeros(2)
    for k, u in enumerate(us):
        sol = solve_ivp(lambda t, x, u=u: A45 @ x + B45 @ u, (0, h), x, rtol=1e-12, atol=1e-14)
        x = sol.y[:, -1]
        assert np.max(np.abs(x - xs[k])) < 1e-9


def test_steady_state_directions():
    eng = LinearEngine.from_params(EngineParams())
    # A8 opens: pi_t rises (B[1,1] > 0); A125 opens: pi_t falls (B[1,2] < 0)
    assert eng.steady_state([0, 0.1, 0])[1] > 0
    assert eng.steady_state([0, 0, 0.1])[1] < 0


def test_engineering_outputs_about_the_design_point():
    p = EngineParams()
    eng = LinearEngine.from_params(p)
    y = eng.outputs()
    assert set(y) == set(OUTPUTS)
    assert y == {"nh_pct": 100.0, "pi_t": 4.0, "p_in_kpa": 1000.0, "p_out_kpa": 250.0, "t_gas_k": 1050.0}
    eng.reset([0.1, -0.2])
    y = eng.outputs()
    assert y["nh_pct"] == pytest.approx(101.85)  # 0.1 normalised = 1.85 %
    assert y["pi_t"] == pytest.approx(4.0 * (1 - 0.037))
    assert y["p_in_kpa"] / y["p_out_kpa"] == pytest.approx(y["pi_t"])
    assert y["t_gas_k"] == pytest.approx(1050.0 * (1 + 0.185 * 0.3 * 0.1))
    eng.reset()
    assert np.all(eng.x == 0)


def test_linear_engine_implements_the_protocol():
    assert isinstance(LinearEngine.from_params(EngineParams()), EngineModel)
    assert isinstance(build_engine(EngineParams()), LinearEngine)


class QuasiStaticEngine:
    """A quasi-static engine: the state is always eq. 45's steady state for the current input.

    A second, different model behind the same interface (what a component-level model would be).
    """

    state_names = ("nh", "pi_t")
    input_names = ("wf", "a8", "a125")

    def __init__(self, p: EngineParams):
        self.p = p
        self.gain = -np.linalg.solve(np.array(p.a), np.array(p.b))
        self._x = np.zeros(2)

    @classmethod
    def from_params(cls, p: EngineParams) -> QuasiStaticEngine:
        return cls(p)

    def reset(self, x0=None) -> None:
        self._x = np.zeros(2) if x0 is None else np.array(x0, dtype=float)

    def step(self, dt, u_norm):
        self._x = self.gain @ np.asarray(u_norm, dtype=float)
        return self._x.copy()

    @property
    def x(self):
        return self._x.copy()

    def outputs(self):
        f = self.p.unit_fraction
        pi_t = self.p.pi_t_design * (1 + f * self._x[1])
        return {"nh_pct": self.p.nh_design_pct * (1 + f * self._x[0]), "pi_t": pi_t,
                "p_in_kpa": pi_t * self.p.p_out_design_kpa, "p_out_kpa": self.p.p_out_design_kpa,
                "t_gas_k": self.p.t_gas_design_k}


def test_the_plant_runs_another_engine_model():
    params = dataclasses.replace(
        PlantParams(), noise=False,
        engine=dataclasses.replace(EngineParams(), model=f"{__name__}:QuasiStaticEngine"),
    )
    plant = PlantNode(params=params)
    assert isinstance(plant.engine, QuasiStaticEngine)
    plant.step(0.0, [])
    plant.inject("stuck", "a8", 0.09712 * 1.0185)  # A8 +0.1 normalised
    for k in range(1, 2001):
        plant.step(k * 1e-3, [])
    np.testing.assert_allclose(plant.x_norm, plant.engine.gain @ np.array(plant.u_seen), atol=1e-12)
    assert plant.u_seen[1] == pytest.approx(0.1, abs=1e-9)


@pytest.mark.parametrize(
    "model, text",
    [
        ("nodes.plant.nowhere:Engine", "expected an importable module:Class"),
        ("nodes.plant.engine:Nothing", "expected an importable module:Class"),
        ("nodes.plant.engine:zoh", "has no from_params"),
    ],
)
def test_bad_engine_model_is_a_config_error(model, text):
    with pytest.raises(ConfigError, match=text):
        build_engine(dataclasses.replace(EngineParams(), model=model))
