"""DAQ nodes: conversions through the shared calibration, each validation, filter, staleness.

Raw harness frames are made with the same calibration the plant uses (to_raw), fed to the node
with time as an input, and its DCS frames are encoded through the DBC.
"""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.calibration import HarnessCalibration
from nodes.daq import STATUS_CODES, DaqNode, DaqParams
from rig.config import load_config
from rig.dbc import Codec
from rig.errors import ConfigError
from rig.node import Rx

ROOT = Path(__file__).resolve().parents[2]
CFG = load_config(ROOT / "config" / "rig.toml")
CAL = HarnessCalibration.from_config(CFG)
DCS = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
P: DaqParams = CFG.daq
DT = 0.002  # harness I/O period and node step
CODE = {v: k for k, v in STATUS_CODES.items()}


class Harness:
    """Feeds one DAQ node raw frames made with the calibration; one frame per message per step."""

    def __init__(self, role: str):
        self.node = DaqNode("daq", CFG, role=role)
        self.t = 0.0
        self.counters = {"HS_SPEED": 0, "HS_PRESS": 0}
        self.out = None

    def frame(self, name: str, signals: dict, status: str = "ok", counter: int | None = None) -> Rx:
        c = self.counters[name] if counter is None else counter
        if counter is None:
            self.counters[name] = (c + 1) % 256
        return Rx(self.t, "harness", name, {"COUNTER": c, **signals}, status)

    def step(self, rxs=()) -> dict:
        out = self.node.step(self.t, list(rxs))
        assert len(out) == 1
        DCS.encode(out[0].name, out[0].signals)  # every signal exists and encodes
        self.out = dict(out[0].signals)
        self.t = round(self.t + DT, 9)
        return self.out

    def spool(self, nh_pct: float = 100.0, raw: int | None = None, **kw) -> dict:
        r = CAL.nh.to_raw(nh_pct) if raw is None else raw
        return self.step([self.frame("HS_SPEED", {"NH_FREQ_RAW": r, "TC_RAW": CAL.tc.to_raw(1050.0)}, **kw)])

    def gas(self, p_in=1000.0, p_out=250.0, t_k=1050.0, hi_raw=None, lo_raw=None, tc_raw=None, **kw) -> dict:
        hi = CAL.p_hi.to_raw(p_in) if hi_raw is None else hi_raw
        lo = CAL.p_lo.to_raw(p_out) if lo_raw is None else lo_raw
        tc = CAL.tc.to_raw(t_k) if tc_raw is None else tc_raw
        return self.step([self.frame("HS_PRESS", {"P_HI_RAW": hi, "P_LO_RAW": lo}, **kw),
                          self.frame("HS_SPEED", {"NH_FREQ_RAW": CAL.nh.to_raw(100.0), "TC_RAW": tc})])

    def settle(self, n: int, fn, **kw) -> dict:
        for _ in range(n):
            out = fn(**kw)
        return out


def steps(ms: float) -> int:
    return int(round(ms / (DT * 1e3)))


# ------------------------------------------------------------------------------ tables
def test_status_codes_are_the_dbc_val_tables():
    db = cantools.database.load_file(str(ROOT / "dbc" / "dcs.dbc"))
    for msg, sig in (("DAQ_SPOOL", "NH_STATUS"), ("DAQ_GASPATH", "PI_T_STATUS")):
        choices = {str(v): k for k, v in db.get_message_by_name(msg).get_signal_by_name(sig).choices.items()}
        assert choices == STATUS_CODES


def test_unknown_role_and_args_are_config_errors():
    with pytest.raises(ConfigError, match="role"):
        DaqNode.from_config("daq1", CFG, role="speed")
    with pytest.raises(ConfigError, match="unknown key 'rol'"):
        DaqNode.from_config("daq1", CFG, rol="spool")


def test_subscriptions():
    assert DaqNode("d", CFG, role="spool").subscriptions == {"harness": ["HS_SPEED"]}
    assert set(DaqNode("d", CFG, role="gaspath").subscriptions["harness"]) == {"HS_PRESS", "HS_SPEED"}


# ------------------------------------------------------------------------------ conversions
@settings(max_examples=25, deadline=None)
@given(st.floats(min_value=45.0, max_value=112.0))
def test_spool_speed_conversion(nh):
    h = Harness("spool")
    out = h.settle(steps(P.recover_ms) + 30, h.spool, nh_pct=nh)
    assert out["NH_VALID"] == 1 and CODE[out["NH_STATUS"]] == "ok"
    assert abs(out["NH_PCT"] - nh) <= CAL.nh.resolution(nh) + 1e-9


