"""Scripted runs: timed actions and checks, on the live rig or in lockstep, with reports.

A scenario file (TOML, checked as strictly as ``rig.toml``) has four parts::

    [scenario]
    name = "fig13-fault-free"
    description = "..."
    duration_s = 8.0
    seed = 1
    overrides = { "controller.law" = "smc" }     # dotted keys into rig.toml, for this run only

    [[actions]]                                   # one thing each, at a time from the start
    at_s = 2.0
    setpoint = { nh_pct = 0.0, pi_t_pct = 1.85 }  # MON_CMD setpoint (% change from design)
    # or: law = "asmc" | fhat = { a8 = 0.4 } | fhat = "observer"
    # or: fault = { name = "lock", target = "a8", for_s = 0, on_ms = 0, off_ms = 0 }
    # or: clear = "lock@a8" | clear = "all" | mark = "free text"

    [[checks]]
    name = "pi_t settles"
    kind = "settle"           # band | settle | steady_state | no_lost_slots | full_membership
    signal = "pi_t"           #   | no_refused_commands
    step_at_s = 2.0
    step = 1.85
    tol_frac = 0.05
    by_s = 4.0

Signals are named quantities in % change from the design point (``nh``, ``pi_t``, ``wf``,
``a8``, ``a125`` from the DAQ and actuator frames; ``wf_cmd``, ``a8_cmd``, ``a125_cmd`` from
CORE_DEMAND), others as they are (``fhat_a8``, ``s_1``), or any ``MESSAGE.SIGNAL`` of the DBC.

The same scenario runs on the live rig (:class:`LiveDriver`: `rig up`, a recorder on every bus,
authenticated commands, the supervisor for node faults) or in lockstep (:class:`LockstepDriver`:
the same node objects in simulated time). Both feed one :class:`Trace` of decoded frames, so the
checks and figures are computed the same way, and the two runs can be overlaid.

``figures.steady_state_pct`` is, for wf, a8, a125, nh and pi_t, the mean over the run's last
second minus the mean over the second before the first setpoint command, in % of design.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import can

from rig.config import NON_NEGATIVE, POSITIVE, ConfigError, Where, load_config, load_dataclass, num, show
from rig.dbc import Codec
from rig.errors import RigError, UsageError

# --------------------------------------------------------------------------- the file format


@dataclass(frozen=True)
class FaultAction:
    """``fault = {...}``: a fault of the catalogue (``rig fault list``) on a target."""

    name: str
    target: str
    value: float | None = None
    value2: float | None = None
    #: How long the fault stays; 0 = until cleared.
    for_s: float = num(0.0, **NON_NEGATIVE)
    #: Intermittent option (both > 0): in effect for on_ms, out for off_ms, repeating.
    on_ms: float = num(0.0, **NON_NEGATIVE)
    off_ms: float = num(0.0, **NON_NEGATIVE)


@dataclass(frozen=True)
class Action:
    """``[[actions]]``: one timed action."""

    at_s: float = num(**NON_NEGATIVE)
    setpoint: dict[str, float] | None = None
    law: Literal["lqr", "smc", "ca", "asmc"] | None = None
    fhat: dict[str, float] | str | None = None
    fault: FaultAction | None = None
    clear: str | None = None
    mark: str | None = None

    def kind(self) -> str:
        for k in ("setpoint", "law", "fhat", "fault", "clear", "mark"):
            if getattr(self, k) is not None:
                return k
        return ""

    def _check(self, where: Where) -> None:
        kinds = [k for k in ("setpoint", "law", "fhat", "fault", "clear", "mark") if getattr(self, k) is not None]
        if len(kinds) != 1:
            raise where.error("exactly one of setpoint, law, fhat, fault, clear, mark",
                              raw=f"expected exactly one of setpoint, law, fhat, fault, clear, mark, got "
                                  f"{', '.join(kinds) if kinds else 'none'}")
        if self.setpoint is not None:
            for k in self.setpoint:
                if k not in ("nh_pct", "pi_t_pct"):
                    raise ConfigError(f"{where.file}: {where.child('setpoint').child(k).key}: unknown key "
                                      f"(expected nh_pct or pi_t_pct)")
        if isinstance(self.fhat, str) and self.fhat != "observer":
            raise where.child("fhat").error('"observer" or a table like { a8 = 0.4 }', self.fhat)
        if isinstance(self.fhat, dict):
            for k, v in self.fhat.items():
                if k not in ("wf", "a8", "a125"):
                    raise ConfigError(f"{where.file}: {where.child('fhat').child(k).key}: unknown actuator "
                                      f"(expected wf, a8 or a125)")
                if not 0.0 < v <= 1.0:
                    raise where.child("fhat").child(k).error("a number in (0, 1]", v)


CHECK_KINDS = ("band", "span", "settle", "steady_state", "no_lost_slots", "full_membership", "no_refused_commands")


@dataclass(frozen=True)
class Check:
    """``[[checks]]``: one pass/fail criterion, with its measured value reported."""

    kind: Literal["band", "span", "settle", "steady_state", "no_lost_slots", "full_membership", "no_refused_commands"]
    name: str = ""
    signal: str = ""
    #: band: the signal stays in [lo, hi] from from_s to to_s (to_s 0 = the end).
    lo: float = -math.inf
    hi: float = math.inf
    from_s: float = num(0.0, **NON_NEGATIVE)
    to_s: float = num(0.0, **NON_NEGATIVE)
    #: settle: after a step of `step` at step_at_s, within tol_frac x |step| of baseline + step
    #: from step_at_s + by_s to the end (baseline: the mean over the second before step_at_s).
    step_at_s: float = num(0.0, **NON_NEGATIVE)
    step: float = 0.0
    tol_frac: float = num(0.05, **POSITIVE)
    by_s: float = num(4.0, **POSITIVE)
    #: steady_state: figures.steady_state_pct[signal] within tol of expected.
    expected: float = 0.0
    tol: float = num(0.0, **NON_NEGATIVE)
    #: Evaluate on a moving mean over this window (0: raw samples), to look through sensor noise.
    smooth_s: float = num(0.0, **NON_NEGATIVE)
    #: span: the signal moves by at most this much (max - min) from from_s to to_s.
    max_span: float = num(0.0, **NON_NEGATIVE)
    #: no_lost_slots: at most this fraction of the scheduled slots lost; full_membership: at
    #: most this fraction of the REFs from from_s with a member missing (0: none at all).
    max_frac: float = num(0.0, **NON_NEGATIVE)

    def _check(self, where: Where) -> None:
        if self.kind in ("band", "span", "settle", "steady_state") and not self.signal:
            raise where.child("signal").error(f"a signal name for a {self.kind} check")
        if self.kind == "band" and not (self.lo < self.hi):
            raise where.child("hi").error(f"a number above lo = {self.lo:g}", self.hi)
        if self.kind == "span" and not self.max_span > 0:
            raise where.child("max_span").error("a positive number for a span check", self.max_span)
        if self.kind == "settle" and self.step == 0.0:
            raise where.child("step").error("a non-zero step", self.step)
        if self.kind == "steady_state" and self.signal not in STEADY_KEYS:
            raise where.child("signal").error("one of " + ", ".join(STEADY_KEYS), self.signal)

    @property
    def title(self) -> str:
        return self.name or (f"{self.kind} {self.signal}".strip())


@dataclass(frozen=True)
class Sweep:
    """``[scenario.sweep]``: run the scenario once per value of one fault parameter."""

    #: Index of the fault action in [[actions]] (0-based).
    action: int = num(check=lambda v: v >= 0, expect="an action index >= 0")
    values: list[float] = num(check=lambda v: len(v) > 0, expect="a non-empty array of numbers")
    #: The fault parameter to vary: value, value2, for_s, on_ms or off_ms.
    key: Literal["value", "value2", "for_s", "on_ms", "off_ms"] = "value"


@dataclass(frozen=True)
class ScenarioSpec:
    """``[scenario]``."""

    name: str
    duration_s: float = num(**POSITIVE)
    description: str = ""
    seed: int = 0
    #: Dotted keys into rig.toml changed for this run only, e.g. { "controller.law" = "asmc" }.
    overrides: dict[str, Any] = num({})
    #: Recording written into the report directory (suffix picks the format).
    record: str = "recording.blf"
    sweep: Sweep | None = None


@dataclass(frozen=True)
class Scenario:
    scenario: ScenarioSpec
    actions: list[Action] = num([])
    checks: list[Check] = num([])
    path: Path = field(default=Path(), metadata={"derived": True})

    @property
    def name(self) -> str:
        return self.scenario.name

    def _check(self, where: Where) -> None:
        d = self.scenario.duration_s
        for i, a in enumerate(self.actions):
            if a.at_s > d:
                raise where.child("actions").child(i).child("at_s").error(f"a time within duration_s = {d:g}", a.at_s)
        sw = self.scenario.sweep
        if sw is not None and (sw.action >= len(self.actions) or self.actions[sw.action].fault is None):
            raise where.child("scenario").child("sweep").child("action").error(
                "the index of a fault action in [[actions]]", sw.action)

    def expand(self) -> list["Scenario"]:
        """The runs of this scenario: itself, or one per sweep value."""
        sw = self.scenario.sweep
        if sw is None:
            return [self]
        out = []
        for v in sw.values:
            acts = list(self.actions)
            acts[sw.action] = dataclasses.replace(acts[sw.action],
                                                  fault=dataclasses.replace(acts[sw.action].fault, **{sw.key: v}))
            spec = dataclasses.replace(self.scenario, name=f"{self.scenario.name}[{sw.key}={v:g}]", sweep=None)
            out.append(dataclasses.replace(self, scenario=spec, actions=acts))
        return out


def load_scenario(path: str | os.PathLike) -> Scenario:
    """Read and check a scenario file. Errors name the file and the dotted key."""
    from rig.config import display_path

    p = Path(path)
    shown = display_path(p)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{shown}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{shown}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{shown}: not valid TOML: {exc}") from None
    sc = load_dataclass(Scenario, data, Where(shown))
    return dataclasses.replace(sc, path=p)


def apply_overrides(raw: dict[str, Any], overrides: dict[str, Any], where: str) -> dict[str, Any]:
    """A deep copy of a parsed rig.toml with dotted-key overrides applied."""
    import copy

    out = copy.deepcopy(raw)
    for key, value in overrides.items():
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            nxt = node.get(p)
            if not isinstance(nxt, dict):
                raise ConfigError(f"{where}: scenario.overrides.{key}: no table {p!r} in the rig configuration")
            node = nxt
        node[parts[-1]] = value
    return out


def scenario_config(sc: Scenario, cfg_path: str | os.PathLike | None, out_dir: Path):
    """The rig configuration for a scenario: the base one, or a generated file with its overrides."""
    cfg = load_config(cfg_path)
    if not sc.scenario.overrides:
        return cfg
    from rig.processes import absolutise_paths, dump_toml

    raw = tomllib.loads(Path(cfg.path).read_text(encoding="utf-8"))
    raw = absolutise_paths(raw, Path(cfg.path).resolve().parent)
    raw = apply_overrides(raw, sc.scenario.overrides, str(sc.path))
    out_dir.mkdir(parents=True, exist_ok=True)
    gen = out_dir / "rig.toml"
    gen.write_text(f"# Generated for scenario {sc.name} from {Path(cfg.path).resolve()}\n\n" + dump_toml(raw))
    return load_config(gen)


# --------------------------------------------------------------------------- the trace

STEADY_KEYS = ("wf", "a8", "a125", "nh", "pi_t")

#: named quantity -> (message, signal, design value key or None)
QUANTITIES: dict[str, tuple[str, str, str | None]] = {
    "nh": ("DAQ_SPOOL", "NH_PCT", "nh"),
    "pi_t": ("DAQ_GASPATH", "PI_T", "pi_t"),
    "wf": ("ACT_WF_STATUS", "POSITION", "wf"),
    "a8": ("ACT_A8_STATUS", "POSITION", "a8"),
    "a125": ("ACT_A125_STATUS", "POSITION", "a125"),
    "wf_cmd": ("CORE_DEMAND", "WF_DEMAND", "wf"),
    "a8_cmd": ("CORE_DEMAND", "A8_DEMAND", "a8"),
    "a125_cmd": ("CORE_DEMAND", "A125_DEMAND", "a125"),
    "fhat_wf": ("CORE_STATUS", "FHAT_WF", None),
    "fhat_a8": ("CORE_STATUS", "FHAT_A8", None),
    "fhat_a125": ("CORE_STATUS", "FHAT_A125", None),
    "s_1": ("CORE_SMC", "S_1", None),
    "s_2": ("CORE_SMC", "S_2", None),
    "mode": ("CORE_STATUS", "MODE", None),
}


#: (message, signal) -> the validity bit that must be 1 for a sample to count
VALIDITY = {("DAQ_SPOOL", "NH_PCT"): "NH_VALID", ("DAQ_GASPATH", "PI_T"): "PI_T_VALID"}


def member_ids(cfg) -> tuple[int, ...]:
    return tuple(n.node_id for n in cfg.nodes.values() if n.node_id)


def design_values(cfg) -> dict[str, float]:
    """Design values of the named quantities, from [plant.engine]."""
    e = cfg.plant.engine
    return {"nh": e.nh_design_pct, "pi_t": e.pi_t_design, "wf": e.wf_design_kg_s, "a8": e.a8_design_m2,
            "a125": e.a125_design_m2}


class Trace:
    """Decoded frames of a run, by message name, with times relative to the run's start.

    Only frames of the ``decode_buses`` are decoded (the DCS bus: the harness is raw counts at
    4,000 frames/s and is kept in the recording file); frames that do not decode are counted.
    """

    def __init__(self, codecs: dict[str, Codec], design: dict[str, float], decode_buses=("dcs",),
                 member_ids: tuple[int, ...] = ()):
        self.codecs = codecs
        self.design = design
        #: node ids of the scheduled nodes (for the membership check)
        self.member_ids = tuple(member_ids)
        self.decode_buses = set(decode_buses)
        self.t0: float | None = None
        self.series: dict[str, tuple[list[float], list[dict]]] = {}
        self.frames = 0
        self.bad = 0
        self.events: list[tuple[float, str, str]] = []

    def on_frame(self, bus: str, t: float, msg: can.Message) -> None:
        self.frames += 1
        if self.t0 is None or bus not in self.decode_buses or t < self.t0:
            return
        d = self.codecs[bus].decode(msg)
        if d.status not in ("ok", "auth", "replay", "stale"):
            self.bad += 1
            return
        ts, vs = self.series.setdefault(d.name, ([], []))
        ts.append(t - self.t0)
        vs.append(d.signals)

    def event(self, t: float, kind: str, text: str) -> None:
        self.events.append((t - (self.t0 or t), kind, text))

    def signal(self, ref: str):
        """``(t, v)`` numpy arrays of a named quantity or ``MESSAGE.SIGNAL``."""
        import numpy as np

        if ref in QUANTITIES:
            msg, sig, dkey = QUANTITIES[ref]
        elif "." in ref:
            msg, _, sig = ref.partition(".")
            dkey = None
        else:
            raise UsageError(f"signal {ref!r}: expected one of {', '.join(QUANTITIES)} or MESSAGE.SIGNAL")
        ts, vs = self.series.get(msg, ([], []))
        valid = VALIDITY.get((msg, sig))
        if valid is not None:  # a sample its DAQ node flagged invalid is not a measurement
            keep = [i for i, s in enumerate(vs) if s.get(valid, 1)]
            ts, vs = [ts[i] for i in keep], [vs[i] for i in keep]
        t = np.asarray(ts, dtype=float)
        v = np.asarray([s.get(sig, math.nan) for s in vs], dtype=float)
        if dkey is not None:
            v = (v / self.design[dkey] - 1.0) * 100.0
        return t, v


def _smooth(t, v, window_s: float):
    import numpy as np

    if window_s <= 0 or len(v) < 2:
        return v
    dt = float(np.median(np.diff(t))) if len(t) > 1 else window_s
    n = max(1, int(round(window_s / dt)))
    if n <= 1:
        return v
    k = np.ones(n) / n
    out = np.convolve(v, k, mode="same")
    out[: n // 2] = v[: n // 2]
    out[len(v) - n // 2:] = v[len(v) - n // 2:]
    return out


def _mean(t, v, a: float, b: float) -> float:
    import numpy as np

    m = (t >= a) & (t < b)
    return float(np.mean(v[m])) if m.any() else math.nan


# --------------------------------------------------------------------------- drivers


class Driver:
    """What a scenario needs from a rig: time, commands, faults, and metrics."""

    mode = "?"
    trace: Trace

    def start(self) -> None: ...
    def now(self) -> float: ...
    def advance(self, t_s: float) -> None: ...
    def command(self, signals: dict[str, float]) -> None: ...
    def fault(self, fa: FaultAction) -> str: ...
    def clear(self, what: str) -> str: ...
    def mark(self, text: str) -> None: ...
    def metrics(self) -> dict[str, dict]: ...
    def stop(self) -> None: ...


def _fault_request(cfg, fa: FaultAction):
    from rig import faults

    cat = faults.catalogue_for_config(cfg)
    kw: dict[str, Any] = {}
    if fa.value is not None:
        kw["value"] = fa.value
    if fa.value2 is not None:
        kw["value2"] = fa.value2
    if fa.for_s:
        kw["duration_ms"] = fa.for_s * 1000.0
    if fa.on_ms or fa.off_ms:
        kw["on_ms"] = fa.on_ms
        kw["off_ms"] = fa.off_ms
    return cat, cat.request(fa.name, fa.target, **kw)


def _split_clear(cat, what: str):
    fault, _, target = what.partition("@")
    if not target:
        raise UsageError(f"clear {what!r}: expected FAULT@TARGET or \"all\"")
    return cat.resolve(fault, target)


def _fault_router(cfg, codecs: dict[str, Codec], scheduled_bus: str | None):
    """The fault router of a scenario's rig (:class:`rig.faults.route.Router`)."""
    from rig.faults.route import Router

    return Router(cfg, lambda bus: bus in codecs and codecs[bus].has("TEST_CMD"), scheduled_bus)


