"""Live fault injection: kept for compatibility; the injector is :mod:`rig.faults.injector`.

Its rooms are in :mod:`rig.faults` (route, sender, state, actions, held, registry, report).
"""

from __future__ import annotations

from rig.faults.catalogue import ROUTES, RUNTIME_FAULTS, SUPERVISOR_FAULTS
from rig.faults.injector import LiveInjector
from rig.faults.registry import Registry, fault_key
from rig.faults.report import Confirmation

__all__ = ["Confirmation", "LiveInjector", "Registry", "ROUTES", "RUNTIME_FAULTS", "SUPERVISOR_FAULTS", "fault_key"]
