"""``rig console [--name R] [--port 8470] [--host 127.0.0.1] [--open]``: the live rig in a browser.

A web server for one running rig and a single page: live strip charts of the engine's
quantities (with fault intervals shaded), the schedule and a membership matrix of the last 100
basic cycles, the nodes (as ``rig status``), the faults in force with their confirmation, and
forms that inject and clear faults, send setpoints, laws and F-hat commands, and record the
buses into the run directory, through the same code as ``rig fault``, ``rig cmd`` and
``rig record``.

Security: it binds 127.0.0.1 unless --host says otherwise (with a warning); a random token is
made per start, printed in the URL on the first line of output and written to
RUN_DIR/console.token (mode 0600); every request needs it. Actions are POSTs, refused from a page
of another origin. Ctrl-C (or SIGTERM) stops it. Needs aiohttp (the `console` extra).
"""

from __future__ import annotations

import argparse
import sys


def add_subparser(sub) -> None:
    p = sub.add_parser("console", help="the live rig in a browser: charts, schedule, nodes, faults and commands",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, default=8470, help="TCP port (default 8470; 0: any free one)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; another one is reachable from other hosts)")
    p.add_argument("--open", action="store_true", help="open the page in the default browser")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--config", help="configuration file, for its [rig] table (name, run_root)")
    p.set_defaults(func=run_console)


def run_console(args) -> int:
    from rig import console

    console.check_port(args.port)
    if not console.is_loopback(args.host):
        print(f"warning: rig console listens on {args.host}: anyone who can reach it and has the token can "
              "inject faults and command the rig", file=sys.stderr, flush=True)

    def ready(s: console.Started) -> None:
        print(f'rig console of rig "{s.rig}": {s.url}', flush=True)
        print(f"  token in {s.token_file} (mode 0600); Ctrl-C stops the console", flush=True)
        if args.open:
            import webbrowser

            webbrowser.open(s.url)

    return console.run(args.name, config=args.config, host=args.host, port=args.port, on_ready=ready)