def _frame_route(router, req):
    """The route of a request carried by TEST_CMD frames, with its bus (None for the others)."""
    r = router.route(req)
    if not r.by_frame:
        return None
    if r.bus is None:
        router.check(req, backend=lambda bus: "rigbus")  # raises: names what is missing
    return r


class LockstepDriver(Driver):
    """The scenario in simulated time (:class:`rig.lockstep.Lockstep`)."""

    mode = "lockstep"

    def __init__(self, cfg, seed: int = 0, record: Path | None = None):
        from rig.lockstep import Lockstep

        self.cfg = cfg
        self.ls = Lockstep(cfg, seed=seed)
        self.codecs = {b: self.ls.codec(b) for b in cfg.bus}
        self.trace = Trace(self.codecs, design_values(cfg), member_ids=member_ids(cfg))
        self.ls.add_recorder(self.trace.on_frame)
        self._writer = None
        self._rec_path = record
        self._pending_restarts: list[tuple[float, str]] = []
        self.router = _fault_router(cfg, self.codecs, self.ls.sched.bus if self.ls.sched is not None else None)

    def start(self) -> None:
        if self._rec_path is not None:
            from rig.recorder import Recorder

            from rig.faults import catalogue_for_config

            self._writer = Recorder(self._rec_path, codecs=self.codecs, clock=lambda: self.ls.t, holdback_s=0.0,
                                    catalogue=catalogue_for_config(self.cfg))
            self.ls.add_recorder(lambda bus, t, msg: self._writer.record(msg, bus))
        # let the rig come up in simulated time (REF master elected, membership full, servos settled)
        self.ls.run_until(0.5)
        self.trace.t0 = self.ls.t

    def now(self) -> float:
        return self.ls.t - (self.trace.t0 or 0.0)

    def advance(self, t_s: float) -> None:
        self.ls.run_until((self.trace.t0 or 0.0) + t_s)

    def command(self, signals: dict[str, float]) -> None:
        self.ls.send("MON_CMD", signals)

    def _send_test_cmds(self, bus: str, frames: list[dict]) -> None:
        for f in frames:
            self.ls.send("TEST_CMD", f, bus=bus)

    def fault(self, fa: FaultAction) -> str:
        from rig import faults

        cat, req = _fault_request(self.cfg, fa)
        route = _frame_route(self.router, req)
        if route is not None:
            self._send_test_cmds(route.bus, faults.encode_request(req))
        elif req.fault.name == "kill":
            node = req.target.name
            self.ls.kill(node)
            delay = self.cfg.supervisor.restart_backoff_s[0] if self.cfg.supervisor.restart_backoff_s else 0.2
            if self.cfg.nodes[node].restart:
                t_restart = self.ls.t + delay
                self.ls.at(t_restart, lambda n=node: self.ls.restart(n))
        else:
            raise UsageError(f"fault {req.fault.name} on {req.target.name}: not available in lockstep "
                             f"(it needs OS processes or the embedded broker; run without --lockstep)")
        if self._writer:
            self._writer.stamp("fault-inject", {"fault": req.fault.name, "target": req.target.name})
        return req.describe()

    def clear(self, what: str) -> str:
        from rig import faults

        cat = faults.catalogue_for_config(self.cfg)
        if what == "all":
            for bus in self.router.clear_all_buses():
                self._send_test_cmds(bus, [faults.encode_clear_all()])
            return "all faults cleared"
        spec, target = _split_clear(cat, what)
        route = self.router.route_of(spec, target)
        # a clear of a fault lockstep cannot apply goes on the scheduled bus, where nothing takes it
        bus = route.bus if route.by_frame and route.bus is not None else self.router.scheduled_bus
        self._send_test_cmds(bus, [faults.encode_clear(spec, target)])
        return f"{spec.name} on {target.name} cleared"

    def mark(self, text: str) -> None:
        if self._writer:
            self._writer.mark(text)

    def metrics(self) -> dict[str, dict]:
        out = {}
        for n in list(self.ls.shells) + list(self.ls.dead):
            try:
                out[n] = self.ls.metrics(n)
            except RigError:
                pass
        return out

    def stop(self) -> None:
        if self._writer is not None:
            self._writer.stop()
            self._writer = None


