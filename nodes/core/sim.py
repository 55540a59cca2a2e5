"""The paper's Section 3 offline: figures 4-11 with the core node's own classes.

The plant is the linear design model (eq. 45 by default, the [controller] model), discretised
exactly (zero-order hold through ``scipy.linalg.expm``) at a 1 ms step; the controller is
:class:`nodes.core.controller.Controller`, stepped at the same 1 ms, so what is simulated here is
what the rig's core computes. Actuators are ideal apart from their effectiveness: the plant sees
``F u``. All values are normalised deviations (one unit = 18.5 % of the design value).

Cases
-----
- fig4: the observer alone on eq. 46 (A8 only, command 0.1), f_A8 stepping through
  1, 0.75, 0.5, 0.25, 0, 0.5, 1 every 2 s; rho = 4, delta = 0.0008 (from [controller.observer]).
- fig5-7: SMC with F-hat = diag(1, 0.5, 1), A8 loss 0, 25, 50, 75, 100 %.
- fig8-9: adaptive SMC from F-hat = diag(1, 0.5, 1), the same losses.
- fig10-11: SMC with true F = diag(1, 0.5, 1) and F-hat_A8 = 0.5 (accurate), 0.25, 0.75, 1.

The command: hold n_h, raise pi_t by 0.1 at t = 1 s.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from collections.abc import Callable

import numpy as np
import scipy.linalg as sla

from nodes.core import _small as sm
from nodes.core.controller import Controller
from nodes.core.params import ControllerParams

#: Figures this module reproduces.
FIGURES = ("fig4", "fig5", "fig6", "fig7", "fig8", "fig9", "fig10", "fig11")

#: Loss cases of figs. 5-9: the true A8 effectiveness.
LOSS_F_A8 = (1.0, 0.75, 0.5, 0.25, 0.0)
#: Reconstruction cases of figs. 10-11: the estimated A8 effectiveness (true 0.5).
FC_FHAT_A8 = (0.5, 0.25, 0.75, 1.0)
#: fig4 profile: (start time s, f_A8).
FIG4_PROFILE = ((0.0, 1.0), (2.0, 0.75), (4.0, 0.5), (6.0, 0.25), (8.0, 0.0), (10.0, 0.5), (12.0, 1.0))
FIG4_END_S = 14.0
FIG4_U_A8 = 0.1
#: fig4: the reconstruction is scored this long after each step of f_A8.
FIG4_SETTLE_S = 0.3

STEP_T_S = 1.0
END_T_S = 8.0
REFERENCE = (0.0, 0.1)
#: Settling band: 2 % of the pi_t step, on both outputs.
SETTLE_BAND = 0.002
#: Steady-state values are means over this last stretch of the run.
SS_WINDOW_S = 0.5

FIGURE_SETUP = {
    "fig4": ("observer", None),
    "fig5": ("smc", "loss"),
    "fig6": ("smc", "loss"),
    "fig7": ("smc", "loss"),
    "fig8": ("asmc", "loss"),
    "fig9": ("asmc", "loss"),
    "fig10": ("smc", "fc"),
    "fig11": ("smc", "fc"),
}


@dataclass
class Trace:
    """One simulated case: time series (rows = samples) and its key figures."""

    f: list[float]
    fhat: list[float]
    t: np.ndarray
    x: np.ndarray  # states = outputs [nh, pi_t]
    u_cmd: np.ndarray
    u_app: np.ndarray
    s: np.ndarray
    fhat_t: np.ndarray  # F-hat in use (adaptive for asmc); for fig4 the observer estimate
    summary: dict = field(default_factory=dict)
    report: str = ""


@dataclass
class SimResult:
    figure: str
    law: str
    allocation: str | None
    cases: list[Trace]
    reconstruction_rms: float | None = None
    reconstruction_max_abs: float | None = None
    inputs: tuple[str, ...] = ("wf", "a8", "a125")
    outputs: tuple[str, ...] = ("nh", "pi_t")

    def to_json(self) -> dict:
        out = {"figure": self.figure, "law": self.law, "allocation": self.allocation,
               "cases": [c.summary for c in self.cases]}
        if self.figure == "fig4":
            out["reconstruction_rms"] = self.reconstruction_rms
            out["reconstruction_max_abs"] = self.reconstruction_max_abs
        return out


def discretise(A, B, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of x' = A x + B u."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    n, m = B.shape
    E = sla.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * dt)
    return E[:n, :n], E[:n, n:]


def _r(v: float, nd: int = 6) -> float:
    return float(round(float(v), nd))


def settling_time(t: np.ndarray, x: np.ndarray, r, t0: float, band: float = SETTLE_BAND) -> float | None:
    """Time after ``t0`` from which every output stays within ``band`` of ``r``; None if never."""
    err = np.max(np.abs(x - np.asarray(r)), axis=1)
    bad = np.where((err > band) & (t >= t0))[0]
    if bad.size == 0:
        return 0.0
    if bad[-1] >= len(t) - 1:
        return None
    return float(t[bad[-1] + 1] - t0)


# --------------------------------------------------------------------------- closed loop
def run_case(params: ControllerParams, law: str, f_true, fhat, *, dt: float = 0.001, t_end: float = END_T_S,
             t_step: float = STEP_T_S, r_step=REFERENCE) -> Trace:
    """Closed loop of the design model with true effectiveness ``f_true`` and a fixed F-hat."""
    p = dataclasses.replace(params, law=law, fhat=list(fhat), fhat_source="fixed")
    ctrl = Controller.from_params(p)
    ctrl.reset([0.0] * ctrl.n)
    f = np.asarray(f_true, float)
    rep = ctrl.eq27(f_true=f)
    Ad, Bd = discretise(ctrl.A, ctrl.B, dt)
    Ad_t = sm.mat(Ad)
    BdF_t = sm.mat(Bd * f)
    N = int(round(t_end / dt))
    n = ctrl.n
    t = np.arange(N) * dt
    xs, us, ss, fs = [], [], [], []
    x = [0.0] * n
    r0 = [0.0] * n
    r1 = [float(v) for v in r_step]
    k_step = int(round(t_step / dt))
    update = ctrl.update
    for k in range(N):
        xs.append(x)
        u = update(dt, x, r1 if k >= k_step else r0)
        us.append(u)
        ss.append(ctrl.law.s)
        fs.append(ctrl.active_alloc.fhat)
        x = sm.add(sm.mv(Ad_t, x), sm.mv(BdF_t, u))  # exact ZOH step of the plant
    X, U, S, FH = (np.array(a, dtype=float) for a in (xs, us, ss, fs))
    tr = Trace(f=list(map(float, f)), fhat=list(map(float, fhat)), t=t, x=X, u_cmd=U, u_app=U * f, s=S, fhat_t=FH,
               report=f"{law}: F = diag{tuple(f.tolist())}: " + rep.describe())
    ss = t >= t_end - SS_WINDOW_S
    u_ss = U[ss].mean(axis=0)
    st = settling_time(t, X, r1, t_step)
    tr.summary = {
        "f": [_r(v) for v in f],
        "fhat": [_r(v) for v in fhat],
        "settling_time_s": None if st is None else _r(st, 4),
        "u_cmd_ss": [_r(v) for v in u_ss],
        "u_applied_ss": [_r(v) for v in u_ss * f],
        "nh_max_abs": _r(np.max(np.abs(X[k_step:, 0]))),
        "outside_eq27": not rep.inside,
        "x_ss": [_r(v) for v in X[ss].mean(axis=0)],
        "s_max_abs": [_r(v) for v in np.max(np.abs(S[k_step:]), axis=0)],
        "eq27_bound": _r(rep.bound),
        "ftilde_norm": _r(rep.ftilde_norm),
    }
    if law == "asmc":
        tr.summary["fhat_final"] = [_r(v) for v in FH[-1]]
    return tr


# --------------------------------------------------------------------------- fig4
def fig4_profile(t: float) -> float:
    f = FIG4_PROFILE[0][1]
    for ts, v in FIG4_PROFILE:
        if t >= ts:
            f = v
    return f


#: low-pass on the fig4 reconstruction, s
FIG4_FILTER_TAU_S = 0.02


def run_fig4(params: ControllerParams, *, dt: float = 0.001, progress: Callable | None = None) -> SimResult:
    """The observer alone: A8 command 0.1 held, f_A8 stepping through FIG4_PROFILE."""
    ctrl = Controller.from_params(params)
    obs = ctrl.observer
    # the paper's Fig. 4 is the reconstruction itself: a short low-pass only, whatever the rig's
    # closed loop filters the estimate with ([controller.observer].filter_tau_s)
    obs.filter_tau_s = min(obs.filter_tau_s, FIG4_FILTER_TAU_S)
    ia = ctrl.obs_idx
    ik = ctrl.known_idx
    io = ctrl.out_idx
    n, m = ctrl.n, ctrl.m
    Ad, Bd = discretise(ctrl.A, ctrl.B, dt)
    u = np.zeros(m)
    u[ia] = FIG4_U_A8
    obs.reset(np.zeros(n))
    N = int(round(FIG4_END_S / dt))
    t = np.arange(N) * dt
    X = np.zeros((N, n))
    FT = np.zeros(N)
    FH = np.zeros((N, len(ia)))
    x = np.zeros(n)
    uf = [float(u[i]) for i in ia]
    uk = [float(u[i]) for i in ik]
    for k in range(N):
        f = fig4_profile(t[k])
        F = np.ones(m)
        F[ia] = f
        x = Ad @ x + Bd @ (F * u)  # plant over [t_k, t_k + dt]
        obs.step(dt, [float(x[j]) for j in io], uf, uk)  # measurement at t_k + dt
        X[k], FT[k] = x, f
        FH[k] = obs.f_hat
        if progress and k % 2000 == 0:
            progress(k, N)
    t_end = t + dt
    since = np.array([te - max(ts for ts, _ in FIG4_PROFILE if ts <= tk) for te, tk in zip(t_end, t)])
    scored = since > FIG4_SETTLE_S
    err = FH[:, 0] - FT
    cases = []
    for i, (ts, f) in enumerate(FIG4_PROFILE):
        te = FIG4_PROFILE[i + 1][0] if i + 1 < len(FIG4_PROFILE) else FIG4_END_S
        seg = (t >= ts) & (t < te)
        sc = seg & scored
        Fv = np.ones(m)
        Fv[ia] = f
        fh = np.ones(m)
        fh[ia] = FH[sc, 0].mean()
        bad = np.where(seg & (np.abs(err) > 1e-3))[0]
        st = 0.0 if bad.size == 0 else float(t_end[bad[-1]] - ts)
        tr = Trace(f=Fv.tolist(), fhat=fh.tolist(), t=t[seg], x=X[seg], u_cmd=np.tile(u, (seg.sum(), 1)),
                   u_app=np.tile(u * Fv, (seg.sum(), 1)), s=np.zeros((seg.sum(), n)), fhat_t=FH[seg])
        tr.summary = {
            "f": [_r(v) for v in Fv], "fhat": [_r(v) for v in fh],
            "settling_time_s": None if st >= te - ts - 1e-9 else _r(st, 4),
            "u_cmd_ss": [_r(v) for v in u], "u_applied_ss": [_r(v) for v in u * Fv],
            "nh_max_abs": _r(np.max(np.abs(X[seg, 0]))), "outside_eq27": None,
            "reconstruction_max_abs": _r(np.max(np.abs(err[sc]))),
        }
        cases.append(tr)
    res = SimResult("fig4", "observer", None, cases,
                    reconstruction_rms=_r(math.sqrt(float(np.mean(err[scored] ** 2))), 8),
                    reconstruction_max_abs=_r(float(np.max(np.abs(err[scored]))), 8),
                    inputs=tuple(ctrl.inputs), outputs=tuple(ctrl.outputs))
    res.full = dict(t=t_end, f=FT, fhat=FH[:, 0], x=X)  # type: ignore[attr-defined]
    return res


# --------------------------------------------------------------------------- figures
def case_list(kind: str, params: ControllerParams) -> list[tuple[list[float], list[float]]]:
    """(true F, F-hat) per case for "loss" (figs. 5-9) or "fc" (figs. 10-11)."""
    m = len(params.inputs)
    ia = params.inputs.index(params.observer.actuators[0])

    def diag(v):
        d = [1.0] * m
        d[ia] = v
        return d

    if kind == "loss":
        return [(diag(f), diag(0.5)) for f in LOSS_F_A8]
    return [(diag(0.5), diag(fh)) for fh in FC_FHAT_A8]


def simulate(figure: str, params: ControllerParams, *, dt: float = 0.001,
             progress: Callable[[str], None] | None = None) -> SimResult:
    """Run the cases of ``figure`` (fig4 .. fig11) and return traces and key figures."""
    if figure not in FIGURES:
        from rig.errors import UsageError

        raise UsageError(f"sim: expected one of {', '.join(FIGURES)}, got {figure!r}")
    law, kind = FIGURE_SETUP[figure]
    if figure == "fig4":
        def prog(k, N):
            if progress:
                progress(f"{figure}: observer {k * dt:.1f}/{FIG4_END_S:.0f} s")
        return run_fig4(params, dt=dt, progress=prog)
    cases = case_list(kind, params)
    traces = []
    for i, (f, fh) in enumerate(cases):
        if progress:
            progress(f"{figure}: case {i + 1}/{len(cases)} ({law}, F = {f}, F-hat = {fh})")
        tr = run_case(params, law, f, fh, dt=dt)
        if progress:
            progress("  " + tr.report)
        traces.append(tr)
    return SimResult(figure, law, params.allocation, traces, inputs=tuple(params.inputs), outputs=tuple(params.outputs))
