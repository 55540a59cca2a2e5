"""``rig schedule show | check [--config FILE]``: the time-triggered matrix.

``show`` prints the matrix as a table (windows with their timing, the messages per basic cycle),
the bus load of every bus (the scheduled one from its matrix, the others from GenMsgCycleTime
and frame lengths, with worst-case bit stuffing) and the bus-limited minimum basic cycle.
``check`` validates the configuration with its schedule and its CPU plan (:mod:`rig.cpuplan`:
no step or broker can hold a CPU through another node's Tx enable window, no CPU planned over
its limit) and prints one line and the plan; exit 0, or 2 with ``error: ...`` naming the object
(``error: DAQ_SPOOL: 10 ms in rig.toml, 20 ms in dcs.dbc``, or both parties of a collision).
"""

from __future__ import annotations

from rig import cpuplan
from rig.config import display_path, load_config
from rig.cpuplan import load_tets
from rig.errors import ConfigError
from rig.schedule import LOAD_LIMIT, build_schedule, render, untimed_load


def add_subparser(sub) -> None:
    p = sub.add_parser("schedule", help="show or check the time-triggered schedule")
    s = p.add_subparsers(dest="schedule_cmd", metavar="ACTION", required=True, parser_class=type(p))
    show = s.add_parser("show", help="print the matrix with timing and bus load per bus")
    show.add_argument("--config", metavar="FILE", help="configuration file (default: config/rig.toml)")
    show.set_defaults(func=run_show)
    check = s.add_parser("check", help="validate the schedule and the CPU plan (exit 0 or 2)")
    check.add_argument("--config", metavar="FILE", help="configuration file (default: config/rig.toml)")
    check.add_argument("--tet", metavar="FILE",
                       help="step times measured by rig bench (its tets.json) instead of [nodes.*].tet_budget_us")
    check.set_defaults(func=run_check)


def run_show(args) -> int:
    cfg = load_config(args.config)
    print(render(cfg, build_schedule(cfg)))
    return 0


def run_check(args) -> int:
    cfg = load_config(args.config)
    sched = build_schedule(cfg)
    where = display_path(cfg.path)
    if sched is None:
        print(f"ok: {where}: no scheduled bus")
        return 0
    over = [b for b in cfg.bus if b != sched.bus and untimed_load(cfg, b).load >= LOAD_LIMIT]
    note = f"; bus {', '.join(over)} at or over {LOAD_LIMIT * 100:.0f} % load" if over else ""
    tets = load_tets(args.tet) if getattr(args, "tet", None) else None
    plan = cpuplan.check(cfg, sched, tets, source=f"{args.tet}" if tets else None)
    # (a plan with a collision does not load: load_config refuses it, naming both)
    if plan.overloaded:
        c = plan.overloaded[0]
        raise ConfigError(f"{where}: CPU plan: CPU {c} planned at {plan.utilisation[c] * 100:.0f} % "
                          f"(steps, spins and brokers), over {cpuplan.MAX_UTILISATION * 100:.0f} %")
    print(f"ok: {where}: schedule of bus {sched.bus}: {len(sched.windows)} windows, basic cycle "
          f"{sched.cycle_s * 1e3:g} ms x {sched.cycles}, scheduled load {sched.load() * 100:.1f} %{note}")
    for line in plan.lines():
        print(line)
    return 0
