"""Offline design: the observer's canonical form and gains, the SMC matrices, allocation, LQR.

Everything here works on numpy arrays and runs once, when a controller is built or `rig design`
prints; the per-step code in :mod:`nodes.core.observer` and :mod:`nodes.core.laws` only uses the
precomputed results. Every function checks the conditions its equation needs and raises
:class:`rig.errors.DesignError` naming the one that fails, with expected against actual.

Equations are those of Yuan et al. 2021 (see ``paper/yuan2021-vce-ftc.md``), with the
corrections of ``paper/ERRATA.md``:

- the canonical form (eq. 5) and the gains G_l, G_n (eq. 12) are computed from the model, not
  copied from eqs. 48-49 (ERRATA 2: the printed A_t and G_l follow a sign-flipped A(2,2));
- P2 solves eq. 9;
- the allocation offers both minimisers of ERRATA 5;
- Theorem 2's bound (eq. 27) is reported, not enforced (ERRATA 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from rig.errors import DesignError

#: Tolerance for rank decisions, relative to the largest singular value.
RANK_RTOL = 1e-9


# --------------------------------------------------------------------------- input checks
def as_matrix(name: str, value, shape: tuple[int | None, int | None] | None = None) -> np.ndarray:
    """``value`` as a finite 2-D float array, or a DesignError naming ``name``.

    A 1-D value is taken as a column. ``shape`` entries of None are free.
    """
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise DesignError(f"matrix {name}: expected a numeric matrix, got {value!r}") from None
    if a.ndim == 1:
        a = a.reshape(-1, 1)
    if a.ndim != 2 or a.size == 0:
        raise DesignError(f"matrix {name}: expected a 2-D matrix, got an array of shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DesignError(f"matrix {name}: expected finite numbers, got {a.tolist()}")
    if shape is not None:
        for axis, (want, got) in enumerate(zip(shape, a.shape)):
            if want is not None and want != got:
                what = "rows" if axis == 0 else "columns"
                raise DesignError(f"matrix {name} has the wrong number of {what}; expected {want} instead of {got}")
    return a


def rank(a: np.ndarray) -> int:
    """Numerical rank (singular values above RANK_RTOL times the largest)."""
    s = np.linalg.svd(a, compute_uv=False)
    return int(np.sum(s > RANK_RTOL * max(s[0], 1e-300))) if s.size else 0


def is_hurwitz(a: np.ndarray) -> bool:
    return bool(np.all(np.linalg.eigvals(a).real < 0))


def _fmt_eigs(a: np.ndarray) -> str:
    ev = np.linalg.eigvals(a)
    return "[" + ", ".join(f"{e.real:.4g}" if abs(e.imag) < 1e-12 else f"{e.real:.4g}{e.imag:+.4g}j" for e in ev) + "]"


def check_spd(name: str, a: np.ndarray) -> None:
    """Refuse a matrix that is not symmetric positive definite."""
    if a.shape[0] != a.shape[1]:
        raise DesignError(f"matrix {name}: expected a square matrix, got shape {a.shape}")
    if not np.allclose(a, a.T, rtol=1e-9, atol=1e-12):
        raise DesignError(f"matrix {name}: expected a symmetric matrix, got {a.tolist()}")
    ev = np.linalg.eigvalsh((a + a.T) / 2)
    if ev.min() <= 0:
        raise DesignError(f"matrix {name}: expected positive definite, got eigenvalues {np.round(ev, 6).tolist()}")


def spectral_norm(a: np.ndarray) -> float:
    return float(np.linalg.norm(a, 2))


# --------------------------------------------------------------------------- observer (eqs. 5-12)
@dataclass(frozen=True)
class CanonicalForm:
    """The coordinates x -> T x of eq. 5: ``T B = [0; B2]`` and ``C T^-1 = [0 I_p]``.

    Attributes are in the new coordinates; ``A11`` is (n-p) x (n-p), ``B2`` is p x m.
    """

    T: np.ndarray
    T_inv: np.ndarray
    A_t: np.ndarray
    B_t: np.ndarray
    C_t: np.ndarray
    n: int
    m: int
    p: int

    @property
    def A11(self) -> np.ndarray:
        q = self.n - self.p
        return self.A_t[:q, :q]

    @property
    def A12(self) -> np.ndarray:
        q = self.n - self.p
        return self.A_t[:q, q:]

    @property
    def A21(self) -> np.ndarray:
        q = self.n - self.p
        return self.A_t[q:, :q]

    @property
    def A22(self) -> np.ndarray:
        q = self.n - self.p
        return self.A_t[q:, q:]

    @property
    def B1(self) -> np.ndarray:
        return self.B_t[: self.n - self.p]

    @property
    def B2(self) -> np.ndarray:
        return self.B_t[self.n - self.p :]


def canonical_form(A, B, C) -> CanonicalForm:
    """The observer canonical form of eq. 5 for ``x' = A x + B F u, y = C x``.

    Conditions (Edwards-Spurgeon, Section 2.1): ``m <= p < n``, ``rank(C) = p``,
    ``rank(CB) = m`` and a stable ``A11`` (the invariant zeros of (A, B, C) in the open left
    half-plane). Construction: ``T_c = [N_c^T; C]`` with N_c an orthonormal basis of ker C
    (T_c = I when C is already [0 I_p]), then ``T = [[I, -B_c1 B_c2^+], [0, I]] T_c``, which
    zeroes the first block of T B and keeps ``C T^-1 = [0 I_p]``. For ``p > m`` the left inverse
    is not unique (``B_c1 B_c2^+`` plus any ``K N^T`` with ``N^T B_c2 = 0``); when the
    pseudo-inverse leaves A11 unstable, K is chosen by a dual LQR (Q = R = I) to stabilise
    ``A11 = Abar + K N^T A_c21``, which succeeds exactly when the invariant zeros are stable.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
        Columns of the inputs whose effectiveness is reconstructed.
    C : (p, n) array_like

    Returns
    -------
    CanonicalForm

    Examples
    --------
    The A8 channel of eq. 46 gives the T of eq. 47:

    >>> cf = canonical_form([[-6.746, -0.306], [0.128, -6.594]], [[1.925], [2.331]], [[0, 1]])
    >>> np.round(cf.T, 3).tolist(), np.round(cf.B_t.ravel(), 3).tolist()
    ([[1.0, -0.826], [0.0, 1.0]], [0.0, 2.331])
    """
    A = as_matrix("A", A)
    n = A.shape[0]
    A = as_matrix("A", A, (n, n))
    B = as_matrix("B", B, (n, None))
    C = as_matrix("C", C, (None, n))
    m, p = B.shape[1], C.shape[0]
    _check_structure(B, C, n)
    q = n - p
    Tc = _output_transform(C, n)
    L = _zeroing_block(A, B, Tc, q)
    T2 = np.block([[np.eye(q), L], [np.zeros((p, q)), np.eye(p)]])
    T = T2 @ Tc
    T_inv = np.linalg.inv(T)
    A_t = T @ A @ T_inv
    cf = CanonicalForm(T=T, T_inv=T_inv, A_t=A_t, B_t=T @ B, C_t=C @ T_inv, n=n, m=m, p=p)
    if not is_hurwitz(cf.A11):
        raise DesignError(
            f"observer design: condition 'A11 stable' fails: eigenvalues of A11 {_fmt_eigs(cf.A11)}, "
            "expected all in the open left half-plane (the invariant zeros of (A, B, C) must be stable)"
        )
    return cf


def _check_structure(B: np.ndarray, C: np.ndarray, n: int) -> None:
    """The conditions of :func:`canonical_form` on the dimensions and ranks: ``m <= p < n``,
    ``rank(C) = p``, ``rank(CB) = m``; raises :class:`DesignError` naming the one that fails."""
    m, p = B.shape[1], C.shape[0]
    if not m <= p:
        raise DesignError(f"observer design: condition m <= p fails: {m} inputs, {p} outputs (reduce the inputs observed)")
    if not p < n:
        raise DesignError(f"observer design: condition p < n fails: {p} outputs, {n} states (measure fewer outputs)")
    if rank(C) != p:
        raise DesignError(f"observer design: rank(C) = {rank(C)}, expected {p} (independent outputs)")
    rcb = rank(C @ B)
    if rcb != m:
        raise DesignError(
            f"observer design: condition rank(CB) = m fails: rank(CB) = {rcb}, expected {m} "
            "(every observed input must act on the measured outputs)"
        )


def _output_transform(C: np.ndarray, n: int) -> np.ndarray:
    """``T_c = [N_c^T; C]``, N_c an orthonormal basis of ker C (I when C is already [0 I_p])."""
    p = C.shape[0]
    zero_i = np.hstack([np.zeros((p, n - p)), np.eye(p)])
    if np.allclose(C, zero_i, atol=0.0):
        return np.eye(n)
    Nc = sla.null_space(C)
    return np.vstack([Nc.T, C])


def _zeroing_block(A: np.ndarray, B: np.ndarray, Tc: np.ndarray, q: int) -> np.ndarray:
    """L of ``T = [[I, L], [0, I]] T_c``, which zeroes the first block of T B: ``-B_c1 B_c2^+``,
    plus, for p > m when that leaves A11 unstable, the dual-LQR ``K N^T`` that stabilises it."""
    Bc = Tc @ B
    Bc1, Bc2 = Bc[:q], Bc[q:]
    L = -Bc1 @ np.linalg.pinv(Bc2)
    m, p = B.shape[1], Bc2.shape[0]
    if p > m:
        # L is unique only up to K N^T, N^T Bc2 = 0; choose K so that A11 = Abar + K Cbar is
        # stable (dual LQR, Q = R = I), which works whenever the invariant zeros are stable
        Ac = Tc @ A @ np.linalg.inv(Tc)
        N = sla.null_space(Bc2.T)  # p x (p - m)
        Abar = Ac[:q, :q] + L @ Ac[q:, :q]
        Cbar = N.T @ Ac[q:, :q]
        if not is_hurwitz(Abar):
            try:
                P = sla.solve_continuous_are(Abar.T, Cbar.T, np.eye(q), np.eye(N.shape[1]))
            except (np.linalg.LinAlgError, ValueError):
                P = None
            if P is not None:
                L = L - (Cbar @ P).T @ N.T
    return L


def lyapunov_p2(A22s, Q2) -> np.ndarray:
    """P2 of eq. 9: ``P2 A22s + A22s^T P2 = -Q2``, with A22s Hurwitz and Q2 = Q2^T > 0.

    >>> lyapunov_p2([[-1.0]], [[1.0]]).tolist()
    [[0.5]]
    """
    A22s = as_matrix("A22s", A22s)
    p = A22s.shape[0]
    A22s = as_matrix("A22s", A22s, (p, p))
    Q2 = as_matrix("Q2", Q2, (p, p))
    if not is_hurwitz(A22s):
        raise DesignError(f"observer design: A22s must be stable; eigenvalues {_fmt_eigs(A22s)}")
    check_spd("Q2", Q2)
    P2 = sla.solve_continuous_lyapunov(A22s.T, -Q2)
    P2 = (P2 + P2.T) / 2
    check_spd("P2 (eq. 9)", P2)
    return P2


@dataclass(frozen=True)
class ObserverDesign:
    """The sliding-mode observer of eqs. 3, 6, 7 and 12 for one model.

    ``Gl`` and ``Gn`` are n x p (eq. 12); ``error_matrix`` is ``A - Gl C``, the linear part of
    the error dynamics in the original coordinates (eq. 11 after ``x -> T^-1 x``).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    cf: CanonicalForm
    A22s: np.ndarray
    Q2: np.ndarray
    P2: np.ndarray
    Gl: np.ndarray
    Gn: np.ndarray
    rho: float
    delta: float

    @property
    def norm_B2(self) -> float:
        return spectral_norm(self.cf.B2)

    @property
    def error_matrix(self) -> np.ndarray:
        return self.A - self.Gl @ self.C

    @property
    def boundary_gain(self) -> float:
        """Linear gain of w_delta inside its boundary layer, rho ||B2|| ||P2|| / delta (1/s)."""
        return self.rho * self.norm_B2 * spectral_norm(self.P2) / self.delta


