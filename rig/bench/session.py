"""One rig under measurement: brought up, read while it runs, brought down.

Bring-up and shutdown are :func:`rig.rigctl.up` and :func:`rig.rigctl.down`, the library calls
behind ``rig up`` and ``rig down``; the nodes are told to write their raw samples at exit through
the supervisor's environment (``$RIG_RUNTIME_DUMP``), never through this process's.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Sequence

from rig import rigctl
from rig.errors import BusError, RigError
from rig.rundir import RunDir


# --------------------------------------------------------------------------- the session
@dataclass(frozen=True)
class Scheduled:
    """A configuration's schedule (None: no scheduled bus) and its scheduled, autostarted nodes."""

    schedule: Any
    nodes: list[str]


def scheduled(cfg: Any) -> Scheduled:
    from rig.schedule import build_schedule

    sched = build_schedule(cfg)
    if sched is None:
        return Scheduled(None, [])
    names = [n for n, nc in cfg.nodes.items() if nc.node_id and sched.bus in nc.buses and nc.autostart]
    return Scheduled(sched, names)


class RigSession:
    """One rig brought up with ``rig up`` and stopped with ``rig down``; it reads the rig's state
    while it runs."""

    def __init__(self, config: Path, rig: str, *, dump_dir: Path | None = None):
        from rig import paths
        from rig.config import load_config

        self.config = Path(config)
        self.cfg = load_config(self.config)
        self.rig = rig
        self.dump_dir = dump_dir
        self.run_dir = paths.run_dir(rig, self.cfg.rig.run_root, create=False)
        self.rundir = RunDir(rig, self.run_dir)
        self.up_s: float | None = None
        self.is_up = False

    def up(self) -> None:
        env = {k: v for k, v in os.environ.items() if k != "RIG_RUNTIME_DUMP"}
        if self.dump_dir is not None:
            env["RIG_RUNTIME_DUMP"] = str(self.dump_dir)
        t = time.monotonic()
        try:
            rigctl.up(self.config, name=self.rig, env=env, owner=os.getpid())  # dies with the bench
        except RigError as exc:
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            raise RigError(f"rig bench: rig up of {self.config.name} failed: " + " / ".join(lines[:4])) from None
        finally:
            self.up_s = round(time.monotonic() - t, 1)
        self.is_up = True

    def down(self) -> None:
        if self.rundir.supervisor_pid() is None and not self.is_up:
            return
        try:
            rigctl.down(self.rig, config=self.config)
        except rigctl.NotUp:
            pass
        self.is_up = False

    def remove(self) -> None:
        """Remove the run directory (logs and metrics) of a finished rig."""
        shutil.rmtree(self.run_dir, ignore_errors=True)

    def status(self) -> dict[str, Any]:
        return rigctl.status(self.rundir)

    def pids(self, st: dict[str, Any] | None = None) -> dict[str, int]:
        st = st or self.status()
        out = {"supervisor": st["supervisor_pid"]}
        for kind in ("brokers", "nodes"):
            for n, p in st[kind].items():
                if p.get("pid"):
                    out[n] = p["pid"]
        return out

    def metrics(self, nodes: Sequence[str]) -> dict[str, dict[str, Any] | None]:
        return {n: self.rundir.metrics(n) for n in nodes}

    def broker_stats(self) -> dict[str, dict[str, Any] | None]:
        from rig.bus.control import rigbus_control
        from rig.processes import bus_backend

        out: dict[str, dict[str, Any] | None] = {}
        for b in self.cfg.bus:
            if bus_backend(self.cfg, b) != "rigbus":
                out[b] = None
                continue
            try:
                out[b] = rigbus_control(self.rig, b, {"op": "stats"}, run_root=self.cfg.rig.run_root)["stats"]
            except BusError:
                out[b] = None
        return out


def restarts(st0: dict[str, Any], st1: dict[str, Any]) -> dict[str, int]:
    """Restarts of each node between two status readings."""
    return {n: (st1["nodes"].get(n) or {}).get("restarts", 0) - (st0["nodes"].get(n) or {}).get("restarts", 0)
            for n in st0["nodes"]}
