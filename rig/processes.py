"""The rig's processes, declared as data (in the manner of openpilot's ``process_config``).

Each entry says what to run, when it should run and whether to restart it; the supervisor
(:mod:`rig.supervisor`) is the only code that acts on them::

    NodeProcess("core", node_id=1, should_run=autostart_or_only)   # python -m rig.runtime ... --node core
    BrokerProcess("bus-dcs", bus="dcs")                              # python -m rig.bus.broker ...

:func:`rig_processes` builds the registry of one rig from its configuration: a broker for each
bus carried by ``rigbus`` that a started node uses, then one node process per ``[nodes.NAME]``
table that should run.

``rig up --bus BACKEND`` overrides every ``[bus.*].backend``. The override reaches the node
processes through a generated configuration, ``RUN_DIR/rig.toml`` (:func:`write_effective_config`):
a copy of the source file with the backend replaced and every relative file name made absolute,
so the same strict loader reads it and a restarted node sees exactly what its first start saw.
"""

from __future__ import annotations

import dataclasses
import datetime
import difflib
import json
import math
import os
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Callable, Sequence

from rig.config import BACKENDS, RigConfig, display_path, load_config
from rig.errors import UsageError

#: Process kinds, in start order (brokers before the nodes that talk over them).
KINDS = ("broker", "node")


@dataclass(frozen=True)
class LaunchContext:
    """What a process entry needs to decide whether it runs and how it is started."""

    cfg: RigConfig  #: the effective configuration (the one the node processes load)
    config_path: Path  #: file of ``cfg``, passed to every process with ``--config``
    rig: str  #: rig name
    run_dir: Path  #: the rig's run directory
    only: frozenset[str] | None = None  #: ``rig up --only``: the nodes to start (None: autostart ones)


def autostart_or_only(name: str) -> Callable[[LaunchContext], bool]:
    """``should_run`` of a node: named by ``--only``, or ``autostart`` when ``--only`` is absent."""

    def should_run(ctx: LaunchContext) -> bool:
        if ctx.only is not None:
            return name in ctx.only
        return ctx.cfg.nodes[name].autostart

    should_run.__qualname__ = f"autostart_or_only({name!r})"
    return should_run


@dataclass(frozen=True)
class ManagedProcess:
    """One supervised process.

    Attributes
    ----------
    name : str
        Key of the process in the registry, in ``rig status`` and in ``rig logs``.
    kind : str
        ``"node"`` or ``"broker"``.
    should_run : callable
        ``should_run(ctx) -> bool``; false: the process is not started by ``rig up``.
    restart : bool
        Restart when it dies (with the configured backoff).
    heartbeat : bool
        The process writes ``RUN_DIR/metrics/NAME.json`` at >= 2 Hz; its mtime is the watchdog stamp.
    nice : int
        Niceness increment applied in the child before exec.
    rt_priority : int
        SCHED_FIFO priority (0: normal scheduling): a broker's is applied in the child before exec,
        a node takes its own when its start-up is done (``$RIG_RT_PRIORITY``).
    cpus : tuple of int
        CPU affinity applied in the child before exec (empty: any CPU).
    """

    name: str
    kind: str
    should_run: Callable[[LaunchContext], bool] = field(default=lambda ctx: True, compare=False)
    restart: bool = True
    heartbeat: bool = False
    nice: int = 0
    rt_priority: int = 0
    cpus: tuple[int, ...] = ()

    def argv(self, ctx: LaunchContext) -> list[str]:
        """The command line of the process."""
        raise NotImplementedError

    def log_path(self, ctx: LaunchContext) -> Path:
        return ctx.run_dir / "logs" / f"{self.name}.log"

    def metrics_path(self, ctx: LaunchContext) -> Path:
        return ctx.run_dir / "metrics" / f"{self.name}.json"


@dataclass(frozen=True)
class NodeProcess(ManagedProcess):
    """A node of the rig: ``python -m rig.runtime --config PATH --name RIG --node NAME``."""

    kind: str = "node"
    module: str = "rig.runtime"
    heartbeat: bool = True
    node_id: int = 0
    #: a warm standby process is kept for it ([nodes.NAME].standby, with restart on)
    standby: bool = False

    @property
    def scheduled(self) -> bool:
        """A member of the time-triggered schedule (it has a membership bit)."""
        return self.node_id > 0

    def argv(self, ctx: LaunchContext) -> list[str]:
        return [
            sys.executable, "-m", self.module,
            "--config", str(ctx.config_path), "--name", ctx.rig, "--node", self.name,
        ]

    def standby_argv(self, ctx: LaunchContext) -> list[str]:
        """The command line of its warm standby (see :mod:`rig.standby`)."""
        return [*self.argv(ctx), "--standby"]


