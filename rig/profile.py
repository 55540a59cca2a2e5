"""The profile: what the generic bench knows of the system under test, given by that system.

``rig/`` knows buses, schedules, nodes and faults; it knows no engine. The engine's plant faults
and their targets, the message that reports them, the named quantities that scenarios and
benches read, the design values they are scaled by, the configuration sections of its nodes and
its own subcommands come in through a :class:`Profile` that the system's package provides
through the entry point group ``rig.profile`` (as python-can backends come through
``can.interface``)::

    [project.entry-points."rig.profile"]
    vce = "nodes.profile:PROFILE"

:func:`load` finds it; with no profile installed the bench runs as a plain TTCAN bench
(:data:`GENERIC`: no plant faults, no named quantities). ``$RIG_PROFILE`` picks one by name when
more than one is installed.

>>> GENERIC.plant_faults, GENERIC.signals
((), {})
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib.metadata import entry_points
from typing import Any

from rig.errors import ConfigError

#: Entry point group of profiles.
PROFILE_GROUP = "rig.profile"
#: Entry point group of a profile's own subcommands (modules with ``add_subparser(sub)``).
CLI_GROUP = "rig.cli"


@dataclass(frozen=True)
class SignalRef:
    """A named quantity read from the bus: ``MESSAGE.SIGNAL``, scaled by the design value ``design``
    (a key of :meth:`Profile.design_values`), optionally guarded by a validity signal of the same
    message."""

    message: str
    signal: str
    design: str | None = None
    validity: str | None = None


@dataclass(frozen=True)
class FaultStatus:
    """The message in which the plant reports its inserted faults: a bit mask of fault codes
    (bit ``code`` set while that fault is in effect) and a count of active faults."""

    message: str
    mask: str
    active: str


@dataclass(frozen=True)
class LatencyProbe:
    """The sensor-to-demand chain that ``rig bench`` measures: a sample frame on the plant's bus
    (with a counter), the DAQ frame that carries that sample's sequence number on the control
    bus, and the demand frame that follows it."""

    sample_message: str
    sample_counter: str
    daq_message: str
    daq_sequence: str
    demand_message: str


@dataclass(frozen=True)
class CommandAnswer:
    """Where the system under test answers an operator command: its status message carries the
    low bits of the freshness value of the last command it processed (``seq``) and what it made
    of it (``result``: a signal with VAL_ names; code 0 = nothing processed yet)."""

    message: str
    seq: str
    result: str


@dataclass(frozen=True)
class Panel:
    """One strip chart of the live console (:mod:`rig.console`): a title, an axis label and the
    named quantities (keys of :attr:`Profile.signals`) drawn in it."""

    title: str
    label: str
    keys: tuple[str, ...]


@dataclass(frozen=True)
class Commands:
    """The operator commands that a scenario's ``setpoint``, ``law`` and ``fhat`` actions send.

    Attributes
    ----------
    message : str
        The command message (sent on the bus that carries it in the DBCs).
    setpoint_keys : tuple of str
        The keys a ``setpoint`` action may give.
    laws : tuple of str
        The control laws a ``law`` action may name.
    encode : callable
        ``encode(kind, value) -> [signals, ...]``: the frames of an action (``kind`` one of
        ``setpoint``, ``law``, ``fhat``; ``value`` as in the scenario file).
    answer : CommandAnswer or None
        Where the answer to a command comes (None: commands are sent unanswered).
    """

    message: str
    setpoint_keys: tuple[str, ...]
    laws: tuple[str, ...]
    encode: Callable[[str, Any], list[dict[str, float]]]
    answer: CommandAnswer | None = None


@dataclass(frozen=True)
class Tolerance:
    """What the theory of the system under test guarantees for a fault's ``value``: the goal is
    kept for a value in ``[lo, hi]``; ``label`` names the result (a campaign's report draws the
    band on its heatmaps, beside the measured verdicts)."""

    lo: float
    hi: float
    label: str


@dataclass(frozen=True)
class Profile:
    """What a system under test tells the bench about itself.

    Attributes
    ----------
    name : str
        Short name (``vce``).
    plant_faults : tuple of rig.faults.FaultSpec
        Faults the plant inserts (owner ``plant``); node and bus faults are the bench's own.
    plant_targets : tuple of rig.faults.Target
        Their targets (actuators, sensors, wires).
    plant_impls : tuple of str
        ``module:Class`` of the node implementations that run the plant (the fault router sends
        plant faults to the node running one of them).
    plant_test_bus : callable
        ``plant_test_bus(cfg) -> str or None``: the bus on which the plant takes its TEST_CMD
        frames, from the plant's own configuration (the router checks that the plant node is on
        it; None, or a bus the node is not on: the first bus of the plant node that carries
        TEST_CMD).
    fault_status : FaultStatus or None
        Where the plant reports its faults.
    signals : mapping of str to SignalRef
        Named quantities (``nh``, ``pi_t``, ``wf_cmd``...) that scenarios, plots and campaigns read.
    steady_keys : tuple of str
        The quantities of a steady-state table, in order.
    plot_panels : tuple of (str, str)
        ``(quantity, axis label)`` panels of a scenario's report plot.
    actuators : tuple of str
        Actuator names in the order of the controller's F-hat vector.
    design_values : callable
        ``design_values(cfg) -> {key: value}``: the design point that :class:`SignalRef.design` names.
    config_sections : mapping of str to str
        Configuration sections of the profile's nodes (``name -> "module:Class"``).
    status_order : tuple of str
        Nodes listed first in status tables (the others follow in name order).
    latency_probe : LatencyProbe or None
        The chain ``rig bench`` measures.
    commands : Commands or None
        The operator commands of scenario actions (None: a scenario has only fault, clear and
        mark actions).
    console_panels : tuple of Panel
        The strip charts of ``rig console`` (none: the console shows the schedule, the nodes,
        the faults and the commands only).
    fault_tolerance : callable
        ``fault_tolerance(cfg, scenario, i) -> Tolerance or None``: the band of the ``value`` of
        the fault action ``i`` of a scenario (:class:`rig.scenario.Scenario`) within which the
        theory guarantees the goal (None: the theory says nothing of that fault).
    """

    name: str
    plant_faults: tuple = ()
    plant_targets: tuple = ()
    plant_impls: tuple[str, ...] = ()
    plant_test_bus: Callable[[Any], str | None] = field(default=lambda cfg: None)
    fault_status: FaultStatus | None = None
    signals: Mapping[str, SignalRef] = field(default_factory=dict)
    steady_keys: tuple[str, ...] = ()
    plot_panels: tuple[tuple[str, str], ...] = ()
    actuators: tuple[str, ...] = ()
    design_values: Callable[[Any], dict[str, float]] = field(default=lambda cfg: {})
    config_sections: Mapping[str, str] = field(default_factory=dict)
    status_order: tuple[str, ...] = ()
    latency_probe: LatencyProbe | None = None
    commands: Commands | None = None
    console_panels: tuple[Panel, ...] = ()
    fault_tolerance: Callable[[Any, Any, int], Tolerance | None] = field(default=lambda cfg, scenario, i: None)

    def is_plant(self, impl: str) -> bool:
        """Whether a node's ``impl`` (``module:Class``) runs the plant."""
        return impl in self.plant_impls


