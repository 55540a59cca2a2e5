"""``rig cpuprofile``: what each of the rig's processes spent its CPU on.

::

    RIG_CPU_PROFILE=DIR rig up ...; ...; rig down
    rig cpuprofile DIR [--top N] [--process NAME ...] [--json]

With ``$RIG_CPU_PROFILE=DIR`` in its environment, every node and broker that the supervisor
starts samples its own Python stack once per tick of the CPU it uses (``ITIMER_PROF``; a process
that sleeps or waits for a CPU takes no samples) and writes ``DIR/NAME.folded`` when it stops
(:mod:`rig.cpuprofile`; folded stacks, which flamegraph.pl and speedscope also read). This
prints, per process, the lines with the most samples of their own and the functions with the
most samples below them, largest process first.

A directory without profiles, or a file that is not one: one ``error:`` line, exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rig.errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("cpuprofile", help="what each rig process spent its CPU on ($RIG_CPU_PROFILE samples)",
                       description=__doc__.split("\n\n")[0],
                       epilog="\n\n".join(__doc__.split("\n\n")[3:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", metavar="DIR", help="the $RIG_CPU_PROFILE directory (or one NAME.folded file)")
    p.add_argument("--top", type=int, default=15, metavar="N", help="rows per table (default 15)")
    p.add_argument("--process", action="append", default=[], metavar="NAME",
                   help="only this process (repeatable; default: all)")
    p.add_argument("--json", action="store_true", help="print the tables as one JSON object")
    p.set_defaults(func=run_cpuprofile)


def _files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise UsageError(f"{path}: no such directory")
    files = sorted(path.glob("*.folded"))
    if not files:
        raise UsageError(f"{path}: no CPU profiles (*.folded) here: start the rig with $RIG_CPU_PROFILE={path}")
    return files


def run_cpuprofile(args: argparse.Namespace) -> int:
    from rig import cpuprofile

    if args.top < 1:
        raise UsageError(f"--top: expected a positive number of rows, got {args.top}")
    files = _files(Path(args.dir))
    profiles = {}
    for f in files:
        name = f.name[: -len(".folded")] if f.name.endswith(".folded") else f.stem
        if args.process and name not in args.process:
            continue
        try:
            profiles[name] = cpuprofile.read_folded(f)
        except (OSError, UnicodeDecodeError) as exc:
            raise UsageError(f"{f}: cannot read it as a CPU profile: {exc}") from None
    if args.process:
        missing = sorted(set(args.process) - set(profiles))
        if missing:
            raise UsageError(f"--process: no profile of {', '.join(missing)} in {args.dir}")
    order = sorted(profiles, key=lambda n: -sum(profiles[n].values()))
    if args.json:
        doc = {}
        for n in order:
            total, own, incl = cpuprofile.tables(profiles[n], args.top)
            doc[n] = {"samples": total, "self": [{"line": f, "samples": k} for f, k in own],
                      "inclusive": [{"function": f, "samples": k} for f, k in incl]}
        json.dump(doc, sys.stdout, indent=1)
        print()
        return 0
    print("\n\n".join(cpuprofile.render(n, profiles[n], args.top) for n in order))
    return 0
