"""Fault insertion in the plant: each fault changes exactly what it should, timing, TEST_CMD frames."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.calibration import calibration
from nodes.plant.node import PlantNode
from nodes.plant.params import ACTUATORS, DRIVE_MESSAGES, ActuatorsParams, PlantParams
from rig.faults import CATALOGUE, FaultRejected, encode_clear, encode_clear_all, encode_request, quantise_param_value
from rig.node import Rx

ROOT = Path(__file__).resolve().parents[2]
H = 1e-3
CAL = calibration(PlantParams())
TEST_CMD = cantools.database.load_file(str(ROOT / "dbc" / "harness.dbc")).get_message_by_name("TEST_CMD")

SIGNALS = [("HS_LVDT_WF", "VA_RAW"), ("HS_LVDT_WF", "VB_RAW"), ("HS_LVDT_A8", "VA_RAW"), ("HS_LVDT_A8", "VB_RAW"),
           ("HS_LVDT_A125", "VA_RAW"), ("HS_LVDT_A125", "VB_RAW"), ("HS_SPEED", "NH_FREQ_RAW"),
           ("HS_SPEED", "TC_RAW"), ("HS_PRESS", "P_HI_RAW"), ("HS_PRESS", "P_LO_RAW")]


def params(noise: bool = True, lags: bool = True) -> PlantParams:
    """Defaults without null bias: an undriven actuator stays exactly where it is."""
    p = PlantParams()
    acts = ActuatorsParams(**{a: dataclasses.replace(p.actuators[a], null_bias_ma=0.0,
                                                     lvdt_tau_ms=p.actuators[a].lvdt_tau_ms if lags else 0.0)
                              for a in ACTUATORS})
    if not lags:
        s = p.sensors
        p = dataclasses.replace(p, sensors=dataclasses.replace(
            s, nh=dataclasses.replace(s.nh, tau_ms=0.0), tc=dataclasses.replace(s.tc, tau_ms=0.0),
            p_hi=dataclasses.replace(s.p_hi, tau_ms=0.0), p_lo=dataclasses.replace(s.p_lo, tau_ms=0.0)))
    return dataclasses.replace(p, noise=noise, actuators=acts)


def drive(name: str, ma: float, t: float) -> Rx:
    return Rx(t, "harness", DRIVE_MESSAGES[name], {"DRIVE_RAW": CAL.drive[name].to_raw(ma)})


def frame(signals: dict, t: float = 0.0, status: str = "ok") -> Rx:
    """A TEST_CMD as the runtime hands it over: encoded with the DBC, decoded without choices.

    Signals the DBC cannot encode (an OP outside its multiplexer values) are handed over as they
    are, as a decoder that does not check multiplexer values would.
    """
    try:
        data = TEST_CMD.encode({**signals, "FRESHNESS": 0, "MAC": 0}, strict=True)
    except cantools.database.errors.EncodeError:
        return Rx(t, "harness", "TEST_CMD", dict(signals), status)
    return Rx(t, "harness", "TEST_CMD", TEST_CMD.decode(data, decode_choices=False), status)


def scenario(faults=(), t_fault: float = 0.3, t_end: float = 1.0, seed: int = 7, noise: bool = True, lags: bool = True):
    """The fuel valve ramps open (0.3 mA, no loop), A8 and A125 rest; faults go in at t_fault.

    Returns the plant and {(message, signal): (times, values)} of every harness frame.
    """
    plant = PlantNode(params=params(noise, lags), seed=seed)
    rec: dict = {s: ([], []) for s in SIGNALS}
    status = []
    k_fault = int(round(t_fault / H))
    for k in range(int(round(t_end / H)) + 1):
        t = k * H
        if k == k_fault:
            for f in faults:
                plant.inject(*f, start_s=t_fault)
        out = plant.step(t, [drive("wf", 0.3, t)])
        for tx in out:
            if tx.name == "PLANT_STATUS":
                status.append((t, dict(tx.signals)))
                continue
            for sig, v in tx.signals.items():
                rec[(tx.name, sig)][0].append(t)
                rec[(tx.name, sig)][1].append(v)
    rec = {k: (np.array(t), np.array(v)) for k, (t, v) in rec.items()}
    return plant, rec, status


BASE = {}


def baseline(**kw):
    key = tuple(sorted(kw.items()))
    if key not in BASE:
        BASE[key] = scenario(**kw)
    return BASE[key]


def changed(rec, ref, t_fault: float = 0.3) -> set[str]:
    out = set()
    for key in SIGNALS:
        t, v = rec[key]
        _, v0 = ref[key]
        before = t < t_fault - 1e-9
        assert np.array_equal(v[before], v0[before]), f"{key} changed before the fault"
        if not np.array_equal(v, v0):
            out.add(f"{key[0].removeprefix('HS_')}.{key[1]}")
    return out


ENGINE = {"SPEED.NH_FREQ_RAW", "SPEED.TC_RAW", "PRESS.P_HI_RAW"}  # p_lo is held at design
LVDT_WF = {"LVDT_WF.VA_RAW", "LVDT_WF.VB_RAW"}
LVDT_A8 = {"LVDT_A8.VA_RAW", "LVDT_A8.VB_RAW"}


@pytest.mark.parametrize(
    "fault, expect",
    [
        # actuator faults: the piston (LVDT sees it) or only what the engine sees
        (("loe", "wf", 0.5), ENGINE),
        (("lock", "wf"), LVDT_WF | ENGINE),
        (("hardover", "wf", -1.0), LVDT_WF | ENGINE),
        (("stuck", "wf", 0.95), LVDT_WF | ENGINE),
        (("drift", "wf", 0.02), ENGINE),
        (("loe", "a8", 0.3), set()),  # A8 at design: no deviation to lose
        (("lock", "a8"), set()),  # A8 at rest: locking it changes nothing
        (("hardover", "a8"), LVDT_A8 | ENGINE),
        (("drift", "a125", -0.001), ENGINE),
        # sensor faults: that channel only
        (("bias", "nh", 0.5), {"SPEED.NH_FREQ_RAW"}),
        (("drift", "nh", 1.0), {"SPEED.NH_FREQ_RAW"}),
        (("stuck", "nh"), {"SPEED.NH_FREQ_RAW"}),
        (("noise", "nh", 0.05), {"SPEED.NH_FREQ_RAW"}),
        (("open", "nh"), {"SPEED.NH_FREQ_RAW"}),
        (("short", "nh"), {"SPEED.NH_FREQ_RAW"}),
        (("intermittent", "nh"), {"SPEED.NH_FREQ_RAW"}),
        (("bias", "tc", 2.0), {"SPEED.TC_RAW"}),
        (("stuck", "tc"), {"SPEED.TC_RAW"}),
        (("open", "tc"), {"SPEED.TC_RAW"}),
        (("short", "tc"), {"SPEED.TC_RAW"}),
        (("drift", "p_hi", 5.0), {"PRESS.P_HI_RAW"}),
        (("noise", "p_hi", 2.0), {"PRESS.P_HI_RAW"}),
        (("stuck", "p_hi"), {"PRESS.P_HI_RAW"}),
        (("intermittent", "p_hi", 60.0, 20.0), {"PRESS.P_HI_RAW"}),
        (("bias", "p_lo", -3.0), {"PRESS.P_LO_RAW"}),
        (("stuck", "p_lo", 240.0), {"PRESS.P_LO_RAW"}),
        (("open", "p_lo"), {"PRESS.P_LO_RAW"}),
        (("bias", "lvdt_wf", 0.5), LVDT_WF),
        (("stuck", "lvdt_wf"), LVDT_WF),
        (("noise", "lvdt_wf", 0.1), LVDT_WF),
        (("short", "lvdt_wf"), LVDT_WF),
        (("open", "lvdt_a8"), LVDT_A8),
        # wire faults: one secondary
        (("open_sec_a", "lvdt_wf"), {"LVDT_WF.VA_RAW"}),
        (("open_sec_b", "lvdt_wf"), {"LVDT_WF.VB_RAW"}),
        (("open_sec_a", "lvdt_a8"), {"LVDT_A8.VA_RAW"}),
    ],
    ids=lambda v: "-".join(map(str, v)) if isinstance(v, tuple) else None,
)
def test_each_fault_changes_exactly_what_it_should(fault, expect):
    _, ref, _ = baseline()
    plant, rec, status = scenario([fault])
    assert changed(rec, ref) == expect
    spec, _ = CATALOGUE.resolve(fault[0], fault[1])
    after = [s for t, s in status if t >= 0.3]
    assert all(s["FAULT_MASK"] == 1 << spec.code and s["ACTIVE_FAULTS"] == 1 for s in after)
    assert all(s["FAULT_MASK"] == 0 for t, s in status if t < 0.3)


def test_every_plant_fault_type_is_covered_above():
    covered = {"loe", "lock", "hardover", "stuck", "drift", "bias", "noise", "open", "short", "intermittent",
               "open_sec_a", "open_sec_b"}
    assert {f.name for f in CATALOGUE.faults("plant")} == covered


# --------------------------------------------------------------------------- what each fault does


def test_loe_scales_the_deviation_the_engine_sees():
    plant, _, _ = scenario([("loe", "wf", 0.4)], noise=False)
    act = plant.actuators["wf"]
    x = act.x_mm - act.v_mm_s * H  # the input is held from the start of the last step (ZOH)
    dev = CAL.actuator["wf"].per_mm * x / (0.185 * 1.0)
    assert x > 1.0
    assert plant.u_seen[0] == pytest.approx(0.4 * dev, rel=1e-12)
    assert plant.status()["actuators"]["wf"]["seen"] == pytest.approx(1.0 + 0.4 * CAL.actuator["wf"].per_mm * x, rel=1e-12)


def test_actuator_drift_creeps_without_moving_the_piston():
    plant, _, _ = scenario([("drift", "a125", -0.001)], noise=False)
    st = plant.status()["actuators"]["a125"]
    assert st["pos_mm"] == 0.0
    assert st["seen"] == pytest.approx(0.0137 - 0.001 * (1.0 - 0.3) + 0.001 * H, abs=1e-12)


def test_lock_hardover_and_stuck_move_the_piston_as_they_should():
    plant, rec, _ = scenario([("lock", "wf")], noise=False)
    t, va = rec[("HS_LVDT_WF", "VA_RAW")]
    assert len(set(va[t >= 0.31].tolist())) == 1  # frozen (once the 1 ms demodulator lag has settled)
    assert len(set(va[t < 0.3].tolist())) > 10  # it was moving
    plant, _, _ = scenario([("hardover", "a8", -1.0)], t_end=1.6, noise=False)
    a8 = plant.actuators["a8"]
    assert a8.x_mm == -60.0 and a8.at_stop == -1
    plant, _, _ = scenario([("hardover", "a8", 1.0)], t_end=0.5, noise=False)
    assert plant.actuators["a8"].v_mm_s == pytest.approx(100.0)  # its rate limit
    plant, _, _ = scenario([("stuck", "wf", 0.95)], noise=False)
    assert CAL.actuator["wf"].eng(plant.actuators["wf"].x_mm) == pytest.approx(0.95, abs=1e-12)


def test_sensor_bias_drift_stuck_in_engineering_units():
    _, ref, _ = scenario(noise=False, lags=False)
    _, rec, _ = scenario([("bias", "nh", 0.5), ("drift", "p_hi", 5.0), ("stuck", "tc")], noise=False, lags=False)
    t, nh = rec[("HS_SPEED", "NH_FREQ_RAW")]
    nh0 = ref[("HS_SPEED", "NH_FREQ_RAW")][1]
    after = t >= 0.3
    d = CAL.nh.to_eng(nh[after]) - CAL.nh.to_eng(nh0[after])
    assert np.all(np.abs(d - 0.5) <= 2 * CAL.nh.resolution())
    p = CAL.p_hi.to_eng(rec[("HS_PRESS", "P_HI_RAW")][1][after]) - CAL.p_hi.to_eng(ref[("HS_PRESS", "P_HI_RAW")][1][after])
    np.testing.assert_allclose(p, 5.0 * (t[after] - 0.3), atol=2 * CAL.p_hi.resolution())
    tc = rec[("HS_SPEED", "TC_RAW")][1][after]
    assert len(set(tc.tolist())) == 1
    assert tc[0] == ref[("HS_SPEED", "TC_RAW")][1][after][0]


def test_open_rails_short_reads_zero_volts():
    plant, rec, _ = scenario([("open", "p_hi"), ("short", "tc"), ("short", "lvdt_a8")], noise=True)
    t, p_hi = rec[("HS_PRESS", "P_HI_RAW")]
    after = t >= 0.3
    assert CAL.p_hi.adc.rail == 65535
    assert np.all(p_hi[after] == 65535)
    tc = rec[("HS_SPEED", "TC_RAW")][1][after]
    assert np.all(tc == CAL.tc.adc.to_counts(0.0))
    assert CAL.tc.to_eng(int(tc[0])) == pytest.approx(273.15, abs=0.05)  # a shorted thermocouple reads 0 degC
    assert np.all(rec[("HS_LVDT_A8", "VA_RAW")][1][after] == 0)
    assert np.all(rec[("HS_LVDT_A8", "VB_RAW")][1][after] == 0)


def test_open_secondary_is_told_from_a_real_position():
    plant, rec, _ = scenario([("open_sec_a", "lvdt_a8")], noise=True)
    lv = CAL.lvdt["a8"]
    t, va = rec[("HS_LVDT_A8", "VA_RAW")]
    vb = rec[("HS_LVDT_A8", "VB_RAW")][1]
    after = t >= 0.3
    assert np.all(va[after] < 0.01 * lv.null_v / lv.adc.lsb)  # about 0 V (noise only)
    x = lv.to_eng(va[after], vb[after])
    assert np.all(x < -0.99 * lv.stroke_mm)  # a ratio of -1: beyond the stops at -60 mm
    assert {lv.diagnose(int(a), int(b)) for a, b in zip(va[after], vb[after])} == {"open_sec_a"}
    assert {lv.diagnose(int(a), int(b)) for a, b in zip(va[~after], vb[~after])} == {"ok"}


def test_extra_noise_sigma_within_ten_percent():
    p = params(noise=False)
    plant = PlantNode(params=p)
    plant.step(0.0, [])
    plant.inject("noise", "p_lo", 0.5)
    x = []
    for k in range(1, 20_001):
        for tx in plant.step(k * H, []):
            if tx.name == "HS_PRESS":
                x.append(tx.signals["P_LO_RAW"])
    kpa = CAL.p_lo.to_eng(np.array(x))
    assert len(kpa) == 10_000
    assert abs(np.std(kpa) / 0.5 - 1.0) < 0.10
    assert np.mean(kpa) == pytest.approx(250.0, abs=0.05)


# --------------------------------------------------------------------------- timing


def test_intermittent_contact_bursts_follow_the_fiu_convention():
    plant, rec, _ = scenario([("intermittent", "nh", 100.0, 20.0)], t_end=3.0, noise=True)
    t, nh = rec[("HS_SPEED", "NH_FREQ_RAW")]
    after = t >= 0.3
    is_open = nh[after] == CAL.nh.adc.rail
    assert is_open[0]  # the contact opens at the start
    # run lengths of open and closed phases, in 2 ms samples: bursts of 20..100 ms
    edges = np.flatnonzero(np.diff(is_open.astype(int))) + 1
    runs = np.diff(edges) * 2.0
    assert len(runs) > 20
    assert runs.min() >= 20.0 - 2.0 and runs.max() <= 100.0 + 2.0
    assert 0.3 < is_open.mean() < 0.7
    _, rec2, _ = scenario([("intermittent", "nh", 100.0, 20.0)], t_end=3.0, noise=True)
    np.testing.assert_array_equal(nh, rec2[("HS_SPEED", "NH_FREQ_RAW")][1])  # deterministic


def test_intermittent_option_duration_and_expiry():
    plant = PlantNode(params=params(noise=False))
    plant.step(0.0, [])
    plant.inject("open", "p_lo", start_s=0.1, duration_s=0.5, on_ms=40.0, off_ms=60.0)
    plant.inject("lock", "a8", start_s=0.3)
    rail, states, masks = CAL.p_lo.adc.rail, [], []
    for k in range(1, 801):
        t = k * H
        for tx in plant.step(t, []):
            if tx.name == "HS_PRESS":
                states.append((t, tx.signals["P_LO_RAW"] == rail))
            if tx.name == "PLANT_STATUS":
                masks.append((round(t, 9), tx.signals["FAULT_MASK"], tx.signals["ACTIVE_FAULTS"]))
    for t, is_open in states:
        want = 0.1 <= t < 0.6 and ((t - 0.1) % 0.1) < 0.04
        assert is_open == want, t
    assert masks == [(0.1, 1 << 12, 1), (0.2, 1 << 12, 1), (0.3, (1 << 12) | (1 << 2), 2),
                     (0.4, (1 << 12) | (1 << 2), 2), (0.5, (1 << 12) | (1 << 2), 2), (0.6, 1 << 2, 1),
                     (0.7, 1 << 2, 1), (0.8, 1 << 2, 1)]
    assert plant.status()["faults_expired"] == 1
    assert [f["fault"] for f in plant.active_faults()] == ["lock"]


def test_reinject_replaces_and_clear_removes():
    plant = PlantNode(params=params(noise=False))
    plant.step(0.0, [])
    plant.inject("bias", "nh", 0.5)
    plant.inject("bias", "nh", -0.25)
    assert [(f["fault"], f["value"]) for f in plant.active_faults()] == [("bias", -0.25)]
    plant.inject("bias", "tc", 1.0)
    assert plant.clear("bias", "nh") == 1 and plant.clear("bias", "nh") == 0
    assert plant.clear_all() == 1 and plant.active_faults() == []


def test_api_refusals():
    plant = PlantNode()
    with pytest.raises(FaultRejected, match="did you mean 'lock'"):
        plant.inject("lokc", "a8")
    with pytest.raises(FaultRejected) as e:
        plant.inject("stuck", "a8", 0.05)  # below the min stop 0.06712
    assert e.value.reason == "not_applicable" and "between the stops" in str(e.value)
    with pytest.raises(FaultRejected) as e:
        plant.inject("drop", "harness", 10.0)
    assert e.value.reason == "not_applicable"
    with pytest.raises(FaultRejected, match="shortest burst"):
        plant.inject("intermittent", "nh", 50.0, 80.0)


# --------------------------------------------------------------------------- TEST_CMD frames


def send(plant: PlantNode, t: float, frames: list[dict], status: str = "ok"):
    return plant.step(t, [frame(f, t, status) for f in frames])


def test_test_cmd_frames_insert_and_clear_faults():
    plant = PlantNode(params=params(noise=False))
    plant.step(0.0, [])
    req = CATALOGUE.request("loe", "a8", 0.437, duration_ms=1500, on_ms=200, off_ms=100)
    send(plant, 0.001, encode_request(req))
    (f,) = plant.active_faults()
    assert (f["fault"], f["target"], f["duration_ms"], f["on_ms"], f["off_ms"]) == ("loe", "a8", 1500, 200, 100)
    assert f["value"] == quantise_param_value(0.437) == 0.437
    assert f["start_s"] == 0.001  # starts when its INJECT is processed
    send(plant, 0.002, [encode_request(CATALOGUE.request("open", "tc"))[0]])
    spec, tgt = CATALOGUE.resolve("loe", "a8")
    send(plant, 0.003, [encode_clear(spec, tgt)])
    assert [f["fault"] for f in plant.active_faults()] == ["open"]
    send(plant, 0.004, [encode_clear_all()])
    assert plant.active_faults() == []
    st = plant.status()
    assert st["test_cmd"]["accepted"] == 4 and st["test_cmd"]["params"] == 4 and st["refused_test_cmds"] == 0


@pytest.mark.parametrize(
    "frames, status, reason",
    [
        ([{"OP": 2, "FAULT": 7, "TARGET": 17}], "ok", "unknown_fault"),
        ([{"OP": 2, "FAULT": 250, "TARGET": 17}], "ok", "unknown_fault"),
        ([{"OP": 2, "FAULT": 2, "TARGET": 99}], "ok", "unknown_target"),
        ([{"OP": 2, "FAULT": 1, "TARGET": 34}], "ok", "wrong_target"),
        ([{"OP": 1, "PARAM": 0, "PARAM_EXP": 5, "PARAM_MANT": 1500}, {"OP": 2, "FAULT": 1, "TARGET": 17}],
         "ok", "out_of_range"),  # loe f = 1.5
        ([{"OP": 1, "PARAM": 0, "PARAM_EXP": 8, "PARAM_MANT": 2000}, {"OP": 2, "FAULT": 8, "TARGET": 32}],
         "ok", "out_of_range"),
        ([{"OP": 2, "FAULT": 1, "TARGET": 17}], "ok", "missing_value"),
        ([{"OP": 1, "PARAM": 2, "PARAM_EXP": 8, "PARAM_MANT": 5},
          {"OP": 1, "PARAM": 3, "PARAM_EXP": 8, "PARAM_MANT": 100}, {"OP": 2, "FAULT": 2, "TARGET": 17}],
         "ok", "bad_timing"),
        ([{"OP": 1, "PARAM": 0, "PARAM_EXP": 4, "PARAM_MANT": 500}, {"OP": 2, "FAULT": 4, "TARGET": 17}],
         "ok", "not_applicable"),  # stuck at 0.05 m2: beyond the A8 stops
        ([{"OP": 2, "FAULT": 2, "TARGET": 17}], "auth", "bad_status"),
        ([{"OP": 2, "FAULT": 2, "TARGET": 17}], "replay", "bad_status"),
        ([{"OP": 9}], "ok", "bad_op"),
        ([{"OP": 1, "PARAM": 7, "PARAM_EXP": 8, "PARAM_MANT": 1}], "ok", "bad_param"),
    ],
)
def test_bad_test_cmds_are_refused_and_counted(frames, status, reason):
    plant = PlantNode(params=params(noise=False))
    plant.step(0.0, [])
    for i in range(3):
        out = send(plant, 0.001 * (i + 1), frames, status)
        assert out is not None  # the plant keeps stepping
    st = plant.status()
    assert plant.active_faults() == []
    assert st["refused_test_cmds"] == 3 and st["refused_by_reason"] == {reason: 3}
    assert st["last_refusal"]
    assert st["fault_mask"] == 0


def test_undecodable_test_cmd_from_the_codec_is_refused():
    import can

    from rig.dbc import Codec

    codec = Codec(ROOT / "dbc" / "harness.dbc", "harness")
    raw = can.Message(arbitration_id=528, is_extended_id=False, data=bytes([0x09, 0, 0, 0, 0, 0, 0, 0]))
    dec = codec.decode(raw)  # OP 9: no such multiplexer value
    assert dec.status != "ok"
    plant = PlantNode(params=params(noise=False))
    plant.step(0.0, [Rx(0.0, "harness", "TEST_CMD", dec.signals, dec.status)])
    assert plant.status()["refused_by_reason"] == {"bad_status": 1}


def test_faults_of_other_owners_are_ignored_not_refused():
    plant = PlantNode(params=params(noise=False))
    plant.step(0.0, [])
    send(plant, 0.001, [{"OP": 2, "FAULT": 20, "TARGET": 3}])  # kill daq2: the supervisor's job
    send(plant, 0.002, [{"OP": 1, "PARAM": 0, "PARAM_EXP": 8, "PARAM_MANT": 5},
                        {"OP": 2, "FAULT": 26, "TARGET": 65}])  # drop 5 % on the harness: the bus's job
    st = plant.status()
    assert st["test_cmd"]["ignored"] == 2 and st["refused_test_cmds"] == 0 and plant.active_faults() == []


_VALUES = st.one_of(st.none(), st.integers(-5000, 5000), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=5), st.sampled_from(["param", "inject", "clear", "clear_all"]))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.dictionaries(st.sampled_from(["OP", "PARAM", "PARAM_EXP", "PARAM_MANT", "FAULT", "TARGET",
                                                 "CLR_FAULT", "CLR_TARGET", "DRIVE_RAW"]), _VALUES, max_size=6),
                min_size=1, max_size=6),
       st.sampled_from(["ok", "ok", "crc", "auth", "counter"]))
def test_arbitrary_frames_never_raise_and_are_accounted_for(frames, status):
    plant = PlantNode(params=params(noise=False))
    plant.step(0.0, [])
    rx = [Rx(0.001, "harness", "TEST_CMD", f, status) for f in frames]
    rx += [Rx(0.001, "harness", "HS_DRIVE_A8", f, status) for f in frames]
    plant.step(0.001, rx)
    plant.step(0.002, [])
    st_ = plant.status()
    c = st_["test_cmd"]
    assert c["accepted"] + c["refused"] + c["ignored"] + c["params"] == len(frames)
    assert st_["refused_test_cmds"] == c["refused"]
    taken = 0 if status != "ok" else sum(isinstance(f.get("DRIVE_RAW"), (int, float)) and np.isfinite(f["DRIVE_RAW"])
                                         for f in frames if f.get("DRIVE_RAW") is not None)
    assert sum(st_["rx_refused"].values()) == len(frames) - taken
