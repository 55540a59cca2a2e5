"""The fault catalogue: stable codes, checks with reasons, TEST_CMD encode/decode through the DBC."""

from __future__ import annotations

import doctest
import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rig.faults as faults
from rig.errors import UsageError
from rig.faults import (
    BURST_MAX_MS,
    BURST_MIN_MS,
    CATALOGUE,
    FaultCatalogue,
    FaultRejected,
    FaultSpec,
    Target,
    TestCmdDecoder,
    decode_param_value,
    encode_clear,
    encode_clear_all,
    encode_param_value,
    encode_request,
    quantise_param_value,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def test_cmd():
    """TEST_CMD of both DBCs (the layouts must be the same)."""
    h = cantools.database.load_file(str(ROOT / "dbc" / "harness.dbc")).get_message_by_name("TEST_CMD")
    d = cantools.database.load_file(str(ROOT / "dbc" / "dcs.dbc")).get_message_by_name("TEST_CMD")
    return h, d


def through_dbc(msg, signals: dict) -> dict:
    """Encode as the sender's codec would (FRESHNESS/MAC zero here) and decode as the runtime does."""
    data = msg.encode({**signals, "FRESHNESS": 0, "MAC": 0}, strict=True)
    return msg.decode(data, decode_choices=False)


def test_doctests():
    assert doctest.testmod(faults).failed == 0


def test_codes_are_stable():
    # Codes are part of the bus protocol (TEST_CMD, PLANT_STATUS.FAULT_MASK): pin them.
    want = {
        ("loe", "actuator"): 1, ("lock", "actuator"): 2, ("hardover", "actuator"): 3,
        ("stuck", "actuator"): 4, ("drift", "actuator"): 5,
        ("bias", "sensor"): 8, ("drift", "sensor"): 9, ("stuck", "sensor"): 10, ("noise", "sensor"): 11,
        ("open", "sensor"): 12, ("short", "sensor"): 13, ("intermittent", "sensor"): 14,
        ("open_sec_a", "lvdt"): 15, ("open_sec_b", "lvdt"): 16,
        ("kill", "node"): 20, ("stop", "node"): 21, ("silence", "node"): 22, ("babble", "node"): 23,
        ("slot_slip", "node"): 24,
        ("drop", "bus"): 26, ("corrupt", "bus"): 27, ("delay", "bus"): 28, ("error_frames", "bus"): 29,
        ("bus_off", "bus"): 30,
    }
    got = {(f.name, f.kinds[0]): f.code for f in CATALOGUE.faults()}
    assert got == want
    targets = {t.name: t.code for t in CATALOGUE.targets()}
    assert targets == {"wf": 16, "a8": 17, "a125": 18, "nh": 32, "tc": 33, "p_hi": 34, "p_lo": 35,
                       "lvdt_wf": 36, "lvdt_a8": 37, "lvdt_a125": 38, "dcs": 64, "harness": 65}
    assert all(1 <= f.code < 32 for f in CATALOGUE.faults())  # one bit each in a 32-bit mask


def test_owners():
    assert {f.name for f in CATALOGUE.faults("node")} == {"kill", "stop", "silence", "babble", "slot_slip"}
    assert {f.name for f in CATALOGUE.faults("bus")} == {"drop", "corrupt", "delay", "error_frames", "bus_off"}
    assert len(CATALOGUE.faults("plant")) == 14


def test_shared_name_resolves_by_target_kind():
    assert CATALOGUE.fault("drift", CATALOGUE.target("a8")).code == 5
    assert CATALOGUE.fault("drift", CATALOGUE.target("nh")).code == 9
    assert CATALOGUE.fault("stuck", CATALOGUE.target("lvdt_a8")).code == 10
    assert CATALOGUE.resolve("stuck", "wf")[0].code == 4
    assert CATALOGUE.resolve(2, 17)[0].name == "lock"
    assert CATALOGUE.resolve("2", "17")[1].name == "a8"


def test_did_you_mean():
    with pytest.raises(FaultRejected, match=r"unknown fault 'lok' \(did you mean 'lock'\?\)") as e:
        CATALOGUE.request("lok", "a8")
    assert e.value.reason == "unknown_fault"
    assert isinstance(e.value, UsageError)
    with pytest.raises(FaultRejected, match=r"unknown target 'a88' \(did you mean 'a8'\?\)") as e:
        CATALOGUE.request("lock", "a88")
    assert e.value.reason == "unknown_target"


@pytest.mark.parametrize(
    "args, kw, reason, text",
    [
        (("loe", "nh", 0.5), {}, "wrong_target", "'loe' applies to actuator targets (wf, a8, a125), got 'nh' (sensor)"),
        (("open_sec_a", "nh"), {}, "wrong_target", "applies to lvdt targets"),
        (("loe", "a8"), {}, "missing_value", "loe on a8: value (effectiveness f) is required, expected 0 .. 1"),
        (("loe", "a8", 1.5), {}, "out_of_range", "loe on a8: value (effectiveness f): expected 0 .. 1, got 1.5"),
        (("loe", "a8", -0.1), {}, "out_of_range", "got -0.1"),
        (("loe", "a8", math.nan), {}, "out_of_range", "finite"),
        (("lock", "a8", 1.0), {}, "out_of_range", "lock on a8: takes no value"),
        (("hardover", "a8", 0.5), {}, "out_of_range", "expected one of -1, 1, got 0.5"),
        (("stuck", "a8", 0.5), {}, "out_of_range", "expected 0 .. 0.13107 m2, got 0.5"),
        (("bias", "nh", 1000.0), {}, "out_of_range", "expected -131.07 .. 131.07 %, got 1000"),
        (("noise", "p_hi", -1.0), {}, "out_of_range", "standard deviation"),
        (("intermittent", "nh", 10.0), {}, "out_of_range", "longest burst"),
        (("lock", "a8"), {"on_ms": 5.0, "off_ms": 100.0}, "bad_timing", "on_ms: expected a contact burst of 20 .. 60000 ms, got 5"),
        (("lock", "a8"), {"on_ms": 100.0, "off_ms": 61_000.0}, "bad_timing", "off_ms"),
        (("lock", "a8"), {"on_ms": 100.0}, "bad_timing", "both on_ms and off_ms"),
        (("lock", "a8"), {"duration_ms": -1.0}, "bad_timing", "duration"),
        (("lock", "a8"), {"start_s": -1.0}, "bad_timing", "start"),
    ],
)
def test_request_refusals(args, kw, reason, text):
    with pytest.raises(FaultRejected) as e:
        CATALOGUE.request(*args, **kw)
    assert e.value.reason == reason
    assert text in str(e.value)
    assert e.value.reason in faults.REASONS


def test_request_defaults_and_fiu_limits():
    r = CATALOGUE.request("hardover", "a125")
    assert r.value == 1.0
    r = CATALOGUE.request("intermittent", "tc")
    assert (r.value, r.value2) == (200.0, 20.0)
    r = CATALOGUE.request("stuck", "nh")
    assert r.value is None  # frozen at onset
    r = CATALOGUE.request("open", "p_lo", on_ms=BURST_MIN_MS, off_ms=BURST_MAX_MS, duration_ms=5000)
    assert r.intermittent and r.describe() == "open on p_lo: for 5000 ms, intermittent 20/60000 ms"


def test_catalogue_refuses_bad_entries():
    cat = FaultCatalogue()
    cat.add_target(Target("x", 16, "actuator"))
    cat.add_fault(FaultSpec("a", 1, "plant", ("actuator",), "doc"))
    with pytest.raises(ValueError, match="code 1 is taken"):
        cat.add_fault(FaultSpec("b", 1, "plant", ("actuator",), "doc"))
    with pytest.raises(ValueError, match="already defined for actuator"):
        cat.add_fault(FaultSpec("a", 2, "plant", ("actuator",), "doc"))
    with pytest.raises(ValueError, match="1..31"):
        cat.add_fault(FaultSpec("c", 32, "plant", ("actuator",), "doc"))
    with pytest.raises(ValueError, match="code 16 is taken"):
        cat.add_target(Target("y", 16, "sensor"))


def test_with_nodes_adds_node_targets():
    cat = CATALOGUE.with_nodes({"core": 1, "daq1": 2, "plant": 0})
    assert cat.target("core").code == 1 and cat.target(2).name == "daq1"
    assert cat.request("kill", "core").fault.code == 20
    with pytest.raises(FaultRejected, match="one-shot"):
        cat.request("kill", "core", duration_ms=100)
    with pytest.raises(FaultRejected):
        CATALOGUE.target("core")  # the shared catalogue is unchanged


def test_table_lists_every_fault_and_target():
    text = CATALOGUE.table()
    for f in CATALOGUE.faults():
        assert f" {f.name} " in text
    for t in CATALOGUE.targets():
        assert f" {t.name} " in text


# --------------------------------------------------------------------------- PARAM value codec


@pytest.mark.parametrize("x, exp, mant", [(0.0, 8, 0), (0.4, 5, 400), (1.0, 5, 1000), (2000.0, 8, 2000),
                                          (60000.0, 10, 600), (-0.004, 3, -400), (0.09712, 4, 971)])
def test_param_value_examples(x, exp, mant):
    assert encode_param_value(x) == (exp, mant)


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-2e9, max_value=2e9, allow_nan=False).filter(lambda x: x == 0 or abs(x) > 1e-6))
def test_param_value_round_trip_within_precision(x):
    exp, mant = encode_param_value(x)
    assert 0 <= exp <= 15 and -2048 <= mant <= 2047
    y = decode_param_value(exp, mant)
    step = 10.0 ** (exp - 8)
    assert abs(y - x) <= 0.5 * step * (1 + 1e-9)
    # finest exponent: one step finer would overflow the mantissa (or the exponent is already 0)
    if exp > 0 and x != 0:
        assert abs(round(x / 10.0 ** (exp - 9))) > 2047
    assert quantise_param_value(x) == y