@settings(max_examples=25, deadline=None)
@given(st.floats(min_value=400.0, max_value=2000.0), st.floats(min_value=100.0, max_value=500.0),
       st.floats(min_value=500.0, max_value=1300.0))
def test_gas_path_conversion(p_in, p_out, t_k):
    pi = p_in / p_out
    if not P.pi_t.range[0] <= pi <= P.pi_t.range[1]:
        return
    h = Harness("gaspath")
    out = h.settle(steps(P.recover_ms) + 30, h.gas, p_in=p_in, p_out=p_out, t_k=t_k)
    assert out["PI_T_VALID"] == 1 and CODE[out["PI_T_STATUS"]] == "ok"
    # first-order error bound of the ratio from the two transducers' half-count resolutions
    tol = pi * (CAL.p_hi.resolution() / p_in + CAL.p_lo.resolution() / p_out) + 1e-9
    assert abs(out["PI_T"] - pi) <= tol
    assert abs(out["P_IN_KPA"] - p_in) <= CAL.p_hi.resolution() + 1e-9
    assert abs(out["T_GAS_K"] - t_k) <= CAL.tc.resolution(t_k) + 1e-6


def test_sample_seq_is_the_harness_counter_used():
    h = Harness("spool")
    h.counters["HS_SPEED"] = 250
    for k in range(10):
        out = h.spool(nh_pct=100.0)
        assert out["SAMPLE_SEQ"] == (250 + k) % 256
    g = Harness("gaspath")
    g.counters["HS_PRESS"] = 17
    g.counters["HS_SPEED"] = 200
    assert g.gas()["SAMPLE_SEQ"] == 17


# ------------------------------------------------------------------------------ init, range, rate
def test_init_until_recover_time_of_good_samples():
    h = Harness("spool")
    n = steps(P.recover_ms)
    for _ in range(n):
        out = h.spool(nh_pct=100.0)
        assert out["NH_VALID"] == 0 and CODE[out["NH_STATUS"]] == "init"
    out = h.spool(nh_pct=100.0)
    assert out["NH_VALID"] == 1 and CODE[out["NH_STATUS"]] == "ok"


def test_range_is_bridged_then_confirmed_then_recovers():
    h = Harness("spool")
    h.settle(steps(P.recover_ms) + 5, h.spool, nh_pct=100.0)
    good = h.out["NH_PCT"]
    hi = P.nh.range[1] + 2.0
    # a single out-of-range sample: bridged, value held
    out = h.spool(nh_pct=hi)
    assert out["NH_VALID"] == 1 and CODE[out["NH_STATUS"]] == "filtered" and out["NH_PCT"] == good
    h.settle(2, h.spool, nh_pct=100.0)
    assert CODE[h.out["NH_STATUS"]] == "ok"
    # persistent: confirmed after confirm_ms (first bad sample at time t0, confirmed at t0 + confirm)
    n = steps(P.confirm_ms)
    for k in range(n):
        out = h.spool(nh_pct=hi)
        assert out["NH_VALID"] == 1, k
    out = h.spool(nh_pct=hi)
    assert out["NH_VALID"] == 0 and CODE[out["NH_STATUS"]] == "range"
    # back in range: recover_ms of good samples before VALID returns
    for _ in range(steps(P.recover_ms)):
        out = h.spool(nh_pct=100.0)
        assert out["NH_VALID"] == 0 and CODE[out["NH_STATUS"]] == "range"
    out = h.spool(nh_pct=100.0)
    assert out["NH_VALID"] == 1 and abs(out["NH_PCT"] - 100.0) < 0.01


def test_low_range_and_pi_t_range():
    h = Harness("spool")
    h.settle(steps(P.recover_ms) + 1, h.spool, nh_pct=100.0)
    # slow enough to pass the rate check, then below range
    nh = 100.0
    while nh > P.nh.range[0] - 1.0:
        nh -= 0.5
        h.spool(nh_pct=nh)
    out = h.settle(steps(P.confirm_ms) + 1, h.spool, nh_pct=nh)
    assert CODE[out["NH_STATUS"]] == "range" and out["NH_VALID"] == 0
    g = Harness("gaspath")
    g.settle(steps(P.recover_ms) + 1, g.gas)
    # both pressures plausible, their ratio not (p_out at the top of its range, p_in at the bottom)
    out = g.settle(steps(P.confirm_ms) + 3, g.gas, p_in=P.p_hi.range[0] + 10.0, p_out=P.p_lo.range[1] - 10.0)
    assert CODE[out["PI_T_STATUS"]] in ("range", "rate") and out["PI_T_VALID"] == 0


