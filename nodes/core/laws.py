"""Control allocation and the four control laws: LQR, robust SMC, CA form of SMC, adaptive SMC.

All laws share the integral action of eq. 17 (``x_r' = r - x``) and the switching function of
eq. 19 with S2 = I (``s = S1 x_r + x``), which every law reports. They produce the command

.. math:: u = M(\\hat F) v, \\qquad B \\hat F M = I

where M is the allocation matrix (the paper's ``F-hat^-1 B*``, :class:`Allocation`) and v the
virtual control of eq. 32. Per step a law does :meth:`Law.command` (from x_r, x, r) and then
:meth:`Law.advance` (integrator, adaptation). :meth:`Law.reset` sets the integrator so that the
law's virtual control equals a given v0: the bumpless start and switch of
:class:`nodes.core.controller.Controller`.

The per-step code is plain Python on tuples (see :mod:`nodes.core._small`).
"""

from __future__ import annotations

import math

import numpy as np

from nodes.core import _small as sm
from nodes.core.design import SmcDesign, allocation_matrix, b_star
from rig.errors import DesignError

#: eta0 is clipped to this fraction of the eq. 27 bound, so that the gain of eq. 25 stays finite
#: (at the paper's operating point, F-hat = diag(1, 0.5, 1) and eta0 = 0.25, the ratio is 0.78).
ETA0_CLIP = 0.8


# --------------------------------------------------------------------------- allocation
class Allocation:
    """``u = M v`` with ``B F-hat M = I`` for the current F-hat (eqs. 32-35, ERRATA 5).

    ``name`` is ``"eq34"`` (``M = F-hat^-1 W B^T (B W B^T)^-1``) or ``"min_effort"``
    (``M = W^-1 F-hat B^T (B F-hat W^-1 F-hat B^T)^-1``). :meth:`matrix` gives M for the direct
    form of eq. 24; :meth:`allocate` applies it to v in stages, as the CA form of eq. 34 does.

    Examples
    --------
    >>> al = Allocation("eq34", [[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]], [1, 1, 1], [1, 0.5, 1])
    >>> round(al.norm_M, 4)
    0.8995
    """

    def __init__(self, name: str, B, weights, fhat):
        if name not in ("eq34", "min_effort"):
            raise DesignError(f"allocation: expected one of eq34, min_effort, got {name!r}")
        self.name = name
        self.B = sm.mat(B)
        self.n, self.m = len(self.B), len(self.B[0])
        self.w = [float(x) for x in weights]
        self.winv = [1.0 / x for x in self.w]
        self.Bstar = sm.mat(b_star(np.array(self.B), self.w))  # eq. 35, m x n
        self.fhat: list[float] = []
        self.set_fhat(fhat)

    def set_fhat(self, fhat) -> None:
        """Recompute M and ||M|| for a new F-hat diagonal (DesignError if not allocatable)."""
        f = [float(x) for x in fhat]
        if f == self.fhat:
            return
        if self.name == "eq34":
            if min(f) <= 0.0:
                raise DesignError(f"allocation eq34: F-hat^-1 needs every entry > 0, got {f}")
            self._finv = [1.0 / x for x in f]
            M = tuple(tuple(b * fi for b in row) for row, fi in zip(self.Bstar, self._finv))
        else:
            BF = tuple(tuple(b * fj for b, fj in zip(row, f)) for row in self.B)
            G = tuple(tuple(sum(BF[i][k] * self.winv[k] * BF[j][k] for k in range(self.m)) for j in range(self.n))
                      for i in range(self.n))
            try:
                Ginv = sm.inv(G)
            except np.linalg.LinAlgError:
                raise DesignError(f"allocation min_effort: B F-hat is rank deficient for F-hat {f}") from None
            if not all(math.isfinite(x) for row in Ginv for x in row):
                raise DesignError(f"allocation min_effort: B F-hat is rank deficient for F-hat {f}")
            self._Ginv = Ginv
            self._WFBt = tuple(tuple(self.winv[k] * BF[i][k] for i in range(self.n)) for k in range(self.m))
            M = sm.mm(self._WFBt, Ginv)
        self.fhat = f
        self.M = M
        self.norm_M = sm.norm2(M)

    def matrix(self):
        """M, the paper's F-hat^-1 B* (m x n)."""
        return self.M

    def allocate(self, v) -> list[float]:
        """u = M v computed in stages: eq. 34 (F-hat^-1 (B* v)) or (W^-1 F B^T)(G^-1 v)."""
        if self.name == "eq34":
            z = sm.mv(self.Bstar, v)
            return [zi * fi for zi, fi in zip(z, self._finv)]
        return sm.mv(self._WFBt, sm.mv(self._Ginv, v))

    def reference_matrix(self) -> np.ndarray:
        """M from :func:`nodes.core.design.allocation_matrix` (numpy), for checks."""
        return allocation_matrix(self.name, np.array(self.B), self.fhat, self.w)


