"""``rig design --clm``: the CLM's linearisation at the configured design point against eq. 45,
entry by entry, the steady-state gains, the full model's eigenvalues, the quasi-steady view
(the volumes residualised: what pi_t does before the spools move) and the stored fit."""

from __future__ import annotations

import json

import numpy as np

from nodes.plant.clm.design import FIT_FILE, ClmParams, DesignTargets
from nodes.plant.clm.linearise import A45, B45, linearise, quasi_steady, relative_errors
from nodes.plant.clm.model import ClmCore

#: The acceptance bound on each entry's relative error.
TOLERANCE = 0.05


def _m(a) -> list:
    return np.asarray(a, dtype=float).round(6).tolist()


def compute(engine_params) -> dict:
    """The report as JSON-ready data."""
    f = engine_params.unit_fraction
    core = ClmCore(ClmParams.fitted(), DesignTargets.from_engine(engine_params))
    lin = linearise(core, f)
    ea, eb = relative_errors(lin)
    worst = float(max(np.abs(ea).max(), np.abs(eb).max()))
    fit = json.loads(FIT_FILE.read_text())
    ev = sorted(lin.eigenvalues, key=lambda e: -e.real)
    dc45 = -np.linalg.solve(A45, B45)
    qs = quasi_steady(lin.J, lin.G, lin.C)
    return {
        "A": _m(lin.A), "B": _m(lin.B), "A_eq45": _m(A45), "B_eq45": _m(B45),
        "A_rel_err": _m(ea), "B_rel_err": _m(eb), "max_abs_rel_err": round(worst, 6),
        "tolerance": TOLERANCE, "within_tolerance": worst <= TOLERANCE,
        "reduction": "two-state model fitted by least squares to the CLM's step responses (output error), 1.5 s",
        "reduction_rms": round(lin.ls_rms, 6),
        "dc_gain": _m(lin.dc_gain_full()), "dc_gain_eq45": _m(dc45),
        "dc_gain_rel_err": _m((lin.dc_gain_full() - dc45) / np.abs(dc45)),
        "eigenvalues_full": [[round(e.real, 4), round(e.imag, 4)] for e in ev],
        "states_full": 9,
        "quasi_steady": {"about": "the volumes residualised, the spools kept: dz' = A z + B u, y = C z + D u",
                         "A": _m(qs.A), "B": _m(qs.B), "C": _m(qs.C), "D": _m(qs.D),
                         "eigenvalues": _m(sorted(np.linalg.eigvals(qs.A).real, reverse=True)),
                         "pi_t_jump_over_dc_gain": _m(qs.D[1] / dc45[1])},
        "design": {"wf_kg_s": round(core.design.wf, 5), "w2_kg_s": round(core.design.w2, 4),
                   "t4_k": round(core.design.t4, 2), "pr_fan": round(core.design.pr_fan, 4),
                   "pr_hpt": round(core.design.pr_hpt, 4), "pr_lpt": round(core.design.pr_lpt, 4)},
        "fit": {"file": "nodes/plant/clm/fit.json", "params": fit["params"], "residuals": fit.get("residuals"),
                "max_abs_residual": fit.get("max_abs_residual")},
    }


