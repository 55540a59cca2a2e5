"""``rig trace``: the kernel's record of who held the CPUs, beside the nodes' own events.

::

    rig trace [--name RIG] [--config FILE] [--seconds S] [-o FILE.json] [--png FILE.png] [--explain] [--json]

Records the scheduler's ``sched_switch`` and ``sched_wakeup`` on every CPU (a tracefs instance
of its own, removed at the end), each node's marks (REF, Tx trigger, send, step, lost slot, late
step; :mod:`rig.runtime.tracemark`) and a host probe per CPU (SCHED_FIFO 99, 1 kHz, marks its
wake-ups more than 100 us late) for S seconds (default 5; Ctrl-C ends it early). Root is needed.

``-o FILE.json`` writes the Chrome Trace Event Format, which ui.perfetto.dev and chrome://tracing
open: a track per CPU (who ran), per rig process (when it ran, where), per node (steps, slots,
lost slots, late steps, REFs), and the bus's Tx enable windows. ``--png FILE.png`` draws the
basic cycle of the worst lost slot. ``--explain`` prints one line per lost slot: what held each
CPU in its Tx enable window, and the cause: ``rig`` (another process of the rig, named),
``other`` (a process outside the rig, named), ``host`` (a probe saw the machine take the CPU),
``kernel`` (``rt-throttling``: the node was left runnable on an idle CPU), ``self`` (the node was
busy, or not waiting for a CPU); the late steps per node and cause; a
summary (the rule: :mod:`rig.trace.explain`). ``--json`` prints that as one JSON object:
``{"seconds", "lost_slots": [{"node", "window", "cycle", "t", "late_us", "cause", "occupants":
[{"cpu", "name", "pid", "us"}]}], "late_steps", "summary": {"lost", "by_cause"}, "steal_ms":
{"cpuN": ms}}``; ``steal_ms`` is the steal time ``/proc/stat`` counted on each CPU while
recording (a note says it too when there was any).

No tracefs, not root, or a rig that is not up: one ``error:`` line, exit 2 (``$RIG_TRACEFS``
names another tracefs mount).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rig.errors import UsageError


def _epilog() -> str:
    """The docstring's paragraphs after the usage block (argparse prints the usage itself)."""
    paras = __doc__.split("\n\n")[1:]
    return "\n\n".join(p for p in paras if p.strip() != "::" and not p.lstrip().startswith("rig trace ["))


def add_subparser(sub) -> None:
    p = sub.add_parser("trace", help="record who held the CPUs beside the nodes' own events; explain lost slots",
                       description=__doc__.split("\n\n")[0], epilog=_epilog(),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", metavar="RIG", help="rig name (default: $RIG_NAME, else [rig].name, else 'default')")
    p.add_argument("--config", metavar="FILE", help="configuration file, for its [rig] table (name, run_root)")
    p.add_argument("--seconds", type=float, default=5.0, metavar="S", help="how long to record (default 5)")
    p.add_argument("-o", "--output", metavar="FILE.json", help="write the Chrome Trace Event Format (Perfetto)")
    p.add_argument("--png", metavar="FILE.png", help="draw the basic cycle of the worst lost slot")
    p.add_argument("--explain", action="store_true", help="what held the CPUs in each lost slot's Tx enable window")
    p.add_argument("--json", action="store_true", help="print the explanation as one JSON object")
    p.add_argument("--no-probe", action="store_true", help="no host probes (then no cause is 'host')")
    p.set_defaults(func=run_trace)


def _out_path(value: str | None, flag: str) -> Path | None:
    if value is None:
        return None
    p = Path(value)
    if not p.parent.is_dir():
        raise UsageError(f"rig trace {flag} {value}: directory {p.parent} does not exist")
    return p


class _Status:
    """A live status line on stderr while recording, when stderr is a terminal."""

    def __init__(self, stream=None):
        self.stream = stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.shown = False

    def tick(self, elapsed: float, seconds: float, events) -> None:
        if self.tty:
            self.stream.write(f"\rrig trace: recording {elapsed:4.1f}/{seconds:g} s, {events()} events in the buffers ")
            self.stream.flush()
            self.shown = True

    def say(self, text: str) -> None:
        if self.tty:
            self.stream.write(f"\r\033[K{text}")
            self.stream.flush()
            self.shown = True

    def clear(self) -> None:
        if self.shown:
            self.stream.write("\r\033[K")
            self.stream.flush()
            self.shown = False


def run_trace(args) -> int:
    from rig.rundir import RunDir
    from rig.trace.chrome import chrome_trace
    from rig.trace.explain import explain, render
    from rig.trace.record import record
    from rig.trace.timeline import Timeline

    out_json = _out_path(args.output, "-o")
    out_png = _out_path(args.png, "--png")
    rd = RunDir.find(args.name, args.config)
    status = _Status()
    try:
        rec = record(rd, args.seconds, probes=not args.no_probe, tick=status.tick, say=status.say)
        status.say("rig trace: explaining ...")
        tl = Timeline(rec)
        ex = explain(tl)
    finally:
        status.clear()
    info = sys.stderr if args.json else sys.stdout
    if out_json is not None:
        doc = chrome_trace(tl, ex)
        out_json.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
        print(f"wrote {out_json} ({len(doc['traceEvents'])} events; open it in ui.perfetto.dev)", file=info)
    if out_png is not None:
        from rig.trace.figure import draw_cycle

        draw_cycle(tl, ex, out_png)
        print(f"wrote {out_png}", file=info)
    if args.json:
        print(json.dumps(ex.as_json(), indent=1))
    elif args.explain:
        print(render(ex))
    else:
        print(headline(tl, ex))
        for n in ex.notes:
            print(f"note: {n}")
    return 0


def headline(tl, ex) -> str:
    """What ``rig trace`` without ``--explain`` prints."""
    p = tl.rec.parsed
    s = ex.summary()
    causes = ", ".join(f"{k} {v}" for k, v in s["by_cause"].items())
    return (f'rig "{tl.rec.rig}": {tl.rec.seconds:g} s on {len(tl.rec.cpus)} CPUs: {len(p.switches)} switches, '
            f"{len(p.wakeups)} wake-ups, {len(p.marks)} marks from {len(tl.nodes)} nodes, {len(p.probes)} probe "
            f"stalls; {s['lost']} lost slots{f' ({causes})' if causes else ''}, {s['late_steps']} late steps "
            f"(--explain for each)")
