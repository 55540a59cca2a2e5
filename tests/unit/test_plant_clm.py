"""The component-level engine (nodes.plant.clm): its maps, its design point as an equilibrium
of the state equations, its linearisation against eq. 45 and the stored fit, its steps, and the
plant and the configuration with ``[plant.engine] model = "clm"``."""

from __future__ import annotations

import dataclasses
import doctest
import json

import numpy as np
import pytest

import nodes.plant.clm.engine as clm_engine_mod
from nodes.plant.clm.design import FIT_FILE, ClmParams, DesignTargets, solve_design
from nodes.plant.clm.engine import ClmEngine
from nodes.plant.clm.linearise import A45, B45, jacobian, linearise, quasi_steady, relative_errors
from nodes.plant.clm.model import ClmCore
from nodes.plant.clm.tables import CompressorMap, TurbineMap, load_raw
from nodes.plant.engine import OUTPUTS, EngineModel, build_engine
from nodes.plant.node import PlantNode
from nodes.plant.params import EngineParams, PlantParams
from rig.cli.main import main
from rig.errors import ConfigError
from test_plant import PiLoop, run

F = 0.185


@pytest.fixture(scope="module")
def core() -> ClmCore:
    return ClmCore(ClmParams.fitted(), DesignTargets.from_engine(EngineParams()))


@pytest.fixture(scope="module")
def lin(core):
    return linearise(core, F)


def test_doctests():
    assert doctest.testmod(clm_engine_mod).failed == 0


def test_the_maps_are_pycycles_and_pass_through_the_design_point():
    for name in ("fan", "cdfs", "hpc", "hpt", "lpt"):
        assert "om-pycycle 4.4.0 pycycle/maps/" in str(load_raw(name)["source"])
    m = CompressorMap("hpc", 3.0, 0.86, 0.976, 2.05)
    w, e = m(1.0, 3.0)
    assert w == pytest.approx(1.0, abs=1e-12) and e == pytest.approx(0.86, abs=1e-12)
    w_hi, _ = m(1.02, 3.0)
    _, e_choke = m(1.0, 2.0)
    assert w_hi > 1.0 and e_choke < 0.86  # more speed, more flow; off the design PR, less efficiency
    t = TurbineMap("hpt", 2.0, 0.88, 100.0, 6.0)
    assert t(1.0, 2.0) == (pytest.approx(1.0), pytest.approx(0.88, abs=1e-12))


def test_the_design_point_is_the_rigs_and_an_equilibrium(core):
    dx, flows = core.derivatives(core.x_design(), core.design.wf, 0.09712, 0.01370)
    scale = np.abs(core.x_design())
    assert np.all(np.abs(dx) / scale < 1e-9)
    eng = ClmEngine(core, F)
    y = eng.outputs()
    p = EngineParams()
    assert y["nh_pct"] == pytest.approx(p.nh_design_pct) and y["pi_t"] == pytest.approx(p.pi_t_design, rel=1e-12)
    assert y["p_out_kpa"] == pytest.approx(p.p_out_design_kpa) and y["t_gas_k"] == pytest.approx(p.t_gas_design_k)
    assert y["p_in_kpa"] == pytest.approx(p.pi_t_design * p.p_out_design_kpa)
    # mass is conserved through the engine: what the nozzle passes is the air in plus the fuel
    assert flows.w_noz == pytest.approx(flows.w_fan + core.design.wf, rel=1e-9)


def test_an_impossible_design_point_is_a_config_error():
    with pytest.raises(ConfigError, match="CLM design"):
        solve_design(ClmParams(pr_cdfs=1.8, pr_hpc=3.4), DesignTargets())


