"""Harness calibration: engineering -> raw -> engineering within quantisation, NIST type K, LVDT."""

from __future__ import annotations

import doctest
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import nodes.calibration as calmod
from nodes.calibration import Adc, DriveDac, Lvdt, calibration, type_k_degc, type_k_dmv_dc, type_k_mv
from nodes.plant.params import PlantParams
from rig.config import load_config

ROOT = Path(__file__).resolve().parents[2]
CAL = calibration(PlantParams())


def test_doctests():
    assert doctest.testmod(calmod).failed == 0


def test_shipped_config_gives_the_same_calibration():
    cfg = load_config(ROOT / "config" / "rig.toml")
    assert calibration(cfg) == CAL
    assert calmod.HarnessCalibration.from_config(cfg) == CAL


# --------------------------------------------------------------------------- round trips

FAST = settings(max_examples=200, deadline=None)


@FAST
@given(st.floats(min_value=0.0, max_value=130.0))
def test_speed_round_trip(nh):
    raw = CAL.nh.to_raw(nh)
    assert isinstance(raw, int) and 0 <= raw <= 65535
    assert abs(CAL.nh.to_eng(raw) - nh) <= CAL.nh.resolution(nh) * (1 + 1e-9)


@FAST
@given(st.floats(min_value=0.0, max_value=2400.0), st.sampled_from(["p_hi", "p_lo"]))
def test_pressure_round_trip(p, which):
    ch = getattr(CAL, which)
    p = min(p, ch.from_electrical(ch.adc.hi))  # inside the ADC range
    assert abs(ch.to_eng(ch.to_raw(p)) - p) <= ch.resolution(p) * (1 + 1e-9)


@FAST
@given(st.floats(min_value=300.0, max_value=1600.0))
def test_thermocouple_round_trip(t_k):
    raw = CAL.tc.to_raw(t_k)
    # half a count over the local Seebeck coefficient (plus its change across half a count)
    assert abs(CAL.tc.to_eng(raw) - t_k) <= CAL.tc.resolution(t_k) * 1.01


@FAST
@given(st.floats(min_value=-60.0, max_value=60.0), st.sampled_from(["wf", "a8", "a125"]))
def test_lvdt_round_trip(x, name):
    lv = CAL.lvdt[name]
    sc = CAL.actuator[name]
    x = min(max(x, sc.min_mm), sc.max_mm)
    va, vb = lv.to_raw(x)
    assert abs(lv.to_eng(va, vb) - x) <= lv.resolution(x) * (1 + 1e-6)
    assert lv.diagnose(va, vb) == "ok"
    assert abs(lv.sum_ratio(va, vb) - 1.0) < 1e-4


@FAST
@given(st.floats(min_value=-20.0, max_value=20.0), st.sampled_from(["wf", "a8", "a125"]))
def test_drive_round_trip(ma, name):
    d = CAL.drive[name]
    raw = d.to_raw(ma)
    assert -32767 <= raw <= 32767
    assert abs(d.to_eng(raw) - ma) <= d.resolution() * (1 + 1e-9)


def test_arrays_match_scalars():
    x = np.linspace(-59.0, 59.0, 37)
    va, vb = CAL.lvdt["a8"].to_raw(x)
    assert va.dtype.kind == "i"
    assert [CAL.lvdt["a8"].to_raw(float(v)) for v in x] == list(zip(va.tolist(), vb.tolist()))
    np.testing.assert_allclose(CAL.lvdt["a8"].to_eng(va, vb), [CAL.lvdt["a8"].to_eng(int(a), int(b)) for a, b in zip(va, vb)])
    t = np.linspace(300.0, 1600.0, 50)
    assert CAL.tc.to_raw(t).tolist() == [CAL.tc.to_raw(float(v)) for v in t]
    nh = np.linspace(0, 130, 21)
    assert CAL.nh.to_raw(nh).tolist() == [CAL.nh.to_raw(float(v)) for v in nh]
    ma = np.linspace(-25, 25, 11)
    assert CAL.drive["a8"].to_raw(ma).tolist() == [CAL.drive["a8"].to_raw(float(v)) for v in ma]


# --------------------------------------------------------------------------- the physics