def text(d: dict) -> list[str]:
    names_a = ["A11", "A12", "A21", "A22"]
    names_b = ["B11 (Wf)", "B12 (A8)", "B13 (A125)", "B21 (Wf)", "B22 (A8)", "B23 (A125)"]
    lines = ["CLM linearisation at the design point against eq. 45 (" + d["reduction"] + ")",
             f"{'entry':<14}{'CLM':>10}{'eq. 45':>10}{'rel. error':>12}"]
    rows = list(zip(names_a, np.ravel(d["A"]), np.ravel(d["A_eq45"]), np.ravel(d["A_rel_err"])))
    rows += list(zip(names_b, np.ravel(d["B"]), np.ravel(d["B_eq45"]), np.ravel(d["B_rel_err"])))
    for n, c, r, e in rows:
        flag = "" if abs(e) <= d["tolerance"] else "   > 5 %"
        lines.append(f"{n:<14}{c:>10.4g}{r:>10.4g}{100 * e:>11.1f}%{flag}")
    lines.append(f"max |rel. error| {100 * d['max_abs_rel_err']:.1f} % (tolerance {100 * d['tolerance']:.0f} %): "
                 + ("within" if d["within_tolerance"] else "NOT within"))
    lines.append("")
    lines.append("steady-state gains -C J^-1 G (full CLM) against -A^-1 B (eq. 45), rows n_h, pi_t; columns Wf, A8, A125")
    for i in range(2):
        lines.append("  CLM " + " ".join(f"{v:>8.4f}" for v in d["dc_gain"][i]) + "    eq. 45 "
                     + " ".join(f"{v:>8.4f}" for v in d["dc_gain_eq45"][i]))
    ev = ", ".join(f"{re:.4g}" + (f"{im:+.3g}j" if abs(im) > 1e-9 else "") for re, im in d["eigenvalues_full"])
    lines.append(f"eigenvalues of the full model (9 states): {ev}")
    q = d["quasi_steady"]
    lines.append("pi_t at once (the volumes settled, the spools not yet moved), per unit of Wf, A8, A125: "
                 + ", ".join(f"{v:.4g}" for v in q["D"][1]) + "; over eq. 45's steady-state gain: "
                 + ", ".join(f"{v:.3g}" for v in q["pi_t_jump_over_dc_gain"]) + " (eq. 45: 0, 0, 0)")
    dz = d["design"]
    lines.append(f"design: Wf {dz['wf_kg_s']} kg/s, W2 {dz['w2_kg_s']} kg/s, T4 {dz['t4_k']} K, fan PR {dz['pr_fan']}, "
                 f"HPT PR {dz['pr_hpt']}, LPT PR {dz['pr_lpt']}; fit: {d['fit']['file']}")
    return lines


def step_responses_pct(engine_params, step_pct: float = 1.0, span_s: float = 2.0, dt: float = 0.001):
    """n_h and pi_t (% of design) of the CLM and of eq. 45 for +-``step_pct`` % in each input at
    t = 0, from the design point, at the plant's step: ``{(input, sign): (t, clm (k x 2), eq45 (k x 2))}``."""
    from nodes.plant.clm.engine import ClmEngine
    from nodes.plant.engine import LinearEngine

    f = engine_params.unit_fraction
    out = {}
    k = int(round(span_s / dt))
    t = np.arange(1, k + 1) * dt
    for j, name in enumerate(("wf", "a8", "a125")):
        for sign in (1.0, -1.0):
            u = [0.0, 0.0, 0.0]
            u[j] = sign * step_pct / 100.0 / f
            clm, lin = ClmEngine.from_params(engine_params), LinearEngine.from_params(engine_params)
            yc, yl = np.empty((k, 2)), np.empty((k, 2))
            for i in range(k):
                yc[i] = clm.step(dt, u) * 100.0 * f
                yl[i] = lin.step(dt, u) * 100.0 * f
            out[(name, sign)] = (t, yc, yl)
    return out


def step_figure(engine_params, path, step_pct: float = 1.0, span_s: float = 4.0) -> str:
    """A PNG of :func:`step_responses_pct`: rows n_h and pi_t, a column per input."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = step_responses_pct(engine_params, step_pct, span_s)
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5), sharex=True)
    labels = {"wf": "W_f", "a8": "A_8", "a125": "A_{125}"}
    for c, name in enumerate(("wf", "a8", "a125")):
        for sign, ls in ((1.0, "-"), (-1.0, "--")):
            t, yc, yl = data[(name, sign)]
            for r in range(2):
                ax = axes[r, c]
                ax.plot(t, yc[:, r], ls, color="C0", label=f"CLM {'+' if sign > 0 else '-'}{step_pct:g} %")
                ax.plot(t, yl[:, r], ls, color="C1", label=f"eq. 45 {'+' if sign > 0 else '-'}{step_pct:g} %")
        axes[0, c].set_title(f"step of {'+-'}{step_pct:g} % in ${labels[name]}$")
        axes[1, c].set_xlabel("t (s)")
    axes[0, 0].set_ylabel("Δn_h (% of design)")
    axes[1, 0].set_ylabel("Δπ_t (% of design)")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="k", lw=0.5)
    axes[0, 2].legend(fontsize=8)
    fig.suptitle("Component-level model (nonlinear, 1 ms steps) against eq. 45, from the design point")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
