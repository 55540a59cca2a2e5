"""Load ``config/rig.toml`` into typed, frozen objects.

Each section is a dataclass. The loader is strict, so that a typo cannot pass silently:

- an unknown key is refused (with a "did you mean");
- a value of the wrong type or out of range is refused;
- every message names the file, the dotted key, what was expected and what was found,
  for example ``config/rig.toml: schedule.basic_cycle_ms: expected a positive number, got "ten"``.

Section types are listed as lazy ``"module:Class"`` strings in :data:`SECTION_TYPES`, in the manner
of python-can's interface registry, so the engine-specific sections (plant, controller, ...) live
beside the code that uses them. A trailing ``*`` marks a table of named tables
(``[bus.dcs]``, ``[bus.harness]``).

A dataclass field may carry ``metadata={"check": fn, "expect": "a positive number"}``;
``fn(value)`` returns True when the value is acceptable. A class may define
``_check(self, where)`` for cross-field checks; it raises ``where.error(...)``.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import json
import math
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from rig.errors import ConfigError
from rig.profile import Profile
from rig.profile import load as profile_load

#: Root of the source tree (holds config/, dbc/). Valid for editable installs and checkouts.
PROJECT_ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- error location
@dataclass(frozen=True)
class Where:
    """Where a value sits: the file and the dotted key."""

    file: str
    key: str = ""

    def child(self, name: str | int) -> Where:
        if isinstance(name, int):
            return Where(self.file, f"{self.key}[{name}]")
        return Where(self.file, f"{self.key}.{name}" if self.key else str(name))

    def error(self, expected: str, got: Any = dataclasses.MISSING, *, raw: str | None = None) -> ConfigError:
        """A ConfigError for this place: ``FILE: KEY: expected X, got Y``."""
        head = f"{self.file}: {self.key}: " if self.key else f"{self.file}: "
        if raw is not None:
            return ConfigError(head + raw)
        if got is dataclasses.MISSING:
            return ConfigError(f"{head}expected {expected}, got nothing (the key is missing)")
        return ConfigError(f"{head}expected {expected}, got {show(got)}")


def show(value: Any) -> str:
    """Render a found value the way it looks in TOML."""
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array" if value else "an empty array"
    return repr(value)


# --------------------------------------------------------------------------- field checks
def positive(v: float) -> bool:
    return v > 0


def non_negative(v: float) -> bool:
    return v >= 0


def unit_interval(v: float) -> bool:
    return 0.0 <= v <= 1.0


def power_of_two(v: int) -> bool:
    return v > 0 and (v & (v - 1)) == 0


def num(default: Any = dataclasses.MISSING, *, check=None, expect: str | None = None, **kw):
    """A dataclass field with a check and the phrase used when it fails."""
    md = {}
    if check is not None:
        md["check"] = check
    if expect is not None:
        md["expect"] = expect
    if default is dataclasses.MISSING:
        return field(metadata=md, **kw)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=md, **kw)
    return field(default=default, metadata=md, **kw)


POSITIVE = dict(check=positive, expect="a positive number")
NON_NEGATIVE = dict(check=non_negative, expect="a number >= 0")
UNIT = dict(check=unit_interval, expect="a number in [0, 1]")
CPU_LIST = dict(check=lambda v: all(isinstance(c, int) and 0 <= c < 1024 for c in v), expect="a list of CPU numbers 0..1023")


# --------------------------------------------------------------------------- conversion
def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(json.dumps(a) if isinstance(a, str) else repr(a) for a in typing.get_args(tp))
    if origin in (list, tuple):
        args = typing.get_args(tp)
        inner = _describe(args[0]) if args else "values"
        return f"an array of {inner.removeprefix('a ').removeprefix('an ')}s" if args else "an array"
    if origin is dict:
        return "a table"
    if dataclasses.is_dataclass(tp):
        return "a table"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp) if a is not type(None))
    return getattr(tp, "__name__", str(tp))


def convert(tp: Any, value: Any, where: Where, expect: str | None = None) -> Any:
    """Convert a TOML value to ``tp``, or raise a ConfigError at ``where``."""
    origin = typing.get_origin(tp)
    want = expect or _describe(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        real = [a for a in args if a is not type(None)]
        if len(real) == 1:  # X | None: X's own error, which names the key inside it
            return convert(real[0], value, where, expect)
        for a in args:
            if a is type(None):
                continue
            try:
                return convert(a, value, where, expect)
            except ConfigError:
                pass
        raise where.error(want, value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise where.error(want, value)
        if isinstance(value, float) and not math.isfinite(value):
            raise where.error(want, value)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise where.error(want, value)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise where.error(want, value)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise where.error(want, value)
        return value
    if origin is Literal:
        if value not in typing.get_args(tp) or isinstance(value, bool) != any(
            isinstance(a, bool) for a in typing.get_args(tp)
        ):
            choices = [a for a in typing.get_args(tp) if isinstance(a, str)]
            hint = ""
            if isinstance(value, str):
                close = difflib.get_close_matches(value, choices, n=1)
                if close:
                    hint = f" (did you mean {json.dumps(close[0])}?)"
            raise ConfigError(f"{where.file}: {where.key}: expected {want}, got {show(value)}{hint}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise where.error(want, value)
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(
                    f"{where.file}: {where.key}: expected an array of {len(args)} values, got {len(value)}"
                )
            return tuple(convert(a, v, where.child(i)) for i, (a, v) in enumerate(zip(args, value)))
        inner = args[0] if args else Any
        items = [convert(inner, v, where.child(i)) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise where.error(want, value)
        _, vt = typing.get_args(tp) or (str, Any)
        return {k: convert(vt, v, where.child(k)) for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return load_dataclass(tp, value, where)
    raise TypeError(f"config type {tp!r} is not supported")  # a programming error, not user input


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def toml_name(f: dataclasses.Field) -> str:
    """The key a field has in TOML: ``metadata['key']`` or the field name."""
    return f.metadata.get("key", f.name)


def load_dataclass(cls: type, data: Any, where: Where):
    """Build ``cls`` from a TOML table, refusing unknown keys."""
    if not isinstance(data, dict):
        raise where.error("a table", data)
    hints = _hints(cls)
    fields = {toml_name(f): f for f in dataclasses.fields(cls) if f.init and not f.metadata.get("derived")}
    unknown = [k for k in data if k not in fields]
    if unknown:
        k = unknown[0]
        close = difflib.get_close_matches(k, list(fields), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else f" (known keys: {', '.join(sorted(fields))})"
        raise ConfigError(f"{where.file}: {where.child(k).key}: unknown key{hint}")
    kwargs = {}
    for name, f in fields.items():
        w = where.child(name)
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise w.error(f.metadata.get("expect") or _describe(hints[f.name]))
            continue
        value = convert(hints[f.name], data[name], w, f.metadata.get("expect"))
        check = f.metadata.get("check")
        if check is not None:
            values = value if isinstance(value, (list, tuple)) and f.metadata.get("each") else [value]
            for i, v in enumerate(values):
                if not check(v):
                    raise (w.child(i) if f.metadata.get("each") else w).error(f.metadata.get("expect", "a valid value"), v)
        kwargs[f.name] = value
    obj = cls(**kwargs)
    check = getattr(obj, "_check", None)
    if check is not None:
        check(where)
    return obj


# --------------------------------------------------------------------------- generic sections
@dataclass(frozen=True)
class RigSection:
    """``[rig]``: the rig's identity and where it keeps its run-time files."""

    name: str = "default"
    #: Directory that holds one run directory per rig. Empty: $XDG_RUNTIME_DIR/vce-hil-rig, else
    #: /tmp/vce-hil-rig-$UID. Each run directory is mode 0700.
    run_root: str = ""


