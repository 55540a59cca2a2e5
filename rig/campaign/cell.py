"""One cell of a campaign, run where a worker runs it: a lockstep run of its scenario, its checks
and its metrics, as a :class:`CellResult`.

Everything a cell's result depends on comes in its :class:`CellTask` (the scenario, with its
seed, and the rig overrides); nothing comes from the worker (its process, its earlier cells, its
clock), so the same cell gives bit-identical results on any worker and in any order.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.campaign import metrics as cm
from rig.campaign.spec import Metric
from rig.scenario.spec import Scenario

VERDICTS = ("pass", "fail", "error")


@dataclass(frozen=True)
class CellTask:
    """What a worker needs to run one cell (picklable: it travels to other processes and hosts)."""

    index: int
    key: str
    scenario: Scenario
    config_path: str
    overrides: dict[str, Any]
    metrics: tuple[Metric, ...]
    attempt: int = 1


@dataclass
class CheckOutcome:
    name: str
    passed: bool
    value: Any
    limit: str


@dataclass
class CellResult:
    """A cell's verdict (``pass``, ``fail`` or ``error``), its checks and metrics, and where and how
    long it ran (``wall_s``, ``worker``: not part of the result proper)."""

    index: int
    verdict: str
    checks: list[CheckOutcome] = field(default_factory=list)
    metrics: dict[str, float | None] = field(default_factory=dict)
    error: str = ""
    wall_s: float = 0.0
    #: CPU seconds of the worker process for the cell (beside wall_s: what a loaded machine took)
    cpu_s: float = 0.0
    worker: str = ""
    attempts: int = 1

    @property
    def failed_checks(self) -> list[str]:
        return [c.name for c in self.checks if not c.passed]


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


@functools.lru_cache(maxsize=32)
def config_for(path: str, overrides_json: str):
    """The rig configuration of a cell, built in memory (cached per worker: cells share few)."""
    import tomllib

    from rig.config import load_config
    from rig.processes import absolutise_paths
    from rig.scenario.spec import apply_overrides

    p = Path(path)
    raw = absolutise_paths(tomllib.loads(p.read_text(encoding="utf-8")), p.parent)
    return load_config(p, data=apply_overrides(raw, json.loads(overrides_json), path))


def run_cell(task: CellTask) -> CellResult:
    """Run one cell in lockstep; an exception of the run is the cell's ``error``, not the worker's."""
    from rig import scenario as scn

    logging.getLogger("rig.runtime").setLevel(logging.ERROR)  # per-frame complaints: counted, not printed
    w0, c0 = time.monotonic(), time.process_time()
    sc = task.scenario
    try:
        cfg = config_for(task.config_path, json.dumps(task.overrides, sort_keys=True))
        drv = scn.LockstepDriver(cfg, seed=sc.scenario.seed)
        res = scn.run(sc, drv)
        checks = [CheckOutcome(c.name, bool(c.passed), _plain(c.value), c.limit) for c in res.checks]
        values: dict[str, float | None] = {}
        for m in task.metrics:
            values[m.name] = cm.compute(m, drv.trace, sc.scenario.duration_s)
            if not cm.within(m, values[m.name]):
                checks.append(CheckOutcome(f"metric {m.name} <= {m.max:g}", False, values[m.name], f"<= {m.max:g}"))
            elif m.max != float("inf"):
                checks.append(CheckOutcome(f"metric {m.name} <= {m.max:g}", True, values[m.name], f"<= {m.max:g}"))
    except Exception as exc:  # noqa: BLE001 - any failure of the run is this cell's error, reported with it
        return CellResult(task.index, "error", error=f"{type(exc).__name__}: {exc}".replace("\n", " "),
                          wall_s=time.monotonic() - w0, cpu_s=time.process_time() - c0, worker=worker_name(),
                          attempts=task.attempt)
    verdict = "pass" if all(c.passed for c in checks) else "fail"
    return CellResult(task.index, verdict, checks, values, wall_s=time.monotonic() - w0,
                      cpu_s=time.process_time() - c0, worker=worker_name(), attempts=task.attempt)


def _plain(v: Any) -> Any:
    """A check's measured value as plain JSON types (numpy scalars become floats)."""
    return json.loads(json.dumps(v, default=float))


__all__ = ["CellResult", "CellTask", "CheckOutcome", "VERDICTS", "config_for", "run_cell", "worker_name"]
