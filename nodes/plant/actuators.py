"""Electro-hydraulic servo actuators: torque-motor current -> spool -> flow -> piston -> position.

Per step ``h`` (exact for the spool's first-order lag, explicit for the piston integrator):

.. math::

    \\tau_s \\dot s = \\frac{i - i_{null}}{i_{rated}} - s, \\quad |s| \\le 1 \\text{ (spool stops)}

    v = \\operatorname{clip}(s \\, Q_{full} / A_p, \\pm v_{max}), \\quad
    x \\leftarrow \\operatorname{clip}(x + v h, x_{min}, x_{max})

Position ``x`` is in mm from the design position. Piston faults are set as an override:
``lock`` (the piston holds), ``hardover`` (the spool opens fully towards a stop, whatever the
current) and ``stuck`` (the piston runs at its rate limit to a position and stays). The engine
side of a fault (loss of effectiveness, linkage drift) is applied by the plant, not here: the
LVDT measures the piston.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from nodes.plant.params import ActuatorParams


@dataclass
class PistonOverride:
    """A piston fault in effect: ``mode`` is "lock", "hardover" or "stuck"."""

    mode: str
    direction: float = 1.0  #: hardover: +1 towards max_mm, -1 towards min_mm
    target_mm: float = 0.0  #: stuck: the position


class ServoActuator:
    """One servo actuator (see the module docstring).

    Parameters
    ----------
    name : str
    p : ActuatorParams
    """

    def __init__(self, name: str, p: ActuatorParams):
        self.name = name
        self.p = p
        self.tau_s = p.spool_tau_ms * 1e-3
        self.v_full = p.spool_rate_mm_s
        self.v_max = p.rate_limit_mm_s
        self._alpha: dict[float, float] = {}
        self.reset()

    def reset(self, x_mm: float = 0.0) -> None:
        self.x_mm = float(x_mm)
        self.spool = 0.0
        self.v_mm_s = 0.0
        self.drive_ma = 0.0
        self.at_stop = 0

    def step(self, h: float, drive_ma: float, override: PistonOverride | None = None) -> float:
        """Advance by ``h`` seconds with ``drive_ma`` applied; returns the position in mm."""
        p = self.p
        self.drive_ma = drive_ma
        a = self._alpha.get(h)
        if a is None:
            a = self._alpha[h] = math.exp(-h / self.tau_s)
        cmd = (drive_ma - p.null_bias_ma) / p.rated_ma
        if override is not None and override.mode == "hardover":
            cmd = 1.0 if override.direction >= 0 else -1.0
        s = cmd + (self.spool - cmd) * a
        self.spool = s = 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
        v = s * self.v_full
        v = self.v_max if v > self.v_max else (-self.v_max if v < -self.v_max else v)
        x0 = self.x_mm
        if override is not None and override.mode == "lock":
            x = x0
        elif override is not None and override.mode == "stuck":
            d = override.target_mm - x0
            dx = self.v_max * h
            x = override.target_mm if abs(d) <= dx else x0 + math.copysign(dx, d)
        else:
            x = x0 + v * h
        if x >= p.max_mm:
            x, self.at_stop = p.max_mm, 1
        elif x <= p.min_mm:
            x, self.at_stop = p.min_mm, -1
        else:
            self.at_stop = 0
        self.v_mm_s = (x - x0) / h
        self.x_mm = x
        return x

    def status(self) -> dict[str, float]:
        return {
            "pos_mm": self.x_mm,
            "rate_mm_s": self.v_mm_s,
            "spool": self.spool,
            "drive_ma": self.drive_ma,
            "at_stop": self.at_stop,
        }