BACKENDS = ("auto", "socketcan", "rigbus", "udp_multicast", "virtual")


@dataclass(frozen=True)
class BusConfig:
    """``[bus.NAME]``: one CAN bus and the backend that carries it."""

    dbc: str
    backend: Literal["auto", "socketcan", "rigbus", "udp_multicast", "virtual"] = "auto"
    #: SocketCAN interface (vcan0, can0) for ``socketcan`` and ``auto``.
    interface: str = ""
    bitrate: int = num(500_000, **POSITIVE)
    fd: bool = False
    data_bitrate: int = num(2_000_000, **POSITIVE)
    #: Embedded bus only: a frame occupies the bus for its length, stuffing included.
    bit_timing: bool = True
    #: udp_multicast only: an ff11::/16 group (interface-local) and hop limit 0.
    group: str = ""
    port: int = num(43113, check=lambda p: 0 < p < 65536, expect="a port number 1..65535")
    hop_limit: int = 0
    #: Embedded bus only: the SCHED_FIFO priority of this bus's broker (-1: [supervisor].broker_rt_priority,
    #: and for the scheduled bus at least slot_rt_priority + 5: it carries the slots).
    broker_rt_priority: int = num(-1, check=lambda v: -1 <= v <= 99, expect="an integer -1..99")
    #: Embedded bus only: the CPUs its broker may run on (empty: any).
    broker_cpus: list[int] = num([], **CPU_LIST)
    name: str = field(default="", metadata={"derived": True})
    dbc_path: Path = field(default=Path(), metadata={"derived": True})

    def _check(self, where: Where) -> None:
        """udp_multicast: refuse at load time what :func:`rig.bus.open_bus` would refuse at open
        (a group outside ff11::/16, IPv4, a hop limit other than 0: packets that leave the host)."""
        if self.backend != "udp_multicast":
            return
        import ipaddress

        from rig.bus import UDP_GROUP_NET

        expect = "an IPv6 multicast group in ff11::/16 (interface-local: anything else can leave this host)"
        try:
            addr = ipaddress.ip_address(self.group)
        except ValueError:
            raise where.child("group").error(expect, self.group) from None
        if addr.version != 6 or addr not in UDP_GROUP_NET:
            raise where.child("group").error(expect, self.group)
        if self.hop_limit != 0:
            raise where.child("hop_limit").error("0 for udp_multicast (the packets must not leave this host)",
                                                 self.hop_limit)