class LiveDriver(Driver):
    """The scenario on the live rig: real processes on the configured buses.

    It brings the rig up with ``rig up`` (unless ``attach``), records every bus through
    :class:`rig.recorder.Recorder`, sends authenticated MON_CMD and TEST_CMD frames, asks the
    supervisor for node faults (kill, stop) and the embedded broker for bus faults, and brings
    the rig down at the end if it brought it up.
    """

    mode = "hil"

    def __init__(self, cfg, rig: str, record: Path | None = None, attach: bool = False, bus: str | None = None,
                 progress: Callable[[str], None] | None = None):
        from rig import paths

        self.cfg = cfg
        self.rig = rig
        self.attach = attach
        self.bus_override = bus
        self.run_dir = paths.run_dir(rig, cfg.rig.run_root)
        self.codecs = {b: Codec(cfg.bus[b].dbc_path, b) for b in cfg.bus}
        self.trace = Trace(self.codecs, design_values(cfg), member_ids=member_ids(cfg))
        self._rec_path = record
        self._writer = None
        self._buses: dict[str, can.BusABC] = {}
        self._notifiers: list[can.Notifier] = []
        self._up = False
        self._injector = None
        self._sched: tuple | None = None
        self.answers: list[dict] = []
        self.progress = progress or (lambda s: None)
        from rig.schedule import build_schedule

        try:
            scheduled_bus = build_schedule(cfg).bus
        except RigError:
            scheduled_bus = None
        self.router = _fault_router(cfg, self.codecs, scheduled_bus)

    def _rig_cli(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
        argv = [sys.executable, "-m", "rig.cli.main", *args]
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout)

    def start(self) -> None:
        from rig.bus import open_bus

        if not self.attach:
            self.progress(f"rig up {self.rig}")
            args = ["up", "--config", str(Path(self.cfg.path).resolve()), "--name", self.rig]
            if self.bus_override:
                args += ["--bus", self.bus_override]
            r = self._rig_cli(*args)
            if r.returncode != 0:
                msg = (r.stderr or r.stdout).strip().splitlines()
                raise RigError(f"rig up failed: {' / '.join(msg[:4]) if msg else f'exit {r.returncode}'}")
            self._up = True
        cfg = self.cfg
        if self.bus_override:
            cfg = load_config(self.run_dir / "rig.toml")
        if cfg.supervisor.realtime:
            # the recorder is a node of the rig too: give its threads a real-time priority below
            # the nodes', so that a loaded machine does not leave holes in the recording
            try:
                self._sched = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            except (OSError, AttributeError):
                self._sched = None
        for b in cfg.bus:
            self._buses[b] = open_bus(b, cfg.bus[b], rig=self.rig)
        if self._rec_path is not None:
            from rig.recorder import Recorder

            from rig.faults import catalogue_for_config

            self._writer = Recorder(self._rec_path, codecs=self.codecs, run_dir=self.run_dir,
                                    catalogue=catalogue_for_config(self.cfg))
        self._notifiers = [can.Notifier(b, [_BusTap(self, name)], timeout=0.05) for name, b in self._buses.items()]
        from rig import secoc

        self._secoc = secoc.SecOC(secoc.load_or_create_key(self.run_dir))
        # wait for the first REF so that the trace starts on a running schedule
        deadline = time.monotonic() + 5.0
        self.trace.t0 = time.time()
        while time.monotonic() < deadline and "REF" not in self.trace.series:
            time.sleep(0.02)
        self._wall0 = time.monotonic()
        self.trace.t0 = time.time()
        self.trace.series.clear()

    def now(self) -> float:
        return time.monotonic() - self._wall0

    def advance(self, t_s: float) -> None:
        while True:
            left = t_s - self.now()
            if left <= 0:
                return
            time.sleep(min(left, 0.05))
            if self._writer is not None:
                self._writer.tick()

    def _send(self, bus: str, name: str, signals: dict) -> None:
        from rig import secoc

        enc = self.codecs[bus].encoder(name)
        kw: dict[str, Any] = {}
        fresh = 0
        if enc.has_mac:
            fresh = secoc.next_freshness(self.run_dir)
            kw = {"secoc": self._secoc, "freshness": fresh}
        msg = enc.encode(signals, **kw)
        self._buses[bus].send(msg, timeout=1.0)
        # the recorder hears our own frames only through the bus echo; keep them in the trace too
        msg.timestamp = time.time()
        msg.channel = bus
        if self._writer is not None:
            self._writer.record(msg, bus)
        return fresh

    #: CORE_STATUS.CMD_RESULT codes after which a command is sent again (the core could not
    #: take it now), and how often. A command with no answer (the frame or every CORE_STATUS
    #: that carried the answer was lost) is sent again too: setpoint, law and F-hat commands
    #: carry absolute values, so a repeat of one that was taken changes nothing.
    RETRY_RESULTS = {None: "no answer", 2: "rate_limited", 9: "busy"}
    RETRIES = 4

    def command(self, signals: dict[str, float]) -> None:
        """Send MON_CMD and read the core's answer back from CORE_STATUS; a command the core
        could not take now (rate_limited, busy) is sent again after its minimum interval.
        The answers are kept in :attr:`answers` and the trace's events."""
        names = {int(k): v for k, v in self.codecs["dcs"].message("CORE_STATUS").get_signal_by_name("CMD_RESULT").choices.items()} \
            if self.codecs["dcs"].message("CORE_STATUS").get_signal_by_name("CMD_RESULT").choices else {}
        wait_s = max(0.25, getattr(getattr(self.cfg, "core", None), "min_cmd_interval_ms", 200.0) / 1000.0 + 0.05)
        for attempt in range(self.RETRIES + 1):
            fresh = self._send("dcs", "MON_CMD", signals)
            res = self._answer(fresh & 0xF, timeout_s=0.5)
            text = names.get(res, "no answer" if res is None else str(res))
            self.answers.append({"t_s": round(self.now(), 4), "signals": dict(signals), "result": text,
                                 "attempt": attempt + 1})
            if res not in self.RETRY_RESULTS:
                return
            if res is not None:  # (no answer: the 0.5 s of waiting for it were the pause)
                self.advance(self.now() + wait_s)

    def _answer(self, seq: int, timeout_s: float) -> int | None:
        """The CMD_RESULT of the first CORE_STATUS after now whose CMD_SEQ is ``seq``."""
        start = len(self.trace.series.get("CORE_STATUS", ([], []))[0])
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            ts, vs = self.trace.series.get("CORE_STATUS", ([], []))
            for s in vs[start:]:
                if int(s.get("CMD_SEQ", -1)) == seq and int(s.get("CMD_RESULT", 0)) != 0:
                    return int(s["CMD_RESULT"])
            time.sleep(0.005)
        return None

    def fault(self, fa: FaultAction) -> str:
        from rig import faults

        cat, req = _fault_request(self.cfg, fa)
        route = _frame_route(self.router, req)
        if route is not None:
            for f in faults.encode_request(req):
                self._send(route.bus, "TEST_CMD", f)
        else:
            # kill, stop and bus faults: the injector announces them as TEST_CMD on the dcs bus,
            # which the recorder stamps like any other injection
            self._live_injector().inject(req)
        return req.describe()

    def _live_injector(self):
        if self._injector is None:
            from rig.faults.injector import LiveInjector

            self._injector = LiveInjector(self.cfg, self.rig)
        return self._injector

    def clear(self, what: str) -> str:
        from rig import faults

        cat = faults.catalogue_for_config(self.cfg)
        if what == "all":
            for bus in self.router.clear_all_buses():
                self._send(bus, "TEST_CMD", faults.encode_clear_all())
            return "all faults cleared"
        spec, target = _split_clear(cat, what)
        route = self.router.route_of(spec, target)
        if route.by_frame and route.bus is not None:
            self._send(route.bus, "TEST_CMD", faults.encode_clear(spec, target))
        else:
            self._live_injector().clear(spec, target)
        return f"{spec.name} on {target.name} cleared"

    def mark(self, text: str) -> None:
        if self._writer:
            self._writer.mark(text)

    def metrics(self) -> dict[str, dict]:
        out = {}
        mdir = self.run_dir / "metrics"
        for n in self.cfg.nodes:
            p = mdir / f"{n}.json"
            try:
                out[n] = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
        return out

    def stop(self) -> None:
        try:
            if self._injector is not None:  # ends any timed supervisor/bus fault it still holds
                self._injector.close()
                self._injector = None
            for n in self._notifiers:
                n.stop(timeout=1.0)
            self._notifiers = []
            if self._writer is not None:
                self._writer.stop()
        finally:
            for b in self._buses.values():
                try:
                    b.shutdown()
                except Exception:  # noqa: BLE001 - shutting down: nothing more to do with a bus
                    pass
            self._buses.clear()
            if self._sched is not None:
                try:
                    os.sched_setscheduler(0, self._sched[0], self._sched[1])
                except OSError:
                    pass
                self._sched = None
            if self._up:
                self._rig_cli("down", "--name", self.rig, timeout=60.0)
                self._up = False


