"""Warm standby nodes: a process per node, already initialised and blocked, that takes a dead
node's place in milliseconds, as the standby channel of a dual-channel engine controller does.

A fresh node process spends most of a second of CPU (about 2 s of wall time on a busy 2-CPU
machine) on imports, the configuration, the DBC files and the node's construction before it
sends its first frame. A standby (``python -m rig.runtime ... --standby``, started by the
supervisor for every node with ``[nodes.NAME].standby = true``) does all of that once, at
normal priority, says ``R`` on its control socket (its standard input, one end of a socket
pair) and blocks reading it, using no CPU. When the node dies, the supervisor writes ``G``: the
standby (its node and shell built, their encoders compiled, the bus backend imported) takes the
node's real-time priority, connects to the buses (all at once) and runs from the node's
configured initial state, its time base set as its loop starts. The supervisor then
starts the next standby in the background. A standby whose socket closes (the supervisor
stopped or died) exits.

The handshake, from the standby's side, is :func:`await_takeover`; the supervisor's record of
one standby is :class:`Standby`.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rig.proctable import Proc

log = logging.getLogger("rig.supervisor")

#: the standby is initialised and waiting
READY = b"R"
#: take over now
GO = b"G"
#: a standby is started this long after the rig is up or after a takeover (so that its start-up,
#: at normal priority, does not compete with the node that has just taken over)
START_DELAY_S = 1.0
#: the delay after a standby that died before it was used (doubled after each, up to 60 s)
RETRY_S = 5.0


@dataclass
class Standby:
    """The supervisor's record of one node's standby process."""

    popen: subprocess.Popen
    sock: socket.socket
    started_wall: float = field(default_factory=time.time)
    ready: bool = False
    ready_wall: float | None = None

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def poll_ready(self) -> bool:
        """Read the standby's ``R`` if it has come (never blocks); whether it is ready."""
        if self.ready or self.sock.fileno() < 0:
            return self.ready
        try:
            data = self.sock.recv(16)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return False
        if READY in data:
            self.ready = True
            self.ready_wall = time.time()
        return self.ready

    def go(self) -> bool:
        """Tell the standby to take over; False when it cannot hear it (it is gone)."""
        try:
            self.sock.send(GO)
        except OSError:
            return False
        self.sock.close()  # its end stays open: it keeps the node's standard input
        return True

    def stop(self, timeout_s: float = 2.0) -> int | None:
        """End an unused standby: close its socket (it exits on EOF), SIGKILL after ``timeout_s``;
        returns its exit code."""
        self.sock.close()
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait()

    def as_dict(self) -> dict[str, Any]:
        return {"pid": self.pid, "ready": self.ready, "started": self.started_wall}


def start_standby(p: Proc, argv: list[str], env: Mapping[str, str], cwd: Path) -> Standby:
    """Start a standby for node ``p`` (its output appended to the node's log). Raises OSError."""
    from rig.proctable import popen_logged

    ours, theirs = socket.socketpair()
    try:
        popen = popen_logged(p, argv, env, cwd, "(a warm standby: it waits, and takes over when the node dies)",
                             stdin=theirs.fileno())
    except OSError:
        ours.close()
        raise
    finally:
        theirs.close()
    ours.setblocking(False)
    return Standby(popen, ours)


def await_takeover(node: str) -> bool:
    """In the standby: say ready on standard input, then block until told to take over (True)
    or until the supervisor closes the socket (False: exit)."""
    from rig.errors import UsageError

    try:
        s = socket.socket(fileno=os.dup(0))
    except OSError as exc:
        raise UsageError(f"{node}: --standby needs the supervisor's socket on standard input ({exc})") from None
    with s:
        s.setblocking(True)
        s.sendall(READY)
        while True:
            try:
                data = s.recv(16)
            except InterruptedError:
                continue
            if not data:
                return False
            if GO in data:
                return True


class StandbyPool:
    """The supervisor's standbys, one per node that has ``standby`` set.

    Parameters
    ----------
    start : callable(Proc) -> Standby
        Starts a standby for a node (raises OSError when it cannot).
    """

    def __init__(self, start: Callable[[Proc], Standby]):
        self._start = start
        self.by_node: dict[str, Standby] = {}
        #: node -> monotonic time its next standby is due
        self.due: dict[str, float] = {}
        #: node -> standbys in a row that died unused (their retries back off)
        self.failures: dict[str, int] = {}
        #: node -> why it has no standby now (shown by rig status)
        self.notes: dict[str, str] = {}

    def schedule(self, name: str, now: float, delay_s: float = START_DELAY_S) -> None:
        """Start a standby for ``name`` at monotonic ``now + delay_s`` (unless one is there)."""
        if name not in self.by_node:
            self.due[name] = now + delay_s

    def ready(self, name: str) -> bool:
        """Whether the node has a standby that is alive and ready to take over."""
        sb = self.by_node.get(name)
        return sb is not None and sb.alive() and sb.poll_ready()

    def take(self, name: str) -> Standby | None:
        """The node's standby if it is ready and alive, removed from the pool (else None)."""
        return self.by_node.pop(name) if self.ready(name) else None

    def tick(self, procs: Mapping[str, Proc], now: float) -> bool:
        """Reap standbys that died, note the ready ones, start those due. True: something changed."""
        changed = False
        for name, sb in list(self.by_node.items()):
            p = procs.get(name)
            if p is None or p.state == "failed" or not p.spec.restart:
                del self.by_node[name]
                sb.stop()
                changed = True
                continue
            if not sb.alive():
                del self.by_node[name]
                n = self.failures[name] = self.failures.get(name, 0) + 1
                rc = sb.popen.returncode
                self.notes[name] = f"standby pid {sb.pid} exited with {rc} before it was used ({n} in a row)"
                log.warning("%s: %s", name, self.notes[name])
                self.due[name] = now + min(60.0, RETRY_S * 2 ** (n - 1))
                changed = True
            elif not sb.ready and sb.poll_ready():
                self.failures.pop(name, None)
                self.notes.pop(name, None)
                log.info("%s: warm standby pid %d ready in %.1f s", name, sb.pid, (sb.ready_wall or 0.0) - sb.started_wall)
                changed = True
        for name, t in list(self.due.items()):
            p = procs.get(name)
            if now < t or p is None or name in self.by_node or p.state in ("failed", "stopped"):
                continue
            del self.due[name]
            try:
                self.by_node[name] = self._start(p)
            except OSError as exc:
                self.notes[name] = f"cannot start a standby: {exc}"
                log.error("%s: %s", name, self.notes[name])
                self.due[name] = now + RETRY_S
            changed = True
        return changed

    def describe(self, name: str) -> dict[str, Any]:
        """``{"pid", "ready", "started"}`` of the node's standby (pid None when there is none, with a
        ``note`` saying why when there is one)."""
        sb = self.by_node.get(name)
        if sb is not None:
            sb.poll_ready()
            return sb.as_dict()
        out: dict[str, Any] = {"pid": None, "ready": False, "started": None}
        if name in self.notes:
            out["note"] = self.notes[name]
        return out

    def stop_all(self) -> None:
        """End every unused standby."""
        for sb in self.by_node.values():
            sb.stop()
        self.by_node.clear()
        self.due.clear()
