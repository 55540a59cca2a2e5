"""``rig bus``: statistics, clients and fault injection of the embedded CAN buses.

::

    rig bus stats [BUS ...] [--json] [--window-s S]   frames, bus load, per-ID counts, errors
    rig bus clients [BUS ...] [--json]                the processes attached to each bus
    rig bus fault BUS [--drop PCT] [--corrupt PCT] [--delay-ms MS] [--seed N] [--clear]
                      [--error-frames N] [--bus-off CLIENT] [--recover CLIENT]
    rig bus stop BUS                                  stop the broker (attached clients restart it)

``BUS`` is a bus name (``dcs``) of the rig ``--name``/``$RIG_NAME``, or ``RIG/BUS``. Without
``BUS``, ``stats`` and ``clients`` show every bus of the rig that has a broker (or left its
statistics file). ``CLIENT`` of ``--bus-off`` is a client id, a pid or a client name (see
``rig bus clients``).
"""

from __future__ import annotations

import json
import os
import time

from rig import paths
from rig.bus import control
from rig.errors import BusError, RigError, UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("bus", help="statistics, clients and fault injection of the embedded CAN buses")
    s = p.add_subparsers(dest="bus_cmd", metavar="ACTION", required=True, parser_class=type(p))

    def common(q, many: bool) -> None:
        if many:
            q.add_argument("bus", nargs="*", metavar="BUS", help="bus name or RIG/BUS (default: every bus with a broker)")
        else:
            q.add_argument("bus", metavar="BUS", help="bus name or RIG/BUS")
        q.add_argument("--name", metavar="RIG", help="which rig (default: $RIG_NAME, else [rig].name, else 'default')")
        q.add_argument("--config", metavar="FILE", help="configuration, for its [rig] table (name, run_root)")

    st = s.add_parser("stats", help="frames, bus load, per-ID counts, errors and disconnects")
    common(st, True)
    st.add_argument("--json", action="store_true", help="print one JSON object per bus name")
    st.add_argument("--window-s", type=float, default=1.0, metavar="S", help="bus load window in seconds (default 1)")
    st.set_defaults(func=run_stats)

    cl = s.add_parser("clients", help="the processes attached to each bus")
    common(cl, True)
    cl.add_argument("--json", action="store_true", help="print JSON")
    cl.set_defaults(func=run_clients)

    f = s.add_parser("fault", help="inject bus-level faults")
    common(f, False)
    f.add_argument("--drop", type=float, metavar="PCT", help="drop this per cent of frames")
    f.add_argument("--corrupt", type=float, metavar="PCT", help="flip one payload bit in this per cent of frames")
    f.add_argument("--delay-ms", type=float, metavar="MS", help="deliver every frame this much later")
    f.add_argument("--seed", type=int, help="seed of the fault random generator (reproducible runs)")
    f.add_argument("--clear", action="store_true", help="remove drop, corrupt and delay faults first")
    f.add_argument("--error-frames", type=int, metavar="N", help="inject N error frames")
    f.add_argument("--bus-off", metavar="CLIENT", help="force a client bus-off (id, pid or name)")
    f.add_argument("--recover", metavar="CLIENT", help="bring a bus-off client back")
    f.set_defaults(func=run_fault)

    sp = s.add_parser("stop", help="stop the broker of a bus")
    common(sp, False)
    sp.set_defaults(func=run_stop)


# ---------------------------------------------------------------------------- naming
def _rig_and_root(args) -> tuple[str, str]:
    cfg_name, root = "", ""
    if args.config or os.environ.get("RIG_CONFIG"):
        from rig.config import load_config

        cfg = load_config(args.config)
        cfg_name, root = cfg.rig.name, cfg.rig.run_root
    return paths.rig_name(args.name or os.environ.get("RIG_NAME") or cfg_name or None), root


