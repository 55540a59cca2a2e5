"""The plant node: frames, timing, open-loop step against eq. 45, sensors, noise, servos, config."""

from __future__ import annotations

import dataclasses
import doctest
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

import nodes.plant.node as nodemod
from nodes.calibration import calibration
from nodes.plant.busload import LOAD_LIMIT, harness_load, harness_load_from_config
from nodes.plant.node import PlantNode
from nodes.plant.params import (
    ACTUATORS,
    DRIVE_MESSAGES,
    IO_MESSAGES,
    LVDT_MESSAGES,
    ActuatorsParams,
    PlantParams,
    check_dbc,
)
from rig.config import load_config
from rig.dbc import Codec, load_dbc
from rig.errors import ConfigError, ScheduleError
from rig.node import Rx

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"
HARNESS = ROOT / "dbc" / "harness.dbc"
H = 1e-3
A45 = np.array([[-6.746, -0.306], [0.128, -6.594]])
B45 = np.array([[1.629, 1.925, 0.608], [0.818, 2.331, -0.857]])


def plant_params(noise: bool = False, null_bias: bool = True, lags: bool = True, **kw) -> PlantParams:
    """Default parameters, optionally without null bias (actuators hold still at 0 mA) or lags."""
    p = PlantParams()
    acts = p.actuators
    if not null_bias:
        acts = ActuatorsParams(**{a: dataclasses.replace(acts[a], null_bias_ma=0.0) for a in ACTUATORS})
    if not lags:
        acts = ActuatorsParams(**{a: dataclasses.replace(acts[a], lvdt_tau_ms=0.0) for a in ACTUATORS})
        s = p.sensors
        p = dataclasses.replace(p, sensors=dataclasses.replace(
            s, nh=dataclasses.replace(s.nh, tau_ms=0.0), tc=dataclasses.replace(s.tc, tau_ms=0.0),
            p_hi=dataclasses.replace(s.p_hi, tau_ms=0.0), p_lo=dataclasses.replace(s.p_lo, tau_ms=0.0)))
    return dataclasses.replace(p, noise=noise, actuators=acts, **kw)


CAL = calibration(PlantParams())


def drive(name: str, ma: float, t: float = 0.0, cal=None, status: str = "ok") -> Rx:
    cal = cal or CAL
    return Rx(t, "harness", DRIVE_MESSAGES[name], {"COUNTER": 0, "DRIVE_RAW": cal.drive[name].to_raw(ma)}, status)


class PiLoop:
    """A position loop as an actuator node closes it: LVDT counts -> mm -> PI -> mA -> DAC counts."""

    def __init__(self, name: str, cal, demand_mm: float, kp_ma_per_mm: float = 1.0, ki_ma_per_mm_s: float = 4.0):
        self.name, self.cal, self.demand_mm = name, cal, demand_mm
        self.kp, self.ki = kp_ma_per_mm, ki_ma_per_mm_s
        self.integral = 0.0

    def __call__(self, t: float, lvdt: dict, dt: float) -> Rx:
        x = self.cal.lvdt[self.name].to_eng(lvdt["VA_RAW"], lvdt["VB_RAW"])
        e = self.demand_mm - x
        self.integral += self.ki * e * dt
        return drive(self.name, self.kp * e + self.integral, t, self.cal)


def run(plant: PlantNode, t_end: float, loops=(), extra=None, t0: float = 0.0):
    """Step the plant at 1 kHz; servo loops answer each LVDT frame (500 Hz). Returns the Tx log."""
    log = []
    pending: list[Rx] = []
    n = int(round((t_end - t0) / H))
    for k in range(n + 1):
        t = t0 + k * H
        inputs = pending + (extra(k, t) if extra else [])
        pending = []
        out = plant.step(t, inputs)
        log.append((t, out))
        frames = {tx.name: tx.signals for tx in out}
        for loop in loops:
            msg = LVDT_MESSAGES[loop.name]
            if msg in frames:
                pending.append(loop(t, frames[msg], plant.params.io_period_ms * 1e-3))
    return log


def series(log, msg: str, sig: str) -> np.ndarray:
    return np.array([tx.signals[sig] for _, out in log for tx in out if tx.name == msg])


def test_doctests():
    assert doctest.testmod(nodemod).failed == 0


# --------------------------------------------------------------------------- frames and timing