def test_param_value_too_large_or_not_finite():
    with pytest.raises(FaultRejected, match="expected .value. <= 2047e7"):
        encode_param_value(3e10)
    with pytest.raises(FaultRejected):
        encode_param_value(math.inf)


# --------------------------------------------------------------------------- TEST_CMD frames


def test_encode_request_round_trip_through_both_dbcs(test_cmd):
    req = CATALOGUE.request("intermittent", "p_hi", 500.0, 40.0, duration_ms=10_000, on_ms=250, off_ms=750)
    frames = encode_request(req)
    assert [f["OP"] for f in frames] == [1] * 5 + [2]
    for msg in test_cmd:
        dec = TestCmdDecoder()
        results = [dec.feed(0.1 * i, through_dbc(msg, f)) for i, f in enumerate(frames)]
        assert [r.op for r in results] == ["param"] * 5 + ["inject"]
        got = results[-1].request
        assert got == req
        assert dec.pending == {}


def test_clear_and_clear_all_frames(test_cmd):
    msg = test_cmd[0]
    dec = TestCmdDecoder()
    spec, tgt = CATALOGUE.resolve("lock", "a8")
    r = dec.feed(0.0, through_dbc(msg, encode_clear(spec, tgt)))
    assert (r.op, r.fault.name, r.target.name) == ("clear", "lock", "a8")
    r = dec.feed(0.0, through_dbc(msg, encode_clear_all()))
    assert r.op == "clear_all" and r.ok


