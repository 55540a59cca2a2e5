"""``rig design [--json]``: the observer and control design for the configured model.

Prints T, the transformed A and B, G_l, G_n, P2 (eqs. 5, 9, 12, 47-49), ||B||,
||F-hat^-1 B*|| and the eq. 27 bound, S1 and the eigenvalues of the sliding dynamics, each
beside the paper's printed value where there is one. ``--json`` gives the keys ``T``, ``A_t``,
``B_t``, ``Gl``, ``Gn``, ``P2``, ``norm_B``, ``norm_fhat_inv_bstar``, ``eq27_bound`` and
``S1_eigenvalues`` (matrices as nested lists, vectors flat; a complex eigenvalue as [re, im]).
``--clm``: the component-level model's linearisation against eq. 45 instead
(:mod:`nodes.plant.clm.report`; JSON keys ``A``, ``B``, ``A_rel_err``, ``B_rel_err``,
``max_abs_rel_err``, ``within_tolerance``, ``dc_gain``, ``eigenvalues_full``, ``fit``).
"""

from __future__ import annotations

import dataclasses
import json

from rig.config import display_path, load_config
from rig.errors import UsageError

#: The paper's printed values (eqs. 47-49) and ERRATA's reference values.
PAPER = {
    "T": ([[1.0, -0.826], [0.0, 1.0]], "eq. 47"),
    "A_t": ([[-6.852, -11.410], [0.128, -6.700]], "eq. 48; ERRATA 2: printed with the sign of A(2,2) flipped"),
    "B_t": ([0.0, 2.331], "eq. 48"),
    "Gl": ([-5.051, 7.700], "eq. 49; ERRATA 2: follows the flipped A(2,2)"),
    "Gn": ([0.826, 1.0], "eq. 49"),
    "P2": ([[0.5]], "from A22s = -1, Q2 = 1 (ERRATA 8)"),
    "norm_B": (3.476, "ERRATA 6"),
    "norm_fhat_inv_bstar@paper": (0.8995, "ERRATA 6, F-hat = diag(1, 0.5, 1), eq34"),
    "eq27_bound@paper": (0.32, "ERRATA 6, F-hat = diag(1, 0.5, 1), eq34"),
    "S1": ([[-2.0, 0.0], [0.0, -2.0]], "not given; ERRATA 10"),
}
PAPER_FHAT_A8 = 0.5


def add_subparser(sub) -> None:
    p = sub.add_parser("design", help="print the observer and control design for the configured model")
    p.add_argument("--json", action="store_true", help="print JSON (T, A_t, B_t, Gl, Gn, P2, norms, eq27_bound, S1_eigenvalues)")
    p.add_argument("--config", metavar="FILE", help="configuration file (default: config/rig.toml)")
    p.add_argument("--fhat", metavar="F1,F2,F3", help="F-hat diagonal for the eq. 27 quantities (default: [controller].fhat)")
    p.add_argument("--allocation", choices=("eq34", "min_effort"), help="allocation (default: [controller].allocation)")
    p.add_argument("--clm", action="store_true",
                   help="the component-level model's linearisation at [plant.engine]'s design point against eq. 45 (docs/clm.md)")
    p.add_argument("--plot", metavar="PNG", help="with --clm: also write the CLM's and eq. 45's +-1 %% step responses to PNG")
    p.set_defaults(func=run)


def parse_fhat(text: str, m: int) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"--fhat: expected {m} comma-separated numbers in [0, 1], got {text!r}") from None
    if len(vals) != m or not all(0.0 <= v <= 1.0 for v in vals):
        raise UsageError(f"--fhat: expected {m} comma-separated numbers in [0, 1], got {text!r}")
    return vals


def _fmt(x, nd: int = 4) -> str:
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_fmt(v, nd) for v in x) + "]"
    if isinstance(x, str):
        return x
    if isinstance(x, complex):
        return f"{x.real:.{nd}g}{x.imag:+.{nd}g}j"
    v = float(x)
    if v == 0.0:
        v = 0.0  # no "-0"
    return f"{v:.{nd}g}"


def _vec_or_mat(a):
    """A column (k x 1) as a flat list, other matrices nested."""
    import numpy as np

    a = np.asarray(a, dtype=float)
    if a.ndim == 2 and a.shape[1] == 1:
        return [float(v) for v in a[:, 0]]
    return [[float(v) for v in row] for row in a]


def _eigs(ev) -> list:
    out = []
    for e in ev:
        e = complex(e)
        out.append(float(e.real) if abs(e.imag) < 1e-12 else [float(e.real), float(e.imag)])
    return out


