"""Running a scenario: its actions in time on a driver, then its checks and figures.

>>> from rig.scenario.spec import Action
>>> action_signals(Action(at_s=0.0, mark="start"))
[]
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Callable

from rig import profile
from rig.scenario.checks import CheckResult, compute_figures, evaluate
from rig.scenario.drivers import Driver
from rig.scenario.spec import Action, Scenario
from rig.scenario.trace import Trace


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



def action_signals(a: Action) -> list[dict[str, float]]:
    """The command frames of a ``setpoint``, ``law`` or ``fhat`` action (the profile's encoding,
    :attr:`rig.profile.Commands.encode`); none for the other actions."""
    kind = a.kind()
    if kind not in ("setpoint", "law", "fhat"):
        return []
    return profile.load().commands.encode(kind, getattr(a, kind))


def run(sc: Scenario, driver: Driver, *, progress: Callable[[float, float, str], None] | None = None) -> Result:
    """Run a scenario on a driver and evaluate its checks."""
    wall0 = time.monotonic()
    done: list[dict] = []
    try:
        driver.start()  # (inside: a Ctrl-C half way through starting still stops what started)
        m0 = driver.metrics()
        d = sc.scenario.duration_s
        for a in sorted(sc.actions, key=lambda a: a.at_s):
            _advance(driver, a.at_s, d, progress)
            t = driver.now()
            kind = a.kind()
            if kind in ("setpoint", "law", "fhat"):
                n0 = len(getattr(driver, "answers", []))
                for s in action_signals(a):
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


__all__ = ["Result", "action_signals", "run"]
