"""The core control node fed decoded frames by hand, with time as an input.

Its inputs are what the runtime gives it: DAQ_SPOOL, DAQ_GASPATH, ACT_*_STATUS and REF as
decoded Rx (status "ok" unless a test says otherwise), MON_CMD with the SecOC status the runtime
found. Its outputs are encoded through the DBC in every step.
"""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import pytest

from nodes.core.modes import CMD_RESULTS, MODES
from nodes.core.node import CoreNode
from rig.config import load_config
from rig.dbc import Codec
from rig.node import Rx

ROOT = Path(__file__).resolve().parents[2]
CFG = load_config(ROOT / "config" / "rig.toml")
DCS = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
DB = cantools.database.load_file(str(ROOT / "dbc" / "dcs.dbc"))
E = CFG.plant.engine
DESIGN = {"wf": E.wf_design_kg_s, "a8": E.a8_design_m2, "a125": E.a125_design_m2}
UNIT = CFG.controller.norm_unit_pct / 100.0
PC = CFG.core
#: the core's step as config/rig.toml runs it (one control update per step)
DT = 1.0 / CFG.nodes["core"].rate_hz


def choices(msg: str, sig: str) -> dict[int, str]:
    return {k: str(v) for k, v in DB.get_message_by_name(msg).get_signal_by_name(sig).choices.items()}


RESULT = choices("CORE_STATUS", "CMD_RESULT")
MODE = choices("CORE_STATUS", "MODE")
LAW = choices("CORE_STATUS", "LAW")


class Feed:
    """Drives one CoreNode: sensor and actuator frames every 10 ms, commands when asked."""

    def __init__(self, positions=None, nh_pct=100.0, pi_t=None, dt=None):
        self.node = CoreNode("core", CFG)
        self.dt = DT if dt is None else dt
        self.t = 0.0
        self.k = 0
        self.nh = nh_pct
        self.pi_t = E.pi_t_design if pi_t is None else pi_t
        self.nh_valid = 1
        self.pi_valid = 1
        self.daq = True
        self.acts = True
        self.pos = dict(DESIGN if positions is None else positions)
        self.health = {a: 0 for a in DESIGN}
        self.extra: list[Rx] = []
        self.out: dict[str, dict] = {}
        self.history: list[dict] = []
        self.fresh = 0x40

    def periodic(self) -> list[Rx]:
        rx = []
        if self.k % max(1, round(0.010 / self.dt)) == 0:
            if self.daq:
                rx.append(Rx(self.t, "dcs", "DAQ_SPOOL", {"NH_VALID": self.nh_valid, "NH_STATUS": 0 if self.nh_valid else 1,
                                                           "NH_PCT": self.nh, "SAMPLE_SEQ": 0, "COUNTER": 0, "CRC": 0}))
                rx.append(Rx(self.t, "dcs", "DAQ_GASPATH", {"PI_T_VALID": self.pi_valid, "PI_T_STATUS": 0 if self.pi_valid else 1,
                                                             "PI_T": self.pi_t, "P_IN_KPA": 1000.0, "T_GAS_K": 1050.0,
                                                             "SAMPLE_SEQ": 0, "COUNTER": 0, "CRC": 0}))
            if self.acts:
                for a in DESIGN:
                    rx.append(Rx(self.t, "dcs", f"ACT_{a.upper()}_STATUS",
                                 {"HEALTH": self.health[a], "POSITION": self.pos[a], "DEMAND": self.pos[a], "DRIVE_MA": 0.0}))
            rx.append(Rx(self.t, "dcs", "REF", {"MASTER_ID": 1, "CYCLE_COUNT": 0, "GAP": 0, "MEMBERSHIP": 0b1111110}))
        return rx

    def step(self) -> dict[str, dict]:
        rx = self.periodic() + self.extra
        self.extra = []
        out = self.node.step(self.t, rx)
        assert [o.name for o in out] == ["CORE_DEMAND", "CORE_STATUS", "CORE_SMC"]
        for o in out:
            DCS.encode(o.name, o.signals)
        self.out = {o.name: dict(o.signals) for o in out}
        self.history.append({"t": self.t, **{o.name: dict(o.signals) for o in out}})
        self.t = round(self.t + self.dt, 9)
        self.k += 1
        return self.out

    def run(self, seconds: float) -> dict[str, dict]:
        for _ in range(int(round(seconds / self.dt))):
            self.step()
        return self.out

    def cmd(self, status: str = "ok", **signals) -> int:
        """Queue a MON_CMD for the next step; returns its CMD_SEQ (low 4 bits of FRESHNESS)."""
        self.fresh = (self.fresh + 1) % 256
        self.extra.append(Rx(self.t, "dcs", "MON_CMD", {"FRESHNESS": self.fresh, "MAC": 0, **signals}, status))
        return self.fresh & 0xF

    def setpoint(self, nh=0.0, pi_t=0.0, status="ok") -> int:
        return self.cmd(status, CMD=1, SP_NH_DPCT=nh, SP_PI_T_DPCT=pi_t)

    def answers(self) -> list[tuple[int, str]]:
        """Distinct (CMD_SEQ, CMD_RESULT) as shown in CORE_STATUS over time."""
        seen = []
        for h in self.history:
            st = h["CORE_STATUS"]
            a = (st["CMD_SEQ"], RESULT[st["CMD_RESULT"]])
            if a[1] != "none" and (not seen or seen[-1] != a):
                seen.append(a)
        return seen

    def demand(self) -> dict[str, float]:
        d = self.out["CORE_DEMAND"]
        return {"wf": d["WF_DEMAND"], "a8": d["A8_DEMAND"], "a125": d["A125_DEMAND"]}


