"""``rig kill NODE [-s SIGNAL] [--restart | --stop | --start]``: act on one process through the supervisor.

``-s KILL`` (the default) is a node death: the supervisor sees the process die and restarts it
with backoff. ``-s STOP`` suspends the process (fault injection: it falls silent on the bus) and
``-s CONT`` resumes it; while suspended its state is ``stopped`` and the watchdog leaves it alone.
``--restart`` restarts it cleanly (SIGINT, SIGKILL after grace_s), ``--stop`` stops it for good
and ``--start`` starts it again (also a node that ``rig up --only`` left out).
"""

from __future__ import annotations

from rig import rigctl


def add_subparser(sub) -> None:
    p = sub.add_parser("kill", help="signal, restart, stop or start one node through the supervisor")
    p.add_argument("node", metavar="NODE")
    g = p.add_mutually_exclusive_group()
    g.add_argument("-s", "--signal", default=None, metavar="SIGNAL",
                   help="signal to send: KILL (default), STOP, CONT, TERM, INT, ...")
    g.add_argument("--restart", action="store_true", help="restart cleanly")
    g.add_argument("--stop", action="store_true", help="stop, and do not restart")
    g.add_argument("--start", action="store_true", help="start a stopped or failed node")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--config", help="configuration file, for its [rig] table (name, run_root)")
    p.set_defaults(func=run_kill)


def run_kill(args) -> int:
    rd = rigctl.locate(args.name, args.config)
    rig = rd.rig
    if args.restart:
        rigctl.control(rd, "restart", args.node)
        print(f'{args.node}: restarting (rig "{rig}")')
    elif args.stop:
        rigctl.control(rd, "stop", args.node)
        print(f'{args.node}: stopping (rig "{rig}")')
    elif args.start:
        r = rigctl.control(rd, "start", args.node)
        print(f'{args.node}: started, pid {r.get("pid")} (rig "{rig}")')
    else:
        r = rigctl.control(rd, "signal", args.node, signal=args.signal or "KILL")
        print(f'{args.node}: {r.get("signal")} sent to pid {r.get("pid")} (rig "{rig}")')
    return 0
