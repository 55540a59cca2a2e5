"""Scripted runs: timed actions and checks, on the live rig or in lockstep, with reports.

A scenario file (TOML, checked as strictly as ``rig.toml``) has four parts::

    [scenario]
    name = "fig13-fault-free"
    description = "..."
    duration_s = 8.0
    seed = 1
    overrides = { "controller.law" = "smc" }     # dotted keys into rig.toml, for this run only

    [[actions]]                                   # one thing each, at a time from the start
    at_s = 2.0
    setpoint = { nh_pct = 0.0, pi_t_pct = 1.85 }  # MON_CMD setpoint (% change from design)
    # or: law = "asmc" | fhat = { a8 = 0.4 } | fhat = "observer"
    # or: fault = { name = "lock", target = "a8", for_s = 0, on_ms = 0, off_ms = 0 }
    # or: clear = "lock@a8" | clear = "all" | mark = "free text"

    [[checks]]
    name = "pi_t settles"
    kind = "settle"           # band | settle | steady_state | no_lost_slots | full_membership
    signal = "pi_t"           #   | no_refused_commands
    step_at_s = 2.0
    step = 1.85
    tol_frac = 0.05
    by_s = 4.0

Signals are the profile's named quantities (:attr:`rig.profile.Profile.signals`; for the engine
``nh``, ``pi_t``, ``wf``, ``a8``, ``a125`` from the DAQ and actuator frames and ``wf_cmd``,
``a8_cmd``, ``a125_cmd`` from CORE_DEMAND, in % change from the design point, and ``fhat_a8``,
``s_1``... as they are), or any ``MESSAGE.SIGNAL`` of the DBC. The operator commands
(``setpoint``, ``law``, ``fhat``) are the profile's too (:attr:`rig.profile.Profile.commands`).

The same scenario runs on the live rig (:class:`LiveDriver`: `rig up`, a recorder on every bus,
authenticated commands, the supervisor for node faults) or in lockstep (:class:`LockstepDriver`:
the same node objects in simulated time). Both feed one :class:`Trace` of decoded frames, so the
checks and figures are computed the same way, and the two runs can be overlaid.

``figures.steady_state_pct`` is, for the profile's steady-state quantities (wf, a8, a125, nh and
pi_t for the engine), the mean over the run's last second minus the mean over the second before
the first setpoint command, in % of design.

The rooms: :mod:`~rig.scenario.spec` (the file format), :mod:`~rig.scenario.trace` (decoded
frames and named quantities), :mod:`~rig.scenario.drivers` (lockstep and live),
:mod:`~rig.scenario.checks` (checks and figures), :mod:`~rig.scenario.runner` (running one),
:mod:`~rig.scenario.report` (JSON, JUnit, Markdown, plots).
"""

from __future__ import annotations

from typing import Any

from rig.scenario.checks import CheckResult, compute_figures, evaluate, first_setpoint_s
from rig.scenario.drivers import Driver, LiveDriver, LockstepDriver
from rig.scenario.report import fault_spans, plot_runs, write_json, write_junit, write_report
from rig.scenario.runner import Result, action_signals, run
from rig.scenario.spec import (
    CHECK_KINDS,
    Action,
    Check,
    FaultAction,
    Scenario,
    ScenarioSpec,
    Sweep,
    apply_overrides,
    load_scenario,
    scenario_config,
)
from rig.scenario.trace import Trace, design_values, member_ids


def __getattr__(name: str) -> Any:
    """The profile's quantities under their old names: ``STEADY_KEYS``, ``QUANTITIES``
    (``name -> (message, signal, design key)``) and ``VALIDITY``."""
    from rig import profile
    from rig.scenario.trace import validity_of

    prof = profile.load()
    if name == "STEADY_KEYS":
        return prof.steady_keys
    if name == "QUANTITIES":
        return {k: (q.message, q.signal, q.design) for k, q in prof.signals.items()}
    if name == "VALIDITY":
        return validity_of(prof.signals)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Action", "CHECK_KINDS", "Check", "CheckResult", "Driver", "FaultAction", "LiveDriver", "LockstepDriver",
    "QUANTITIES", "Result", "STEADY_KEYS", "Scenario", "ScenarioSpec", "Sweep", "Trace", "VALIDITY",
    "action_signals", "apply_overrides", "compute_figures", "design_values", "evaluate", "fault_spans",
    "first_setpoint_s", "load_scenario", "member_ids", "plot_runs", "run", "scenario_config", "write_json",
    "write_junit", "write_report",
]
