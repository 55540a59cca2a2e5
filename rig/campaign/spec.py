"""Campaign files: a base scenario, a grid of named axes over its actions and the rig configuration,
the metrics of every cell and its checks. Checked as strictly as a scenario file; each cell is a
complete, checked :class:`~rig.scenario.Scenario` before anything runs. See :mod:`rig.campaign`.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from rig.config import NON_NEGATIVE, POSITIVE, ConfigError, Where, display_path, load_dataclass, num
from rig.scenario.spec import Action, Check, Scenario

#: Where an axis key may point: ``actions.N.FIELD[.SUB]``, ``config.DOTTED.KEY`` (rig.toml, as a
#: scenario override) or ``scenario.seed`` / ``scenario.duration_s``.
KEY_ROOTS = ("actions", "config", "scenario")
SCENARIO_KEYS = ("seed", "duration_s")
METRIC_KINDS = ("iae", "settling_time", "peak", "time_at_limit")


@dataclass(frozen=True)
class Range:
    """``range = { start = 0.0, stop = 1.0, step = 0.05 }``: start, start + step, ... up to stop
    (inclusive, within a millionth of a step)."""

    start: float
    stop: float
    step: float = num(**POSITIVE)

    def _check(self, where: Where) -> None:
        if self.stop < self.start:
            raise where.child("stop").error(f"a number >= start = {self.start:g}", self.stop)
        if (self.stop - self.start) / self.step > 100_000:
            raise where.child("step").error("a step giving at most 100000 values", self.step)

    def values(self) -> list[float]:
        n = int(math.floor((self.stop - self.start) / self.step + 1e-6))
        # rounded to 12 significant digits, so that 0.1 * 3 is 0.3 in the table and the cell key
        return [float(f"{self.start + i * self.step:.12g}") for i in range(n + 1)]


@dataclass(frozen=True)
class Axis:
    """``[[axes]]``: one named dimension of the grid."""

    name: str = num(check=lambda v: v.isidentifier(), expect="a name (letters, digits, _)")
    #: ``actions.N.FIELD[.SUB]``, ``config.SECTION.KEY`` or ``scenario.seed|duration_s``.
    key: str = num(check=lambda v: bool(v), expect="an axis key")
    values: list[Any] | None = None
    range: Range | None = None
    #: The value multiplies the base's (a number or an array of numbers): a parameter scale.
    scale: bool = False
    #: Labels of table values in the results (default: the table written out).
    labels: list[str] | None = None

    def _check(self, where: Where) -> None:
        if (self.values is None) == (self.range is None):
            raise where.error("", raw="expected exactly one of values or range")
        if self.values is not None and not self.values:
            raise where.child("values").error("a non-empty array")
        root = self.key.split(".")[0]
        if root not in KEY_ROOTS:
            raise ConfigError(f"{where.file}: {where.child('key').key}: unknown axis key {self.key!r} "
                              f"(expected actions.N.FIELD, config.SECTION.KEY or scenario.seed|duration_s)")
        if self.labels is not None and len(self.labels) != len(self.points()):
            raise where.child("labels").error(f"an array of {len(self.points())} labels, one per value", self.labels)

    def points(self) -> list[Any]:
        return list(self.values) if self.values is not None else self.range.values()

    def label(self, i: int) -> str:
        v = self.points()[i]
        if self.labels is not None:
            return self.labels[i]
        return value_label(v)


def value_label(v: Any) -> str:
    """A value as the results table shows it: ``0.25``, ``smc``, ``loe@a8 value=0.5``."""
    if isinstance(v, dict):
        head = f"{v.get('name', '')}@{v.get('target', '')}" if "name" in v else ""
        rest = " ".join(f"{k}={value_label(x)}" for k, x in v.items() if k not in ("name", "target"))
        return (head + " " + rest).strip()
    if isinstance(v, float):
        return f"{v:.12g}"
    if isinstance(v, list):
        return "[" + ", ".join(value_label(x) for x in v) + "]"
    return str(v)


@dataclass(frozen=True)
class Metric:
    """``[[metrics]]``: one figure of each cell, optionally with a limit that its verdict obeys.

    kinds: ``iae`` (integral over [from_s, to_s] of ``|signal - reference|``, reference a signal
    or a number), ``settling_time`` (after a step of ``step`` at ``step_at_s``, the last time
    outside ``tol_frac`` x the step; empty when it never settles), ``peak`` (largest ``|signal -
    about|``), ``time_at_limit`` (seconds during which any of ``signals`` has ``|value| >= limit``).
    """

    name: str = num(check=lambda v: v.isidentifier(), expect="a name (letters, digits, _)")
    kind: Literal["iae", "settling_time", "peak", "time_at_limit"] = "iae"
    signal: str = ""
    signals: list[str] = num([])
    reference: float | str = 0.0
    from_s: float = num(0.0, **NON_NEGATIVE)
    to_s: float = num(0.0, **NON_NEGATIVE)
    step_at_s: float = num(0.0, **NON_NEGATIVE)
    step: float = 0.0
    tol_frac: float = num(0.05, **POSITIVE)
    smooth_s: float = num(0.0, **NON_NEGATIVE)
    about: float = 0.0
    limit: float = 0.0
    #: The cell fails when the metric is above this (a settling time that never comes: above too).
    max: float = math.inf

    def _check(self, where: Where) -> None:
        if self.kind == "time_at_limit":
            if not self.signals and not self.signal:
                raise where.child("signals").error("the signals whose limit is watched")
            if not self.limit > 0:
                raise where.child("limit").error("a positive number", self.limit)
        elif not self.signal:
            raise where.child("signal").error(f"a signal name for an {self.kind} metric")
        if self.kind == "settling_time" and self.step == 0.0:
            raise where.child("step").error("a non-zero step", self.step)


@dataclass(frozen=True)
class CampaignSpec:
    """``[campaign]``."""

    name: str
    #: The base scenario, relative to the campaign file.
    base: str
    description: str = ""
    #: The rig configuration (relative to the campaign file; default: the CLI's --config,
    #: $RIG_CONFIG or config/rig.toml).
    config: str = ""
    #: The base scenario's duration changed for every cell (0: as it is).
    duration_s: float = num(0.0, **NON_NEGATIVE)


@dataclass(frozen=True)
class Cell:
    """One run of the grid: its axis values, and the complete scenario and rig overrides it runs."""

    index: int
    #: axis name -> value (as in the file) and its label in the results
    values: dict[str, Any]
    labels: dict[str, str]
    scenario: Scenario
    #: Dotted rig.toml keys -> values for this cell (the scenario's own overrides included).
    overrides: dict[str, Any]

    @property
    def seed(self) -> int:
        return self.scenario.scenario.seed

    @property
    def key(self) -> str:
        """``f=0.5 onset_s=2 law=smc``: stable, and the same on every machine."""
        return " ".join(f"{k}={v}" for k, v in self.labels.items())


@dataclass(frozen=True)
class Campaign:
    campaign: CampaignSpec
    axes: list[Axis] = num([])
    actions: list[Action] = num([])
    checks: list[Check] = num([])
    metrics: list[Metric] = num([])
    cells: list[dict[str, Any]] = num([])
    path: Path = field(default=Path(), metadata={"derived": True})
    base_path: Path = field(default=Path(), metadata={"derived": True})
    config_path: Path | None = field(default=None, metadata={"derived": True})

    @property
    def name(self) -> str:
        return self.campaign.name

    def _check(self, where: Where) -> None:
        if not self.axes:
            raise where.child("axes").error("at least one [[axes]] entry")
        names = [a.name for a in self.axes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise where.child("axes").error("", raw=f"axis {dup[0]!r} given twice")
        mnames = [m.name for m in self.metrics]
        clash = sorted(set(mnames) & (set(names) | {"cell", "verdict", "seed", "error", "checks_passed",
                                                     "failed_checks"}) | {n for n in mnames if mnames.count(n) > 1})
        if clash:
            raise where.child("metrics").error("", raw=f"metric name {clash[0]!r} is taken (an axis, a column or "
                                                       f"another metric)")
        for i, c in enumerate(self.cells):
            for k in c:
                if k not in names:
                    raise ConfigError(f"{where.file}: cells[{i}].{k}: unknown axis (expected one of {', '.join(names)})")

    def fingerprint(self) -> str:
        """A hash of what the cells run: the campaign file, its base scenario and the rig
        configuration (their texts: an edit of any of them makes another campaign)."""
        data = {"axes": [dataclasses.asdict(a) for a in self.axes], "cells": self.cells,
                "metrics": [dataclasses.asdict(m) for m in self.metrics],
                "base": self.base_path.read_text(encoding="utf-8"), "campaign": self.path.read_text(encoding="utf-8"),
                "config": self.config_path.read_text(encoding="utf-8") if self.config_path else ""}
        return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _read_toml(p: Path, what: str) -> dict[str, Any]:
    shown = display_path(p)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{shown}: no such {what} file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{shown}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{shown}: not valid TOML: {exc}") from None


def load_campaign(path: str | os.PathLike, config: str | os.PathLike | None = None) -> Campaign:
    """Read and check a campaign file and its base scenario. Errors name the file and the key.

    ``config``: the rig configuration when the file names none (default: $RIG_CONFIG or
    config/rig.toml)."""
    from rig.config import default_config_path
    from rig.scenario.spec import load_scenario

    p = Path(path)
    where = Where(display_path(p))
    data = _read_toml(p, "campaign")
    camp = load_dataclass(Campaign, data, where)
    base = (p.parent / camp.campaign.base).resolve()
    if not base.is_file():
        raise where.child("campaign").child("base").error("a scenario file (relative to the campaign file)",
                                                          camp.campaign.base)
    load_scenario(base)  # the base alone must be a valid scenario
    cfgp = (p.parent / camp.campaign.config).resolve() if camp.campaign.config else \
        Path(config).resolve() if config else default_config_path().resolve()
    if not cfgp.is_file():
        raise ConfigError(f"{where.file}: campaign.config: no such rig configuration {display_path(cfgp)}")
    return dataclasses.replace(camp, path=p, base_path=base, config_path=cfgp)


def _grid(camp: Campaign) -> list[dict[str, int]]:
    """The cells as axis name -> index of the value: the listed cells times the product of the
    axes they do not give, or the full product."""
    axes = camp.axes
    listed_axes = sorted({k for c in camp.cells for k in c}, key=[a.name for a in axes].index)
    free = [a for a in axes if a.name not in listed_axes]
    listed: list[dict[str, int]] = [{}]
    if camp.cells:
        listed = []
        w = Where(display_path(camp.path))
        for i, c in enumerate(camp.cells):
            one = {}
            for k, v in c.items():
                ax = next(a for a in axes if a.name == k)
                try:
                    one[k] = ax.points().index(v)
                except ValueError:
                    raise w.child("cells").child(i).child(k).error(f"one of the values of axis {k}", v) from None
            listed.append(one)
    out = []
    for base in listed:
        for combo in itertools.product(*[range(len(a.points())) for a in free]):
            cell = dict(base)
            cell.update({a.name: j for a, j in zip(free, combo)})
            out.append({a.name: cell[a.name] for a in axes if a.name in cell})
    return out


def _set(tree: dict[str, Any], parts: list[str], value: Any, scale: bool, what: str) -> None:
    """Set ``tree[parts...] = value`` (list indices as numbers; a scale multiplies what is there)."""
    node: Any = tree
    for i, p in enumerate(parts[:-1]):
        nxt = node[int(p)] if isinstance(node, list) and p.isdigit() and int(p) < len(node) else \
            node.get(p) if isinstance(node, dict) else None
        if nxt is None and isinstance(node, dict) and not scale:
            nxt = node[p] = {}
        if not isinstance(nxt, (dict, list)):
            raise KeyError(f"{'.'.join(parts[:i + 1])}: no table {p!r} in {what}")
        node = nxt
    last = parts[-1]
    if isinstance(node, list):
        if not (last.isdigit() and int(last) < len(node)):
            raise KeyError(f"{'.'.join(parts)}: no entry {last} in {what}")
        last = int(last)
    if scale:
        have = node[last] if isinstance(node, list) else node.get(last)
        if have is None:
            raise KeyError(f"{'.'.join(parts)}: nothing to scale in {what}")
        node[last] = _scaled(have, value, ".".join(parts))
    else:
        node[last] = value


def _scaled(have: Any, factor: Any, key: str) -> Any:
    if isinstance(factor, bool) or not isinstance(factor, (int, float)):
        raise TypeError(f"{key}: a scale factor must be a number, got {factor!r}")
    if isinstance(have, list):
        return [_scaled(h, factor, key) for h in have]
    if isinstance(have, bool) or not isinstance(have, (int, float)):
        raise TypeError(f"{key}: only numbers (and arrays of them) can be scaled, not {have!r}")
    return float(have) * float(factor)


@dataclass
class _Base:
    """The raw tables a cell is built from: the base scenario (with the campaign's actions and
    checks added), the rig configuration, and where errors point."""

    scenario: dict[str, Any]
    config: dict[str, Any]
    where: Where


def _base(camp: Campaign) -> _Base:
    from rig.processes import absolutise_paths

    sc = _read_toml(camp.base_path, "scenario")
    extra = _read_toml(camp.path, "campaign")
    sc.setdefault("actions", []).extend(copy.deepcopy(extra.get("actions", [])))
    sc.setdefault("checks", []).extend(copy.deepcopy(extra.get("checks", [])))
    sc["scenario"].pop("sweep", None)  # the campaign's axes take the place of a sweep
    if camp.campaign.duration_s:
        sc["scenario"]["duration_s"] = camp.campaign.duration_s
    cfg = absolutise_paths(_read_toml(camp.config_path, "rig configuration"), camp.config_path.parent)
    return _Base(sc, cfg, Where(display_path(camp.path)))


def _apply(base: _Base, camp: Campaign, choice: dict[str, int]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The raw scenario and the rig overrides of one cell (axis name -> value index)."""
    from rig.scenario.spec import apply_overrides

    sc = copy.deepcopy(base.scenario)
    overrides = dict(sc["scenario"].pop("overrides", {}))
    for i, ax in enumerate(camp.axes):
        if ax.name not in choice:
            continue
        v = ax.points()[choice[ax.name]]
        parts = ax.key.split(".")
        w = base.where.child("axes").child(i).child("key")
        try:
            if parts[0] == "actions":
                if len(parts) < 3 or not parts[1].isdigit() or int(parts[1]) >= len(sc["actions"]):
                    raise KeyError(f"no action {parts[1] if len(parts) > 1 else ''} with a field (the cell has "
                                   f"{len(sc['actions'])} actions: actions.0 .. actions.{len(sc['actions']) - 1})")
                _action_field(parts)
                _set(sc["actions"][int(parts[1])], parts[2:], copy.deepcopy(v), ax.scale, f"action {parts[1]}")
            elif parts[0] == "scenario":
                if len(parts) != 2 or parts[1] not in SCENARIO_KEYS:
                    raise KeyError(f"expected scenario.{' or scenario.'.join(SCENARIO_KEYS)}")
                _set(sc["scenario"], parts[1:], v, ax.scale, "[scenario]")
            else:
                dotted = ".".join(parts[1:])
                if not dotted:
                    raise KeyError("expected config.SECTION.KEY")
                if ax.scale:
                    cur = apply_overrides(base.config, overrides, w.file)
                    _set(cur, parts[1:], v, True, "the rig configuration")
                    node = cur
                    for p in parts[1:-1]:
                        node = node[int(p)] if isinstance(node, list) else node[p]
                    v = node[int(parts[-1])] if isinstance(node, list) else node[parts[-1]]
                overrides[dotted] = v
        except KeyError as exc:
            raise ConfigError(f"{w.file}: {w.key}: unknown axis key {ax.key!r}: {exc.args[0]}") from None
        except TypeError as exc:
            raise ConfigError(f"{w.file}: axes[{i}] ({ax.name}): {exc}") from None
    return sc, overrides