class _BusTap(can.Listener):
    """Feeds one bus's frames to the trace and the recorder, under the bus's name."""

    def __init__(self, drv: LiveDriver, bus: str):
        self.drv = drv
        self.bus = bus

    def on_message_received(self, msg: can.Message) -> None:
        self.drv.trace.on_frame(self.bus, msg.timestamp, msg)
        if self.drv._writer is not None:
            self.drv._writer.record(msg, self.bus)

    def on_error(self, exc: Exception) -> None:  # a bus error must not stop the recording
        self.drv.trace.bad += 1


# --------------------------------------------------------------------------- running


@dataclass
class CheckResult:
    name: str
    kind: str
    passed: bool
    value: Any
    limit: str
    detail: str = ""


@dataclass
class Result:
    scenario: str
    mode: str
    passed: bool
    checks: list[CheckResult]
    figures: dict[str, Any]
    actions: list[dict]
    duration_s: float
    wall_s: float
    trace: Trace | None = None
    metrics: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "mode": self.mode,
            "passed": self.passed,
            "checks": [dataclasses.asdict(c) for c in self.checks],
            "figures": self.figures,
            "actions": self.actions,
            "duration_s": self.duration_s,
            "wall_s": round(self.wall_s, 3),
            "metrics": self.metrics,
        }


