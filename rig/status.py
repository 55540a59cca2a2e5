"""The object ``rig status --json`` prints, collected from a run directory (:meth:`RunDir.status`).

Keys are documented in docs/status-json.md. Every value comes from a :class:`rig.rundir.Snapshot`
(the supervisor's state file and the nodes' metrics, read once) and the brokers' stats files;
the time master and the faults are the run directory's own (:meth:`RunDir.time_master`,
:meth:`RunDir.faults`). The node listed first for the law is the profile's ``status_order``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any
from collections.abc import Mapping

from rig.metrics import num

if TYPE_CHECKING:
    from rig.rundir import RunDir, Snapshot


def _pick(d: Any, *keys: str) -> dict[str, Any]:
    d = d if isinstance(d, dict) else {}
    return {k: num(d.get(k)) for k in keys}


def _base(p: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "pid": p.get("pid"),
        "state": p.get("state"),
        "restarts": p.get("restarts", 0),
        "last_exit": p.get("last_exit"),
        "reason": p.get("reason"),
    }


def broker_row(rd: RunDir, p: Mapping[str, Any]) -> dict[str, Any]:
    """A broker's entry of ``brokers``."""
    bst = rd.bus_stats(str(p.get("bus"))) or {}
    errors = bst.get("errors")
    return {
        **_base(p),
        "bus": p.get("bus"),
        "clients": num(bst.get("clients")),
        "frames": num(bst.get("frames")),
        "errors": {k: num(v) for k, v in errors.items()} if isinstance(errors, dict) else {},
        "faults": bst.get("faults"),
    }


def node_row(snap: Snapshot, name: str, p: Mapping[str, Any]) -> dict[str, Any]:
    """A node's entry of ``nodes`` (``time_master`` is set by :func:`collect`)."""
    m = snap.metrics.get(name) or {}
    current = snap.current(name)
    hb = snap.heartbeat_age_s.get(name) if m else None
    rx = m.get("rx") if isinstance(m.get("rx"), dict) else {}
    tx = m.get("tx") if isinstance(m.get("tx"), dict) else None
    lost = m.get("lost_recent")
    return {
        **_base(p),
        "node_id": p.get("node_id"),
        "scheduled": p.get("scheduled"),
        "suspended": bool(p.get("suspended")),
        "metrics_current": current,
        "heartbeat_age_s": round(hb, 3) if hb is not None else None,
        "uptime_s": round(snap.wall - float(m["started"]), 3) if current and num(m.get("started")) else None,
        "rate_hz": num(m.get("rate_hz")),
        "cycle": num(m.get("cycle")),
        "cycle_count": num(m.get("cycle_count")),
        "time_master": bool(m.get("time_master")) if m else False,
        "lost_slots": num(m.get("lost_slots")),
        "lost_recent": [x for x in lost if isinstance(x, dict)][-8:] if isinstance(lost, list) else [],
        "guardian_refusals": num(m.get("guardian_refusals")),
        "late_steps": num(m.get("late_steps")),
        "slot_offset_us": _pick(m.get("slot_offset_us"), "p50", "p99", "max"),
        "ref_jitter_us": _pick(m.get("ref_jitter_us"), "p50", "p99", "max"),
        "tet_us": _pick(m.get("tet_us"), "p50", "p99", "max"),
        "overruns": num(m.get("overruns")),
        "rx_frames": num(rx.get("frames")),
        "rx_errors": {k: num(v) for k, v in rx.items() if k != "frames"},
        "tx_frames": num(tx.get("frames")) if tx is not None else None,
        "tx_errors": num(tx.get("errors")) if tx is not None else None,
        "bus_reconnects": num(m.get("bus_reconnects")),
        "standby": p.get("standby"),
    }


def membership(snap: Snapshot, master: str | None) -> tuple[list[str], dict[str, bool]]:
    """(scheduled nodes, membership): the master's vector, for every scheduled node first."""
    scheduled = [n for n, p in snap.processes.items() if p.get("kind") == "node" and p.get("scheduled")]
    src = snap.metrics.get(master) if master else None
    vec = src.get("membership") if src and isinstance(src.get("membership"), dict) else {}
    out = {n: vec.get(n) is True for n in scheduled}
    for n, v in vec.items():
        if n not in out:
            out[n] = v is True
    return scheduled, out


def law_node(snap: Snapshot, status_order: tuple[str, ...]) -> str | None:
    """The node whose status reports a law: the profile's ``status_order`` first, then the rest
    in the state file's order."""
    rank = {n: i for i, n in enumerate(status_order)}
    for name in sorted(snap.metrics, key=lambda n: rank.get(n, len(rank))):
        st = snap.metrics[name].get("status")
        if isinstance(st, dict) and st.get("law") is not None:
            return name
    return None


def _status_order() -> tuple[str, ...]:
    from rig.profile import load as load_profile

    return tuple(load_profile().status_order)


def collect(rd: RunDir, snap: Snapshot) -> dict[str, Any]:
    """The ``rig status --json`` object of ``rd`` from ``snap`` (a live supervisor's)."""
    procs = snap.processes
    nodes: dict[str, Any] = {}
    brokers: dict[str, Any] = {}
    for name, p in procs.items():
        if p.get("kind") != "node":
            brokers[name] = broker_row(rd, p)
        else:
            nodes[name] = node_row(snap, name, p)
    master = rd.time_master(snap)
    for name in nodes:
        nodes[name]["time_master"] = name == master
    scheduled, mem = membership(snap, master)
    ln = law_node(snap, _status_order())
    law_status = (snap.metrics[ln].get("status") or {}) if ln else {}
    state = snap.state
    buses = state.get("buses") or {}
    return {
        "rig": rd.rig,
        "up": True,
        "phase": state.get("phase"),
        "supervisor_pid": snap.sup_pid,
        "uptime_s": round(snap.wall - float(state.get("started") or snap.wall), 3),
        "run_dir": str(rd.path),
        "config": state.get("config"),
        "time_master": master,
        "law": law_status.get("law") if ln else None,
        "law_node": ln,
        "mode": law_status.get("mode") if ln else None,
        "nodes": nodes,
        "brokers": brokers,
        "membership": mem,
        "membership_full": all(mem.get(n) for n in scheduled),
        "buses": {b: {"backend": i.get("backend"), "bitrate": i.get("bitrate")} for b, i in buses.items()},
        "bus_load_pct": {b: rd.bus_load(b, i) for b, i in buses.items()},
        "faults": [f.as_status() for f in rd.faults(snap) if f.source != "registry"],
    }
