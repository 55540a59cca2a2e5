"""Membership and readiness: when ``rig up`` may say the rig is up, and what it says when not.

The rig is up when every process is ``running`` and every node on the schedule is in the current
time master's membership vector. The time master is picked from the metrics files of the running
nodes (:func:`rig.rundir.pick_time_master`, the same pick ``rig status`` makes). A node counts
as a member if its bit was set in one of the master's vectors of the last
:data:`MEMBER_WINDOW_S`: one slot lost on a loaded machine does not hold ``rig up`` back.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Iterable

from rig.processes import NodeProcess
from rig.proctable import Proc
from rig.rundir import last_log_line, pick_time_master, read_json

#: ``rig up``: a scheduled node counts as a member if it was in the membership this recently.
MEMBER_WINDOW_S = 2.0


@dataclass(frozen=True)
class Membership:
    """The current time master (None: no node says it is) and its membership vector."""

    master: str | None
    vector: dict[str, Any]


def current_membership(procs: Iterable[Proc]) -> Membership:
    """The time master among the running processes whose metrics their current pid wrote."""
    metrics: list[tuple[str, dict[str, Any]]] = []
    for p in procs:
        if p.metrics_path is None or p.state != "running":
            continue
        m = read_json(p.metrics_path)
        if m and m.get("pid") == p.pid:
            metrics.append((p.name, m))
    master = pick_time_master(metrics)
    if master is None:
        return Membership(None, {})
    mem = dict(metrics)[master].get("membership")
    return Membership(master, dict(mem) if isinstance(mem, dict) else {})


def _why_not_up(p: Proc, scheduled: bool, member: bool, master: str | None) -> str:
    """Why ``p`` holds the rig back ("" when it does not)."""
    if p.state == "failed":
        return p.reason
    if p.state == "restarting":
        return f"restarting after it {p.reason}" if p.reason else "restarting"
    if p.state == "starting":
        line = last_log_line(p.log_path)
        return "no heartbeat yet (no metrics file)" + (f"; last log line: {line}" if line else "")
    if p.state == "stopped":
        return "stopped"
    if scheduled and not member:
        return (
            f"running, but not in the membership of time master {master}"
            if master else "running, but no time master is sending REF (no node reports time_master)"
        )
    return ""


class Readiness:
    """Watches one ``rig up``: :meth:`check` returns None while coming up, the report once up,
    failed, or timed out (the ``--ready-fd`` message, see :func:`rig.rigctl.up`)."""

    def __init__(self, rig: str, run_dir: Path, up_timeout_s: float, started_mono: float):
        self.rig = rig
        self.run_dir = run_dir
        self.up_timeout_s = up_timeout_s
        self.started_mono = started_mono
        self._last_member: dict[str, float] = {}

    def check(self, procs: list[Proc], now: float) -> dict[str, Any] | None:
        scheduled = [p.name for p in procs if isinstance(p.spec, NodeProcess) and p.spec.scheduled]
        mem = current_membership(procs)
        for n in scheduled:
            if mem.vector.get(n) is True:
                self._last_member[n] = now
        member = {n: now - self._last_member.get(n, -math.inf) <= MEMBER_WINDOW_S for n in scheduled}
        all_running = all(p.state == "running" for p in procs)
        full = all(member.values())
        failed = any(p.state == "failed" for p in procs)
        timed_out = now - self.started_mono > self.up_timeout_s
        if not (all_running and full) and not failed and not timed_out:
            return None
        ok = all_running and full
        # Failing early because a process failed: name the processes that failed, not those that
        # were still on their way up; at the timeout, name every process that is not up.
        early = not ok and not timed_out
        rows: dict[str, dict[str, Any]] = {}
        for p in procs:
            row: dict[str, Any] = {"state": p.state, "pid": p.pid, "restarts": p.restarts}
            if not (early and p.state not in ("failed", "restarting")):
                why = _why_not_up(p, p.name in member, member.get(p.name, False), mem.master)
                if why:
                    row["reason"] = why
            rows[p.name] = row
        return {
            "ok": ok,
            "rig": self.rig,
            "pid": os.getpid(),
            "run_dir": str(self.run_dir),
            "elapsed_s": round(now - self.started_mono, 2),
            "up_timeout_s": self.up_timeout_s,
            "timed_out": timed_out and not ok,
            "time_master": mem.master,
            "membership": member,
            "processes": rows,
        }
