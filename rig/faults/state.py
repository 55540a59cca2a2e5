"""What the live injector reads of a running rig: its processes, its nodes' metrics, its brokers.

:class:`RigState` asks the supervisor (:class:`rig.supervisor.Control`) and the embedded bus's
brokers (:func:`rig.bus.rigbus_control`); nothing else in the fault package talks to them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


class RigState:
    """One running rig, as the fault injector sees it.

    Parameters
    ----------
    cfg : RigConfig
    rig : str
        The rig's name.
    run_dir : Path
        Its run directory.
    """

    def __init__(self, cfg: Any, rig: str, run_dir: Path):
        from rig.supervisor import Control

        self.cfg = cfg
        self.rig = rig
        self.run_dir = run_dir
        self.control = Control(run_dir, rig)

    def processes(self) -> dict[str, Any]:
        """The supervisor's process table (``name -> {pid, kind, state, suspended...}``)."""
        return self.control.status().get("processes") or {}

    def node_pid(self, node: str) -> int | None:
        p = self.processes().get(node) or {}
        pid = p.get("pid")
        return int(pid) if isinstance(pid, int) else None

    def signal(self, node: str, sig: str) -> dict[str, Any]:
        """Have the supervisor send ``sig`` (``KILL``, ``STOP``, ``CONT``) to a node's process."""
        return self.control.signal(node, sig)

    def metrics(self, node: str) -> dict[str, Any] | None:
        """The node's metrics file (``RUN_DIR/metrics/NODE.json``), or None."""
        from rig.supervisor import read_json

        return read_json(self.run_dir / "metrics" / f"{node}.json")

    def supervisor_pid(self) -> int | None:
        from rig.supervisor import supervisor_pid

        return supervisor_pid(self.run_dir)

    def rigbus(self, bus: str, request: dict) -> dict:
        """One request to the broker of ``bus``; raises :class:`rig.errors.BusError`."""
        from rig.bus import rigbus_control

        return rigbus_control(self.rig, bus, request, run_root=self.cfg.rig.run_root)

    def backend(self, bus: str) -> str:
        from rig.processes import bus_backend

        return bus_backend(self.cfg, bus)

    def reachable(self, bus: str) -> bool:
        """Can the bus be opened without starting anything (a running broker, an interface)?"""
        if bus not in self.cfg.bus:
            return False
        be = self.backend(bus)
        if be == "rigbus":
            from rig.bus.control import broker_pid

            return broker_pid(self.rig, bus, self.cfg.rig.run_root) is not None
        if be == "socketcan":
            from rig.bus import interface_exists

            return interface_exists(self.cfg.bus[bus].interface)
        return True

    def rigbus_buses(self) -> list[str]:
        """The configured buses on the embedded bus whose broker runs."""
        return [b for b in self.cfg.bus if self.backend(b) == "rigbus" and self.reachable(b)]


def proc_state(pid: int) -> str | None:
    """The state letter of a process (R, S, T, Z...) or None when it does not exist."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read().decode(errors="replace")
    except OSError:
        return None
    i = data.rfind(")")
    return data[i + 2: i + 3] if i >= 0 else None


__all__ = ["RigState", "proc_state"]
