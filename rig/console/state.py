"""What the console's page shows, gathered from the rig's public doors: the buses (:class:`Feed`),
the run directory (:meth:`rig.rundir.RunDir.status`, what ``rig status --json`` prints) and the
fault read-back of :class:`rig.console.actions.Actions`.

:meth:`ConsoleState.init` is the first event a page gets (its layout: panels, the schedule, the
fault catalogue, the commands, and the history), :meth:`ConsoleState.status` the one it gets
every second (nodes, time master, bus load, faults in force with their confirmation,
recordings), :meth:`ConsoleState.act` runs a button's action.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any
from collections.abc import Mapping

from rig.console.feed import HISTORY_S
from rig.errors import RigError, UsageError

#: Columns of the page's node table: (status key, path inside it).
NODE_FIELDS = {
    "state": ("state",), "pid": ("pid",), "restarts": ("restarts",), "lost_slots": ("lost_slots",),
    "tet_p99_us": ("tet_us", "p99"), "overruns": ("overruns",), "ref_jitter_p99_us": ("ref_jitter_us", "p99"),
    "cycle_count": ("cycle_count",), "time_master": ("time_master",), "reason": ("reason",),
}


def _get(d: Any, path: tuple[str, ...]) -> Any:
    for k in path:
        if not isinstance(d, Mapping):
            return None
        d = d.get(k)
    return d


def node_rows(st: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The page's node table from a ``rig status --json`` object."""
    out = {}
    for name, n in (st.get("nodes") or {}).items():
        row = {k: _get(n, path) for k, path in NODE_FIELDS.items()}
        last = n.get("last_exit") or {}
        row["last_exit"] = last.get("reason") if isinstance(last, Mapping) else None
        out[name] = row
    return out


def schedule_layout(sched: Any) -> dict[str, Any] | None:
    """The basic cycle as the page draws it (times in microseconds)."""
    if sched is None:
        return None
    return {"bus": sched.bus, "cycle_us": sched.cycle_s * 1e6, "cycles": sched.cycles, "nodes": sched.owners(),
            "node_ids": dict(sched.node_ids),
            "windows": [{"name": w.name, "kind": w.kind, "owner": w.owner, "offset_us": w.offset_s * 1e6,
                         "width_us": w.width_s * 1e6, "tx_enable_us": w.tx_enable_s * 1e6,
                         "messages": [s.name for s in w.slots]} for w in sched.windows]}


class ConsoleState:
    """The console's view of one running rig.

    Parameters
    ----------
    rd : rig.rundir.RunDir
        The rig's run directory.
    cfg : RigConfig
        Its configuration (the one its nodes run: ``supervisor.json`` names it).
    prof : rig.profile.Profile
        The system under test's profile.
    feed, actions
        The rig's :class:`rig.console.feed.Feed` (started) and
        :class:`rig.console.actions.Actions`.
    """

    def __init__(self, rd: Any, cfg: Any, prof: Any, feed: Any, actions: Any):
        self.rd, self.cfg, self.prof, self.feed, self.actions = rd, cfg, prof, feed, actions

    # ------------------------------------------------------------------ the page's first event
    def panels(self) -> list[dict[str, Any]]:
        qs = self.feed.quantities
        out = []
        for p in self.prof.console_panels:
            keys = [k for k in p.keys if k in qs]
            if keys:
                out.append({"title": p.title, "label": p.label,
                            "series": [{"key": k, "name": f"{qs[k].message}.{qs[k].signal}"} for k in keys]})
        return out

    def commands(self) -> dict[str, Any] | None:
        c = self.prof.commands
        if c is None or c.answer is None:
            return None
        return {"message": c.message, "setpoints": [k.removesuffix("_pct") for k in c.setpoint_keys],
                "laws": list(c.laws), "actuators": list(self.prof.actuators)}

    def init(self) -> dict[str, Any]:
        shown = {k for p in self.prof.console_panels for k in p.keys}
        readouts = [k for k in self.feed.quantities if k not in shown]
        return {"rig": self.rd.rig, "profile": self.prof.name, "panels": self.panels(), "readouts": readouts,
                "schedule": schedule_layout(self.feed.schedule), "catalogue": self.actions.catalogue_json(),
                "commands": self.commands(), "history_s": HISTORY_S, "history": self.feed.history(),
                "cycles": self.feed.cycles(),
                "fault_status": ({"message": self.prof.fault_status.message, "mask": self.prof.fault_status.mask}
                                 if self.prof.fault_status else None)}

    # ------------------------------------------------------------------ every second
    def status(self) -> dict[str, Any]:
        try:
            st = self.rd.status()
        except RigError as exc:
            return {"up": False, "error": str(exc), "nodes": {}, "faults": [],
                    "recordings": self.actions.recording.files()}
        try:
            faults = self.confirmed(self.actions.active())
        except RigError as exc:
            faults = [{"fault": "?", "target": "?", "confirmation": f"cannot read the faults: {exc}"}]
        rec = self.actions.recording
        return {"up": True, "rig": st.get("rig"), "phase": st.get("phase"), "time_master": st.get("time_master"),
                "law": st.get("law"), "mode": st.get("mode"), "membership": st.get("membership"),
                "membership_full": st.get("membership_full"), "bus_load_pct": st.get("bus_load_pct"),
                "nodes": node_rows(st), "faults": faults, "fault_mask": self.feed.fault_mask,
                "frames": dict(self.feed.frames), "frames_skipped": self.feed.skipped, "recording": rec.path.name if rec.active else None,
                "recordings": rec.files()}

    def confirmed(self, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The faults in force, each with what confirms it: for a fault of the plant its bit in
        the plant's fault-status frame on the bus; else the target's own report."""
        fs, mask = self.prof.fault_status, self.feed.fault_mask
        out = []
        for r in rows:
            r = dict(r)
            if r.get("owner") == "plant" and fs is not None:
                code = int(r.get("code") or 0)
                on = mask is not None and bool(mask >> code & 1)
                r["confirmed"] = on
                r["confirmation"] = (f"{fs.message} {fs.mask} bit {code} {'set' if on else 'not set'}"
                                     + (f" (0x{mask:08X})" if mask is not None else " (no frame yet)"))
            else:
                r["confirmed"] = not r.get("stale")
                r["confirmation"] = {"runtime": f"{r.get('target')} lists it in its metrics",
                                     "supervisor": f"supervisor: {r.get('target')} {r.get('detail') or 'in force'}",
                                     "broker": f"broker of {r.get('target')} applies it"}.get(
                                         str(r.get("source")), str(r.get("detail") or r.get("source")))
            out.append(r)
        return out

    # ------------------------------------------------------------------ the buttons
    def act(self, name: str, body: Mapping[str, Any]) -> dict[str, Any]:
        a = self.actions
        if name == "inject":
            return a.inject(body)
        if name == "clear":
            return a.clear(body)
        if name == "command":
            return a.command(body)
        if name == "record_start":
            return a.recording.start()
        if name == "record_stop":
            return a.recording.stop()
        raise UsageError(f"no action {name!r}")

    def recording_file(self, name: str) -> Path | None:
        return self.actions.recording.file(name)


__all__ = ["ConsoleState", "NODE_FIELDS", "node_rows", "schedule_layout"]
