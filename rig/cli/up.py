"""``rig up``: start a rig (its brokers and every node) under a supervisor.

``rig up [--config FILE] [--name RIG] [--only NODES] [--foreground] [--bus BACKEND]``

The supervisor runs as a daemon (its log in ``RUN_DIR/logs/supervisor.log``) unless
``--foreground``. ``rig up`` returns when every node is running and, for the nodes on the
schedule, in the current time master's membership vector (exit 0), or names each node that did
not come up and why, tears the rig down and exits 1. A rig that is already up is refused
(exit 2).

``--bus BACKEND`` replaces the backend of every ``[bus.*]`` table (for example ``rigbus`` on a
machine that has vcan0): the nodes then load the generated ``RUN_DIR/rig.toml``.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from rig import paths
from rig.config import BACKENDS, load_config
from rig.errors import NodeTimeout, RigError, UsageError
from rig.processes import parse_only
from rig.supervisor import (
    SUPERVISOR_LOG,
    AlreadyUp,
    Supervisor,
    _setup_logging,
    last_log_line,
    supervisor_pid,
)


def add_subparser(sub) -> None:
    p = sub.add_parser("up", help="start the rig: brokers and every node, under a supervisor",
                       description=__doc__.split("\n\n", 1)[1] if __doc__ else None)
    p.add_argument("--config", help="configuration file (default: $RIG_CONFIG or config/rig.toml)")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--only", action="append", metavar="NODES",
                   help="start only these nodes (comma-separated, may be repeated)")
    p.add_argument("--foreground", action="store_true", help="supervise in this process until Ctrl-C")
    p.add_argument("--bus", metavar="BACKEND", help=f"override every [bus.*].backend ({', '.join(BACKENDS)})")
    p.set_defaults(func=run_up)


def _check_bus(value: str | None) -> None:
    if value is not None and value not in BACKENDS:
        import difflib

        close = difflib.get_close_matches(value, BACKENDS, n=1)
        hint = f' (did you mean "{close[0]}"?)' if close else ""
        raise UsageError(f"rig up --bus: expected one of {', '.join(BACKENDS)}, got {value!r}{hint}")


def format_report(report: dict) -> list[str]:
    """The lines ``rig up`` prints for a readiness report of the supervisor."""
    rig = report.get("rig")
    procs = report.get("processes") or {}
    if report.get("ok"):
        mem = report.get("membership") or {}
        names = ", ".join(procs)
        master = report.get("time_master")
        tail = f", time master {master}, membership {sum(mem.values())}/{len(mem)}" if mem else ""
        return [
            f'rig "{rig}" up in {report.get("elapsed_s", 0):.1f} s: {len(procs)} processes ({names}){tail}',
            f"  run dir {report.get('run_dir')}; supervisor pid {report.get('pid')}",
        ]
    bad = {n: r for n, r in procs.items() if r.get("reason")}
    elapsed = report.get("elapsed_s", 0)
    if report.get("timed_out"):
        why = f"within up_timeout_s = {report.get('up_timeout_s'):g} s: {len(bad)} of {len(procs)} processes not up"
    else:
        why = f"after {elapsed:.1f} s: {len(bad)} of {len(procs)} processes failed"
    lines = [f'error: rig "{rig}" did not come up {why}; tearing it down']
    for n, r in bad.items():
        pid = f" pid {r['pid']}" if r.get("pid") else ""
        lines.append(f"  {n} ({r.get('state')}{pid}): {r.get('reason')}")
    return lines


def run_up(args) -> int:
    cfg = load_config(args.config)
    rig = paths.rig_name(args.name or os.environ.get("RIG_NAME") or cfg.rig.name)
    only = parse_only(args.only, cfg)
    _check_bus(args.bus)
    run_dir = paths.run_dir(rig, cfg.rig.run_root)
    pid = supervisor_pid(run_dir)
    if pid is not None:
        raise AlreadyUp(f'rig "{rig}" is already up (supervisor pid {pid}); `rig down --name {rig}` stops it')
    if args.foreground:
        return _foreground(cfg, rig, only, args.bus)
    return _daemon(cfg, rig, run_dir, only, args.bus)


def _foreground(cfg, rig, only, bus) -> int:
    _setup_logging(sys.stderr)
    sup = Supervisor(cfg, rig, only=only, bus_override=bus)

    def on_ready(report: dict) -> None:
        out = sys.stdout if report.get("ok") else sys.stderr
        for line in format_report(report):
            print(line, file=out, flush=True)
        if report.get("ok"):
            print(f'  supervising in the foreground; Ctrl-C or `rig down --name {rig}` stops it', flush=True)

    return sup.run(on_ready=on_ready)


def _daemon(cfg, rig: str, run_dir: Path, only, bus) -> int:
    logs = run_dir / "logs"
    logs.mkdir(mode=0o700, exist_ok=True)
    log_path = logs / SUPERVISOR_LOG
    if log_path.exists():
        os.replace(log_path, logs / (SUPERVISOR_LOG + ".1"))
    argv = [sys.executable, "-m", "rig.supervisor", "--config", str(Path(cfg.path).resolve()), "--name", rig]
    if only is not None:
        argv += ["--only", ",".join(sorted(only))]
    if bus is not None:
        argv += ["--bus", bus]
    r, w = os.pipe()
    argv += ["--ready-fd", str(w)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "ab") as logf:
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
            pass_fds=(w,), start_new_session=True, env=env, cwd="/",
        )
    os.close(w)
    sup = cfg.supervisor
    deadline = time.monotonic() + sup.up_timeout_s + 2 * sup.grace_s + 15.0
    buf = b""
    try:
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0:
                _terminate(proc, sup.grace_s)
                raise NodeTimeout(f'rig "{rig}": supervisor pid {proc.pid} did not report within {sup.up_timeout_s:g} s + margin; stopped it (log: {log_path})')
            ready, _, _ = select.select([r], [], [], min(left, 0.5))
            if ready:
                chunk = os.read(r, 65536)
                if not chunk:
                    break
                buf += chunk
    except KeyboardInterrupt:
        _terminate(proc, sup.grace_s)
        raise
    finally:
        os.close(r)
    import json

    try:
        report = json.loads(buf.decode().splitlines()[0]) if buf.strip() else None
    except ValueError:
        report = None
    if report is None:
        rc = _wait(proc, 2 * sup.grace_s + 5)
        line = last_log_line(log_path)
        raise RigError(f'rig "{rig}": supervisor exited (code {rc}) before the rig was up: {line or "no log"} (log: {log_path})')
    if "error" in report and "processes" not in report:
        _wait(proc, 2 * sup.grace_s + 5)
        if report.get("already_up"):
            raise AlreadyUp(report["error"])
        raise RigError(report["error"])
    lines = format_report(report)
    if report.get("ok"):
        print("\n".join(lines), flush=True)
        return 0
    print("\n".join(lines), file=sys.stderr, flush=True)
    _wait(proc, sup.up_timeout_s + 2 * sup.grace_s + 5)
    return 1


def _wait(proc: subprocess.Popen, timeout_s: float) -> int | None:
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _terminate(proc, timeout_s)
        return proc.returncode


def _terminate(proc: subprocess.Popen, grace_s: float) -> None:
    """Stop a supervisor that did not report: SIGTERM (it stops its nodes), SIGKILL if it hangs."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=2 * grace_s + 5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
