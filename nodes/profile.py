"""The variable cycle engine's profile: what the generic bench (``rig/``) needs to know of it.

Found by the bench through the entry point group ``rig.profile`` (see :mod:`rig.profile`).
"""

from __future__ import annotations

from typing import Any

from nodes.plant.faults import PLANT_FAULTS, PLANT_TARGETS
from rig.profile import CommandAnswer, Commands, FaultStatus, LatencyProbe, Panel, Profile, SignalRef, Tolerance


def design_values(cfg: Any) -> dict[str, float]:
    """Design values of the named quantities, from ``[plant.engine]``."""
    e = cfg.plant.engine
    return {"nh": e.nh_design_pct, "pi_t": e.pi_t_design, "wf": e.wf_design_kg_s, "a8": e.a8_design_m2,
            "a125": e.a125_design_m2}


def plant_test_bus(cfg: Any) -> str | None:
    """The bus the plant takes TEST_CMD on: ``[plant].harness_bus``."""
    return getattr(getattr(cfg, "plant", None), "harness_bus", None)


#: Actuators in the order of the controller's F-hat vector (MON_CMD.FHAT_ACT).
ACTUATORS = ("wf", "a8", "a125")
#: Control laws in the order of MON_CMD.LAW.
LAWS = ("lqr", "smc", "ca", "asmc")


def mon_cmd(kind: str, value: Any) -> list[dict[str, float]]:
    """The MON_CMD frames of a scenario action: a setpoint (``{nh_pct, pi_t_pct}``, % change from
    design), a control law, or the F-hat vector (``"observer"`` or ``{actuator: value}``).

    >>> mon_cmd("law", "asmc")
    [{'CMD': 2, 'LAW': 3}]
    >>> mon_cmd("fhat", {"a8": 0.4})
    [{'CMD': 3, 'FHAT_ACT': 1, 'FHAT_OBSERVER': 0, 'FHAT_VALUE': 0.4}]
    """
    if kind == "setpoint":
        return [{"CMD": 1, "SP_NH_DPCT": value.get("nh_pct", 0.0), "SP_PI_T_DPCT": value.get("pi_t_pct", 0.0)}]
    if kind == "law":
        return [{"CMD": 2, "LAW": LAWS.index(value)}]
    if kind == "fhat" and value == "observer":
        return [{"CMD": 3, "FHAT_ACT": 1, "FHAT_OBSERVER": 1, "FHAT_VALUE": 0.0}]
    if kind == "fhat" and isinstance(value, dict):
        return [{"CMD": 3, "FHAT_ACT": ACTUATORS.index(k), "FHAT_OBSERVER": 0, "FHAT_VALUE": v} for k, v in value.items()]
    return []


def fault_tolerance(cfg: Any, scenario: Any, i: int) -> Tolerance | None:
    """Theorem 2 for a loss of effectiveness: with F-hat fixed (``[controller].fhat``, changed by the
    scenario's ``fhat`` actions), the goal is kept while ``||F - F-hat|| <`` the eq. 27 bound
    (``rig design --json`` key ``eq27_bound`` for that F-hat), so for an ``loe`` fault on one
    actuator while ``|f - F-hat_i| <`` the bound. None for another fault, or F-hat from the observer."""
    fa = scenario.actions[i].fault
    ctrl = cfg.controller
    if fa is None or fa.name != "loe" or fa.target not in ctrl.inputs or ctrl.fhat_source != "fixed":
        return None
    fhat = list(ctrl.fhat)
    for a in sorted(scenario.actions, key=lambda a: a.at_s):
        if a.fhat == "observer":
            return None
        if isinstance(a.fhat, dict):
            for k, v in a.fhat.items():
                fhat[list(ctrl.inputs).index(k)] = v
    from nodes.cli.design import compute

    bound = compute(ctrl, fhat=fhat)["eq27_bound"]
    f0 = fhat[list(ctrl.inputs).index(fa.target)]
    diag = ", ".join(f"{v:g}" for v in fhat)
    return Tolerance(max(0.0, f0 - bound), min(1.0, f0 + bound),
                     f"Theorem 2 (eq. 27): |f - {f0:g}| < {bound:.3f} (eq27_bound for F-hat = diag({diag}))")


