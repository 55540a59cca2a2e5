"""``rig campaign SPEC.toml``: a grid of lockstep runs of a scenario, in parallel, with a verdict per cell.

``rig campaign SPEC.toml [-o DIR] [--workers N] [--scheduler ADDRESS] [--resume] [--json FILE]
[--junit FILE] [--cells LIST] [--list]``

Every cell of the campaign file (config/campaigns/*.toml; the format is in :mod:`rig.campaign`)
is one lockstep run of its scenario. The cells run on a pool of worker processes on this
machine (``--workers``, default the CPU count), or with ``--scheduler tcp://HOST:PORT`` on a
Dask distributed cluster (the user's ``dask scheduler`` and ``dask worker`` processes; the
``cluster`` extra). Each finished cell is a row of DIR/results.csv at once; ``--resume`` skips
the cells already done there (after a crash, a Ctrl-C or a SIGKILL). A cell whose worker dies
runs once more, then is an ``error`` with the reason. At the end: DIR/report.md with heatmaps
of every metric and the pass/fail map over every pair of axes. A live progress line on stderr.
Exit 0 when every cell passes, 1 when one fails or is in error, 2 on bad input.
"""

from __future__ import annotations

import os
from pathlib import Path

from rig.errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("campaign", help="a grid of lockstep runs of a scenario (process pool or Dask), a verdict per cell",
                       description=__doc__.split("\n\n", 1)[1] if __doc__ else None)
    p.add_argument("spec", metavar="SPEC.toml", help="campaign file (config/campaigns/*.toml)")
    p.add_argument("-o", "--out", metavar="DIR", help="results directory (default: results/campaign/NAME)")
    p.add_argument("--workers", type=int, metavar="N", help="worker processes on this machine (default: the CPU count)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask cluster of this scheduler (tcp://HOST:PORT)")
    p.add_argument("--resume", action="store_true", help="continue the results in DIR: skip the cells done there")
    p.add_argument("--json", metavar="FILE", help="write the summary and every cell's row as JSON")
    p.add_argument("--junit", metavar="FILE", help="write JUnit XML, one test case per cell")
    p.add_argument("--cells", metavar="LIST", help="run only these cells, by index: 0-59,100,120-130")
    p.add_argument("--list", action="store_true", help="print the cells (index and key) and exit")
    p.add_argument("--config", metavar="FILE", help="rig configuration when the campaign names none "
                                                      "(default: $RIG_CONFIG or config/rig.toml)")
    p.set_defaults(func=main)


def _executor(args):
    from rig.campaign import DaskExecutor, PoolExecutor

    if args.scheduler:
        if args.workers is not None:
            raise UsageError("--workers and --scheduler: the Dask cluster's workers are the scheduler's; give one")
        return DaskExecutor(args.scheduler)
    return PoolExecutor(args.workers if args.workers is not None else (os.cpu_count() or 1))


def main(args) -> int:
    from rig.signals import Signals

    with Signals():  # SIGTERM and SIGHUP stop the campaign like Ctrl-C: workers stopped, rows kept
        return _main(args)


def _main(args) -> int:
    from rig import campaign as cp
    from rig.campaign import report

    camp = cp.load_campaign(args.spec, config=args.config)
    cells = cp.expand(camp)
    selected = cp.select(cells, args.cells)
    if args.list:
        for c in selected:
            print(f"{c.index:5d}  {c.key}")
        return 0
    executor = _executor(args)
    out = Path(args.out) if args.out else Path("results") / "campaign" / camp.name
    summ, rd = cp.run(camp, cells, selected, out, executor, resume=args.resume)
    rep = report.write_report(camp, cells, selected, rd, summ)
    if args.junit:
        report.write_junit(camp, selected, rd, Path(args.junit))
    if args.json:
        report.write_json(camp, selected, rd, summ, Path(args.json))
    print(summ.line())
    print(f"results: {rd.csv_path}  report: {rep}")
    return 0 if summ.passed == summ.selected else 1
