"""``[plant]`` of config/rig.toml: the engine model, actuator hydraulics, sensors and I/O rates.

The engine model is the paper's eq. 45 in normalised deviations, one unit being
:attr:`EngineParams.unit_fraction` (0.185, ERRATA item 11) of the design value. Design values the
paper does not give (pi_t, Wf, the turbine outlet pressure and the gas temperature at design, the
spool speed in rpm) are documented assumptions in config/rig.toml.

Shapes and ranges are checked at load time (a ConfigError names the key). Cross-section checks
(:meth:`PlantParams._check_config`): the harness bus exists, the plant node steps at
``step_rate_hz``, and the I/O periods equal GenMsgCycleTime in the harness DBC.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from nodes.plant.fmu.mapping import FmuVariable, check_static
from rig.config import NON_NEGATIVE, POSITIVE, num
from rig.errors import ScheduleError

#: Actuator names, in the order of the model's inputs (columns of B).
ACTUATORS = ("wf", "a8", "a125")
#: Messages the plant sends every I/O period, and the status message.
IO_MESSAGES = ("HS_LVDT_WF", "HS_LVDT_A8", "HS_LVDT_A125", "HS_SPEED", "HS_PRESS")
STATUS_MESSAGE = "PLANT_STATUS"
#: Drive messages the plant receives, per actuator.
DRIVE_MESSAGES = {"wf": "HS_DRIVE_WF", "a8": "HS_DRIVE_A8", "a125": "HS_DRIVE_A125"}
LVDT_MESSAGES = {"wf": "HS_LVDT_WF", "a8": "HS_LVDT_A8", "a125": "HS_LVDT_A125"}

BITS = dict(check=lambda v: 1 <= v <= 16, expect="an integer 1..16 (the harness fields are 16 bits)")


def _matrix_ok(m, rows: int, cols: int) -> bool:
    return len(m) == rows and all(len(r) == cols and all(math.isfinite(x) for x in r) for r in m)


@dataclass(frozen=True)
class EngineParams:
    """``[plant.engine]``: the engine model (eq. 45) and its design point."""

    #: ``module:Class`` of the engine model (an :class:`nodes.plant.engine.EngineModel` with a
    #: ``from_params(EngineParams)`` class method); the swap point for a component-level model.
    #: ``"fmu"``: the FMU named by ``fmu``, mapped by the ``fmu_*`` keys (nodes.plant.fmu.mapping).
    #: ``"linear"``: eq. 45 (the default's class); ``"clm"``: the component-level model
    #: (nodes.plant.clm, docs/clm.md).
    model: str = "nodes.plant.engine:LinearEngine"
    #: The FMU file (model = "fmu"), relative to the configuration file.
    fmu: str = ""
    #: The FMU's communication step: "plant" (the plant's step) or "default_experiment".
    fmu_step: str = "plant"
    fmu_inputs: dict[str, FmuVariable] = num({})
    fmu_outputs: dict[str, FmuVariable] = num({})
    fmu_parameters: dict[str, float] = num({})
    fmu_x0: list[str] = num([])
    #: The FMU file resolved against the configuration's folder, and the configuration file as
    #: shown in messages (set by :meth:`resolved`, not read from TOML).
    fmu_path: str = field(default="", metadata={"derived": True})
    config_file: str = field(default="", metadata={"derived": True})
    #: One normalised unit as a fraction of the design value (ERRATA item 11: 0.1 = 1.85 %).
    unit_fraction: float = num(0.185, **POSITIVE)
    #: A (2 x 2) and B (2 x 3) of eq. 45: x = [dn_h, dpi_t], u = [dWf, dA8, dA125].
    a: list[list[float]] = num([[-6.746, -0.306], [0.128, -6.594]])
    b: list[list[float]] = num([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])
    #: Design point (paper, Sec. 3): n_h = 100 %, A8 = 0.09712 m2, A125 = 0.01370 m2.
    nh_design_pct: float = num(100.0, **POSITIVE)
    a8_design_m2: float = num(0.09712, **POSITIVE)
    a125_design_m2: float = num(0.01370, **POSITIVE)
    #: ASSUMPTIONS (not in the paper): pi_t and Wf at design.
    pi_t_design: float = num(4.0, check=lambda v: v > 1.0, expect="a pressure ratio > 1")
    wf_design_kg_s: float = num(1.0, **POSITIVE)
    #: ASSUMPTION: turbine outlet total pressure, held at design (the model has one pressure
    #: state); the inlet pressure is pi_t times it.
    p_out_design_kpa: float = num(250.0, **POSITIVE)
    #: ASSUMPTION: gas temperature at the thermocouple. The linear model has no temperature; it is
    #: a static map T = T_design (1 + unit_fraction (t_gas_dx . x + t_gas_du . u)).
    t_gas_design_k: float = num(1050.0, check=lambda v: 273.15 < v < 1645.15, expect="a temperature 273.15 .. 1645.15 K")
    t_gas_dx: list[float] = num([0.3, 0.0])
    t_gas_du: list[float] = num([0.5, 0.0, 0.0])

    def _check(self, where) -> None:
        if not _matrix_ok(self.a, 2, 2):
            raise where.child("a").error("a 2 x 2 matrix of finite numbers (eq. 45)", self.a)
        if not _matrix_ok(self.b, 2, 3):
            raise where.child("b").error("a 2 x 3 matrix of finite numbers (eq. 45: columns Wf, A8, A125)", self.b)
        if ":" not in self.model and self.model not in ("fmu", "linear", "clm"):
            raise where.child("model").error('"linear", "clm", "fmu" or "module:Class"', self.model)
        check_static(self, where)
        if len(self.t_gas_dx) != 2:
            raise where.child("t_gas_dx").error("2 numbers (one per state)", self.t_gas_dx)
        if len(self.t_gas_du) != 3:
            raise where.child("t_gas_du").error("3 numbers (one per input)", self.t_gas_du)

    def design(self, actuator: str) -> float:
        """Design value of an actuator's engineering quantity (kg/s or m2)."""
        return {"wf": self.wf_design_kg_s, "a8": self.a8_design_m2, "a125": self.a125_design_m2}[actuator]

    def resolved(self, config_path) -> EngineParams:
        """A copy whose ``fmu`` is resolved against the folder of ``config_path`` (the file loaded)."""
        if not self.fmu:
            return self
        from rig.config import display_path

        base = Path(config_path).resolve().parent
        return replace(self, fmu_path=str((base / self.fmu).resolve()), config_file=display_path(Path(config_path)))


