"""A tracefs instance of its own: set up, record, read back, removed.

``rig trace`` records into a tracefs *instance* (``instances/rig-RIG-PID``), which has its own
ring buffers, its own ``trace_marker`` and its own event switches, so that it never disturbs
another user of the top-level buffer. :class:`Instance` is a context manager: it creates the
instance, sets ``trace_clock`` to ``mono`` (CLOCK_MONOTONIC, the clock of ``time.monotonic``),
sizes the buffers, turns off ``overwrite`` (a full buffer drops the newest events, which are
counted, instead of the oldest, which would silently cut the beginning), enables only
``sched/sched_switch`` and ``sched/sched_wakeup`` (the marker is always on), and removes the
instance again on the way out, also on Ctrl-C and errors.

tracefs is looked for at ``$RIG_TRACEFS`` when that is set (the tests point it at a path that
does not exist), else at :data:`rig.runtime.tracemark.TRACEFS_MOUNTS`, mounted on the first of
them when none is (``mount -t tracefs nodev /sys/kernel/tracing``). Root is needed.
"""

from __future__ import annotations

import errno
import os
import re
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Mapping

from rig.errors import RigError
from rig.runtime.tracemark import TRACEFS_MOUNTS

#: The events recorded (besides the marker, which an instance always has).
EVENTS = ("sched/sched_switch", "sched/sched_wakeup")
#: Instances made by ``rig trace`` start with this.
PREFIX = "rig-"
_NAME_RE = re.compile(r"^rig-.+-(\d+)$")


class TraceError(RigError):
    """tracefs is missing, not ours to use, or an instance could not be set up."""


def tracefs_root(environ: Mapping[str, str] | None = None, *, mount: bool = True) -> Path:
    """The directory where tracefs is mounted; mounted first when it is not (root only).

    ``$RIG_TRACEFS`` (in ``environ``) names the directory instead and is never mounted.
    Raises :class:`TraceError` when there is none or we are not root.
    """
    env = os.environ if environ is None else environ
    if os.geteuid() != 0:
        raise TraceError(f"rig trace needs root for tracefs (running as uid {os.geteuid()})")
    forced = env.get("RIG_TRACEFS")
    if forced:
        p = Path(forced)
        if not (p / "instances").is_dir():
            raise TraceError(f"tracefs: {p} (from $RIG_TRACEFS) has no instances/ directory; is tracefs mounted there?")
        return p
    for p in TRACEFS_MOUNTS:
        if (p / "instances").is_dir():
            return p
    target = TRACEFS_MOUNTS[0]
    if mount and target.is_dir():
        r = subprocess.run(["mount", "-t", "tracefs", "nodev", str(target)], capture_output=True, text=True)
        if r.returncode == 0 and (target / "instances").is_dir():
            return target
        why = (r.stderr or r.stdout).strip().splitlines()
        raise TraceError(f"tracefs: not mounted, and `mount -t tracefs nodev {target}` failed: "
                         f"{why[-1] if why else f'exit {r.returncode}'}")
    raise TraceError(f"tracefs: not found at {', '.join(map(str, TRACEFS_MOUNTS))} (kernel without tracing?)")


def cpus_online() -> tuple[int, ...]:
    """The CPUs this process may run on (those the probes and the trace cover)."""
    return tuple(sorted(os.sched_getaffinity(0)))


@dataclass(frozen=True)
class CpuStats:
    """One CPU's buffer counters after the run (``per_cpu/cpuN/stats``)."""

    cpu: int
    entries: int
    overrun: int
    dropped: int


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale(root: Path) -> list[str]:
    """Remove instances left by a ``rig trace`` that died (its pid, the name's last part, is gone)."""
    gone = []
    inst = root / "instances"
    for d in sorted(inst.glob(PREFIX + "*")):
        m = _NAME_RE.match(d.name)
        if m and not _pid_alive(int(m.group(1))):
            try:
                _write(d / "tracing_on", "0")
                d.rmdir()
                gone.append(d.name)
            except OSError:
                pass
    return gone


def _write(path: Path, text: str) -> None:
    with open(path, "w") as f:
        f.write(text)