def mode(out) -> str:
    return MODE[out["CORE_STATUS"]["MODE"]]


# ------------------------------------------------------------------------------ tables
def test_code_tables_are_the_dbcs():
    assert set(CMD_RESULTS) <= set(RESULT.values())
    assert set(MODES) <= set(MODE.values())
    assert choices("CORE_DEMAND", "MODE") == MODE
    assert choices("MON_CMD", "LAW") == LAW


def test_subscriptions_cover_the_inputs():
    subs = set(CoreNode.subscriptions["dcs"])
    assert subs == {"REF", "DAQ_SPOOL", "DAQ_GASPATH", "ACT_WF_STATUS", "ACT_A8_STATUS", "ACT_A125_STATUS", "MON_CMD"}


# ------------------------------------------------------------------------------ start
def test_init_until_every_input_then_bumpless_start():
    pos = {"wf": 1.031, "a8": 0.0991, "a125": 0.0131}  # not at design
    f = Feed(positions=pos)
    f.acts = False
    out = f.run(0.2)
    assert mode(out) == "init" and MODE[out["CORE_DEMAND"]["MODE"]] == "init"
    f.acts = True
    while mode(f.step()) == "init":
        assert f.t < 0.3
    first = f.demand()
    for a in pos:
        assert first[a] == pytest.approx(pos[a], abs=1e-12), a  # the first demand is where they are
    # and the next ones continue from there without a jump: the controller's bumpless offset
    # (first command = last one) decays exponentially with bumpless_tau_s, so the per-step change
    # is small and shrinking
    import numpy as np

    norm = f.node.norm
    prev = np.array([norm.to_norm(a, pos[a]) for a in pos])
    steps = []
    for _ in range(50):
        f.step()
        u = np.array([norm.to_norm(a, v) for a, v in f.demand().items()])
        steps.append(np.linalg.norm(u - prev))
        prev = u
    assert max(steps) < 0.002 * DT / 0.002  # normalised: < 0.04 % of design per 2 ms of node time
    assert all(b <= a * 1.001 + 1e-12 for a, b in zip(steps[1:], steps[2:]))
    assert f.node.status()["starts"] == 1


def test_start_at_design_stays_at_design():
    f = Feed()
    f.run(0.3)
    for a, v in f.demand().items():
        assert abs(v - DESIGN[a]) < 1e-9 * DESIGN[a], a


def test_start_waits_for_valid_sensor_data():
    f = Feed()
    f.pi_valid = 0
    assert mode(f.run(0.2)) == "init"
    f.pi_valid = 1
    assert mode(f.run(0.05)) == "normal"


# ------------------------------------------------------------------------------ commands
def test_setpoint_accepted_answered_and_published():
    f = Feed()
    f.run(0.1)
    seq = f.setpoint(0.0, 1.85)
    out = f.step()
    assert (out["CORE_STATUS"]["CMD_SEQ"], RESULT[out["CORE_STATUS"]["CMD_RESULT"]]) == (seq, "accepted")
    f.step()
    assert f.out["CORE_SMC"]["SP_PI_T_DPCT"] == pytest.approx(1.85)
    assert f.node.status()["setpoints"] == {"nh_dpct": 0.0, "pi_t_dpct": 1.85}
    assert f.node.r_norm() == pytest.approx([0.0, 0.1])  # 1.85 % is 0.1 normalised
    assert f.out["CORE_STATUS"]["REFUSALS"] == 0


