"""Actuator nodes against the real plant actuator model, wired by hand through the DBC codecs.

The plant (nodes/plant, noise on) sends HS_LVDT_* counts made by the shared calibration; the node
decodes them through the same calibration, closes its servo loop and drives HS_DRIVE_*, which
the plant turns back into torque-motor current. CORE_DEMAND frames are encoded with E2E counter
and CRC and checked by the receive tracker, as the runtime does. Time is fed in: plant at 1 kHz,
node at 500 Hz, every frame delivered 1 ms after it was sent.
"""

from __future__ import annotations

from pathlib import Path

import cantools
import pytest

from nodes.actuator import ACTUATORS, HEALTH_CODES, ActuatorNode, ActuatorParams
from nodes.calibration import HarnessCalibration
from nodes.plant.node import PlantNode
from rig.config import load_config
from rig.dbc import Codec, RxTracker
from rig.errors import ConfigError
from rig.node import Rx

ROOT = Path(__file__).resolve().parents[2]
CFG = load_config(ROOT / "config" / "rig.toml")
CAL = HarnessCalibration.from_config(CFG)
P: ActuatorParams = CFG.actuators
HEALTH = {v: k for k, v in HEALTH_CODES.items()}
DESIGN = {a: CFG.plant.engine.design(a) for a in ACTUATORS}


class Rig:
    """Plant + one actuator node + a demand source, frames through the real codecs."""

    def __init__(self, actuator: str = "a8", seed: int = 1):
        self.a = actuator
        self.plant = PlantNode("plant", CFG.plant, seed=seed)
        self.node = ActuatorNode(f"act_{actuator}", CFG, actuator=actuator)
        self.harness = Codec(ROOT / "dbc" / "harness.dbc", "harness")
        self.dcs = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
        self.rx_h = RxTracker(self.harness, [f"HS_LVDT_{actuator.upper()}", f"HS_DRIVE_{actuator.upper()}"])
        self.rx_d = RxTracker(self.dcs, ["CORE_DEMAND"])
        self.pending: list[tuple[str, object]] = []
        self.inbox: list[Rx] = []
        self.plant_in: list[Rx] = []
        self.k = 0
        self.demand: float | None = None  #: engineering demand sent every 10 ms while not None
        self.mode = 1  # CORE_DEMAND.MODE normal
        self.corrupt = False
        self.log: list[dict] = []
        self.sc = CAL.actuator[actuator]

    @property
    def t(self) -> float:
        return self.k * 1e-3

    def _deliver(self) -> None:
        for bus, msg in self.pending:
            tr = self.rx_h if bus == "harness" else self.rx_d
            d = tr.update(msg.timestamp, msg)
            rx = Rx(msg.timestamp, bus, d.name, d.signals, d.status, msg)
            (self.plant_in if d.name.startswith("HS_DRIVE") else self.inbox).append(rx)
        self.pending = []

    def tick(self) -> None:
        t = self.t
        self._deliver()
        for tx in self.plant.step(t, self.plant_in):
            if tx.name == f"HS_LVDT_{self.a.upper()}":
                self.pending.append(("harness", self.harness.encode(tx.name, tx.signals, timestamp=t)))
        self.plant_in = []
        if self.k % 10 == 0 and self.demand is not None:
            sig = {"MODE": self.mode, "WF_DEMAND": DESIGN["wf"], "A8_DEMAND": DESIGN["a8"], "A125_DEMAND": DESIGN["a125"]}
            sig[f"{self.a.upper()}_DEMAND"] = self.demand
            msg = self.dcs.encode("CORE_DEMAND", sig, timestamp=t)
            if self.corrupt:
                data = bytearray(msg.data)
                data[3] ^= 0x01
                msg.data = data
            self.pending.append(("dcs", msg))
        if self.k % 2 == 0:
            out = self.node.step(t, self.inbox)
            self.inbox = []
            names = [o.name for o in out]
            assert names == [f"HS_DRIVE_{self.a.upper()}", f"ACT_{self.a.upper()}_STATUS"]
            self.pending.append(("harness", self.harness.encode(out[0].name, out[0].signals, timestamp=t)))
            self.dcs.encode(out[1].name, out[1].signals)  # the status frame encodes
            st = dict(out[1].signals)
            st["t"] = t
            st["DRIVE_RAW"] = out[0].signals["DRIVE_RAW"]
            st["health"] = HEALTH[st["HEALTH"]]
            self.log.append(st)
        self.k += 1

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds * 1000))):
            self.tick()

    def true_pos(self) -> float:
        return self.sc.eng(self.plant.actuators[self.a].x_mm)

    def first(self, health: str, after: float = 0.0) -> float | None:
        for s in self.log:
            if s["t"] >= after and s["health"] == health:
                return s["t"]
        return None