def test_decoder_accepts_choice_strings_and_named_values(test_cmd):
    msg = test_cmd[0]
    dec = TestCmdDecoder()
    for f in encode_request(CATALOGUE.request("loe", "a8", 0.25)):
        signals = msg.decode(msg.encode({**f, "FRESHNESS": 0, "MAC": 0}), decode_choices=True)
        r = dec.feed(0.0, signals)
    assert r.op == "inject" and r.request.value == 0.25


@pytest.mark.parametrize(
    "signals, status, reason",
    [
        ({"OP": 9}, "ok", "bad_op"),
        ({"OP": 0}, "ok", "bad_op"),
        ({"OP": 1, "PARAM": 9, "PARAM_EXP": 8, "PARAM_MANT": 1}, "ok", "bad_param"),
        ({"OP": 2, "FAULT": 7, "TARGET": 17}, "ok", "unknown_fault"),
        ({"OP": 2, "FAULT": 200, "TARGET": 17}, "ok", "unknown_fault"),
        ({"OP": 2, "FAULT": 2, "TARGET": 99}, "ok", "unknown_target"),
        ({"OP": 2, "FAULT": 1, "TARGET": 32}, "ok", "wrong_target"),
        ({"OP": 2, "FAULT": 1, "TARGET": 17}, "ok", "missing_value"),
        ({"OP": 3, "CLR_FAULT": 99, "CLR_TARGET": 17}, "ok", "unknown_fault"),
        ({"OP": 2, "FAULT": 2, "TARGET": 17}, "auth", "bad_status"),
        ({"OP": 2, "FAULT": 2, "TARGET": 17}, "replay", "bad_status"),
        ({"OP": 4}, "crc", "bad_status"),
    ],
)
def test_decoder_refusals(signals, status, reason):
    r = TestCmdDecoder().feed(0.0, signals, status)
    assert not r.ok and r.reason == reason and r.message