def design_observer(A, B, C, A22s=((-1.0,),), Q2=((1.0,),), rho: float = 4.0, delta: float = 0.0008) -> ObserverDesign:
    """Canonical form, P2 (eq. 9) and the gains G_l, G_n (eq. 12).

    .. math:: G_l = T^{-1} \\begin{bmatrix} A_{12} \\\\ A_{22} - A_{22}^s \\end{bmatrix}, \\quad
              G_n = T^{-1} \\begin{bmatrix} 0 \\\\ I_p \\end{bmatrix}

    Examples
    --------
    >>> d = design_observer([[-6.746, -0.306], [0.128, -6.594]], [[1.925], [2.331]], [[0, 1]])
    >>> np.round(d.Gn.ravel(), 3).tolist(), round(float(d.P2[0, 0]), 3)
    ([0.826, 1.0], 0.5)
    """
    cf = canonical_form(A, B, C)
    p = cf.p
    A22s = as_matrix("A22s", A22s, (p, p))
    Q2 = as_matrix("Q2", Q2, (p, p))
    P2 = lyapunov_p2(A22s, Q2)
    if not rho > 0:
        raise DesignError(f"observer design: rho must be positive (eq. 8), got {rho}")
    if not delta > 0:
        raise DesignError(f"observer design: delta must be positive (eq. 14), got {delta}")
    q = cf.n - p
    Gl = cf.T_inv @ np.vstack([cf.A12, cf.A22 - A22s])
    Gn = cf.T_inv @ np.vstack([np.zeros((q, p)), np.eye(p)])
    return ObserverDesign(
        A=as_matrix("A", A), B=as_matrix("B", B), C=as_matrix("C", C), cf=cf, A22s=A22s, Q2=Q2, P2=P2,
        Gl=Gl, Gn=Gn, rho=float(rho), delta=float(delta),
    )


