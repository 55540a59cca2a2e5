"""Engine models of the plant, behind one small interface.

:class:`EngineModel` is what the plant needs of an engine: ``reset()``, ``step(dt, u_norm) -> x``
and ``outputs()`` in engineering units. :class:`LinearEngine` is the paper's eq. 45; a
component-level model can replace it by naming another ``module:Class`` in
``[plant.engine].model`` (the class needs a ``from_params(EngineParams)`` class method), as the
component-level model does (``model = "clm"``, :mod:`nodes.plant.clm`), or an FMU with
``model = "fmu"`` (:mod:`nodes.plant.fmu`). An engine may also have ``failure`` (None,
or why it stopped: the plant then reports an engine fault) and ``info()`` (for the status).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Protocol, runtime_checkable
from collections.abc import Sequence

import numpy as np
from scipy.linalg import expm

from rig.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from nodes.plant.params import EngineParams

#: Short names of ``[plant.engine].model``.
MODEL_ALIASES = {"linear": "nodes.plant.engine:LinearEngine", "clm": "nodes.plant.clm.engine:ClmEngine"}
#: Engineering output names every engine model gives.
OUTPUTS = ("nh_pct", "pi_t", "p_in_kpa", "p_out_kpa", "t_gas_k")


@runtime_checkable
class EngineModel(Protocol):
    """What the plant needs of an engine model.

    Inputs are the actuator positions the engine sees, as the paper's normalised deviations
    ``[dWf, dA8, dA125]`` (one unit = ``unit_fraction`` of the design value), held constant over
    a step. The state is given in the same normalised form ``[dn_h, dpi_t]``, so that a
    component-level model and the linear one can be compared directly.
    """

    state_names: tuple[str, ...]
    input_names: tuple[str, ...]

    def reset(self, x0: Sequence[float] | None = None) -> None:
        """Back to the design point (or to ``x0``, normalised)."""

    def step(self, dt: float, u_norm: Sequence[float]) -> np.ndarray:
        """Advance by ``dt`` seconds with ``u_norm`` held; return the new normalised state."""

    @property
    def x(self) -> np.ndarray:
        """Normalised state."""

    def outputs(self) -> dict[str, float]:
        """Engineering outputs: :data:`OUTPUTS` (n_h %, pi_t absolute, kPa, kPa, K)."""


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``x' = A x + B u`` over ``dt``.

    .. math::

        \\exp\\left(\\begin{bmatrix} A & B \\\\ 0 & 0 \\end{bmatrix} \\Delta t\\right)
        = \\begin{bmatrix} A_d & B_d \\\\ 0 & I \\end{bmatrix}

    >>> ad, bd = zoh(np.array([[-1.0]]), np.array([[1.0]]), 1.0)
    >>> round(float(ad[0, 0]), 6), round(float(bd[0, 0]), 6)
    (0.367879, 0.632121)
    """
    n, m = b.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a
    big[:n, n:] = b
    e = expm(big * dt)
    return e[:n, :n], e[:n, n:]