@dataclass(frozen=True)
class NodeConfig:
    """``[nodes.NAME]``: one process of the rig."""

    #: ``module:Class`` of the node object (a pure ``step(t, inputs) -> outputs`` object).
    impl: str
    #: Buses the node is attached to (names of [bus.*] sections).
    buses: list[str]
    #: Step rate of the node in Hz.
    rate_hz: float = num(1000.0, **POSITIVE)
    #: Node id used in REF, membership vectors and metrics (1..15); 0 for nodes off the schedule.
    node_id: int = num(0, check=lambda v: 0 <= v <= 15, expect="an integer 0..15")
    #: Restart by the supervisor when the process dies.
    restart: bool = True
    #: Start with ``rig up`` (False: only with --only NAME).
    autostart: bool = True
    #: Real-time niceness hint: lower = more important (passed to os.nice as an increment).
    nice: int = 0
    #: SCHED_FIFO priority 1..99 of the node's steps when [supervisor].realtime is on (0: normal
    #: scheduling). Its Tx triggers run at [supervisor].slot_rt_priority.
    rt_priority: int = num(0, check=lambda v: 0 <= v <= 99, expect="an integer 0..99")
    #: CPUs the process may run on (empty: any); the CPU plan (``rig schedule check``) checks them.
    cpus: list[int] = num([], **CPU_LIST)
    #: Planned execution time of one step in microseconds, for the CPU plan when no measured TETs
    #: are given (``rig schedule check --tet FILE``); 0: unknown.
    tet_budget_us: float = num(0.0, **NON_NEGATIVE)
    #: Keep a warm standby process for this node: initialised and blocked (no CPU), it takes the
    #: node's place in milliseconds when the node dies (see :mod:`rig.standby`).
    standby: bool = False
    #: Keyword arguments for the node's ``from_config`` (the node class checks them).
    args: dict[str, Any] = num({})
    name: str = field(default="", metadata={"derived": True})