def test_the_stored_fit_is_what_the_model_gives(lin):
    """fit.json's residuals are recomputed from the model, entry by entry (the record is true).

    To 1e-5 of each entry: the linearisation's finite differences move in the 6th digit from one
    NumPy/SciPy release to the next (numpy 2.4.6 with scipy 1.17.1 gave A21 -487.97453 where the
    record, written with an earlier pair, says -487.97427)."""
    stored = json.loads(FIT_FILE.read_text())
    ea, eb = relative_errors(lin)
    np.testing.assert_allclose(ea, stored["residuals"]["A"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(eb, stored["residuals"]["B"], rtol=1e-5, atol=1e-6)
    assert stored["max_abs_residual"] == pytest.approx(max(np.abs(ea).max(), np.abs(eb).max()), rel=1e-5, abs=1e-6)


def test_the_steady_state_gains_are_eq45s(lin):
    """-C J^-1 G of the CLM against -A^-1 B of eq. 45: each within 1 %, signs and all."""
    dc45 = -np.linalg.solve(A45, B45)
    np.testing.assert_allclose(lin.dc_gain_full(), dc45, rtol=0.01)


def test_what_the_fit_meets_is_what_docs_clm_says(lin):
    """docs/clm.md: of the ten entries of A and B, only B11 is within 5 % of eq. 45 (computed here)."""
    ea, eb = relative_errors(lin)
    names = ["A11", "A12", "A21", "A22", "B11", "B12", "B13", "B21", "B22", "B23"]
    within = {n for n, e in zip(names, np.concatenate([ea.ravel(), eb.ravel()])) if abs(e) <= 0.05}
    assert within == {"B11"}


def test_pi_t_jumps_before_the_spools_move(lin):
    """What blocks eq. 45's pi_t row (docs/clm.md): with the volumes at their quasi-steady values
    and the spools not yet moved, pi_t already moves by more than its steady-state gain, with its
    sign, for each input; eq. 45 (no feedthrough) has it start from 0. The quasi-steady model
    keeps the full model's steady-state gains, and n_h (a state) does not jump."""
    qs = quasi_steady(lin.J, lin.G, lin.C)
    np.testing.assert_allclose(qs.dc_gain(), lin.dc_gain_full(), rtol=1e-9)
    np.testing.assert_allclose(qs.D[0], 0.0, atol=1e-12)
    ratio = qs.D[1] / lin.dc_gain_full()[1]
    assert np.all(ratio > 1.2), ratio
    assert np.all(np.linalg.eigvals(qs.A).real < -1.0)


def test_the_study_retimes_by_scaling_rows(core):
    """nodes.plant.clm.study: another engine's inertias and volumes scale whole rows of the
    Jacobian (exact), and the fuel lag adds a state that keeps the steady-state gains."""
    from nodes.plant.clm.study import retimed, with_fuel_lag

    J0, G0, C = jacobian(core, F)
    values = dict(j_h=0.3, j_l=1.0, v13=0.5, v21=0.3, v3=0.2, v45=0.2, v6=2.0)
    J1, G1, _ = jacobian(core.retimed(core.cp.with_values(values)), F)
    J, G = retimed(J0, G0, core.cp, values)
    np.testing.assert_allclose(J, J1, rtol=1e-6, atol=1e-9 * np.abs(J1).max())
    np.testing.assert_allclose(G, G1, rtol=1e-6, atol=1e-9 * np.abs(G1).max())
    ja, ga, ca = with_fuel_lag(J0, G0, C, 0.02)
    np.testing.assert_allclose(-ca @ np.linalg.solve(ja, ga), -C @ np.linalg.solve(J0, G0), rtol=1e-9)


def test_the_linearisation_is_stable_and_each_input_acts_as_in_eq45(lin):
    assert np.all(lin.eigenvalues.real < 0)
    assert np.array_equal(np.sign(lin.B), np.sign(B45))


@pytest.mark.parametrize("j", [0, 1, 2])
def test_small_steps_settle_where_the_linearisation_says(lin, j):
    """The nonlinear model, stepped at 1 ms for 10 s (its slowest mode is about -1 /s), against its
    own linearisation: the mean of the responses to +0.1 % and -0.1 % in each input (what a
    central difference sees) within 7 % of the linear steady state (A8 to pi_t: 5.7 %); each side within 20 % (the
    two sides differ: docs/clm.md, "What is not right")."""
    sides = []
    for sign in (1.0, -1.0):
        eng = build_engine(EngineParams(model="clm"), 0.001)
        u = np.zeros(3)
        u[j] = sign * 0.001 / F
        for _ in range(10000):
            x = eng.step(0.001, u)
        assert eng.failure is None
        sides.append(x / sign)
        np.testing.assert_allclose(x, lin.dc_gain_full() @ u, rtol=0.20)
    np.testing.assert_allclose((sides[0] + sides[1]) / 2, lin.dc_gain_full()[:, j] * 0.001 / F, rtol=0.07)


def test_clm_is_selected_by_name_and_is_an_engine_model():
    eng = build_engine(EngineParams(model="clm"), 0.001)
    assert isinstance(eng, ClmEngine) and isinstance(eng, EngineModel)
    assert set(eng.outputs()) == set(OUTPUTS)
    assert eng.substeps(0.001) >= 1 and eng.info()["model"] == "clm"
    assert build_engine(EngineParams(model="linear"), 0.001).__class__.__name__ == "LinearEngine"


def test_reset_refuses_a_state_it_cannot_place():
    eng = build_engine(EngineParams(model="clm"), 0.001)
    eng.reset([0.0, 0.0])
    with pytest.raises(ValueError, match="design point"):
        eng.reset([0.1, 0.0])


def test_a_negative_fuel_flow_stops_the_engine_and_holds_its_outputs():
    eng = build_engine(EngineParams(model="clm"), 0.001)
    for _ in range(10):
        eng.step(0.001, [0.0, 0.0, 0.0])
    y = eng.outputs()
    eng.step(0.001, [-6.0, 0.0, 0.0])  # Wf = design (1 - 1.11): below zero
    assert eng.failure is not None and "fuel flow >= 0" in eng.failure and eng.failed_at_s == pytest.approx(0.010)
    eng.step(0.001, [0.0, 0.0, 0.0])
    assert eng.outputs() == y


def test_the_plant_runs_the_clm_in_closed_loop():
    base = PlantParams(noise=False)
    plant = PlantNode(params=dataclasses.replace(base, engine=dataclasses.replace(base.engine, model="clm")))
    loops = [PiLoop("wf", plant.cal, 5.0), PiLoop("a8", plant.cal, -20.0), PiLoop("a125", plant.cal, 10.0)]
    run(plant, 1.0, loops=loops)
    st = plant.status()
    assert st["engine_model"]["model"] == "clm" and st["engine_model"]["failure"] is None
    assert st["engine_model"]["step_calls"] == plant.k
    assert abs(plant.x_norm[0]) > 1e-4 and np.all(np.isfinite(plant.x_norm))


def test_config_names_the_model(tmp_path, capsys):
    from rig.processes import dump_toml
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    raw = tomllib.loads((root / "config" / "rig.toml").read_text())
    from rig.processes import absolutise_paths

    raw = absolutise_paths(raw, root / "config")
    raw["plant"]["engine"]["model"] = "clm"
    good = tmp_path / "clm.toml"
    good.write_text(dump_toml(raw))
    assert main(["config", "check", str(good)]) == 0
    raw["plant"]["engine"]["model"] = "nonlinear"
    bad = tmp_path / "bad.toml"
    bad.write_text(dump_toml(raw))
    assert main(["config", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "plant.engine.model" in err and '"linear", "clm", "fmu" or "module:Class"' in err


def test_rig_design_clm_json(capsys):
    assert main(["design", "--clm", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert np.array(d["A"]).shape == (2, 2) and np.array(d["B"]).shape == (2, 3)
    assert d["A_eq45"] == A45.tolist() and d["B_eq45"] == B45.tolist()
    stored = json.loads(FIT_FILE.read_text())
    assert d["max_abs_rel_err"] == pytest.approx(stored["max_abs_residual"], rel=1e-5)  # (see the stored-fit test)
    assert d["within_tolerance"] == (d["max_abs_rel_err"] <= 0.05)
    np.testing.assert_allclose(d["dc_gain"], d["dc_gain_eq45"], rtol=0.01)
    assert main(["design", "--clm"]) == 0
    out = capsys.readouterr().out
    assert "A21" in out and "steady-state gains" in out and "eigenvalues of the full model (9 states)" in out
    assert "pi_t at once" in out
    q = d["quasi_steady"]
    assert np.array(q["D"]).shape == (2, 3) and len(q["pi_t_jump_over_dc_gain"]) == 3


def _result(name: str, mode: str, ss: dict):
    from rig.scenario.runner import Result

    return Result(scenario=name, mode=mode, passed=True, checks=[], figures={"steady_state_pct": ss, "pi_t_settling_time_s": 1.2},
                  actions=[], duration_s=8.0, wall_s=1.0)


def test_the_demo_table_gains_the_clm_rows_and_keeps_the_others():
    from nodes.cli.demo import SCENARIOS, table

    ss = {"wf": -1.5, "a8": 3.0, "a125": -5.0, "pi_t": 1.85, "nh": 0.0}
    far = dict(ss, wf=-2.0)
    results = {n: {"lockstep": _result(n, "lockstep", ss), "hil": _result(n, "hil", ss)} for n in SCENARIOS}
    plain = table(results)
    for n in SCENARIOS:
        results[n]["clm-lockstep"] = _result(n, "lockstep", ss)
        results[n]["clm-hil"] = _result(n, "hil", far)
    lines = table(results, {"clm-lockstep": "CLM lockstep", "clm-hil": "CLM HIL"})
    assert [ln for ln in lines if "CLM" not in ln] == plain  # the usual rows are unchanged
    assert sum("CLM lockstep" in ln for ln in lines) == 2 and sum(ln.lstrip().startswith("CLM HIL  ") for ln in lines) == 2
    assert sum("CLM HIL vs LS" in ln and "no (wf differ)" in ln for ln in lines) == 2


def test_the_plant_step_converges():
    """1 s of a rich input at the plant's 1 ms step against the same at 0.1 ms: the explicit
    integration's error is small against the motion (module docstring of nodes.plant.clm.engine)."""
    coarse, fine = (build_engine(EngineParams(model="clm"), 0.001) for _ in range(2))
    worst = scale = 0.0
    for k in range(1000):
        u = [0.054 * np.sin(k / 150), 0.03 * np.cos(k / 80), -0.04 * np.sin(k / 40)]
        xc = coarse.step(0.001, u)
        for _ in range(10):
            xf = fine.step(0.0001, u)
        worst, scale = max(worst, float(np.abs(xc - xf).max())), max(scale, float(np.abs(xf).max()))
    assert scale > 0.01 and worst < 0.02 * scale, (worst, scale)
