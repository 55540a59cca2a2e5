"""Finding, starting and talking to an embedded-bus broker.

A broker serves one bus of one rig on the Unix socket ``<run dir>/bus-<bus>.sock`` (mode 0600,
in the rig's private run directory, mode 0700). The first client starts it: it takes an
exclusive ``flock`` on ``bus-<bus>.lock``, tries to connect once more, and only then spawns
``python -m rig.bus.broker``; so exactly one broker starts even when many clients start at once.

:func:`rigbus_control` sends one control request to a running broker and returns its reply; it
never starts a broker. Requests (``{"op": ...}``):

- ``stats``: the statistics (see :meth:`rig.bus.broker.Broker.stats`); ``window_s`` optional.
- ``clients``: the attached clients.
- ``fault``: set bus-level faults: ``drop_pct``, ``corrupt_pct``, ``delay_ms``, ``seed``;
  ``clear: true`` removes them all. Replies with the faults in force.
- ``error_frames``: inject ``count`` error frames onto the bus.
- ``bus_off``: force the clients matching ``target`` (client id, pid or client name) bus-off
  (``on: true``) or recover them (``on: false``).
- ``stop``: the broker exits at once (attached clients will start a new one when they reconnect).
- ``ping``: replies ``{"ok": true}``.

Every reply has ``ok`` (true/false); a refused request has ``error`` (one line).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from rig import paths
from rig.bus import wire
from rig.errors import BusError

_BUS_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,31}$")

#: Seconds a client waits for a broker it started to accept connections.
START_TIMEOUT_S = 10.0


def check_bus_name(bus: str) -> str:
    """``bus`` if it is a valid bus name (it becomes part of file names), else BusError."""
    if not isinstance(bus, str) or not _BUS_RE.match(bus):
        raise BusError(
            f"bus name {bus!r}: expected letters, digits, '_', '.' or '-' (at most 32), starting with a letter or digit"
        )
    return bus


@dataclass(frozen=True)
class BusPaths:
    """The files of one bus's broker in a rig's run directory."""

    rig: str
    bus: str
    dir: Path

    @property
    def sock(self) -> Path:
        return self.dir / f"bus-{self.bus}.sock"

    @property
    def lock(self) -> Path:
        return self.dir / f"bus-{self.bus}.lock"

    @property
    def pid(self) -> Path:
        return self.dir / f"bus-{self.bus}.pid"

    @property
    def stats(self) -> Path:
        return self.dir / f"bus-{self.bus}.stats.json"

    @property
    def log(self) -> Path:
        return self.dir / f"bus-{self.bus}.log"


def bus_paths(rig: str | None, bus: str, run_root: str = "", *, create: bool = True) -> BusPaths:
    """The broker files of ``bus`` in rig ``rig`` (``None``: $RIG_NAME or "default")."""
    name = paths.rig_name(rig)
    check_bus_name(bus)
    return BusPaths(name, bus, paths.run_dir(name, run_root, create=create))


@contextlib.contextmanager
def unix_address(path: Path):
    """An address for ``path`` that fits ``sun_path`` (108 bytes), via /proc/self/fd if needed."""
    s = str(path)
    if len(os.fsencode(s)) < 100:
        yield s
        return
    fd = os.open(path.parent, os.O_PATH | os.O_DIRECTORY)
    try:
        yield f"/proc/self/fd/{fd}/{path.name}"
    finally:
        os.close(fd)


def _connect_once(path: Path, timeout: float) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.settimeout(timeout)
        with unix_address(path) as addr:
            s.connect(addr)
    except BaseException:
        s.close()
        raise
    return s


def _read_ctrl(sock: socket.socket, deadline: float) -> tuple[dict, bytes]:
    """Read until one whole control message has arrived; return it and any bytes after it."""
    buf = bytearray()
    asm = wire.CtrlAssembler()
    off = 0
    while True:
        while len(buf) - off >= wire.RECORD:
            kind = buf[off]
            if kind == wire.CTRL:
                msg = asm.feed(buf, off)
                off += wire.RECORD
                if msg is not None:
                    return msg, bytes(buf[off:])
            else:
                # frames never precede the welcome; anything else is a protocol error
                raise ConnectionError(f"unexpected record of kind {kind} before the broker's reply")
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("no reply from the broker")
        sock.settimeout(left)
        data = sock.recv(65536)
        if not data:
            raise ConnectionResetError("the broker closed the connection")
        buf += data


def _lock(path: Path, deadline: float):
    f = open(path, "a+b")
    try:
        os.chmod(path, 0o600)
    except OSError:
        pass
    while True:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return f
        except BlockingIOError:
            if time.monotonic() > deadline:
                f.close()
                raise TimeoutError(f"{path}: held by another process for too long") from None
            time.sleep(0.005)


def _log_tail(path: Path, n: int = 3) -> str:
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def spawn_broker(p: BusPaths, *, bitrate: int, data_bitrate: int, bit_timing: bool, locked: bool = True,
                 extra: list[str] | None = None) -> subprocess.Popen:
    """Start ``python -m rig.bus.broker`` for ``p`` in its own session; its stderr goes to the log."""
    cmd = [
        sys.executable, "-m", "rig.bus.broker",
        "--dir", str(p.dir), "--rig", p.rig, "--bus", p.bus,
        "--bitrate", str(int(bitrate)), "--data-bitrate", str(int(data_bitrate)),
        "--bit-timing", "on" if bit_timing else "off",
    ]
    if locked:
        cmd.append("--locked")
    cmd += extra or []
    with open(p.log, "ab") as log:
        os.chmod(p.log, 0o600)
        proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
            start_new_session=True, close_fds=True,
        )
    # reap it when it exits, so a long-lived client does not collect zombies
    threading.Thread(target=proc.wait, name=f"rigbus-reaper-{p.bus}", daemon=True).start()
    return proc


def connect(p: BusPaths, hello: dict, *, start, timeout: float = START_TIMEOUT_S
            ) -> tuple[socket.socket, dict, bytes]:
    """Connect to the broker of ``p`` and say hello; start the broker if ``start`` is given.

    ``start`` (a dict, or a callable returning one, called only when a broker must be started)
    holds ``bitrate``, ``data_bitrate`` and ``bit_timing`` for a broker this call starts. Returns the blocking socket, the broker's reply and bytes that followed the reply.
    Raises ``FileNotFoundError``/``ConnectionRefusedError`` (no broker and ``start`` is None),
    :class:`BusError` (the broker refused the hello or could not start) or ``OSError``.
    """
    deadline = time.monotonic() + timeout
    last_exc: Exception | None = None
    for _attempt in range(20):
        try:
            s = _connect_once(p.sock, max(0.05, deadline - time.monotonic()))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            if start is None:
                raise
            s = _start_and_connect(p, start, deadline)
            if s is None:
                last_exc = exc
                continue
        try:
            s.sendall(wire.ctrl_records(hello))
            reply, rest = _read_ctrl(s, deadline)
        except (ConnectionError, TimeoutError, OSError) as exc:
            # the broker was exiting (idle) while we connected: start over
            s.close()
            last_exc = exc
            if time.monotonic() > deadline:
                break
            time.sleep(0.01)
            continue
        if not reply.get("ok"):
            s.close()
            raise BusError(f"rigbus {p.rig}/{p.bus}: the broker refused this client: {reply.get('error', reply)}")
        s.settimeout(None)
        return s, reply, rest
    raise BusError(f"rigbus {p.rig}/{p.bus}: could not connect to the broker at {p.sock}: {last_exc}")


def _start_and_connect(p: BusPaths, start: dict, deadline: float) -> socket.socket | None:
    """Under the bus lock: connect, or start the broker and connect. None: retry."""
    try:
        lk = _lock(p.lock, deadline)
    except TimeoutError as exc:
        raise BusError(f"rigbus {p.rig}/{p.bus}: {exc}") from None
    try:
        try:
            return _connect_once(p.sock, 1.0)
        except (FileNotFoundError, ConnectionRefusedError):
            pass
        if callable(start):
            start = start()
        proc = spawn_broker(p, bitrate=start["bitrate"], data_bitrate=start["data_bitrate"],
                            bit_timing=start["bit_timing"], locked=True, extra=start.get("extra"))
        while True:
            try:
                return _connect_once(p.sock, 1.0)
            except (FileNotFoundError, ConnectionRefusedError):
                pass
            code = proc.poll()
            if code is not None:
                tail = _log_tail(p.log)
                raise BusError(f"rigbus {p.rig}/{p.bus}: the broker exited at start (code {code}): {tail or 'see ' + str(p.log)}")
            if time.monotonic() > deadline:
                raise BusError(f"rigbus {p.rig}/{p.bus}: the broker did not start within {START_TIMEOUT_S:g} s (see {p.log})")
            time.sleep(0.005)
    finally:
        fcntl.flock(lk, fcntl.LOCK_UN)
        lk.close()


def rigbus_control(rig: str | None, bus: str, request: dict, *, run_root: str = "", timeout: float = 3.0) -> dict:
    """Send one control request to the running broker of ``rig``/``bus``; return its reply.

    Never starts a broker. Raises :class:`BusError` when none runs, when it does not answer in
    ``timeout`` seconds, or when it refuses the request (``ok`` false).

    Examples
    --------
    >>> rigbus_control("myrig", "dcs", {"op": "fault", "drop_pct": 5.0})  # doctest: +SKIP
    {'ok': True, 'faults': {'drop_pct': 5.0, 'corrupt_pct': 0.0, 'delay_ms': 0.0, 'seed': None}}
    """
    p = bus_paths(rig, bus, run_root)
    try:
        s, _welcome, _ = connect(p, {"op": "hello", "v": wire.PROTOCOL_VERSION, "role": "control",
                                     "pid": os.getpid(), "name": "control"}, start=None, timeout=timeout)
    except (FileNotFoundError, ConnectionRefusedError):
        raise BusError(f"rigbus {p.rig}/{p.bus}: no broker is running (no client is attached to the bus)") from None
    try:
        s.sendall(wire.ctrl_records(request, serial=1))
        reply, _ = _read_ctrl(s, time.monotonic() + timeout)
    except (OSError, ConnectionError) as exc:
        raise BusError(f"rigbus {p.rig}/{p.bus}: control request {request.get('op')!r} failed: {exc}") from None
    finally:
        s.close()
    if not reply.get("ok"):
        raise BusError(f"rigbus {p.rig}/{p.bus}: {request.get('op')}: {reply.get('error', 'refused')}")
    return reply


def read_stats_file(rig: str | None, bus: str, run_root: str = "") -> dict | None:
    """The statistics the broker last wrote to ``bus-<bus>.stats.json`` (None if there is none)."""
    p = bus_paths(rig, bus, run_root, create=False)
    try:
        return json.loads(p.stats.read_text())
    except (OSError, ValueError):
        return None


def broker_pid(rig: str | None, bus: str, run_root: str = "") -> int | None:
    """The pid in the broker's pid file if that process is alive, else None."""
    p = bus_paths(rig, bus, run_root, create=False)
    try:
        pid = int(p.pid.read_text().strip())
        os.kill(pid, 0)
    except (OSError, ValueError):
        return None
    return pid


def is_connect_error(exc: BaseException) -> bool:
    """True for errors that mean "no broker listens there" (as opposed to a broken broker)."""
    return isinstance(exc, (FileNotFoundError, ConnectionRefusedError)) or (
        isinstance(exc, OSError) and exc.errno in (errno.ENOENT, errno.ECONNREFUSED)
    )
