"""``rig run SCENARIO.toml``: a scripted run with checks, JUnit XML, JSON and a report.

``rig run SCENARIO.toml [--lockstep] [--junit FILE] [--report DIR] [--json FILE]``

Without ``--lockstep`` the scenario runs on the live rig: it is brought up (``rig up``) under a
name of its own unless ``--attach`` names a running one, recorded on every bus, and brought down
at the end. With ``--lockstep`` the same node objects run in one process in simulated time.
Exit 0 when every check passes, 1 when one fails, 2 on bad input.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from rig import paths, profile
from rig import scenario as scn
from rig.config import BACKENDS


class ProgressLine:
    """``[name hil] 3.2/8.0 s [#####.....]`` on stderr, refreshed a few times a second."""

    def __init__(self, label: str, stream=sys.stderr):
        self.label = label
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._last = 0.0
        self._shown = False

    def __call__(self, t: float, total: float, mode: str) -> None:
        now = time.monotonic()
        if now - self._last < (0.2 if self.tty else 2.0) and t < total:
            return
        self._last = now
        frac = max(0.0, min(1.0, t / total if total else 1.0))
        bar = "#" * int(frac * 20) + "." * (20 - int(frac * 20))
        text = f"[{self.label} {mode}] {t:5.1f}/{total:.1f} s [{bar}]"
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
            self._shown = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def done(self, text: str) -> None:
        if self.tty and self._shown:
            self.stream.write("\r\x1b[K")
        self.stream.write(text + "\n")
        self.stream.flush()


def add_subparser(sub) -> None:
    p = sub.add_parser("run", help="run a scenario (timed actions and checks) live or in lockstep",
                       description=__doc__.split("\n\n", 1)[1] if __doc__ else None)
    p.add_argument("scenario", help="scenario file (config/scenarios/*.toml)")
    p.add_argument("--lockstep", action="store_true", help="run in simulated time, in one process")
    p.add_argument("--junit", metavar="FILE", help="write JUnit XML")
    p.add_argument("--report", metavar="DIR", help="write a Markdown report with plots and the recording")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--config", help="rig configuration (default: $RIG_CONFIG or config/rig.toml)")
    p.add_argument("--name", help="rig name for the live run (default: a fresh name per run)")
    p.add_argument("--attach", action="store_true", help="run on the rig --name that is already up")
    p.add_argument("--bus", metavar="BACKEND", choices=BACKENDS, help="override every bus backend for the live run")
    p.add_argument("--seed", type=int, help="override [scenario].seed (lockstep)")
    p.set_defaults(func=main)


def run_one(sc: scn.Scenario, args, out_dir: Path | None, lockstep: bool) -> scn.Result:
    # (a run directory only for a generated configuration: a plain run leaves none behind)
    scratch_dir = out_dir or Path(paths.run_dir(create=bool(sc.scenario.overrides))) / "scenario" / sc.name
    cfg = scn.scenario_config(sc, args.config, scratch_dir)
    rec = (out_dir / f"{'lockstep' if lockstep else 'hil'}-{sc.scenario.record}") if out_dir else None
    prog = ProgressLine(sc.name)
    if lockstep:
        seed = args.seed if getattr(args, "seed", None) is not None else sc.scenario.seed
        drv: scn.Driver = scn.LockstepDriver(cfg, seed=seed, record=rec)
    else:
        rig = getattr(args, "name", None)
        # a rig named for this run alone leaves no run directory (its logs go to the report)
        scratch = getattr(args, "scratch", not rig)
        if not rig:
            rig = paths.rig_name(None) + "-run" if getattr(args, "attach", False) else f"run{os.getpid()}"
        drv = scn.LiveDriver(cfg, paths.rig_name(rig), record=rec, attach=getattr(args, "attach", False),
                             bus=getattr(args, "bus", None), scratch=scratch,
                             keep_logs=out_dir / "hil-logs" if out_dir else None)
    res = scn.run(sc, drv, progress=prog)
    prog.done(f"[{sc.name} {res.mode}] {'PASSED' if res.passed else 'FAILED'} "
              f"({sum(c.passed for c in res.checks)}/{len(res.checks)} checks, {res.wall_s:.1f} s)")
    return res


def print_result(res: scn.Result, out=sys.stdout) -> None:
    print(f"{res.scenario} ({res.mode}): {'PASSED' if res.passed else 'FAILED'}", file=out)
    for c in res.checks:
        print(f"  {'pass' if c.passed else 'FAIL'}  {c.name}: measured {c.value}; expected {c.limit}", file=out)
    ss = res.figures.get("steady_state_pct", {})
    print("  steady-state change, % of design: " +
          ", ".join(f"{k} {'n/a' if ss.get(k) is None else format(ss[k], '+.2f')}" for k in profile.load().steady_keys), file=out)


def main(args) -> int:
    from rig.signals import Signals

    with Signals(reraise=True):  # SIGTERM and SIGHUP stop the run like Ctrl-C: the rig goes down, nothing is left
        return _main(args)


def _main(args) -> int:
    sc = scn.load_scenario(args.scenario)
    out_dir = Path(args.report) if args.report else None
    results = []
    for one in sc.expand():
        sub = out_dir / one.name.replace("[", "_").replace("]", "").replace("=", "") if out_dir and len(sc.expand()) > 1 else out_dir
        res = run_one(one, args, sub, args.lockstep)
        print_result(res)
        results.append(res)
        if sub is not None:
            plot = scn.plot_runs([(res.mode, res.trace)], sub / f"{one.name.split('[')[0]}-{res.mode}.png",
                                 title=f"{one.name} ({res.mode})", fault_spans=scn.fault_spans(res))
            scn.write_report([res], sub, [plot])
    if args.json:
        scn.write_json(results, Path(args.json))
    if args.junit:
        scn.write_junit(results, Path(args.junit))
    return 0 if all(r.passed for r in results) else 1
