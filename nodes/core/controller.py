"""The core node's controller: observer + law + allocation, one ``update(dt, y, r)`` per period.

See the package docstring (:mod:`nodes.core`) for the API and its timing.
"""

from __future__ import annotations

import logging
import math
import warnings
from typing import Any
from collections.abc import Sequence

import numpy as np

from nodes.core.design import Eq27, design_observer, eq27, lqr_design, smc_design
from nodes.core.laws import LAW_CLASSES, Allocation, AsmcLaw, Law, LqrLaw
from nodes.core.observer import SlidingModeObserver
from nodes.core.params import ALLOCATIONS, LAWS, ControllerParams
from rig.errors import DesignError, UsageError

log = logging.getLogger("nodes.core")


class Controller:
    """Sliding-mode fault-tolerant controller of Yuan et al. 2021 for one design model.

    Build with :meth:`from_params`; call :meth:`reset` once with the first measurement, then
    :meth:`update` every period. :meth:`set_law`, :meth:`set_fhat` and :meth:`set_allocation`
    may be called between updates; they are bumpless and raise :class:`rig.errors.RigError`
    (leaving the controller as it was) on bad input. Everything is in normalised deviations.

    Examples
    --------
    >>> from nodes.core.params import ControllerParams
    >>> ctrl = Controller.from_params(ControllerParams())
    >>> ctrl.reset([0.0, 0.0])
    >>> u = ctrl.update(0.002, [0.0, 0.0], [0.0, 0.1])
    >>> len(u), ctrl.status()["law"]
    (3, 'smc')
    """

    def __init__(self, params: ControllerParams):
        self.params = params
        A = np.array(params.model_a, dtype=float)
        B = np.array(params.model_b, dtype=float)
        self.A, self.B = A, B
        self.n, self.m = B.shape
        self.inputs = list(params.inputs)
        self.outputs = list(params.outputs)
        self.smc = smc_design(A, B, params.s1, params.phi)
        op = params.observer
        #: Indices into the inputs of the actuators whose effectiveness the observer estimates,
        #: of the other (known) inputs, and into the outputs of the measured ones it uses.
        self.obs_idx = [self.inputs.index(a) for a in op.actuators]
        self.known_idx = [i for i in range(self.m) if i not in self.obs_idx]
        self.out_idx = [self.outputs.index(o) for o in op.outputs]
        C_obs = np.eye(self.n)[self.out_idx]
        self.obs_design = design_observer(A, B[:, self.obs_idx], C_obs, op.a22s, op.q2, op.rho, op.delta)
        self.observer = SlidingModeObserver(
            self.obs_design, B[:, self.known_idx], excitation_min=op.excitation_min, max_step_s=op.max_step_s,
            filter_tau_s=op.filter_tau_s, f_prior=[params.fhat[i] for i in self.obs_idx],
        )
        kw = dict(eta0=params.eta0, epsilon=params.epsilon, gamma=params.gamma, fhat_min=params.fhat_min)
        self.lqr_K = lqr_design(A, params.lqr.q, params.lqr.r)
        self.laws: dict[str, Law] = {
            "lqr": LqrLaw(self.smc, self.lqr_K, **kw),
            **{k: LAW_CLASSES[k](self.smc, **kw) for k in ("smc", "ca", "asmc")},
        }
        self._fhat_fixed = [float(f) for f in params.fhat]
        self._fhat_source = params.fhat_source
        self._limit = [float(x) for x in params.u_limit]
        self.alloc = Allocation(params.allocation, B, params.weights, self._fhat_wanted())
        self.law: Law = self.laws[params.law]
        self._tau = params.bumpless_tau_s
        self._decay_dt = -1.0
        self._decay = 1.0
        self.y = [0.0] * self.n
        self.r = [0.0] * self.n
        self.u = [0.0] * self.m
        self.bias = [0.0] * self.m
        self._bias_on = False
        self.saturated = False
        self.bad_inputs = 0
        self.alloc_refusals = 0
        self.start_report = ""
        self.reset([0.0] * self.n)

    @classmethod
    def from_params(cls, params: ControllerParams) -> Controller:
        """Design everything for ``params`` (DesignError names a failing condition).

        A model, weights or gains that are finite but numerically unusable (a singular or
        overflowing matrix, e.g. an entry of 1e300 or 1e-300) are a DesignError too, not a numpy
        exception or a stream of floating-point warnings.
        """
        try:
            with np.errstate(over="raise", divide="raise", invalid="raise"), warnings.catch_warnings():
                warnings.simplefilter("error", RuntimeWarning)
                return cls(params)
        except (np.linalg.LinAlgError, FloatingPointError, RuntimeWarning) as exc:
            what = str(exc).split("\n")[0].strip() or type(exc).__name__
            raise DesignError(f"control design: numerically unusable for [controller] (model_a, model_b, "
                              f"weights and gains): {what}") from None

    # ------------------------------------------------------------------ F-hat
    def _fhat_wanted(self) -> list[float]:
        f = list(self._fhat_fixed)
        if self._fhat_source == "observer":
            lo = self.params.fhat_min
            for k, i in enumerate(self.obs_idx):
                f[i] = min(1.0, max(lo, self.observer.f_hat[k]))
        return f

    @property
    def active_alloc(self) -> Allocation:
        law = self.law
        if isinstance(law, AsmcLaw) and law.alloc is not None:
            return law.alloc
        return self.alloc

    # ------------------------------------------------------------------ start, switch
    def reset(self, y: Sequence[float], r: Sequence[float] | None = None, u_now: Sequence[float] | None = None) -> None:
        """Start: observer at x-hat = y, law integrator so that the first command is ``u_now``
        (default zeros). The observer's estimate restarts from the prior (fixed F-hat)."""
        self.y = self._vec(y, self.n, "y")
        self.r = [0.0] * self.n if r is None else self._vec(r, self.n, "r")
        u_now = [0.0] * self.m if u_now is None else self._vec(u_now, self.m, "u_now")
        self.observer.reset(self.y)
        if self._fhat_source == "observer":
            self.alloc.set_fhat(self._fhat_wanted())
        self._bumpless(u_now)

    def resume(self, y: Sequence[float], r: Sequence[float], u_now: Sequence[float]) -> None:
        """Go on after a hold (the law was not run while the demand ``u_now`` was held): the
        observer restarts at x-hat = y; the law keeps its state, its integrator above all (it holds
        the integral of the tracking error that the plant really had, the fault's share
        included), and the command starts at ``u_now`` through the decaying offset. A
        :meth:`reset` would instead rebuild the integrator from ``u_now`` through the model and
        F-hat: with an actuator that does less than F-hat says (A8 locked, F-hat 0.4) that
        integrator is wrong, and the loop runs away after every hold."""
        y = self._vec(y, self.n, "y")
        r = self._vec(r, self.n, "r")
        u_now = self._vec(u_now, self.m, "u_now")
        self.observer.reset(y)
        if self._fhat_source == "observer":
            self.alloc.set_fhat(self._fhat_wanted())
        u_first = self.law.command(y, r, self.active_alloc)
        self.bias = [a - b for a, b in zip(u_now, u_first)]
        self._bias_on = any(abs(b) > 0.0 for b in self.bias)
        self.u, self.y, self.r = list(u_now), y, r

    def set_law(self, name: str) -> None:
        """Switch to law ``name`` (lqr | smc | ca | asmc), bumplessly from the last command."""
        if name not in LAWS:
            raise UsageError(f"controller law: expected one of {', '.join(LAWS)}, got {name!r}")
        self.law = self.laws[name]
        self._bumpless(self.u)

    def set_allocation(self, name: str) -> None:
        """Switch the allocation (eq34 | min_effort), bumplessly."""
        if name not in ALLOCATIONS:
            raise UsageError(f"controller allocation: expected one of {', '.join(ALLOCATIONS)}, got {name!r}")
        alloc = Allocation(name, self.B, self.params.weights, self._fhat_wanted())
        self.alloc = alloc
        self._bumpless(self.u)

    def set_fhat(self, value: Sequence[float] | float | None = None, *, actuator: str | int | None = None) -> None:
        """Set F-hat: ``None`` = take it from the observer; a sequence = a fixed diagonal;
        ``value`` with ``actuator`` (name or index) = change one fixed entry. Bumpless.

        The controller is unchanged when the value is refused (out of [0, 1], or 0 with the
        eq34 allocation, which needs F-hat^-1).
        """
        fixed = list(self._fhat_fixed)
        source = self._fhat_source
        if value is None and actuator is None:
            source = "observer"
        elif actuator is not None:
            idx = actuator if isinstance(actuator, int) else (self.inputs.index(actuator) if actuator in self.inputs else -1)
            if not 0 <= idx < self.m:
                raise UsageError(f"F-hat actuator: expected one of {', '.join(self.inputs)}, got {actuator!r}")
            fixed[idx] = self._unit(value, f"F-hat {self.inputs[idx]}")
            source = "fixed"
        else:
            vals = self._vec(value, self.m, "F-hat")
            fixed = [self._unit(v, f"F-hat {nm}") for v, nm in zip(vals, self.inputs)]
            source = "fixed"
        old = (self._fhat_fixed, self._fhat_source)
        self._fhat_fixed, self._fhat_source = fixed, source
        try:
            trial = Allocation(self.alloc.name, self.B, self.params.weights, self._fhat_wanted())
        except DesignError:
            self._fhat_fixed, self._fhat_source = old
            raise
        self.alloc = trial
        self._bumpless(self.u)

    def _bumpless(self, u_now: list[float]) -> None:
        law = self.law
        if isinstance(law, AsmcLaw):
            law.seed(self.alloc)
        alloc = self.active_alloc
        v0 = [sum(self.B[i, j] * alloc.fhat[j] * u_now[j] for j in range(self.m)) for i in range(self.n)]  # B F-hat u
        law.reset(self.y, self.r, v0)
        u_first = law.command(self.y, self.r, alloc)
        self.bias = [a - b for a, b in zip(u_now, u_first)]
        self._bias_on = any(abs(b) > 0.0 for b in self.bias)
        self.u = list(u_now)
        rep = self.eq27()
        self.start_report = (f"{law.name} ({alloc.name}, F-hat {self.fhat_source} {[round(f, 4) for f in alloc.fhat]}): "
                             + rep.describe() + (" [eq. 27 is Theorem 2's condition; this law does not rely on it]"
                                                 if law.name in ("lqr", "asmc") else ""))
        log.info("%s", self.start_report)

    # ------------------------------------------------------------------ the period
    def update(self, dt: float, y: Sequence[float], r: Sequence[float]) -> list[float]:
        """One period: observer step (with the previous command), F-hat, law, bumpless offset,
        limits, integrator/adaptation. Returns u (one command per input, normalised).

        Non-finite ``y``, ``r`` or ``dt`` hold the last command and count in ``bad_inputs``.
        """
        try:
            y = [float(v) for v in y]
            r = [float(v) for v in r]
            dt = float(dt)
            ok = len(y) == self.n and len(r) == self.n and dt > 0.0 and all(map(math.isfinite, y)) and all(map(math.isfinite, r)) and math.isfinite(dt)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            self.bad_inputs += 1
            return list(self.u)
        u_prev = self.u
        oi = self.obs_idx
        self.observer.step(dt, [y[j] for j in self.out_idx], [u_prev[i] for i in oi],
                           [u_prev[i] for i in self.known_idx])
        if self._fhat_source == "observer":
            f = self._fhat_wanted()
            if f != self.alloc.fhat:
                try:
                    self.alloc.set_fhat(f)
                except DesignError:
                    self.alloc_refusals += 1
        law = self.law
        u = law.command(y, r, self.active_alloc)
        if self._bias_on:
            if dt != self._decay_dt:
                self._decay_dt, self._decay = dt, math.exp(-dt / self._tau)
            b = self.bias
            u = [a + c for a, c in zip(u, b)]
            k = self._decay
            self.bias = b = [k * c for c in b]
            if max(map(abs, b)) < 1e-12:
                self._bias_on = False
        sat = False
        lim = self._limit
        for i in range(self.m):
            L = lim[i]
            if L > 0.0:
                if u[i] > L:
                    u[i], sat = L, True
                elif u[i] < -L:
                    u[i], sat = -L, True
        self.saturated = sat
        law.advance(dt, y, r, u)
        self.u, self.y, self.r = u, y, r
        return u

    # ------------------------------------------------------------------ reporting
    @property
    def fhat_source(self) -> str:
        return self._fhat_source

    @property
    def fhat(self) -> list[float]:
        """F-hat in use by the law (the adaptive one for asmc)."""
        return list(self.active_alloc.fhat)

    def eq27(self, f_true: Sequence[float] | None = None) -> Eq27:
        """Theorem 2's condition for the current F-hat and allocation; with the true F known
        (simulation), ``inside`` compares ||F - F-hat||, else the assumed eta0."""
        alloc = self.active_alloc
        return eq27(self.B, np.array(alloc.M), self.params.eta0, f_true, alloc.fhat if f_true is not None else None)

    def status(self) -> dict[str, Any]:
        """Live status: law, allocation, s, v, F-hat (in use, fixed, observer), eq. 27, flags."""
        alloc = self.active_alloc
        law = self.law
        bound = 1.0 / (law.norm_B * alloc.norm_M)
        obs = self.observer
        return {
            "law": law.name,
            "allocation": alloc.name,
            "s": list(law.s),
            "v": list(law.v),
            "rho": law.rho,
            "u": list(self.u),
            "fhat": list(alloc.fhat),
            "fhat_source": self._fhat_source,
            "fhat_fixed": list(self._fhat_fixed),
            "fhat_observer": {self.inputs[i]: obs.f_hat[k] for k, i in enumerate(self.obs_idx)},
            "fhat_held": obs.held,
            "observer_sliding": obs.sliding,
            "e_y": list(obs.e_y),
            "inside_eq27": self.params.eta0 < bound,
            "eq27_bound": bound,
            "norm_fhat_inv_bstar": alloc.norm_M,
            "eta0_clipped": law.eta0_clipped,
            "saturated": self.saturated,
            "bumpless_active": self._bias_on,
            "bad_inputs": self.bad_inputs,
        }

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _vec(v, n: int, what: str) -> list[float]:
        try:
            out = [float(x) for x in v]
        except (TypeError, ValueError):
            raise UsageError(f"{what}: expected {n} numbers, got {v!r}") from None
        if len(out) != n or not all(map(math.isfinite, out)):
            raise UsageError(f"{what}: expected {n} finite numbers, got {out}")
        return out

    @staticmethod
    def _unit(v, what: str) -> float:
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise UsageError(f"{what}: expected a number in [0, 1], got {v!r}") from None
        if not 0.0 <= f <= 1.0:
            raise UsageError(f"{what}: expected a number in [0, 1], got {f}")
        return f