def _targets(args, many: bool) -> list[tuple[str, str]]:
    """(rig, bus) pairs named on the command line."""
    rig, _root = _rig_and_root(args)
    names = args.bus if many else [args.bus]
    out = []
    for n in names:
        r, b = (n.split("/", 1) if "/" in n else (rig, n))
        try:
            out.append((paths.rig_name(r), control.check_bus_name(b)))
        except RigError as exc:
            raise UsageError(f"rig bus: {n}: {exc}") from None
    if not out:
        d = paths.run_dir(rig, _root, create=False)
        found = sorted({p.name[4:-len(".sock")] for p in d.glob("bus-*.sock")} |
                       {p.name[4:-len(".stats.json")] for p in d.glob("bus-*.stats.json")})
        if not found:
            raise BusError(f'rig "{rig}": no embedded bus has a broker or statistics in {d}')
        out = [(rig, b) for b in found]
    return out


def _root(args) -> str:
    return _rig_and_root(args)[1]


# ---------------------------------------------------------------------------- stats
def _get_stats(rig: str, bus: str, root: str, window_s: float) -> dict:
    try:
        return control.rigbus_control(rig, bus, {"op": "stats", "window_s": window_s}, run_root=root)["stats"]
    except BusError:
        st = control.read_stats_file(rig, bus, root)
        if st is None:
            raise
        st["running"] = False
        return st


def run_stats(args) -> int:
    if not 0.01 <= args.window_s <= 1.99:
        raise UsageError(f"rig bus stats: --window-s: expected a number in [0.01, 1.99], got {args.window_s:g}")
    root = _root(args)
    all_stats = {f"{r}/{b}": _get_stats(r, b, root, args.window_s) for r, b in _targets(args, True)}
    if args.json:
        print(json.dumps(all_stats, indent=1))
        return 0
    print("\n\n".join(render_stats(st) for st in all_stats.values()))
    return 0


def render_stats(st: dict) -> str:
    """The text form of one bus's statistics."""
    if st.get("running"):
        state = f"broker pid {st['pid']}, up {st['uptime_s']:.1f} s"
    else:
        age = time.time() - st.get("t", 0)
        state = f"broker not running; statistics written {age:.0f} s ago"
    e = st["errors"]
    d = st["disconnects"]
    bp = st["backpressure"]
    f = st["faults"]
    faults = ", ".join(x for x in (
        f"drop {f['drop_pct']:g} %" if f["drop_pct"] else "",
        f"corrupt {f['corrupt_pct']:g} %" if f["corrupt_pct"] else "",
        f"delay {f['delay_ms']:g} ms" if f["delay_ms"] else "") if x) or "none"
    lines = [
        f"bus {st['bus']} of rig {st['rig']} ({state}; {st['bitrate']} bit/s, bit timing {'on' if st['bit_timing'] else 'off'})",
        f"  frames     {st['frames']} on the bus ({st['frames_in']} from clients), {st['bytes']} payload bytes",
        f"  bus load   {st['bus_load_pct']:.1f} % over {st['load_window_s']:g} s, {st['bus_load_avg_pct']:.1f} % since start "
        f"(busy {st['busy_s']:.3f} s)",
        f"  clients    {st['clients']} attached, {st['clients_total']} since start; disconnects: "
        f"{d['closed']} closed, {d['stalled']} stalled, {d['refused']} refused",
        f"  errors     {e['error_frames']} error frames ({e['injected_error_frames']} injected), {e['corrupted']} corrupted, "
        f"{e['dropped']} dropped, {e['bad_records']} bad records, {e['bus_off_dropped']} from bus-off nodes",
        f"  held back  {bp['events']} times, {bp['held_s']:.3f} s{' (now)' if bp['active'] else ''}",
        f"  faults     {faults}",
    ]
    ids = list(st["per_id"].items())
    if ids:
        lines.append("  per id     " + "  ".join(f"{k} {v}" for k, v in ids[:12]) + (f"  ... ({len(ids)} ids)" if len(ids) > 12 else ""))
        for i in range(12, len(ids), 12):
            lines.append("             " + "  ".join(f"{k} {v}" for k, v in ids[i : i + 12]))
    return "\n".join(lines)