def test_out_of_envelope_and_too_fast_setpoints_are_refused():
    f = Feed()
    f.run(0.1)
    lo, hi = PC.sp_pi_t_dpct_range
    s1 = f.setpoint(0.0, hi + 0.5)
    f.run(0.1)
    s2 = f.setpoint(PC.sp_nh_dpct_range[0] - 0.1, 0.0)
    f.run(0.1)
    s3 = f.setpoint(0.0, min(PC.max_sp_step_dpct + 0.5, hi))  # one step too large
    f.run(0.1)
    s4 = f.setpoint(0.0, 1.0)  # fine
    f.run(PC.min_cmd_interval_ms * 0.5e-3)
    s5 = f.setpoint(0.0, 1.5)  # too soon after the last accepted one
    f.run(PC.min_cmd_interval_ms * 1e-3)
    s6 = f.setpoint(0.0, 1.5)  # now it is fine
    f.run(0.1)
    assert f.answers() == [(s1, "envelope"), (s2, "envelope"), (s3, "rate_limited"), (s4, "accepted"),
                           (s5, "rate_limited"), (s6, "accepted")]
    assert f.out["CORE_STATUS"]["REFUSALS"] == 4
    assert f.node.status()["refusals"] == 4
    assert f.node.sp == (0.0, 1.5)


def test_authentication_failures_are_answered():
    f = Feed()
    f.run(0.1)
    s1 = f.setpoint(0.0, 1.0, status="auth")
    f.run(0.05)
    s2 = f.setpoint(0.0, 1.0, status="replay")
    f.run(0.05)
    s3 = f.setpoint(0.0, 1.0, status="stale")
    f.run(0.05)
    assert f.answers() == [(s1, "bad_mac"), (s2, "replay"), (s3, "stale")]
    assert f.node.sp == (0.0, 0.0)
    assert f.out["CORE_STATUS"]["REFUSALS"] == 3


def test_unknown_and_bad_value_commands():
    f = Feed()
    f.run(0.1)
    # CMD 5 does not decode (unknown multiplexer value): the runtime passes status "length" and the frame
    raw = bytes([0x05, 0, 0, 0x47, 0, 0, 0, 0])
    f.extra.append(Rx(f.t, "dcs", "MON_CMD", {}, "length", can.Message(arbitration_id=512, data=raw, is_extended_id=False)))
    f.run(0.05)
    s2 = f.cmd(CMD=2, LAW=6)  # no such law
    f.run(0.05)
    s3 = f.cmd(CMD=3, FHAT_ACT=3, FHAT_OBSERVER=0, FHAT_VALUE=0.5)  # no such actuator
    f.run(0.05)
    s4 = f.cmd(CMD=3, FHAT_ACT=0, FHAT_OBSERVER=1, FHAT_VALUE=0.0)  # the observer does not see wf
    f.run(0.05)
    s5 = f.cmd(CMD=3, FHAT_ACT=1, FHAT_OBSERVER=0, FHAT_VALUE=0.0)  # F-hat 0: eq34 needs F-hat^-1
    f.run(0.05)
    assert f.answers() == [(0x7, "unknown"), (s2, "bad_value"), (s3, "bad_value"), (s4, "bad_value"), (s5, "bad_value")]
    assert f.node.ctrl.fhat == [1.0, 1.0, 1.0]


def test_every_answer_is_shown_long_enough_when_commands_come_together():
    f = Feed()
    f.run(0.1)
    seqs = [f.setpoint(0.0, 0.5), f.setpoint(0.0, 9.0), f.cmd(CMD=2, LAW=1)]
    f.run(0.2)
    assert f.answers() == [(seqs[0], "accepted"), (seqs[1], "envelope"), (seqs[2], "accepted")]
    shown = {}
    for h in f.history:
        st = h["CORE_STATUS"]
        if RESULT[st["CMD_RESULT"]] != "none":
            shown.setdefault(st["CMD_SEQ"], []).append(h["t"])
    for s in seqs[:-1]:
        assert max(shown[s]) - min(shown[s]) + DT >= PC.answer_hold_ms * 1e-3 - 1e-9