def test_speed_pickup_frequency():
    # 15000 rpm, 60 teeth: 15 kHz at 100 %; counter 0.5 Hz per count
    assert CAL.nh.electrical(100.0) == pytest.approx(15000.0)
    assert CAL.nh.adc.lsb == pytest.approx(0.5)
    assert CAL.nh.to_raw(100.0) == 30000


@pytest.mark.parametrize("t_c, mv", [(0.0, 0.000), (100.0, 4.096), (200.0, 8.138), (500.0, 20.644),
                                     (1000.0, 41.276), (1372.0, 54.886)])
def test_type_k_against_nist_table(t_c, mv):
    # NIST ITS-90 table values (mV, three decimals)
    assert type_k_mv(t_c) == pytest.approx(mv, abs=0.0005)
    assert type_k_degc(type_k_mv(t_c)) == pytest.approx(t_c, abs=1e-8)


def test_type_k_slope_is_the_derivative():
    t = np.linspace(10.0, 1360.0, 30)
    num = (type_k_mv(t + 1e-4) - type_k_mv(t - 1e-4)) / 2e-4
    np.testing.assert_allclose(type_k_dmv_dc(t), num, rtol=1e-6)


def test_pressure_ratio_is_pi_t():
    hi, lo = CAL.p_hi.to_raw(1000.0), CAL.p_lo.to_raw(250.0)
    assert CAL.pi_t(hi, lo) == pytest.approx(4.0, abs=2e-4)
    assert np.isnan(CAL.pi_t(hi, 0))


def test_lvdt_ratio_formula_and_broken_secondary():
    lv = CAL.lvdt["a8"]
    va, vb = lv.electrical(30.0)
    assert (va - vb) / (va + vb) * lv.stroke_mm == pytest.approx(30.0)
    assert va + vb == pytest.approx(2 * lv.null_v)
    a, b = lv.to_raw(30.0)
    # secondary A open: its amplitude is 0 -> ratio -1 (a position beyond the stroke), half the sum
    assert lv.to_eng(0, b) == pytest.approx(-lv.stroke_mm)
    assert lv.sum_ratio(0, b) < 0.8
    assert lv.diagnose(0, b) == "open_sec_a"
    assert lv.diagnose(a, 0) == "open_sec_b"
    assert lv.diagnose(0, 0) == "short"
    assert lv.diagnose(lv.adc.rail, lv.adc.rail) == "open"
    assert lv.diagnose(a, b // 4) == "sum"  # Va + Vb 22 % low: no real position
    assert np.isnan(lv.to_eng(0, 0))


def test_adc_clips_and_rails():
    adc = Adc(0.0, 5.0, 12)
    assert adc.full == 4095 == adc.rail
    assert adc.to_counts(-1.0) == 0 and adc.to_counts(9.0) == 4095
    assert adc.to_counts(float("nan")) == 0
    assert adc.to_counts(2.5) == round(2.5 / adc.lsb)
    np.testing.assert_array_equal(adc.to_counts(np.array([-1.0, 9.0])), [0, 4095])


def test_low_resolution_adc_quantises_coarser():
    lv12 = Lvdt(75.0, 2.5, Adc(0.0, 5.0, 12))
    assert lv12.resolution() == pytest.approx(16 * CAL.lvdt["a8"].resolution(), rel=1e-3)
    x = np.linspace(-60, 60, 1001)
    err = np.abs(lv12.to_eng(*lv12.to_raw(x)) - x)
    assert err.max() <= lv12.resolution() * 1.001
    assert err.max() > 0.5 * lv12.resolution()  # the bound is tight


def test_drive_dac_clips():
    d = DriveDac(20.0)
    assert d.to_raw(50.0) == 32767 and d.to_raw(-50.0) == -32767
    assert d.to_eng(-32768) == pytest.approx(-20.0)


def test_actuator_scale_and_normalisation():
    sc = CAL.actuator["a8"]
    assert sc.eng(0.0) == pytest.approx(0.09712)
    assert sc.mm(sc.eng(12.3)) == pytest.approx(12.3)
    n = CAL.norm
    # ERRATA 11: 0.1 normalised = 1.85 % of design
    assert n.to_eng("pi_t", 0.1) == pytest.approx(4.0 * 1.0185)
    assert n.to_norm("a8", 0.09712 * 1.0185) == pytest.approx(0.1)
    assert n.to_norm("nh", 100.0) == 0.0