def compute(params, fhat=None, allocation=None) -> dict:
    """The design quantities (JSON-ready) plus extras for the text form (keys starting with _)."""
    import numpy as np

    from nodes.core.controller import Controller
    from nodes.core.design import allocation_matrix, eq27

    if fhat is not None or allocation is not None:
        params = dataclasses.replace(params, fhat=list(fhat) if fhat is not None else params.fhat,
                                     allocation=allocation or params.allocation, fhat_source="fixed")
    ctrl = Controller.from_params(params)
    od = ctrl.obs_design
    cf = od.cf
    M = allocation_matrix(params.allocation, ctrl.B, params.fhat, params.weights)
    rep = eq27(ctrl.B, M, params.eta0)
    ia = ctrl.obs_idx
    paper_f = [1.0] * ctrl.m
    for i in ia:
        paper_f[i] = PAPER_FHAT_A8
    Mp = allocation_matrix("eq34", ctrl.B, paper_f, [1.0] * ctrl.m)
    rep_p = eq27(ctrl.B, Mp, params.eta0)
    out = {
        "T": [[float(v) for v in row] for row in cf.T],
        "A_t": [[float(v) for v in row] for row in cf.A_t],
        "B_t": _vec_or_mat(cf.B_t),
        "Gl": _vec_or_mat(od.Gl),
        "Gn": _vec_or_mat(od.Gn),
        "P2": [[float(v) for v in row] for row in od.P2],
        "norm_B": rep.norm_B,
        "norm_fhat_inv_bstar": rep.norm_fhat_inv_bstar,
        "eq27_bound": rep.bound,
        "S1_eigenvalues": _eigs(ctrl.smc.sliding_eigenvalues),
        "_extra": {
            "ctrl": ctrl,
            "rep": rep,
            "rep_paper": rep_p,
            "paper_f": paper_f,
            "error_eigs": _eigs(np.linalg.eigvals(od.error_matrix)),
            "A11": float(cf.A11[0, 0]) if cf.A11.size == 1 else cf.A11.tolist(),
            "boundary_gain": od.boundary_gain,
        },
    }
    return out


def run_clm(cfg, as_json: bool, plot: str | None = None) -> int:
    from nodes.plant.clm.report import compute as clm_compute, step_figure, text as clm_text

    plant = getattr(cfg, "plant", None)
    if plant is None:
        raise UsageError("--clm: the configuration has no [plant] section")
    d = clm_compute(plant.engine)
    print(json.dumps(d) if as_json else "\n".join(clm_text(d)))
    if plot:
        written = step_figure(plant.engine, plot)
        if not as_json:
            print(f"step responses: {written}")
    return 0


def run(args) -> int:
    cfg = load_config(args.config)
    if args.plot and not args.clm:
        raise UsageError("--plot: only with --clm")
    if args.clm:
        return run_clm(cfg, args.json, args.plot)
    params = cfg.controller
    fhat = parse_fhat(args.fhat, len(params.inputs)) if args.fhat else None
    d = compute(params, fhat, args.allocation)
    x = d.pop("_extra")
    if args.json:
        print(json.dumps(d))
        return 0
    ctrl, rep, rep_p = x["ctrl"], x["rep"], x["rep_paper"]
    p = ctrl.params
    op = p.observer
    lines = [
        f"design for {display_path(cfg.path)} [controller]",
        f"model: n = {ctrl.n} states ({', '.join(p.outputs)}), m = {ctrl.m} inputs ({', '.join(p.inputs)})",
        f"observer: reconstructs {', '.join(op.actuators)} from {', '.join(op.outputs)} (eq. 46); "
        f"A22s = {_fmt(op.a22s)}, Q2 = {_fmt(op.q2)}, rho = {op.rho:g}, delta = {op.delta:g}",
        "",
        f"{'quantity':<40} {'computed':<38} paper",
    ]

    def row(name, value, key=None, note=""):
        ref = ""
        if key in PAPER:
            pv, src = PAPER[key]
            ref = f"{_fmt(pv)}  ({src})"
        elif note:
            ref = note
        lines.append(f"{name:<40} {_fmt(value):<38} {ref}".rstrip())

    row("T (eq. 5/47)", d["T"], "T")
    row("A_t = T A T^-1 (eq. 48)", d["A_t"], "A_t")
    row("B_t = T B (eq. 48)", d["B_t"], "B_t")
    row("A11 (must be stable)", x["A11"], None, "-6.852 (text below eq. 48)")
    row("P2 (eq. 9)", d["P2"], "P2")
    row("Gl (eq. 12/49)", d["Gl"], "Gl")
    row("Gn (eq. 12/49)", d["Gn"], "Gn")
    row("eig(A - Gl C): error dynamics", x["error_eigs"], None, "= eig(A11) and eig(A22s)")
    row("rho ||B2|| P2 / delta (1/s)", x["boundary_gain"], None, "5.8e3 (ERRATA 8)")
    lines.append("")
    fh = ", ".join(_fmt(v) for v in p.fhat)
    lines.append(f"control: F-hat = diag({fh}), allocation {p.allocation}, W = diag({', '.join(_fmt(w) for w in p.weights)})")
    row("||B||", d["norm_B"], "norm_B")
    pf = ", ".join(_fmt(v) for v in x["paper_f"])
    row("||F-hat^-1 B*||", d["norm_fhat_inv_bstar"], None, "(paper's F-hat: next rows)")
    row("eq. 27 bound on ||F-tilde||", d["eq27_bound"], None, "(paper's F-hat: next rows)")
    row(f"  same, F-hat = diag({pf}), eq34", rep_p.norm_fhat_inv_bstar, "norm_fhat_inv_bstar@paper")
    row(f"  bound, F-hat = diag({pf}), eq34", rep_p.bound, "eq27_bound@paper")
    row("S1 (eq. 19, S2 = I)", [list(r) for r in p.s1], "S1")
    row("eig(S1): sliding dynamics (eq. 20)", d["S1_eigenvalues"], None, "not given")
    row("Phi, eta0, epsilon, gamma", [_fmt(p.phi), p.eta0, p.epsilon, p.gamma], None,
        "not given; ERRATA 10: 5 I, 0.25, 0.01, 10..100")
    lines.append("")
    lines.append(f"eta0 = {p.eta0:g}: " + ("inside" if rep.eta0_inside else "OUTSIDE") +
                 f" the eq. 27 bound {rep.bound:.4g} for the configured F-hat")
    print("\n".join(lines))
    return 0
