"""The run directory of one rig: its files, their one reader, and the helpers that write them.

A rig's run directory (:func:`rig.paths.run_dir`) holds::

    supervisor.pid          the supervisor's pid, flock-ed while it runs (the lock says "up")
    supervisor.sock         the supervisor's control socket (:mod:`rig.control`)
    supervisor.json         the supervisor's state, rewritten atomically
    metrics/NODE.json       each node's metrics; its mtime is the node's heartbeat
    bus-BUS.stats.json      an embedded-bus broker's counters (and bus-BUS.sock, bus-BUS.pid)
    faults-live.json        the live-fault registry of rig.inject (faults the supervisor and
                            the brokers apply)
    logs/NAME.log           per process (the previous run's as NAME.log.1)

:class:`RunDir` is the one reader of these files: ``state()``, ``metrics(node)``,
``bus_stats(bus)``, ``fault_registry()``, and what is derived from them, ``time_master()``,
``faults()`` and ``status()`` (what ``rig status --json`` prints, keys in docs/status-json.md).
:func:`write_json_atomic` is the one writer of JSON files in it (the supervisor's state and the
nodes' metrics), :func:`acquire_pid_file` the supervisor's lock.
"""

from __future__ import annotations

import fcntl
import json
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Iterable, Mapping

from rig import paths
from rig.status import collect
from rig.metrics import num, write_json_atomic  # noqa: F401 - re-exported: the run directory's writer
from rig.errors import RigError

PID_FILE = "supervisor.pid"
SOCK_FILE = "supervisor.sock"
STATE_FILE = "supervisor.json"
SUPERVISOR_LOG = "supervisor.log"
#: The live-fault registry (written by :class:`rig.inject.Registry`).
FAULT_REGISTRY_FILE = "faults-live.json"
#: The first characters of the lines that the supervisor writes into a process's log.
LOG_MARK = "--- rig supervisor:"
#: A node's metrics whose own ``t`` is older than this are stale (a node writes them at 4 Hz).
METRICS_STALE_S = 2.0


class AlreadyUp(RigError):
    """The rig already has a live supervisor."""


class NotUp(RigError):
    """The rig has no live supervisor."""


def not_up_message(rig: str, run_dir: Path) -> str:
    return f'rig "{rig}" is not up (no supervisor in {run_dir})'


