"""``rig bench``: benchmarks of the rig's parts.

::

    rig bench bus [--quick] [--json FILE]

``bus``: the embedded CAN bus (:mod:`rig.bus.bench`): ping-pong round-trip latency (p50, p99,
max) and lossless throughput from one sender to 3 receivers, with bit-timing emulation off and
on, against a raw Unix-socket ping-pong measured in the same run (direct, and through a relay
process, which is the floor of any broker), with the ratios. A live status line on stderr
shows the progress; the table goes to stdout, and ``--json FILE`` writes every figure.

Each benchmark is one entry of :data:`BENCHMARKS` (``name -> (help, add_arguments, run)``), so
more can be added beside ``bus``.
"""

from __future__ import annotations

import json
from pathlib import Path

from rig.errors import UsageError


def _bus_args(p) -> None:
    p.add_argument("--quick", action="store_true", help="fewer round trips and frames (a few seconds)")
    p.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")


def _bus_run(args) -> int:
    from rig.bus import bench

    out = Path(args.json) if args.json else None
    if out is not None and not out.parent.is_dir():
        raise UsageError(f"rig bench bus: --json {args.json}: directory {out.parent} does not exist")
    res = bench.run(quick=args.quick)
    print(bench.report(res))
    if out is not None:
        out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


#: name -> (help, add_arguments(parser), run(args) -> int)
BENCHMARKS = {
    "bus": ("the embedded CAN bus: ping-pong latency and lossless throughput to 3 receivers", _bus_args, _bus_run),
}


def add_subparser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (bus: the embedded CAN bus)")
    s = p.add_subparsers(dest="bench_cmd", metavar="BENCHMARK", required=True, parser_class=type(p))
    for name, (help_, add_args, run) in BENCHMARKS.items():
        q = s.add_parser(name, help=help_)
        add_args(q)
        q.set_defaults(func=run)
