"""Up, down, status and control of a rig: what the CLI, the bench, scenarios and tools call.

Library functions: no argparse, no printing (progress goes to an optional callback), errors are
:class:`rig.errors.RigError` subclasses. The environment is passed explicitly (``env``, default
``os.environ``; never modified), so a caller may bring rigs up from several threads or processes.

``up(config=None, *, name=None, only=None, bus=None, foreground=False, env=None, timeout_s=None, progress=None, owner=None) -> RunDir``
    Start the rig's supervisor (a daemon, ``python -m rig.supervisor``; or in this process with
    ``foreground``, which returns when the rig is down again) and wait for full membership.
    ``owner`` (a pid; default ``$RIG_OWNER`` of ``env``): the rig is stopped when that process
    exits, whatever kills it (:mod:`rig.owner`); a tool that brings a rig up for its own run
    passes ``os.getpid()``. Without an owner the rig stays up until :func:`down`.
    ``progress(event, report)`` is called with ``"ready"`` or ``"failed"`` and the supervisor's
    readiness report (keys: ``ok, rig, pid, run_dir, elapsed_s, up_timeout_s, timed_out,
    time_master, membership, processes``). Raises :class:`UpFailed` (naming each process that did
    not come up and why; the rig is torn down) or :class:`AlreadyUp`.
``down(name=None, *, config=None, env=None, timeout_s=None) -> DownSummary``  (``name`` may be a RunDir)
    Stop the rig (SIGTERM to the supervisor, SIGKILL if it hangs) and remove its run-time files;
    a rig without a supervisor has its leftover processes stopped. Raises :class:`NotUp`.
``status(name=None, *, config=None, env=None) -> dict``  (``name`` may be a RunDir)
    The ``rig status --json`` object (docs/status-json.md). Raises :class:`NotUp`.
``control(rig, action, node=None, *, config=None, env=None, signal=None) -> dict``
    One control request (``ping, status, down, restart, stop, start, signal``): what ``rig kill``
    sends. ``rig`` is a name or a :class:`RunDir`. Returns the supervisor's reply.
``locate(name=None, config=None, *, env=None) -> RunDir``
    The rig's run directory from ``name``, ``$RIG_NAME``, ``[rig].name`` (not created).
``log_path(rig, node, *, previous=False, config=None) -> Path`` / ``follow(path, pos)``
    What ``rig logs`` shows.
"""

from __future__ import annotations

import difflib
import json
import os
import select
import signal as _signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Callable, Iterator, Mapping, Sequence

from rig import paths
from rig.errors import NodeTimeout, RigError, UsageError
from rig.rundir import SUPERVISOR_LOG, AlreadyUp, NotUp, RunDir, last_log_line, pid_alive

__all__ = ["AlreadyUp", "DownSummary", "NotUp", "UpFailed", "control", "down", "follow", "locate",
           "log_path", "report_lines", "status", "up"]

#: ``progress(event, report)``: event ``"ready"`` (report["ok"] true) or ``"failed"``.
Progress = Callable[[str, dict], None]


class UpFailed(RigError):
    """The rig did not come up (it has been torn down); ``report`` is the supervisor's report."""

    def __init__(self, report: dict[str, Any]):
        self.report = report
        lines = report_lines(report)
        super().__init__("\n".join([lines[0].removeprefix("error: "), *lines[1:]]))


def report_lines(report: Mapping[str, Any]) -> list[str]:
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


def locate(name: str | None = None, config: str | os.PathLike | None = None, *,
           env: Mapping[str, str] | None = None) -> RunDir:
    """The run directory of the rig named ``name``, ``$RIG_NAME`` or ``[rig].name`` (not created)."""
    return RunDir.find(name, config, environ=env)


# --------------------------------------------------------------------------- up
def _check_bus(value: str | None) -> None:
    from rig.config import BACKENDS

    if value is not None and value not in BACKENDS:
        close = difflib.get_close_matches(value, BACKENDS, n=1)
        hint = f' (did you mean "{close[0]}"?)' if close else ""
        raise UsageError(f"rig up --bus: expected one of {', '.join(BACKENDS)}, got {value!r}{hint}")


