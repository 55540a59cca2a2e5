"""Scenario checks evaluated on a hand-made trace: span, and the bounded lost-slot and membership
checks (exact by default, a fraction of the run when ``max_frac`` is set)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rig import scenario as scn
from rig.config import Where, load_dataclass
from rig.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def check(**kw) -> scn.Check:
    return load_dataclass(scn.Check, kw, Where("t.toml"))


def trace(refs: int = 100, missing_every: int = 0, a8=None) -> scn.Trace:
    tr = scn.Trace({}, {"a8": 0.09712, "nh": 100.0, "pi_t": 4.0, "wf": 1.0, "a125": 0.0137}, member_ids=(1, 2, 3))
    full = 0b1110
    ts = [0.01 * k for k in range(refs)]
    vs = [{"MEMBERSHIP": full & ~0b100 if missing_every and k % missing_every == 0 else full} for k in range(refs)]
    tr.series["REF"] = (ts, vs)
    if a8 is not None:
        tr.series["ACT_A8_STATUS"] = ([t for t, _ in a8], [{"POSITION": v} for _, v in a8])
    return tr


SC = scn.load_scenario(ROOT / "config" / "scenarios" / "fig13-a8-locked.toml")


def metrics(lost: dict[str, int]) -> tuple[dict, dict]:
    return {n: {"lost_slots": 0} for n in lost}, {n: {"lost_slots": v} for n, v in lost.items()}


def test_lost_slots_exact_by_default_and_bounded_by_fraction():
    tr = trace(refs=100)  # 100 REFs x 3 members = 300 slots
    m0, m1 = metrics({"daq1": 2, "act_wf": 1})
    exact = scn.evaluate(check(kind="no_lost_slots"), tr, SC, m0, m1)
    assert not exact.passed and exact.value["lost_slots"] == 3
    ok = scn.evaluate(check(kind="no_lost_slots", max_frac=0.01), tr, SC, m0, m1)
    assert ok.passed and ok.value["of"] == 300 and ok.value["pct"] == 1.0
    m0, m1 = metrics({"daq1": 4})
    assert not scn.evaluate(check(kind="no_lost_slots", max_frac=0.01), tr, SC, m0, m1).passed


def test_membership_fraction():
    tr = trace(refs=100, missing_every=25)  # 4 of 100 REFs miss daq2's bit
    assert not scn.evaluate(check(kind="full_membership"), tr, SC, {}, {}).passed
    r = scn.evaluate(check(kind="full_membership", max_frac=0.05), tr, SC, {}, {})
    assert r.passed and r.value == {"refs": 100, "incomplete": 4, "pct": 4.0}
    assert not scn.evaluate(check(kind="full_membership", max_frac=0.03), tr, SC, {}, {}).passed
    # no REF at all never passes
    assert not scn.evaluate(check(kind="full_membership", max_frac=0.5), trace(refs=0), SC, {}, {}).passed


def test_span_measures_movement_not_position():
    design = 0.09712
    # parked 0.15 % off design, then still: the band would fail, the span passes
    off = [(0.01 * k, design * (1 - 0.0015) + (1e-6 if k % 2 else 0.0)) for k in range(100)]
    r = scn.evaluate(check(kind="span", signal="a8", max_span=0.1), trace(a8=off), SC, {}, {})
    assert r.passed and r.value["span"] < 0.01
    assert not scn.evaluate(check(kind="band", signal="a8", lo=-0.1, hi=0.1), trace(a8=off), SC, {}, {}).passed
    # moving by 0.3 % after from_s fails; before from_s it does not count
    moving = [(0.01 * k, design * (1 + (0.003 if k > 60 else 0.0))) for k in range(100)]
    r = scn.evaluate(check(kind="span", signal="a8", max_span=0.1, from_s=0.2), trace(a8=moving), SC, {}, {})
    assert not r.passed and r.value["span"] == pytest.approx(0.3, abs=1e-6)
    r = scn.evaluate(check(kind="span", signal="a8", max_span=0.1, to_s=0.5), trace(a8=moving), SC, {}, {})
    assert r.passed


def test_span_needs_a_positive_bound():
    with pytest.raises(ConfigError, match=r"t\.toml: max_span: expected a positive number for a span check, got 0\.0"):
        check(kind="span", signal="a8")


def test_shipped_fig13_scenarios_use_the_bounded_checks():
    for name in ("fig13-fault-free", "fig13-a8-locked"):
        sc = scn.load_scenario(ROOT / "config" / "scenarios" / f"{name}.toml")
        kinds = {c.kind: c for c in sc.checks}
        assert kinds["no_lost_slots"].max_frac == 0.02 and kinds["full_membership"].max_frac == 0.05
        assert not math.isinf(kinds["no_lost_slots"].max_frac)
    assert np.isclose(next(c for c in SC.checks if c.kind == "span").from_s, 0.55)


def test_figures_of_a_step_and_the_action_frames():
    """The steady-state table and the settling time of pi_t (smoothed like the scenario's settle
    check), on a made-up first-order step of +1.85 % at the scenario's setpoint."""
    t_sp = scn.first_setpoint_s(SC)
    tr = trace(refs=0)
    ts = [0.01 * k for k in range(int(SC.scenario.duration_s * 100) + 1)]
    pi = [4.0 * (1.0 + (0.0185 * (1.0 - math.exp(-(t - t_sp) / 0.3)) if t >= t_sp else 0.0)) for t in ts]
    tr.series["DAQ_GASPATH"] = (ts, [{"PI_T": v, "PI_T_VALID": 1} for v in pi])
    fig = scn.compute_figures(tr, SC)
    assert fig["steady_state_pct"]["pi_t"] == pytest.approx(1.85, abs=1e-3)
    assert fig["steady_state_pct"]["a8"] is None  # no samples
    assert 0.3 < fig["pi_t_settling_time_s"] < 1.5
    # a sample its DAQ node flagged invalid is not a measurement
    tr.series["DAQ_GASPATH"][1][-1]["PI_T_VALID"] = 0
    assert len(tr.signal("pi_t")[0]) == len(ts) - 1
    setpoint = next(a for a in SC.actions if a.setpoint is not None)
    assert scn.action_signals(setpoint) == [{"CMD": 1, "SP_NH_DPCT": setpoint.setpoint.get("nh_pct", 0.0),
                                             "SP_PI_T_DPCT": setpoint.setpoint["pi_t_pct"]}]


def test_scenario_commands_are_checked_against_the_profile():
    from rig.scenario.spec import Action

    with pytest.raises(ConfigError, match=r'law: expected one of "lqr", "smc", "ca", "asmc", got "smcc" \(did you mean "smc"\?\)'):
        load_dataclass(Action, {"at_s": 1.0, "law": "smcc"}, Where("t.toml"))
    with pytest.raises(ConfigError, match=r"fhat\.a9: unknown actuator \(expected wf, a8 or a125\)"):
        load_dataclass(Action, {"at_s": 1.0, "fhat": {"a9": 0.5}}, Where("t.toml"))
    with pytest.raises(ConfigError, match=r"setpoint\.nh: unknown key \(expected nh_pct or pi_t_pct\)"):
        load_dataclass(Action, {"at_s": 1.0, "setpoint": {"nh": 1.0}}, Where("t.toml"))
    with pytest.raises(ConfigError, match=r'fhat: expected "observer" or a table like \{ a8 = 0.4 \}'):
        load_dataclass(Action, {"at_s": 1.0, "fhat": "obs"}, Where("t.toml"))
