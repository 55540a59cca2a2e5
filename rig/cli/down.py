"""``rig down [--name RIG]``: stop a rig and remove its run-time files.

The supervisor gets SIGTERM: it stops every node with SIGINT, then SIGKILL after ``grace_s``,
then the brokers, and removes its socket, state and pid files. ``rig down`` waits for that and
then checks that no process, socket or pid file of the rig is left; if the supervisor hangs (or
was killed earlier and left processes behind) it finishes the job itself. Logs and the last
metrics stay for post-mortem reading (``rig logs``). A rig that is not up: one line, exit 2.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from rig.errors import RigError
from rig.supervisor import (
    PID_FILE,
    SOCK_FILE,
    STATE_FILE,
    NotUp,
    locate,
    not_up_message,
    pid_alive,
    read_json,
    supervisor_pid,
)


def add_subparser(sub) -> None:
    p = sub.add_parser("down", help="stop the rig: every node, then the brokers; remove sockets and pid files")
    p.add_argument("--name", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--config", help="configuration file, for its [rig] table (name, run_root)")
    p.set_defaults(func=run_down)


def _is_ours(pid: int, run_dir: Path) -> bool:
    """``pid`` is a process of this rig: a rig module whose arguments or environment name the rig."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            args = f.read().split(b"\0")
        with open(f"/proc/{pid}/environ", "rb") as f:
            env = f.read().split(b"\0")
    except OSError:
        return False
    rig = run_dir.name.encode()
    if not any(a.startswith(b"rig.") or b"/rig/" in a for a in args):
        return False
    return rig in args or b"RIG_NAME=" + rig in env or any(str(run_dir).encode() in a for a in args)


def _kill_leftovers(run_dir: Path, grace_s: float) -> list[int]:
    """Stop processes named in a stale state file (SIGINT, SIGKILL after grace_s)."""
    state = read_json(run_dir / STATE_FILE) or {}
    pids = [p.get("pid") for p in (state.get("processes") or {}).values()]
    pids = [p for p in pids if isinstance(p, int) and pid_alive(p) and _is_ours(p, run_dir)]
    for p in pids:
        try:
            os.kill(p, signal.SIGINT)
            os.kill(p, signal.SIGCONT)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace_s
    while any(pid_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    for p in pids:
        if pid_alive(p):
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + 5.0
    while any(pid_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return pids


def _remove_files(run_dir: Path) -> list[str]:
    gone = []
    for pattern in (SOCK_FILE, STATE_FILE, PID_FILE, "*.sock", "*.pid"):
        for p in run_dir.glob(pattern):
            try:
                p.unlink()
                gone.append(p.name)
            except FileNotFoundError:
                pass
    return gone


def run_down(args) -> int:
    rig, run_dir = locate(args.name, args.config)
    pid = supervisor_pid(run_dir)
    state = read_json(run_dir / STATE_FILE) or {}
    grace_s = float((state.get("supervisor") or {}).get("grace_s") or 2.0)
    if pid is None:
        leftovers = _kill_leftovers(run_dir, grace_s) if state else []
        files = _remove_files(run_dir) if run_dir.is_dir() else []
        if not leftovers and not files:
            raise NotUp(not_up_message(rig, run_dir))
        print(f'rig "{rig}": no supervisor; stopped {len(leftovers)} stale process(es), removed {", ".join(files) or "no files"}')
        return 0
    n = sum(1 for p in (state.get("processes") or {}).values() if p.get("pid"))
    if pid > 0:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    # The supervisor needs grace_s for the nodes and grace_s for the brokers.
    deadline = time.monotonic() + 2 * grace_s + 10.0
    while time.monotonic() < deadline:
        if supervisor_pid(run_dir) is None and (pid <= 0 or not pid_alive(pid)):
            break
        time.sleep(0.05)
    forced = False
    if pid > 0 and pid_alive(pid):
        forced = True
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        end = time.monotonic() + 5.0
        while pid_alive(pid) and time.monotonic() < end:
            time.sleep(0.05)
    left = _kill_leftovers(run_dir, grace_s)
    _remove_files(run_dir)
    still = [p for p in left if pid_alive(p)]
    if still:
        raise RigError(f'rig "{rig}": processes {", ".join(map(str, still))} survived SIGKILL')
    extra = " (supervisor did not stop in time: killed it)" if forced else ""
    print(f'rig "{rig}" down: {n} process(es) stopped{extra}')
    return 0
