"""``rig sim FIGURE [--json] [-o DIR]``: the paper's Section 3 offline (figures 4-11).

Runs :mod:`nodes.core.sim` with the configured [controller], writes ``DIR/FIGURE.png`` laid out
like the paper's figure, and prints a table of key figures (or, with ``--json``, the shape
``{"figure", "law", "allocation", "cases": [{"f", "fhat", "settling_time_s", "u_cmd_ss",
"u_applied_ss", "nh_max_abs", "outside_eq27", ...}], "reconstruction_rms"}``; fig4 only has
``reconstruction_rms``). ``all`` runs every figure. Progress goes to stderr; values are
normalised (one unit = 18.5 % of the design value).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from rig.config import load_config
from rig.errors import UsageError

FIGURE_CHOICES = ("fig4", "fig5", "fig6", "fig7", "fig8", "fig9", "fig10", "fig11", "all")


def add_subparser(sub) -> None:
    p = sub.add_parser("sim", help="reproduce the paper's figures 4-11 offline (PNG + key figures)")
    p.add_argument("figure", metavar="FIGURE", help="fig4 .. fig11, or all")
    p.add_argument("--json", action="store_true", help="print the key figures as JSON")
    p.add_argument("-o", "--output", metavar="DIR", default=".", help="directory for FIGURE.png (default: .)")
    p.add_argument("--config", metavar="FILE", help="configuration file (default: config/rig.toml)")
    p.add_argument("--allocation", choices=("eq34", "min_effort"), help="allocation (default: [controller].allocation)")
    p.add_argument("--dt-ms", type=float, default=1.0, metavar="MS", help="simulation and controller step (default 1 ms)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def _fmt_case(c: dict) -> str:
    def v(x):
        return "[" + ", ".join(f"{a:+.4f}" for a in x) + "]"

    st = "never" if c["settling_time_s"] is None else f"{c['settling_time_s']:.3f}"
    o27 = {True: "outside", False: "inside", None: "-"}[c["outside_eq27"]]
    return (f"  F={v(c['f'])} F-hat={v(c['fhat'])} settle={st:>6} s  u_cmd_ss={v(c['u_cmd_ss'])} "
            f"u_applied_ss={v(c['u_applied_ss'])} |nh|max={c['nh_max_abs']:.4f} eq27={o27}")


def run(args) -> int:
    from nodes.core import sim
    from nodes.core.figures import plot

    fig = args.figure.lower()
    if fig not in FIGURE_CHOICES:
        raise UsageError(f"sim: FIGURE: expected one of {', '.join(FIGURE_CHOICES)}, got {args.figure!r}")
    if not 0.01 <= args.dt_ms <= 10.0:
        raise UsageError(f"sim: --dt-ms: expected a step between 0.01 and 10 ms, got {args.dt_ms}")
    cfg = load_config(args.config)
    params = cfg.controller
    if args.allocation:
        params = dataclasses.replace(params, allocation=args.allocation)
    out_dir = Path(args.output)
    figs = list(sim.FIGURES) if fig == "all" else [fig]
    quiet = args.quiet

    def progress(msg: str) -> None:
        if not quiet:
            print(msg, file=sys.stderr, flush=True)

    cache: dict[tuple, object] = {}
    results = []
    for f in figs:
        t0 = time.monotonic()
        key = sim.FIGURE_SETUP[f]
        res = cache.get(key)
        if res is None:
            res = sim.simulate(f, params, dt=args.dt_ms / 1000.0, progress=progress)
            cache[key] = res
        res = dataclasses.replace(res, figure=f)
        if hasattr(cache[key], "full"):
            res.full = cache[key].full  # type: ignore[attr-defined]
        png = plot(res, out_dir / f"{f}.png")
        progress(f"{f}: wrote {png} ({time.monotonic() - t0:.1f} s)")
        results.append(res)
    if args.json:
        payload = [r.to_json() for r in results]
        print(json.dumps(payload[0] if len(payload) == 1 else payload))
        return 0
    for r in results:
        head = f"{r.figure}: law {r.law}" + (f", allocation {r.allocation}" if r.allocation else "")
        print(head + f" (normalised units; 1 unit = {params.norm_unit_pct:g} % of design)")
        for c in r.cases:
            print(_fmt_case(c.summary))
        if r.reconstruction_rms is not None:
            print(f"  reconstruction error, from {sim.FIG4_SETTLE_S} s after each step: rms {r.reconstruction_rms:.2e}, "
                  f"max {r.reconstruction_max_abs:.2e}")
    return 0
