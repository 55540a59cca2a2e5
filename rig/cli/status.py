"""``rig status [--json] [--name RIG]``: processes, cycle metrics, membership, bus load, faults.

The supervisor's state file gives pid, state and restarts per process; each node's metrics file
gives its cycle metrics (lost slots, guardian refusals, slot offset, TET, overruns); the current
time master's metrics give the membership vector; the core's status gives the law; the brokers
give the bus load. ``--json`` prints one JSON object (keys in docs/status-json.md). A rig that is
not up: ``error: rig "NAME" is not up (no supervisor in RUN_DIR)``, exit 2.
"""

from __future__ import annotations

import json
from typing import Any

from rig import rigctl


def add_subparser(sub) -> None:
    p = sub.add_parser("status", help="show the rig's processes, cycle metrics, membership, bus load and faults")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--config", help="configuration file, for its [rig] table (name, run_root)")
    p.set_defaults(func=run_status)


def run_status(args) -> int:
    st = rigctl.status(args.name, config=args.config)
    if args.json:
        print(json.dumps(st, indent=1, default=str))
    else:
        print(render(st))
    return 0


def _f(v: Any, nd: int = 0) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _triple(d: dict, keys: tuple[str, ...]) -> str:
    vals = [d.get(k) for k in keys]
    if all(v is None for v in vals):
        return "-"
    return "/".join(_f(v) for v in vals)


def render(st: dict[str, Any]) -> str:
    """The text form of ``rig status``: a header, one row per process, then membership, buses, faults."""
    out = []
    head = f'rig "{st["rig"]}" {st.get("phase")} {st.get("uptime_s", 0):.0f} s (supervisor pid {st.get("supervisor_pid")}, run dir {st.get("run_dir")})'
    out.append(head)
    mode = f" ({st['mode']})" if st.get("mode") not in (None, "") else ""
    out.append(f"time master: {st.get('time_master') or '-'}    law: {st.get('law') or '-'}{mode}")
    out.append("")
    cols = ("NODE", "PID", "STATE", "RESTARTS", "CYCLE", "LOST", "GUARD", "OFFSET p50/p99/max us",
            "TET p50/max us", "OVERRUNS", "HB s")
    rows = [cols]
    for name, n in st["nodes"].items():
        rows.append((
            name + ("*" if n.get("time_master") else ""),
            _f(n.get("pid")),
            n.get("state") or "-",
            _f(n.get("restarts")),
            _f(n.get("cycle")),
            _f(n.get("lost_slots")),
            _f(n.get("guardian_refusals")),
            _triple(n.get("slot_offset_us") or {}, ("p50", "p99", "max")),
            _triple(n.get("tet_us") or {}, ("p50", "max")),
            _f(n.get("overruns")),
            _f(n.get("heartbeat_age_s"), 1),
        ))
    for name, b in (st.get("brokers") or {}).items():
        rows.append((name, _f(b.get("pid")), b.get("state") or "-", _f(b.get("restarts")), *["-"] * 7))
    widths = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    for r in rows:
        out.append("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
    problems = [(k, v) for k, v in st["nodes"].items() if v.get("state") in ("failed", "restarting") and v.get("reason")]
    for k, v in problems:
        out.append(f"  {k}: {v['state']}: {v['reason']}")
    out.append("(* = time master)")
    out.append("")
    mem = st.get("membership") or {}
    if mem:
        n_in = sum(1 for v in mem.values() if v)
        vec = " ".join(f"{k}{'+' if v else '-'}" for k, v in mem.items())
        out.append(f"membership: {n_in}/{len(mem)}  {vec}")
    else:
        out.append("membership: - (no node on the schedule)")
    loads = st.get("bus_load_pct") or {}
    buses = st.get("buses") or {}
    parts = []
    for b, v in loads.items():
        be = (buses.get(b) or {}).get("backend")
        parts.append(f"{b} {'-' if v is None else f'{v:.1f} %'} ({be})")
    out.append("bus load: " + ("  ".join(parts) if parts else "-"))
    faults = st.get("faults") or []
    if not faults:
        out.append("faults: none")
    else:
        out.append(f"faults: {len(faults)}")
        for f in faults:
            extra = ", ".join(f"{k}={v}" for k, v in f.items() if k not in ("node", "source", "name"))
            out.append(f"  {f.get('node')}: {f.get('name')} ({f.get('source')}){': ' + extra if extra else ''}")
    return "\n".join(out)