def test_node_contract():
    plant = PlantNode()
    assert plant.subscriptions == {"harness": ["HS_DRIVE_WF", "HS_DRIVE_A8", "HS_DRIVE_A125", "TEST_CMD"]}
    assert plant.status()["rt"] == {"overruns": 0, "tet_max_us": 0}
    out = plant.step(5.0, [])
    assert [tx.name for tx in out] == list(IO_MESSAGES) + ["PLANT_STATUS"]


def test_frames_fit_the_dbc_and_leave_counter_to_the_runtime():
    plant = PlantNode(params=plant_params(noise=True))
    codec = Codec(HARNESS, "harness")
    log = run(plant, 1.0, extra=lambda k, t: [drive("a8", 3.0, t)])
    names = [tx.name for _, out in log for tx in out]
    assert {n: names.count(n) for n in set(names)} == {**{m: 501 for m in IO_MESSAGES}, "PLANT_STATUS": 11}
    for _, out in log[:50] + log[-50:]:
        for tx in out:
            assert "COUNTER" not in tx.signals
            assert tx.bus == "harness"
            enc = codec.encoder(tx.name, tx.signals)
            enc.encode(tx.signals)
    assert all(e.clamped == 0 for e in codec._encoders.values())


def test_io_period_from_config():
    plant = PlantNode(params=dataclasses.replace(PlantParams(), io_period_ms=5.0, status_period_ms=50.0))
    log = run(plant, 0.1)
    assert len(series(log, "HS_SPEED", "NH_FREQ_RAW")) == 21
    assert len(series(log, "PLANT_STATUS", "FAULT_MASK")) == 3


def test_late_calls_catch_up_and_count_lost_steps():
    plant = PlantNode(params=plant_params())
    plant.step(0.0, [])
    plant.step(0.010, [])
    assert plant.k == 10 and plant.lost_steps == 0
    plant.step(0.110, [])  # 100 steps late: 20 run, 80 lost
    assert plant.k == 110 and plant.lost_steps == 80
    plant.step(0.110, [])  # the same time again: no step
    assert plant.k == 110
    assert plant.status()["lost_steps"] == 80


def test_called_at_half_the_model_rate_it_steps_as_at_full_rate():
    """Called every 2 ms (config/rig.toml) the plant takes two 1 ms model steps per call, and a
    drive current received between calls applies from the first step at or after its timestamp:
    the same trajectory as one call per model step."""
    rng = np.random.default_rng(3)
    # actuator nodes answer at their own phase: frames every 2 ms, 0.3 ms after a plant I/O
    frames = [drive(a, float(rng.uniform(-3, 3)), t=0.0003 + 0.002 * k) for k in range(250) for a in ACTUATORS]
    plants = {}
    for every in (1, 2):
        plant = PlantNode(params=plant_params())
        i, out = 0, []
        for k in range(0, 501, every):
            t = k * H
            inputs = []
            while i < len(frames) and frames[i].t <= t + 1e-12:
                inputs.append(frames[i])
                i += 1
            out.append((t, {tx.name: dict(tx.signals) for tx in plant.step(t, inputs)}))
        plants[every] = (plant, out)
    (full, out1), (half, out2) = plants[1], plants[2]
    assert full.k == half.k == 500 and half.lost_steps == 0
    for a in ACTUATORS:
        assert half.actuators[a].x_mm == pytest.approx(full.actuators[a].x_mm, abs=1e-12)
        assert half.actuators[a].x_mm != 0.0
    # every sensor frame of the 500 Hz calls equals the one-call-per-step plant's at that time
    by_t = dict(out1)
    assert len(out2) == 251
    for t, frames2 in out2:
        io = {n: v for n, v in frames2.items() if n != "PLANT_STATUS"}
        assert io and io == {n: v for n, v in by_t[t].items() if n != "PLANT_STATUS"}


def test_determinism_per_seed():
    def raw(seed):
        plant = PlantNode(params=plant_params(noise=True), seed=seed)
        log = run(plant, 0.2, extra=lambda k, t: [drive("wf", 1.0, t)])
        return [(tx.name, dict(tx.signals)) for _, out in log for tx in out]

    assert raw(5) == raw(5)
    assert raw(5) != raw(6)


# --------------------------------------------------------------------------- eq. 45 through the plant