@dataclass(frozen=True)
class ActuatorParams:
    """``[plant.actuators.NAME]``: one electro-hydraulic servo and its LVDT.

    Torque-motor current (mA) -> spool (first order, saturates at its stops) -> flow -> piston
    rate (limited) -> position (between the mechanical stops). Position 0 mm is the design value.
    Every key must be given (the three actuators differ).
    """

    #: Engineering units (kg/s or m2) per mm of piston travel.
    per_mm: float = num(**POSITIVE)
    #: Mechanical stops, mm from the design position.
    min_mm: float = num()
    max_mm: float = num()
    #: Piston rate limit (supply flow limit), mm/s.
    rate_limit_mm_s: float = num(**POSITIVE)
    #: Servo-valve spool time constant, ms.
    spool_tau_ms: float = num(**POSITIVE)
    #: Current that opens the spool fully, mA.
    rated_ma: float = num(**POSITIVE)
    #: Null bias: the current at which the spool is centred, mA.
    null_bias_ma: float = num()
    #: Flow at full spool opening (cm3/s) and piston area (cm2): full-spool rate = flow / area.
    flow_cm3_s: float = num(**POSITIVE)
    piston_area_cm2: float = num(**POSITIVE)
    #: LVDT: position = (Va - Vb) / (Va + Vb) * stroke; Va, Vb = null_v (1 +- x / stroke).
    lvdt_stroke_mm: float = num(**POSITIVE)
    lvdt_null_v: float = num(**POSITIVE)
    #: LVDT ADC: 0 .. range_v onto 0 .. 2^bits - 1 counts; noise on each secondary, V rms.
    lvdt_range_v: float = num(**POSITIVE)
    lvdt_bits: int = num(**BITS)
    lvdt_noise_v: float = num(**NON_NEGATIVE)
    lvdt_tau_ms: float = num(**NON_NEGATIVE)
    #: Drive DAC: +-full scale mA onto +-32767 counts (HS_DRIVE_*.DRIVE_RAW).
    drive_full_scale_ma: float = num(**POSITIVE)

    @property
    def spool_rate_mm_s(self) -> float:
        """Piston rate at full spool opening, mm/s (flow / area)."""
        return self.flow_cm3_s / self.piston_area_cm2 * 10.0

    def _check(self, where) -> None:
        if not self.min_mm < 0.0 < self.max_mm:
            raise where.child("max_mm").error(f"stops with min_mm < 0 < max_mm, min_mm = {self.min_mm}", self.max_mm)
        travel = max(-self.min_mm, self.max_mm)
        if not self.lvdt_stroke_mm > travel:
            raise where.child("lvdt_stroke_mm").error(f"a stroke > the largest travel {travel} mm", self.lvdt_stroke_mm)
        peak = self.lvdt_null_v * (1.0 + travel / self.lvdt_stroke_mm)
        if not peak < self.lvdt_range_v:
            raise where.child("lvdt_range_v").error(f"an ADC range > the largest secondary amplitude {peak:.6g} V", self.lvdt_range_v)
        if not self.rated_ma < self.drive_full_scale_ma:
            raise where.child("drive_full_scale_ma").error(f"more than rated_ma = {self.rated_ma}", self.drive_full_scale_ma)