def _action_signals(a: Action) -> list[dict[str, float]]:
    if a.setpoint is not None:
        return [{"CMD": 1, "SP_NH_DPCT": a.setpoint.get("nh_pct", 0.0), "SP_PI_T_DPCT": a.setpoint.get("pi_t_pct", 0.0)}]
    if a.law is not None:
        return [{"CMD": 2, "LAW": ("lqr", "smc", "ca", "asmc").index(a.law)}]
    if a.fhat == "observer":
        return [{"CMD": 3, "FHAT_ACT": 1, "FHAT_OBSERVER": 1, "FHAT_VALUE": 0.0}]
    if isinstance(a.fhat, dict):
        idx = {"wf": 0, "a8": 1, "a125": 2}
        return [{"CMD": 3, "FHAT_ACT": idx[k], "FHAT_OBSERVER": 0, "FHAT_VALUE": v} for k, v in a.fhat.items()]
    return []


def run(sc: Scenario, driver: Driver, *, progress: Callable[[float, float, str], None] | None = None) -> Result:
    """Run a scenario on a driver and evaluate its checks."""
    wall0 = time.monotonic()
    done: list[dict] = []
    driver.start()
    try:
        m0 = driver.metrics()
        d = sc.scenario.duration_s
        for a in sorted(sc.actions, key=lambda a: a.at_s):
            _advance(driver, a.at_s, d, progress)
            t = driver.now()
            kind = a.kind()
            if kind in ("setpoint", "law", "fhat"):
                n0 = len(getattr(driver, "answers", []))
                for s in _action_signals(a):
                    driver.command(s)
                text = f"{kind} {a.setpoint or a.law or a.fhat}"
                answers = getattr(driver, "answers", [])[n0:]
                if answers:
                    text += " -> " + ", ".join(f"{x['result']}" + (f" (try {x['attempt']})" if x["attempt"] > 1 else "")
                                               for x in answers)
            elif kind == "fault":
                text = "fault " + driver.fault(a.fault)
            elif kind == "clear":
                text = "clear " + driver.clear(a.clear)
            else:
                driver.mark(a.mark)
                text = "mark " + a.mark
            driver.trace.events.append((t, kind, text))
            done.append({"at_s": a.at_s, "t_s": round(t, 4), "kind": kind, "text": text})
        _advance(driver, d, d, progress)
        m1 = driver.metrics()
    finally:
        driver.stop()
    checks = [evaluate(c, driver.trace, sc, m0, m1) for c in sc.checks]
    figures = compute_figures(driver.trace, sc)
    metrics = {n: {k: m.get(k) for k in ("lost_slots", "guardian_refusals", "overruns", "slot_offset_us", "tet_us")}
               for n, m in m1.items()}
    return Result(sc.name, driver.mode, all(c.passed for c in checks), checks, figures, done, d,
                  time.monotonic() - wall0, driver.trace, metrics)