def test_open_loop_step_through_the_plant_matches_eq45():
    """Noise off. The A8 piston is set to +20 mm and locked while the engine sees none of it
    (loe f = 0); releasing the loe applies an exact step of what the engine sees. The plant's
    state then follows eq. 45's analytic solution (scipy expm) to 1e-6."""
    cal = calibration(PlantParams())
    plant = PlantNode(params=plant_params(null_bias=False))
    plant.step(0.0, [])
    plant.inject("loe", "a8", 0.0)
    loop = PiLoop("a8", cal, 20.0)
    log = run(plant, 1.5, loops=[loop])
    assert abs(plant.actuators["a8"].x_mm - 20.0) < 0.05
    np.testing.assert_array_equal(plant.x_norm, [0.0, 0.0])  # the engine saw nothing
    plant.inject("lock", "a8")
    plant.clear("loe", "a8")
    x_mm = plant.actuators["a8"].x_mm
    u = np.array([0.0, cal.actuator["a8"].per_mm * x_mm / (0.185 * 0.09712), 0.0])
    t_step = plant.t
    worst = 0.0
    for k in range(1, 3001):
        plant.step(t_step + k * H, [drive("a8", 5.0, t_step + k * H)])  # the drive cannot move a locked piston
        if k % 10 == 0 or k < 10:
            x_ref = np.linalg.solve(A45, (expm(A45 * k * H) - np.eye(2)) @ B45 @ u)
            worst = max(worst, float(np.max(np.abs(plant.x_norm - x_ref))))
    assert worst < 1e-6
    np.testing.assert_allclose(plant.u_seen, u, atol=1e-15)
    assert plant.actuators["a8"].x_mm == x_mm
    assert len(log) == 1501


# --------------------------------------------------------------------------- sensors


def test_sensor_frames_decode_to_the_true_values():
    """Noise and lags off: every raw value decodes (with the shared calibration) to the plant's
    true engineering value within half a count."""
    p = plant_params(lags=False)
    cal = calibration(p)
    plant = PlantNode(params=p)
    worst = {}
    for k in range(0, 1201):
        t = k * H
        out = plant.step(t, [drive("wf", 2.0, t), drive("a8", -1.5, t), drive("a125", 1.0, t)])
        if k % 50 or not out:
            continue
        f = {tx.name: tx.signals for tx in out}
        y = plant.engine.outputs()
        checks = {
            "nh": (cal.nh.to_eng(f["HS_SPEED"]["NH_FREQ_RAW"]), y["nh_pct"], cal.nh.resolution()),
            "tc": (cal.tc.to_eng(f["HS_SPEED"]["TC_RAW"]), y["t_gas_k"], cal.tc.resolution(y["t_gas_k"]) * 1.01),
            "p_hi": (cal.p_hi.to_eng(f["HS_PRESS"]["P_HI_RAW"]), y["p_in_kpa"], cal.p_hi.resolution()),
            "p_lo": (cal.p_lo.to_eng(f["HS_PRESS"]["P_LO_RAW"]), y["p_out_kpa"], cal.p_lo.resolution()),
        }
        for a in ACTUATORS:
            s = f[LVDT_MESSAGES[a]]
            checks[a] = (cal.lvdt[a].to_eng(s["VA_RAW"], s["VB_RAW"]), plant.actuators[a].x_mm,
                         cal.lvdt[a].resolution() * (1 + 1e-6))
        for name, (got, true, tol) in checks.items():
            assert abs(got - true) <= tol, (name, t, got, true, tol)
            worst[name] = max(worst.get(name, 0.0), abs(got - true) / tol)
    assert plant.actuators["wf"].x_mm > 5 and plant.actuators["a8"].x_mm < -5  # they did move
    pi_t = cal.pi_t(f["HS_PRESS"]["P_HI_RAW"], f["HS_PRESS"]["P_LO_RAW"])
    assert pi_t == pytest.approx(y["pi_t"], abs=2e-4)


