"""Faults: the catalogue shared by the CLI, the plant and the nodes, and live injection.

The rooms:

- :mod:`rig.faults.catalogue`: fault types and targets (:class:`FaultSpec`, :class:`Target`,
  :class:`FaultCatalogue`), requests and their duty cycle (:class:`FaultRequest`), the routes
  (:attr:`FaultSpec.route`). :func:`catalogue` is the rig's catalogue, built from the installed
  profile (:mod:`rig.profile`) when first asked for; ``CATALOGUE`` is the same, for callers that
  read it as a module attribute.
- :mod:`rig.faults.testcmd`: the TEST_CMD codec (:func:`encode_request`,
  :class:`TestCmdDecoder`).
- :mod:`rig.faults.route`: which path applies a request on a given rig, and on which bus
  (:class:`Router`); the scenario drivers and the live injector both ask it.
- :mod:`rig.faults.registry`, :mod:`rig.faults.held`, :mod:`rig.faults.actions`,
  :mod:`rig.faults.sender`, :mod:`rig.faults.report`: the pieces of live injection, and
  :mod:`rig.faults.injector` (:class:`~rig.faults.injector.LiveInjector`), the facade over them.

>>> cat = catalogue_for_config(type("Cfg", (), {"nodes": {}})())
>>> req = cat.request("drop", "dcs", 5.0, duration_ms=2000)
>>> req.describe()
'drop on dcs: value=5, for 2000 ms'
>>> [f["OP"] for f in encode_request(req)]
[1, 1, 2]
"""

from __future__ import annotations

from typing import Any

from rig.faults.catalogue import (
    BURST_MAX_MS,
    BURST_MIN_MS,
    BUS_FAULTS,
    BUS_TARGETS,
    DURATION_MAX_MS,
    NODE_FAULTS,
    OWNERS,
    REASONS,
    ROUTES,
    RUNTIME_FAULTS,
    SUPERVISOR_FAULTS,
    TARGET_KINDS,
    UNSCHEDULED_NODE_CODE0,
    UNSCHEDULED_NODE_CODE_MAX,
    FaultCatalogue,
    FaultRejected,
    FaultRequest,
    FaultSpec,
    ParamSpec,
    Target,
    catalogue,
    catalogue_for_config,
    check_timing,
    fmt_number,
    param,
)
from rig.faults.testcmd import (
    OP_CLEAR,
    OP_CLEAR_ALL,
    OP_INJECT,
    OP_NAMES,
    OP_PARAM,
    PARAM_IDS,
    PARAM_NAMES,
    TestCmdDecoder,
    TestCmdResult,
    decode_param_value,
    encode_clear,
    encode_clear_all,
    encode_param_value,
    encode_request,
    quantise_param_value,
)


def __getattr__(name: str) -> Any:
    """``CATALOGUE``: :func:`catalogue` of the installed profile, looked up when it is read."""
    if name == "CATALOGUE":
        return catalogue()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BURST_MAX_MS", "BURST_MIN_MS", "BUS_FAULTS", "BUS_TARGETS", "CATALOGUE", "DURATION_MAX_MS", "FaultCatalogue",
    "FaultRejected", "FaultRequest", "FaultSpec", "NODE_FAULTS", "OP_CLEAR", "OP_CLEAR_ALL", "OP_INJECT", "OP_NAMES",
    "OP_PARAM", "OWNERS", "PARAM_IDS", "PARAM_NAMES", "ParamSpec", "REASONS", "ROUTES", "RUNTIME_FAULTS",
    "SUPERVISOR_FAULTS", "TARGET_KINDS", "Target", "TestCmdDecoder", "TestCmdResult", "UNSCHEDULED_NODE_CODE0",
    "UNSCHEDULED_NODE_CODE_MAX", "catalogue", "catalogue_for_config", "check_timing", "decode_param_value",
    "encode_clear", "encode_clear_all", "encode_param_value", "encode_request", "fmt_number", "param",
    "quantise_param_value",
]