def mm(a: str, eng: float) -> float:
    return CAL.actuator[a].mm(eng)


# ------------------------------------------------------------------------------ tables, config
def test_health_codes_are_the_dbc_val_tables():
    db = cantools.database.load_file(str(ROOT / "dbc" / "dcs.dbc"))
    for a in ACTUATORS:
        sig = db.get_message_by_name(f"ACT_{a.upper()}_STATUS").get_signal_by_name("HEALTH")
        assert {str(v): k for k, v in sig.choices.items()} == HEALTH_CODES


def test_bad_args_are_config_errors():
    with pytest.raises(ConfigError, match="actuator"):
        ActuatorNode.from_config("act_x", CFG, actuator="a9")
    with pytest.raises(ConfigError, match="unknown key"):
        ActuatorNode.from_config("act_x", CFG, actuator="a8", gain=2)


def test_safe_position_outside_the_stops_is_refused():
    import tomllib

    raw = tomllib.loads((ROOT / "config" / "rig.toml").read_text())
    raw["actuators"]["a8"]["safe_position_mm"] = 80.0
    with pytest.raises(ConfigError, match=r"actuators\.a8\.safe_position_mm: expected a position between the stops"):
        load_config(ROOT / "config" / "rig.toml", data=raw)
    raw["actuators"]["a8"]["safe_position_mm"] = 0.0
    raw["actuators"]["safe_timeout_ms"] = 10.0
    with pytest.raises(ConfigError, match="safe_timeout_ms: expected more than hold_timeout_ms"):
        load_config(ROOT / "config" / "rig.toml", data=raw)


# ------------------------------------------------------------------------------ servo
@pytest.mark.parametrize("a", ACTUATORS)
def test_servo_tracks_steps_against_the_plant(a):
    r = Rig(a)
    r.demand = DESIGN[a]
    r.run(0.6)
    assert r.node.health == "ok"
    sc = CAL.actuator[a]
    res = CAL.lvdt[a].resolution()
    for target_mm in (8.0, -6.0):
        r.demand = sc.eng(target_mm)
        t0 = r.t
        r.run(0.8)
        # settled: true piston within 0.1 mm (plus LVDT resolution) of the demand
        assert abs(r.plant.actuators[a].x_mm - target_mm) < 0.1 + res
        # the reported position is the LVDT's view of the piston
        last = r.log[-1]
        assert abs(mm(a, last["POSITION"]) - target_mm) < 0.15
        assert last["DEMAND"] == pytest.approx(r.demand, abs=1e-12)
        # reached 90 % of a step no slower than the rate limit plus 150 ms of loop lag
        travel = abs(target_mm - (8.0 if target_mm < 0 else 0.0))
        t90 = next(s["t"] for s in r.log if s["t"] >= t0 and abs(mm(a, s["POSITION"]) - target_mm) < 0.1 * travel)
        assert t90 - t0 < travel / CFG.plant.actuators[a].rate_limit_mm_s + 0.15
    assert all(s["health"] == "ok" for s in r.log if s["t"] > 0.2), "no false alarms on healthy steps"


def test_current_limit_and_drive_raw_round_trip():
    r = Rig("wf")
    r.demand = DESIGN["wf"]
    r.run(0.2)
    r.demand = CAL.actuator["wf"].eng(20.0)  # a large step saturates the drive
    r.run(0.3)
    lim = P.wf.current_limit_ma
    assert max(abs(s["DRIVE_MA"]) for s in r.log) <= lim + 1e-9
    assert any(abs(s["DRIVE_MA"]) >= lim - 1e-9 for s in r.log)
    dac = CAL.drive["wf"]
    for s in r.log:
        assert abs(dac.to_eng(s["DRIVE_RAW"]) - s["DRIVE_MA"]) <= dac.resolution() + 1e-12
    # the plant saw the same current (the last frame is still on its way)
    assert abs(r.plant.actuators["wf"].drive_ma - r.log[-2]["DRIVE_MA"]) <= dac.resolution() + 1e-9


