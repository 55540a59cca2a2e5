"""``rig logs NODE [-n N] [-f] [--previous]``: show a process's log from the rig's run directory.

``NODE`` is a node, a broker (``bus-dcs``) or ``supervisor``. Logs outlive ``rig down``; the
previous run's log is ``--previous``. ``-f`` follows the log as it grows (and across restarts of
the node, which append to it) until Ctrl-C.
"""

from __future__ import annotations

import difflib
import os
import sys
import time
from collections import deque
from pathlib import Path

from rig.errors import UsageError
from rig.supervisor import STATE_FILE, SUPERVISOR_LOG, locate, read_json


def add_subparser(sub) -> None:
    p = sub.add_parser("logs", help="show a node's log (stdout and stderr of its process)")
    p.add_argument("node", metavar="NODE", help="node name, broker (bus-NAME) or 'supervisor'")
    p.add_argument("-n", "--lines", type=int, default=50, metavar="N", help="last N lines (default 50; 0: all)")
    p.add_argument("-f", "--follow", action="store_true", help="keep printing new lines until Ctrl-C")
    p.add_argument("--previous", action="store_true", help="the previous run's log (NODE.log.1)")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--config", help="configuration file (for its [rig] table and node names)")
    p.set_defaults(func=run_logs)


def known_names(run_dir: Path, config: str | None) -> list[str]:
    """Processes that have or may have a log: in the state file, in the logs dir, in the config."""
    names: list[str] = []
    state = read_json(run_dir / STATE_FILE) or {}
    names += list((state.get("processes") or {}).keys())
    logs = run_dir / "logs"
    if logs.is_dir():
        names += sorted(p.name[:-4] for p in logs.glob("*.log"))
    try:
        import tomllib

        from rig.config import default_config_path

        path = Path(config) if config else default_config_path()
        names += list(tomllib.loads(path.read_text(encoding="utf-8")).get("nodes", {}))
    except (OSError, ValueError, AttributeError):
        pass
    names.append(SUPERVISOR_LOG[:-4])
    seen: dict[str, None] = {}
    for n in names:
        seen.setdefault(n, None)
    return list(seen)


def run_logs(args) -> int:
    rig, run_dir = locate(args.name, args.config)
    if args.lines < 0:
        raise UsageError(f"rig logs -n: expected a number of lines >= 0, got {args.lines}")
    names = known_names(run_dir, args.config)
    if args.node not in names:
        have = [n for n in names if (run_dir / "logs" / f"{n}.log").is_file()]
        close = difflib.get_close_matches(args.node, have, n=1, cutoff=0.5) or \
            difflib.get_close_matches(args.node, names, n=1, cutoff=0.5)
        hint = f' (did you mean "{close[0]}"?)' if close else f" (known: {', '.join(names)})"
        raise UsageError(f'rig logs: no node "{args.node}"{hint}')
    path = run_dir / "logs" / f"{args.node}.log{'.1' if args.previous else ''}"
    if not path.is_file():
        raise UsageError(f'rig logs: node "{args.node}" of rig "{rig}" has no log yet ({path} does not exist)')
    with open(path, "rb") as f:
        tail = deque(f, maxlen=args.lines) if args.lines else list(f)
        pos = f.tell()
    out = sys.stdout.buffer
    out.writelines(tail)
    out.flush()
    if args.follow:
        _follow(path, pos, out)
    return 0


def _follow(path: Path, pos: int, out) -> None:
    """Print what is appended to ``path``; start again from 0 when it is replaced or truncated."""
    ino = os.stat(path).st_ino
    while True:
        try:
            st = os.stat(path)
        except FileNotFoundError:
            time.sleep(0.2)
            continue
        if st.st_ino != ino or st.st_size < pos:
            ino, pos = st.st_ino, 0
        if st.st_size > pos:
            with open(path, "rb") as f:
                f.seek(pos)
                data = f.read()
                pos = f.tell()
            out.write(data)
            out.flush()
        else:
            time.sleep(0.2)