# ---------------------------------------------------------------------------- clients
def run_clients(args) -> int:
    root = _root(args)
    res = {}
    for r, b in _targets(args, True):
        res[f"{r}/{b}"] = control.rigbus_control(r, b, {"op": "clients"}, run_root=root)["clients"]
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    out = []
    for key, clients in res.items():
        out.append(f"bus {key}: {len(clients)} client(s)")
        out.append(f"  {'id':>5} {'pid':>7}  {'name':<20} {'tx':>9} {'rx':>9} {'backlog':>7}  flags")
        for c in clients:
            flags = [x for x, on in (("own", c["receive_own_messages"]), ("fd", c["fd"]), ("tx-only", not c["receive"]),
                                     ("filtered", bool(c["filters"])), ("BUS-OFF", c["bus_off"])) if on]
            out.append(f"  {c['id']:>5} {c['pid']:>7}  {c['name'][:20]:<20} {c['tx_frames']:>9} {c['rx_frames']:>9} "
                       f"{c['backlog_frames']:>7}  {' '.join(flags)}")
    print("\n".join(out))
    return 0


# ---------------------------------------------------------------------------- faults
def _target(text: str):
    return int(text) if text.isdigit() else text


def run_fault(args) -> int:
    (rig, bus), = _targets(args, False)
    root = _root(args)
    req: dict = {"op": "fault"}
    if args.clear:
        req["clear"] = True
    for opt, key in (("drop", "drop_pct"), ("corrupt", "corrupt_pct")):
        v = getattr(args, opt)
        if v is not None:
            if not 0 <= v <= 100:
                raise UsageError(f"rig bus fault: --{opt}: expected a per cent in [0, 100], got {v:g}")
            req[key] = v
    if args.delay_ms is not None:
        if not 0 <= args.delay_ms <= 10000:
            raise UsageError(f"rig bus fault: --delay-ms: expected 0..10000 ms, got {args.delay_ms:g}")
        req["delay_ms"] = args.delay_ms
    if args.seed is not None:
        req["seed"] = args.seed
    did = False
    if len(req) > 1:
        f = control.rigbus_control(rig, bus, req, run_root=root)["faults"]
        print(f"bus {rig}/{bus}: faults: drop {f['drop_pct']:g} %, corrupt {f['corrupt_pct']:g} %, delay {f['delay_ms']:g} ms")
        did = True
    if args.error_frames is not None:
        if not 1 <= args.error_frames <= 10000:
            raise UsageError(f"rig bus fault: --error-frames: expected 1..10000, got {args.error_frames}")
        control.rigbus_control(rig, bus, {"op": "error_frames", "count": args.error_frames}, run_root=root)
        print(f"bus {rig}/{bus}: injected {args.error_frames} error frame(s)")
        did = True
    for opt, on in (("bus_off", True), ("recover", False)):
        t = getattr(args, opt)
        if t is not None:
            r = control.rigbus_control(rig, bus, {"op": "bus_off", "target": _target(t), "on": on}, run_root=root)
            ids = ", ".join(map(str, r["clients"]))
            print(f"bus {rig}/{bus}: client(s) {ids} {'bus-off' if on else 'back on the bus'}")
            did = True
    if not did:
        f = control.rigbus_control(rig, bus, {"op": "fault"}, run_root=root)["faults"]
        print(f"bus {rig}/{bus}: faults: drop {f['drop_pct']:g} %, corrupt {f['corrupt_pct']:g} %, delay {f['delay_ms']:g} ms")
    return 0


def run_stop(args) -> int:
    (rig, bus), = _targets(args, False)
    control.rigbus_control(rig, bus, {"op": "stop"}, run_root=_root(args))
    print(f"bus {rig}/{bus}: broker stopped")
    return 0
