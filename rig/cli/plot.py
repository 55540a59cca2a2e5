"""``rig plot FILE SIGNAL... -o out.png``: plot signals of a recording, decoded through the DBC.

    rig plot run.log DAQ_GASPATH.PI_T NH_PCT -o run.png
    rig plot run.blf ACT_A8_STATUS.POSITION CORE_DEMAND.A8_DEMAND -o a8.png

A signal is ``MSG.SIGNAL`` or a ``SIGNAL`` name found in one message only. Each recorded
channel is decoded with the DBC of the bus of that name (``--dbc FILE`` for other channels).
Fault intervals stamped in the recording (injection to clearance, or its duration) are shaded
and labelled on every axis; gaps (bus reconnects) are drawn as dashed lines. The events of a
.log or .mf4 are read from ``FILE.events.jsonl`` beside it (or from the .log's comment lines).
"""

from __future__ import annotations

import argparse
import difflib
import sys
from dataclasses import dataclass, field

from rig.cli import _buses
from rig.errors import RigError, UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("plot", help="plot recorded signals (DBC-decoded) with fault intervals shaded",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="a recording: .log, .asc, .blf (or .mf4)")
    p.add_argument("signals", nargs="+", metavar="SIGNAL", help="MSG.SIGNAL or SIGNAL")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png", help="PNG file to write")
    p.add_argument("--dbc", metavar="FILE", help="DBC for channels that are not buses of the rig")
    p.add_argument("--title", help="figure title (default: the file name)")
    _buses.add_rig_args(p)
    p.set_defaults(func=run)


@dataclass
class Series:
    """One signal to plot: where it comes from and what was read."""

    spec: str
    message: str
    signal: str
    unit: str
    dbs: list = field(default_factory=list)  # (channel, frame_id) pairs it is read from
    t: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)

    @property
    def label(self) -> str:
        return f"{self.message}.{self.signal}" + (f" [{self.unit}]" if self.unit else "")


