"""Raw <-> engineering conversions of the harness signals: the one calibration of the rig.

The plant (interface simulator) uses these to turn engineering values into ADC counts; the DAQ
and actuator nodes use the same objects to turn counts back into engineering values, so both
sides agree by construction. Everything is built from ``[plant]`` of config/rig.toml:

>>> from nodes.plant.params import PlantParams
>>> cal = HarnessCalibration.from_params(PlantParams())
>>> cal.nh.to_raw(100.0)                      # 15000 rpm * 60 teeth / 60 = 15 kHz, 0.5 Hz/count
30000
>>> round(cal.nh.to_eng(30000), 6)
100.0
>>> lv = cal.lvdt["a8"]
>>> abs(lv.to_eng(*lv.to_raw(12.5)) - 12.5) <= lv.resolution()
True

Channels and their electrical signals:

============ ============================== ==========================================
object       engineering                    electrical (before the ADC)
============ ============================== ==========================================
nh           n_h, % of design               pickup frequency, Hz (teeth * rpm / 60)
p_hi, p_lo   pressure, kPa                  bridge output, mV (zero + sensitivity * p)
tc           gas temperature, K             type K EMF, mV (NIST ITS-90, 0 degC ref.)
lvdt[NAME]   piston position, mm            two demodulated secondaries Va, Vb, V
drive[NAME]  torque-motor current, mA       signed DAC counts (HS_DRIVE_*.DRIVE_RAW)
actuator[N]  position, mm                   engineering value (kg/s, m2) of the actuator
norm         engineering value              normalised deviation (one unit = 18.5 %)
============ ============================== ==========================================

Every channel has ``to_raw(eng) -> counts`` and ``to_eng(counts) -> eng`` and a
``resolution(eng)``: the largest round-trip error (half a count, in engineering units, to first
order). Functions accept Python numbers (fast path, used by the plant at its I/O rate) or numpy
arrays; counts come back as ``int`` (or an int64 array).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from nodes.plant.params import PlantParams

KELVIN = 273.15


def _a(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _out(x, like):
    """A Python scalar for scalar input, an array otherwise."""
    if np.ndim(like) == 0:
        return x.item() if isinstance(x, (np.ndarray, np.generic)) else x
    return x


# --------------------------------------------------------------------------- ADC / DAC


@dataclass(frozen=True)
class Adc:
    """A unipolar converter: ``lo .. hi`` (electrical units) onto ``0 .. 2^bits - 1`` counts.

    Counts are right-aligned in the 16-bit harness fields. An open input reads :attr:`rail`.
    """

    lo: float
    hi: float
    bits: int = 16

    @cached_property
    def full(self) -> int:
        return (1 << self.bits) - 1

    @cached_property
    def rail(self) -> int:
        """Count of an open (floating, pulled-up) input."""
        return self.full

    @cached_property
    def lsb(self) -> float:
        return (self.hi - self.lo) / self.full

    def to_counts(self, v):
        """Quantise (round half to even) and clip to 0 .. full."""
        if isinstance(v, (float, int, np.floating)):
            if v != v:  # NaN reads as 0
                return 0
            c = round((float(v) - self.lo) / self.lsb)
            return 0 if c < 0 else (self.full if c > self.full else int(c))
        c = np.clip(np.rint((np.nan_to_num(_a(v), nan=self.lo) - self.lo) / self.lsb), 0, self.full).astype(np.int64)
        return _out(c, v)

    def to_value(self, counts):
        if isinstance(counts, (int, float, np.integer, np.floating)):
            return self.lo + float(counts) * self.lsb
        return _out(self.lo + _a(counts) * self.lsb, counts)


@dataclass(frozen=True)
class DriveDac:
    """Torque-motor drive current as signed DAC counts: +-full_scale_ma onto +-(2^(bits-1) - 1)."""

    full_scale_ma: float
    bits: int = 16

    @cached_property
    def full(self) -> int:
        return (1 << (self.bits - 1)) - 1

    @cached_property
    def lsb_ma(self) -> float:
        return self.full_scale_ma / self.full

    def to_raw(self, ma):
        if isinstance(ma, (float, int, np.floating)):
            c = round(float(ma) / self.lsb_ma) if ma == ma else 0
            return -self.full if c < -self.full else (self.full if c > self.full else int(c))
        c = np.clip(np.rint(np.nan_to_num(_a(ma)) / self.lsb_ma), -self.full, self.full).astype(np.int64)
        return _out(c, ma)

    def to_eng(self, counts):
        """mA of a count (counts outside +-full are clipped: -32768 reads as -full scale)."""
        if isinstance(counts, (int, float, np.integer, np.floating)):
            c = float(counts)
            return (-self.full if c < -self.full else (self.full if c > self.full else c)) * self.lsb_ma
        c = np.clip(_a(counts), -self.full, self.full)
        return _out(c * self.lsb_ma, counts)

    def resolution(self, ma=0.0) -> float:
        return 0.5 * self.lsb_ma


# --------------------------------------------------------------------------- speed pickup


@dataclass(frozen=True)
class SpeedPickup:
    """n_h (% of design) as a magnetic pickup frequency, counted with ``full_scale_hz / full`` Hz per count."""

    teeth: int
    design_rpm: float
    adc: Adc

    @cached_property
    def hz_per_pct(self) -> float:
        return self.design_rpm / 60.0 * self.teeth / 100.0

    def electrical(self, nh_pct):
        """Pickup frequency, Hz."""
        return nh_pct * self.hz_per_pct

    def from_electrical(self, hz):
        return hz / self.hz_per_pct

    def to_raw(self, nh_pct):
        return self.adc.to_counts(self.electrical(nh_pct))

    def to_eng(self, counts):
        return self.from_electrical(self.adc.to_value(counts))

    def resolution(self, nh_pct=100.0) -> float:
        return 0.5 * self.adc.lsb / self.hz_per_pct


# --------------------------------------------------------------------------- pressure bridge


@dataclass(frozen=True)
class PressureBridge:
    """Pressure (kPa) as a bridge voltage ``zero_mv + sens_mv_per_kpa * p`` (mV)."""

    sens_mv_per_kpa: float
    zero_mv: float
    adc: Adc

    def electrical(self, p_kpa):
        return self.zero_mv + self.sens_mv_per_kpa * p_kpa

    def from_electrical(self, mv):
        return (mv - self.zero_mv) / self.sens_mv_per_kpa

    def to_raw(self, p_kpa):
        return self.adc.to_counts(self.electrical(p_kpa))

    def to_eng(self, counts):
        return self.from_electrical(self.adc.to_value(counts))

    def resolution(self, p_kpa=0.0) -> float:
        return 0.5 * self.adc.lsb / self.sens_mv_per_kpa


def pressure_ratio(p_hi: PressureBridge, p_lo: PressureBridge, hi_counts, lo_counts):
    """pi_t from the two transducers' counts: p_hi / p_lo (NaN where p_lo <= 0)."""
    num = np.asarray(p_hi.to_eng(hi_counts), dtype=float)
    den = np.asarray(p_lo.to_eng(lo_counts), dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    return _out(r, hi_counts)


# --------------------------------------------------------------------------- thermocouple type K

#: NIST ITS-90 type K reference function, 0 .. 1372 degC: E = sum c_i t^i + a0 exp(a1 (t - a2)^2),
#: E in mV, t in degC (NIST Monograph 175).
_K_C = (
    -0.176004136860e-01,
    0.389212049750e-01,
    0.185587700320e-04,
    -0.994575928740e-07,
    0.318409457190e-09,
    -0.560728448890e-12,
    0.560750590590e-15,
    -0.320207200030e-18,
    0.971511471520e-22,
    -0.121047212750e-25,
)
_K_A = (0.118597600000e00, -0.118343200000e-03, 0.126968600000e03)
K_T_MIN_C = 0.0
K_T_MAX_C = 1372.0


def type_k_mv(t_c):
    """Type K EMF (mV, 0 degC reference) of a temperature in degC, NIST ITS-90, 0 .. 1372 degC.

    >>> round(type_k_mv(100.0), 3), round(type_k_mv(1000.0), 3)
    (4.096, 41.276)
    """
    t = t_c if isinstance(t_c, (float, int, np.floating)) else _a(t_c)
    e = 0.0
    for c in reversed(_K_C):
        e = e * t + c
    e = e + _K_A[0] * np.exp(_K_A[1] * (t - _K_A[2]) ** 2)
    return float(e) if np.ndim(e) == 0 else e


def type_k_dmv_dc(t_c):
    """Seebeck coefficient dE/dt, mV/degC."""
    t = t_c if isinstance(t_c, (float, int, np.floating)) else _a(t_c)
    d = 0.0
    for i in range(len(_K_C) - 1, 0, -1):
        d = d * t + i * _K_C[i]
    d = d + _K_A[0] * np.exp(_K_A[1] * (t - _K_A[2]) ** 2) * 2.0 * _K_A[1] * (t - _K_A[2])
    return float(d) if np.ndim(d) == 0 else d


def type_k_degc(mv):
    """Inverse of :func:`type_k_mv` (Newton on the reference function, exact to 1e-9 degC).

    EMF outside 0 .. 54.886 mV is extrapolated linearly from the ends.
    """
    e = np.asarray(mv, dtype=float)
    t = e / 0.0410  # a start within a few degrees everywhere on the range
    for _ in range(30):
        step = (type_k_mv(np.clip(t, K_T_MIN_C, K_T_MAX_C)) - e) / type_k_dmv_dc(np.clip(t, K_T_MIN_C, K_T_MAX_C))
        t = t - step
        if np.all(np.abs(step) < 1e-10):
            break
    return _out(t, mv)


@dataclass(frozen=True)
class Thermocouple:
    """Gas temperature (K) as type K EMF (mV), ice-point (0 degC) referenced."""

    adc: Adc

    def electrical(self, t_k):
        return type_k_mv(t_k - KELVIN)

    def from_electrical(self, mv):
        return type_k_degc(mv) + KELVIN

    def to_raw(self, t_k):
        return self.adc.to_counts(self.electrical(t_k))

    def to_eng(self, counts):
        return self.from_electrical(self.adc.to_value(counts))

    def resolution(self, t_k=1000.0) -> float:
        return 0.5 * self.adc.lsb / float(type_k_dmv_dc(float(t_k) - KELVIN))


# --------------------------------------------------------------------------- LVDT


@dataclass(frozen=True)
class Lvdt:
    """Piston position (mm) as two demodulated LVDT secondaries.

    Va = null_v (1 + x / stroke), Vb = null_v (1 - x / stroke), so that
    x = (Va - Vb) / (Va + Vb) * stroke. The sum Va + Vb = 2 null_v does not depend on x: a broken
    secondary (its amplitude 0) gives a ratio of +-1 and half the sum, which no real position
    gives (see :meth:`sum_ratio`).
    """

    stroke_mm: float
    null_v: float
    adc: Adc

    def electrical(self, x_mm):
        """(Va, Vb) in V."""
        r = x_mm / self.stroke_mm
        return self.null_v * (1.0 + r), self.null_v * (1.0 - r)

    def from_electrical(self, va, vb):
        if isinstance(va, (float, int, np.floating)) and isinstance(vb, (float, int, np.floating)):
            s = float(va) + float(vb)
            return (float(va) - float(vb)) / s * self.stroke_mm if s > 0 else math.nan
        a, b = _a(va), _a(vb)
        s = a + b
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(s > 0, (a - b) / np.where(s > 0, s, 1.0) * self.stroke_mm, np.nan)
        return _out(x, va)

    def to_raw(self, x_mm):
        va, vb = self.electrical(x_mm)
        return self.adc.to_counts(va), self.adc.to_counts(vb)

    def to_eng(self, va_counts, vb_counts):
        """Position in mm; NaN when both secondaries read 0."""
        return self.from_electrical(self.adc.to_value(va_counts), self.adc.to_value(vb_counts))

    def sum_ratio(self, va_counts, vb_counts):
        """(Va + Vb) / (2 null_v): 1 for a healthy LVDT at any position."""
        s = _a(self.adc.to_value(va_counts)) + _a(self.adc.to_value(vb_counts))
        return _out(s / (2.0 * self.null_v), va_counts)

    def diagnose(self, va_counts: int, vb_counts: int, sum_tol: float = 0.1) -> str:
        """"ok", "open" (an input at its rail), "short" (both near 0), "open_sec_a",
        "open_sec_b" (one secondary near 0 V) or "sum" (Va + Vb off by more than ``sum_tol``)."""
        rail, lsb = self.adc.rail, self.adc.lsb
        if va_counts >= rail or vb_counts >= rail:
            return "open"
        low = 0.05 * self.null_v / lsb
        if va_counts <= low and vb_counts <= low:
            return "short"
        if va_counts <= low:
            return "open_sec_a"
        if vb_counts <= low:
            return "open_sec_b"
        if abs(self.sum_ratio(va_counts, vb_counts) - 1.0) > sum_tol:
            return "sum"
        return "ok"

    def resolution(self, x_mm=0.0) -> float:
        """First-order bound of the round-trip error: stroke * lsb / (Va + Vb), in mm."""
        return self.stroke_mm * self.adc.lsb / (2.0 * self.null_v)


# --------------------------------------------------------------------------- actuator kinematics


@dataclass(frozen=True)
class ActuatorScale:
    """Piston position (mm from the design position) <-> engineering value (kg/s, m2)."""

    design: float
    per_mm: float
    min_mm: float
    max_mm: float
    unit: str

    def eng(self, x_mm):
        return self.design + self.per_mm * x_mm

    def mm(self, eng):
        return (eng - self.design) / self.per_mm

    @cached_property
    def eng_min(self) -> float:
        return self.eng(self.min_mm)

    @cached_property
    def eng_max(self) -> float:
        return self.eng(self.max_mm)


# --------------------------------------------------------------------------- normalisation


@dataclass(frozen=True)
class Normalisation:
    """Engineering values <-> the paper's normalised deviations (ERRATA 11).

    ``x_norm = (x - design) / (unit_fraction * design)``; keys: nh (%), pi_t, wf (kg/s),
    a8 (m2), a125 (m2).
    """

    design: dict[str, float]
    unit_fraction: float = 0.185

    def to_norm(self, name: str, eng):
        d = self.design[name]
        return (eng - d) / (self.unit_fraction * d)

    def to_eng(self, name: str, norm):
        d = self.design[name]
        return d * (1.0 + self.unit_fraction * norm)


# --------------------------------------------------------------------------- all of it


@dataclass(frozen=True)
class HarnessCalibration:
    """Every harness channel's calibration, built from ``[plant]``."""

    nh: SpeedPickup
    p_hi: PressureBridge
    p_lo: PressureBridge
    tc: Thermocouple
    lvdt: dict[str, Lvdt] = field(default_factory=dict)
    drive: dict[str, DriveDac] = field(default_factory=dict)
    actuator: dict[str, ActuatorScale] = field(default_factory=dict)
    norm: Normalisation | None = None

    def pi_t(self, hi_counts, lo_counts):
        """pi_t from HS_PRESS counts."""
        return pressure_ratio(self.p_hi, self.p_lo, hi_counts, lo_counts)

    def actuator_position(self, name: str, va_counts, vb_counts):
        """Engineering position (kg/s or m2) of an actuator from its HS_LVDT_* counts."""
        return self.actuator[name].eng(self.lvdt[name].to_eng(va_counts, vb_counts))

    def drive_raw(self, name: str, eng_ma):
        return self.drive[name].to_raw(eng_ma)

    @classmethod
    def from_params(cls, p: PlantParams) -> HarnessCalibration:
        return _from_params(p)

    @classmethod
    def from_config(cls, cfg: Any) -> HarnessCalibration:
        """From a loaded RigConfig (its ``plant`` section)."""
        return _from_params(cfg.plant)


def _from_params(p: PlantParams) -> HarnessCalibration:
    s = p.sensors
    e = p.engine
    units = {"wf": "kg/s", "a8": "m2", "a125": "m2"}
    acts = {name: p.actuators[name] for name in ("wf", "a8", "a125")}
    return HarnessCalibration(
        nh=SpeedPickup(s.nh.teeth, s.nh.design_rpm, Adc(0.0, s.nh.full_scale_hz, s.nh.adc_bits)),
        p_hi=PressureBridge(s.p_hi.sens_mv_per_kpa, s.p_hi.zero_mv, Adc(s.p_hi.adc_lo_mv, s.p_hi.adc_hi_mv, s.p_hi.adc_bits)),
        p_lo=PressureBridge(s.p_lo.sens_mv_per_kpa, s.p_lo.zero_mv, Adc(s.p_lo.adc_lo_mv, s.p_lo.adc_hi_mv, s.p_lo.adc_bits)),
        tc=Thermocouple(Adc(s.tc.adc_lo_mv, s.tc.adc_hi_mv, s.tc.adc_bits)),
        lvdt={n: Lvdt(a.lvdt_stroke_mm, a.lvdt_null_v, Adc(0.0, a.lvdt_range_v, a.lvdt_bits)) for n, a in acts.items()},
        drive={n: DriveDac(a.drive_full_scale_ma) for n, a in acts.items()},
        actuator={n: ActuatorScale(e.design(n), a.per_mm, a.min_mm, a.max_mm, units[n]) for n, a in acts.items()},
        norm=Normalisation(
            {"nh": e.nh_design_pct, "pi_t": e.pi_t_design, "wf": e.wf_design_kg_s,
             "a8": e.a8_design_m2, "a125": e.a125_design_m2},
            e.unit_fraction,
        ),
    )


def calibration(cfg_or_params: Any) -> HarnessCalibration:
    """The harness calibration of a RigConfig or a PlantParams."""
    plant = getattr(cfg_or_params, "plant", cfg_or_params)
    return _from_params(plant)


__all__ = [
    "ActuatorScale",
    "Adc",
    "DriveDac",
    "HarnessCalibration",
    "KELVIN",
    "Lvdt",
    "Normalisation",
    "PressureBridge",
    "SpeedPickup",
    "Thermocouple",
    "calibration",
    "pressure_ratio",
    "type_k_degc",
    "type_k_dmv_dc",
    "type_k_mv",
]