# --------------------------------------------------------------------------- files
def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON object from ``path``, or None when missing or unreadable (never raises)."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def unlink(path: Path) -> None:
    """Remove ``path``; a file that is already gone is not an error."""
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def last_log_line(path: Path, max_bytes: int = 8192) -> str:
    """The last non-empty line of a log that the supervisor did not write itself."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            tail = f.read().decode(errors="replace")
    except OSError:
        return ""
    for line in reversed(tail.splitlines()):
        line = line.strip()
        if line and not line.startswith(LOG_MARK):
            return line[:300]
    return ""


#: A node's pulse file (:mod:`rig.runtime.pulse`, ``metrics/NODE.pulse``): the wall time of the
#: last beat and the number of beats.
PULSE_FORMAT = struct.Struct("<dQ")


def read_pulse(path: Path) -> tuple[float, int] | None:
    """(time of the last beat, beats so far) of the pulse at ``path``; None when there is none."""
    try:
        with open(path, "rb") as f:
            data = f.read(PULSE_FORMAT.size)
    except OSError:
        return None
    if len(data) < PULSE_FORMAT.size:
        return None
    t, n = PULSE_FORMAT.unpack(data)
    return (t, n) if n > 0 else None


def heartbeat_time(metrics_path: Path) -> float | None:
    """A node's last sign of life: the mtime of its metrics file ``metrics_path`` or the last beat
    of its pulse beside it, whichever is later; None: neither yet. The supervisor's watchdog and
    ``rig status`` (``heartbeat_age_s``) both go by it."""
    try:
        t: float | None = metrics_path.stat().st_mtime
    except OSError:
        t = None
    p = read_pulse(metrics_path.with_suffix(".pulse"))
    if p is not None and (t is None or p[0] > t):
        t = p[0]
    return t


def pid_alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return b") Z " not in f.read()
    except OSError:
        return False


# --------------------------------------------------------------------------- pid file / lock
def supervisor_pid(run_dir: Path) -> int | None:
    """The pid of the live supervisor of the rig in ``run_dir``, or None.

    The supervisor holds an exclusive ``flock`` on its pid file for as long as it runs, so a pid
    file left by a killed supervisor does not count. -1: locked but not written yet.
    """
    try:
        fd = os.open(Path(run_dir) / PID_FILE, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            text = os.pread(fd, 64, 0).decode(errors="replace").strip()
            try:
                return int(text)
            except ValueError:
                return -1  # locked but not written yet: a supervisor is starting
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def acquire_pid_file(path: Path, rig: str) -> int:
    """Create and lock the pid file, write our pid; return its descriptor (closing it unlocks).

    Raises :class:`AlreadyUp` when another supervisor holds it.
    """
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            text = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise AlreadyUp(
                f'rig "{rig}" is already up (supervisor pid {text or "?"}); `rig down --name {rig}` stops it'
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # unlinked by the previous owner between our open and our lock
            os.close(fd)
            continue
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return fd


# --------------------------------------------------------------------------- the time master
def pick_time_master(metrics: Iterable[tuple[str, Mapping[str, Any]]]) -> str | None:
    """The time master among ``(node, metrics)`` pairs: the node whose metrics say
    ``time_master`` with the latest ``t`` (the first such node on a tie); None when none says so.

    The caller passes only the metrics that count (written by the node's current process and
    fresh by its own rule): the supervisor's readiness and ``rig status`` both pick with this.
    """
    best: str | None = None
    best_t = 0.0
    for name, m in metrics:
        if not m.get("time_master"):
            continue
        t = float(num(m.get("t")) or 0.0)
        if best is None or t > best_t:
            best, best_t = name, t
    return best


# --------------------------------------------------------------------------- faults
@dataclass(frozen=True)
class FaultReport:
    """One fault as a file of the run directory reports it (see :meth:`RunDir.faults`).

    Attributes
    ----------
    source : str
        ``"runtime"``: an item of the node's metrics ``faults`` list (applied by its runtime);
        ``"node"``: an item of the ``faults`` list of the node's ``status`` in its metrics (the
        node's own report, e.g. the plant's); ``"supervisor"``: the node's process is suspended
        (SIGSTOP) by the supervisor, per the state file; ``"registry"``: an entry of
        ``faults-live.json``.
    node : str or None
        The process whose metrics or state entry reports it (None for a registry entry).
    entry : dict
        The report as written (an item that is not an object becomes ``{"name": str(item)}``;
        a suspended process is ``{"name": "stop", "signal": "SIGSTOP"}``).
    key : str or None
        The registry key (``"stop/act_a8"``) of a registry entry.
    stale : bool
        The metrics' own ``t`` is older than :data:`METRICS_STALE_S`.
    status : dict or None
        For ``source == "node"``: the whole ``status`` object the item came from.
    """

    source: str
    node: str | None
    entry: Mapping[str, Any]
    key: str | None = None
    stale: bool = False
    status: Mapping[str, Any] | None = None

    def as_status(self) -> dict[str, Any]:
        """The row of ``rig status --json`` ``faults``: ``{"node", "source", **entry}``."""
        return {"node": self.node, "source": self.source, **self.entry}


def _entry(f: Any) -> dict[str, Any]:
    return f if isinstance(f, dict) else {"name": str(f)}


@dataclass(frozen=True)
class Snapshot:
    """The supervisor's state and the current nodes' metrics, read once at ``wall``."""

    sup_pid: int | None
    state: Mapping[str, Any]  #: supervisor.json (empty when there is no live supervisor)
    metrics: Mapping[str, Mapping[str, Any]]  #: node -> metrics, for the nodes in the state file
    heartbeat_age_s: Mapping[str, float | None]  #: node -> age of its heartbeat (metrics file or pulse)
    wall: float

    @property
    def processes(self) -> Mapping[str, Mapping[str, Any]]:
        return self.state.get("processes") or {}

    def current(self, node: str) -> bool:
        """The node's metrics were written by the process the supervisor runs now."""
        m = self.metrics.get(node)
        return bool(m) and m.get("pid") == self.processes.get(node, {}).get("pid")

    def fresh(self, node: str) -> bool:
        """Current, not suspended, and its heartbeat within the supervisor's ``watchdog_s``."""
        watchdog_s = float((self.state.get("supervisor") or {}).get("watchdog_s") or 2.0)
        p = self.processes.get(node) or {}
        age = self.heartbeat_age_s.get(node)
        age = round(age, 3) if age is not None else 0.0  # as rig status shows it
        return self.current(node) and not p.get("suspended") and age <= watchdog_s