def up(config: str | os.PathLike | None = None, *, name: str | None = None,
       only: str | Sequence[str] | None = None, bus: str | None = None, foreground: bool = False,
       env: Mapping[str, str] | None = None, timeout_s: float | None = None,
       progress: Progress | None = None, owner: int | str | None = None) -> RunDir:
    """Bring the rig of ``config`` up and wait for full membership; its :class:`RunDir`.

    ``timeout_s`` bounds the wait for the supervisor's report (default ``up_timeout_s`` +
    2 ``grace_s`` + 15 s). See the module docstring.
    """
    from rig.config import load_config
    from rig.owner import owner_from
    from rig.processes import parse_only

    env = dict(os.environ if env is None else env)
    owner_pid = owner_from(owner, env)
    cfg = load_config(config)
    rig = paths.rig_name(name or env.get("RIG_NAME") or cfg.rig.name, environ=env)
    only_set = parse_only(only, cfg)
    _check_bus(bus)
    rd = RunDir(rig, paths.run_dir(rig, cfg.rig.run_root, environ=env))
    pid = rd.supervisor_pid()
    if pid is not None:
        raise AlreadyUp(f'rig "{rig}" is already up (supervisor pid {pid}); `rig down --name {rig}` stops it')
    if foreground:
        _foreground(cfg, rd, only_set, bus, env, progress, owner_pid)
    else:
        _daemon(cfg, rd, only_set, bus, env, timeout_s, progress, owner_pid)
    return rd


def _foreground(cfg, rd: RunDir, only, bus, env, progress: Progress | None, owner: int | None) -> None:
    """Supervise in this process (its main thread) until the rig is stopped."""
    from rig.supervisor import Supervisor, setup_logging

    setup_logging(sys.stderr)
    sup = Supervisor(cfg, rd.rig, only=only, bus_override=bus, env=env, owner=owner)
    got: list[dict] = []

    def on_ready(report: dict) -> None:
        got.append(report)
        if progress is not None:
            progress("ready" if report.get("ok") else "failed", report)

    if sup.run(on_ready=on_ready) != 0 and got and not got[0].get("ok"):
        raise UpFailed(got[0])


def _supervisor_argv(cfg, rig: str, only, bus, ready_fd: int, owner: int | None = None) -> list[str]:
    argv = [sys.executable, "-m", "rig.supervisor", "--config", str(Path(cfg.path).resolve()), "--name", rig]
    if only is not None:
        argv += ["--only", ",".join(sorted(only))]
    if bus is not None:
        argv += ["--bus", bus]
    if owner is not None:
        argv += ["--owner", str(owner)]
    return argv + ["--ready-fd", str(ready_fd)]


def _daemon(cfg, rd: RunDir, only, bus, env, timeout_s: float | None, progress: Progress | None,
            owner: int | None = None) -> None:
    """Start ``python -m rig.supervisor`` as a daemon and wait for its readiness report."""
    rd.logs_dir.mkdir(mode=0o700, exist_ok=True)
    log_path = rd.log_path(SUPERVISOR_LOG[:-4])
    if log_path.exists():
        os.replace(log_path, rd.logs_dir / (SUPERVISOR_LOG + ".1"))
    r, w = os.pipe()
    with open(log_path, "ab") as logf:
        proc = subprocess.Popen(
            _supervisor_argv(cfg, rd.rig, only, bus, w, owner), stdin=subprocess.DEVNULL, stdout=logf,
            stderr=subprocess.STDOUT, pass_fds=(w,), start_new_session=True,
            env=dict(env, PYTHONUNBUFFERED="1"), cwd="/",
        )
    os.close(w)
    sup = cfg.supervisor
    wait_s = sup.up_timeout_s + 2 * sup.grace_s + 15.0 if timeout_s is None else timeout_s
    try:
        buf = _read_line(r, proc, wait_s, sup.grace_s, f'rig "{rd.rig}": supervisor pid {proc.pid} did not report '
                         f"within {sup.up_timeout_s:g} s + margin; stopped it (log: {log_path})")
    finally:
        os.close(r)
    try:
        report = json.loads(buf.decode().splitlines()[0]) if buf.strip() else None
    except ValueError:
        report = None
    if report is None:
        rc = _wait(proc, 2 * sup.grace_s + 5)
        line = last_log_line(log_path)
        raise RigError(f'rig "{rd.rig}": supervisor exited (code {rc}) before the rig was up: {line or "no log"} (log: {log_path})')
    if "error" in report and "processes" not in report:
        _wait(proc, 2 * sup.grace_s + 5)
        if report.get("already_up"):
            raise AlreadyUp(report["error"])
        raise RigError(report["error"])
    if progress is not None:
        progress("ready" if report.get("ok") else "failed", report)
    if not report.get("ok"):
        _wait(proc, sup.up_timeout_s + 2 * sup.grace_s + 5)
        raise UpFailed(report)


