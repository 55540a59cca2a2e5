"""Actuator control nodes: demand + LVDT -> torque-motor current, servo monitoring, fail-safe.

One class, :class:`ActuatorNode` (``args = { actuator = "wf" | "a8" | "a125" }``). Per step (the
node rate, 500 Hz in config/rig.toml):

1. **Demand.** CORE_DEMAND is accepted only when its end-to-end checks passed
   (``Rx.status == "ok"``: CRC, alive counter, length) and the core is past its start
   (MODE is not ``init``). The demand is in engineering units (kg/s or m2); it is clamped to the
   actuator's stops.
2. **Position.** HS_LVDT_* gives the two demodulated secondaries in counts. The shared
   calibration (:mod:`nodes.calibration`) turns them into the piston position,
   ``x = (Va - Vb) / (Va + Vb) * stroke`` in mm from the design position, and the actuator
   scale into the engineering value. An LVDT whose input sits on a rail, whose secondary is open
   or whose ``(Va + Vb) / (2 V_null)`` differs from 1 by more than ``lvdt_sum_tol`` is
   implausible; ``lvdt_confirm_ms`` of implausible (or missing) samples is an ``lvdt_fault``.
3. **Servo.** PI on the position error in mm, current limited to ``current_limit_ma`` with
   conditional integration (anti-windup); the current goes out as HS_DRIVE_*.DRIVE_RAW through
   the calibration's DAC. With an LVDT fault the loop cannot close: the node drives the
   integrator's current (the learned null bias), so the piston stays about where it is.
4. **Monitor.** Tracking (``|demand - position| > track_tol_mm`` for ``track_confirm_ms``),
   lock-in-place (the current pushes towards a demand more than ``lock_err_mm`` away, yet the
   piston moves slower than ``lock_rate_mm_s`` over ``monitor_window_ms``, for
   ``lock_confirm_ms``) and hard-over (the piston runs away from the demand faster than
   ``hardover_rate_mm_s``, or sits at a stop with the demand more than ``hardover_err_mm`` away,
   for ``hardover_confirm_ms``). A condition clears after ``clear_ms`` without it.
5. **Fail-safe.** No accepted demand for ``hold_timeout_ms``: hold the last demand
   (``demand_lost_hold``). For ``safe_timeout_ms``: move at ``safe_rate_mm_s`` to the actuator's
   ``safe_position_mm`` (``safe_position``). Demands are followed again after
   ``resume_demands`` consecutive good ones. Before the first demand ever, the node holds the
   position it found at start (``init``).

ACT_*_STATUS carries HEALTH (the DBC VAL_ table; the most severe condition wins: lvdt_fault,
hard_over, lock_in_place, safe_position, demand_lost_hold, tracking_error, init, ok), POSITION,
DEMAND (the demand the servo follows) and DRIVE_MA.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Sequence

from nodes.calibration import HarnessCalibration
from rig.config import NON_NEGATIVE, POSITIVE, num
from rig.errors import ConfigError
from rig.node import Node, Rx, Tx

ACTUATORS = ("wf", "a8", "a125")
#: HEALTH codes of ACT_*_STATUS (VAL_ tables in dbc/dcs.dbc).
HEALTH_CODES = {"ok": 0, "tracking_error": 1, "lock_in_place": 2, "hard_over": 3, "lvdt_fault": 4,
                "demand_lost_hold": 5, "safe_position": 6, "init": 7}
#: Most severe first: the reported HEALTH is the first active one.
HEALTH_ORDER = ("lvdt_fault", "hard_over", "lock_in_place", "safe_position", "demand_lost_hold",
                "tracking_error", "init")
#: CORE_DEMAND.MODE code of a core that has not started (its demands are not followed).
CORE_MODE_INIT = 0


@dataclass(frozen=True)
class ServoParams:
    """``[actuators.NAME]``: one actuator's servo loop, monitor thresholds and safe position.

    Positions are in mm of piston travel from the design position (the LVDT's coordinate, as in
    ``[plant.actuators.NAME]``); currents in mA of torque-motor current.
    """

    #: Proportional gain, mA per mm of position error.
    kp_ma_per_mm: float = num(**POSITIVE)
    #: Integral gain, mA per mm per second.
    ki_ma_per_mm_s: float = num(**NON_NEGATIVE)
    #: Drive current limit, mA (symmetric).
    current_limit_ma: float = num(**POSITIVE)
    #: Fail-safe position, mm from design (inside the stops).
    safe_position_mm: float = num(0.0)
    #: Speed of the move to the safe position, mm/s.
    safe_rate_mm_s: float = num(20.0, **POSITIVE)
    #: Tracking error threshold, mm.
    track_tol_mm: float = num(2.0, **POSITIVE)
    #: Lock-in-place: error above this (mm) with the piston slower than lock_rate_mm_s.
    lock_err_mm: float = num(1.0, **POSITIVE)
    lock_rate_mm_s: float = num(3.0, **POSITIVE)
    #: Lock-in-place: the drive current (mA) pushing towards the demand at least this much.
    lock_min_ma: float = num(1.0, **POSITIVE)
    #: Hard-over: running away from the demand faster than this (mm/s) ...
    hardover_rate_mm_s: float = num(20.0, **POSITIVE)
    #: ... or at a stop (within stop_margin_mm) with the demand more than this away (mm).
    hardover_err_mm: float = num(2.0, **POSITIVE)
    stop_margin_mm: float = num(0.5, **NON_NEGATIVE)


def _servo(**kw) -> ServoParams:
    return ServoParams(**kw)


@dataclass(frozen=True)
class ActuatorParams:
    """``[actuators]``: timing shared by the actuator nodes and one table per actuator."""

    #: No accepted demand for this long: hold the last demand, ms.
    hold_timeout_ms: float = num(50.0, **POSITIVE)
    #: No accepted demand for this long: go to the safe position, ms (> hold_timeout_ms).
    safe_timeout_ms: float = num(500.0, **POSITIVE)
    #: Consecutive good demands needed to leave hold / safe position.
    resume_demands: int = num(3, **POSITIVE)
    #: (Va + Vb) / (2 V_null) may differ from 1 by this much.
    lvdt_sum_tol: float = num(0.1, check=lambda v: 0.0 < v < 1.0, expect="a number in (0, 1)")
    #: Implausible or missing LVDT samples for this long: lvdt_fault, ms.
    lvdt_confirm_ms: float = num(6.0, **POSITIVE)
    #: Good LVDT samples for this long clear an lvdt_fault, ms.
    lvdt_recover_ms: float = num(20.0, **NON_NEGATIVE)
    #: Window over which the piston speed is measured for the monitors, ms.
    monitor_window_ms: float = num(40.0, **POSITIVE)
    #: Confirmation times of tracking error, lock-in-place and hard-over, ms.
    track_confirm_ms: float = num(400.0, **POSITIVE)
    lock_confirm_ms: float = num(60.0, **POSITIVE)
    hardover_confirm_ms: float = num(60.0, **POSITIVE)
    #: A monitor condition absent this long is cleared, ms.
    clear_ms: float = num(200.0, **NON_NEGATIVE)
    wf: ServoParams = field(default_factory=lambda: _servo(
        kp_ma_per_mm=2.2, ki_ma_per_mm_s=10.0, current_limit_ma=10.0, safe_position_mm=-10.0))
    a8: ServoParams = field(default_factory=lambda: _servo(
        kp_ma_per_mm=2.5, ki_ma_per_mm_s=12.0, current_limit_ma=10.0, safe_position_mm=0.0, track_tol_mm=3.0))
    a125: ServoParams = field(default_factory=lambda: _servo(
        kp_ma_per_mm=4.5, ki_ma_per_mm_s=20.0, current_limit_ma=10.0, safe_position_mm=0.0))

    def _check(self, where) -> None:
        if not self.safe_timeout_ms > self.hold_timeout_ms:
            raise where.child("safe_timeout_ms").error(f"more than hold_timeout_ms = {self.hold_timeout_ms:g}",
                                                       self.safe_timeout_ms)

    def _check_config(self, cfg, where) -> None:
        plant = getattr(cfg, "plant", None)
        if plant is None:
            return
        for name in ACTUATORS:
            s = getattr(self, name)
            a = plant.actuators[name]
            if not a.min_mm <= s.safe_position_mm <= a.max_mm:
                raise where.child(name).child("safe_position_mm").error(
                    f"a position between the stops of [plant.actuators.{name}] ({a.min_mm:g} .. {a.max_mm:g} mm)",
                    s.safe_position_mm)


class _Cond:
    """A monitor condition with confirmation and clearing times (time as an input)."""

    __slots__ = ("confirm_s", "clear_s", "since", "absent_since", "active", "count", "t_on")

    def __init__(self, confirm_s: float, clear_s: float):
        self.confirm_s, self.clear_s = confirm_s, clear_s
        self.since: float | None = None
        self.absent_since: float | None = None
        self.active = False
        self.count = 0
        self.t_on: float | None = None

    def update(self, t: float, present: bool) -> bool:
        if present:
            self.absent_since = None
            if self.since is None:
                self.since = t
            if not self.active and t - self.since >= self.confirm_s - 1e-9:
                self.active = True
                self.count += 1
                self.t_on = t
        else:
            self.since = None
            if self.active:
                if self.absent_since is None:
                    self.absent_since = t
                if t - self.absent_since >= self.clear_s - 1e-9:
                    self.active = False
                    self.absent_since = None
        return self.active

    def reset(self) -> None:
        self.since = self.absent_since = None
        self.active = False


class ActuatorNode(Node):
    """One actuator control node (see the module docstring).

    Parameters
    ----------
    name : str
    cfg : RigConfig
        Needs [plant] (calibration, stops) and [actuators].
    actuator : str
        ``"wf"``, ``"a8"`` or ``"a125"``.
    """

    def __init__(self, name: str, cfg, actuator: str = "wf", *, cal: HarnessCalibration | None = None,
                 params: ActuatorParams | None = None):
        if actuator not in ACTUATORS:
            raise ConfigError(f"nodes.{name}.args.actuator: expected one of {', '.join(map(repr, ACTUATORS))}, got {actuator!r}")
        self.name = name
        self.actuator = actuator
        self.cal = cal if cal is not None else HarnessCalibration.from_config(cfg)
        p = params if params is not None else getattr(cfg, "actuators", None) or ActuatorParams()
        self.p = p
        self.sp: ServoParams = getattr(p, actuator)
        up = actuator.upper()
        self.lvdt_msg = f"HS_LVDT_{up}"
        self.drive_msg = f"HS_DRIVE_{up}"
        self.status_msg = f"ACT_{up}_STATUS"
        self.demand_sig = f"{up}_DEMAND"
        self.subscriptions = {"dcs": ["CORE_DEMAND"], "harness": [self.lvdt_msg]}
        self.lvdt = self.cal.lvdt[actuator]
        self.scale = self.cal.actuator[actuator]
        self.dac = self.cal.drive[actuator]
        self.min_mm, self.max_mm = self.scale.min_mm, self.scale.max_mm
        rail = self.lvdt.adc.rail
        self._rail = rail
        self._low_counts = 0.05 * self.lvdt.null_v / self.lvdt.adc.lsb
        self._sum_k = self.lvdt.adc.lsb / (2.0 * self.lvdt.null_v)
        self._sum_tol = p.lvdt_sum_tol
        # state
        self.t_last: float | None = None
        self.pos_mm: float | None = None
        self.lvdt_counter: int | None = None
        self.lvdt_ok_t: float | None = None  #: last plausible sample (step time)
        self.t_start: float | None = None
        self.lvdt_good_since: float | None = None
        self.lvdt_fault = False
        self.lvdt_diag = "none"
        self.demand_mm: float | None = None  #: the demand the servo follows
        self.core_demand_mm: float | None = None  #: the last accepted CORE_DEMAND
        self.t_demand: float | None = None
        self.mode = "init"  # init | normal | hold | safe
        self.resume_count = 0
        self.integ_ma = 0.0
        self.drive_ma = 0.0
        self.window: deque[tuple[float, float]] = deque()
        self.window_s = p.monitor_window_ms * 1e-3
        clear = p.clear_ms * 1e-3
        self.track = _Cond(p.track_confirm_ms * 1e-3, clear)
        self.lock = _Cond(p.lock_confirm_ms * 1e-3, clear)
        self.hardover = _Cond(p.hardover_confirm_ms * 1e-3, clear)
        self.health = "init"
        self.speed_mm_s = 0.0
        self.counts = {"demands": 0, "demands_refused": 0, "demands_init": 0, "lvdt_frames": 0,
                       "lvdt_bad": 0, "lvdt_repeats": 0, "lvdt_faults": 0, "holds": 0, "safe_moves": 0}

    @classmethod
    def from_config(cls, name: str, cfg, **args: Any) -> ActuatorNode:
        unknown = set(args) - {"actuator"}
        if unknown:
            raise ConfigError(f"nodes.{name}.args: unknown key {sorted(unknown)[0]!r} (known keys: actuator)")
        return cls(name, cfg, **args)

    # ------------------------------------------------------------------ inputs
    def _lvdt_sample(self, t: float, rx: Rx) -> None:
        if rx.status != "ok":
            self.counts["lvdt_bad"] += 1
            return
        s = rx.signals
        c = int(s.get("COUNTER", -1))
        if c == self.lvdt_counter:
            self.counts["lvdt_repeats"] += 1
            return
        self.lvdt_counter = c
        self.counts["lvdt_frames"] += 1
        va, vb = int(s["VA_RAW"]), int(s["VB_RAW"])
        diag = "ok"
        if va >= self._rail or vb >= self._rail:
            diag = "open"
        elif va <= self._low_counts or vb <= self._low_counts:
            diag = "short" if va <= self._low_counts and vb <= self._low_counts else (
                "open_sec_a" if va <= self._low_counts else "open_sec_b")
        elif abs((va + vb) * self._sum_k - 1.0) > self._sum_tol:
            diag = "sum"
        self.lvdt_diag = diag
        if diag != "ok":
            self.counts["lvdt_bad"] += 1
            self.lvdt_good_since = None
            return
        x = self.lvdt.to_eng(va, vb)
        if self.lvdt_fault:
            if self.lvdt_good_since is None:
                self.lvdt_good_since = t
            if t - self.lvdt_good_since < self.p.lvdt_recover_ms * 1e-3 - 1e-9:
                self.lvdt_ok_t = t
                return
            self.lvdt_fault = False
            self.lvdt_good_since = None
            self.window.clear()
        self.pos_mm = x
        self.lvdt_ok_t = t

    def _demand(self, t: float, rx: Rx) -> None:
        if rx.status != "ok":
            self.counts["demands_refused"] += 1
            return
        s = rx.signals
        if int(s.get("MODE", CORE_MODE_INIT)) == CORE_MODE_INIT:
            self.counts["demands_init"] += 1
            return
        d = self.scale.mm(float(s[self.demand_sig]))
        if d != d:
            self.counts["demands_refused"] += 1
            return
        self.counts["demands"] += 1
        self.core_demand_mm = self.min_mm if d < self.min_mm else (self.max_mm if d > self.max_mm else d)
        if self.mode in ("hold", "safe") and self.t_demand is not None and t - self.t_demand > self.p.hold_timeout_ms * 1e-3:
            self.resume_count = 0
        self.t_demand = t
        if self.mode in ("hold", "safe"):
            self.resume_count += 1
            if self.resume_count >= self.p.resume_demands:
                self.mode = "normal"
        else:
            self.mode = "normal"

    # ------------------------------------------------------------------ the step
    def step(self, t: float, inputs: Sequence[Rx]) -> list[Tx]:
        if self.t_start is None:
            self.t_start = t
        for rx in inputs:
            if rx.name == self.lvdt_msg:
                self._lvdt_sample(t, rx)
            elif rx.name == "CORE_DEMAND":
                self._demand(t, rx)
        dt = 0.0 if self.t_last is None else min(max(t - self.t_last, 0.0), 0.05)
        self.t_last = t
        p = self.p
        # LVDT plausibility: implausible or missing samples for lvdt_confirm_ms
        ref = self.lvdt_ok_t if self.lvdt_ok_t is not None else self.t_start
        if not self.lvdt_fault and t - ref >= p.lvdt_confirm_ms * 1e-3 - 1e-9:
            self.lvdt_fault = True
            self.lvdt_good_since = None
            self.counts["lvdt_faults"] += 1
        # fail-safe state machine on the demand's age
        if self.mode in ("normal", "hold", "safe") and self.t_demand is not None:
            age = t - self.t_demand
            if age > p.safe_timeout_ms * 1e-3:
                if self.mode != "safe":
                    self.mode = "safe"
                    self.resume_count = 0
                    self.counts["safe_moves"] += 1
            elif age > p.hold_timeout_ms * 1e-3:
                if self.mode == "normal":
                    self.mode = "hold"
                    self.resume_count = 0
                    self.counts["holds"] += 1
        sp = self.sp
        if self.mode == "normal":
            self.demand_mm = self.core_demand_mm
        elif self.mode == "safe":
            d = self.demand_mm if self.demand_mm is not None else (self.pos_mm or 0.0)
            step = sp.safe_rate_mm_s * dt
            e = sp.safe_position_mm - d
            self.demand_mm = sp.safe_position_mm if abs(e) <= step else d + math.copysign(step, e)
        elif self.mode == "init" and self.demand_mm is None and self.pos_mm is not None and not self.lvdt_fault:
            self.demand_mm = self.pos_mm  # hold where the actuator was found
        # mode "hold": demand_mm stays the last followed demand
        # servo
        pos, dem = self.pos_mm, self.demand_mm
        lim = sp.current_limit_ma
        if self.lvdt_fault or pos is None or dem is None:
            i = self.integ_ma
        else:
            e = dem - pos
            pi = sp.kp_ma_per_mm * e + self.integ_ma
            if (pi < lim or e < 0.0) and (pi > -lim or e > 0.0):
                self.integ_ma += sp.ki_ma_per_mm_s * e * dt
                if self.integ_ma > lim:
                    self.integ_ma = lim
                elif self.integ_ma < -lim:
                    self.integ_ma = -lim
            i = sp.kp_ma_per_mm * e + self.integ_ma
        i = lim if i > lim else (-lim if i < -lim else i)
        self.drive_ma = i
        self._monitor(t)
        out_pos = self.scale.eng(pos) if pos is not None else self.scale.design
        out_dem = self.scale.eng(dem) if dem is not None else out_pos
        return [
            Tx(self.drive_msg, {"DRIVE_RAW": int(self.dac.to_raw(i))}),
            Tx(self.status_msg, {"HEALTH": HEALTH_CODES[self.health], "POSITION": out_pos, "DEMAND": out_dem,
                                 "DRIVE_MA": i}),
        ]

    def _monitor(self, t: float) -> None:
        sp = self.sp
        pos, dem = self.pos_mm, self.demand_mm
        track = lock = hard = False
        if not self.lvdt_fault and pos is not None and dem is not None:
            w = self.window
            w.append((t, pos))
            while len(w) > 2 and t - w[1][0] >= self.window_s - 1e-9:
                w.popleft()
            full = t - w[0][0] >= self.window_s - 1e-9
            v = (pos - w[0][1]) / (t - w[0][0]) if t > w[0][0] else 0.0
            self.speed_mm_s = v
            e = dem - pos
            ae = abs(e)
            track = ae > sp.track_tol_mm
            if full:
                at_stop = pos >= self.max_mm - sp.stop_margin_mm or pos <= self.min_mm + sp.stop_margin_mm
                toward_stop_away = (pos >= self.max_mm - sp.stop_margin_mm and e < 0) or (
                    pos <= self.min_mm + sp.stop_margin_mm and e > 0)
                runaway = ae > sp.hardover_err_mm and e * v < 0.0 and abs(v) > sp.hardover_rate_mm_s
                hard = runaway or (at_stop and toward_stop_away and ae > sp.hardover_err_mm)
                pushing = self.drive_ma * e > 0.0 and abs(self.drive_ma) >= sp.lock_min_ma
                lock = (not hard) and ae > sp.lock_err_mm and abs(v) < sp.lock_rate_mm_s and pushing
        else:
            self.window.clear()
        self.track.update(t, track)
        self.lock.update(t, lock)
        self.hardover.update(t, hard)
        if self.hardover.active and self.lock.active:
            self.lock.reset()  # a runaway that reached a stop is a hard-over, not a lock
        active = {
            "lvdt_fault": self.lvdt_fault,
            "hard_over": self.hardover.active,
            "lock_in_place": self.lock.active,
            "safe_position": self.mode == "safe",
            "demand_lost_hold": self.mode == "hold",
            "tracking_error": self.track.active,
            "init": self.mode == "init",
        }
        for h in HEALTH_ORDER:
            if active[h]:
                self.health = h
                break
        else:
            self.health = "ok"

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        sc = self.scale
        return {
            "actuator": self.actuator,
            "health": self.health,
            "mode": self.mode,
            "position": sc.eng(self.pos_mm) if self.pos_mm is not None else None,
            "position_mm": self.pos_mm,
            "demand": sc.eng(self.demand_mm) if self.demand_mm is not None else None,
            "demand_mm": self.demand_mm,
            "drive_ma": self.drive_ma,
            "integrator_ma": self.integ_ma,
            "speed_mm_s": self.speed_mm_s,
            "lvdt": self.lvdt_diag,
            "conditions": {"tracking_error": self.track.active, "lock_in_place": self.lock.active,
                           "hard_over": self.hardover.active, "lvdt_fault": self.lvdt_fault},
            "detections": {"tracking_error": self.track.count, "lock_in_place": self.lock.count,
                           "hard_over": self.hardover.count},
            **self.counts,
        }
