"""The core control node: sensor and actuator frames in, the fault-tolerant law, demands out.

Per step (100 Hz in config/rig.toml: once per basic cycle, [schedule].step_lead_us before its window) the node

1. reads REF (membership vector and time master, as the core sees them; the core is the
   primary time master, its runtime sends REF), DAQ_SPOOL, DAQ_GASPATH and ACT_*_STATUS. Only
   frames whose end-to-end checks passed (``Rx.status == "ok"``) are used;
2. answers every MON_CMD through :class:`nodes.core.modes.CommandGate` (authentication status,
   kind, value, envelope, rate) and applies the accepted ones: setpoints, law, F-hat;
3. runs the mode logic:

   ``init``
       waits until both DAQ values are valid and all three ACT_*_STATUS are fresh, then starts
       bumplessly: the first demand is the actuators' current positions, and the controller's
       integrators are initialised for it (:meth:`nodes.core.controller.Controller.reset`).
       Meanwhile CORE_DEMAND carries MODE init (the actuator nodes do not follow it).
       A *warm start* is a start while an actuator reports ``demand_lost_hold`` or
       ``safe_position``: it is holding the demand of a core that died (the supervisor restarted
       this one). The setpoints then start from the measured n_h and pi_t (within the command
       envelope) instead of the design point, so that the restarted core keeps the engine where
       its predecessor held it rather than stepping back to design; the operator's next MON_CMD
       setpoint takes over as usual (counted ``warm_starts``).
   ``normal``
       every ``[core].control_period_ms`` the controller updates from the normalised
       measurement y = [dn_h, dpi_t] and setpoint r; its command u becomes the demand.
   ``degraded_hold``
       entered when a needed value is invalid (VALID bit 0) or missing for
       ``sensor_timeout_ms``, when an ACT_*_STATUS is missing for ``act_hold_ms`` (a dead or
       stopped actuator node), or when an actuator reports a health in ``hold_on_health``: the
       demand is held and the controller frozen. After ``recover_ms`` of good data the
       controller restarts bumplessly from the held demand, and the mode is ``normal`` again.

   For ``restart_watch_s`` after a start or a return from degraded_hold (until the next
   setpoint command: the operator's own step is no transfer), every control update that moves
   a demand by more than ``max_restart_step_pct`` % of its design value counts as a bump
   (status ``bumps``; the largest move of the last transition is ``transfer_step_pct``).

4. publishes CORE_DEMAND (MODE and the three demands in engineering units, clamped to the
   actuators' stops), CORE_STATUS (MODE, LAW, F-hat and its source, FHAT_HELD, INSIDE_EQ27, the
   current command answer CMD_SEQ / CMD_RESULT, REFUSALS) and CORE_SMC (the switching function
   s = [S_1, S_2] of eq. 19, the membership seen, the setpoints).

Normalisation: one normalised unit is ``[controller].norm_unit_pct`` % of the design value, and
the design values are those of ``[plant.engine]`` (:class:`nodes.calibration.Normalisation`).
The node's step cost is dominated by the controller's update (about 40 us in CPython).
"""

from __future__ import annotations

import math
from typing import Any
from collections.abc import Sequence

from nodes.calibration import Normalisation, calibration
from nodes.core.controller import Controller
from nodes.core.modes import CMD_RESULTS, MODES, CommandGate, CoreParams, dbc_choices
from nodes.core.params import LAWS, ControllerParams
from rig.dbc import Codec
from rig.errors import ConfigError
from rig.node import Node, Rx, Tx

#: A step that comes this many control periods late or more runs this many updates, each longer.
MAX_UPDATES_PER_STEP = 20

ACTUATORS = ("wf", "a8", "a125")
STATUS_MSGS = {"ACT_WF_STATUS": "wf", "ACT_A8_STATUS": "a8", "ACT_A125_STATUS": "a125"}
DEMAND_SIGS = {"wf": "WF_DEMAND", "a8": "A8_DEMAND", "a125": "A125_DEMAND"}
HEALTH_NAMES = ("ok", "tracking_error", "lock_in_place", "hard_over", "lvdt_fault", "demand_lost_hold",
                "safe_position", "init")


