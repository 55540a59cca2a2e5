"""The paper's Section 3 offline (nodes.core.sim, `rig sim`, `rig design`)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from nodes.core.params import ControllerParams
from nodes.core.sim import LOSS_F_A8, run_case, simulate
from rig.cli.main import main

A45 = np.array([[-6.746, -0.306], [0.128, -6.594]])
B45 = np.array([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])
R = np.array([0.0, 0.1])

# (true F, F-hat): the loss cases of figs. 5-9, the FC cases of figs. 10-11, the HIL cases of fig. 13
CASES = ([([1, f, 1], [1, 0.5, 1]) for f in LOSS_F_A8] + [([1, 0.5, 1], [1, fh, 1]) for fh in (0.25, 0.75, 1.0)]
         + [([1, 1, 1], [1, 1, 1]), ([1, 0, 1], [1, 0.4, 1])])


def analytic_steady_command(allocation: str, f, fhat) -> np.ndarray:
    """At rest x = r and x' = 0: B F u = -A r. Every law commands u = M v with M the
    allocation's matrix, so v = (B F M)^-1 (-A r). M follows ERRATA 5, written out here."""
    F, Fh = np.diag(f), np.diag(fhat)
    if allocation == "eq34":  # M = F-hat^-1 B^T (B B^T)^-1  (eqs. 34-35, W = I)
        M = np.linalg.inv(Fh) @ B45.T @ np.linalg.inv(B45 @ B45.T)
    else:  # the minimiser of u^T u subject to B F-hat u = v
        M = Fh @ B45.T @ np.linalg.inv(B45 @ Fh @ Fh @ B45.T)
    v = np.linalg.solve(B45 @ F @ M, -A45 @ R)
    return M @ v


@pytest.mark.parametrize("allocation", ["eq34", "min_effort"])
def test_steady_state_command_equals_the_allocations_analytical_solution(allocation):
    p = dataclasses.replace(ControllerParams(), allocation=allocation)
    for f, fhat in CASES:
        tr = run_case(p, "smc", f, fhat, t_end=12.0, dt=0.002)  # the core's rate
        u_ss = tr.u_cmd[-100:].mean(axis=0)
        want = analytic_steady_command(allocation, f, fhat)
        assert np.allclose(u_ss, want, atol=1e-4), (f, fhat, u_ss, want)
        # what reaches the plant: with a locked A8 both allocations apply the same, physics-fixed u
        if f[1] == 0:
            applied = np.linalg.solve(B45[:, [0, 2]], -A45 @ R)
            assert np.allclose((u_ss * f)[[0, 2]], applied, atol=1e-4)


@pytest.mark.parametrize("law", ["smc", "ca", "asmc"])
def test_every_loss_case_reaches_the_goal(law):
    p = ControllerParams()
    for f in LOSS_F_A8:
        tr = run_case(p, law, [1, f, 1], [1, 0.5, 1], t_end=8.0, dt=0.002)
        assert np.max(np.abs(tr.x[-250:] - R)) < 2e-3, (law, f)
        assert tr.summary["settling_time_s"] is not None
        if law in ("smc", "ca"):
            assert tr.summary["settling_time_s"] < 4.0


@pytest.mark.parametrize("allocation", ["eq34", "min_effort"])
def test_lqr_baseline_is_stable_in_every_loss_case_but_slows_down(allocation):
    """The LQR baseline has no switching term: the loop stays stable but its slowest mode
    follows eig(B F M), which shrinks with the mismatch between F and F-hat."""
    from nodes.core.controller import Controller

    ctrl = Controller.from_params(dataclasses.replace(ControllerParams(), law="lqr", allocation=allocation,
                                                      fhat=[1, 0.5, 1]))
    K, M = ctrl.lqr_K, np.array(ctrl.alloc.M)
    slowest = {}
    for f in LOSS_F_A8:
        G = B45 @ np.diag([1, f, 1]) @ M  # v -> effect on x'
        Acl = np.block([[np.zeros((2, 2)), -np.eye(2)], [-G @ K[:, :2], A45 - G @ K[:, 2:]]])
        ev = np.linalg.eigvals(Acl)
        assert np.all(ev.real < 0), f
        slowest[f] = -ev.real.max()
    assert slowest[0.0] < slowest[0.5]
    tr = run_case(ctrl.params, "lqr", [1, 0.0, 1], [1, 0.5, 1], t_end=8.0, dt=0.002)
    err = np.abs(tr.x[:, 1] - 0.1)
    late = tr.t > 4.0
    rate = np.log(err[late][0] / err[late][-1]) / (tr.t[late][-1] - tr.t[late][0])
    assert rate == pytest.approx(slowest[0.0], rel=0.1)


def test_fc_cases_accurate_reconstruction_slides_best():
    """Figs. 10-11: with F-hat = F the switching function stays near zero and n_h moves least."""
    res = simulate("fig10", ControllerParams(), dt=0.002)
    acc = [c for c in res.cases if c.fhat[1] == c.f[1]][0]
    others = [c for c in res.cases if c is not acc]
    assert np.max(np.abs(acc.s)) < 1e-4
    assert all(np.max(np.abs(acc.s)) < np.max(np.abs(c.s)) for c in others)
    assert all(acc.summary["nh_max_abs"] < c.summary["nh_max_abs"] for c in others)