class Instance:
    """A tracefs instance named ``name`` under ``root``/instances (see the module docstring).

    Parameters
    ----------
    root : Path
        Where tracefs is mounted (:func:`tracefs_root`).
    name : str
        The instance's directory name (``rig-RIG-PID``).
    buffer_kb : int
        Ring buffer size per CPU, in KiB.
    """

    def __init__(self, root: Path, name: str, buffer_kb: int):
        self.root = Path(root)
        self.name = name
        self.path = self.root / "instances" / name
        self.buffer_kb = int(buffer_kb)
        self._created = False

    @property
    def marker_path(self) -> Path:
        """The instance's own ``trace_marker``: what the nodes and the probes write to."""
        return self.path / "trace_marker"

    def __enter__(self) -> Instance:
        self.create()
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def create(self) -> None:
        try:
            self.path.mkdir()
        except FileExistsError:
            raise TraceError(f"tracefs: instance {self.path} exists already") from None
        except OSError as exc:
            raise TraceError(f"tracefs: cannot create instance {self.path}: {exc.strerror}") from None
        self._created = True
        try:
            self._set("tracing_on", "0")
            self._set("trace_clock", "mono")
            self._set("buffer_size_kb", str(self.buffer_kb))
            self._set("options/overwrite", "0")
            if (self.path / "options" / "record-tgid").exists():
                self._set("options/record-tgid", "0")  # the parser takes either form; one is enough
            for ev in EVENTS:
                self._set(f"events/{ev}/enable", "1")
        except BaseException:
            self.remove()
            raise

    def _set(self, rel: str, value: str) -> None:
        try:
            _write(self.path / rel, value)
        except OSError as exc:
            raise TraceError(f"tracefs: cannot write {value!r} to {self.path / rel}: {exc.strerror}") from None

    def start(self) -> None:
        self._set("tracing_on", "1")

    def stop(self) -> None:
        self._set("tracing_on", "0")

    def write_mark(self, text: str) -> None:
        """One line into the instance's marker (stamped by the kernel on the trace's clock)."""
        fd = os.open(self.marker_path, os.O_WRONLY)
        try:
            os.write(fd, (text.rstrip("\n") + "\n").encode())
        finally:
            os.close(fd)

    def read_text(self) -> str:
        """The whole buffer as text (the ``trace`` file: every CPU, merged in time order)."""
        with open(self.path / "trace", encoding="utf-8", errors="replace") as f:
            return f.read()

    def cpu_stats(self) -> list[CpuStats]:
        out = []
        for d in sorted((self.path / "per_cpu").glob("cpu*"), key=lambda p: int(p.name[3:])):
            vals: dict[str, int] = {}
            try:
                for line in (d / "stats").read_text().splitlines():
                    k, _, v = line.partition(":")
                    try:
                        vals[k.strip()] = int(v.strip())
                    except ValueError:
                        pass
            except OSError:
                continue
            out.append(CpuStats(int(d.name[3:]), vals.get("entries", 0), vals.get("overrun", 0),
                                vals.get("dropped events", 0)))
        return out

    def holders(self) -> list[int]:
        """Pids that hold a file of the instance open (what keeps :meth:`remove` from working)."""
        prefix = str(self.path) + "/"
        found = []
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                fds = os.listdir(f"/proc/{d}/fd")
            except OSError:
                continue
            for fd in fds:
                try:
                    if os.readlink(f"/proc/{d}/fd/{fd}").startswith(prefix):
                        found.append(int(d))
                        break
                except OSError:
                    pass
        return found

    def remove(self, wait_s: float = 3.0) -> None:
        """Stop tracing and remove the instance; waits up to ``wait_s`` for the nodes to close
        their markers (an open file keeps it busy). Raises :class:`TraceError` naming the
        processes that still hold it."""
        if not self._created:
            return
        try:
            _write(self.path / "tracing_on", "0")
        except OSError:
            pass
        deadline = time.monotonic() + wait_s
        while True:
            try:
                self.path.rmdir()
                self._created = False
                return
            except FileNotFoundError:
                self._created = False
                return
            except OSError as exc:
                if exc.errno != errno.EBUSY or time.monotonic() > deadline:
                    who = ", ".join(map(str, self.holders())) or "?"
                    raise TraceError(f"tracefs: cannot remove instance {self.path}: {exc.strerror} "
                                     f"(held open by pid {who}); `rmdir {self.path}` once they close it") from None
            time.sleep(0.05)


__all__ = ["EVENTS", "CpuStats", "Instance", "TraceError", "cpus_online", "remove_stale", "tracefs_root"]