class LinearEngine:
    """The paper's linear state variable model, eq. 45, about the double-bypass design point.

    .. math::

        \\dot x = \\begin{bmatrix} -6.746 & -0.306 \\\\ 0.128 & -6.594 \\end{bmatrix} x
        + \\begin{bmatrix} 1.629 & 1.925 & 0.608 \\\\ 0.818 & 2.331 & -0.857 \\end{bmatrix} u
        \\qquad (45)

    with :math:`x = [\\Delta n_h, \\Delta\\pi_t]` and :math:`u = [\\Delta W_f, \\Delta A_8,
    \\Delta A_{125}]`, normalised: one unit is ``unit_fraction`` (0.185, ERRATA 11) of the
    design value. It is integrated exactly (:func:`zoh`) for inputs held over each step.

    Engineering outputs: ``n_h = nh_design (1 + f x_1)``, ``pi_t = pi_t_design (1 + f x_2)``,
    the turbine outlet pressure held at design and the inlet pressure ``pi_t * p_out``, and a
    gas temperature ``T_design (1 + f (t_gas_dx . x + t_gas_du . u))`` (an assumption: the
    linear model has no temperature).

    Examples
    --------
    >>> from nodes.plant.params import EngineParams
    >>> eng = LinearEngine.from_params(EngineParams())
    >>> for _ in range(5000):
    ...     x = eng.step(0.001, [0.0, 0.1, 0.0])     # A8 +1.85 % for 5 s
    >>> np.allclose(x, eng.steady_state([0.0, 0.1, 0.0]), atol=1e-9)
    True
    >>> round(eng.outputs()["pi_t"], 4)
    4.0265
    """

    state_names = ("nh", "pi_t")
    input_names = ("wf", "a8", "a125")

    def __init__(
        self,
        a: Sequence[Sequence[float]],
        b: Sequence[Sequence[float]],
        *,
        unit_fraction: float = 0.185,
        nh_design_pct: float = 100.0,
        pi_t_design: float = 4.0,
        p_out_design_kpa: float = 250.0,
        t_gas_design_k: float = 1050.0,
        t_gas_dx: Sequence[float] = (0.0, 0.0),
        t_gas_du: Sequence[float] = (0.0, 0.0, 0.0),
    ):
        self.a = np.array(a, dtype=float)
        self.b = np.array(b, dtype=float)
        if self.a.shape != (2, 2) or self.b.shape != (2, 3):
            raise ConfigError(f"LinearEngine: expected A 2 x 2 and B 2 x 3, got {self.a.shape} and {self.b.shape}")
        self.unit_fraction = float(unit_fraction)
        self.nh_design_pct = float(nh_design_pct)
        self.pi_t_design = float(pi_t_design)
        self.p_out_design_kpa = float(p_out_design_kpa)
        self.t_gas_design_k = float(t_gas_design_k)
        self.t_gas_dx = np.array(t_gas_dx, dtype=float)
        self.t_gas_du = np.array(t_gas_du, dtype=float)
        self._disc: dict[float, tuple[tuple[float, ...], tuple[float, ...]]] = {}
        self._x0 = 0.0
        self._x1 = 0.0
        self._u = (0.0, 0.0, 0.0)

    @classmethod
    def from_params(cls, p: EngineParams) -> LinearEngine:
        return cls(
            p.a,
            p.b,
            unit_fraction=p.unit_fraction,
            nh_design_pct=p.nh_design_pct,
            pi_t_design=p.pi_t_design,
            p_out_design_kpa=p.p_out_design_kpa,
            t_gas_design_k=p.t_gas_design_k,
            t_gas_dx=p.t_gas_dx,
            t_gas_du=p.t_gas_du,
        )

    def discretised(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(A_d, B_d)`` for a step ``dt`` (cached per ``dt``)."""
        ad, bd = self._coeffs(dt)
        return np.array(ad).reshape(2, 2), np.array(bd).reshape(2, 3)

    def _coeffs(self, dt: float):
        c = self._disc.get(dt)
        if c is None:
            ad, bd = zoh(self.a, self.b, dt)
            c = self._disc[dt] = (tuple(ad.ravel().tolist()), tuple(bd.ravel().tolist()))
        return c

    def reset(self, x0: Sequence[float] | None = None) -> None:
        self._x0, self._x1 = (0.0, 0.0) if x0 is None else (float(x0[0]), float(x0[1]))
        self._u = (0.0, 0.0, 0.0)

    def step(self, dt: float, u_norm: Sequence[float]) -> np.ndarray:
        (a00, a01, a10, a11), (b00, b01, b02, b10, b11, b12) = self._coeffs(dt)
        u0, u1, u2 = float(u_norm[0]), float(u_norm[1]), float(u_norm[2])
        x0, x1 = self._x0, self._x1
        self._x0 = a00 * x0 + a01 * x1 + b00 * u0 + b01 * u1 + b02 * u2
        self._x1 = a10 * x0 + a11 * x1 + b10 * u0 + b11 * u1 + b12 * u2
        self._u = (u0, u1, u2)
        return np.array([self._x0, self._x1])

    @property
    def x(self) -> np.ndarray:
        return np.array([self._x0, self._x1])

    def steady_state(self, u_norm: Sequence[float]) -> np.ndarray:
        """``-A^-1 B u``: the state the model settles to for a constant input."""
        return -np.linalg.solve(self.a, self.b @ np.asarray(u_norm, dtype=float))

    def outputs(self) -> dict[str, float]:
        f = self.unit_fraction
        pi_t = self.pi_t_design * (1.0 + f * self._x1)
        dx = self.t_gas_dx
        du = self.t_gas_du
        dt = dx[0] * self._x0 + dx[1] * self._x1 + du[0] * self._u[0] + du[1] * self._u[1] + du[2] * self._u[2]
        return {
            "nh_pct": self.nh_design_pct * (1.0 + f * self._x0),
            "pi_t": pi_t,
            "p_in_kpa": pi_t * self.p_out_design_kpa,
            "p_out_kpa": self.p_out_design_kpa,
            "t_gas_k": self.t_gas_design_k * (1.0 + f * float(dt)),
        }


def build_engine(p: EngineParams, step_s: float = 0.001) -> EngineModel:
    """The engine model named by ``[plant.engine].model``: ``module:Class``, ``"linear"`` (eq. 45,
    :class:`LinearEngine`), ``"clm"`` (the component-level model,
    :class:`nodes.plant.clm.engine.ClmEngine`) or ``"fmu"`` (an FMU stepped at the plant's
    ``step_s``, :class:`nodes.plant.fmu.engine.FmuEngine`)."""
    if p.model == "fmu":
        from nodes.plant.fmu.engine import FmuEngine

        return FmuEngine(p, step_s)
    mod, _, cls = MODEL_ALIASES.get(p.model, p.model).partition(":")
    try:
        klass = getattr(importlib.import_module(mod), cls)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"plant.engine.model: expected an importable module:Class, got {p.model!r} ({exc})") from None
    from_params = getattr(klass, "from_params", None)
    if from_params is None:
        raise ConfigError(f"plant.engine.model: {p.model} has no from_params(EngineParams) class method")
    model = from_params(p)
    if not isinstance(model, EngineModel):
        raise ConfigError(f"plant.engine.model: {p.model} does not implement EngineModel (reset, step, x, outputs)")
    return model


def engine_fault(engine: EngineModel) -> str | None:
    """Why the engine stopped (its ``failure``), or None while it runs (and for engines without one)."""
    return getattr(engine, "failure", None)


def engine_fault_rows(engine: EngineModel, t0: float | None) -> list[dict]:
    """The engine's failure as a row of the plant's ``status()["faults"]`` (bit 0 of FAULT_MASK);
    ``t0`` is the plant's time of the engine's time 0 (its first step)."""
    why = engine_fault(engine)
    if why is None:
        return []
    at = getattr(engine, "failed_at_s", None)
    start = t0 + at if t0 is not None and at is not None else None
    return [{"fault": "engine_model", "code": 0, "target": "engine", "target_code": None, "live": True,
             "effective": True, "start_s": start, "reason": why}]


def engine_info(engine: EngineModel) -> dict:
    """The engine's ``info()`` (an FMU: file, FMI version, step cost), else its class."""
    info = getattr(engine, "info", None)
    if callable(info):
        return info()
    return {"model": f"{type(engine).__module__}:{type(engine).__name__}"}


def write_engine_config(source, out, engine: dict, header: str):
    """Write ``out``: the configuration ``source`` with ``engine``'s keys set in its
    ``[plant.engine]`` (file names made absolute, so that it loads from anywhere), under the
    comment line(s) ``header``; returns its path. ConfigError when ``source`` cannot be read."""
    import tomllib
    from pathlib import Path

    from rig.errors import ConfigError
    from rig.processes import absolutise_paths, dump_toml

    src = Path(source)
    try:
        raw = tomllib.loads(src.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{src}: cannot read: {exc}") from None
    raw = absolutise_paths(raw, src.resolve().parent)
    raw.setdefault("plant", {}).setdefault("engine", {}).update(engine)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(header + "\n\n" + dump_toml(raw), encoding="utf-8")
    return out