SIGNALS: dict[str, SignalRef] = {
    "nh": SignalRef("DAQ_SPOOL", "NH_PCT", "nh", validity="NH_VALID"),
    "pi_t": SignalRef("DAQ_GASPATH", "PI_T", "pi_t", validity="PI_T_VALID"),
    "wf": SignalRef("ACT_WF_STATUS", "POSITION", "wf"),
    "a8": SignalRef("ACT_A8_STATUS", "POSITION", "a8"),
    "a125": SignalRef("ACT_A125_STATUS", "POSITION", "a125"),
    "wf_cmd": SignalRef("CORE_DEMAND", "WF_DEMAND", "wf"),
    "a8_cmd": SignalRef("CORE_DEMAND", "A8_DEMAND", "a8"),
    "a125_cmd": SignalRef("CORE_DEMAND", "A125_DEMAND", "a125"),
    "fhat_wf": SignalRef("CORE_STATUS", "FHAT_WF"),
    "fhat_a8": SignalRef("CORE_STATUS", "FHAT_A8"),
    "fhat_a125": SignalRef("CORE_STATUS", "FHAT_A125"),
    "s_1": SignalRef("CORE_SMC", "S_1"),
    "s_2": SignalRef("CORE_SMC", "S_2"),
    "mode": SignalRef("CORE_STATUS", "MODE"),
    "law": SignalRef("CORE_STATUS", "LAW"),
    "fhat_src": SignalRef("CORE_STATUS", "FHAT_SRC"),
    # the setpoints the core works to, as % change from design (the same scale as nh and pi_t)
    "nh_sp": SignalRef("CORE_SMC", "SP_NH_DPCT"),
    "pi_t_sp": SignalRef("CORE_SMC", "SP_PI_T_DPCT"),
}

#: The strip charts of ``rig console``: the controlled variables with their setpoints, the
#: control variables (demand and measured position) and the effectiveness estimates.
CONSOLE_PANELS = (
    Panel("n_h", "Δn_h (% of design)", ("nh", "nh_sp")),
    Panel("π_t", "Δπ_t (% of design)", ("pi_t", "pi_t_sp")),
    Panel("Wf", "ΔWf (% of design)", ("wf_cmd", "wf")),
    Panel("A8", "ΔA8 (% of design)", ("a8_cmd", "a8")),
    Panel("A125", "ΔA125 (% of design)", ("a125_cmd", "a125")),
    Panel("F-hat", "effectiveness estimate", ("fhat_wf", "fhat_a8", "fhat_a125")),
)

PROFILE = Profile(
    name="vce",
    plant_faults=PLANT_FAULTS,
    plant_targets=PLANT_TARGETS,
    plant_impls=("nodes.plant.node:PlantNode",),
    plant_test_bus=plant_test_bus,
    fault_status=FaultStatus("PLANT_STATUS", mask="FAULT_MASK", active="ACTIVE_FAULTS"),
    signals=SIGNALS,
    steady_keys=("wf", "a8", "a125", "nh", "pi_t"),
    plot_panels=(("nh", "Δn_h (% of design)"), ("pi_t", "Δπ_t (% of design)"), ("wf", "ΔWf (% of design)"),
                 ("a8", "ΔA8 (% of design)"), ("a125", "ΔA125 (% of design)")),
    actuators=ACTUATORS,
    design_values=design_values,
    config_sections={
        "controller": "nodes.core.params:ControllerParams",
        "plant": "nodes.plant.params:PlantParams",
        "daq": "nodes.daq:DaqParams",
        "actuators": "nodes.actuator:ActuatorParams",
        "core": "nodes.core.modes:CoreParams",
    },
    status_order=("core",),
    latency_probe=LatencyProbe("HS_PRESS", "COUNTER", "DAQ_GASPATH", "SAMPLE_SEQ", "CORE_DEMAND"),
    commands=Commands("MON_CMD", setpoint_keys=("nh_pct", "pi_t_pct"), laws=LAWS, encode=mon_cmd,
                      answer=CommandAnswer("CORE_STATUS", seq="CMD_SEQ", result="CMD_RESULT")),
    console_panels=CONSOLE_PANELS,
    fault_tolerance=fault_tolerance,
)