def test_rate_spike_is_rejected_and_a_fast_ramp_confirmed():
    h = Harness("spool")
    h.settle(steps(P.recover_ms) + 10, h.spool, nh_pct=100.0)
    good = h.out["NH_PCT"]
    jump = P.nh.max_rate_per_s * DT * 3.0  # three times the plausible change in one sample, in range
    out = h.spool(nh_pct=100.0 + jump)
    assert CODE[out["NH_STATUS"]] == "filtered" and out["NH_VALID"] == 1 and out["NH_PCT"] == good
    h.settle(3, h.spool, nh_pct=100.0)
    assert CODE[h.out["NH_STATUS"]] == "ok"
    assert h.node.nh.counts["rate"] >= 1
    # a ramp at twice the plausible rate: every sample fails, confirmed after confirm_ms
    nh = 60.0
    h2 = Harness("spool")
    h2.settle(steps(P.recover_ms) + 2, h2.spool, nh_pct=nh)
    for _ in range(steps(P.confirm_ms) + 1):
        nh += 2.0 * P.nh.max_rate_per_s * DT
        out = h2.spool(nh_pct=nh)
    assert CODE[out["NH_STATUS"]] == "rate" and out["NH_VALID"] == 0
    # within the plausible rate it is accepted
    h3 = Harness("spool")
    h3.settle(steps(P.recover_ms) + 2, h3.spool, nh_pct=60.0)
    nh = 60.0
    for _ in range(50):
        nh += 0.5 * P.nh.max_rate_per_s * DT
        out = h3.spool(nh_pct=nh)
        assert out["NH_VALID"] == 1 and CODE[out["NH_STATUS"]] == "ok"


# ------------------------------------------------------------------------------ open, short
@pytest.mark.parametrize("which,raw,code", [("nh", "rail", "open"), ("nh", 0, "short"),
                                            ("p_hi", "rail", "open"), ("p_lo", 0, "short")])
def test_open_and_short(which, raw, code):
    role = "spool" if which == "nh" else "gaspath"
    h = Harness(role)
    fn = h.spool if role == "spool" else h.gas
    h.settle(steps(P.recover_ms) + 2, fn)
    adc = {"nh": CAL.nh.adc, "p_hi": CAL.p_hi.adc, "p_lo": CAL.p_lo.adc}[which]
    r = adc.rail if raw == "rail" else raw
    kw = {"nh": {"raw": r}, "p_hi": {"hi_raw": r}, "p_lo": {"lo_raw": r}}[which]
    valid, status = ("NH_VALID", "NH_STATUS") if role == "spool" else ("PI_T_VALID", "PI_T_STATUS")
    out = fn(**kw)
    assert CODE[out[status]] == "filtered" and out[valid] == 1
    out = h.settle(steps(P.confirm_ms), fn, **kw)
    assert CODE[out[status]] == code and out[valid] == 0
    if which == "p_hi":
        assert out["P_IN_KPA"] == 0.0  # no validity bit on the bus: 0 marks it invalid


def test_thermocouple_open_is_zero_and_does_not_touch_pi_t():
    g = Harness("gaspath")
    g.settle(steps(P.recover_ms) + 2, g.gas)
    out = g.settle(steps(P.confirm_ms) + 1, g.gas, tc_raw=CAL.tc.adc.rail)
    assert out["T_GAS_K"] == 0.0
    assert out["PI_T_VALID"] == 1 and CODE[out["PI_T_STATUS"]] == "ok"
    assert g.node.status()["channels"]["t_gas"]["status"] == "open"


# ------------------------------------------------------------------------------ staleness
def test_no_frames_is_stale_at_once_after_stale_ms():
    h = Harness("spool")
    h.settle(steps(P.recover_ms) + 2, h.spool, nh_pct=100.0)
    t_last = h.t - DT
    while h.t - t_last <= P.stale_ms * 1e-3 + 1e-9:
        out = h.step([])
        assert out["NH_VALID"] == 1
    out = h.step([])
    assert out["NH_VALID"] == 0 and CODE[out["NH_STATUS"]] == "stale"
    out = h.settle(steps(P.recover_ms) + 1, h.spool, nh_pct=100.0)
    assert out["NH_VALID"] == 1