# ------------------------------------------------------------------------------ laws, F-hat
@pytest.mark.parametrize("law", ["lqr", "ca", "asmc", "smc"])
def test_law_switch_is_bumpless_and_reported(law):
    # one law update per step (the switch's own jump, not the 5 updates of a 10 ms node step)
    f = Feed(dt=PC.control_period_ms * 1e-3)
    f.run(0.1)
    f.setpoint(0.0, 1.85)
    f.nh, f.pi_t = 100.0, E.pi_t_design  # the engine does not move: the demand integrates
    f.run(0.3)
    before = f.demand()
    other = "smc" if law != "smc" else "lqr"
    f.cmd(CMD=2, LAW=list(LAW.values()).index(other))
    f.step()
    f.run(0.25)
    f.cmd(CMD=2, LAW=list(LAW.values()).index(law))
    d0 = f.demand()
    out = f.step()
    assert LAW[out["CORE_STATUS"]["LAW"]] == law and f.node.status()["law"] == law
    d1 = f.demand()
    for a in DESIGN:
        assert abs(d1[a] - d0[a]) < 0.002 * DESIGN[a], (a, d0[a], d1[a])  # no jump at the switch
    assert before != d0


def test_fhat_fixed_and_observer():
    f = Feed()
    f.run(0.1)
    f.cmd(CMD=3, FHAT_ACT=1, FHAT_OBSERVER=0, FHAT_VALUE=0.4)
    out = f.run(0.02)
    st = out["CORE_STATUS"]
    assert st["FHAT_A8"] == pytest.approx(0.4) and st["FHAT_WF"] == 1.0 and st["FHAT_SRC"] == 0
    assert f.node.status()["fhat"] == pytest.approx([1.0, 0.4, 1.0])
    assert st["INSIDE_EQ27"] == (1 if f.node.status()["inside_eq27"] else 0)
    f.run(PC.min_cmd_interval_ms * 1e-3)
    f.cmd(CMD=3, FHAT_ACT=1, FHAT_OBSERVER=1, FHAT_VALUE=0.0)
    out = f.run(0.02)
    assert out["CORE_STATUS"]["FHAT_SRC"] == 1 and f.node.status()["fhat_source"] == "observer"
    assert out["CORE_STATUS"]["FHAT_HELD"] == 1  # no excitation yet: the estimate is held


# ------------------------------------------------------------------------------ degraded mode
@pytest.mark.parametrize("how", ["invalid", "missing"])
def test_degraded_hold_on_bad_sensor_data_and_recovery(how):
    f = Feed()
    f.run(0.1)
    f.setpoint(0.0, 1.85)
    f.run(0.3)  # the engine "does not respond": the demand moves
    held = f.demand()
    t_bad = f.t
    if how == "invalid":
        f.nh_valid = 0
    else:
        f.daq = False
    while mode(f.step()) == "normal":
        pass
    lag = f.t - t_bad
    assert lag <= (PC.sensor_timeout_ms * 1e-3 + 0.012 if how == "missing" else 0.012)
    assert MODE[f.out["CORE_DEMAND"]["MODE"]] == "degraded_hold"
    held = f.demand()
    f.run(0.3)
    assert f.demand() == held  # held, not integrating
    assert f.node.status()["degraded_reason"].startswith("nh")
    # law changes are busy while degraded; setpoints are taken
    s_law = f.cmd(CMD=2, LAW=0)
    f.run(0.05)
    assert f.answers()[-1] == (s_law, "busy")
    # data returns: recover_ms of good data, then normal with a bumpless restart
    f.nh_valid, f.daq = 1, True
    t_back = f.t
    while mode(f.step()) == "degraded_hold":
        assert f.t - t_back < PC.recover_ms * 1e-3 + 0.05
    assert f.t - t_back >= PC.recover_ms * 1e-3 - 0.011
    first = f.demand()
    for a in DESIGN:
        assert abs(first[a] - held[a]) < 0.0005 * DESIGN[a], a
    st = f.node.status()
    assert st["degraded"] == 1 and st["recoveries"] == 1


def test_actuator_health_rule_can_hold_the_demand():
    import tomllib

    raw = tomllib.loads((ROOT / "config" / "rig.toml").read_text())
    raw["core"]["hold_on_health"] = ["lvdt_fault"]
    cfg = load_config(ROOT / "config" / "rig.toml", data=raw)
    f = Feed()
    f.node = CoreNode("core", cfg)
    f.run(0.1)
    f.health["a125"] = 4  # lvdt_fault
    f.run(0.03)
    assert mode(f.out) == "degraded_hold" and f.node.status()["degraded_reason"] == "a125 lvdt_fault"
    f.health["a125"] = 0
    f.run(PC.recover_ms * 1e-3 + 0.03)
    assert mode(f.out) == "normal"