def test_rig_sim_fig5_json_and_png(tmp_path, capsys):
    assert main(["sim", "fig5", "--json", "-o", str(tmp_path), "-q", "--dt-ms", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"figure", "law", "allocation", "cases"}
    assert out["figure"] == "fig5" and out["law"] == "smc" and out["allocation"] == "eq34"
    assert [c["f"][1] for c in out["cases"]] == list(LOSS_F_A8)
    for c in out["cases"]:
        assert c["fhat"] == [1.0, 0.5, 1.0]
        assert {"settling_time_s", "u_cmd_ss", "u_applied_ss", "nh_max_abs", "outside_eq27"} <= set(c)
        assert len(c["u_cmd_ss"]) == 3 and len(c["u_applied_ss"]) == 3
        # ERRATA 6: ||F-tilde|| = 0.5 (f = 1 and f = 0) is outside the 0.32 bound; 0.25 is inside
        assert c["outside_eq27"] == (abs(c["f"][1] - 0.5) > 0.32)
    png = tmp_path / "fig5.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rig_sim_fig4_reports_reconstruction(tmp_path, capsys):
    assert main(["sim", "fig4", "--json", "-o", str(tmp_path), "-q", "--dt-ms", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["figure"] == "fig4" and 0 < out["reconstruction_rms"] < 1e-3
    assert (tmp_path / "fig4.png").is_file()


def test_rig_sim_refuses_an_unknown_figure(capsys, tmp_path):
    assert main(["sim", "fig12", "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected one of fig4" in err[0]


def test_rig_design_json_keys_and_shapes(capsys):
    assert main(["design", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert list(d) == ["T", "A_t", "B_t", "Gl", "Gn", "P2", "norm_B", "norm_fhat_inv_bstar", "eq27_bound",
                       "S1_eigenvalues"]
    assert np.array(d["T"]).shape == (2, 2) and np.array(d["A_t"]).shape == (2, 2)
    assert np.array(d["P2"]).shape == (1, 1)
    for k in ("B_t", "Gl", "Gn", "S1_eigenvalues"):
        assert all(isinstance(v, float) for v in d[k]), k
    T, A_t = np.array(d["T"]), np.array(d["A_t"])
    assert np.allclose(A_t, T @ A45 @ np.linalg.inv(T))
    assert d["eq27_bound"] == pytest.approx(1 / (d["norm_B"] * d["norm_fhat_inv_bstar"]))


def test_rig_design_text_puts_paper_values_beside(capsys):
    assert main(["design", "--fhat", "1,0.5,1"]) == 0
    out = capsys.readouterr().out
    assert "[[1, -0.826], [0, 1]]  (eq. 47)" in out
    assert "[-5.051, 7.7]" in out and "ERRATA 2" in out
    line = [ln for ln in out.splitlines() if ln.startswith("||F-hat^-1 B*||")][0]
    assert "0.8995" in line


def test_rig_design_refuses_a_bad_model(tmp_path, capsys, project_root):
    text = (project_root / "config" / "rig.toml").read_text()
    text = text.replace("../dbc/", str(project_root / "dbc") + "/")
    bad = text.replace('model_b = [[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]]',
                       'model_b = [[1.629, 1.925, 0.608], [0.818, 0.0, -0.857]]')
    assert bad != text
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    assert main(["design", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: observer design: condition rank(CB) = m fails")


@pytest.mark.parametrize("allocation", ["eq34", "min_effort"])
def test_fig13_cases_settle_with_measurements_held_at_100_hz(allocation):
    """The core runs at 500 Hz but the sensors arrive at 100 Hz: held data must not make the
    switching term limit-cycle (ERRATA 9's boundary layer, the eq. 25 gain clip)."""
    from nodes.core.controller import Controller
    from nodes.core.sim import discretise

    dt = 0.002
    Ad, Bd = discretise(A45, B45, dt)
    for f, fhat in (([1, 1, 1], [1, 1, 1]), ([1, 0, 1], [1, 0.4, 1]), ([1, 0.5, 1], [1, 0.35, 1])):
        ctrl = Controller.from_params(dataclasses.replace(ControllerParams(), allocation=allocation, fhat=fhat))
        ctrl.reset([0.0, 0.0])
        x, y = np.zeros(2), [0.0, 0.0]
        us = []
        for k in range(int(8.0 / dt)):
            if k % 5 == 0:
                y = x.tolist()
            u = ctrl.update(dt, y, [0.0, 0.1] if k * dt >= 1.0 else [0.0, 0.0])
            us.append(u)
            x = Ad @ x + Bd @ (np.array(f) * np.array(u))
        assert np.max(np.abs(x - R)) < 1e-3, (f, fhat)
        assert np.ptp(np.array(us[-500:]), axis=0).max() < 1e-2, (f, fhat)  # no limit cycle
