"""The sliding-mode observer (eqs. 6, 7, 14) and the effectiveness reconstruction (eq. 15).

The observer runs in the canonical coordinates of eq. 5 (``z = T x``, ``y = z2``):

.. math::
    \\dot z_1 &= A_{11} z_1 + A_{12} y + B_1 u_f + B_{k1} u_k \\\\
    \\dot z_2 &= A_{21} z_1 + A_{22} y + A_{22}^s e_y + B_2 u_f + B_{k2} u_k + w_\\delta(e_y),
    \\qquad e_y = z_2 - y

which is eq. 6 rewritten with ``z2 - e_y = y`` (so ``A12 z2 - A12 e_y = A12 y``). ``u_f`` are the
commands of the actuators whose effectiveness is reconstructed; ``u_k`` are the commands of the
other actuators, whose contributions ``B_k u_k`` are known inputs (closed loop: the A8 observer
knows what Wf and A125 were told to do).

Discretisation (ERRATA 8: the boundary-layer gain rho ||B2|| P2 / delta is about 5.8e3 1/s, too
stiff for an explicit step at the core's rate):

- ``z1`` uses the exact discretisation of its linear dynamics, with the commands held over the
  step and the measurement moving linearly from its previous to its new value;
- ``e_y`` uses a backward-Euler step, solved exactly (a quadratic for p = 1, a converging
  fixed point on the scalar gain for p > 1), with the known terms at their step averages
  (trapezoid). Backward Euler is L-stable, so the stiff mode is damped at any step, and it keeps
  the continuous equilibrium exactly. With the averages, the injection it returns is the step
  average of w to second order, which is what eq. 13 reads; the reconstruction error is then
  set by delta, not by the step (about 2e-4 on the fig. 4 profile at 1 or 2 ms).

Reconstruction (eq. 15 with the sign of ERRATA 3, diagonal form of ERRATA 4): in the sliding
mode ``w_eq = -B2 F_loss u_f``, so for each observed actuator i

.. math:: f_i = 1 - F_{loss,i}, \\quad
          F_{loss,i} = -\\frac{[(B_2^T B_2)^{-1} B_2^T w_\\delta]_i}{u_{f,i}}

valid only while ``|u_f,i| >= excitation_min`` and the observer slides: ``||P2 e_y|| <
SLIDING_MARGIN * delta``, i.e. ``||w|| < 0.9 rho ||B2||`` (eq. 8 holds with a margin; beyond
it w saturates and no longer equals w_eq). Otherwise the estimate is held and flagged.
"""

from __future__ import annotations

import math
from operator import mul

import numpy as np
import scipy.linalg as sla

from nodes.core import _small as sm
from nodes.core.design import ObserverDesign

#: The observer counts as sliding while ||P2 e_y|| < SLIDING_MARGIN * delta (||w|| < 0.9 rho ||B2||).
SLIDING_MARGIN = 9.0


