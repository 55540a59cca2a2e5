"""The supervisor's control socket: the server end (:class:`ControlServer`) and the client (:class:`Control`).

One JSON object per connection on ``RUN_DIR/supervisor.sock`` (mode 0600), one JSON reply, e.g.
``{"cmd": "signal", "node": "act_a8", "signal": "STOP"}`` -> ``{"ok": true, ...}``. Requests:
``ping``, ``status``, ``down``, ``restart``, ``stop``, ``start``, ``signal`` (answered by
:meth:`rig.supervisor.Supervisor.handle`).
"""

from __future__ import annotations

import json
import logging
import os
import selectors
import socket
from pathlib import Path
from typing import Any
from collections.abc import Callable

from rig import paths
from rig.errors import NodeTimeout, RigError, UsageError
from rig.rundir import SOCK_FILE, NotUp, not_up_message, supervisor_pid, unlink

log = logging.getLogger("rig.supervisor")

SUN_PATH_MAX = 107


class ControlServer:
    """The listening end: ``handler(request) -> reply`` answers each request."""

    def __init__(self, path: Path, handler: Callable[[dict[str, Any]], dict[str, Any]]):
        self.path = Path(path)
        self.handler = handler
        self._sock: socket.socket | None = None

    def open(self, sel: selectors.BaseSelector, data: Any) -> None:
        """Bind (0600) and listen; register with ``sel`` under ``data``."""
        path = self.path
        if len(os.fsencode(path)) > SUN_PATH_MAX:
            raise RigError(f"{path}: control socket path is {len(os.fsencode(path))} bytes, more than the {SUN_PATH_MAX} a Unix socket allows; use a shorter $RIG_RUN_ROOT")
        unlink(path)
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            s.bind(str(path))
        finally:
            os.umask(old)
        os.chmod(path, 0o600)
        s.listen(16)
        s.setblocking(False)
        self._sock = s
        sel.register(s, selectors.EVENT_READ, data)

    def serve_one(self) -> None:
        """Accept one connection (if any is waiting) and answer its request."""
        assert self._sock is not None
        try:
            conn, _ = self._sock.accept()
        except (BlockingIOError, InterruptedError):
            return
        with conn:
            conn.setblocking(True)
            conn.settimeout(1.0)
            buf = b""
            try:
                while b"\n" not in buf and len(buf) < 65536:
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    buf += chunk
                try:
                    req = json.loads(buf.decode("utf-8") or "null")
                except ValueError:
                    req = None
                if not isinstance(req, dict):
                    reply = {"ok": False, "error": "expected one JSON object per request"}
                else:
                    reply = self.handler(req)
                conn.sendall((json.dumps(reply, default=str) + "\n").encode())
            except OSError as exc:
                log.warning("control connection: %s", exc)

    def close(self, sel: selectors.BaseSelector | None) -> None:
        """Stop listening and remove the socket file."""
        if self._sock is not None:
            try:
                if sel is not None:
                    sel.unregister(self._sock)
            except (KeyError, ValueError):
                pass
            self._sock.close()
            self._sock = None
        unlink(self.path)


class Control:
    """Client of a running supervisor's control socket.

    Example (what ``rig fault`` uses to stop, continue, kill or restart a node)::

        c = Control.for_rig("default")
        c.signal("act_a8", "STOP")    # suspend; the watchdog leaves it alone
        c.signal("act_a8", "CONT")
        c.signal("act_a8", "KILL")    # a node death: detected and restarted with backoff
        c.restart("act_a8")           # clean restart (SIGINT, SIGKILL after grace_s)
        c.stop("act_a8"); c.start("act_a8")
    """

    def __init__(self, run_dir: Path, rig: str, timeout_s: float = 5.0):
        self.run_dir = Path(run_dir)
        self.rig = rig
        self.timeout_s = timeout_s

    @classmethod
    def for_rig(cls, rig: str | None = None, configured_root: str = "", timeout_s: float = 5.0) -> Control:
        name = paths.rig_name(rig)
        return cls(paths.run_dir(name, configured_root, create=False), name, timeout_s)

    def request(self, req: dict[str, Any]) -> dict[str, Any]:
        """Send one request; return the reply, or raise :class:`NotUp` / :class:`RigError`."""
        path = self.run_dir / SOCK_FILE
        if supervisor_pid(self.run_dir) is None:
            raise NotUp(not_up_message(self.rig, self.run_dir))
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(self.timeout_s)
        try:
            s.connect(str(path))
            s.sendall((json.dumps(req) + "\n").encode())
            buf = b""
            while b"\n" not in buf:
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
        except FileNotFoundError:
            raise NotUp(f'rig "{self.rig}": supervisor is starting or stopping (no {path})') from None
        except ConnectionRefusedError:
            raise NotUp(f'rig "{self.rig}": supervisor is not accepting requests on {path}') from None
        except TimeoutError:
            raise NodeTimeout(f'rig "{self.rig}": supervisor did not answer within {self.timeout_s:g} s') from None
        finally:
            s.close()
        try:
            reply = json.loads(buf.decode() or "null")
        except ValueError:
            reply = None
        if not isinstance(reply, dict):
            raise RigError(f'rig "{self.rig}": supervisor sent no valid reply')
        if not reply.get("ok"):
            raise UsageError(str(reply.get("error", "request refused")))
        return reply

    def ping(self) -> dict[str, Any]:
        return self.request({"cmd": "ping"})

    def status(self) -> dict[str, Any]:
        return self.request({"cmd": "status"})["state"]

    def down(self) -> dict[str, Any]:
        return self.request({"cmd": "down"})

    def restart(self, node: str) -> dict[str, Any]:
        return self.request({"cmd": "restart", "node": node})

    def stop(self, node: str) -> dict[str, Any]:
        return self.request({"cmd": "stop", "node": node})

    def start(self, node: str) -> dict[str, Any]:
        return self.request({"cmd": "start", "node": node})

    def signal(self, node: str, sig: str | int) -> dict[str, Any]:
        return self.request({"cmd": "signal", "node": node, "signal": sig if isinstance(sig, str) else int(sig)})