def _finite(x: float) -> float | None:
    """``x``, or None when it is not a finite number (status goes into JSON)."""
    return x if isinstance(x, (int, float)) and math.isfinite(x) else None


class _Value:
    """The last intact reading of one measured value."""

    __slots__ = ("value", "valid", "status", "t", "frames", "bad")

    def __init__(self):
        self.value = math.nan
        self.valid = False
        self.status = -1
        self.t: float | None = None
        self.frames = 0
        self.bad = 0

    def fresh(self, t: float, timeout_s: float) -> bool:
        return self.t is not None and t - self.t <= timeout_s + 1e-9


class CoreNode(Node):
    """The core control node (see the module docstring).

    Parameters
    ----------
    name : str
    cfg : RigConfig
        Needs [controller], [plant] (design values, actuator stops), [core] and the dcs bus's DBC
        (VAL_ tables).
    """

    subscriptions = {"dcs": ["REF", "DAQ_SPOOL", "DAQ_GASPATH", "ACT_WF_STATUS", "ACT_A8_STATUS",
                             "ACT_A125_STATUS", "MON_CMD"]}

    def __init__(self, name: str, cfg, *, dcs_bus: str = "dcs"):
        self.name = name
        cp: ControllerParams = getattr(cfg, "controller", None) or ControllerParams()
        self.p: CoreParams = getattr(cfg, "core", None) or CoreParams()
        if list(cp.inputs) != list(ACTUATORS) or list(cp.outputs) != ["nh", "pi_t"]:
            raise ConfigError(f"controller.inputs/outputs: the core node expects inputs {list(ACTUATORS)} and outputs "
                              f"['nh', 'pi_t'], got {list(cp.inputs)} and {list(cp.outputs)}")
        self.cp = cp
        cal = calibration(cfg)
        self.norm = Normalisation(dict(cal.norm.design), cp.norm_unit_pct / 100.0)
        self.unit_pct = cp.norm_unit_pct
        self.limits = {a: (cal.actuator[a].eng_min, cal.actuator[a].eng_max) for a in ACTUATORS}
        buses = getattr(cfg, "bus", {})
        if dcs_bus not in buses:
            raise ConfigError(f"bus.{dcs_bus}: the core node needs the dcs bus's DBC, but there is no [bus.{dcs_bus}]")
        codec = Codec(buses[dcs_bus].dbc_path, dcs_bus)
        self.mode_codes = dbc_choices(codec, "CORE_STATUS", "MODE", MODES)
        self.law_codes = dbc_choices(codec, "CORE_STATUS", "LAW", LAWS)
        result_codes = dbc_choices(codec, "CORE_STATUS", "CMD_RESULT", CMD_RESULTS)
        cmd_laws = {v: k for k, v in dbc_choices(codec, "MON_CMD", "LAW", LAWS).items()}
        self.health_names = {v: k for k, v in dbc_choices(codec, "ACT_WF_STATUS", "HEALTH", HEALTH_NAMES).items()}
        self.ctrl = Controller.from_params(cp)
        self.gate = CommandGate(self.p, cmd_laws, cp.inputs, cp.observer.actuators, 0.0, result_codes)
        # state
        self.nh = _Value()
        self.pi_t = _Value()
        self.act = {a: _Value() for a in ACTUATORS}
        self.health = {a: "init" for a in ACTUATORS}
        self.membership = 0
        self.master_id: int | None = None
        self.ref_frames = 0
        self.mode = "init"
        self.sp = (0.0, 0.0)  #: setpoints (n_h, pi_t), % change from design
        self.demand = {a: cal.norm.design[a] for a in ACTUATORS}
        self.u = [0.0, 0.0, 0.0]
        self.t_ctrl: float | None = None
        self.good_since: float | None = None
        self.degraded_since: float | None = None
        self.degraded_reason = ""
        self.start_t: float | None = None
        self.counts = {"steps": 0, "updates": 0, "starts": 0, "warm_starts": 0, "degraded": 0, "recoveries": 0,
                       "rx_bad": 0, "law_switches": 0, "fhat_changes": 0, "setpoint_changes": 0, "bumps": 0}
        self._design = {a: cal.norm.design[a] for a in ACTUATORS}
        self._watch_until = -math.inf
        self._watch_demand: dict[str, float] = {}
        self.transfer_step_pct = 0.0
        self._sensor_s = self.p.sensor_timeout_ms * 1e-3
        self._act_s = self.p.act_timeout_ms * 1e-3
        self._act_hold_s = self.p.act_hold_ms * 1e-3
        self._recover_s = self.p.recover_ms * 1e-3
        self._period_s = self.p.control_period_ms * 1e-3
        self._hold_on = set(self.p.hold_on_health)
        self._status_cache: dict[str, Any] = {}
        self._refresh_law_status()

    @classmethod
    def from_config(cls, name: str, cfg, **args: Any) -> CoreNode:
        unknown = set(args) - {"dcs_bus"}
        if unknown:
            raise ConfigError(f"nodes.{name}.args: unknown key {sorted(unknown)[0]!r} (known keys: dcs_bus)")
        return cls(name, cfg, **args)

    # ------------------------------------------------------------------ conversions
    def y_norm(self) -> list[float]:
        """Measured [dn_h, dpi_t], normalised."""
        return [self.norm.to_norm("nh", self.nh.value), self.norm.to_norm("pi_t", self.pi_t.value)]

    def r_norm(self) -> list[float]:
        """Setpoints, normalised (a % change over the unit's %)."""
        return [self.sp[0] / self.unit_pct, self.sp[1] / self.unit_pct]

    def _positions_norm(self) -> list[float]:
        return [self.norm.to_norm(a, self.act[a].value) for a in ACTUATORS]

    def _set_demand_from_u(self, u: Sequence[float]) -> None:
        for a, v in zip(ACTUATORS, u):
            e = self.norm.to_eng(a, v)
            lo, hi = self.limits[a]
            self.demand[a] = lo if e < lo else (hi if e > hi else e)

    # ------------------------------------------------------------------ inputs
    def _take(self, t: float, rx: Rx) -> None:
        name = rx.name
        if name == "MON_CMD":
            self._command(t, rx)
            return
        if rx.status != "ok":
            self.counts["rx_bad"] += 1
            v = self.act.get(STATUS_MSGS.get(name, ""))
            if name == "DAQ_SPOOL":
                self.nh.bad += 1
            elif name == "DAQ_GASPATH":
                self.pi_t.bad += 1
            elif v is not None:
                v.bad += 1
            return
        s = rx.signals
        if name == "DAQ_SPOOL":
            v = self.nh
            v.valid, v.value, v.status = bool(s.get("NH_VALID", 0)), float(s.get("NH_PCT", math.nan)), int(s.get("NH_STATUS", -1))
        elif name == "DAQ_GASPATH":
            v = self.pi_t
            v.valid, v.value, v.status = bool(s.get("PI_T_VALID", 0)), float(s.get("PI_T", math.nan)), int(s.get("PI_T_STATUS", -1))
        elif name in STATUS_MSGS:
            a = STATUS_MSGS[name]
            v = self.act[a]
            v.value = float(s.get("POSITION", math.nan))
            v.status = int(s.get("HEALTH", -1))
            v.valid = True
            self.health[a] = self.health_names.get(v.status, "unknown")
        elif name == "REF":
            self.membership = int(s.get("MEMBERSHIP", 0))
            self.master_id = int(s.get("MASTER_ID", 0))
            self.ref_frames += 1
            return
        else:
            return
        v.t = t
        v.frames += 1

    def _command(self, t: float, rx: Rx) -> None:
        signals = rx.signals
        status = rx.status
        if not signals and rx.frame is not None and len(rx.frame.data) >= 4:
            # undecodable (an unknown CMD multiplexer value, a wrong length): answer from the raw
            # bytes, with the frame's own status; its MAC was never checked, so it is never "ok"
            data = bytes(rx.frame.data)
            signals = {"CMD": data[0] & 0xF, "FRESHNESS": data[3]}
        self.gate.admit(t, status, signals, mode=self.mode, sp=self.sp, apply=self._apply)

    def _apply(self, cmd) -> None:
        """Carry out an accepted command; a RigError turns the answer into bad_value."""
        if cmd.kind == "setpoint":
            self.sp = (cmd.sp_nh_dpct, cmd.sp_pi_t_dpct)
            self.counts["setpoint_changes"] += 1
            self._watch_until = -math.inf  # the operator's own step is not a transfer
        elif cmd.kind == "law":
            if cmd.law != self.ctrl.law.name:
                self.ctrl.set_law(cmd.law)
                self.counts["law_switches"] += 1
        else:
            if cmd.observer:
                self.ctrl.set_fhat(None)
            else:
                self.ctrl.set_fhat(cmd.fhat, actuator=cmd.actuator)
            self.counts["fhat_changes"] += 1
        self._refresh_law_status()

    # ------------------------------------------------------------------ the step
    def step(self, t: float, inputs: Sequence[Rx]) -> list[Tx]:
        self.counts["steps"] += 1
        for rx in inputs:
            self._take(t, rx)
        sensors_ok, why = self._sensors_ok(t)
        if self.mode == "init":
            if sensors_ok and all(self.act[a].fresh(t, self._act_s) for a in ACTUATORS):
                self._start(t)
        elif self.mode == "normal":
            if not sensors_ok:
                self.mode = "degraded_hold"
                self.degraded_since = t
                self.degraded_reason = why
                self.good_since = None
                self.counts["degraded"] += 1
            elif self.t_ctrl is None or t - self.t_ctrl >= self._period_s - 1e-9:
                # the law runs every control_period_ms of node time: a step that covers several
                # periods (one step per 10 ms basic cycle, a 2 ms law) runs that many updates on
                # the measurement it has (zero-order hold), at most MAX_UPDATES_PER_STEP
                if self.t_ctrl is None:
                    n, dt = 1, self._period_s
                else:
                    span = t - self.t_ctrl
                    n = min(MAX_UPDATES_PER_STEP, max(1, int(span / self._period_s + 1e-6)))
                    dt = span / n
                self.t_ctrl = t
                y, r = self.y_norm(), self.r_norm()
                for _ in range(n):
                    self.u = self.ctrl.update(dt, y, r)
                self._set_demand_from_u(self.u)
                self.counts["updates"] += n
                if t <= self._watch_until:
                    self._watch_step()
                self._refresh_law_status()
        elif self.mode == "degraded_hold":
            if not sensors_ok:
                self.good_since = None
                self.degraded_reason = why
            else:
                if self.good_since is None:
                    self.good_since = t
                if t - self.good_since >= self._recover_s - 1e-9:
                    self._resume(t)
        return self._frames(t)

    def _sensors_ok(self, t: float) -> tuple[bool, str]:
        for label, v in (("nh", self.nh), ("pi_t", self.pi_t)):
            if not v.fresh(t, self._sensor_s):
                return False, f"{label} missing"
            if not v.valid:
                return False, f"{label} invalid"
        if self.mode != "init":
            for a in ACTUATORS:
                if not self.act[a].fresh(t, self._act_hold_s):
                    return False, f"{a} missing"
        if self._hold_on:
            for a in ACTUATORS:
                if self.health[a] in self._hold_on and self.act[a].fresh(t, self._act_s):
                    return False, f"{a} {self.health[a]}"
        return True, ""

    def _start(self, t: float) -> None:
        """Bumpless start: the first demand is where the actuators are (a warm start also keeps
        the engine where it is: setpoints from the measurement)."""
        if any(self.health[a] in ("demand_lost_hold", "safe_position") for a in ACTUATORS):
            y = self.y_norm()
            (lo, hi), (lo2, hi2) = self.p.sp_nh_dpct_range, self.p.sp_pi_t_dpct_range
            self.sp = (min(max(y[0] * self.unit_pct, lo), hi), min(max(y[1] * self.unit_pct, lo2), hi2))
            self.counts["warm_starts"] += 1
        u0 = self._positions_norm()
        self.ctrl.reset(self.y_norm(), self.r_norm(), u0)
        self.u = list(u0)
        for a in ACTUATORS:
            self.demand[a] = self.act[a].value
        self.mode = "normal"
        self.start_t = t
        self.t_ctrl = t
        self.counts["starts"] += 1
        self._watch(t)
        self._refresh_law_status()

    def _resume(self, t: float) -> None:
        """Back from degraded_hold: the controller goes on bumplessly from the held demand, with
        the state it had when the hold began (:meth:`Controller.resume`)."""
        self.ctrl.resume(self.y_norm(), self.r_norm(), self.u)
        self.mode = "normal"
        self.t_ctrl = t
        self.good_since = None
        self.degraded_reason = ""
        self.counts["recoveries"] += 1
        self._watch(t)
        self._refresh_law_status()

    def _watch(self, t: float) -> None:
        """Watch the demand steps of the transition that starts at ``t`` (from the demand now)."""
        self._watch_until = t + self.p.restart_watch_s
        self._watch_demand = dict(self.demand)
        self.transfer_step_pct = 0.0

    def _watch_step(self) -> None:
        worst = 0.0
        for a in ACTUATORS:
            d = self.demand[a]
            step = abs(d - self._watch_demand.get(a, d)) / abs(self._design[a]) * 100.0
            worst = step if step > worst else worst
            self._watch_demand[a] = d
        if worst > self.transfer_step_pct:
            self.transfer_step_pct = worst
        if worst > self.p.max_restart_step_pct:
            self.counts["bumps"] += 1

    # ------------------------------------------------------------------ outputs
    def _refresh_law_status(self) -> None:
        c = self.ctrl
        law = c.law
        alloc = c.active_alloc
        f = alloc.fhat
        self._status_cache = {
            "LAW": self.law_codes[law.name],
            "FHAT_SRC": 1 if c.fhat_source == "observer" else 0,
            "FHAT_HELD": 1 if c.observer.held else 0,
            "INSIDE_EQ27": 1 if c.params.eta0 < 1.0 / (law.norm_B * alloc.norm_M) else 0,
            "FHAT_WF": f[0],
            "FHAT_A8": f[1],
            "FHAT_A125": f[2],
        }
        s = law.s
        self._s = (s[0], s[1])

    def _frames(self, t: float) -> list[Tx]:
        mode = self.mode_codes[self.mode]
        d = self.demand
        seq, result = self.gate.answer(t)
        st = dict(self._status_cache)
        st.update({"MODE": mode, "CMD_SEQ": seq, "CMD_RESULT": result, "REFUSALS": self.gate.refusals % 256})
        return [
            Tx("CORE_DEMAND", {"MODE": mode, "WF_DEMAND": d["wf"], "A8_DEMAND": d["a8"], "A125_DEMAND": d["a125"]}),
            Tx("CORE_STATUS", st),
            Tx("CORE_SMC", {"S_1": self._s[0], "S_2": self._s[1], "MEMBERSHIP": self.membership,
                            "SP_NH_DPCT": self.sp[0], "SP_PI_T_DPCT": self.sp[1]}),
        ]

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        c = self.ctrl
        st = self._status_cache
        return {
            "law": c.law.name,
            "allocation": c.active_alloc.name,
            "mode": self.mode,
            "degraded_reason": self.degraded_reason,
            "fhat": list(c.fhat),
            "fhat_source": c.fhat_source,
            "fhat_held": bool(st["FHAT_HELD"]),
            "inside_eq27": bool(st["INSIDE_EQ27"]),
            "setpoints": {"nh_dpct": self.sp[0], "pi_t_dpct": self.sp[1]},
            "refusals": self.gate.refusals,
            "commands": self.gate.status(),
            "s": list(self._s),
            "u": list(self.u),
            "demand": dict(self.demand),
            "measured": {"nh_pct": _finite(self.nh.value), "nh_valid": self.nh.valid,
                         "pi_t": _finite(self.pi_t.value), "pi_t_valid": self.pi_t.valid},
            "actuators": {a: {"position": _finite(self.act[a].value), "health": self.health[a]} for a in ACTUATORS},
            "membership": self.membership,
            "master_id": self.master_id,
            "transfer_step_pct": self.transfer_step_pct,
            **self.counts,
        }
