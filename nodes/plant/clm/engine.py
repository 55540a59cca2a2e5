"""The CLM as the plant's engine (``[plant.engine] model = "clm"``): an
:class:`nodes.plant.engine.EngineModel` over :class:`nodes.plant.clm.model.ClmCore`.

Inputs are eq. 45's normalised deviations, ``W_f = W_f,des (1 + f u_1)``, ``A_8 = A_8,des
(1 + f u_2)``, ``A_125 = A_125,des (1 + f u_3)`` (``f = unit_fraction``); the state it reports is
``[dn_h, dpi_t]`` normalised the same way, so the rest of the rig sees what it sees of the linear
engine. The nine physical states are integrated by forward Euler in ``substeps`` equal substeps
per plant step, chosen at the first step of a given length so that ``h_sub |lambda_max| <=
EULER_MARGIN`` for the fastest eigenvalue of the linearisation at design.

Engineering outputs: n_h (%), pi_t = P4 / P6, P4 and P6 (kPa) and the LPT outlet temperature
(K): at design they are the ``[plant.engine]`` design values. The CLM's own design fuel flow
(``design_wf_kg_s`` in :meth:`ClmEngine.info`) follows from its cycle; the rig's
``wf_design_kg_s`` stays the actuator's scale.

A state that leaves the physical range (a spool below 30 % or above 150 %, a pressure or
temperature not positive, anything not finite) stops the engine: ``failure`` says why and when,
the outputs are held (the plant reports an engine fault, as for an FMU).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from nodes.plant.clm.design import ClmParams, DesignTargets
from nodes.plant.clm.model import STATE_NAMES, ClmCore

log = logging.getLogger(__name__)
#: Largest ``h_sub |lambda_max|`` of a forward Euler substep: below 1 the fastest mode decays
#: without changing sign (stability needs < 2).
EULER_MARGIN = 1.0
#: Spool speed range (fraction of design) outside which the engine stops.
SPEED_RANGE = (0.3, 1.5)


class ClmEngine:
    """The component-level model behind the :class:`~nodes.plant.engine.EngineModel` interface.

    Examples
    --------
    >>> from nodes.plant.params import EngineParams
    >>> eng = ClmEngine.from_params(EngineParams(model="clm"))
    >>> [round(float(v), 9) for v in eng.step(0.001, [0.0, 0.0, 0.0])]   # the design point is an equilibrium
    [0.0, 0.0]
    >>> round(eng.outputs()["pi_t"], 6), round(eng.outputs()["t_gas_k"], 3)
    (4.0, 1050.0)
    """

    state_names = ("nh", "pi_t")
    input_names = ("wf", "a8", "a125")

    def __init__(self, core: ClmCore, unit_fraction: float = 0.185, nh_design_pct: float = 100.0):
        self.core = core
        self.f = float(unit_fraction)
        self.nh_design_pct = float(nh_design_pct)
        d, tg = core.design, core.tg
        self._des = (d.wf, tg.a8_m2, tg.a125_m2)
        self._lam_max = None
        self._substeps: dict[float, int] = {}
        self.reset()

    @classmethod
    def from_params(cls, p, cp: ClmParams | None = None) -> ClmEngine:
        """From ``[plant.engine]`` (its design point) and the stored fit (or ``cp``)."""
        core = ClmCore(cp or ClmParams.fitted(), DesignTargets.from_engine(p))
        return cls(core, p.unit_fraction, p.nh_design_pct)

    def substeps(self, dt: float) -> int:
        """Euler substeps for a step ``dt`` (module docstring)."""
        n = self._substeps.get(dt)
        if n is None:
            if self._lam_max is None:
                from nodes.plant.clm.linearise import jacobian

                self._lam_max = float(np.abs(np.linalg.eigvals(jacobian(self.core, self.f)[0])).max())
            n = self._substeps[dt] = max(1, math.ceil(dt * self._lam_max / EULER_MARGIN))
        return n

    def reset(self, x0: Sequence[float] | None = None) -> None:
        """Back to the design point. A normalised ``x0`` other than zero has no unique physical
        state in a nine-state model, and is refused."""
        if x0 is not None and any(abs(float(v)) > 0.0 for v in x0):
            raise ValueError("ClmEngine.reset: only the design point (x0 = 0) is a defined initial state")
        self.z = self.core.x_design()
        self._u = (0.0, 0.0, 0.0)
        _, self.flows = self.core.derivatives(self.z, *self._des)
        self.failure: str | None = None
        self.failed_at_s: float | None = None
        self.t_s = 0.0
        self.step_calls = 0
        self.step_ns = 0
        self.step_max_ns = 0

    def step(self, dt: float, u_norm: Sequence[float]) -> np.ndarray:
        if self.failure is None:
            t0 = time.perf_counter_ns()
            f = self.f
            wf_d, a8_d, a125_d = self._des
            wf = wf_d * (1.0 + f * float(u_norm[0]))
            a8 = a8_d * (1.0 + f * float(u_norm[1]))
            a125 = a125_d * (1.0 + f * float(u_norm[2]))
            n = self.substeps(dt)
            h = dt / n
            z = self.z
            deriv = self.core.derivatives
            try:
                for _ in range(n):
                    dz, flows = deriv(z, wf, a8, a125)
                    z = [a + h * b for a, b in zip(z, dz)]
            except (ValueError, ZeroDivisionError, OverflowError) as exc:
                self._fail(f"the state equations failed ({exc})")
            else:
                why = self._out_of_range(z, wf, a8, a125)
                if why:
                    self._fail(why)
                else:
                    self.z, self.flows = z, flows
            self.t_s += dt
            ns = time.perf_counter_ns() - t0
            self.step_calls += 1
            self.step_ns += ns
            if ns > self.step_max_ns:
                self.step_max_ns = ns
        return self.x

    @staticmethod
    def _out_of_range(z, wf: float, a8: float, a125: float) -> str | None:
        if not all(math.isfinite(v) for v in z):
            return "a state is not finite"
        for i in (0, 1):
            if not SPEED_RANGE[0] < z[i] < SPEED_RANGE[1]:
                return f"{STATE_NAMES[i]} = {z[i]:.4g} outside {SPEED_RANGE[0]} .. {SPEED_RANGE[1]} of design"
        for i in range(2, len(z)):
            if z[i] <= 0.0:
                return f"{STATE_NAMES[i]} = {z[i]:.4g} (must be > 0)"
        if wf < 0.0 or a8 <= 0.0 or a125 < 0.0:
            return f"inputs outside their physical range (fuel flow >= 0, areas > 0): Wf {wf:.4g} kg/s, A8 {a8:.4g} m2, A125 {a125:.4g} m2"
        return None

    def _fail(self, why: str) -> None:
        self.failed_at_s = self.t_s
        self.failure = f"CLM: {why} at t = {self.t_s:.6g} s (engine time); the engine holds its last outputs"
        log.error("plant engine failed: %s", self.failure)

    @property
    def pi_t(self) -> float:
        return self.z[4] * (1.0 - self.core.cp.dp_burner) / self.z[7]

    @property
    def x(self) -> np.ndarray:
        """Normalised ``[dn_h, dpi_t]``."""
        f = self.f
        return np.array([(self.z[0] - 1.0) / f, (self.pi_t / self.core.tg.pi_t - 1.0) / f])

    def outputs(self) -> dict[str, float]:
        p4 = self.z[4] * (1.0 - self.core.cp.dp_burner)
        return {
            "nh_pct": self.nh_design_pct * self.z[0],
            "pi_t": p4 / self.z[7],
            "p_in_kpa": p4 * 1e-3,
            "p_out_kpa": self.z[7] * 1e-3,
            "t_gas_k": self.flows.t5,
        }

    def physical_state(self) -> dict[str, float]:
        """The nine states by name (SI; speeds as fractions of design)."""
        return dict(zip(STATE_NAMES, self.z))

    def info(self) -> dict[str, Any]:
        n = self.step_calls
        return {
            "model": "clm", "states": len(self.z), "t_s": self.t_s, "failure": self.failure,
            "substeps": dict(self._substeps), "design_wf_kg_s": self.core.design.wf,
            "n_l": self.z[1], "step_calls": n, "step_us_mean": (self.step_ns / n / 1e3) if n else None,
            "step_us_max": self.step_max_ns / 1e3 if n else None,
        }


def write_clm_config(source, out):
    """Write ``out``: the configuration ``source`` with ``[plant.engine] model = "clm"`` (file
    names made absolute, so that it loads from anywhere); returns its path."""
    from pathlib import Path

    from nodes.plant.engine import write_engine_config

    return write_engine_config(source, out, {"model": "clm"},
                               f"# Written from {Path(source).resolve()}: its plant runs the component-level model (model = \"clm\").")