def _read_line(fd: int, proc: subprocess.Popen, wait_s: float, grace_s: float, timeout_msg: str) -> bytes:
    """Read the supervisor's report line from ``fd`` (b"" when it closed the pipe without one)."""
    deadline = time.monotonic() + wait_s
    buf = b""
    try:
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0:
                _terminate(proc, grace_s)
                raise NodeTimeout(timeout_msg)
            ready, _, _ = select.select([fd], [], [], min(left, 0.5))
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    break
                buf += chunk
    except KeyboardInterrupt:
        _terminate(proc, grace_s)
        raise
    return buf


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
    proc.send_signal(_signal.SIGTERM)
    try:
        proc.wait(timeout=2 * grace_s + 5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


# --------------------------------------------------------------------------- down
@dataclass(frozen=True)
class DownSummary:
    """What :func:`down` did."""

    rig: str
    supervisor: bool  #: a live supervisor was stopped (False: only leftovers were cleaned up)
    processes: int  #: processes the supervisor ran (with a pid in its state)
    forced: bool  #: the supervisor did not stop in time and was killed
    stale: tuple[int, ...] = ()  #: leftover processes stopped without a supervisor
    files: tuple[str, ...] = ()  #: run-time files removed without a supervisor


def is_ours(pid: int, run_dir: Path) -> bool:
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


def _wait_gone(pids: list[int], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while any(pid_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)


def _kill(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def kill_leftovers(rd: RunDir, grace_s: float) -> list[int]:
    """Stop the live processes of this rig named in its state file (SIGINT, SIGKILL after grace_s)."""
    pids = [p.get("pid") for p in rd.processes().values()]
    pids = [p for p in pids if isinstance(p, int) and pid_alive(p) and is_ours(p, rd.path)]
    for p in pids:
        _kill(p, _signal.SIGINT)
        _kill(p, _signal.SIGCONT)
    _wait_gone(pids, grace_s)
    for p in pids:
        if pid_alive(p):
            _kill(p, _signal.SIGKILL)
    _wait_gone(pids, 5.0)
    return pids


def down(name: str | RunDir | None = None, *, config: str | os.PathLike | None = None,
         env: Mapping[str, str] | None = None, timeout_s: float | None = None) -> DownSummary:
    """Stop the rig and remove its run-time files (logs and metrics stay); see the module docstring.

    ``timeout_s`` bounds the wait for the supervisor to stop before it is killed (default
    2 ``grace_s`` + 10 s: it needs ``grace_s`` for the nodes and ``grace_s`` for the brokers).
    """
    rd = name if isinstance(name, RunDir) else locate(name, config, env=env)
    pid = rd.supervisor_pid()
    state = rd.state() or {}
    grace_s = float((state.get("supervisor") or {}).get("grace_s") or 2.0)
    if pid is None:
        leftovers = kill_leftovers(rd, grace_s) if state else []
        files = rd.remove_runtime_files() if rd.path.is_dir() else []
        if not leftovers and not files:
            raise rd.not_up()
        return DownSummary(rd.rig, False, 0, False, tuple(leftovers), tuple(files))
    n = sum(1 for p in (state.get("processes") or {}).values() if p.get("pid"))
    if pid > 0:
        _kill(pid, _signal.SIGTERM)
    deadline = time.monotonic() + (2 * grace_s + 10.0 if timeout_s is None else timeout_s)
    while time.monotonic() < deadline:
        if rd.supervisor_pid() is None and (pid <= 0 or not pid_alive(pid)):
            break
        time.sleep(0.05)
    forced = pid > 0 and pid_alive(pid)
    if forced:
        _kill(pid, _signal.SIGKILL)
        _wait_gone([pid], 5.0)
    left = kill_leftovers(rd, grace_s)
    rd.remove_runtime_files()
    still = [p for p in left if pid_alive(p)]
    if still:
        raise RigError(f'rig "{rd.rig}": processes {", ".join(map(str, still))} survived SIGKILL')
    return DownSummary(rd.rig, True, n, forced)


# --------------------------------------------------------------------------- status, control
def status(name: str | RunDir | None = None, *, config: str | os.PathLike | None = None,
           env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The ``rig status --json`` object; raises :class:`NotUp`."""
    rd = name if isinstance(name, RunDir) else locate(name, config, env=env)
    return rd.status()


def control(rig: str | RunDir | None, action: str, node: str | None = None, *,
            config: str | os.PathLike | None = None, env: Mapping[str, str] | None = None,
            signal: str | int | None = None, timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one control request to the rig's supervisor; its reply (``{"ok": true, ...}``).

    ``action``: ``ping``, ``status``, ``down`` (no node); ``restart``, ``stop``, ``start``,
    ``signal`` (``signal`` default ``KILL``) on ``node``. A refused request raises
    :class:`UsageError` with the supervisor's reason, a rig that is not up :class:`NotUp`.
    """
    from rig.control import Control

    rd = rig if isinstance(rig, RunDir) else locate(rig, config, env=env)
    c = Control(rd.path, rd.rig, timeout_s)
    if action in ("ping", "status", "down"):
        return c.request({"cmd": action})
    if action not in ("restart", "stop", "start", "signal"):
        raise UsageError(f"rig control {action!r}: expected ping, status, down, restart, stop, start or signal")
    if not node:
        raise UsageError(f"rig control {action}: expected a node name")
    if action == "signal":
        return c.signal(node, signal if signal is not None else "KILL")
    return c.request({"cmd": action, "node": node})


# --------------------------------------------------------------------------- logs
def known_names(rd: RunDir, config: str | None) -> list[str]:
    """Processes that have or may have a log: in the state file, in the logs dir, in the config."""
    names: list[str] = list(rd.processes())
    names += rd.log_names()
    try:
        import tomllib

        from rig.config import default_config_path

        path = Path(config) if config else default_config_path()
        names += list(tomllib.loads(path.read_text(encoding="utf-8")).get("nodes", {}))
    except (OSError, ValueError, AttributeError):
        pass
    names.append(SUPERVISOR_LOG[:-4])
    return list(dict.fromkeys(names))


def log_path(rd: RunDir, node: str, *, previous: bool = False, config: str | None = None) -> Path:
    """The log ``rig logs NODE`` shows; :class:`UsageError` for an unknown node or a missing log."""
    names = known_names(rd, config)
    if node not in names:
        have = [n for n in names if rd.log_path(n).is_file()]
        close = difflib.get_close_matches(node, have, n=1, cutoff=0.5) or \
            difflib.get_close_matches(node, names, n=1, cutoff=0.5)
        hint = f' (did you mean "{close[0]}"?)' if close else f" (known: {', '.join(names)})"
        raise UsageError(f'rig logs: no node "{node}"{hint}')
    path = rd.log_path(node, previous=previous)
    if not path.is_file():
        raise UsageError(f'rig logs: node "{node}" of rig "{rd.rig}" has no log yet ({path} does not exist)')
    return path


def follow(path: Path, pos: int, poll_s: float = 0.2) -> Iterator[bytes]:
    """What is appended to ``path`` from ``pos`` on, forever; from 0 when it is replaced or truncated."""
    ino = os.stat(path).st_ino
    while True:
        try:
            st = os.stat(path)
        except FileNotFoundError:
            time.sleep(poll_s)
            continue
        if st.st_ino != ino or st.st_size < pos:
            ino, pos = st.st_ino, 0
        if st.st_size > pos:
            with open(path, "rb") as f:
                f.seek(pos)
                data = f.read()
                pos = f.tell()
            yield data
        else:
            time.sleep(poll_s)
