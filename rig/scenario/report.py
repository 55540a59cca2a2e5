"""Scenario outputs: JSON, JUnit XML, the Markdown report and its plots.

The plot's panels are the profile's (:attr:`rig.profile.Profile.plot_panels`).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

from rig import profile
from rig.scenario.runner import Result
from rig.scenario.trace import Trace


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
    """One panel per quantity of the profile's plot panels (for the engine, the Fig. 13 layout), the
    runs overlaid and the fault spans shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = profile.load().plot_panels
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 11), sharex=True, squeeze=False)
    axes = axes[:, 0]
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
        keys = profile.load().steady_keys
        lines += ["", "Steady-state change (mean of the last second minus the second before the first setpoint), % of design:", "",
                  "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys),
                  "| " + " | ".join("" if ss.get(k) is None else f"{ss[k]:+.2f}" for k in keys) + " |", ""]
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


__all__ = ["fault_spans", "plot_runs", "write_json", "write_junit", "write_report"]