def test_integrator_learns_the_null_bias():
    r = Rig("a8")
    r.demand = CAL.actuator["a8"].eng(5.0)
    r.run(2.5)
    assert r.node.integ_ma == pytest.approx(CFG.plant.actuators["a8"].null_bias_ma, abs=0.05)


# ------------------------------------------------------------------------------ demand acceptance
def test_demand_failing_e2e_is_not_followed():
    r = Rig("a8")
    r.demand = DESIGN["a8"]
    r.run(0.3)
    r.corrupt = True
    r.demand = CAL.actuator["a8"].eng(10.0)
    r.run(0.03)
    assert r.node.counts["demands_refused"] >= 2
    assert mm("a8", r.log[-1]["DEMAND"]) == pytest.approx(0.0, abs=0.01)
    r.corrupt = False
    r.run(0.6)
    assert abs(r.plant.actuators["a8"].x_mm - 10.0) < 0.15


def test_core_in_init_is_not_followed_and_start_holds_the_found_position():
    r = Rig("a125")
    r.demand = CAL.actuator["a125"].eng(4.0)
    r.run(0.6)
    # the node restarts (as the supervisor restarts its process) while the core is in init
    r.node = ActuatorNode("act_a125", CFG, actuator="a125")
    r.mode = 0
    r.demand = DESIGN["a125"]
    r.run(0.4)
    assert r.node.health == "init" and r.node.mode == "init"
    assert r.node.counts["demands_init"] >= 30
    assert abs(r.plant.actuators["a125"].x_mm - 4.0) < 0.1  # held where it was found
    r.mode = 1
    r.run(0.05)
    assert r.node.mode == "normal" and r.node.health in ("ok", "tracking_error")


# ------------------------------------------------------------------------------ monitors
def test_lock_in_place_detected_within_the_configured_time():
    r = Rig("a8")
    r.demand = DESIGN["a8"]
    r.run(0.5)
    r.plant.inject("lock", "a8")
    r.run(0.2)
    assert r.node.health == "ok"  # latent: nothing asked it to move
    t_dem = r.t
    r.demand = CAL.actuator["a8"].eng(10.0)
    r.run(0.5)
    t_det = r.first("lock_in_place", t_dem)
    assert t_det is not None
    # the error passes lock_err_mm within one demand period; detection lock_confirm_ms later
    assert t_det - t_dem <= (P.lock_confirm_ms + P.monitor_window_ms + 20.0) * 1e-3
    assert t_det - t_dem >= P.lock_confirm_ms * 1e-3 - 1e-9
    assert r.node.lock.count == 1
    # cleared: the piston moves to the demand and the condition clears after clear_ms
    r.plant.clear("lock", "a8")
    r.run(0.4 + P.clear_ms * 1e-3)
    assert r.node.health == "ok"


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_hard_over_detected_within_the_configured_time(direction):
    r = Rig("wf")
    r.demand = DESIGN["wf"]
    r.run(0.5)
    t0 = r.t
    r.plant.inject("hardover", "wf", direction)
    r.run(0.6)
    t_det = r.first("hard_over", t0)
    assert t_det is not None
    # the runaway passes hardover_err_mm within ~40 ms (spool lag + rate limit); confirmation after
    assert t_det - t0 <= (P.hardover_confirm_ms + P.monitor_window_ms + 60.0) * 1e-3
    stop = CFG.plant.actuators["wf"].max_mm if direction > 0 else CFG.plant.actuators["wf"].min_mm
    assert r.plant.actuators["wf"].x_mm == pytest.approx(stop)
    # at the stop it stays a hard-over, never a lock
    assert all(s["health"] == "hard_over" for s in r.log if s["t"] >= t_det)
    assert r.first("lock_in_place", t0) is None