# --------------------------------------------------------------------------- the run directory
class RunDir:
    """The run directory of rig ``rig`` at ``path``: the one reader of its files.

    Example::

        rd = RunDir.find("default")       # --name, $RIG_NAME, [rig].name; not created
        rd.supervisor_pid()               # None: not up
        rd.status()["time_master"]        # what `rig status --json` prints
    """

    def __init__(self, rig: str, path: Path):
        self.rig = rig
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({self.rig!r}, {str(self.path)!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RunDir) and (self.rig, self.path) == (other.rig, other.path)

    def __hash__(self) -> int:
        return hash((self.rig, self.path))

    @classmethod
    def find(cls, name: str | None = None, config: str | os.PathLike | None = None,
             *, environ: Mapping[str, str] | None = None) -> RunDir:
        """The run directory of the rig named by ``name``, ``$RIG_NAME``, ``[rig].name``, in that
        order (``environ`` instead of ``os.environ``); not created."""
        env = os.environ if environ is None else environ
        sec = rig_section(config)
        rig = paths.rig_name(name or env.get("RIG_NAME") or sec.name, environ=env)
        return cls(rig, paths.run_dir(rig, sec.run_root, create=False, environ=env))

    # ------------------------------------------------------------------ paths
    @property
    def pid_path(self) -> Path:
        return self.path / PID_FILE

    @property
    def sock_path(self) -> Path:
        return self.path / SOCK_FILE

    @property
    def state_path(self) -> Path:
        return self.path / STATE_FILE

    @property
    def logs_dir(self) -> Path:
        return self.path / "logs"

    @property
    def metrics_dir(self) -> Path:
        return self.path / "metrics"

    def log_path(self, name: str, *, previous: bool = False) -> Path:
        return self.logs_dir / f"{name}.log{'.1' if previous else ''}"

    def metrics_path(self, node: str) -> Path:
        return self.metrics_dir / f"{node}.json"

    def bus_stats_path(self, bus: str) -> Path:
        return self.path / f"bus-{bus}.stats.json"

    # ------------------------------------------------------------------ the files
    def supervisor_pid(self) -> int | None:
        """The live supervisor's pid (-1: starting), or None (see :func:`supervisor_pid`)."""
        return supervisor_pid(self.path)

    def lock_pid_file(self) -> int:
        """Become the rig's supervisor: lock the pid file (:func:`acquire_pid_file`)."""
        return acquire_pid_file(self.pid_path, self.rig)

    def not_up(self) -> NotUp:
        return NotUp(not_up_message(self.rig, self.path))

    def state(self) -> dict[str, Any] | None:
        """``supervisor.json`` (also one left by a supervisor that died), or None."""
        return read_json(self.state_path)

    def live_state(self) -> dict[str, Any] | None:
        """``supervisor.json`` while a supervisor is live, else None."""
        return self.state() if self.supervisor_pid() is not None else None

    def processes(self) -> dict[str, dict[str, Any]]:
        """The ``processes`` of the state file (empty without one)."""
        return (self.state() or {}).get("processes") or {}

    def metrics(self, node: str) -> dict[str, Any] | None:
        """``metrics/NODE.json``, or None."""
        return read_json(self.metrics_path(node))

    def heartbeat_mtime(self, node: str) -> float | None:
        """The node's heartbeat: the later of its metrics file's mtime and its loop's pulse
        (:func:`heartbeat_time`), or None."""
        return heartbeat_time(self.metrics_path(node))

    def bus_stats(self, bus: str) -> dict[str, Any] | None:
        """``bus-BUS.stats.json`` of the bus's broker, or None."""
        return read_json(self.bus_stats_path(bus))

    def fault_registry(self) -> dict[str, dict[str, Any]]:
        """The entries of ``faults-live.json`` (key -> entry; empty without a readable file)."""
        data = read_json(self.path / FAULT_REGISTRY_FILE) or {}
        faults = data.get("faults")
        return {k: v for k, v in faults.items() if isinstance(v, dict)} if isinstance(faults, dict) else {}

    def log_names(self) -> list[str]:
        """Processes with a log in ``logs/``, sorted."""
        if not self.logs_dir.is_dir():
            return []
        return sorted(p.name[:-4] for p in self.logs_dir.glob("*.log"))

    def remove_runtime_files(self) -> list[str]:
        """Remove the sockets, pid files and state file (not logs, not metrics); their names."""
        gone = []
        for pattern in (SOCK_FILE, STATE_FILE, PID_FILE, "*.sock", "*.pid"):
            for p in self.path.glob(pattern):
                try:
                    p.unlink()
                    gone.append(p.name)
                except FileNotFoundError:
                    pass
        return gone

    # ------------------------------------------------------------------ derived
    def snapshot(self, *, live_only: bool = True) -> Snapshot:
        """Read the state file and the nodes' metrics once (the state only while a supervisor is
        live unless ``live_only`` is false)."""
        sup_pid = self.supervisor_pid()
        state = (self.state() if (sup_pid is not None or not live_only) else None) or {}
        wall = time.time()
        metrics: dict[str, dict[str, Any]] = {}
        ages: dict[str, float | None] = {}
        for name, p in (state.get("processes") or {}).items():
            if p.get("kind") != "node":
                continue
            m = self.metrics(name)
            if m is None:
                continue
            metrics[name] = m
            mtime = self.heartbeat_mtime(name)
            ages[name] = wall - mtime if mtime is not None else None
        return Snapshot(sup_pid, state, metrics, ages, wall)

    def time_master(self, snap: Snapshot | None = None) -> str | None:
        """The rig's time master: the node whose fresh metrics say it is (:func:`pick_time_master`
        over :meth:`Snapshot.fresh` nodes); else the master most of the nodes last heard."""
        snap = snap or self.snapshot()
        master = pick_time_master((n, m) for n, m in snap.metrics.items() if snap.fresh(n))
        if master is None:
            heard = [m.get("master") for m in snap.metrics.values() if isinstance(m.get("master"), str)]
            master = max(set(heard), key=heard.count) if heard else None
        return master

    def faults(self, snap: Snapshot | None = None) -> list[FaultReport]:
        """Every fault the run directory's files report, as :class:`FaultReport` objects, in order:

        1. per node of the state file (in its order) whose metrics are current (written by the
           process the supervisor runs now): each item of the metrics' ``faults`` (source
           ``runtime``), then each item of its ``status.faults`` (source ``node``);
        2. per process the state file marks ``suspended``: a ``stop`` (source ``supervisor``);
        3. each entry of ``faults-live.json`` that belongs to this run (its ``supervisor_pid``
           is absent or the live supervisor's), source ``registry``, ``key`` its registry key.

        Sources 1 and 2 are the rows of ``rig status --json`` ``faults`` (see
        :meth:`FaultReport.as_status`). Nothing is asked of a live process: the brokers' bus
        faults come from their control sockets, not from a file.
        """
        snap = snap or self.snapshot()
        out: list[FaultReport] = []
        for name, m in snap.metrics.items():
            if not snap.current(name):
                continue
            stale = snap.wall - float(num(m.get("t")) or 0.0) > METRICS_STALE_S
            for f in m.get("faults") or []:
                out.append(FaultReport("runtime", name, _entry(f), stale=stale))
            st = m.get("status")
            if isinstance(st, dict):
                for f in st.get("faults") or []:
                    out.append(FaultReport("node", name, _entry(f), stale=stale, status=st))
        for name, p in snap.processes.items():
            if p.get("suspended"):
                out.append(FaultReport("supervisor", name, {"name": "stop", "signal": "SIGSTOP"}))
        for key, e in self.fault_registry().items():
            if e.get("supervisor_pid") in (None, snap.sup_pid):
                out.append(FaultReport("registry", None, e, key=key))
        return out

    def bus_load(self, bus: str, info: Mapping[str, Any]) -> float | None:
        """Load of ``bus`` in percent of its bit rate over the last second; None if not measured.

        The embedded bus measures it: its broker writes ``bus_load_pct`` to ``bus-BUS.stats.json``
        every second. On SocketCAN the nodes' tx counters do not say which bus a frame went to, so
        the load is reported as null there.
        """
        if info.get("backend") != "rigbus":
            return None
        st = self.bus_stats(bus)
        if not st or not st.get("running") or not pid_alive(int(num(st.get("pid")) or 0)):
            return None
        if time.time() - float(num(st.get("t")) or 0.0) > 5.0:
            return None
        v = num(st.get("bus_load_pct"))
        return round(float(v), 3) if v is not None else None

    def status(self) -> dict[str, Any]:
        """Everything ``rig status --json`` prints (keys documented in docs/status-json.md).

        Raises :class:`NotUp` when the rig has no live supervisor.
        """
        snap = self.snapshot()
        if snap.sup_pid is None or not snap.state:
            raise self.not_up()
        return collect(self, snap)


# --------------------------------------------------------------------------- locating a rig
def rig_section(config: str | os.PathLike | None = None):
    """The ``[rig]`` table of ``config`` (default: the default config file), checked; defaults if absent.

    Only that table is read, so ``rig status``/``down``/``logs`` find a rig's run directory without
    loading (and importing) the whole configuration.
    """
    import tomllib

    from rig.config import RigSection, Where, default_config_path, display_path, load_dataclass
    from rig.errors import ConfigError

    p = Path(config) if config is not None else default_config_path()
    if not p.is_file():
        if config is not None:
            raise ConfigError(f"{display_path(p)}: no such file")
        return RigSection()
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{display_path(p)}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{display_path(p)}: not valid TOML: {exc}") from None
    return load_dataclass(RigSection, data.get("rig", {}), Where(display_path(p)).child("rig"))