#: The bench with no system under test: TTCAN nodes, buses, node and bus faults only.
GENERIC = Profile(name="generic")


def load(name: str | None = None) -> Profile:
    """The installed profile named ``name`` (default ``$RIG_PROFILE``, else the only one installed).

    Raises
    ------
    ConfigError
        When the named profile is not installed, or several are and none is named.
    """
    return _load(name or os.environ.get("RIG_PROFILE") or None)


@cache
def _load(name: str | None) -> Profile:
    eps = {ep.name: ep for ep in entry_points(group=PROFILE_GROUP)}
    if name == GENERIC.name:
        return GENERIC
    if name is not None:
        if name not in eps:
            have = ", ".join(sorted(eps)) or "none"
            raise ConfigError(f"profile {name!r}: not installed (entry point group {PROFILE_GROUP}: {have})")
        return _checked(eps[name].load(), name)
    if not eps:
        return GENERIC
    if len(eps) > 1:
        raise ConfigError(f"profiles {', '.join(sorted(eps))} are installed: set $RIG_PROFILE to one of them")
    (only,) = eps.values()
    return _checked(only.load(), only.name)


def _checked(obj: Any, name: str) -> Profile:
    if not isinstance(obj, Profile):
        raise ConfigError(f"profile {name!r}: entry point gives {type(obj).__name__}, expected rig.profile.Profile")
    return obj


def cli_modules() -> list[Any]:
    """The subcommand modules that installed profiles add (entry point group ``rig.cli``), by name."""
    return [ep.load() for ep in sorted(entry_points(group=CLI_GROUP), key=lambda e: e.name)]


def cli_module_names() -> dict[str, str]:
    """Subcommand name -> module of the profiles' subcommands, without importing them."""
    return {ep.name: ep.value for ep in entry_points(group=CLI_GROUP)}


__all__ = ["CLI_GROUP", "CommandAnswer", "Commands", "GENERIC", "PROFILE_GROUP", "FaultStatus", "LatencyProbe", "Panel",
           "Profile", "SignalRef", "Tolerance", "cli_module_names", "cli_modules", "load"]