def _action_field(parts: list[str]) -> None:
    """``actions.N.FIELD[.SUB]`` names a field of an action (and of its fault), or KeyError."""
    import difflib

    from rig.scenario.spec import FaultAction

    for names, i in ((Action, 2), (FaultAction, 3)):
        if len(parts) <= i:
            return
        fields = [f.name for f in dataclasses.fields(names)]
        if parts[i] not in fields:
            close = difflib.get_close_matches(parts[i], fields, n=1)
            raise KeyError(f"no field {parts[i]!r} in {'an action' if i == 2 else 'a fault'}"
                           + (f" (did you mean {close[0]!r}?)" if close else f" (fields: {', '.join(fields)})"))
        if parts[2] != "fault":
            return


def expand(camp: Campaign) -> list[Cell]:
    """Every cell of the campaign, each checked as a scenario (its fault requests against the
    fault catalogue, its rig overrides against the configuration's sections)."""
    base = _base(camp)
    cells = []
    for n, choice in enumerate(_grid(camp)):
        raw, overrides = _apply(base, camp, choice)
        values = {a.name: a.points()[choice[a.name]] for a in camp.axes if a.name in choice}
        labels = {a.name: a.label(choice[a.name]) for a in camp.axes if a.name in choice}
        key = " ".join(f"{k}={v}" for k, v in labels.items())
        raw["scenario"]["name"] = f"{camp.name}[{key}]"
        try:
            sc = load_dataclass(Scenario, raw, base.where)
        except ConfigError as exc:
            raise _culprit(base, camp, choice, exc) from None
        cells.append(Cell(n, values, labels, dataclasses.replace(sc, path=camp.base_path), overrides))
    if not cells:
        raise base.where.child("cells").error("", raw="the grid has no cells")
    _check_configs(base, camp, cells)
    _check_faults(base, camp, cells)
    return cells


