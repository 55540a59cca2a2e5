"""Sensor emulation: engineering value -> lag -> faults -> electrical signal -> noise -> ADC counts.

Each channel follows its true value with a first-order lag (exact discretisation at the plant
step). At each harness I/O sample the interface simulator applies, in this order:

1. ``stuck``: the output is frozen (at the value at onset, or at a given value);
2. ``bias`` and ``drift`` offsets and extra fault noise, on the engineering value;
3. the sensor physics (:mod:`nodes.calibration`): pickup frequency, bridge mV, type K mV, LVDT
   secondaries;
4. Gaussian wire/ADC noise (configured per sensor, in electrical units);
5. the ADC (range, resolution, clipping);
6. line faults: open circuit (the input floats to the rail), short to ground (0 V), an open
   LVDT secondary (its amplitude drops to 0 V, noise stays).

Short wins over open when both are inserted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass
class SensorEffects:
    """The sensor faults in effect on one channel at one sample (engineering units)."""

    offset: float = 0.0
    stuck: float | None = None
    extra: float = 0.0
    open: bool = False
    short: bool = False
    open_a: bool = False
    open_b: bool = False


class SensorChannel:
    """One scalar channel (nh, p_hi, p_lo, tc).

    Parameters
    ----------
    name : str
    cal : calibration object
        With ``electrical(eng)`` and ``adc`` (:mod:`nodes.calibration`).
    noise : float
        Gaussian noise, electrical units rms.
    tau_s : float
        Lag time constant (0: none).
    """

    n_noise = 1

    def __init__(self, name: str, cal: Any, noise: float, tau_s: float):
        self.name = name
        self.cal = cal
        self.noise = float(noise)
        self.tau_s = float(tau_s)
        self._alpha: dict[float, float] = {}
        self.y = 0.0
        self.true = 0.0

    def reset(self, eng: float) -> None:
        self.y = self.true = float(eng)

    def track(self, h: float, eng: float) -> None:
        """Follow the true value ``eng`` for ``h`` seconds."""
        self.true = eng
        if self.tau_s <= 0.0:
            self.y = eng
            return
        a = self._alpha.get(h)
        if a is None:
            a = self._alpha[h] = 1.0 - math.exp(-h / self.tau_s)
        self.y += a * (eng - self.y)

    def reading(self, fx: SensorEffects | None) -> float:
        """The engineering value the sensor puts out (after steps 1-2)."""
        if fx is None:
            return self.y
        v = self.y if fx.stuck is None else fx.stuck
        return v + fx.offset + fx.extra

    def sample(self, fx: SensorEffects | None, normals) -> int:
        """ADC counts of one sample; ``normals`` holds one standard normal draw."""
        adc = self.cal.adc
        e = float(self.cal.electrical(self.reading(fx))) + self.noise * normals[0]
        c = adc.to_counts(e)
        if fx is not None:
            if fx.short:
                return adc.to_counts(0.0)
            if fx.open:
                return adc.rail
        return c


class LvdtChannel(SensorChannel):
    """An LVDT: position (mm) -> two secondaries Va, Vb, each with its own noise and ADC."""

    n_noise = 2

    def sample(self, fx: SensorEffects | None, normals) -> tuple[int, int]:
        adc = self.cal.adc
        va, vb = self.cal.electrical(self.reading(fx))
        if fx is not None:
            if fx.open_a:
                va = 0.0
            if fx.open_b:
                vb = 0.0
        ca = adc.to_counts(float(va) + self.noise * normals[0])
        cb = adc.to_counts(float(vb) + self.noise * normals[1])
        if fx is not None:
            if fx.short:
                z = adc.to_counts(0.0)
                return z, z
            if fx.open:
                return adc.rail, adc.rail
        return ca, cb
