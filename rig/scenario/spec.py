"""Scenario files: the TOML format of a scripted run (``[scenario]``, ``[[actions]]``, ``[[checks]]``)
and its validation, as strict as ``rig.toml``'s. See :mod:`rig.scenario` for the format.

Operator commands (``setpoint``, ``law``, ``fhat``) are the system under test's: their keys,
laws and actuators come from the profile (:attr:`rig.profile.Profile.commands`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from rig import profile
from rig.config import NON_NEGATIVE, POSITIVE, ConfigError, Where, convert, load_config, load_dataclass, num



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

    def request_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :meth:`rig.faults.FaultCatalogue.request` for this fault."""
        kw: dict[str, Any] = {}
        if self.value is not None:
            kw["value"] = self.value
        if self.value2 is not None:
            kw["value2"] = self.value2
        if self.for_s:
            kw["duration_ms"] = self.for_s * 1000.0
        if self.on_ms or self.off_ms:
            kw["on_ms"] = self.on_ms
            kw["off_ms"] = self.off_ms
        return kw


@dataclass(frozen=True)
class Action:
    """``[[actions]]``: one timed action."""

    at_s: float = num(**NON_NEGATIVE)
    setpoint: dict[str, float] | None = None
    #: A control law of the profile's operator commands (:attr:`rig.profile.Commands.laws`).
    law: str | None = None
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
        if kinds[0] in ("setpoint", "law", "fhat"):
            self._check_command(where, kinds[0], profile.load())

    def _check_command(self, where: Where, kind: str, prof: profile.Profile) -> None:
        """An operator command of the profile (:class:`rig.profile.Commands`)."""
        cmds = prof.commands
        if cmds is None:
            raise where.child(kind).error("", raw=f"profile {prof.name!r} has no operator commands")
        if self.setpoint is not None:
            for k in self.setpoint:
                if k not in cmds.setpoint_keys:
                    raise ConfigError(f"{where.file}: {where.child('setpoint').child(k).key}: unknown key "
                                      f"(expected {_either(cmds.setpoint_keys)})")
        if self.law is not None:
            convert(Literal[tuple(cmds.laws)], self.law, where.child("law"))
        if isinstance(self.fhat, str) and self.fhat != "observer":
            example = prof.actuators[len(prof.actuators) // 2]  # one of the profile's, in the middle
            raise where.child("fhat").error(f'"observer" or a table like {{ {example} = 0.4 }}', self.fhat)
        if isinstance(self.fhat, dict):
            for k, v in self.fhat.items():
                if k not in prof.actuators:
                    raise ConfigError(f"{where.file}: {where.child('fhat').child(k).key}: unknown actuator "
                                      f"(expected {_either(prof.actuators)})")
                if not 0.0 < v <= 1.0:
                    raise where.child("fhat").child(k).error("a number in (0, 1]", v)


def _either(names) -> str:
    """``a, b or c``."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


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
        steady = profile.load().steady_keys
        if self.kind == "steady_state" and self.signal not in steady:
            raise where.child("signal").error("one of " + ", ".join(steady), self.signal)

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

    def expand(self) -> list[Scenario]:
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


__all__ = ["Action", "CHECK_KINDS", "Check", "FaultAction", "Scenario", "ScenarioSpec", "Sweep", "apply_overrides",
           "load_scenario", "scenario_config"]