def test_noise_sigma_within_ten_percent_over_1e4_samples():
    p = plant_params(noise=True, null_bias=False)
    cal = calibration(p)
    plant = PlantNode(params=p, seed=11)
    cols: dict[str, list] = {k: [] for k in ("nh", "tc", "p_hi", "p_lo", "wf_a", "wf_b", "a8_a", "a8_b", "a125_a", "a125_b")}
    for k in range(20_000):
        out = plant.step(k * H, [])
        for tx in out:
            s = tx.signals
            if tx.name == "HS_SPEED":
                cols["nh"].append(s["NH_FREQ_RAW"])
                cols["tc"].append(s["TC_RAW"])
            elif tx.name == "HS_PRESS":
                cols["p_hi"].append(s["P_HI_RAW"])
                cols["p_lo"].append(s["P_LO_RAW"])
            elif tx.name.startswith("HS_LVDT_"):
                a = tx.name[len("HS_LVDT_"):].lower()
                cols[f"{a}_a"].append(s["VA_RAW"])
                cols[f"{a}_b"].append(s["VB_RAW"])
    sens = p.sensors
    want = {"nh": (cal.nh.adc, sens.nh.noise_hz), "tc": (cal.tc.adc, sens.tc.noise_mv),
            "p_hi": (cal.p_hi.adc, sens.p_hi.noise_mv), "p_lo": (cal.p_lo.adc, sens.p_lo.noise_mv)}
    for a in ACTUATORS:
        want[f"{a}_a"] = want[f"{a}_b"] = (cal.lvdt[a].adc, p.actuators[a].lvdt_noise_v)
    for name, (adc, sigma) in want.items():
        x = np.asarray(adc.to_value(np.array(cols[name])))
        assert len(x) == 10_000
        assert abs(np.std(x) / sigma - 1.0) < 0.10, (name, np.std(x), sigma)
        assert abs(np.mean(x) - np.mean(x[:100])) < 4 * sigma  # stationary (nothing drifts)


def test_noise_off_means_constant_frames_at_rest():
    plant = PlantNode(params=plant_params(null_bias=False))
    log = run(plant, 0.2)
    for msg, sig in (("HS_SPEED", "NH_FREQ_RAW"), ("HS_PRESS", "P_HI_RAW"), ("HS_LVDT_A8", "VA_RAW")):
        assert len(set(series(log, msg, sig).tolist())) == 1


def test_thermocouple_lag():
    p = plant_params(null_bias=False)
    plant = PlantNode(params=p)
    plant.step(0.0, [])
    plant.inject("stuck", "wf", 1.2)  # fuel flow +20 %: the gas temperature steps up (t_gas_du)
    run(plant, 1.0, t0=0.0)
    tc = plant.channels["tc"]
    # the lag (200 ms) has not caught up with the true value while nh is still rising
    true = plant.engine.outputs()["t_gas_k"]
    assert tc.y < true
    run(plant, 3.0, t0=1.001)
    assert tc.y == pytest.approx(plant.engine.outputs()["t_gas_k"], abs=0.05)


# --------------------------------------------------------------------------- actuators


def test_pi_servo_follows_its_demand():
    cal = calibration(PlantParams())
    plant = PlantNode(params=plant_params(noise=True))
    loops = [PiLoop("wf", cal, 5.0), PiLoop("a8", cal, -12.0), PiLoop("a125", cal, 8.0)]
    run(plant, 2.0, loops=loops)
    for lp in loops:
        assert abs(plant.actuators[lp.name].x_mm - lp.demand_mm) < 0.1
    # the integrator supplies the null bias
    assert loops[1].integral == pytest.approx(plant.params.actuators.a8.null_bias_ma, abs=0.05)
    st = plant.status()["actuators"]["a8"]
    assert st["position"] == pytest.approx(0.09712 - 12.0 * 0.0005, abs=1e-4)
    assert st["drive_state"] == "ok"


def test_rate_limit_stops_and_spool_lag():
    p = plant_params()
    plant = PlantNode(params=p)
    # 15 mA > rated 10 mA: the spool saturates; a8 full-spool rate 120 mm/s, limit 100 mm/s
    run(plant, 0.2, extra=lambda k, t: [drive("a8", 15.0, t), drive("a125", 15.0, t)])
    a8, a125 = plant.actuators["a8"], plant.actuators["a125"]
    assert a8.spool == 1.0
    assert a8.v_mm_s == pytest.approx(100.0)
    # a125: full spool gives 66.7 mm/s, its rate limit is 60 mm/s
    assert a125.v_mm_s == pytest.approx(min(p.actuators.a125.spool_rate_mm_s, p.actuators.a125.rate_limit_mm_s)) == 60.0
    run(plant, 1.5, t0=0.201, extra=lambda k, t: [drive("a8", 15.0, t)])
    assert a8.x_mm == p.actuators.a8.max_mm and a8.at_stop == 1 and a8.v_mm_s == 0.0


