"""The plant node (myRIO role): engine model, actuator hydraulics, sensor emulation, fault insertion.

A pure ``step(t, inputs) -> outputs`` node on the harness bus. Per call it

1. advances the model in fixed steps ``h = 1 / step_rate_hz`` up to ``t`` (at most
   ``max_catchup_steps`` per call; the rest are lost and counted), each step: faults updated,
   actuators driven by the latest drive currents, engine (exact ZOH) fed with what it sees of the
   actuator positions, sensor lags following. The node may be called at a fraction of the
   model rate (config/rig.toml: 1 kHz model, 500 Hz calls, one per I/O period): a drive current
   received between two calls then applies from the first model step at or after its
   timestamp, as it would at one call per step;
2. takes the other frames received since the last call: test commands (TEST_CMD); a frame
   with ``Rx.status != "ok"`` is refused and counted;
3. every ``io_period_ms`` samples the sensors and returns HS_LVDT_WF/A8/A125, HS_SPEED and
   HS_PRESS (raw counts; COUNTER is left to the runtime), every ``status_period_ms``
   PLANT_STATUS.

What the engine sees of an actuator: ``design + f (x_eng - design) + drift``, with ``f`` the
effectiveness of a ``loe`` fault (the paper's B F u) and ``drift`` a linkage drift. The LVDT
measures the piston itself.

PLANT_STATUS: ``ACTIVE_FAULTS`` counts the live faults (started and not expired; an intermittent
fault counts during its off bursts too, a fault with a later start does not), ``FAULT_MASK`` has
bit ``code`` set for each of their types (:mod:`rig.faults` codes), ``OVERRUNS`` (modulo 256) and
``TET_MAX_US`` (clipped to 2550) come from the runtime through the node's ``rt_metrics`` hook.

Faults are inserted by TEST_CMD frames (a receiver of the ``plant`` owner: node and bus faults are
ignored, bad commands refused and counted per reason) or by :meth:`PlantNode.inject` (scenario
files, lockstep runs), with the same names, units and checks.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any
from collections.abc import Mapping, Sequence

import numpy as np

from nodes.calibration import HarnessCalibration, calibration
from nodes.plant.actuators import PistonOverride, ServoActuator
from nodes.plant.engine import EngineModel, build_engine, engine_fault, engine_fault_rows, engine_info
from nodes.plant.insertion import FaultTable, PlantFault
from nodes.plant.params import ACTUATORS, DRIVE_MESSAGES, LVDT_MESSAGES, STATUS_MESSAGE, PlantParams
from nodes.plant.sensors import LvdtChannel, SensorChannel, SensorEffects
from rig.config import RigConfig
from rig.errors import ConfigError
from rig.faults import (
    CATALOGUE,
    FaultCatalogue,
    FaultRejected,
    FaultRequest,
    TestCmdDecoder,
    catalogue_for_config,
)
from rig.node import Node, Rx, Tx

_DRIVE_NAMES = frozenset(DRIVE_MESSAGES.values())

#: Sensor target name -> channel name.
SENSOR_TARGETS = {"nh": "nh", "tc": "tc", "p_hi": "p_hi", "p_lo": "p_lo",
                  "lvdt_wf": "wf", "lvdt_a8": "a8", "lvdt_a125": "a125"}
#: Order of the base noise draws of one sample (fixed, so a run is reproducible per seed).
NOISE_ORDER = ("nh", "tc", "p_hi", "p_lo", "wf", "a8", "a125")
#: (channel, fault target) of each sensor channel, in NOISE_ORDER
_SAMPLE_TARGETS = tuple((n, n if n in ("nh", "tc", "p_hi", "p_lo") else f"lvdt_{n}") for n in NOISE_ORDER)
_PISTON_PRECEDENCE = ("lock", "stuck", "hardover")


class PlantNode(Node):
    """The plant as a step node (see the module docstring).

    Parameters
    ----------
    name : str
    params : PlantParams, optional
        Default: the built-in defaults (those of config/rig.toml).
    seed : int, optional
        Overrides ``params.seed``.
    noise : bool, optional
        Overrides ``params.noise``.
    catalogue : FaultCatalogue, optional
    """

    subscriptions: Mapping[str, Sequence[str]] = {
        "harness": ["HS_DRIVE_WF", "HS_DRIVE_A8", "HS_DRIVE_A125", "TEST_CMD"]
    }

    def __init__(
        self,
        name: str = "plant",
        params: PlantParams | None = None,
        *,
        seed: int | None = None,
        noise: bool | None = None,
        catalogue: FaultCatalogue = CATALOGUE,
    ):
        self.name = name
        self.params = p = params or PlantParams()
        self.seed = p.seed if seed is None else int(seed)
        self.noise = p.noise if noise is None else bool(noise)
        self.catalogue = catalogue
        self.bus = p.harness_bus
        self.subscriptions = {p.harness_bus: ["HS_DRIVE_WF", "HS_DRIVE_A8", "HS_DRIVE_A125", "TEST_CMD"]}
        self.cal: HarnessCalibration = calibration(p)
        self.h = p.step_s
        self.n_io = p.steps_per(p.io_period_ms)
        self.n_status = p.steps_per(p.status_period_ms)
        #: The runtime's figures (its ``rt_metrics`` hook): step overruns and the largest step
        #: execution time (us) of the last second.
        self.runtime_figures: dict[str, float] = {"overruns": 0, "tet_max_us": 0}
        self.engine: EngineModel = build_engine(p.engine, p.step_s)
        self.actuators = {a: ServoActuator(a, p.actuators[a]) for a in ACTUATORS}
        s = p.sensors
        self.channels: dict[str, SensorChannel] = {
            "nh": SensorChannel("nh", self.cal.nh, s.nh.noise_hz, s.nh.tau_ms * 1e-3),
            "tc": SensorChannel("tc", self.cal.tc, s.tc.noise_mv, s.tc.tau_ms * 1e-3),
            "p_hi": SensorChannel("p_hi", self.cal.p_hi, s.p_hi.noise_mv, s.p_hi.tau_ms * 1e-3),
            "p_lo": SensorChannel("p_lo", self.cal.p_lo, s.p_lo.noise_mv, s.p_lo.tau_ms * 1e-3),
        }
        for a in ACTUATORS:
            ap = p.actuators[a]
            self.channels[a] = LvdtChannel(f"lvdt_{a}", self.cal.lvdt[a], ap.lvdt_noise_v, ap.lvdt_tau_ms * 1e-3)
        self._n_normals = sum(self.channels[c].n_noise for c in NOISE_ORDER)
        self.faults = FaultTable(self.seed)
        self.decoder = TestCmdDecoder(catalogue, p.param_timeout_ms * 1e-3, owners=("plant",))
        self.reset()

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_config(cls, name: str, cfg: RigConfig, **args: Any) -> PlantNode:
        """From ``[plant]``; ``args`` (``[nodes.NAME].args``) may give ``seed`` and ``noise``."""
        unknown = sorted(set(args) - {"seed", "noise"})
        if unknown:
            raise ConfigError(f"nodes.{name}.args: unknown key {unknown[0]!r} (known keys: noise, seed)")
        plant = getattr(cfg, "plant", None)
        if plant is None:
            raise ConfigError("plant: expected a [plant] section (registered by the profile, nodes.profile)")
        plant = replace(plant, engine=plant.engine.resolved(cfg.path))  # an FMU's path is relative to the file
        return cls(name, plant, seed=args.get("seed"), noise=args.get("noise"), catalogue=catalogue_for_config(cfg))

    def reseed(self, seed: int) -> None:
        """New seed for the noise and the bursts of faults inserted from now on (lockstep runs)."""
        self.seed = int(seed)
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0]))
        self.faults.seed = self.seed

    def reset(self) -> None:
        """Back to the design point, no faults, no drive, time unset."""
        self.engine.reset()
        for act in self.actuators.values():
            act.reset()
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0]))
        self.faults = FaultTable(self.seed)
        self.decoder.reset()
        self._t0: float | None = None
        self.t: float | None = None
        self.k = 0
        self.lost_steps = 0
        self.drive_ma = {a: 0.0 for a in ACTUATORS}
        self.drive_t: dict[str, float | None] = {a: None for a in ACTUATORS}
        self.drive_stale = {a: True for a in ACTUATORS}
        self.drive_stale_events = {a: 0 for a in ACTUATORS}
        self.rx_refused: dict[str, int] = {}
        self.rx_ignored = 0
        self.test_cmd = {"accepted": 0, "refused": 0, "ignored": 0, "params": 0, "cleared": 0}
        self.refused_by_reason: dict[str, int] = {}
        self.last_refusal = ""
        self.last_frames: dict[str, dict[str, int]] = {}
        self.u_seen = [0.0, 0.0, 0.0]
        self.seen_eng = {a: self.params.engine.design(a) for a in ACTUATORS}
        self._track_sensors(0.0, reset=True)

    # ----------------------------------------------------------------- the step
    def step(self, t: float, inputs: Sequence[Rx]) -> list[Tx]:
        first = self._t0 is None
        if first:
            self._t0 = t
            k_new = 0
        else:
            k_new = int(round((t - self._t0) / self.h))
        k_old = self.k
        n = k_new - k_old
        if n > self.params.max_catchup_steps:
            self.lost_steps += n - self.params.max_catchup_steps
            n = self.params.max_catchup_steps
        # drive currents apply from the first model step at or after their receive time; the
        # rest of the inputs (test commands) are taken at the call's time, after the steps
        pending = [rx for rx in inputs if rx.name in _DRIVE_NAMES] if n > 1 else ()
        others = [rx for rx in inputs if rx.name not in _DRIVE_NAMES] if pending else inputs
        i = 0
        for j in range(max(n, 0)):
            tk = self._t0 + (k_old + j) * self.h
            while i < len(pending) and not pending[i].t > tk:
                self._take(max(pending[i].t, self.t if self.t is not None else tk), pending[i])
                i += 1
            self._model_step(tk)
        if k_new > k_old:
            self.k = k_new
        self.t = t
        for rx in pending[i:]:
            self._take(t, rx)
        for rx in others:
            self._take(t, rx)
        self._update_faults(t)
        out: list[Tx] = []
        if first or k_new // self.n_io > k_old // self.n_io:
            out.extend(self._sample(t))
        if first or k_new // self.n_status > k_old // self.n_status:
            out.append(self._status_frame())
        return out

    def _model_step(self, tk: float) -> None:
        h = self.h
        self._update_faults(tk)
        design = self.params.engine.design
        f_unit = self.params.engine.unit_fraction
        u = self.u_seen
        for i, a in enumerate(ACTUATORS):
            act = self.actuators[a]
            scale = self.cal.actuator[a]
            eng = scale.eng(act.x_mm)
            f, drift = 1.0, 0.0
            override = None
            for flt in (self.faults.effective_on(a) if self.faults.faults else ()):
                nm = flt.name
                if nm == "loe":
                    f *= flt.value
                elif nm == "drift":
                    drift += flt.value * (tk - flt.start_s)
                elif override is None or _PISTON_PRECEDENCE.index(nm) < _PISTON_PRECEDENCE.index(override.mode):
                    override = self._override(flt, scale)
            d = design(a)
            seen = d + f * (eng - d) + drift
            self.seen_eng[a] = seen
            u[i] = (seen - d) / (f_unit * d)
            act.step(h, self._drive_now(a, tk), override)
        self.engine.step(h, u)
        self._track_sensors(h)

    def _override(self, flt: PlantFault, scale) -> PistonOverride:
        if flt.name == "lock":
            return PistonOverride("lock", target_mm=flt.captured if flt.captured is not None else 0.0)
        if flt.name == "hardover":
            return PistonOverride("hardover", direction=flt.value if flt.value is not None else 1.0)
        return PistonOverride("stuck", target_mm=scale.mm(flt.value))

    def _drive_now(self, a: str, tk: float) -> float:
        t_rx = self.drive_t[a]
        stale = t_rx is None or tk - t_rx > self.params.drive_timeout_ms * 1e-3
        if stale and not self.drive_stale[a]:
            self.drive_stale_events[a] += 1
        self.drive_stale[a] = stale
        return 0.0 if stale else self.drive_ma[a]

    def _track_sensors(self, h: float, reset: bool = False) -> None:
        y = self.engine.outputs()
        true = {"nh": y["nh_pct"], "tc": y["t_gas_k"], "p_hi": y["p_in_kpa"], "p_lo": y["p_out_kpa"]}
        for a in ACTUATORS:
            true[a] = self.actuators[a].x_mm
        for name, v in true.items():
            ch = self.channels[name]
            if reset:
                ch.reset(v)
            else:
                ch.track(h, v)

    def _update_faults(self, t: float) -> None:
        for f in self.faults.update(t):
            if f.name == "lock" and f.req.target.kind == "actuator":
                f.captured = self.actuators[f.target].x_mm
            elif f.name == "stuck" and f.req.target.kind != "actuator" and f.value is None:
                f.captured = self.channels[SENSOR_TARGETS[f.target]].y

    # ----------------------------------------------------------------- inputs
    def _take(self, t: float, rx: Rx) -> None:
        name = rx.name
        if name == "TEST_CMD":
            self._test_cmd(t, rx)
            return
        for a, msg in DRIVE_MESSAGES.items():
            if msg == name:
                raw = rx.signals.get("DRIVE_RAW") if rx.status == "ok" else None
                if raw is None or not isinstance(raw, (int, float)) or not math.isfinite(raw):
                    self.rx_refused[name] = self.rx_refused.get(name, 0) + 1
                    return
                self.drive_ma[a] = float(self.cal.drive[a].to_eng(int(raw)))
                self.drive_t[a] = t
                return
        self.rx_ignored += 1

    def _refuse(self, reason: str, message: str) -> None:
        self.test_cmd["refused"] += 1
        self.refused_by_reason[reason] = self.refused_by_reason.get(reason, 0) + 1
        self.last_refusal = message

    def _test_cmd(self, t: float, rx: Rx) -> None:
        res = self.decoder.feed(t, rx.signals, rx.status)
        if not res.ok:
            self._refuse(res.reason, res.message)
            return
        if res.op == "param":
            self.test_cmd["params"] += 1
            return
        if res.op == "clear_all":
            self.test_cmd["cleared"] += self.faults.remove_all()
            self.test_cmd["accepted"] += 1
            return
        if res.foreign or res.owner != "plant":
            self.test_cmd["ignored"] += 1
            return
        if res.op == "clear":
            self.test_cmd["cleared"] += self.faults.remove(res.fault.code, res.target.code)
            self.test_cmd["accepted"] += 1
            return
        try:
            self._insert(res.request, t)
        except FaultRejected as exc:
            self._refuse(exc.reason, exc.message)
            return
        self.test_cmd["accepted"] += 1

    def _check_applicable(self, req: FaultRequest) -> None:
        spec, tgt = req.fault, req.target
        if spec.owner != "plant":
            raise FaultRejected("not_applicable", f"{spec.name} on {tgt.name}: applied by the {spec.owner}, not the plant")
        if tgt.kind == "actuator" and spec.name == "stuck":
            sc = self.cal.actuator[tgt.name]
            if not sc.eng_min - 1e-12 <= req.value <= sc.eng_max + 1e-12:
                raise FaultRejected(
                    "not_applicable",
                    f"stuck on {tgt.name}: expected a position between the stops {sc.eng_min:.6g} .. "
                    f"{sc.eng_max:.6g} {tgt.unit}, got {req.value:.6g}",
                )
        if spec.name == "intermittent" and req.value2 is not None and req.value is not None and req.value2 > req.value:
            raise FaultRejected(
                "out_of_range",
                f"intermittent on {tgt.name}: expected shortest burst (value2) <= longest (value) = {req.value:g} ms, got {req.value2:g}",
            )
        if tgt.kind in ("sensor", "lvdt") and tgt.name not in SENSOR_TARGETS:
            raise FaultRejected("not_applicable", f"{spec.name} on {tgt.name}: the plant has no such sensor")

    def _insert(self, req: FaultRequest, start_s: float | None) -> PlantFault:
        self._check_applicable(req)
        f = self.faults.insert(req, req.start_s if req.start_s is not None else start_s)
        if self.t is not None:
            self._update_faults(self.t)
        return f

    # ----------------------------------------------------------------- outputs
    def _effects(self, target: str, t: float) -> SensorEffects | None:
        faults = self.faults.effective_on(target) if self.faults.faults else None
        if not faults:
            return None
        fx = SensorEffects()
        for f in faults:
            nm = f.name
            if nm == "bias":
                fx.offset += f.value
            elif nm == "drift":
                fx.offset += f.value * (t - f.start_s)
            elif nm == "stuck":
                fx.stuck = f.value if f.value is not None else f.captured
            elif nm == "noise":
                fx.extra += f.value * float(f.rng.standard_normal())
            elif nm == "open":
                fx.open = True
            elif nm == "short":
                fx.short = True
            elif nm == "intermittent":
                fx.open = fx.open or f.burst_open
            elif nm == "open_sec_a":
                fx.open_a = True
            elif nm == "open_sec_b":
                fx.open_b = True
        return fx

    def _sample(self, t: float) -> list[Tx]:
        normals = self.rng.standard_normal(self._n_normals).tolist() if self.noise else [0.0] * self._n_normals
        raw: dict[str, Any] = {}
        i = 0
        faulty = bool(self.faults.faults)
        for name, target in _SAMPLE_TARGETS:
            ch = self.channels[name]
            raw[name] = ch.sample(self._effects(target, t) if faulty else None, normals[i:i + ch.n_noise])
            i += ch.n_noise
        frames = {
            LVDT_MESSAGES[a]: {"VA_RAW": raw[a][0], "VB_RAW": raw[a][1]} for a in ACTUATORS
        }
        frames["HS_SPEED"] = {"NH_FREQ_RAW": raw["nh"], "TC_RAW": raw["tc"]}
        frames["HS_PRESS"] = {"P_HI_RAW": raw["p_hi"], "P_LO_RAW": raw["p_lo"]}
        self.last_frames.update(frames)
        return [Tx(name, sig, self.bus) for name, sig in frames.items()]

    def _status_frame(self) -> Tx:
        live = self.faults.live()
        rt = self.runtime_figures
        failed = int(engine_fault(self.engine) is not None)  # FAULT_MASK bit 0: the engine model failed
        sig = {
            "ACTIVE_FAULTS": min(len(live) + failed, 255),
            "FAULT_MASK": self.faults.mask() | failed,
            "OVERRUNS": int(rt.get("overruns", 0)) % 256,
            "TET_MAX_US": min(max(float(rt.get("tet_max_us", 0.0)), 0.0), 2550.0),
        }
        self.last_frames[STATUS_MESSAGE] = sig
        return Tx(STATUS_MESSAGE, sig, self.bus)

    # ----------------------------------------------------------------- Python API
    def inject(
        self,
        fault: str | int,
        target: str | int,
        value: float | None = None,
        value2: float | None = None,
        *,
        start_s: float | None = None,
        duration_s: float = 0.0,
        on_ms: float | None = None,
        off_ms: float | None = None,
    ) -> int:
        """Insert a fault (scenario files, lockstep runs); returns its id.

        Same names, units and checks as a TEST_CMD; raises :class:`rig.faults.FaultRejected`.
        ``start_s`` defaults to now (the time of the last step, or the first step's time);
        ``duration_s`` 0 means until cleared.

        Examples
        --------
        >>> plant = PlantNode(noise=False)
        >>> _ = plant.step(0.0, [])
        >>> plant.inject("lock", "a8")
        1
        >>> plant.status()["faults"][0]["fault"]
        'lock'
        """
        req = self.catalogue.request(
            fault, target, value, value2,
            duration_ms=duration_s * 1e3, on_ms=on_ms, off_ms=off_ms, start_s=start_s,
        )
        return self._insert(req, self.t).serial

    def clear(self, fault: str | int, target: str | int) -> int:
        """Remove a fault from a target; returns how many were removed (0 or 1)."""
        spec, tgt = self.catalogue.resolve(fault, target)
        n = self.faults.remove(spec.code, tgt.code)
        return n

    def clear_all(self) -> int:
        """Remove every fault; returns how many."""
        return self.faults.remove_all()

    def active_faults(self) -> list[dict[str, Any]]:
        """Inserted faults (pending, live or intermittently off) as dictionaries."""
        return [f.as_dict() for f in self.faults.faults]

    # ----------------------------------------------------------------- status
    @property
    def x_norm(self) -> np.ndarray:
        """Engine state, normalised [dn_h, dpi_t]."""
        return self.engine.x

    def engineering(self) -> dict[str, float]:
        """True engineering values: engine outputs and actuator positions (kg/s, m2)."""
        y = dict(self.engine.outputs())
        for a in ACTUATORS:
            y[f"{a}_{self.cal.actuator[a].unit.replace('/', '_')}"] = self.cal.actuator[a].eng(self.actuators[a].x_mm)
        return y

    def rt_metrics(self, metrics: Mapping[str, float]) -> None:
        """The runtime's hook (:meth:`rig.node.Node.rt_metrics`): kept for PLANT_STATUS and status."""
        self.runtime_figures = dict(metrics)

    def status(self) -> dict[str, Any]:
        live = self.faults.live()
        acts = {}
        for a in ACTUATORS:
            st = self.actuators[a].status()
            st["position"] = self.cal.actuator[a].eng(st["pos_mm"])
            st["seen"] = self.seen_eng[a]
            st["drive_state"] = "stale" if self.drive_stale[a] else "ok"
            st["drive_stale_events"] = self.drive_stale_events[a]
            acts[a] = st
        return {
            "t_s": self.t,
            "steps": self.k,
            "lost_steps": self.lost_steps,
            "x_norm": {"nh": float(self.engine.x[0]), "pi_t": float(self.engine.x[1])},
            "u_norm_seen": {a: float(self.u_seen[i]) for i, a in enumerate(ACTUATORS)},
            "engine": self.engine.outputs(),
            "actuators": acts,
            "raw": {k: dict(v) for k, v in self.last_frames.items()},
            "faults": self.active_faults() + engine_fault_rows(self.engine, self._t0),
            "active_faults": len(live) + (engine_fault(self.engine) is not None),
            "fault_mask": self.faults.mask() | (engine_fault(self.engine) is not None),
            "engine_model": engine_info(self.engine),
            "faults_expired": self.faults.expired,
            "refused_test_cmds": self.test_cmd["refused"],
            "test_cmd": dict(self.test_cmd),
            "refused_by_reason": dict(self.refused_by_reason),
            "last_refusal": self.last_refusal,
            "stale_params": self.decoder.stale_params,
            "rx_refused": dict(self.rx_refused),
            "rx_ignored": self.rx_ignored,
            "noise": self.noise,
            "seed": self.seed,
            "rt": dict(self.runtime_figures),
        }