# --------------------------------------------------------------------------- laws
class Law:
    """Base of the laws: integral action, switching function, bumpless reset.

    Subclasses implement :meth:`command` and, if they need it, :meth:`_linear_reset`.
    After :meth:`command`, ``self.s`` (switching function), ``self.v`` (virtual control,
    ``B F-hat u``) and ``self.rho`` (gain of the switching term, 0 when none) are set.
    """

    name = "law"

    def __init__(self, smc: SmcDesign, *, eta0: float = 0.25, epsilon: float = 0.01, gamma: float = 20.0,
                 fhat_min: float = 0.05):
        self.smc = smc
        n = smc.A.shape[0]
        self.n = n
        self.S1 = sm.mat(smc.S1)
        self.K_s = sm.mat(-(smc.A_s + smc.Phi))  # -(A_s + Phi) of eq. 24
        self.K_xr = sm.mat(-smc.A_x)  # -A_x
        self.K_r = sm.mat(-smc.S1)  # -S1
        self.norm_B = smc.norm_B
        self.Bt = sm.mat(smc.B.T)
        self.eta0 = float(eta0)
        self.epsilon = float(epsilon)
        self.gamma = float(gamma)
        self.fhat_min = float(fhat_min)
        self.x_r = [0.0] * n
        self.s = [0.0] * n
        self.v = [0.0] * n
        self.rho = 0.0
        self.eta0_clipped = False
        # for the bumpless reset: v_l = -Phi s - (A - S1) x - S1 r (eq. 24 with eq. 19 substituted)
        self._Phi = smc.Phi
        self._AmS1 = smc.A - smc.S1

    # the robust gain of eqs. 25 and 37
    def robust_gain(self, norm_M: float) -> float:
        """``eta0 ||B|| / (1 - eta0 ||B|| ||M||)``; eta0 is clipped to ETA0_CLIP (80 %) of the eq. 27 bound
        when it exceeds it (flagged in ``eta0_clipped``), so the gain stays finite."""
        eta = self.eta0
        bound = 1.0 / (self.norm_B * norm_M)
        self.eta0_clipped = eta >= ETA0_CLIP * bound and eta > 0
        if self.eta0_clipped:
            eta = ETA0_CLIP * bound
        return eta * self.norm_B / (1.0 - eta * self.norm_B * norm_M)

    def switching(self, x) -> list[float]:
        """s = S1 x_r + x (eq. 19, S2 = I)."""
        return sm.add(sm.mv(self.S1, self.x_r), x)

    def linear_v(self, s, x, r) -> list[float]:
        """v_l = -(A_s + Phi) s - A_x x_r - S1 r (eqs. 24, 36)."""
        return sm.add3(sm.mv(self.K_s, s), sm.mv(self.K_xr, self.x_r), sm.mv(self.K_r, r))

    def command(self, x, r, alloc: Allocation) -> list[float]:
        raise NotImplementedError

    def advance(self, dt: float, x, r, u) -> None:
        """Integrate x_r' = r - x (eq. 17) over dt (forward Euler on the held values)."""
        self.x_r = [xr + dt * (ri - xi) for xr, ri, xi in zip(self.x_r, r, x)]

    def reset(self, x, r, v0) -> None:
        """Set x_r so that the law's linear virtual control equals ``v0`` at (x, r)."""
        self.x_r = self._linear_reset(np.asarray(x, float), np.asarray(r, float), np.asarray(v0, float))
        self.s = self.switching(list(map(float, x)))

    def _linear_reset(self, x, r, v0) -> list[float]:
        # v_l = -Phi s - (A - S1) x - S1 r = v0  =>  s0; then x_r = S1^-1 (s0 - x)
        s0 = -np.linalg.solve(self._Phi, v0 + self._AmS1 @ x + self.smc.S1 @ r)
        return [float(v) for v in np.linalg.solve(self.smc.S1, s0 - x)]


class SmcLaw(Law):
    """Robust SMC, direct form (eqs. 23-25) with a boundary layer (ERRATA 9).

    .. math::
        u_l &= \\hat F^{-1} B^* [-(A_s + \\Phi) s - A_x x_r - S_1 r] \\\\
        u_n &= -\\rho_2 \\hat F^{-1} B^* \\frac{s}{\\|s\\| + \\epsilon}, \\quad
        \\rho_2 = \\frac{\\eta_0 \\|B\\|}{1 - \\eta_0 \\|B\\| \\|\\hat F^{-1} B^*\\|} \\|u_l\\|

    >>> import numpy as np
    >>> from nodes.core.design import smc_design
    >>> d = smc_design([[-6.746, -0.306], [0.128, -6.594]], [[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]],
    ...                -2 * np.eye(2), 5 * np.eye(2))
    >>> law = SmcLaw(d); al = Allocation("eq34", d.B, [1, 1, 1], [1, 1, 1])
    >>> law.reset([0, 0], [0, 0], [0, 0]); [round(u, 9) for u in law.command([0, 0], [0, 0], al)]
    [0.0, 0.0, 0.0]
    """

    name = "smc"

    def command(self, x, r, alloc: Allocation) -> list[float]:
        s = self.switching(x)
        M = alloc.matrix()
        v_l = self.linear_v(s, x, r)
        u_l = sm.mv(M, v_l)
        self.rho = rho2 = self.robust_gain(alloc.norm_M) * sm.norm(u_l)  # eq. 25
        k = -rho2 / (sm.norm(s) + self.epsilon)
        u = sm.add(u_l, sm.mv(M, [k * si for si in s]))  # u_n of eq. 24
        self.s = s
        self.v = [a + k * b for a, b in zip(v_l, s)]  # B F-hat u, since B F-hat M = I
        return u