def _act(**kw) -> ActuatorParams:
    base = dict(lvdt_null_v=2.5, lvdt_range_v=5.0, lvdt_bits=16, lvdt_noise_v=0.0005, lvdt_tau_ms=1.0,
                drive_full_scale_ma=20.0, rated_ma=10.0)
    base.update(kw)
    return ActuatorParams(**base)


def default_wf() -> ActuatorParams:
    return _act(per_mm=0.02, min_mm=-25.0, max_mm=25.0, rate_limit_mm_s=100.0, spool_tau_ms=10.0,
                null_bias_ma=0.10, flow_cm3_s=40.0, piston_area_cm2=3.0, lvdt_stroke_mm=30.0)


def default_a8() -> ActuatorParams:
    return _act(per_mm=0.0005, min_mm=-60.0, max_mm=60.0, rate_limit_mm_s=100.0, spool_tau_ms=20.0,
                null_bias_ma=0.15, flow_cm3_s=60.0, piston_area_cm2=5.0, lvdt_stroke_mm=75.0)


def default_a125() -> ActuatorParams:
    return _act(per_mm=0.0002, min_mm=-30.0, max_mm=30.0, rate_limit_mm_s=60.0, spool_tau_ms=20.0,
                null_bias_ma=0.10, flow_cm3_s=20.0, piston_area_cm2=3.0, lvdt_stroke_mm=40.0)


@dataclass(frozen=True)
class ActuatorsParams:
    """``[plant.actuators]``: the fuel metering valve, the A8 nozzle and the A125 front VABI."""

    wf: ActuatorParams = field(default_factory=default_wf)
    a8: ActuatorParams = field(default_factory=default_a8)
    a125: ActuatorParams = field(default_factory=default_a125)

    def __getitem__(self, name: str) -> ActuatorParams:
        if name not in ACTUATORS:
            raise KeyError(name)
        return getattr(self, name)