def _advance(driver: Driver, t: float, total: float, progress) -> None:
    step = 0.25
    while driver.now() < t - 1e-9:
        driver.advance(min(t, driver.now() + step))
        if progress:
            progress(driver.now(), total, driver.mode)


def first_setpoint_s(sc: Scenario) -> float | None:
    ts = [a.at_s for a in sc.actions if a.setpoint is not None]
    return min(ts) if ts else None


def compute_figures(trace: Trace, sc: Scenario) -> dict[str, Any]:
    d = sc.scenario.duration_s
    t_sp = first_setpoint_s(sc)
    steady: dict[str, float | None] = {}
    base_win = (t_sp - 1.0, t_sp) if t_sp is not None else (0.0, 1.0)
    for k in STEADY_KEYS:
        t, v = trace.signal(k)
        a = _mean(t, v, *base_win)
        b = _mean(t, v, d - 1.0, d + 1.0)
        steady[k] = None if math.isnan(a) or math.isnan(b) else round(b - a, 4)
    fig: dict[str, Any] = {"steady_state_pct": steady, "frames": trace.frames, "bad_frames": trace.bad}
    if t_sp is not None:
        t, v = trace.signal("pi_t")
        step = next(a.setpoint.get("pi_t_pct", 0.0) for a in sc.actions if a.at_s == t_sp and a.setpoint)
        if step:
            # with the smoothing of the scenario's own settle check on pi_t (sensor noise alone
            # can poke out of a 5 % band), so that the figure and the check agree
            smooth = next((c.smooth_s for c in sc.checks if c.kind == "settle" and c.signal == "pi_t"), 0.0)
            fig["pi_t_settling_time_s"] = _settling_time(t, _smooth(t, v, smooth), t_sp, step, 0.05)
    return fig


