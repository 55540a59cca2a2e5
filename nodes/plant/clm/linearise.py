"""The CLM's linearisation at the design point, and its reduction to eq. 45's form.

:func:`jacobian` gives the full small-signal model ``dz' = J dz + G du`` (nine states, inputs
in eq. 45's normalised units) and the output map ``dy = C dz`` to ``[dn_h, dpi_t]`` (normalised
the same way), by central differences of the state equations.

:func:`reduce_oe` brings it to eq. 45's two states as the paper did ("linearizing the component
level model about the design point with a least square method"): the responses of
``[dn_h, dpi_t]`` to a unit step in each input are sampled (every ``sample_s`` over
``span_s``), and the two-state ``(A, B)`` whose own step responses are closest to them in the
least-squares sense (each response scaled by its largest value) is found, starting from eq. 45.

:func:`quasi_steady` is the singular-perturbation view of the same model: the seven volume
states held at their quasi-steady values (``dz_fast' = 0``), the two spools kept. Its
feedthrough ``D`` is what ``[dn_h, dpi_t]`` do at once, before either spool has moved: the
row of pi_t is the jump that eq. 45 (no feedthrough) does not have (docs/clm.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares

from nodes.plant.clm.model import ClmCore

#: eq. 45 (after ERRATA: as printed, the sign flip of ERRATA 2 is in eq. 48 only).
A45 = np.array([[-6.746, -0.306], [0.128, -6.594]])
B45 = np.array([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])
#: Relative step of the central differences, per state and input.
REL_STEP = 1e-6


@dataclass(frozen=True)
class Linearisation:
    """Full linear model at design, and its two-state least-squares reduction."""

    J: np.ndarray
    G: np.ndarray
    C: np.ndarray
    A: np.ndarray
    B: np.ndarray
    #: RMS of the reduced model's step responses against the CLM's, normalised units.
    ls_rms: float

    @property
    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.J)

    def dc_gain_full(self) -> np.ndarray:
        """Steady-state ``dy / du`` of the full model: ``-C J^-1 G``."""
        return -self.C @ np.linalg.solve(self.J, self.G)

    def dc_gain_reduced(self) -> np.ndarray:
        return -np.linalg.solve(self.A, self.B)


def _inputs(core: ClmCore, u_norm, f: float) -> tuple[float, float, float]:
    d, tg = core.design, core.tg
    return d.wf * (1.0 + f * u_norm[0]), tg.a8_m2 * (1.0 + f * u_norm[1]), tg.a125_m2 * (1.0 + f * u_norm[2])


def output_norm(core: ClmCore, x, f: float) -> tuple[float, float]:
    """``[dn_h, dpi_t]`` normalised (one unit = ``f`` of design) at state ``x``."""
    pi_t = x[4] * (1.0 - core.cp.dp_burner) / x[7]
    return (x[0] - 1.0) / f, (pi_t / core.tg.pi_t - 1.0) / f


def jacobian(core: ClmCore, f: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(J, G, C)`` at the design point by central differences."""
    x0 = core.x_design()
    n = len(x0)
    J = np.empty((n, n))
    for i in range(n):
        h = REL_STEP * abs(x0[i])
        xp, xm = list(x0), list(x0)
        xp[i] += h
        xm[i] -= h
        J[:, i] = (np.array(core.derivatives(xp, *_inputs(core, (0, 0, 0), f))[0])
                   - np.array(core.derivatives(xm, *_inputs(core, (0, 0, 0), f))[0])) / (2 * h)
    G = np.empty((n, 3))
    for j in range(3):
        up, um = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        up[j], um[j] = REL_STEP / f, -REL_STEP / f
        G[:, j] = (np.array(core.derivatives(x0, *_inputs(core, up, f))[0])
                   - np.array(core.derivatives(x0, *_inputs(core, um, f))[0])) / (2 * REL_STEP / f)
    C = np.zeros((2, n))
    C[0, 0] = 1.0 / f
    C[1, 4] = 1.0 / (f * x0[4])
    C[1, 7] = -1.0 / (f * x0[7])
    return J, G, C


def step_responses(J, G, C, sample_s: float, span_s: float) -> np.ndarray:
    """``y`` sampled every ``sample_s`` for a unit step in each input: shape (inputs, samples, 2)."""
    n, m = G.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = J, G
    e = expm(big * sample_s)
    ad, bd = e[:n, :n], e[:n, n:]
    k = int(round(span_s / sample_s)) + 1
    out = np.zeros((m, k, C.shape[0]))
    z = np.zeros((n, m))
    for i in range(1, k):
        z = ad @ z + bd
        out[:, i] = (C @ z).T
    return out


def _two_state(theta: np.ndarray, sample_s: float, k: int, m: int) -> np.ndarray:
    a, b = theta[:4].reshape(2, 2), theta[4:].reshape(2, m)
    return step_responses(a, b, np.eye(2), sample_s, (k - 1) * sample_s)


def reduce_oe(J, G, C, sample_s: float = 0.02, span_s: float = 1.5) -> tuple[np.ndarray, np.ndarray, float]:
    """``(A, B, rms)``: the two-state model whose step responses are closest (least squares on the
    sampled outputs, started from eq. 45) to the CLM's; ``rms`` of the output difference."""
    ys = step_responses(J, G, C, sample_s, span_s)
    m, k = G.shape[1], ys.shape[1]
    scale = np.abs(ys).max(axis=1, keepdims=True) + 1e-12  # each response counts alike

    def fun(theta):
        return ((_two_state(theta, sample_s, k, m) - ys) / scale).ravel()

    theta0 = np.concatenate([A45.ravel(), B45.ravel()])
    res = least_squares(fun, theta0, method="lm", xtol=1e-12, ftol=1e-12)
    a, b = res.x[:4].reshape(2, 2), res.x[4:].reshape(2, m)
    rms = float(np.sqrt(np.mean((_two_state(res.x, sample_s, k, m) - ys) ** 2)))
    return a, b, rms


#: The CLM's slow states (the two spools); the rest are volumes (filling times of milliseconds).
SPOOLS = (0, 1)


@dataclass(frozen=True)
class QuasiSteady:
    """``dz_s' = A z_s + B du``, ``dy = C z_s + D du``: the spools, with the volumes residualised."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    def dc_gain(self) -> np.ndarray:
        return self.D - self.C @ np.linalg.solve(self.A, self.B)


def quasi_steady(J, G, C, slow=SPOOLS) -> QuasiSteady:
    """Residualise every state not in ``slow`` (singular perturbation at the fast states'
    quasi-steady values). The steady-state gain is the full model's, exactly."""
    s = list(slow)
    f = [i for i in range(J.shape[0]) if i not in s]
    jfs = np.linalg.solve(J[np.ix_(f, f)], J[np.ix_(f, s)])
    gf = np.linalg.solve(J[np.ix_(f, f)], G[f])
    return QuasiSteady(A=J[np.ix_(s, s)] - J[np.ix_(s, f)] @ jfs, B=G[s] - J[np.ix_(s, f)] @ gf,
                       C=C[:, s] - C[:, f] @ jfs, D=-C[:, f] @ gf)


def linearise(core: ClmCore, f: float = 0.185) -> Linearisation:
    J, G, C = jacobian(core, f)
    A, B, rms = reduce_oe(J, G, C)
    return Linearisation(J=J, G=G, C=C, A=A, B=B, ls_rms=rms)


def relative_errors(lin: Linearisation) -> tuple[np.ndarray, np.ndarray]:
    """Per entry ``(X - X45) / |X45|`` for A and B."""
    return (lin.A - A45) / np.abs(A45), (lin.B - B45) / np.abs(B45)