# --------------------------------------------------------------------------- SMC (eqs. 17-27)
@dataclass(frozen=True)
class SmcDesign:
    """Matrices of the switching function s = S1 x_r + x (eq. 19, S2 = I) and of eq. 22.

    ``A_s = A - S1`` and ``A_x = -(A - S1) S1`` (eq. 22 with S2 = I). The sliding dynamics are
    ``x_r' = S1 x_r + r`` (eq. 20), so their eigenvalues are those of S1.
    """

    A: np.ndarray
    B: np.ndarray
    S1: np.ndarray
    Phi: np.ndarray
    A_s: np.ndarray
    A_x: np.ndarray

    @property
    def norm_B(self) -> float:
        return spectral_norm(self.B)

    @property
    def sliding_eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.S1)


def smc_design(A, B, S1, Phi) -> SmcDesign:
    """Check and precompute eqs. 19-22: S1 Hurwitz, Phi = Phi^T > 0, B of full row rank."""
    A = as_matrix("A", A)
    n = A.shape[0]
    A = as_matrix("A", A, (n, n))
    B = as_matrix("B", B, (n, None))
    S1 = as_matrix("S1", S1, (n, n))
    Phi = as_matrix("Phi", Phi, (n, n))
    if rank(B) != n:
        raise DesignError(f"control design: rank(B) = {rank(B)}, expected {n} (B B^T must be invertible for B*)")
    if not is_hurwitz(S1):
        raise DesignError(f"control design: S1 must be Hurwitz (sliding dynamics, eq. 20); eigenvalues {_fmt_eigs(S1)}")
    check_spd("Phi", Phi)
    A_s = A - S1
    return SmcDesign(A=A, B=B, S1=S1, Phi=Phi, A_s=A_s, A_x=-A_s @ S1)


