"""``[controller]`` of config/rig.toml: the core node's design model, laws and observer.

Every number the paper leaves out (S1, Phi, eta0, gamma, the boundary layers, the excitation
threshold) lives here and not in code; the defaults are those of ERRATA item 10 and the paper's
Section 3 (rho = 4, delta = 0.0008, A22s = -1, Q2 = 1). All quantities are in the paper's
normalised deviations (one unit = :attr:`ControllerParams.norm_unit_pct` % of the design value).

Shape checks happen at load time (a ConfigError names the key); the design conditions (rank,
m <= p < n, stable A11, Hurwitz S1, ...) are checked when the design is computed and raise
:class:`rig.errors.DesignError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import math

from rig.config import NON_NEGATIVE, POSITIVE, num

#: Law names accepted by [controller].law and Controller.set_law.
LAWS = ("lqr", "smc", "ca", "asmc")
#: Allocation names (ERRATA item 5).
ALLOCATIONS = ("eq34", "min_effort")


def each(default: list, check, expect: str):
    """A list field whose every element must pass ``check`` (the loader names the bad index)."""
    return field(default_factory=lambda d=default: list(d), metadata={"check": check, "expect": expect, "each": True})


def _shape(m) -> tuple[int, int]:
    return (len(m), len(m[0]) if m else 0)


def _matrix_ok(m) -> bool:
    return bool(m) and all(len(row) == len(m[0]) and len(row) > 0 for row in m)


@dataclass(frozen=True)
class ObserverParams:
    """``[controller.observer]``: the sliding-mode observer (eqs. 6, 7, 14) and eq. 15."""

    #: Actuators whose effectiveness is reconstructed (names from [controller].inputs). The other
    #: actuators' commands enter the observer as known inputs (nominal effectiveness).
    actuators: list[str] = num(["a8"])
    #: Measured outputs the observer uses (names from [controller].outputs); ERRATA item 1.
    outputs: list[str] = num(["pi_t"])
    #: rho_1 of eq. 7; must exceed ||F_loss u|| (eq. 8).
    rho: float = num(4.0, **POSITIVE)
    #: delta of eq. 14 (boundary layer of the output injection), normalised units.
    delta: float = num(0.0008, **POSITIVE)
    #: A22s of eq. 6, a stable p x p design matrix.
    a22s: list[list[float]] = num([[-1.0]])
    #: Q2 of eq. 9, symmetric positive definite, p x p.
    q2: list[list[float]] = num([[1.0]])
    #: |command deviation| below which an actuator's effectiveness cannot be seen (ERRATA 4):
    #: the estimate is held and flagged. Normalised units.
    excitation_min: float = num(0.02, **POSITIVE)
    #: Longest integration step of the observer in seconds. The observer uses an implicit
    #: (backward Euler, solved exactly) step for the stiff output-error channel and an exact
    #: discretisation for the rest, so one step per core period (2 ms) is stable; a smaller
    #: value splits each call into substeps.
    max_step_s: float = num(0.002, **POSITIVE)
    #: Time constant of a first-order low-pass on the reconstructed effectiveness, seconds
    #: (0 = none). It only runs while the estimate is valid (excited and sliding).
    filter_tau_s: float = num(0.02, **NON_NEGATIVE)

    def _check(self, where) -> None:
        p = len(self.outputs)
        for key in ("a22s", "q2"):
            m = getattr(self, key)
            if not _matrix_ok(m) or _shape(m) != (p, p):
                raise where.child(key).error(f"a {p} x {p} matrix (one row per observer output)",
                                             m if _matrix_ok(m) else m)
        if len(set(self.actuators)) != len(self.actuators) or not self.actuators:
            raise where.child("actuators").error("a non-empty list of distinct actuator names", self.actuators)
        if len(set(self.outputs)) != len(self.outputs) or not self.outputs:
            raise where.child("outputs").error("a non-empty list of distinct output names", self.outputs)


@dataclass(frozen=True)
class LqrParams:
    """``[controller.lqr]``: the LQR baseline (Appendix B) on the integral-augmented model."""

    #: Diagonal of Q for the augmented state [x_r; x] (2n values).
    q: list[float] = each([100.0, 100.0, 1.0, 1.0], lambda v: v >= 0, "numbers >= 0")
    #: Diagonal of R for the virtual control v (n values).
    r: list[float] = each([1.0, 1.0], lambda v: v > 0, "positive numbers")


@dataclass(frozen=True)
class ControllerParams:
    """``[controller]``: design model, law, allocation, F-hat and the law parameters."""

    #: Law at start: lqr | smc | ca | asmc.
    law: Literal["lqr", "smc", "ca", "asmc"] = "smc"
    #: Allocation: "eq34" (u = F^-1 B* v, B* = W B^T (B W B^T)^-1, eqs. 34-35, which minimise
    #: (F u)^T W^-1 (F u)) or "min_effort" (the exact minimiser of u^T W u s.t. B F u = v).
    allocation: Literal["eq34", "min_effort"] = "eq34"
    #: Diagonal of the allocation weight W (eq. 33; positive, ERRATA item 5), one per input.
    weights: list[float] = each([1.0, 1.0, 1.0], lambda v: v > 0, "positive numbers")
    #: Where F-hat comes from at start: a fixed value (`fhat`) or the observer.
    fhat_source: Literal["fixed", "observer"] = "fixed"
    #: Fixed F-hat diagonal (and the observer's prior), one per input, each in [0, 1].
    fhat: list[float] = each([1.0, 1.0, 1.0], lambda v: 0.0 <= v <= 1.0, "numbers in [0, 1]")
    #: Lower bound of F-hat where the law needs F-hat^-1: the ASMC projection (ERRATA 7) and
    #: the observer-fed F-hat are kept in [fhat_min, 1].
    fhat_min: float = num(0.05, check=lambda v: 0.0 < v < 1.0, expect="a number in (0, 1)")
    #: Input and output names, in the order of the model's columns and rows.
    inputs: list[str] = num(["wf", "a8", "a125"])
    outputs: list[str] = num(["nh", "pi_t"])
    #: Design model A (n x n) and B (n x m) of eq. 45, states = outputs, normalised deviations.
    model_a: list[list[float]] = num([[-6.746, -0.306], [0.128, -6.594]])
    model_b: list[list[float]] = num([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])
    #: S1 of eq. 19 (S2 = I); the sliding dynamics are x_r' = S1 x_r + r (eq. 20), so S1 must
    #: be Hurwitz. ERRATA 10: -2 I settles in about 2 s.
    s1: list[list[float]] = num([[-2.0, 0.0], [0.0, -2.0]])
    #: Phi of eq. 24, symmetric positive definite.
    phi: list[list[float]] = num([[5.0, 0.0], [0.0, 5.0]])
    #: eta0 of eq. 25, the assumed bound on ||F-tilde||.
    eta0: float = num(0.25, **NON_NEGATIVE)
    #: Boundary layer of the SMC switching term s / (||s|| + epsilon) (ERRATA 9). ERRATA's 0.01
    #: suits a 1 ms loop with fresh measurements; with the rig's sensor data at 100 Hz, held
    #: over five 2 ms periods, 0.01 lets the switching term limit-cycle, 0.02 does not.
    epsilon: float = num(0.02, **POSITIVE)
    #: Adaptation gain gamma of eq. 40 (diagonal, projected update).
    gamma: float = num(50.0, **POSITIVE)
    #: Time constant (s) with which the bumpless-transfer offset of a start, law switch or
    #: F-hat change decays.
    bumpless_tau_s: float = num(0.5, **POSITIVE)
    #: Symmetric command limit per input, normalised (0 = no limit).
    u_limit: list[float] = each([0.0, 0.0, 0.0], lambda v: v >= 0, "numbers >= 0")
    #: Percent of the design value per normalised unit (ERRATA 11).
    norm_unit_pct: float = num(18.5, **POSITIVE)
    observer: ObserverParams = field(default_factory=ObserverParams)
    lqr: LqrParams = field(default_factory=LqrParams)

    @property
    def n(self) -> int:
        return len(self.model_a)

    @property
    def m(self) -> int:
        return len(self.model_b[0])

    def _check(self, where) -> None:
        n = len(self.model_a)
        if not _matrix_ok(self.model_a) or _shape(self.model_a) != (n, n):
            raise where.child("model_a").error("a square matrix (array of equal-length rows)", self.model_a)
        if not _matrix_ok(self.model_b) or len(self.model_b) != n:
            raise where.child("model_b").error(f"a matrix with {n} rows (one per state)", self.model_b)
        m = len(self.model_b[0])
        if len(self.outputs) != n or len(set(self.outputs)) != n:
            raise where.child("outputs").error(f"{n} distinct names (states = outputs)", self.outputs)
        if len(self.inputs) != m or len(set(self.inputs)) != m:
            raise where.child("inputs").error(f"{m} distinct names (one per column of model_b)", self.inputs)
        for key in ("s1", "phi"):
            v = getattr(self, key)
            if not _matrix_ok(v) or _shape(v) != (n, n):
                raise where.child(key).error(f"a {n} x {n} matrix", v)
        for key in ("weights", "fhat", "u_limit"):
            v = getattr(self, key)
            if len(v) != m:
                raise where.child(key).error(f"{m} values (one per input {', '.join(self.inputs)})", v)
        for key, v in (("lqr.q", self.lqr.q), ("lqr.r", self.lqr.r)):
            want = 2 * n if key == "lqr.q" else n
            if len(v) != want:
                raise where.child("lqr").child(key[4:]).error(f"{want} values", v)
        for i, a in enumerate(self.observer.actuators):
            if a not in self.inputs:
                raise where.child("observer").child("actuators").child(i).error(
                    "one of " + ", ".join(self.inputs), a)
        for i, o in enumerate(self.observer.outputs):
            if o not in self.outputs:
                raise where.child("observer").child("outputs").child(i).error(
                    "one of " + ", ".join(self.outputs), o)
        for key in ("model_a", "model_b", "s1", "phi"):
            for row in getattr(self, key):
                if not all(math.isfinite(x) for x in row):
                    raise where.child(key).error("finite numbers", row)