def _settling_time(t, v, t_step: float, step: float, tol_frac: float) -> float | None:
    import numpy as np

    base = _mean(t, v, t_step - 1.0, t_step)
    if math.isnan(base):
        return None
    m = t >= t_step
    if not m.any():
        return None
    err = np.abs(v[m] - (base + step)) > tol_frac * abs(step)
    tt = t[m]
    if not err.any():
        return 0.0
    last_out = tt[np.nonzero(err)[0][-1]]
    if last_out >= tt[-1]:
        return None  # never settled
    return round(float(last_out - t_step), 4)


def evaluate(c: Check, trace: Trace, sc: Scenario, m0: dict, m1: dict) -> CheckResult:
    import numpy as np

    d = sc.scenario.duration_s
    if c.kind in ("band", "span"):
        # the signal's extremes over [from_s, to_s]: inside [lo, hi] (band), or moving by at most
        # max_span (span)
        t, v = trace.signal(c.signal)
        v = _smooth(t, v, c.smooth_s)
        to = c.to_s or d + 1.0
        m = (t >= c.from_s) & (t <= to)
        lim = (f"[{c.lo:g}, {c.hi:g}]" if c.kind == "band" else f"max - min <= {c.max_span:g}") \
            + f" from {c.from_s:g} s" + (f" to {c.to_s:g} s" if c.to_s else "")
        if not m.any():
            return CheckResult(c.title, c.kind, False, None, lim, "no samples in the interval")
        lo, hi = float(np.nanmin(v[m])), float(np.nanmax(v[m]))
        if c.kind == "band":
            return CheckResult(c.title, c.kind, lo >= c.lo and hi <= c.hi, {"min": round(lo, 5), "max": round(hi, 5)}, lim)
        return CheckResult(c.title, c.kind, hi - lo <= c.max_span,
                           {"span": round(hi - lo, 5), "min": round(lo, 5), "max": round(hi, 5)}, lim)
    if c.kind == "settle":
        t, v = trace.signal(c.signal)
        v = _smooth(t, v, c.smooth_s)
        st = _settling_time(t, v, c.step_at_s, c.step, c.tol_frac)
        base = _mean(t, v, c.step_at_s - 1.0, c.step_at_s)
        m = t >= c.step_at_s + c.by_s
        err = float(np.nanmax(np.abs(v[m] - (base + c.step)))) if m.any() else math.nan
        ok = st is not None and st <= c.by_s and err <= c.tol_frac * abs(c.step)
        return CheckResult(c.title, c.kind, ok, {"settling_time_s": st, "max_error_after": round(err, 5)},
                           f"within {c.tol_frac * 100:g} % of the {c.step:g} step by {c.by_s:g} s")
    if c.kind == "steady_state":
        val = compute_figures(trace, sc)["steady_state_pct"][c.signal]
        ok = val is not None and abs(val - c.expected) <= c.tol
        return CheckResult(c.title, c.kind, ok, val, f"{c.expected:g} ± {c.tol:g} %")
    if c.kind == "no_lost_slots":
        lost = {n: (m1.get(n, {}).get("lost_slots") or 0) - (m0.get(n, {}).get("lost_slots") or 0) for n in m1}
        total = sum(lost.values())
        if not c.max_frac:
            return CheckResult(c.title, c.kind, total == 0, {"lost_slots": total, **{k: v for k, v in lost.items() if v}}, "0")
        # scheduled slots in the run: one per member per REF seen
        slots = len(trace.series.get("REF", ([], []))[0]) * max(1, len(trace.member_ids))
        frac = total / slots if slots else math.inf
        return CheckResult(c.title, c.kind, frac <= c.max_frac,
                           {"lost_slots": total, "of": slots, "pct": round(100 * frac, 3) if slots else None,
                            **{k: v for k, v in lost.items() if v}}, f"<= {100 * c.max_frac:g} % of the slots")
    if c.kind == "full_membership":
        ts, vs = trace.series.get("REF", ([], []))
        want = sum(1 << i for i in trace.member_ids)
        bad = [t for t, s in zip(ts, vs) if t >= c.from_s and (int(s.get("MEMBERSHIP", 0)) & want) != want]
        if not c.max_frac:
            return CheckResult(c.title, c.kind, bool(ts) and not bad, {"refs": len(ts), "incomplete": len(bad)},
                               f"every REF from {c.from_s:g} s")
        n = sum(1 for t in ts if t >= c.from_s)
        frac = len(bad) / n if n else math.inf
        return CheckResult(c.title, c.kind, bool(n) and frac <= c.max_frac,
                           {"refs": len(ts), "incomplete": len(bad), "pct": round(100 * frac, 3) if n else None},
                           f"<= {100 * c.max_frac:g} % of the REFs from {c.from_s:g} s incomplete")
    if c.kind == "no_refused_commands":
        ts, vs = trace.series.get("CORE_STATUS", ([], []))
        if not vs:
            return CheckResult(c.title, c.kind, False, None, "0", "no CORE_STATUS frames")
        first, last = int(vs[0].get("REFUSALS", 0)), int(vs[-1].get("REFUSALS", 0))
        n = (last - first) % 256
        return CheckResult(c.title, c.kind, n == 0, n, "0")
    raise UsageError(f"check kind {c.kind!r}: expected one of {', '.join(CHECK_KINDS)}")


