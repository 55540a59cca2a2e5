"""The supervisor as a process: ``python -m rig.supervisor`` (:mod:`rig.supervisor.__main__`).

:func:`main` parses the arguments, sets up logging (:func:`setup_logging`) and the supervisor's
own priority (:func:`own_priority`), runs :class:`rig.supervisor.core.Supervisor` and reports
readiness on ``--ready-fd``; ``rig up`` (:mod:`rig.rigctl`) starts it.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from typing import Any

from rig.config import load_config
from rig.errors import RigError
from rig.processes import parse_only
from rig.rundir import AlreadyUp
from rig.supervisor.core import Supervisor

log = logging.getLogger("rig.supervisor")


def own_priority(prio: int) -> None:
    """Run the supervisor under SCHED_FIFO ``prio``, its children starting at normal scheduling
    (each then takes the priority of the CPU plan); refused: it runs at normal priority."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(prio))
        log.info("supervisor at SCHED_FIFO %d", prio)
    except (OSError, AttributeError, ValueError) as exc:
        log.info("supervisor: SCHED_FIFO %d refused (%s): normal scheduling", prio, exc)


def setup_logging(stream) -> None:
    """Log the supervisor's lines to ``stream`` (the daemon's log file, or stderr in the foreground)."""
    h = logging.StreamHandler(stream)
    h.setFormatter(logging.Formatter("%(asctime)s supervisor[%(process)d] %(levelname)s %(message)s"))
    root = logging.getLogger("rig.supervisor")
    root.handlers[:] = [h]
    root.setLevel(logging.INFO)
    root.propagate = False


def main(argv: list[str] | None = None) -> int:
    """``python -m rig.supervisor --config PATH --name RIG [--only N,..] [--bus B] [--owner PID] [--ready-fd FD]``.

    The daemon form of ``rig up``; with ``--owner``, it stops the rig when process PID exits. With ``--ready-fd``, one JSON line is written to that file
    descriptor when the rig is up or failed to come up (or an ``{"ok": false, "error": ...}``
    line when the supervisor cannot start), and the descriptor is closed.
    """
    ap = argparse.ArgumentParser(prog="python -m rig.supervisor")
    ap.add_argument("--config", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--only", default=None)
    ap.add_argument("--bus", default=None)
    ap.add_argument("--owner", type=int, default=None)
    ap.add_argument("--ready-fd", type=int, default=None)
    args = ap.parse_args(argv)
    setup_logging(sys.stderr)
    ready_f = os.fdopen(args.ready_fd, "w", encoding="utf-8") if args.ready_fd is not None else None

    def tell(msg: dict[str, Any]) -> None:
        nonlocal ready_f
        if ready_f is None:
            return
        try:
            ready_f.write(json.dumps(msg, default=str) + "\n")
            ready_f.close()
        except OSError:
            pass  # `rig up` is gone (Ctrl-C); the rig stays up
        ready_f = None

    try:
        cfg = load_config(args.config)
        only = parse_only(args.only, cfg) if args.only else None
        if cfg.supervisor.realtime and cfg.supervisor.supervisor_rt_priority:
            own_priority(cfg.supervisor.supervisor_rt_priority)
        sup = Supervisor(cfg, args.name, only=only, bus_override=args.bus, owner=args.owner)
        from rig.rtthrottle import throttling_off

        with throttling_off(cfg.supervisor.realtime and cfg.supervisor.rt_throttling == "off") as how:
            log.info("kernel RT throttling: %s", how)
            code = sup.run(on_ready=tell)
    except RigError as exc:
        log.error("%s", exc)
        tell({"ok": False, "error": str(exc), "already_up": isinstance(exc, AlreadyUp)})
        return 2
    tell({"ok": False, "error": "supervisor stopped before the rig was up"})
    return code

