"""``rig demo``: the paper's HIL test on this rig, fault-free and with A8 locked in place.

It runs both Fig. 13 scenarios (config/scenarios/fig13-fault-free.toml and
fig13-a8-locked.toml) on the live rig (real processes on the embedded bus unless SocketCAN is
configured and present) and in lockstep, prints a table of this rig's HIL run, the lockstep run
and the paper's values, checks each run, and writes plots like Fig. 13 a/b, reports, JUnit XML,
JSON and the recordings to a results directory. It brings each rig up and tears it down.
Exit 0 when every check passes, 1 otherwise.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from rig import paths
from rig import scenario as scn
from rig.config import BACKENDS, PROJECT_ROOT

#: Fig. 13 of the paper: steady-state changes in % of design (Sec. 4).
PAPER = {
    "fig13-fault-free": {"wf": -1.71, "a8": 3.65, "a125": -5.46, "pi_t": 1.85, "nh": 0.0},
    "fig13-a8-locked": {"wf": 4.78, "a8": 0.0, "a125": -10.57, "pi_t": 1.85, "nh": 0.0},
}
SCENARIOS = ("fig13-fault-free", "fig13-a8-locked")
PLANTS = ("configured", "clm")
#: HIL and lockstep steady states must agree within this fraction of each value (or this many
#: % points for values near zero).
AGREE_FRAC = 0.05
AGREE_ABS_PCT = 0.1


def add_subparser(sub) -> None:
    p = sub.add_parser("demo", help="the paper's HIL test (Fig. 13): fault-free and A8 locked, HIL vs lockstep vs paper",
                       description=__doc__.split("\n\n", 1)[1] if __doc__ else None)
    p.add_argument("-o", "--out", default="results/demo", help="results directory (default: results/demo)")
    p.add_argument("--config", help="rig configuration (default: $RIG_CONFIG or config/rig.toml)")
    p.add_argument("--name", help="rig name for the live runs (default: demo-PID)")
    p.add_argument("--bus", metavar="BACKEND", choices=BACKENDS, help="override every bus backend (e.g. rigbus)")
    p.add_argument("--lockstep-only", action="store_true", help="skip the live HIL runs")
    p.add_argument("--plant", choices=PLANTS, default="configured",
                   help='the engine the plant runs: "configured" ([plant.engine] of the configuration, default), '
                        '"clm" (the component-level model, docs/clm.md; the table then shows the linear plant\'s '
                        'lockstep rows beside it)')
    p.set_defaults(func=main)


def agree(hil: float | None, ls: float | None) -> bool:
    if hil is None or ls is None:
        return False
    return abs(hil - ls) <= max(AGREE_FRAC * abs(ls), AGREE_ABS_PCT)


def table(results: dict[str, dict[str, scn.Result]], labels: dict[str, str] | None = None) -> list[str]:
    """The steady-state table; ``labels`` names extra modes of ``results`` (mode -> row label,
    e.g. the CLM plant's runs) shown after the usual rows."""
    keys = ("wf", "a8", "a125", "pi_t", "nh")
    head = f"{'case':<18}{'source':<16}" + "".join(f"{k:>9}" for k in ("ΔWf", "ΔA8", "ΔA125", "Δπt", "Δnh")) + "   settle"
    lines = ["Fig. 13 steady-state changes, % of design (mean of the last second minus the second before the step)",
             head, "-" * len(head)]
    for name in SCENARIOS:
        rows = [("paper (Fig. 13)", PAPER[name], None)]
        for mode, label in (("lockstep", "lockstep"), ("hil", "HIL (this rig)"), *(labels or {}).items()):
            r = results.get(name, {}).get(mode)
            if r is not None:
                rows.append((label, r.figures["steady_state_pct"], r.figures.get("pi_t_settling_time_s")))
        for i, (label, ss, st) in enumerate(rows):
            case = name.removeprefix("fig13-") if i == 0 else ""
            vals = "".join(f"{'n/a' if ss.get(k) is None else format(ss[k], '+.2f'):>9}" for k in keys)
            settle = "" if st is None and label.startswith("paper") else (f"   {st:.2f} s" if st is not None else "   not settled")
            lines.append(f"{case:<18}{label:<16}{vals}{settle}")
        lines.extend(_agree_line(results.get(name, {}), "hil", "lockstep"))
        lines.extend(_agree_line(results.get(name, {}), "clm-hil", "clm-lockstep"))
    return lines


def _agree_line(runs: dict, a: str, b: str) -> list[str]:
    """Whether the steady states of runs ``a`` and ``b`` agree within 5 % (none if either is missing)."""
    ra, rb = runs.get(a), runs.get(b)
    if not (ra and rb):
        return []
    ok = [k for k in ("wf", "a8", "a125") if agree(ra.figures["steady_state_pct"][k], rb.figures["steady_state_pct"][k])]
    verdict = "yes" if len(ok) == 3 else "no (" + ", ".join(k for k in ("wf", "a8", "a125") if k not in ok) + " differ)"
    label = "HIL vs lockstep" if (a, b) == ("hil", "lockstep") else "CLM HIL vs LS"
    return [f"{'':<18}{label:<16}  Wf, A8, A125 agree within 5 %: {verdict}"]


def main(args) -> int:
    from rig.signals import Signals

    with Signals(reraise=True):  # SIGTERM and SIGHUP stop the demo like Ctrl-C: each rig goes down, nothing is left
        return _main(args)


@dataclass(frozen=True)
class DemoRun:
    """One run of each case: ``key`` in the results, the configuration, lockstep or live, and
    its label in the plots."""

    key: str
    config: str | None
    lockstep: bool
    label: str


def demo_runs(args, out: Path) -> tuple[list[DemoRun], dict[str, str], tuple[str, str] | None]:
    """The runs for ``--plant``, the table's extra rows (key -> label), and the (HIL, lockstep)
    pair whose steady states must agree (None without HIL)."""
    live = not args.lockstep_only
    if args.plant == "clm":
        from nodes.plant.clm.engine import write_clm_config

        src = args.config or os.environ.get("RIG_CONFIG") or str(PROJECT_ROOT / "config" / "rig.toml")
        clm = str(write_clm_config(src, out / "rig-clm.toml"))
        runs = [DemoRun("lockstep", args.config, True, "linear lockstep"),
                DemoRun("clm-lockstep", clm, True, "CLM lockstep")]
        runs += [DemoRun("clm-hil", clm, False, "CLM HIL")] if live else []
        return runs, {"clm-lockstep": "CLM lockstep", "clm-hil": "CLM HIL"}, ("clm-hil", "clm-lockstep") if live else None
    runs = [DemoRun("lockstep", args.config, True, "lockstep")] + ([DemoRun("hil", args.config, False, "HIL")] if live else [])
    return runs, {}, ("hil", "lockstep") if live else None


def _main(args) -> int:
    t_start = time.monotonic()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, scn.Result]] = {}
    sdir = PROJECT_ROOT / "config" / "scenarios"
    runs, labels, pair = demo_runs(args, out)
    base = args.name or f"demo{os.getpid()}"
    all_results = []
    for name in SCENARIOS:
        sc = scn.load_scenario(sdir / f"{name}.toml")
        for run in runs:
            sub = out / name
            from rig.cli.run import run_one

            class A:  # the options run_one reads
                config = run.config
                name = paths.rig_name(f"{base}-{SCENARIOS.index(sc.name)}")
                attach = False
                bus = args.bus
                seed = None
                scratch = args.name is None  # demo-PID-N: its run directories go with the run

            res = run_one(sc, A, sub, lockstep=run.lockstep)
            results.setdefault(name, {})[run.key] = res
            all_results.append(res)
    _plots(results, runs, out)
    scn.write_json(all_results, out / "demo.json")
    scn.write_junit(all_results, out / "junit.xml")
    lines = table(results, labels)
    print()
    for line in lines:
        print(line)
    print()
    failed = [(r, c) for r in all_results for c in r.checks if not c.passed]
    agree_fail = []
    if pair is not None:
        for n in SCENARIOS:
            h, ln = results[n][pair[0]].figures["steady_state_pct"], results[n][pair[1]].figures["steady_state_pct"]
            agree_fail += [(n, k) for k in ("wf", "a8", "a125") if not agree(h[k], ln[k])]
    for r, c in failed:
        print(f"FAIL {r.scenario} ({r.mode}): {c.name}: measured {c.value}; expected {c.limit}")
    for n, k in agree_fail:
        print(f"FAIL {n}: HIL and lockstep steady-state {k} differ by more than 5 %")
    checks = sum(len(r.checks) for r in all_results)
    print(f"{checks - len(failed)}/{checks} checks passed; results in {out}/ (fig13.png, demo.json, junit.xml, "
          f"per-case reports and recordings); {time.monotonic() - t_start:.0f} s")
    (out / "table.txt").write_text("\n".join(lines) + "\n")
    return 0 if not failed and not agree_fail else 1


def _plots(results: dict[str, dict[str, scn.Result]], runs: list[DemoRun], out: Path) -> None:
    for name in SCENARIOS:
        traces = [(r.label, results[name][r.key].trace) for r in runs]
        p = scn.plot_runs(traces, out / f"{name}.png", title=f"Fig. 13 {name.removeprefix('fig13-')}: HIL vs lockstep",
                          fault_spans=scn.fault_spans(results[name][runs[0].key]))
        scn.write_report(list(results[name].values()), out / name, [p])
    # the overlay of both cases, like Fig. 13 a/b of the paper
    both = [(f"{n.removeprefix('fig13-')} {r.label}", results[n][r.key].trace) for n in SCENARIOS for r in runs]
    scn.plot_runs(both, out / "fig13.png", title="Fig. 13: fault-free and A8 locked (controlled a, control b)")