@dataclass(frozen=True)
class SpeedSensorParams:
    """``[plant.sensors.nh]``: magnetic pickup on a toothed wheel, read by a frequency counter."""

    #: Teeth on the wheel; f = n_rpm / 60 * teeth.
    teeth: int = num(60, **POSITIVE)
    #: ASSUMPTION: spool speed at n_h = 100 %, rpm.
    design_rpm: float = num(15000.0, **POSITIVE)
    #: Counter full scale (Hz at 2^bits - 1 counts).
    full_scale_hz: float = num(32767.5, **POSITIVE)
    adc_bits: int = num(16, **BITS)
    #: Gaussian noise on the measured frequency, Hz rms.
    noise_hz: float = num(3.0, **NON_NEGATIVE)
    #: First-order lag (counter gate), ms.
    tau_ms: float = num(2.0, **NON_NEGATIVE)

    def _check(self, where) -> None:
        f_design = self.design_rpm / 60.0 * self.teeth
        if not f_design * 1.3 < self.full_scale_hz:
            raise where.child("full_scale_hz").error(f"more than 130 % speed = {f_design * 1.3:.6g} Hz", self.full_scale_hz)


@dataclass(frozen=True)
class PressureSensorParams:
    """``[plant.sensors.p_hi]`` / ``[plant.sensors.p_lo]``: piezo-resistive bridge transducer."""

    #: Bridge output: mV = zero_mv + sens_mv_per_kpa * p.
    sens_mv_per_kpa: float = num(**POSITIVE)
    zero_mv: float = num(0.0)
    #: ADC input range (mV at 0 and at 2^bits - 1 counts).
    adc_lo_mv: float = num(0.0)
    adc_hi_mv: float = num(120.0)
    adc_bits: int = num(16, **BITS)
    #: Gaussian noise on the bridge voltage, mV rms.
    noise_mv: float = num(0.02, **NON_NEGATIVE)
    tau_ms: float = num(5.0, **NON_NEGATIVE)

    def _check(self, where) -> None:
        if not self.adc_lo_mv < self.adc_hi_mv:
            raise where.child("adc_hi_mv").error(f"more than adc_lo_mv = {self.adc_lo_mv}", self.adc_hi_mv)


@dataclass(frozen=True)
class ThermocoupleParams:
    """``[plant.sensors.tc]``: type K thermocouple (NIST ITS-90), ice-point referenced EMF."""

    adc_lo_mv: float = num(-2.0)
    adc_hi_mv: float = num(60.0)
    adc_bits: int = num(16, **BITS)
    noise_mv: float = num(0.01, **NON_NEGATIVE)
    #: Junction lag (sheathed thermocouple), ms.
    tau_ms: float = num(200.0, **NON_NEGATIVE)

    def _check(self, where) -> None:
        if not self.adc_lo_mv <= 0.0 < self.adc_hi_mv:
            raise where.child("adc_lo_mv").error("adc_lo_mv <= 0 < adc_hi_mv (0 mV = 0 degC must be readable)", self.adc_lo_mv)


@dataclass(frozen=True)
class SensorsParams:
    """``[plant.sensors]``."""

    nh: SpeedSensorParams = field(default_factory=SpeedSensorParams)
    p_hi: PressureSensorParams = field(default_factory=lambda: PressureSensorParams(sens_mv_per_kpa=0.05))
    p_lo: PressureSensorParams = field(default_factory=lambda: PressureSensorParams(sens_mv_per_kpa=0.2))
    tc: ThermocoupleParams = field(default_factory=ThermocoupleParams)