# --------------------------------------------------------------------------- allocation (eqs. 32-35)
def b_star(B, W) -> np.ndarray:
    """B* = W B^T (B W B^T)^-1 (eq. 35), a right inverse of B; W = diag(weights) > 0."""
    B = as_matrix("B", B)
    W = np.diag(np.asarray(W, dtype=float))
    return W @ B.T @ np.linalg.inv(B @ W @ B.T)


def allocation_matrix(name: str, B, fhat, weights) -> np.ndarray:
    """The m x n matrix M with ``u = M v`` and ``B F-hat M = I``; M is "F-hat^-1 B*" of eq. 24.

    - ``"eq34"``: ``M = F^-1 W B^T (B W B^T)^-1`` (eqs. 34-35): it minimises (F u)^T W^-1 (F u)
      s.t. B F u = v (ERRATA 5); it needs every F-hat entry > 0.
    - ``"min_effort"``: ``M = W^-1 F B^T (B F W^-1 F B^T)^-1``, the exact minimiser of
      u^T W u s.t. B F u = v; an F-hat entry may be 0 while the rest still span.

    >>> B = [[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]]
    >>> M = allocation_matrix("eq34", B, [1, 0.5, 1], [1, 1, 1])
    >>> round(float(np.linalg.norm(M, 2)), 4)
    0.8995
    """
    B = as_matrix("B", B)
    f = np.asarray(fhat, dtype=float)
    w = np.asarray(weights, dtype=float)
    if f.shape != (B.shape[1],) or w.shape != (B.shape[1],):
        raise DesignError(f"allocation: F-hat and W need {B.shape[1]} entries, got {f.size} and {w.size}")
    if np.any(w <= 0):
        raise DesignError(f"allocation: W must be positive definite (ERRATA 5), got diag {w.tolist()}")
    if name == "eq34":
        if np.any(f <= 0):
            raise DesignError(f"allocation eq34: F-hat^-1 needs every entry > 0, got {f.tolist()} (use min_effort or fhat_min)")
        return np.diag(1.0 / f) @ b_star(B, w)
    if name == "min_effort":
        BF = B * f
        G = BF @ np.diag(1.0 / w) @ BF.T
        if rank(G) != B.shape[0]:
            raise DesignError(f"allocation min_effort: B F-hat has rank {rank(BF)}, expected {B.shape[0]} (too few working actuators in F-hat {f.tolist()})")
        return np.diag(1.0 / w) @ BF.T @ np.linalg.inv(G)
    raise DesignError(f"allocation: expected one of eq34, min_effort, got {name!r}")


