"""A campaign's outputs: ``report.md`` with heatmaps (PNG) of every metric and of the pass/fail map
over every pair of axes, JUnit XML with one test case per cell, and a JSON summary.

Over a pair of axes a heatmap shows, in each of its squares, the mean of the metric over the
cells that share those two values (all values of the other axes), and the pass map the fraction
of those cells that passed. Where the profile's theory gives a tolerance band for a fault's
value (:attr:`rig.profile.Profile.fault_tolerance`; for the engine Theorem 2's eq. 27 bound on
an A8 loss of effectiveness), the band's edges are drawn across the axis of that value, so that
the measured tolerance region can be set beside the theory's.
"""

from __future__ import annotations

import itertools
import json
import math
import textwrap
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rig import profile
from rig.campaign.results import ResultsDir
from rig.campaign.runner import Summary
from rig.campaign.spec import Axis, Campaign, Cell


@dataclass(frozen=True)
class Band:
    """A theory's tolerance band on one axis (the axis of a fault's value)."""

    axis: str
    lo: float
    hi: float
    label: str


def theory_bands(camp: Campaign, cells: list[Cell]) -> list[Band]:
    """The profile's tolerance bands of the axes over a fault action's ``value`` (computed for the
    first cell: the band depends on the configuration and the F-hat, not on the fault's value)."""
    from rig.campaign.cell import config_for

    out = []
    prof = profile.load()
    for ax in camp.axes:
        parts = ax.key.split(".")
        if not (len(parts) == 4 and parts[0] == "actions" and parts[2] == "fault" and parts[3] == "value"):
            continue
        if not all(isinstance(v, (int, float)) for v in ax.points()) or not cells:
            continue
        c = cells[0]
        cfg = config_for(str(camp.config_path), json.dumps(c.overrides, sort_keys=True))
        tol = prof.fault_tolerance(cfg, c.scenario, int(parts[1]))
        if tol is not None:
            out.append(Band(ax.name, tol.lo, tol.hi, tol.label))
    return out


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def _grid(rd: ResultsDir, want: set[int], a: Axis, b: Axis, column: str | None):
    """The matrix over axes a (rows) and b (columns): the mean of ``column`` (None: the fraction
    of cells passed) over the cells sharing each pair of values; NaN where there is none."""
    import numpy as np

    la = [a.label(i) for i in range(len(a.points()))]
    lb = [b.label(i) for i in range(len(b.points()))]
    s = np.zeros((len(la), len(lb)))
    n = np.zeros((len(la), len(lb)))
    for i, r in rd.rows.items():
        if i not in want or r.verdict == "error":
            continue
        try:
            ia, ib = la.index(r.fields[a.name]), lb.index(r.fields[b.name])
        except ValueError:
            continue
        v = float(r.verdict == "pass") if column is None else _number(r.fields[column])
        if math.isnan(v):
            continue
        s[ia, ib] += v
        n[ia, ib] += 1
    with np.errstate(invalid="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan), la, lb


def _position(ax: Axis, value: float) -> float | None:
    """Where a value lies on an axis drawn at its value indices (None: off the axis, or the values
    are not monotonic)."""
    import numpy as np

    pts = [float(v) for v in ax.points()]
    idx = list(range(len(pts)))
    if not min(pts) <= value <= max(pts):
        return None  # off the axis: not drawn at its end as if it were there
    if all(x < y for x, y in zip(pts, pts[1:])):
        return float(np.interp(value, pts, idx))
    if all(x > y for x, y in zip(pts, pts[1:])):
        return float(np.interp(value, pts[::-1], idx[::-1]))
    return None


def heatmap(path: Path, m, a: Axis, b: Axis, la, lb, title: str, bands: list[Band], passmap: bool) -> Path:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = min(16.0, max(5.5, 3.0 + 0.45 * len(lb)))
    h = min(16.0, 2.5 + 0.35 * len(la))
    fig, axp = plt.subplots(figsize=(w, h))
    im = axp.imshow(m, aspect="auto", origin="lower", cmap="RdYlGn" if passmap else "viridis",
                    vmin=0.0 if passmap else None, vmax=1.0 if passmap else None, interpolation="nearest")
    fig.colorbar(im, ax=axp, label="fraction passed" if passmap else title)
    axp.set_yticks(range(len(la)), la, fontsize=7)
    axp.set_xticks(range(len(lb)), lb, fontsize=7, rotation=90 if max(map(len, lb), default=0) > 4 else 0)
    axp.set_ylabel(a.name)
    axp.set_xlabel(b.name)
    if m.size <= 300:
        for (i, j), v in np.ndenumerate(m):
            if not math.isnan(v):
                axp.text(j, i, f"{v:.2g}", ha="center", va="center", fontsize=6, color="black" if passmap else "white")
    for band in bands:
        for edge in (band.lo, band.hi):
            if band.axis == a.name and (p := _position(a, edge)) is not None:
                axp.axhline(p, color="magenta", ls="--", lw=1.5)
            if band.axis == b.name and (p := _position(b, edge)) is not None:
                axp.axvline(p, color="magenta", ls="--", lw=1.5)
    drawn = [bd.label for bd in bands if bd.axis in (a.name, b.name)]
    text = title + ("\n" + "; ".join(drawn) + " (dashed)" if drawn else "")
    axp.set_title("\n".join(textwrap.fill(t, int(w * 10)) for t in text.split("\n")), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_report(camp: Campaign, cells: list[Cell], selected: list[Cell], rd: ResultsDir, summ: Summary) -> Path:
    """``report.md`` and its heatmaps in the results directory."""
    want = {c.index for c in selected}
    axes = [a for a in camp.axes if len(a.points()) > 1]
    bands = theory_bands(camp, selected)
    pics: list[tuple[str, Path]] = []
    for a, b in itertools.combinations(axes, 2):
        for col, title in [(None, "pass/fail")] + [(m.name, f"{m.name} ({m.kind} {m.signal or ', '.join(m.signals)})")
                                                   for m in camp.metrics]:
            grid, la, lb = _grid(rd, want, a, b, col)
            name = f"heatmap-{col or 'pass'}-{a.name}-{b.name}.png"
            heatmap(rd.dir / name, grid, a, b, la, lb, title, bands, col is None)
            pics.append((f"{col or 'pass/fail'} over {a.name} x {b.name}", rd.dir / name))
    lines = [f"# Campaign report: {camp.name}", "", camp.campaign.description, "", summ.line(), "",
             "| axis | key | values |", "|---|---|---|"]
    for a in camp.axes:
        lab = [a.label(i) for i in range(len(a.points()))]
        lines.append(f"| {a.name} | `{a.key}`{' (scale)' if a.scale else ''} | {', '.join(lab[:12])}"
                     f"{f' ... ({len(lab)} values)' if len(lab) > 12 else ''} |")
    lines += ["", f"Base scenario: `{camp.base_path.name}`; each heatmap square is the mean over the other axes "
                  "(the pass/fail map: the fraction of its cells that passed; cells in error left out).", ""]
    for bd in bands:
        lines += [f"Theory on axis {bd.axis}: {bd.label}: the goal is guaranteed for {bd.axis} in "
                  f"[{bd.lo:.3f}, {bd.hi:.3f}] (dashed lines).", ""]
    for title, p in pics:
        lines += [f"## {title}", "", f"![{title}]({p.name})", ""]
    bad = [rd.rows[i] for i in sorted(rd.rows) if i in want and rd.rows[i].verdict != "pass"]
    if bad:
        lines += [f"## Cells not passed ({len(bad)})", "", "| cell | key | verdict | failed checks / error |",
                  "|---|---|---|---|"]
        for r in bad[:200]:
            lines.append(f"| {r.cell} | {r.fields['key']} | {r.verdict} | "
                         f"{r.fields['error'] or r.fields['failed_checks']} |")
        if len(bad) > 200:
            lines.append(f"| ... | {len(bad) - 200} more in results.csv | | |")
    path = rd.dir / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_junit(camp: Campaign, selected: list[Cell], rd: ResultsDir, path: Path) -> None:
    """One test suite, one test case per cell: a failure names its failed checks with their
    measured values, an error its reason."""
    want = [c.index for c in selected if c.index in rd.rows]
    details = rd.details()
    rows = [rd.rows[i] for i in want]
    suite_attrs = {"name": f"campaign.{camp.name}", "tests": str(len(rows)),
                   "failures": str(sum(r.verdict == "fail" for r in rows)),
                   "errors": str(sum(r.verdict == "error" for r in rows)),
                   "time": f"{sum(_number(r.fields['run_wall_s']) for r in rows):.3f}"}
    suites = ET.Element("testsuites")
    s = ET.SubElement(suites, "testsuite", **suite_attrs)
    for r in rows:
        tc = ET.SubElement(s, "testcase", classname=f"campaign.{camp.name}", name=f"cell {r.cell}: {r.fields['key']}",
                           time=r.fields["run_wall_s"] or "0")
        checks = details.get(r.cell, {}).get("checks", [])
        if r.verdict == "error":
            e = ET.SubElement(tc, "error", message=r.fields["error"][:500])
            e.text = r.fields["error"]
        elif r.verdict == "fail":
            failed = [c for c in checks if not c["passed"]]
            f = ET.SubElement(tc, "failure", message=f"failed: {r.fields['failed_checks']}"[:500])
            f.text = "\n".join(f"{c['name']}: measured {c['value']}; expected {c['limit']}" for c in failed) \
                or r.fields["failed_checks"]
        so = ET.SubElement(tc, "system-out")
        so.text = "\n".join(f"{m.name} = {r.fields[m.name] or 'n/a'}" for m in camp.metrics)
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(suites).write(path, encoding="utf-8", xml_declaration=True)


def write_json(camp: Campaign, selected: list[Cell], rd: ResultsDir, summ: Summary, path: Path) -> None:
    data: dict[str, Any] = {"summary": {**asdict(summ), "cells_per_s": round(summ.cells_per_s, 4)},
                            "results": str(rd.csv_path),
                            "cells": [rd.rows[c.index].fields for c in selected if c.index in rd.rows]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1) + "\n")


__all__ = ["Band", "heatmap", "theory_bands", "write_json", "write_junit", "write_report"]