# --------------------------------------------------------------------------- outputs


def write_json(results: list[Result], path: Path) -> None:
    data = results[0].as_json() if len(results) == 1 else {"passed": all(r.passed for r in results),
                                                           "runs": [r.as_json() for r in results]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=str) + "\n")


def write_junit(results: list[Result], path: Path) -> None:
    """JUnit XML: one testsuite per run, one testcase per check."""
    suites = ET.Element("testsuites")
    for r in results:
        fails = sum(not c.passed for c in r.checks)
        s = ET.SubElement(suites, "testsuite", name=f"{r.scenario}[{r.mode}]", tests=str(len(r.checks)),
                          failures=str(fails), errors="0", time=f"{r.wall_s:.3f}")
        for c in r.checks:
            tc = ET.SubElement(s, "testcase", classname=f"scenario.{r.scenario}.{r.mode}", name=c.name, time="0")
            if not c.passed:
                f = ET.SubElement(tc, "failure", message=f"{c.name}: measured {c.value}, expected {c.limit}")
                f.text = c.detail or f"measured {c.value}; expected {c.limit}"
            else:
                so = ET.SubElement(tc, "system-out")
                so.text = f"measured {c.value}; expected {c.limit}"
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(suites).write(path, encoding="utf-8", xml_declaration=True)


def plot_runs(runs: list[tuple[str, Trace]], path: Path, title: str = "", fault_spans=()) -> Path:
    """Fig. 13 layout: (a) controlled variables n_h, π_t; (b) control variables Wf, A8, A125."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(5, 1, figsize=(8, 11), sharex=True)
    panels = [("nh", "Δn_h (% of design)"), ("pi_t", "Δπ_t (% of design)"), ("wf", "ΔWf (% of design)"),
              ("a8", "ΔA8 (% of design)"), ("a125", "ΔA125 (% of design)")]
    for ax, (key, label) in zip(axes, panels):
        for name, tr in runs:
            t, v = tr.signal(key)
            if len(t):
                ax.plot(t, v, lw=1.0, label=name)
        for a, b in fault_spans:
            ax.axvspan(a, b, color="tab:red", alpha=0.08)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    axes[0].set_title(title or "controlled (a) and control (b) variables", fontsize=10)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(results: list[Result], out_dir: Path, plots: list[Path]) -> Path:
    """A Markdown report: figures table, checks with measured values, plots."""
    lines = [f"# Scenario report: {', '.join(sorted({r.scenario for r in results}))}", ""]
    for r in results:
        lines += [f"## {r.scenario} ({r.mode}): {'PASSED' if r.passed else 'FAILED'}", "",
                  f"{r.duration_s:g} s scenario in {r.wall_s:.1f} s wall time.", "",
                  "| check | result | measured | expected |", "|---|---|---|---|"]
        for c in r.checks:
            lines.append(f"| {c.name} | {'pass' if c.passed else 'FAIL'} | {c.value} | {c.limit} |")
        ss = r.figures.get("steady_state_pct", {})
        lines += ["", "Steady-state change (mean of the last second minus the second before the first setpoint), % of design:", "",
                  "| " + " | ".join(STEADY_KEYS) + " |", "|" + "---|" * len(STEADY_KEYS),
                  "| " + " | ".join("" if ss.get(k) is None else f"{ss[k]:+.2f}" for k in STEADY_KEYS) + " |", ""]
        if r.actions:
            lines += ["Actions:", ""] + [f"- t = {a['t_s']:.3f} s: {a['text']}" for a in r.actions] + [""]
    for p in plots:
        lines += [f"![{p.stem}]({p.name})", ""]
    path = out_dir / "report.md"
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    return path


def fault_spans(result: Result) -> list[tuple[float, float]]:
    """Intervals during which a fault action was in effect (for shading plots)."""
    spans = []
    open_: dict[str, float] = {}
    for a in result.actions:
        if a["kind"] == "fault":
            open_[a["text"]] = a["t_s"]
        elif a["kind"] == "clear":
            for k, t in list(open_.items()):
                spans.append((t, a["t_s"]))
                del open_[k]
    for t in open_.values():
        spans.append((t, result.duration_s))
    return spans