@dataclass(frozen=True)
class PlantParams:
    """``[plant]``: the plant (myRIO role) node."""

    #: Fixed model step, Hz: a whole multiple of the rate of the plant's [nodes.*] entry, which
    #: advances the model by that many steps per call (and calls at least once per I/O period).
    step_rate_hz: float = num(1000.0, **POSITIVE)
    #: Harness I/O period (sensor frames), ms; a multiple of the step. GenMsgCycleTime in the DBC.
    io_period_ms: float = num(2.0, **POSITIVE)
    #: PLANT_STATUS period, ms; a multiple of the step.
    status_period_ms: float = num(100.0, **POSITIVE)
    #: Name of the harness bus ([bus.NAME]).
    harness_bus: str = "harness"
    #: Seed of the noise and intermittent-burst generators (a run is deterministic per seed).
    seed: int = num(1, **NON_NEGATIVE)
    #: Sensor noise on/off (off: every noise_* is ignored; fault noise stays).
    noise: bool = True
    #: A drive current older than this is taken as 0 mA (the actuator node's DAC is dead).
    drive_timeout_ms: float = num(50.0, **POSITIVE)
    #: TEST_CMD PARAM frames older than this at INJECT are discarded.
    param_timeout_ms: float = num(1000.0, **POSITIVE)
    #: At most this many model steps per call when the caller is late (the rest are lost and
    #: counted).
    max_catchup_steps: int = num(20, **POSITIVE)
    engine: EngineParams = field(default_factory=EngineParams)
    actuators: ActuatorsParams = field(default_factory=ActuatorsParams)
    sensors: SensorsParams = field(default_factory=SensorsParams)

    @property
    def step_s(self) -> float:
        return 1.0 / self.step_rate_hz

    def steps_per(self, period_ms: float) -> int:
        """Model steps in a period (exact: checked at load)."""
        return int(round(period_ms * 1e-3 * self.step_rate_hz))

    def _check(self, where) -> None:
        for key in ("io_period_ms", "status_period_ms"):
            period = getattr(self, key)
            n = period * 1e-3 * self.step_rate_hz
            if n < 1 - 1e-9 or abs(n - round(n)) > 1e-6:
                raise where.child(key).error(
                    f"a whole number (>= 1) of plant steps of {1e3 / self.step_rate_hz:.6g} ms", period
                )

    def _check_config(self, cfg, where) -> None:
        buses = cfg.sections.get("bus", {})
        if self.harness_bus not in buses:
            raise where.child("harness_bus").error("one of " + ", ".join(f'"{b}"' for b in buses), self.harness_bus)
        for name, n in cfg.sections.get("nodes", {}).items():
            if n.impl.split(":")[0] != "nodes.plant.node":
                continue
            # the node may be called less often than the model steps (it catches up in whole
            # steps), but at least once per I/O period, so that every sensor sample goes out
            k = self.step_rate_hz / n.rate_hz
            io_calls = self.io_period_ms * 1e-3 * n.rate_hz
            if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6 or io_calls < 1 - 1e-9 or abs(io_calls - round(io_calls)) > 1e-6:
                raise where.child("step_rate_hz").error(
                    f"a whole multiple of the rate of [nodes.{name}] ({n.rate_hz:g} Hz), which runs the plant "
                    f"at least once per io_period_ms ({self.io_period_ms:g} ms)", self.step_rate_hz
                )
        from rig.dbc import load_dbc

        check_dbc(self, load_dbc(str(buses[self.harness_bus].dbc_path)), buses[self.harness_bus].dbc_path.name)


def check_dbc(params: PlantParams, db, dbc_name: str = "harness.dbc") -> None:
    """Check the plant's periods against GenMsgCycleTime; raises ScheduleError.

    ``ScheduleError: HS_SPEED: 5 ms in rig.toml, 2 ms in harness.dbc``.
    """
    names = {m.name: m for m in db.messages}
    want = {m: params.io_period_ms for m in IO_MESSAGES}
    want[STATUS_MESSAGE] = params.status_period_ms
    for name, period in want.items():
        m = names.get(name)
        if m is None:
            raise ScheduleError(f"{name}: sent by the plant, but not in {dbc_name}")
        if m.cycle_time and abs(float(m.cycle_time) - period) > 1e-9:
            raise ScheduleError(f"{name}: {period:g} ms in rig.toml, {m.cycle_time:g} ms in {dbc_name}")
    for name in list(DRIVE_MESSAGES.values()) + ["TEST_CMD"]:
        if name not in names:
            raise ScheduleError(f"{name}: received by the plant, but not in {dbc_name}")
