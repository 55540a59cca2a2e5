"""One rig under measurement: brought up, read while it runs, brought down.

The bring-up goes through the CLI's own ``rig up`` and ``rig down`` called in this process
(:func:`cli_up`, :func:`cli_down`); everything else a session does is a library call.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from rig.errors import BusError, RigError


# --------------------------------------------------------------------------- bring-up through the CLI
@dataclass(frozen=True)
class CliOutcome:
    """Exit code and the text (stdout, then stderr) of one in-process CLI call."""

    rc: int
    text: str


def _cli(argv: list[str]) -> CliOutcome:
    from rig.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    if rc == 130:
        raise KeyboardInterrupt
    return CliOutcome(rc, (out.getvalue() + err.getvalue()).strip())


def cli_up(config: Path, rig: str, dump_dir: Path | None) -> CliOutcome:
    """``rig up --config CONFIG --name RIG`` in this process, the nodes told to write their raw
    samples to ``dump_dir`` at exit (``$RIG_RUNTIME_DUMP``, set for the call only)."""
    saved = os.environ.get("RIG_RUNTIME_DUMP")
    if dump_dir is not None:
        os.environ["RIG_RUNTIME_DUMP"] = str(dump_dir)
    else:
        os.environ.pop("RIG_RUNTIME_DUMP", None)
    try:
        return _cli(["up", "--config", str(config), "--name", rig])
    finally:
        if saved is None:
            os.environ.pop("RIG_RUNTIME_DUMP", None)
        else:
            os.environ["RIG_RUNTIME_DUMP"] = saved


def cli_down(config: Path, rig: str) -> CliOutcome:
    """``rig down --name RIG --config CONFIG`` in this process."""
    return _cli(["down", "--name", rig, "--config", str(config)])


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
        self.up_s: float | None = None
        self.is_up = False

    def up(self) -> None:
        t = time.monotonic()
        got = cli_up(self.config, self.rig, self.dump_dir)
        self.up_s = round(time.monotonic() - t, 1)
        if got.rc != 0:
            lines = [ln for ln in got.text.splitlines() if ln.strip()]
            raise RigError(f"rig bench: rig up of {self.config.name} failed (exit {got.rc}): "
                           + " / ".join(ln.strip() for ln in lines[:4]))
        self.is_up = True

    def down(self) -> None:
        from rig.supervisor import supervisor_pid

        if supervisor_pid(self.run_dir) is None and not self.is_up:
            return
        cli_down(self.config, self.rig)
        self.is_up = False

    def remove(self) -> None:
        """Remove the run directory (logs and metrics) of a finished rig."""
        shutil.rmtree(self.run_dir, ignore_errors=True)

    def status(self) -> dict[str, Any]:
        from rig.supervisor import collect_status

        return collect_status(self.rig, self.run_dir)

    def pids(self, st: dict[str, Any] | None = None) -> dict[str, int]:
        st = st or self.status()
        out = {"supervisor": st["supervisor_pid"]}
        for kind in ("brokers", "nodes"):
            for n, p in st[kind].items():
                if p.get("pid"):
                    out[n] = p["pid"]
        return out

    def metrics(self, nodes: Sequence[str]) -> dict[str, dict[str, Any] | None]:
        from rig.metrics import read_metrics

        return {n: read_metrics(self.run_dir, n) for n in nodes}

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