def test_tracking_error_on_a_slow_actuator():
    """A weak actuator (its supply limits the piston to 5 mm/s) follows a step too slowly: a
    tracking error, neither a lock (it moves) nor a hard-over (towards the demand)."""
    import dataclasses

    acts = CFG.plant.actuators
    weak = dataclasses.replace(CFG.plant, actuators=dataclasses.replace(
        acts, a125=dataclasses.replace(acts.a125, rate_limit_mm_s=5.0)))
    r = Rig("a125")
    r.plant = PlantNode("plant", weak, seed=1)
    r.demand = DESIGN["a125"]
    r.run(0.5)
    t0 = r.t
    r.demand = CAL.actuator["a125"].eng(8.0)
    r.run(1.0)
    t_det = r.first("tracking_error", t0)
    assert t_det is not None
    # |error| > track_tol_mm from the first demand frame on; confirmed track_confirm_ms later
    assert P.track_confirm_ms * 1e-3 <= t_det - t0 <= (P.track_confirm_ms + 15.0) * 1e-3
    assert r.node.lock.count == 0 and r.node.hardover.count == 0
    r.run(1.0 + P.clear_ms * 1e-3)  # it arrives; the condition clears
    assert r.node.health == "ok"


# ------------------------------------------------------------------------------ LVDT fault
@pytest.mark.parametrize("fault", ["open_sec_a", "open_sec_b", "open", "short"])
def test_lvdt_fault(fault):
    r = Rig("a8")
    r.demand = CAL.actuator["a8"].eng(3.0)
    r.run(1.0)
    x0 = r.plant.actuators["a8"].x_mm
    t0 = r.t
    r.plant.inject(fault, "lvdt_a8")
    r.run(0.3)
    t_det = r.first("lvdt_fault", t0)
    assert t_det is not None and t_det - t0 <= (P.lvdt_confirm_ms + 4.0) * 1e-3
    # the loop is open: the node drives the learned null bias, the piston stays about where it was
    assert abs(r.node.drive_ma - r.node.integ_ma) < 1e-12
    assert abs(r.plant.actuators["a8"].x_mm - x0) < 1.0
    assert r.node.status()["lvdt"] != "ok"
    r.plant.clear(fault, "lvdt_a8")
    r.run(0.1)
    assert r.node.health != "lvdt_fault"


# ------------------------------------------------------------------------------ fail-safe
def test_demand_loss_holds_then_goes_to_the_safe_position_then_resumes():
    a = "wf"
    r = Rig(a)
    sc = CAL.actuator[a]
    r.demand = sc.eng(6.0)
    r.run(1.0)
    t_stop = r.t
    last = r.demand
    r.demand = None  # the core falls silent
    r.run((P.hold_timeout_ms + 20.0) * 1e-3)
    t_hold = r.first("demand_lost_hold", t_stop)
    assert t_hold is not None
    assert P.hold_timeout_ms * 1e-3 - 0.011 <= t_hold - t_stop <= (P.hold_timeout_ms + 4.0) * 1e-3
    assert r.log[-1]["DEMAND"] == pytest.approx(last)  # holds the last demand
    r.run((P.safe_timeout_ms - P.hold_timeout_ms) * 1e-3)
    t_safe = r.first("safe_position", t_stop)
    assert t_safe is not None and t_safe - t_stop <= (P.safe_timeout_ms + 4.0) * 1e-3
    assert all(abs(mm(a, s["DEMAND"]) - 6.0) < 1e-6 for s in r.log if t_hold <= s["t"] < t_safe)
    travel = abs(P.wf.safe_position_mm - 6.0)
    r.run(travel / P.wf.safe_rate_mm_s + 0.5)
    assert r.node.health == "safe_position"
    assert abs(r.plant.actuators[a].x_mm - P.wf.safe_position_mm) < 0.1
    # the ramp to the safe position respected safe_rate_mm_s
    dem = [(s["t"], mm(a, s["DEMAND"])) for s in r.log if s["t"] >= t_safe]
    rates = [abs(d2 - d1) / (t2 - t1) for (t1, d1), (t2, d2) in zip(dem, dem[1:])]
    assert max(rates) <= P.wf.safe_rate_mm_s * 1.001
    # demands return: followed after resume_demands good ones
    r.demand = sc.eng(2.0)
    t_back = r.t
    r.run(0.6)
    assert r.node.mode == "normal" and r.node.health == "ok"
    t_ok = r.first("ok", t_back)
    assert (P.resume_demands - 1) * 0.01 - 1e-9 <= t_ok - t_back <= P.resume_demands * 0.01 + 0.004
    assert abs(r.plant.actuators[a].x_mm - 2.0) < 0.1