def _culprit(base: _Base, camp: Campaign, choice: dict[str, int], exc: ConfigError) -> ConfigError:
    """The error of a cell, named after the axis value that causes it."""
    for i, ax in enumerate(camp.axes):
        if ax.name not in choice:
            continue
        raw, _ = _apply(base, camp, {ax.name: choice[ax.name]})
        try:
            load_dataclass(Scenario, raw, base.where)
        except ConfigError as one:
            msg = str(one).removeprefix(f"{base.where.file}: ")
            where = base.where.child("axes").child(i)
            where = where.child("values").child(choice[ax.name]) if ax.values is not None else where.child("range")
            return ConfigError(f"{base.where.file}: {where.key} ({ax.name} = {ax.label(choice[ax.name])}, "
                               f"for {ax.key}): {msg}")
    return exc


def _check_configs(base: _Base, camp: Campaign, cells: list[Cell]) -> None:
    """Each distinct set of rig overrides makes a valid configuration."""
    from rig.config import load_config
    from rig.scenario.spec import apply_overrides

    seen: set[str] = set()
    for c in cells:
        k = json.dumps(c.overrides, sort_keys=True, default=str)
        if k in seen:
            continue
        seen.add(k)
        try:
            load_config(camp.config_path, data=apply_overrides(base.config, c.overrides, base.where.file))
        except ConfigError as exc:
            axes = [f"axes.{a.name} ({a.key})" for a in camp.axes if a.key.startswith("config.")]
            raise ConfigError(f"{base.where.file}: {', '.join(axes) or 'scenario.overrides'} = "
                              f"{json.dumps(c.overrides, default=str)}: {exc}") from None