class CaLaw(Law):
    """SMC in control-allocation form (eqs. 32, 34, 36, 37) with a boundary layer.

    .. math::
        v_l &= -(A_s + \\Phi) s - A_x x_r - S_1 r, \\quad
        v_n = -\\rho \\frac{s}{\\|s\\| + \\epsilon}, \\quad
        \\rho = \\frac{\\eta_0 \\|B\\|}{1 - \\eta_0 \\|B\\| \\|\\hat F^{-1} B^*\\|} \\|\\hat F^{-1} B^* v_l\\| \\\\
        u &= \\hat F^{-1} B^* (v_l + v_n)

    Theorem 3: with the same B* this equals :class:`SmcLaw`.
    """

    name = "ca"

    def command(self, x, r, alloc: Allocation) -> list[float]:
        s = self.switching(x)
        v_l = self.linear_v(s, x, r)
        self.rho = rho = self.robust_gain(alloc.norm_M) * sm.norm(alloc.allocate(v_l))  # eq. 37
        k = -rho / (sm.norm(s) + self.epsilon)
        v = [a + k * b for a, b in zip(v_l, s)]  # eq. 36
        self.s, self.v = s, v
        return alloc.allocate(v)  # eq. 34


class AsmcLaw(Law):
    """Adaptive SMC (eqs. 39-40) with a diagonal F-hat, projected to [fhat_min, 1] (ERRATA 7).

    .. math::
        u = \\hat F^{-1} B^* [-(A_s + \\Phi) s - A_x x_r - S_1 r], \\qquad
        \\dot{\\hat f}_i = \\gamma (B^T s)_i u_i \\text{ projected on } [f_{min}, 1]

    The diagonal of eq. 40's ``gamma (s^T B)^T u^T``; with it the Lyapunov function of eq. 41
    still decreases (eq. 42) while F-hat is inside the box. The law owns its F-hat (an
    :class:`Allocation` of its own), seeded at reset from the controller's F-hat.
    """

    name = "asmc"

    def __init__(self, smc: SmcDesign, **kw):
        super().__init__(smc, **kw)
        self.alloc: Allocation | None = None

    def seed(self, alloc: Allocation) -> None:
        """Take the allocation's kind, weights and F-hat as the adaptive start."""
        f = [min(1.0, max(self.fhat_min, x)) for x in alloc.fhat]
        self.alloc = Allocation(alloc.name, np.array(alloc.B), alloc.w, f)

    def command(self, x, r, alloc: Allocation) -> list[float]:
        if self.alloc is None or self.alloc.name != alloc.name:
            self.seed(alloc)
        s = self.switching(x)
        v = self.linear_v(s, x, r)
        self.s, self.v, self.rho = s, v, 0.0
        return self.alloc.allocate(v)  # eq. 39

    def advance(self, dt: float, x, r, u) -> None:
        super().advance(dt, x, r, u)
        g = sm.mv(self.Bt, self.s)  # (s^T B)^T
        k = dt * self.gamma
        lo = self.fhat_min
        f = [min(1.0, max(lo, fi + k * gi * ui)) for fi, gi, ui in zip(self.alloc.fhat, g, u)]
        self.alloc.set_fhat(f)

    @property
    def fhat(self) -> list[float]:
        return list(self.alloc.fhat) if self.alloc is not None else []


class LqrLaw(Law):
    """LQR baseline (Appendix B) on the integral-augmented model, v = -K [x_r; x], u = M v."""

    name = "lqr"

    def __init__(self, smc: SmcDesign, K, **kw):
        super().__init__(smc, **kw)
        K = np.asarray(K, dtype=float)
        n = self.n
        self._Kr_np, self._Kx_np = K[:, :n], K[:, n:]
        self.nKr = sm.mat(-self._Kr_np)
        self.nKx = sm.mat(-self._Kx_np)

    def command(self, x, r, alloc: Allocation) -> list[float]:
        self.s = self.switching(x)
        self.v = v = sm.add(sm.mv(self.nKr, self.x_r), sm.mv(self.nKx, x))
        self.rho = 0.0
        return alloc.allocate(v)

    def _linear_reset(self, x, r, v0) -> list[float]:
        # -K_r x_r - K_x x = v0
        return [float(v) for v in np.linalg.solve(self._Kr_np, -(v0 + self._Kx_np @ x))]


LAW_CLASSES = {"lqr": LqrLaw, "smc": SmcLaw, "ca": CaLaw, "asmc": AsmcLaw}