@dataclass(frozen=True)
class Eq27:
    """Theorem 2's condition (eq. 27): a sliding motion is guaranteed for ||F-tilde|| < bound."""

    norm_B: float
    norm_fhat_inv_bstar: float
    bound: float
    eta0: float
    ftilde_norm: float | None = None

    @property
    def eta0_inside(self) -> bool:
        """The assumed uncertainty eta0 lies inside the bound (eq. 25's denominator is positive)."""
        return self.eta0 < self.bound

    @property
    def inside(self) -> bool:
        """With the true F known, ||F - F-hat|| < bound; otherwise eta0 < bound."""
        if self.ftilde_norm is not None:
            return self.ftilde_norm < self.bound
        return self.eta0_inside

    def describe(self) -> str:
        tail = (f"||F-tilde|| = {self.ftilde_norm:.4g}" if self.ftilde_norm is not None else f"eta0 = {self.eta0:.4g}")
        where = "inside" if self.inside else "OUTSIDE (no guarantee; the run continues)"
        return (f"eq. 27: ||B|| = {self.norm_B:.4g}, ||F-hat^-1 B*|| = {self.norm_fhat_inv_bstar:.4g}, "
                f"needs ||F-tilde|| < {self.bound:.4g}; {tail}: {where}")


def eq27(B, M, eta0: float, f_true=None, fhat=None) -> Eq27:
    """The quantities of eq. 27 for allocation matrix ``M`` (= F-hat^-1 B*)."""
    nb = spectral_norm(np.asarray(B, dtype=float))
    nm = spectral_norm(np.asarray(M, dtype=float))
    ft = None
    if f_true is not None and fhat is not None:
        ft = float(np.max(np.abs(np.asarray(f_true, float) - np.asarray(fhat, float))))  # ||diag||_2
    return Eq27(norm_B=nb, norm_fhat_inv_bstar=nm, bound=1.0 / (nb * nm), eta0=float(eta0), ftilde_norm=ft)


# --------------------------------------------------------------------------- LQR (Appendix B)
def lqr_design(A, q_diag, r_diag) -> np.ndarray:
    """State feedback K (n x 2n) for the integral-augmented model with the virtual control v.

    Augmented state ``z = [x_r; x]``, ``x_r' = r - x``, ``x' = A x + v`` (v = B F-hat u, eq. 32),
    so ``A_z = [[0, -I], [0, A]]``, ``B_z = [0; I]``. K = R^-1 B_z^T P with P from the Riccati
    equation (eq. A9 with B_z written out), and ``v = -K z``.
    """
    A = as_matrix("A", A)
    n = A.shape[0]
    Az = np.block([[np.zeros((n, n)), -np.eye(n)], [np.zeros((n, n)), A]])
    Bz = np.vstack([np.zeros((n, n)), np.eye(n)])
    Q = np.diag(np.asarray(q_diag, float))
    R = np.diag(np.asarray(r_diag, float))
    if Q.shape != (2 * n, 2 * n) or R.shape != (n, n):
        raise DesignError(f"LQR: Q needs {2 * n} and R {n} diagonal entries, got {len(q_diag)} and {len(r_diag)}")
    if np.any(np.diag(R) <= 0):
        raise DesignError(f"LQR: R must be positive definite, got diag {np.diag(R).tolist()}")
    if np.any(np.diag(Q)[:n] <= 0):
        raise DesignError(f"LQR: the integral states need positive weights (detectability), got {np.diag(Q)[:n].tolist()}")
    try:
        P = sla.solve_continuous_are(Az, Bz, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"LQR: the Riccati equation (A9) has no stabilising solution: {exc}") from None
    K = np.linalg.solve(R, Bz.T @ P)
    if not is_hurwitz(Az - Bz @ K):
        raise DesignError("LQR: closed loop is not stable")
    return K