def test_small_current_spool_time_constant():
    p = plant_params(null_bias=False)
    plant = PlantNode(params=p)
    # 1 mA of 10 mA rated: the spool goes to 0.1 with tau = 20 ms
    run(plant, 0.020, extra=lambda k, t: [drive("a8", 1.0, t)])
    # the frame taken at t = 0 drives the 20 steps to t = 20 ms
    ma = CAL.drive["a8"].to_eng(CAL.drive["a8"].to_raw(1.0))  # 1 mA as the DAC gives it
    want = ma / 10.0 * (1 - np.exp(-20 / 20))
    assert plant.actuators["a8"].spool == pytest.approx(want, rel=1e-4)


def test_null_bias_moves_an_undriven_actuator():
    p = plant_params()
    plant = PlantNode(params=p)
    run(plant, 1.0)
    a8 = p.actuators.a8
    v = -a8.null_bias_ma / a8.rated_ma * a8.spool_rate_mm_s
    assert plant.actuators["a8"].v_mm_s == pytest.approx(v, rel=1e-6)


def test_drive_timeout_takes_the_current_to_zero():
    plant = PlantNode(params=plant_params(null_bias=False))
    run(plant, 0.4, extra=lambda k, t: [drive("a8", 2.0, t)] if t < 0.2 else [])
    st = plant.status()["actuators"]["a8"]
    assert st["drive_state"] == "stale" and st["drive_ma"] == 0.0
    assert st["drive_stale_events"] == 1
    assert abs(plant.actuators["a8"].spool) < 0.01


def test_refused_drive_frames_are_counted_and_not_used():
    plant = PlantNode(params=plant_params(null_bias=False))
    run(plant, 0.1, extra=lambda k, t: [drive("a8", 5.0, t, status="crc"),
                                        Rx(t, "harness", "HS_DRIVE_WF", {"COUNTER": 1})])
    assert plant.status()["rx_refused"] == {"HS_DRIVE_A8": 101, "HS_DRIVE_WF": 101}
    assert plant.actuators["a8"].x_mm == 0.0


# --------------------------------------------------------------------------- status


def test_plant_status_frame_reports_runtime_metrics_and_faults():
    plant = PlantNode()
    plant.step(0.0, [])
    plant.rt_metrics({"overruns": 300, "tet_max_us": 5000.0})
    plant.inject("lock", "a8")
    plant.inject("bias", "nh", 0.5)
    out = run(plant, 0.1, t0=0.001)[-1][1]
    st = [tx for tx in out if tx.name == "PLANT_STATUS"][0].signals
    assert st == {"ACTIVE_FAULTS": 2, "FAULT_MASK": (1 << 2) | (1 << 8), "OVERRUNS": 44, "TET_MAX_US": 2550.0}
    plant.rt_metrics({"overruns": 3, "tet_max_us": 87.0})
    out = run(plant, 0.2, t0=0.101)[-1][1]
    st = [tx for tx in out if tx.name == "PLANT_STATUS"][0].signals
    assert st["OVERRUNS"] == 3 and st["TET_MAX_US"] == 87.0