def test_missing_actuator_status_holds_then_recovers():
    # a dead actuator node: its ACT_*_STATUS stops; the core holds (it cannot close the loop
    # through an actuator it no longer hears) and comes back bumplessly when the node is back
    f = Feed()
    f.run(0.1)
    f.setpoint(0.0, 1.85)
    f.run(0.3)
    t_gone = f.t
    f.acts = False
    while mode(f.step()) == "normal":
        assert f.t - t_gone <= PC.act_hold_ms * 1e-3 + 0.012
    assert f.t - t_gone >= PC.act_hold_ms * 1e-3 - 0.012  # a few lost slots do not freeze the law
    assert f.node.status()["degraded_reason"] == "wf missing"
    held = f.demand()
    f.run(0.3)
    assert f.demand() == held
    f.acts = True
    f.run(PC.recover_ms * 1e-3 + 0.03)
    assert mode(f.out) == "normal"
    st = f.node.status()
    assert st["degraded"] == 1 and st["recoveries"] == 1 and st["bumps"] == 0
    assert 0.0 < st["transfer_step_pct"] < PC.max_restart_step_pct


def test_warm_start_keeps_the_engine_where_the_held_actuators_are():
    # a restarted core finds its actuators holding a dead core's demand, the engine 1.85 % up
    # in pi_t: it takes the measured point as its setpoints instead of stepping back to design
    import numpy as np

    A, B = np.array(CFG.controller.model_a), np.array(CFG.controller.model_b)
    x = np.array([0.02, 1.85]) / CFG.controller.norm_unit_pct  # the held point, normalised
    u = B.T @ np.linalg.solve(B @ B.T, -A @ x)  # an equilibrium there: A x + B u = 0
    pos = {a: DESIGN[a] * (1.0 + UNIT * u[i]) for i, a in enumerate(("wf", "a8", "a125"))}
    f = Feed(positions=pos, pi_t=E.pi_t_design * 1.0185, nh_pct=100.02)
    f.health = {a: 5 for a in DESIGN}  # demand_lost_hold
    f.run(0.05)
    st = f.node.status()
    assert st["mode"] == "normal" and st["warm_starts"] == 1
    assert st["setpoints"]["pi_t_dpct"] == pytest.approx(1.85, abs=1e-6)
    assert st["setpoints"]["nh_dpct"] == pytest.approx(0.02, abs=1e-6)
    f.health = {a: 0 for a in DESIGN}

    def effect(d):  # what the demands do to the engine (B u, normalised): the law's v
        return B @ np.array([f.node.norm.to_norm(a, d[a]) for a in ("wf", "a8", "a125")])

    v0 = effect(pos)
    f.run(1.0)  # the engine "stays" at the measured point: the law asks for no change of it
    # (the three demands may move in the allocation's null space as the start offset decays)
    assert np.abs(effect(f.demand()) - v0).max() < 0.002
    assert f.node.status()["bumps"] == 0
    # a cold start (actuators in init) keeps the design-point setpoints
    g = Feed(pi_t=E.pi_t_design * 1.0185)
    g.health = {a: 7 for a in DESIGN}
    g.run(0.05)
    assert g.node.status()["setpoints"] == {"nh_dpct": 0.0, "pi_t_dpct": 0.0}
    assert g.node.status()["warm_starts"] == 0


def test_a_bump_after_a_start_is_counted():
    import tomllib

    raw = tomllib.loads((ROOT / "config" / "rig.toml").read_text())
    raw["core"]["max_restart_step_pct"] = 0.001
    cfg = load_config(ROOT / "config" / "rig.toml", data=raw)
    f = Feed()
    f.node = CoreNode("core", cfg)
    f.run(0.05)
    f.pi_t = E.pi_t_design * 1.02  # the engine moves: the law answers with demand steps
    f.run(0.2)
    st = f.node.status()
    assert st["bumps"] > 0 and st["transfer_step_pct"] > 0.001


def test_membership_from_ref_and_status_keys():
    f = Feed()
    out = f.run(0.05)
    assert out["CORE_SMC"]["MEMBERSHIP"] == 0b1111110
    st = f.node.status()
    for k in ("law", "mode", "fhat", "setpoints", "refusals", "inside_eq27"):
        assert k in st
