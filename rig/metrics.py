"""Run-time metrics of a node: percentile windows and the metrics file.

:class:`Rolling` keeps the samples of the last ``horizon_s`` seconds in a NumPy ring buffer, so
adding a sample costs two stores and a summary (p50, p99, max over the window) costs one
vectorised pass, a few times a second.

:func:`write_json_atomic` writes ``RUN_DIR/metrics/.NODE.tmp`` and renames it to
``RUN_DIR/metrics/NODE.json``: a reader never sees a half-written file, and the file's mtime is
the node's heartbeat for the supervisor's watchdog.
"""

from __future__ import annotations

import json
import math
import os
import sys
from array import array
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np



class Rolling:
    """Samples over a sliding time window, with percentiles.

    Samples live in two preallocated ``array('d')`` rings (adding one costs two stores); a
    summary views them as NumPy arrays without copying and computes the percentiles in one pass.

    Parameters
    ----------
    horizon_s : float
        Samples older than this (relative to the ``now`` of :meth:`summary`) are left out.
    capacity : int
        Ring size; the oldest samples are overwritten first when more arrive within the horizon.

    Examples
    --------
    >>> r = Rolling(60.0, 16)
    >>> for i in range(10):
    ...     r.add(float(i), i * 1.0)
    >>> r.summary(9.0)["max"], r.summary(9.0)["n"]
    (9.0, 10)
    """

    __slots__ = ("horizon_s", "capacity", "_t", "_v", "_i", "_n", "total")

    def __init__(self, horizon_s: float = 60.0, capacity: int = 8192):
        self.horizon_s = float(horizon_s)
        self.capacity = int(capacity)
        self._t = array("d", bytes(8 * self.capacity))
        self._v = array("d", bytes(8 * self.capacity))
        self._i = 0
        self._n = 0
        #: Samples ever added.
        self.total = 0

    def add(self, t: float, value: float) -> None:
        """Add one sample taken at time ``t`` (seconds)."""
        i = self._i
        self._t[i] = t
        self._v[i] = value
        i += 1
        self._i = 0 if i == self.capacity else i
        if self._n < self.capacity:
            self._n += 1
        self.total += 1

    def _views(self) -> tuple[np.ndarray, np.ndarray]:
        import numpy as np  # (not at import: the rig's short commands read metrics without it)

        n = self._n
        return np.frombuffer(self._t, dtype=float)[:n], np.frombuffer(self._v, dtype=float)[:n]

    def values(self, now: float | None = None) -> np.ndarray:
        """The samples inside the window at ``now`` (all kept samples when ``now`` is None), a copy."""
        t, v = self._views()
        if now is None:
            return v.copy()
        return v[t >= now - self.horizon_s]

    def items(self) -> tuple[np.ndarray, np.ndarray]:
        """All kept samples as ``(t, value)`` arrays, oldest first."""
        t, v = self._views()
        if self._n < self.capacity:
            return t.copy(), v.copy()
        import numpy as np

        i = self._i
        return np.concatenate((t[i:], t[:i])), np.concatenate((v[i:], v[:i]))

    def summary(self, now: float | None = None, scale: float = 1.0) -> dict[str, Any]:
        """``{"p50", "p99", "max", "n"}`` of the window, values multiplied by ``scale``.

        With no samples the statistics are None (JSON null), ``n`` is 0.
        """
        v = self.values(now)
        if v.size == 0:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        import numpy as np

        k50, k99 = (v.size - 1) // 2, min(v.size - 1, int(round(0.99 * (v.size - 1))))
        part = np.partition(v, (k50, k99, v.size - 1))
        return {"p50": _r(part[k50] * scale), "p99": _r(part[k99] * scale), "max": _r(part[-1] * scale),
                "n": int(v.size)}

    def clear(self) -> None:
        self._i = 0
        self._n = 0


class BlockMax:
    """The maximum over the current and the previous block of ``block_s`` seconds."""

    __slots__ = ("block_s", "_start", "_cur", "_prev")

    def __init__(self, block_s: float = 1.0):
        self.block_s = block_s
        self._start: float | None = None
        self._cur = 0.0
        self._prev = 0.0

    def add(self, t: float, value: float) -> None:
        if self._start is None:
            self._start = t
        elif t - self._start >= self.block_s:
            self._prev = self._cur if t - self._start < 2 * self.block_s else 0.0
            self._cur = 0.0
            self._start = t
        if value > self._cur:
            self._cur = value

    @property
    def value(self) -> float:
        return max(self._cur, self._prev)


def _r(x: float) -> float | None:
    x = float(x)
    if not math.isfinite(x):
        return None
    return round(x, 1)


def metrics_path(run_dir: Path, node: str) -> Path:
    """``RUN_DIR/metrics/NODE.json``."""
    return Path(run_dir) / "metrics" / f"{node}.json"


def dumps(data: dict[str, Any]) -> str:
    """``data`` as compact JSON, non-finite numbers as null."""
    try:
        return json.dumps(data, separators=(",", ":"), allow_nan=False, default=_default)
    except ValueError:  # a NaN or infinity somewhere (a node's status): write null instead
        return json.dumps(_finite(data), separators=(",", ":"), allow_nan=False, default=_default)


