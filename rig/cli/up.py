"""``rig up``: start a rig (its brokers and every node) under a supervisor.

``rig up [--config FILE] [--name RIG] [--only NODES] [--foreground] [--bus BACKEND] [--owner PID]``

The supervisor runs as a daemon (its log in ``RUN_DIR/logs/supervisor.log``) unless
``--foreground``. ``rig up`` returns when every node is running and, for the nodes on the
schedule, in the current time master's membership vector (exit 0), or names each node that did
not come up and why, tears the rig down and exits 1. A rig that is already up is refused
(exit 2).

``--bus BACKEND`` replaces the backend of every ``[bus.*]`` table (for example ``rigbus`` on a
machine that has vcan0): the nodes then load the generated ``RUN_DIR/rig.toml``.

``--owner PID`` (default ``$RIG_OWNER``) ties the rig to that process: when it exits, by any
signal, the supervisor stops the rig as ``rig down`` does. Tools and tests that bring a rig up
for a run of their own use it; without it the rig stays up until ``rig down``.
"""

from __future__ import annotations

import sys

from rig import rigctl
from rig.config import BACKENDS
from rig.rigctl import report_lines as format_report


def add_subparser(sub) -> None:
    p = sub.add_parser("up", help="start the rig: brokers and every node, under a supervisor",
                       description=__doc__.split("\n\n", 1)[1] if __doc__ else None)
    p.add_argument("--config", help="configuration file (default: $RIG_CONFIG or config/rig.toml)")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--only", action="append", metavar="NODES",
                   help="start only these nodes (comma-separated, may be repeated)")
    p.add_argument("--foreground", action="store_true", help="supervise in this process until Ctrl-C")
    p.add_argument("--bus", metavar="BACKEND", help=f"override every [bus.*].backend ({', '.join(BACKENDS)})")
    p.add_argument("--owner", metavar="PID",
                   help="stop the rig when process PID exits (default: $RIG_OWNER; none: the rig stays up)")
    p.set_defaults(func=run_up)


def run_up(args) -> int:
    def progress(event: str, report: dict) -> None:
        ok = event == "ready"
        lines = format_report(report)
        if not args.foreground:
            print("\n".join(lines), file=sys.stdout if ok else sys.stderr, flush=True)
            return
        for line in lines:
            print(line, file=sys.stdout if ok else sys.stderr, flush=True)
        if ok:
            print(f'  supervising in the foreground; Ctrl-C or `rig down --name {report.get("rig")}` stops it', flush=True)

    try:
        rigctl.up(args.config, name=args.name, only=args.only, bus=args.bus,
                  foreground=args.foreground, progress=progress, owner=args.owner)
    except rigctl.UpFailed:
        return 1  # the report is printed
    return 0
