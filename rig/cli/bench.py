"""``rig bench``: benchmarks of the whole rig and of its parts.

::

    rig bench [--quick] [--json FILE] [--soak SECONDS] [--config FILE] [--cycles MS,MS,...] [--markdown FILE]
    rig bench bus [--quick] [--json FILE]
    rig bench schedule [--quick] [--json FILE] [--config FILE]
    rig bench restart [--kills N] [--node NAME] [--json FILE] [--config FILE]

The bare ``rig bench`` runs everything (:mod:`rig.bench`): the schedule check's bus-limited
minimum basic cycle, the lockstep harness's speed, the broker's latency and throughput (the
quick form of ``rig bench bus``), the whole rig brought up as by ``rig up`` and measured from
outside (slot offset error per node against a bare absolute-deadline loop run in the same
window, REF jitter, sensor-to-demand latency, plant TET and overruns, CPU per process and in
total, bus load per bus), then the smallest basic cycle the rig holds without lost slots.
Each goal is printed with "met" or "NOT met" beside it. ``--quick`` takes about 2 minutes,
the full run about 5; ``--soak SECONDS`` measures the rig that long (600 s checks the 10-minute
overrun goal). A live status line on stderr shows each phase; the table goes to stdout, and
``--json FILE`` writes every figure (``--markdown FILE`` the table for a README).

``bus``: the embedded CAN bus (:mod:`rig.bus.bench`): ping-pong round-trip latency (p50, p99,
max) and lossless throughput from one sender to 3 receivers, with bit-timing emulation off and
on, against a raw Unix-socket ping-pong measured in the same run (direct, and through a relay
process, which is the floor of any broker), with the ratios.

``schedule``: the runtime alone (:mod:`rig.bench.schedule`): the scheduled nodes as bench nodes
that only fill their slots, slot offset error against a bare sleep loop over 60 s (10 s quick).

``restart``: :mod:`rig.bench.restart`: SIGKILL to each node in turn, the time until its first
frame in its slot again, with every node restarted cold and then taken over by its warm standby.

Each sub-benchmark is one entry of :data:`BENCHMARKS` (``name -> (help, add_arguments, run)``),
so more can be added beside them.
"""

from __future__ import annotations

import json
from pathlib import Path

from rig.errors import UsageError


def _json_path(args, what: str) -> Path | None:
    out = Path(args.json) if args.json else None
    if out is not None and not out.parent.is_dir():
        raise UsageError(f"{what}: --json {args.json}: directory {out.parent} does not exist")
    return out


def _bus_args(p) -> None:
    p.add_argument("--quick", action="store_true", help="fewer round trips and frames (a few seconds)")
    p.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")


def _bus_run(args) -> int:
    from rig.bus import bench

    out = _json_path(args, "rig bench bus")
    res = bench.run(quick=args.quick)
    print(bench.report(res))
    if out is not None:
        out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


def _schedule_args(p) -> None:
    p.add_argument("--quick", action="store_true", help="measure 10 s instead of 60 s")
    p.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    p.add_argument("--config", metavar="FILE", help="configuration whose schedule is measured")


def _schedule_run(args) -> int:
    from rig.bench import schedule as schedule_bench

    out = _json_path(args, "rig bench schedule")
    res = schedule_bench.run(args.quick, out, config=args.config)
    print(schedule_bench.report(res))
    return 0


def _restart_args(p) -> None:
    p.add_argument("--kills", type=int, default=20, help="SIGKILLs per mode, to the nodes in turn (default 20)")
    p.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    p.add_argument("--config", metavar="FILE", help="configuration of the rig (default: $RIG_CONFIG or config/rig.toml)")
    p.add_argument("--node", metavar="NAME", action="append", default=[],
                   help="kill only this node (repeatable; default: every restartable node), e.g. --node core "
                        "for the backup master's takeover")


def _restart_run(args) -> int:
    from rig.bench import restart

    out = _json_path(args, "rig bench restart")
    res = restart.run(args.kills, args.config, only=args.node)
    print(restart.report(res))
    if out is not None:
        out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


#: name -> (help, add_arguments(parser), run(args) -> int)
BENCHMARKS = {
    "bus": ("the embedded CAN bus: ping-pong latency and lossless throughput to 3 receivers", _bus_args, _bus_run),
    "schedule": ("the runtime's slot timing with bench nodes, against a bare sleep loop", _schedule_args,
                 _schedule_run),
    "restart": ("a node's time off the bus after SIGKILL: restarted cold and by its warm standby", _restart_args,
                _restart_run),
}


def _cycles(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UsageError(f"rig bench --cycles: expected basic cycles in ms separated by commas (10,8,6), "
                         f"got {text!r}") from None
    if not vals or any(not v > 0 for v in vals):
        raise UsageError(f"rig bench --cycles: expected positive basic cycles in ms (10,8,6), got {text!r}")
    return tuple(sorted(set(vals), reverse=True))


def _positive(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return v


def _rig_run(args) -> int:
    from rig import bench

    _json_path(args, "rig bench")
    md = Path(args.markdown) if args.markdown else None
    if md is not None and not md.parent.is_dir():
        raise UsageError(f"rig bench: --markdown {args.markdown}: directory {md.parent} does not exist")
    plan = bench.Plan.make(args.quick, args.soak)
    if args.cycles:
        plan.cycles_ms = _cycles(args.cycles)
    tet = Path(args.tet) if args.tet else None
    if tet is not None and not tet.parent.is_dir():
        raise UsageError(f"rig bench: --tet {args.tet}: directory {tet.parent} does not exist")
    from rig.signals import Signals

    with Signals():  # SIGTERM and SIGHUP stop the bench like Ctrl-C: its rig goes down (and dies with it anyway)
        res = bench.run(args.quick, args.json, config=args.config, soak_s=args.soak, plan=plan)
    print(bench.report(res))
    if md is not None:
        md.write_text(bench.markdown(res) + "\n")
    if tet is not None:
        from rig.config import load_config
        from rig.cpuplan import tets_from_bench

        tet.write_text(json.dumps(tets_from_bench(res, load_config(args.config)), indent=1) + "\n")
    return 0


def add_subparser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: the whole rig (default), bus, schedule",
                       description="Benchmark the whole rig (without a BENCHMARK), or one part of it.")
    p.add_argument("--quick", action="store_true", help="short phases (about 2 minutes in all)")
    p.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    p.add_argument("--soak", metavar="SECONDS", type=_positive,
                   help="measure the rig this long (600: the 10-minute overrun goal)")
    p.add_argument("--config", metavar="FILE", help="configuration of the rig (default: $RIG_CONFIG or config/rig.toml)")
    p.add_argument("--cycles", metavar="MS,MS,...",
                   help="basic cycles tried by the minimum-cycle search (default 10,8,6,5,4)")
    p.add_argument("--markdown", metavar="FILE", help="also write the figures as a Markdown table (for a README)")
    p.add_argument("--tet", metavar="FILE",
                   help="also write the measured step times and CPU per process (for rig schedule check --tet)")
    p.set_defaults(func=_rig_run)
    s = p.add_subparsers(dest="bench_cmd", metavar="BENCHMARK", parser_class=type(p))
    for name, (help_, add_args, run) in BENCHMARKS.items():
        q = s.add_parser(name, help=help_)
        add_args(q)
        q.set_defaults(func=run)