def test_status_keys():
    plant = PlantNode()
    plant.step(0.0, [])
    st = plant.status()
    for key in ("t_s", "steps", "lost_steps", "x_norm", "u_norm_seen", "engine", "actuators", "raw", "faults",
                "active_faults", "fault_mask", "refused_test_cmds", "test_cmd", "refused_by_reason",
                "last_refusal", "rx_refused", "rt", "seed", "noise"):
        assert key in st
    assert set(st["engine"]) == {"nh_pct", "pi_t", "p_in_kpa", "p_out_kpa", "t_gas_k"}
    assert set(st["actuators"]["wf"]) >= {"pos_mm", "position", "seen", "rate_mm_s", "spool", "drive_ma", "drive_state"}
    assert plant.engineering()["a8_m2"] == pytest.approx(0.09712)
    assert plant.engineering()["wf_kg_s"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- config


def base() -> dict:
    return tomllib.loads(CONFIG.read_text())


def test_shipped_config_is_the_default_and_builds_the_node():
    cfg = load_config(CONFIG)
    assert cfg.plant == PlantParams()
    plant = PlantNode.from_config("plant", cfg, seed=9, noise=False)
    assert plant.seed == 9 and plant.noise is False
    assert plant.catalogue.target("core").code == 1  # node targets from the config
    with pytest.raises(ConfigError, match=r"nodes\.plant\.args: unknown key 'sed'"):
        PlantNode.from_config("plant", cfg, sed=3)


@pytest.mark.parametrize(
    "edit, text",
    [
        (lambda d: d["plant"].update(step_rat_hz=1.0), r"plant\.step_rat_hz: unknown key \(did you mean 'step_rate_hz'\?\)"),
        (lambda d: d["plant"].update(io_period_ms=2.5), r"plant\.io_period_ms: expected a whole number \(>= 1\) of plant steps"),
        (lambda d: d["nodes"]["plant"].update(rate_hz=300.0), r"plant\.step_rate_hz: expected a whole multiple of the rate of \[nodes\.plant\] \(300 Hz\)"),
        (lambda d: d["nodes"]["plant"].update(rate_hz=250.0), r"at least once per io_period_ms \(2 ms\)"),
        (lambda d: d["plant"].update(harness_bus="harnes"), r"plant\.harness_bus: expected one of"),
        (lambda d: d["plant"]["actuators"]["a8"].pop("per_mm"), r"plant\.actuators\.a8\.per_mm: expected a positive number, got nothing"),
        (lambda d: d["plant"]["actuators"]["a8"].update(lvdt_stroke_mm=50.0), r"lvdt_stroke_mm: expected a stroke > the largest travel 60"),
        (lambda d: d["plant"]["engine"].update(b=[[1.0, 2.0], [3.0, 4.0]]), r"plant\.engine\.b: expected a 2 x 3 matrix"),
        (lambda d: d["plant"]["sensors"]["nh"].update(adc_bits=20), r"plant\.sensors\.nh\.adc_bits: expected an integer 1\.\.16"),
    ],
)
def test_config_errors_name_the_key(edit, text):
    d = base()
    edit(d)
    with pytest.raises(ConfigError, match=text):
        load_config(CONFIG, data=d)


def test_periods_are_checked_against_the_dbc():
    d = base()
    d["plant"]["io_period_ms"] = 4.0
    with pytest.raises(ScheduleError, match=r"HS_LVDT_WF: 4 ms in rig\.toml, 2 ms in harness\.dbc"):
        load_config(CONFIG, data=d)
    check_dbc(PlantParams(), load_dbc(str(HARNESS)))


def test_harness_bus_load_is_under_60_percent():
    rep = harness_load_from_config(load_config(CONFIG))
    assert rep.ok and rep.total < LOAD_LIMIT
    assert rep.plant == pytest.approx(5 * 105 / 2e-3 / 1e6 + 135 / 0.1 / 1e6)
    assert "under 60 %" in rep.format() and "TEST_CMD" in rep.format()
    fast = harness_load(dataclasses.replace(PlantParams(), io_period_ms=1.0), load_dbc(str(HARNESS)), 1_000_000)
    assert not fast.ok and "NOT under" in fast.format()


def test_status_is_json_serialisable():
    import json

    plant = PlantNode()
    plant.step(0.0, [])
    plant.inject("intermittent", "nh")
    plant.inject("lock", "a8")
    run(plant, 0.05, t0=0.001)
    json.dumps(plant.status())


def test_plant_runs_in_the_lockstep_harness():
    lockstep = pytest.importorskip("rig.lockstep")
    from rig.faults import CATALOGUE, encode_request

    cfg = load_config(CONFIG)
    seen: dict[int, int] = {}
    ls = lockstep.Lockstep(cfg, nodes=["plant"], seed=3,
                           recorder=lambda bus, t, msg: seen.__setitem__(msg.arbitration_id, seen.get(msg.arbitration_id, 0) + 1))
    ls.run_until(0.5)
    req = CATALOGUE.request("open", "p_hi", duration_ms=200)
    ls.at(0.5, lambda: [ls.send("TEST_CMD", f, bus="harness") for f in encode_request(req)])
    ls.run_until(0.6)
    plant = ls.nodes["plant"]
    assert [f["fault"] for f in plant.active_faults()] == ["open"]
    assert plant.last_frames["HS_PRESS"]["P_HI_RAW"] == 65535
    ls.run_until(1.0)
    st = plant.status()
    assert st["test_cmd"]["accepted"] == 1 and st["refused_test_cmds"] == 0 and st["faults_expired"] == 1
    # one sensor frame each per 2 ms I/O period of the second (the first call, one node period
    # after the start, may fall on either side of t = 0 + 2 ms), PLANT_STATUS at 10 Hz
    n_io = seen[128]
    assert n_io in (499, 500)
    assert {i: seen[i] for i in (128, 129, 130, 144, 145, 240)} == {128: n_io, 129: n_io, 130: n_io, 144: n_io, 145: n_io, 240: 10}
    assert plant.seed != PlantParams().seed  # reseeded by the harness