def _check_faults(base: _Base, camp: Campaign, cells: list[Cell]) -> None:
    """Each distinct fault action is a request the fault catalogue takes."""
    from rig.config import load_config
    from rig.errors import RigError
    from rig.faults import catalogue_for_config

    cat = catalogue_for_config(load_config(camp.config_path, data=base.config))
    seen: set = set()
    for c in cells:
        for i, a in enumerate(c.scenario.actions):
            fa = a.fault
            if fa is None or fa in seen:
                continue
            seen.add(fa)
            try:
                cat.request(fa.name, fa.target, **fa.request_kwargs())
            except RigError as exc:
                raise ConfigError(f"{base.where.file}: cell {c.key}: actions[{i}].fault: {exc}") from None


def select(cells: list[Cell], text: str | None) -> list[Cell]:
    """``--cells 0-59,100,120-130``: the cells of those indices (all for None)."""
    if not text:
        return cells
    want: set[int] = set()
    for part in text.split(","):
        a, _, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b or a)
        except ValueError:
            raise ConfigError(f"--cells {text}: expected indices and ranges like 0-59,100, got {part!r}") from None
        if lo > hi or hi >= len(cells):
            raise ConfigError(f"--cells {text}: {part!r} is outside the campaign's cells 0-{len(cells) - 1}")
        want.update(range(lo, hi + 1))
    return [c for c in cells if c.index in want]


__all__ = ["Axis", "Campaign", "CampaignSpec", "Cell", "KEY_ROOTS", "METRIC_KINDS", "Metric", "Range", "expand",
           "load_campaign", "select", "value_label"]
