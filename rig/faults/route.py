"""The one fault router: for a request on a given rig, which path applies it and on which bus.

============== ======================================================== ============================
route          applied by                                               :attr:`Route.bus`
============== ======================================================== ============================
``plant``      the plant's fault insertion, from TEST_CMD frames         the plant node's TEST_CMD
                                                                        bus (:meth:`Router.plant_bus`)
``runtime``    a node's runtime, from TEST_CMD frames                   the node's TEST_CMD bus, the
                                                                        scheduled one first
``supervisor`` the supervisor (a signal to the process)                 None
``broker``     the embedded bus's broker                                the bus (a bus target) or the
                                                                        node's controller bus
============== ======================================================== ============================

The route itself is the fault's (:attr:`rig.faults.FaultSpec.route`); the router adds the rig:
which node runs the plant (:meth:`rig.profile.Profile.is_plant`), which buses carry TEST_CMD,
which bus is scheduled. The scenario drivers (lockstep and live) and the live injector ask it.

>>> from rig.faults.catalogue import FaultCatalogue, NODE_FAULTS, BUS_FAULTS, BUS_TARGETS
>>> from rig.profile import GENERIC
>>> class Node:
...     def __init__(self, node_id, buses): self.node_id, self.buses, self.impl = node_id, buses, "toy:Toy"
>>> cfg = type("Cfg", (), {"nodes": {"a": Node(1, ["dcs"])}, "bus": {"dcs": None}, "path": "rig.toml"})()
>>> cat = FaultCatalogue(NODE_FAULTS + BUS_FAULTS, BUS_TARGETS).with_nodes({"a": 1})
>>> r = Router(cfg, has_test_cmd=lambda bus: True, scheduled_bus="dcs", profile=GENERIC)
>>> r.route(cat.request("silence", "a"))
Route(path='runtime', node='a', bus='dcs')
>>> r.route(cat.request("drop", "dcs", 5.0))
Route(path='broker', node=None, bus='dcs')
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any
from collections.abc import Callable

from rig.errors import UsageError
from rig.faults.catalogue import FaultRequest, FaultSpec, Target


@dataclass(frozen=True)
class Route:
    """Where a fault goes.

    Attributes
    ----------
    path : str
        One of :data:`rig.faults.ROUTES`.
    node : str or None
        The node that applies it (the plant node, the target node), None for a bus target.
    bus : str or None
        ``plant``, ``runtime``: the bus its TEST_CMD frames go on; ``broker``: the bus whose
        broker applies it; ``supervisor``: None. None also when the rig has no such bus.
    """

    path: str
    node: str | None
    bus: str | None

    @property
    def by_frame(self) -> bool:
        """Carried by TEST_CMD frames (the target keeps the fault's timing itself)."""
        return self.path in ("plant", "runtime")


class Router:
    """Routes fault requests on one rig.

    Parameters
    ----------
    cfg : RigConfig
    has_test_cmd : callable
        ``has_test_cmd(bus) -> bool``: whether the bus's DBC has TEST_CMD.
    scheduled_bus : str or None
        The bus of the schedule (None: no schedule).
    profile : rig.profile.Profile, optional
        Default: the installed one.
    """

    def __init__(self, cfg: Any, has_test_cmd: Callable[[str], bool], scheduled_bus: str | None,
                 profile: Any = None):
        if profile is None:
            from rig import profile as profiles

            profile = profiles.load()
        self.cfg = cfg
        self.profile = profile
        self.has_test_cmd = has_test_cmd
        self.scheduled_bus = scheduled_bus

    # ----------------------------------------------------------------- topology
    def plant_node(self) -> str | None:
        """The node that runs the plant (its impl is one of the profile's plant impls)."""
        for name, nc in self.cfg.nodes.items():
            if self.profile.is_plant(str(nc.impl)):
                return name
        return None

    def plant_bus(self) -> str | None:
        """The bus the plant listens to for TEST_CMD: the one its configuration names, if the plant
        node is on it, else the first bus of the plant node that carries TEST_CMD."""
        node = self.plant_node()
        if node is None:
            return None
        buses = list(self.cfg.nodes[node].buses)
        named = self.profile.plant_test_bus(self.cfg)
        if named in buses:
            return named
        return next((b for b in buses if self.has_test_cmd(b)), None)

    def node_bus(self, node: str) -> str | None:
        """The bus on which ``node`` takes its TEST_CMD frames (the scheduled bus first)."""
        nc = self.cfg.nodes.get(node)
        if nc is None:
            return None
        buses = list(nc.buses)
        if self.scheduled_bus in buses and self.has_test_cmd(self.scheduled_bus):
            return self.scheduled_bus
        return next((b for b in buses if self.has_test_cmd(b)), None)

    def node_controller_bus(self, node: str) -> str | None:
        """The bus whose controller a node-level ``bus_off`` forces off (the scheduled bus first)."""
        nc = self.cfg.nodes.get(node)
        if nc is None or not nc.buses:
            return None
        if self.scheduled_bus is not None and self.scheduled_bus in nc.buses:
            return self.scheduled_bus
        return list(nc.buses)[0]

    def clear_all_buses(self) -> list[str]:
        """Where a TEST_CMD clear_all goes: the plant's bus, then the scheduled bus."""
        out = [b for b in (self.plant_bus(),) if b is not None]
        nb = self.scheduled_bus
        if nb is not None and nb not in out and self.has_test_cmd(nb):
            out.append(nb)
        return out

    # ----------------------------------------------------------------- routing
    def route_of(self, spec: FaultSpec, target: Target) -> Route:
        """The route of ``spec`` on ``target`` in this rig (not checked: see :meth:`check`)."""
        path = spec.route
        if path == "plant":
            return Route(path, self.plant_node(), self.plant_bus())
        node = target.name if target.kind == "node" else None
        if path == "runtime":
            return Route(path, node, self.node_bus(target.name))
        if path == "broker":
            return Route(path, node, target.name if target.kind == "bus" else self.node_controller_bus(target.name))
        return Route(path, node, None)

    def route(self, req: FaultRequest) -> Route:
        """The route of a request in this rig (not checked: see :meth:`check`)."""
        return self.route_of(req.fault, req.target)

    def check(self, req: FaultRequest, backend: Callable[[str], str]) -> Route:
        """The route of ``req``; :class:`UsageError` when this rig cannot apply it.

        ``backend(bus)`` names a bus's backend (bus faults need the embedded bus, ``rigbus``).
        """
        spec, t = req.fault, req.target
        head = f"{spec.name} on {t.name}"
        r = self.route(req)
        if r.path == "plant":
            if r.node is None:
                impls = ", ".join(self.profile.plant_impls) or "none in this profile"
                raise UsageError(f"{head}: no plant node in {self.cfg.path} (impl {impls})")
            if r.bus is None:
                raise UsageError(f"{head}: no bus of the plant carries TEST_CMD")
        elif t.kind == "node" and t.name not in self.cfg.nodes:
            raise UsageError(f"{head}: no node {t.name!r} in {self.cfg.path}")
        if r.path == "runtime":
            if not self.cfg.nodes[t.name].node_id:
                raise UsageError(f"{head}: a node's runtime applies {spec.name} only on the schedule "
                                 f"(node id 1..15); {t.name} has node id 0")
            if r.bus is None:
                raise UsageError(f"{head}: no bus of {t.name} carries TEST_CMD")
        if r.path == "broker":
            self._check_broker(head, t, r.bus, backend)
        return r

    def _check_broker(self, head: str, t: Target, bus: str | None, backend: Callable[[str], str]) -> None:
        if bus is None or bus not in self.cfg.bus:
            raise UsageError(f"{head}: no bus {t.name!r} in {self.cfg.path} (buses: {', '.join(self.cfg.bus)})")
        be = backend(bus)
        if be != "rigbus":
            where = f"{be} ({self.cfg.bus[bus].interface})" if be == "socketcan" else be
            raise UsageError(f"{head}: bus faults are injected by the embedded bus (rigbus); bus {bus} is "
                             f"{where}: not available there")


__all__ = ["Route", "Router"]