def num(v: Any) -> float | int | None:
    """``v`` if it is a number (not a bool), else None."""
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def write_json_atomic(path: Path, data: Any, *, indent: int | None = None, mode: int = 0o666) -> None:
    """Write ``data`` as JSON to ``path`` through ``.STEM.tmp`` and ``os.replace`` (atomic on POSIX).

    A reader never sees a half-written file, and the file's mtime is the time of the last write
    (a node's heartbeat). The parent directory is created (0700) when missing.

    Parameters
    ----------
    indent : int, optional
        None: compact, non-finite numbers written as null (:func:`dumps`, the
        metrics files); a number: indented, anything else JSON cannot hold as its ``str``, and
        a final newline (``supervisor.json``).
    mode : int
        Permissions of a new file (before the umask); the supervisor's state file is 0600.
    """
    if indent is None:
        text = dumps(data)
    else:
        text = json.dumps(data, indent=indent, sort_keys=False, default=str) + "\n"
    path = Path(path)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through ``.NAME.tmp`` and a rename."""
    path = Path(path)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


#: The writer process: reads framed requests on stdin, writes files atomically and log lines to
#: stderr. Standard library only, so it starts fast.
_WRITER = r"""
import os, sys
inp = sys.stdin.buffer
err = sys.stderr.buffer
while True:
    head = inp.readline()
    if not head:
        break
    kind, _, rest = head.rstrip(b"\n").partition(b" ")
    n = int(inp.readline())
    data = inp.read(n)
    try:
        if kind == b"L":
            err.write(data)
            err.flush()
        elif kind == b"F":
            path = os.fsdecode(rest)
            d, name = os.path.split(path)
            os.makedirs(d, mode=0o700, exist_ok=True)
            stem = name.rsplit(".", 1)[0]
            tmp = os.path.join(d, "." + stem + ".tmp")
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
    except OSError as exc:
        try:
            err.write(("metrics writer: %s\n" % exc).encode())
            err.flush()
        except OSError:
            pass
"""


class WriterProcess:
    """A helper process that writes files and log lines for a real-time process.

    A file write or a log line on a busy disk can block for milliseconds; so can a Python thread
    that holds the GIL while the scheduler runs someone else. The real-time loop hands its
    metrics text and log lines to this process through a non-blocking pipe instead, and never
    waits: when the pipe is full the item is dropped and counted. The process ends when the pipe
    closes (the parent exited, even by SIGKILL).
    """

    def __init__(self, rt_priority: int = 0) -> None:
        import subprocess

        self.dropped = 0
        self.proc = subprocess.Popen([sys.executable, "-S", "-c", _WRITER], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, stderr=None, close_fds=True,
                                     preexec_fn=lambda: _writer_setup(rt_priority))
        self._fd = self.proc.stdin.fileno()
        os.set_blocking(self._fd, False)
        self._partial = b""

    def _put(self, blob: bytes) -> bool:
        if self._partial:  # finish a record the pipe took only in part
            try:
                n = os.write(self._fd, self._partial)
            except (BlockingIOError, BrokenPipeError, OSError):
                self.dropped += 1
                return False
            self._partial = self._partial[n:]
            if self._partial:
                self.dropped += 1
                return False
        try:
            n = os.write(self._fd, blob)
        except (BlockingIOError, BrokenPipeError, OSError):
            self.dropped += 1
            return False
        if n < len(blob):
            self._partial = blob[n:]
        return True

    def write_file(self, path: Path, text: str) -> bool:
        """Have ``text`` written to ``path`` atomically; False when it had to be dropped."""
        data = text.encode()
        return self._put(b"F " + os.fsencode(str(path)) + b"\n" + str(len(data)).encode() + b"\n" + data)

    def log_line(self, line: str) -> bool:
        data = line.encode(errors="replace")
        return self._put(b"L\n" + str(len(data)).encode() + b"\n" + data)

    def close(self, timeout_s: float = 2.0) -> None:
        """Let the process write what it has and end."""
        if self._partial:
            os.set_blocking(self._fd, True)
            try:
                os.write(self._fd, self._partial)
            except OSError:
                pass
            self._partial = b""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout_s)
        except Exception:  # noqa: BLE001 - TimeoutExpired: do not leave it behind
            self.proc.kill()
            self.proc.wait(1.0)


def helper_writer() -> WriterProcess | None:
    """A :class:`WriterProcess` for this process (None: none could be started): at SCHED_FIFO 1
    when this process runs real-time (above every normal process, below all of the rig's
    real-time work), else at normal priority; it ends with this process."""
    try:
        rt = os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (OSError, AttributeError):
        rt = False
    try:
        return WriterProcess(rt_priority=1 if rt else 0)
    except OSError:
        return None


def _writer_setup(rt_priority: int = 0) -> None:
    """The writer's scheduling, and death with its parent. ``rt_priority`` > 0 (the writer of a
    real-time node): SCHED_FIFO at that priority, below all of the rig's real-time work but above
    every normal process, so that a machine whose CPUs the real-time nodes fill does not starve
    the metrics file, the node's heartbeat (the supervisor would restart the node); blocked on
    the disk it costs no CPU. Else normal scheduling."""
    try:
        if hasattr(os, "sched_setscheduler"):
            if rt_priority > 0:
                try:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
                    rt_priority = -1
                except OSError:
                    pass
            if rt_priority >= 0:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, 15, 0, 0, 0)  # PR_SET_PDEATHSIG, SIGTERM
    except (OSError, AttributeError):
        pass


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _default(obj: Any) -> Any:
    np = sys.modules.get("numpy")  # a NumPy number can only come from a loaded NumPy
    if np is not None and isinstance(obj, np.integer):
        return int(obj)
    if np is not None and isinstance(obj, np.floating):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


__all__ = ["BlockMax", "WriterProcess", "Rolling", "dumps", "metrics_path", "num", "write_json_atomic",
           "write_text_atomic"]