@dataclass(frozen=True)
class SupervisorConfig:
    """``[supervisor]``: how processes are started, watched, restarted and stopped."""

    #: Seconds between SIGINT and SIGKILL at shutdown.
    grace_s: float = num(2.0, **POSITIVE)
    #: Restart delays in seconds, one per successive restart; the last repeats.
    restart_backoff_s: list[float] = num([0.2, 0.5, 1.0, 2.0])
    #: Give up restarting a node after this many restarts within ``restart_window_s``.
    max_restarts: int = num(10, **POSITIVE)
    restart_window_s: float = num(60.0, **POSITIVE)
    #: A node whose heartbeat stamp is older than this is restarted.
    watchdog_s: float = num(2.0, **POSITIVE)
    #: ``rig up`` waits at most this long for full membership.
    up_timeout_s: float = num(20.0, **POSITIVE)
    #: Run brokers and nodes with SCHED_FIFO at their rt_priority, as a real-time target would
    #: (needs root or CAP_SYS_NICE; without it they run at normal priority and their log says so).
    realtime: bool = True
    #: SCHED_FIFO priority of the embedded-bus brokers (every frame passes through them), unless
    #: their bus sets its own (``[bus.NAME].broker_rt_priority``).
    broker_rt_priority: int = num(40, check=lambda v: 0 <= v <= 99, expect="an integer 0..99")
    #: SCHED_FIFO priority of a node from shortly before each of its Tx triggers (or REF) until
    #: it is served: above every step and broker that may share its CPU, so that a slot does not
    #: wait for other work (the CPU plan checks it at load). 0: the node's own priority + 6.
    slot_rt_priority: int = num(50, check=lambda v: 0 <= v <= 99, expect="an integer 0..99")
    #: SCHED_FIFO priority of the supervisor itself when ``realtime`` is on (0: normal): below all
    #: the rig's real-time work, above the tools, so that it sees a node's death at once on a busy
    #: machine (a warm standby takes over only when it is told). Its children start at normal
    #: scheduling (SCHED_RESET_ON_FORK) and take their own priorities.
    supervisor_rt_priority: int = num(1, check=lambda v: 0 <= v <= 99, expect="an integer 0..99")
    #: CPU idle-state exit latency in microseconds that each real-time node asks of Linux's PM QoS
    #: (``/dev/cpu_dma_latency``, as cyclictest does) while it runs; 0: idle CPUs poll instead of
    #: halting; -1: no request.
    cpu_latency_us: int = num(0, check=lambda v: -1 <= v <= 10_000_000, expect="an integer -1..10000000")
    #: "keep": leave the kernel's real-time throttling alone; "off": while the rig runs with
    #: ``realtime``, turn it off (``/proc/sys/kernel/sched_rt_runtime_us`` = -1;
    #: :mod:`rig.rtthrottle`), as it was again once the last rig on the machine stops.
    rt_throttling: Literal["off", "keep"] = "keep"


#: The bench's own sections: name -> "module:Class" (trailing * = table of named tables). The
#: system under test adds its own through its profile (:attr:`rig.profile.Profile.config_sections`).
SECTION_TYPES: dict[str, str] = {
    "rig": "rig.config:RigSection",
    "bus": "rig.config:BusConfig*",
    "nodes": "rig.config:NodeConfig*",
    "supervisor": "rig.config:SupervisorConfig",
    "schedule": "rig.schedule:ScheduleConfig",
}


def register_section(name: str, spec: str) -> None:
    """Add a section type (``module:Class``), for projects that extend the rig."""
    SECTION_TYPES[name] = spec


def section_types(profile: Profile | None = None) -> dict[str, str]:
    """The bench's sections and those of the profile (default: the installed one)."""
    prof = profile_load() if profile is None else profile
    return {**SECTION_TYPES, **prof.config_sections}


def _import(spec: str) -> type:
    mod, _, cls = spec.partition(":")
    return getattr(importlib.import_module(mod), cls)


class RigConfig:
    """The loaded configuration: one typed object per section, as attributes."""

    def __init__(self, path: Path, sections: dict[str, Any], raw: dict[str, Any]):
        self.path = path
        self.sections = sections
        self.raw = raw
        for k, v in sections.items():
            setattr(self, k.replace("-", "_"), v)

    def __repr__(self) -> str:
        return f"RigConfig({str(self.path)!r}, sections={sorted(self.sections)})"

    def bus_names(self) -> list[str]:
        return list(self.sections["bus"])

    def with_name(self, name: str) -> RigConfig:
        """A copy whose [rig].name is ``name``."""
        sections = dict(self.sections)
        sections["rig"] = dataclasses.replace(self.sections["rig"], name=name)
        return RigConfig(self.path, sections, self.raw)


