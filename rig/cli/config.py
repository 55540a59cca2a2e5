"""``rig config check [FILE]``: load a configuration and print "ok" or the error.

"ok" means the rig can start with it: every section and the schedule pass their checks, and
every node can be built from its ``[nodes.NAME]`` table (its class imports, its ``args`` are
valid, the core's control and observer designs exist for the configured model).
"""

from __future__ import annotations

from rig.config import load_config


def add_subparser(sub) -> None:
    p = sub.add_parser("config", help="check a configuration file")
    s = p.add_subparsers(dest="config_cmd", metavar="ACTION", required=True, parser_class=type(p))
    c = s.add_parser("check", help='load FILE and print "ok" or the error (exit 0 or 2)')
    c.add_argument("file", nargs="?", help="configuration file (default: config/rig.toml)")
    c.set_defaults(func=run_check)


def run_check(args) -> int:
    from rig.node import build_node

    cfg = load_config(args.file)
    for name in cfg.nodes:
        build_node(cfg, name)
    print("ok")
    return 0