def test_out_of_range_param_value_refused_at_inject(test_cmd):
    msg = test_cmd[0]
    dec = TestCmdDecoder()
    exp, mant = encode_param_value(1.5)
    assert dec.feed(0.0, through_dbc(msg, {"OP": 1, "PARAM": 0, "PARAM_EXP": exp, "PARAM_MANT": mant})).ok
    r = dec.feed(0.01, through_dbc(msg, {"OP": 2, "FAULT": 1, "TARGET": 17}))
    assert (r.ok, r.reason) == (False, "out_of_range")
    assert dec.pending == {}  # refused INJECT consumes its parameters


def test_stale_params_are_dropped():
    dec = TestCmdDecoder(param_timeout_s=1.0)
    exp, mant = encode_param_value(0.5)
    dec.feed(0.0, {"OP": 1, "PARAM": 0, "PARAM_EXP": exp, "PARAM_MANT": mant})
    r = dec.feed(2.0, {"OP": 2, "FAULT": 1, "TARGET": 17})
    assert r.reason == "missing_value" and dec.stale_params == 1


def test_foreign_faults_are_flagged_without_target_checks():
    dec = TestCmdDecoder(owners=("plant",))
    r = dec.feed(0.0, {"OP": 2, "FAULT": 20, "TARGET": 3})  # kill node 3: not the plant's
    assert r.ok and r.foreign and r.fault.name == "kill"
    r = dec.feed(0.0, {"OP": 3, "CLR_FAULT": 26, "CLR_TARGET": 64})
    assert r.ok and r.foreign
    r = TestCmdDecoder().feed(0.0, {"OP": 2, "FAULT": 20, "TARGET": 3})
    assert r.reason == "unknown_target"  # a receiver that checks everything


# --------------------------------------------------------------------------- profile and router


def test_the_generic_profile_gives_node_and_bus_faults_only():
    from rig import profile

    cat = faults.catalogue(profile.GENERIC)
    assert {f.owner for f in cat.faults()} == {"node", "bus"}
    assert [t.name for t in cat.targets()] == ["dcs", "harness"]
    with pytest.raises(FaultRejected, match="unknown target 'a8'"):
        cat.request("lock", "a8")


def test_the_installed_profile_brings_the_plant_faults_and_targets():
    cat = faults.catalogue()
    assert cat is CATALOGUE
    assert [(f.name, f.code) for f in cat.faults("plant")][:3] == [("loe", 1), ("lock", 2), ("hardover", 3)]
    assert [t.name for t in cat.targets("actuator")] == ["wf", "a8", "a125"]
    assert [f.code for f in cat.faults()] == sorted(f.code for f in cat.faults())


class _Node:
    def __init__(self, node_id, buses, impl="toy:Toy"):
        self.node_id, self.buses, self.impl = node_id, buses, impl


def _router(named_bus):
    from rig.faults.route import Router
    from rig.profile import Profile

    prof = Profile(name="t", plant_impls=("toy:Plant",), plant_test_bus=lambda cfg: named_bus)
    cfg = type("Cfg", (), {"path": "rig.toml", "bus": {"net": None, "wires": None, "spare": None},
                           "nodes": {"ctl": _Node(1, ["net", "wires"]), "sim": _Node(0, ["spare", "wires"], "toy:Plant")}})()
    return Router(cfg, has_test_cmd=lambda bus: bus != "spare" or named_bus == "spare", scheduled_bus="net", profile=prof)


def test_the_plant_bus_comes_from_the_plant_node():
    r = _router("wires")
    assert r.plant_node() == "sim" and r.plant_bus() == "wires"
    assert _router("elsewhere").plant_bus() == "wires"  # not on the named bus: the first with TEST_CMD
    assert _router("spare").plant_bus() == "spare"
    assert r.clear_all_buses() == ["wires", "net"]


def test_routes_on_a_rig():
    r = _router("wires")
    cat = FaultCatalogue(faults.NODE_FAULTS + faults.BUS_FAULTS, [Target("net", 64, "bus")]).with_nodes(
        {"ctl": 1, "sim": 0}, unscheduled=True)
    assert (r.route(cat.request("silence", "ctl")).path, r.route(cat.request("silence", "ctl")).bus) == ("runtime", "net")
    assert r.route(cat.request("bus_off", "ctl")).bus == "net"
    assert r.route(cat.request("kill", "sim")).bus is None
    with pytest.raises(UsageError, match="only on the schedule"):
        r.check(cat.request("silence", "sim"), backend=lambda bus: "rigbus")
    with pytest.raises(UsageError, match="bus net is udp: not available there"):
        r.check(cat.request("drop", "net", 5.0), backend=lambda bus: "udp")