class SlidingModeObserver:
    """Edwards-Spurgeon observer with effectiveness reconstruction, stepped by ``step(dt, ...)``.

    Parameters
    ----------
    design : ObserverDesign
        From :func:`nodes.core.design.design_observer`; its B holds the observed actuators'
        columns and its C the measured outputs.
    B_known : (n, m_k) array_like, optional
        Columns of the actuators whose commands are known inputs.
    excitation_min : float
        Smallest |command| at which an actuator's effectiveness is reconstructed.
    max_step_s : float
        Longest internal step; a longer ``dt`` is split into equal substeps.
    filter_tau_s : float
        First-order low-pass on the reconstructed effectiveness (0: none).
    f_prior : sequence of float
        Estimate reported until the first valid reconstruction.

    Examples
    --------
    >>> from nodes.core.design import design_observer
    >>> d = design_observer([[-6.746, -0.306], [0.128, -6.594]], [[1.925], [2.331]], [[0, 1]])
    >>> obs = SlidingModeObserver(d, excitation_min=0.02, filter_tau_s=0.0)
    >>> obs.held, obs.f_hat
    (True, [1.0])
    """

    def __init__(self, design: ObserverDesign, B_known=None, *, excitation_min: float = 0.02,
                 max_step_s: float = 0.002, filter_tau_s: float = 0.02, f_prior=None):
        self.design = design
        cf = design.cf
        self.n, self.p, self.m_f = cf.n, cf.p, cf.m
        q = self.n - self.p
        self.q = q
        Bk = np.zeros((self.n, 0)) if B_known is None else np.asarray(B_known, dtype=float).reshape(self.n, -1)
        self.m_k = Bk.shape[1]
        Bk_t = cf.T @ Bk
        self._A11 = cf.A11
        self._Gamma_in = np.hstack([cf.A12, cf.B1, Bk_t[:q]])  # inputs of z1: [y | u_f | u_k]
        self._A21 = sm.mat(cf.A21)
        self._A22 = sm.mat(cf.A22)
        self._B2 = sm.mat(cf.B2)
        self._Bk2 = sm.mat(Bk_t[q:]) if self.m_k else ()
        self._A22s = design.A22s
        self._P2 = sm.mat(design.P2)
        self._c = design.rho * design.norm_B2  # rho_1 ||B2|| of eq. 7
        self._delta = design.delta
        self._L = sm.mat(np.linalg.solve(cf.B2.T @ cf.B2, cf.B2.T))  # (B2^T B2)^-1 B2^T
        self._T_inv = sm.mat(cf.T_inv)
        self._T = sm.mat(cf.T)
        self.excitation_min = float(excitation_min)
        self.max_step_s = float(max_step_s)
        self.filter_tau_s = float(filter_tau_s)
        self._disc: dict[float, tuple] = {}
        self._scalars: dict[float, tuple] = {}
        self._filt_dt, self._filt_a = -1.0, 1.0
        self._f_prior = [1.0] * self.m_f if f_prior is None else [float(f) for f in f_prior]
        self.reset(np.zeros(self.n))

    # ------------------------------------------------------------------ state
    def reset(self, x0, f=None) -> None:
        """Start from the state estimate ``x0`` (original coordinates) and estimate ``f``."""
        z = sm.mv(self._T, [float(v) for v in x0])
        self.z1 = z[: self.q]
        self.z2 = z[self.q :]
        self._y_prev = list(self.z2)  # the output at the start (y = z2)
        self.e_y = [0.0] * self.p
        self.w = [0.0] * self.p
        self.f_hat = list(self._f_prior if f is None else [float(v) for v in f])
        self.f_raw = [math.nan] * self.m_f
        self.valid = [False] * self.m_f
        self.held = True
        self.sliding = False
        self.n_valid = 0

    @property
    def x_hat(self) -> list[float]:
        """State estimate in the original coordinates."""
        return sm.mv(self._T_inv, self.z1 + self.z2)

    # ------------------------------------------------------------------ discretisation
    def _discretise(self, h: float):
        """Exact discretisation of z1' = A11 z1 + A12 y + B1 u_f + Bk1 u_k over h, with y
        moving linearly over the step (first-order hold) and the commands held:
        z1+ = Phi z1 + G0 y_start + G1 (y_end - y_start) / h + Gf u_f + Gk u_k."""
        d = self._disc.get(h)
        if d is None:
            q, p, mf = self.q, self.p, self.m_f
            k = self._Gamma_in.shape[1]  # columns [y | u_f | u_k]
            size = q + k + p
            big = np.zeros((size, size))
            big[:q, :q] = self._A11
            big[:q, q : q + k] = self._Gamma_in
            big[q : q + p, q + k :] = np.eye(p)  # y' = slope, held
            E = sla.expm(big * h)
            Phi = E[:q, :q]
            G0 = E[:q, q : q + p]
            Gf = E[:q, q + p : q + p + mf]
            Gk = E[:q, q + p + mf : q + k]
            G1 = E[:q, q + k :] / h  # multiplies (y_end - y_start)
            d = (sm.mat(Phi), sm.mat(G0), sm.mat(G1), sm.mat(Gf), sm.mat(Gk) if self.m_k else (),
                 np.eye(p) - h * self._A22s)
            if len(self._disc) > 64:
                self._disc.clear()
            self._disc[h] = d
        return d

    def _implicit(self, h: float, q_vec: list[float], I_hA) -> list[float]:
        """Solve e = q + h (A22s e + w(e)) for e (backward Euler of the e_y channel)."""
        c, delta = self._c, self._delta
        if self.p == 1:
            alpha = I_hA[0, 0]  # 1 - h A22s > 1
            P2 = self._P2[0][0]
            qv = q_vec[0]
            Q = abs(qv)
            if Q == 0.0:
                return [0.0]
            beta = h * c * P2
            b = alpha * delta + beta - Q * P2
            disc = math.sqrt(b * b + 4.0 * alpha * P2 * Q * delta)
            E = 2.0 * Q * delta / (b + disc) if b >= 0.0 else (disc - b) / (2.0 * alpha * P2)
            return [E if qv > 0 else -E]
        P2 = np.array(self._P2)
        qn = np.array(q_vec)
        e = np.linalg.solve(I_hA, qn)
        for _ in range(50):
            g = c / (np.linalg.norm(P2 @ e) + delta)
            e_new = np.linalg.solve(I_hA + h * g * P2, qn)
            if np.linalg.norm(e_new - e) <= 1e-14 * (1.0 + np.linalg.norm(e_new)):
                e = e_new
                break
            e = e_new
        return [float(v) for v in e]

    # ------------------------------------------------------------------ one step
    def step(self, dt: float, y, u_f, u_k=()) -> None:
        """Advance by ``dt`` seconds with measurement ``y`` (p values, the value at the end of the
        step) and the commands ``u_f``, ``u_k`` held over the step; then reconstruct."""
        nsub = max(1, math.ceil(dt / self.max_step_s - 1e-9))
        h = dt / nsub
        y = list(y)
        u_f = list(u_f)
        u_k = list(u_k)
        if self.p == 1 and self.q == 1:
            npe = self._advance_scalar(nsub, h, y, u_f, u_k)
        else:
            npe = self._advance(nsub, h, y, u_f, u_k)
        self.sliding = npe < SLIDING_MARGIN * self._delta
        self._reconstruct(dt, u_f)

    def _advance(self, nsub: int, h: float, y, u_f, u_k) -> float:
        """General dimensions: exact z1, backward-Euler e_y; sets z, e_y and the mean w."""
        Phi, G0, G1, Gf, Gk, I_hA = self._discretise(h)
        c, delta, P2 = self._c, self._delta, self._P2
        drive_u = sm.mv(self._B2, u_f)
        in_u = sm.mv(Gf, u_f)
        if self.m_k:
            drive_u = sm.add(drive_u, sm.mv(self._Bk2, u_k))
            in_u = sm.add(in_u, sm.mv(Gk, u_k))
        y0 = self._y_prev
        dy = [(b - a) / nsub for a, b in zip(y0, y)]
        z1, z2 = self.z1, self.z2
        w_sum = [0.0] * self.p
        for j in range(nsub):
            ya = [a + j * s_ for a, s_ in zip(y0, dy)]
            yb = y if j == nsub - 1 else [a + s_ for a, s_ in zip(ya, dy)]
            z1n = sm.add3(sm.mv(Phi, z1), sm.add(sm.mv(G0, ya), sm.mv(G1, dy)), in_u)
            z1m = [0.5 * (a + b) for a, b in zip(z1, z1n)]
            ym = [0.5 * (a + b) for a, b in zip(ya, yb)]
            d = sm.add3(sm.mv(self._A21, z1m), sm.mv(self._A22, ym), drive_u)
            qv = [zz - yy + h * dd for zz, yy, dd in zip(z2, yb, d)]
            e = self._implicit(h, qv, I_hA)
            z2 = [yy + ee for yy, ee in zip(yb, e)]
            z1 = z1n
            pe = sm.mv(P2, e)
            npe = sm.norm(pe)
            k = -c / (npe + delta)
            w_sum = [ws + k * v for ws, v in zip(w_sum, pe)]  # w_delta of eq. 14
        self.z1, self.z2 = z1, z2
        self._y_prev = list(y)
        self.e_y = e
        # the equivalent injection is the average of w over the call
        self.w = w_sum if nsub == 1 else [ws / nsub for ws in w_sum]
        return npe

    def _advance_scalar(self, nsub: int, h: float, y, u_f, u_k) -> float:
        """The same for n - p = p = 1 (the paper's A8 observer), on plain floats."""
        sc = self._scalars.get(h)
        if sc is None:
            # closed form of _discretise for a scalar A11 = a: no expm, so a jittery dt is cheap
            a = float(self._A11[0, 0])
            ah = a * h
            em1 = math.expm1(ah)
            g_zoh = em1 / a  # int_0^h e^{a (h - t)} dt
            g_foh = (em1 - ah) / (a * a * h)  # int_0^h e^{a (h - t)} t / h dt
            row = self._Gamma_in[0]
            p, mf = self.p, self.m_f
            sc = (1.0 + em1, g_zoh * float(row[0]), g_foh * float(row[0]),
                  [g_zoh * float(v) for v in row[p : p + mf]], [g_zoh * float(v) for v in row[p + mf :]],
                  1.0 - h * float(self._A22s[0, 0]))
            if len(self._scalars) > 64:
                self._scalars.clear()
            self._scalars[h] = sc
        phi, g0, g1, gf, gk, alpha = sc
        y1 = y[0]
        ya = self._y_prev[0]
        dy = (y1 - ya) / nsub
        in_u = sum(map(mul, gf, u_f))
        drive = sum(map(mul, self._B2[0], u_f))
        if self.m_k:
            in_u += sum(map(mul, gk, u_k))
            drive += sum(map(mul, self._Bk2[0], u_k))
        a21, a22 = self._A21[0][0], self._A22[0][0]
        c, delta, P2 = self._c, self._delta, self._P2[0][0]
        beta = h * c * P2
        z1, z2 = self.z1[0], self.z2[0]
        w_sum = 0.0
        for j in range(nsub):
            yb = y1 if j == nsub - 1 else ya + dy
            z1n = phi * z1 + g0 * ya + g1 * dy + in_u
            qv = z2 - yb + h * (a21 * 0.5 * (z1 + z1n) + a22 * 0.5 * (ya + yb) + drive)
            # backward Euler: alpha e + beta e / (P2 |e| + delta) = q, solved for |e| (see _implicit)
            Q = abs(qv)
            if Q == 0.0:
                e = 0.0
            else:
                b = alpha * delta + beta - Q * P2
                disc = math.sqrt(b * b + 4.0 * alpha * P2 * Q * delta)
                E = 2.0 * Q * delta / (b + disc) if b >= 0.0 else (disc - b) / (2.0 * alpha * P2)
                e = E if qv > 0.0 else -E
            z2 = yb + e
            z1 = z1n
            ya = yb
            pe = P2 * e
            w_sum -= c * pe / (abs(pe) + delta)
        self.z1, self.z2 = [z1], [z2]
        self._y_prev = [y1]
        self.e_y = [e]
        self.w = [w_sum if nsub == 1 else w_sum / nsub]
        return abs(pe)

    def _reconstruct(self, dt: float, u_f) -> None:
        # eq. 15 (sign corrected, diagonal): F_loss_i = -[(B2^T B2)^-1 B2^T w]_i / u_i
        g = sm.mv(self._L, self.w)
        if dt != self._filt_dt:
            tau = self.filter_tau_s
            self._filt_dt, self._filt_a = dt, (1.0 if tau <= 0.0 else -math.expm1(-dt / tau))
        a = self._filt_a
        held = False
        for i in range(self.m_f):
            ui = u_f[i]
            ok = self.sliding and abs(ui) >= self.excitation_min
            self.valid[i] = ok
            if ok:
                fr = 1.0 + g[i] / ui
                self.f_raw[i] = fr
                fc = 0.0 if fr < 0.0 else (1.0 if fr > 1.0 else fr)
                self.f_hat[i] += a * (fc - self.f_hat[i])
            else:
                held = True
        self.held = held
        if not held:
            self.n_valid += 1