@dataclass(frozen=True)
class BrokerProcess(ManagedProcess):
    """The embedded-bus broker of one bus (:mod:`rig.bus.broker`), owned by the supervisor.

    Clients start a broker on demand when none runs; under ``rig up`` the supervisor starts it
    first, with the bus's bit rate and bit timing, and with an idle exit long enough to outlive
    any pause of the nodes, so that ``rig down`` is what ends it.
    """

    kind: str = "broker"
    bus: str = ""

    def argv(self, ctx: LaunchContext) -> list[str]:
        b = ctx.cfg.bus[self.bus]
        return [
            sys.executable, "-m", "rig.bus.broker",
            "--dir", str(ctx.run_dir), "--rig", ctx.rig, "--bus", self.bus,
            "--bitrate", str(b.bitrate), "--data-bitrate", str(b.data_bitrate),
            "--bit-timing", "on" if b.bit_timing else "off",
            "--idle-s", str(BROKER_IDLE_S),
        ]

    def sock_path(self, ctx: LaunchContext) -> Path:
        return ctx.run_dir / f"bus-{self.bus}.sock"

    def pid_path(self, ctx: LaunchContext) -> Path:
        return ctx.run_dir / f"bus-{self.bus}.pid"

    def stats_path(self, ctx: LaunchContext) -> Path:
        return ctx.run_dir / f"bus-{self.bus}.stats.json"


#: Idle exit of a supervised broker: a year (the supervisor stops it).
BROKER_IDLE_S = 365 * 86400.0


# --------------------------------------------------------------------------- brokers
def bus_backend(cfg: RigConfig, bus: str) -> str:
    """The backend that will carry ``bus``, with ``auto`` resolved as :func:`rig.bus.open_bus` does."""
    b = cfg.bus[bus]
    if b.backend != "auto":
        return b.backend
    from rig.bus import interface_exists

    return "socketcan" if interface_exists(b.interface) else "rigbus"


# --------------------------------------------------------------------------- the registry
def parse_only(text: str | Sequence[str] | None, cfg: RigConfig) -> frozenset[str] | None:
    """``--only core,daq1`` (or repeated) -> a set of checked node names; None when absent."""
    if text is None:
        return None
    parts = [text] if isinstance(text, str) else list(text)
    names = [n.strip() for p in parts for n in p.split(",") if n.strip()]
    if not names:
        raise UsageError("rig up --only: expected one or more node names, got none")
    for n in names:
        if n not in cfg.nodes:
            close = difflib.get_close_matches(n, list(cfg.nodes), n=1)
            hint = f' (did you mean "{close[0]}"?)' if close else f" (nodes: {', '.join(cfg.nodes)})"
            raise UsageError(f'rig up --only: no node "{n}" in {display_path(cfg.path)}{hint}')
    return frozenset(names)


def node_processes(cfg: RigConfig) -> list[NodeProcess]:
    """One :class:`NodeProcess` per ``[nodes.NAME]`` table, in file order."""
    return [
        NodeProcess(
            name,
            should_run=autostart_or_only(name),
            restart=nc.restart,
            nice=nc.nice,
            rt_priority=nc.rt_priority if cfg.supervisor.realtime else 0,
            cpus=tuple(nc.cpus),
            node_id=nc.node_id,
            standby=nc.standby and nc.restart,
        )
        for name, nc in cfg.nodes.items()
    ]


def broker_processes(ctx: LaunchContext, nodes: Sequence[NodeProcess]) -> list[BrokerProcess]:
    """A broker for every rigbus bus that a node to be started is attached to."""
    used: list[str] = []
    for n in nodes:
        for b in ctx.cfg.nodes[n.name].buses:
            if b not in used:
                used.append(b)
    return [BrokerProcess(f"bus-{b}", bus=b, rt_priority=broker_priority(ctx.cfg, b),
                          cpus=tuple(ctx.cfg.bus[b].broker_cpus))
            for b in used if bus_backend(ctx.cfg, b) == "rigbus"]