def display_path(path: Path) -> str:
    """A path as the user would type it: relative to the working directory when below it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def default_config_path() -> Path:
    """``$RIG_CONFIG``, else ./config/rig.toml, else the one shipped with the source tree."""
    env = os.environ.get("RIG_CONFIG")
    if env:
        return Path(env)
    local = Path.cwd() / "config" / "rig.toml"
    if local.is_file():
        return local
    return PROJECT_ROOT / "config" / "rig.toml"


def load_config(path: str | os.PathLike | None = None, *, data: dict | None = None,
                profile: Profile | None = None) -> RigConfig:
    """Load and check a rig configuration.

    ``data`` (a parsed TOML table) may be given instead of reading ``path``; ``path`` is still
    used in messages and to resolve relative file names. ``profile`` gives the system's own
    sections (default: the installed profile; :data:`rig.profile.GENERIC` for the bench alone).
    """
    p = Path(path) if path is not None else default_config_path()
    shown = display_path(p)
    if data is None:
        data = _read_toml(p, shown)
    root = Where(shown)
    kinds = section_types(profile)
    _refuse_unknown_sections(data, kinds, shown)
    sections = {name: _load_section(spec, data.get(name, {}), root.child(name)) for name, spec in kinds.items()}
    buses = _with_dbc_paths(sections["bus"], p.resolve().parent, shown)
    sections["bus"] = buses
    if not buses:
        raise ConfigError(f"{shown}: bus: expected at least one [bus.NAME] table, got none")
    _check_nodes(sections["nodes"], buses, root)
    cfg = RigConfig(p, sections, data)
    for name, obj in sections.items():
        xcheck = getattr(obj, "_check_config", None)
        if xcheck is not None:
            xcheck(cfg, root.child(name))
    return cfg


def _read_toml(p: Path, shown: str) -> dict:
    """The parsed TOML of ``p``; unreadable or invalid: a ConfigError naming ``shown``."""
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{shown}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{shown}: cannot read: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{shown}: not valid TOML: {exc}") from None


def _refuse_unknown_sections(data: dict, kinds: dict[str, str], shown: str) -> None:
    unknown = [k for k in data if k not in kinds]
    if unknown:
        k = unknown[0]
        close = difflib.get_close_matches(k, list(kinds), n=1)
        hint = f" (did you mean [{close[0]}]?)" if close else f" (known sections: {', '.join(kinds)})"
        raise ConfigError(f"{shown}: {k}: unknown section{hint}")


def _load_section(spec: str, value: Any, w: Where) -> Any:
    """One section of type ``spec`` (``module:Class``; a trailing ``*``: a table of named tables,
    each named by its key when the class has a ``name`` field)."""
    cls = _import(spec.rstrip("*"))
    if not spec.endswith("*"):
        return load_dataclass(cls, value, w)
    if not isinstance(value, dict):
        raise w.error("a table of tables", value)
    items = {}
    for k, v in value.items():
        obj = load_dataclass(cls, v, w.child(k))
        if "name" in {f.name for f in dataclasses.fields(cls)}:
            obj = dataclasses.replace(obj, name=k)
        items[k] = obj
    return items


def _with_dbc_paths(buses: dict[str, Any], base: Path, shown: str) -> dict[str, Any]:
    """The buses with ``dbc_path`` resolved against ``base``; a missing DBC file is refused."""
    out = {}
    for k, b in buses.items():
        dbc_path = (base / b.dbc).resolve()
        if not dbc_path.is_file():
            raise ConfigError(f"{shown}: bus.{k}.dbc: expected an existing DBC file, got {show(b.dbc)}")
        out[k] = dataclasses.replace(b, dbc_path=dbc_path)
    return out


def _check_nodes(nodes: dict[str, Any], buses: dict[str, Any], root: Where) -> None:
    """Every node's buses exist and its ``impl`` is ``module:Class``; no two nodes share an id."""
    shown = root.file
    for k, n in nodes.items():
        for i, b in enumerate(n.buses):
            if b not in buses:
                close = difflib.get_close_matches(b, list(buses), n=1)
                hint = f" (did you mean {json.dumps(close[0])}?)" if close else ""
                raise ConfigError(
                    f"{shown}: nodes.{k}.buses[{i}]: expected one of {', '.join(map(json.dumps, buses))}, got {show(b)}{hint}"
                )
        if ":" not in n.impl:
            raise root.child("nodes").child(k).child("impl").error('"module:Class"', n.impl)
    ids = {}
    for k, n in nodes.items():
        if n.node_id:
            if n.node_id in ids:
                raise ConfigError(
                    f"{shown}: nodes.{k}.node_id: expected an id no other node has, got {n.node_id} (also nodes.{ids[n.node_id]})"
                )
            ids[n.node_id] = k
