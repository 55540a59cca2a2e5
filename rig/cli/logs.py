"""``rig logs NODE [-n N] [-f] [--previous]``: show a process's log from the rig's run directory.

``NODE`` is a node, a broker (``bus-dcs``) or ``supervisor``. Logs outlive ``rig down``; the
previous run's log is ``--previous``. ``-f`` follows the log as it grows (and across restarts of
the node, which append to it) until Ctrl-C.
"""

from __future__ import annotations

import sys
from collections import deque

from rig import rigctl
from rig.errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("logs", help="show a node's log (stdout and stderr of its process)")
    p.add_argument("node", metavar="NODE", help="node name, broker (bus-NAME) or 'supervisor'")
    p.add_argument("-n", "--lines", type=int, default=50, metavar="N", help="last N lines (default 50; 0: all)")
    p.add_argument("-f", "--follow", action="store_true", help="keep printing new lines until Ctrl-C")
    p.add_argument("--previous", action="store_true", help="the previous run's log (NODE.log.1)")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--config", help="configuration file (for its [rig] table and node names)")
    p.set_defaults(func=run_logs)


def run_logs(args) -> int:
    rd = rigctl.locate(args.name, args.config)
    if args.lines < 0:
        raise UsageError(f"rig logs -n: expected a number of lines >= 0, got {args.lines}")
    path = rigctl.log_path(rd, args.node, previous=args.previous, config=args.config)
    with open(path, "rb") as f:
        tail = deque(f, maxlen=args.lines) if args.lines else list(f)
        pos = f.tell()
    out = sys.stdout.buffer
    out.writelines(tail)
    out.flush()
    if args.follow:
        for data in rigctl.follow(path, pos):
            out.write(data)
            out.flush()
    return 0