def broker_priority(cfg: RigConfig, bus: str) -> int:
    """The SCHED_FIFO priority of ``bus``'s broker (0: normal scheduling): its own
    ``broker_rt_priority``, else [supervisor].broker_rt_priority, but for the scheduled bus at
    least 5 above the slots (it carries them: see :mod:`rig.cpuplan`)."""
    if not cfg.supervisor.realtime:
        return 0
    own = cfg.bus[bus].broker_rt_priority
    if own >= 0:
        return own
    prio = cfg.supervisor.broker_rt_priority
    sched = getattr(cfg, "schedule", None)
    if sched is not None and getattr(sched, "bus", "") == bus and cfg.supervisor.slot_rt_priority > 0:
        prio = max(prio, min(98, cfg.supervisor.slot_rt_priority + 5))
    return prio


def rig_processes(ctx: LaunchContext) -> list[ManagedProcess]:
    """The processes ``rig up`` starts, brokers first."""
    nodes = [p for p in node_processes(ctx.cfg) if p.should_run(ctx)]
    if not nodes:
        raise UsageError(
            f"rig up: no node to start in {display_path(ctx.cfg.path)} (every node has autostart = false; use --only)"
        )
    return [*broker_processes(ctx, nodes), *nodes]


# --------------------------------------------------------------------------- effective config
def _toml_key(k: str) -> str:
    if k and all(c.isalnum() or c in "_-" for c in k):
        return k
    return json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (datetime.datetime, datetime.date, datetime.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")  # tomllib never yields one


def dump_toml(data: dict[str, Any]) -> str:
    """Write a table parsed by :mod:`tomllib` back as TOML text (``tomllib.loads`` round-trips it)."""
    lines: list[str] = []

    def table(path: list[str], t: dict[str, Any]) -> None:
        scalars = {k: v for k, v in t.items() if not isinstance(v, dict) and not _is_aot(v)}
        if path and (scalars or not any(isinstance(v, dict) or _is_aot(v) for v in t.values())):
            lines.append("[" + ".".join(map(_toml_key, path)) + "]")
        for k, v in scalars.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        if scalars:
            lines.append("")
        for k, v in t.items():
            if isinstance(v, dict):
                table([*path, k], v)
            elif _is_aot(v):
                for item in v:
                    lines.append("[[" + ".".join(map(_toml_key, [*path, k])) + "]]")
                    for ik, iv in item.items():
                        lines.append(f"{_toml_key(ik)} = {_toml_value(iv)}")
                    lines.append("")

    table([], data)
    return "\n".join(lines).rstrip() + "\n"


def _is_aot(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def absolutise_paths(value: Any, base: Path) -> Any:
    """Relative file names in a config table -> absolute (those that name an existing file)."""
    if isinstance(value, dict):
        return {k: absolutise_paths(v, base) for k, v in value.items()}
    if isinstance(value, list):
        return [absolutise_paths(v, base) for v in value]
    if isinstance(value, str) and value and not os.path.isabs(value) and ("/" in value or "." in value):
        p = base / value
        try:
            if p.exists():
                return str(p.resolve())
        except OSError:
            return value
    return value


def write_effective_config(cfg: RigConfig, run_dir: Path, *, bus_backend_override: str | None) -> RigConfig:
    """The configuration the node processes load, with ``--bus`` applied.

    Without an override this is the source configuration itself. With one, ``RUN_DIR/rig.toml``
    is written (atomically) and loaded back with the strict loader, so an override that makes
    the file invalid fails here, before any process starts.
    """
    if bus_backend_override is None:
        return cfg
    if bus_backend_override not in BACKENDS:
        close = difflib.get_close_matches(bus_backend_override, BACKENDS, n=1)
        hint = f' (did you mean "{close[0]}"?)' if close else ""
        raise UsageError(f"rig up --bus: expected one of {', '.join(BACKENDS)}, got {bus_backend_override!r}{hint}")
    raw = tomllib.loads(Path(cfg.path).read_text(encoding="utf-8"))
    raw = absolutise_paths(raw, Path(cfg.path).resolve().parent)
    for b in raw.get("bus", {}).values():
        b["backend"] = bus_backend_override
    text = (
        f"# Generated by `rig up --bus {bus_backend_override}` from {Path(cfg.path).resolve()}.\n"
        "# The node processes of this rig load this file; it is rewritten by every `rig up`.\n\n"
        + dump_toml(raw)
    )
    out = run_dir / "rig.toml"
    tmp = run_dir / ".rig.toml.tmp"
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    return load_config(out)


def describe(p: ManagedProcess) -> dict[str, Any]:
    """A JSON-able description of a process entry (for the supervisor's state file)."""
    d = {f.name: getattr(p, f.name) for f in dataclasses.fields(p) if f.name != "should_run"}
    return d