def resolve_signal(spec: str, dbs: dict) -> tuple[str, str, str]:
    """(message, signal, unit) for ``MSG.SIGNAL`` or ``SIGNAL`` in the DBCs ``{channel: db}``."""
    msgs = {}
    for db in dbs.values():
        for m in db.messages:
            msgs.setdefault(m.name, m)
    if "." in spec:
        mname, _, sname = spec.partition(".")
        m = msgs.get(mname)
        if m is None:
            close = difflib.get_close_matches(mname, list(msgs), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UsageError(f"rig plot: {spec}: no message {mname!r} in the DBC{hint}")
        names = [s.name for s in m.signals]
        if sname not in names:
            close = difflib.get_close_matches(sname, names, n=1)
            hint = f" (did you mean '{mname}.{close[0]}'?)" if close else ""
            raise UsageError(f"rig plot: {spec}: message {mname} has no signal {sname!r}{hint}")
        return mname, sname, m.get_signal_by_name(sname).unit or ""
    hits = [(m.name, s) for m in msgs.values() for s in m.signals if s.name == spec]
    if len(hits) == 1:
        return hits[0][0], spec, hits[0][1].unit or ""
    if hits:
        raise UsageError(f"rig plot: signal {spec!r} is in {', '.join(h[0] for h in hits)}; "
                         f"write MSG.SIGNAL, e.g. {hits[0][0]}.{spec}")
    allnames = sorted({s.name for m in msgs.values() for s in m.signals} | {f"{m.name}.{s.name}" for m in msgs.values() for s in m.signals})
    close = difflib.get_close_matches(spec, allnames, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise UsageError(f"rig plot: no signal {spec!r} in the DBC{hint}")


def collect(rec, series: list[Series], dbs: dict) -> None:
    """Decode the wanted signals from the recording's frames into the series."""
    by_key: dict[tuple[str, int], list[tuple[Series, object]]] = {}
    for s in series:
        for ch, db in dbs.items():
            try:
                m = db.get_message_by_name(s.message)
            except KeyError:
                continue
            by_key.setdefault((ch, m.frame_id), []).append((s, m))
    for f in rec.frames:
        if f.is_error_frame or f.is_remote_frame:
            continue
        wanted = by_key.get((str(f.channel), f.arbitration_id))
        if not wanted:
            continue
        m = wanted[0][1]
        try:
            values = m.decode(bytes(f.data), decode_choices=False, scaling=True)
        except Exception:  # a corrupted frame: skipped, not plotted
            continue
        for s, _ in wanted:
            v = values.get(s.signal)
            if v is not None:
                s.t.append(f.timestamp)
                s.y.append(float(v))


@_buses.command("rig plot")
def run(args) -> int:
    from rig.dbc import load_dbc
    from rig.recorder import fault_intervals, read_recording

    if not args.output.lower().endswith(".png"):
        raise UsageError(f"rig plot: -o {args.output}: expected a .png file")
    rec = read_recording(args.file)
    if not rec.frames:
        raise UsageError(f"rig plot: {args.file}: the recording has no frames")
    cfg = None
    try:
        cfg, _ = _buses.load(args)
    except RigError:
        if not args.dbc:  # without a configuration, --dbc still decodes
            raise
    dbs = {}
    override = load_dbc(args.dbc) if args.dbc else None
    for ch in rec.channels:
        if cfg is not None and ch in cfg.bus:
            dbs[ch] = load_dbc(cfg.bus[ch].dbc_path)
        elif override is not None:
            dbs[ch] = override
    if not dbs:
        raise UsageError(f"rig plot: {args.file}: no channel is a bus of the rig ({', '.join(rec.channels)}); give --dbc FILE")
    series = []
    for spec in args.signals:
        mname, sname, unit = resolve_signal(spec, dbs)
        series.append(Series(spec, mname, sname, unit))
    collect(rec, series, dbs)
    empty = [s.spec for s in series if not s.t]
    if len(empty) == len(series):
        raise UsageError(f"rig plot: {args.file}: none of {', '.join(empty)} was found in the recording")
    t1 = rec.span()[1]
    t0 = min(f.timestamp for f in rec.frames)
    intervals = fault_intervals(rec.events, t1)
    gaps = [e for e in rec.events if e.kind == "gap"]
    out = plot(series, intervals, gaps, t0, args.output, args.title or str(args.file))
    print(f"wrote {out}: {len(series)} signals, {sum(len(s.t) for s in series)} points, "
          f"{len(intervals)} fault intervals" + (f" ({', '.join(empty)} not found)" if empty else ""),
          file=sys.stderr)
    return 0


def plot(series: list[Series], intervals, gaps, t0: float, path: str, title: str) -> str:
    """Draw the series (one axis each) with shaded fault intervals; write a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(series)
    fig, axes = plt.subplots(n, 1, sharex=True, figsize=(10, 1.2 + 2.0 * n), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (ax, s) in enumerate(zip(axes[:, 0], series)):
        ax.plot([t - t0 for t in s.t], s.y, lw=1.0, color=colors[i % len(colors)])
        ax.set_ylabel(s.label, fontsize=8)
        ax.grid(True, alpha=0.3)
        if not s.t:
            ax.text(0.5, 0.5, "not in the recording", transform=ax.transAxes, ha="center", va="center", color="0.5")
        for iv in intervals:
            ax.axvspan(iv.t0 - t0, iv.t1 - t0, color="tab:red", alpha=0.15, lw=0,
                       hatch="//" if iv.intermittent else None)
        for g in gaps:
            ax.axvline(g.t - t0, color="0.3", ls="--", lw=0.8)
    top = axes[0, 0]
    for iv in intervals:
        top.annotate(iv.label, xy=(iv.t0 - t0, 1.0), xycoords=("data", "axes fraction"), xytext=(2, 2),
                     textcoords="offset points", fontsize=7, color="tab:red", va="bottom")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