def test_frozen_alive_counter_is_stale():
    h = Harness("spool")
    h.settle(steps(P.recover_ms) + 2, h.spool, nh_pct=100.0)
    c = h.counters["HS_SPEED"]
    out = h.settle(steps(P.stale_ms) + 2, h.spool, nh_pct=100.0, counter=c)
    assert CODE[out["NH_STATUS"]] == "stale" and out["NH_VALID"] == 0
    assert h.node.status()["frames"]["HS_SPEED"]["repeats"] >= steps(P.stale_ms)


def test_frames_failing_e2e_are_not_used():
    h = Harness("spool")
    h.settle(steps(P.recover_ms) + 2, h.spool, nh_pct=100.0)
    out = h.settle(steps(P.stale_ms) + 2, h.spool, nh_pct=90.0, status="counter")
    assert CODE[out["NH_STATUS"]] == "stale"
    assert h.node.status()["frames"]["HS_SPEED"]["bad"] >= steps(P.stale_ms)


def test_never_any_frame_goes_stale_after_start():
    h = Harness("gaspath")
    for _ in range(steps(P.stale_ms)):
        out = h.step([])
        assert CODE[out["PI_T_STATUS"]] == "init"
    out = h.settle(3, h.step)
    assert CODE[out["PI_T_STATUS"]] == "stale" and out["PI_T_VALID"] == 0


# ------------------------------------------------------------------------------ filter
def test_first_order_filter_of_good_samples():
    h = Harness("spool")
    h.settle(steps(P.recover_ms) + 2, h.spool, nh_pct=100.0)
    y0 = h.out["NH_PCT"]
    target = 100.5  # within the rate limit for one sample
    x = CAL.nh.to_eng(CAL.nh.to_raw(target))
    tau = P.nh.filter_tau_ms * 1e-3
    y = y0
    for _ in range(5):
        out = h.spool(nh_pct=target)
        y = y + (1.0 - math.exp(-DT / tau)) * (x - y)
        assert out["NH_PCT"] == pytest.approx(y, abs=1e-9)
    assert out["NH_PCT"] < x


def test_plant_frames_round_trip():
    """Frames from the real plant node (noise on), through the harness DBC, into both DAQ nodes."""
    from nodes.plant.node import PlantNode
    from rig.dbc import RxTracker

    harness = Codec(ROOT / "dbc" / "harness.dbc", "harness")
    tracker = RxTracker(harness, ["HS_SPEED", "HS_PRESS"])
    plant = PlantNode("plant", CFG.plant)
    d1, d2 = DaqNode("daq1", CFG, role="spool"), DaqNode("daq2", CFG, role="gaspath")
    pending: list = []
    inbox: list[Rx] = []
    out1 = out2 = None
    for k in range(400):  # plant at 1 kHz, DAQ nodes at 500 Hz, frames delivered 1 ms after sending
        t = k * 1e-3
        for msg in pending:
            dec = tracker.update(msg.timestamp, msg)
            inbox.append(Rx(msg.timestamp, "harness", dec.name, dec.signals, dec.status, msg))
        pending = [harness.encode(tx.name, tx.signals, timestamp=t) for tx in plant.step(t, [])
                   if tx.name in ("HS_SPEED", "HS_PRESS")]
        if k % 2 == 1:
            out1 = d1.step(t, [r for r in inbox if r.name == "HS_SPEED"])[0].signals
            out2 = d2.step(t, inbox)[0].signals
            inbox = []
    # against the plant's sensor outputs before the wire (lagged true values; the undriven
    # actuators drift on their null bias, so the engine is not at design)
    ch = plant.channels
    assert out1["NH_VALID"] == 1 and abs(out1["NH_PCT"] - ch["nh"].y) < 0.1
    assert out2["PI_T_VALID"] == 1 and abs(out2["PI_T"] - ch["p_hi"].y / ch["p_lo"].y) < 0.01
    assert abs(out2["P_IN_KPA"] - ch["p_hi"].y) < 2.0
    assert abs(out2["T_GAS_K"] - ch["tc"].y) < 2.0
    assert d1.status()["channels"]["nh"]["confirmed"] == 0
    assert d2.status()["channels"]["pi_t"]["confirmed"] == 0
