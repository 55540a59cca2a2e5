"""``rig record FILE [BUS ...] [--duration S]``: record buses to a file, format by suffix.

    rig record run.log                 every bus of the rig, candump -L format
    rig record run.blf dcs --duration 10
    rig record run.asc dcs harness
    rig record run.mf4                 ASAM MDF 4 bus logging (needs asammdf: pip install -e '.[mdf]')

``.log`` is exactly what ``candump -L`` writes, frame lines only (canplayer, log2asc,
python-can's ``can.LogReader`` and ``can.player``, and ``cantools decode`` read it); the rig's
events (start, stop, fault injections and clearances from TEST_CMD frames, gaps, marks) go
beside it to ``run.events.jsonl``, one JSON object per line with the frames' timestamps, or,
with ``--events-inline``, into the .log as ``# (T) rig ...`` comment lines (can-utils skips
them, python-can's reader does not). ``.asc`` and ``.blf`` hold their events as event lines and
markers; ``.mf4`` (CAN_DataFrame bus logging, as python-can's MF4 writer makes it) has its
events in ``run.events.jsonl``. A bus reconnect (a broker restart) is stamped as a gap. The file
is flushed every 0.5 s and closed cleanly on Ctrl-C or SIGTERM; a killed recorder leaves a
.log, .asc or .blf readable up to its last flush (an .mf4 is written when the recording stops).
A status line on stderr shows frames, rate and elapsed time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from rig.cli import _buses
from rig.errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("record", help="record buses to .log/.asc/.blf/.mf4 with fault stamps",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="output file: .log, .asc, .blf or .mf4")
    p.add_argument("buses", nargs="*", metavar="BUS", help="buses or SocketCAN interfaces (default: all buses)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("-n", dest="count", type=int, metavar="COUNT", help="stop after COUNT frames")
    p.add_argument("--flush-interval", type=float, default=0.5, metavar="S", help="flush to disk this often (default 0.5 s)")
    p.add_argument("--events-inline", action="store_true",
                   help="write the events into the .log as '# (T) rig ...' comment lines, not beside it in FILE.events.jsonl")
    p.add_argument("-q", "--quiet", action="store_true", help="no status line")
    p.add_argument("--wait", action="store_true",
                   help="watch the embedded bus even when the rig is not up yet (no 'not up' error)")
    _buses.add_rig_args(p)
    p.set_defaults(func=run)


def _check_args(args) -> None:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"rig record: --duration: expected seconds > 0, got {args.duration:g}")
    if args.count is not None and args.count < 1:
        raise UsageError(f"rig record: -n: expected a count >= 1, got {args.count}")
    if not (math.isfinite(args.flush_interval) and args.flush_interval >= 0):
        raise UsageError(f"rig record: --flush-interval: expected seconds >= 0, got {args.flush_interval:g}")
    if args.events_inline and not str(args.file).lower().endswith(".log"):
        raise UsageError(f"rig record: --events-inline: only for a .log file, got {args.file} (.asc and .blf always "
                         f"hold their events, .mf4 has them in FILE.events.jsonl)")


def _targets(args, cfg, rig) -> list:
    """The buses to record (default: all), each checked to be up unless --wait."""
    names = args.buses or list(cfg.bus)
    targets = [_buses.resolve(n, cfg, rig) for n in names]
    if not args.wait:
        for t in targets:
            _buses.check_up(t, cfg.rig.run_root, hint=", or add --wait to record it coming up")
    return targets


class _GapWatch:
    """Stamps a gap in the recording for each bus reconnect and each receive outage."""

    def __init__(self, buses: list) -> None:
        self.seen_reconnects = {n: _buses.reconnect_count(b) for n, b in buses}
        self.seen_gaps = {n: len(getattr(b, "gaps", None) or ()) for n, b in buses}
        self.rx_errors = {n: 0 for n, _ in buses}
        self.failing = {n: False for n, _ in buses}

    def reconnects(self, rec, buses: list) -> None:
        for n, b in buses:
            c = _buses.reconnect_count(b)
            if c is not None and self.seen_reconnects[n] is not None and c > self.seen_reconnects[n]:
                gaps = list(getattr(b, "gaps", None) or ())
                new = gaps[self.seen_gaps[n]:]
                self.seen_gaps[n] = len(gaps)
                if new:  # the embedded bus says when the connection was lost and restored
                    for t_lost, t_back in new:
                        rec.mark_gap(n, "reconnect", t=t_lost, restored_after_s=round(t_back - t_lost, 6),
                                     reconnects=c)
                else:
                    rec.mark_gap(n, "reconnect", reconnects=c)
            self.seen_reconnects[n] = c

    def receive_errors(self, rec, pump) -> None:
        for n, errs in pump.errors.items():
            # the bus failed to receive (disconnected): frames may be missing; once per outage
            if errs > self.rx_errors[n] and not self.failing[n]:
                rec.mark_gap(n, "receive-error", errors=errs)
            self.failing[n] = errs > self.rx_errors[n]
            self.rx_errors[n] = errs


def _record_until_done(args, rec, pump, buses: list, watch: _GapWatch, progress) -> None:
    """Tick the recorder every 50 ms until --duration or -n is reached (or Ctrl-C)."""
    t0 = time.monotonic()
    while True:
        time.sleep(0.05)
        rec.tick()
        watch.reconnects(rec, buses)
        watch.receive_errors(rec, pump)
        progress.update(rec.frames, f"{len(rec.events)} events")
        if args.duration is not None and time.monotonic() - t0 >= args.duration:
            break
        if args.count is not None and rec.frames >= args.count:
            break


def _close(sig, pump, buses: list, rec) -> None:
    sig.quiet()  # a second Ctrl-C or SIGTERM must not cut the file's trailer short
    try:
        if pump is not None:
            pump.stop(drain_s=5.0)  # every frame the broker delivered goes into the file
        _buses.close_all(b for _, b in buses)
        rec.stop()
    finally:
        sig.__exit__()


def _summary(args, rec, progress) -> None:
    progress.update(rec.frames, f"{len(rec.events)} events", final=True)
    if not args.quiet:
        more = f", {rec.errors} not written" if rec.errors else ""
        print(f"recorded {rec.frames} frames and {len(rec.events)} events to {args.file}{more}", file=sys.stderr)


@_buses.command("rig record")
def run(args) -> int:
    from rig import monitor, paths
    from rig.dbc import Codec
    from rig.recorder import Recorder, check_suffix

    _check_args(args)
    check_suffix(args.file)
    cfg, rig = _buses.load(args)
    targets = _targets(args, cfg, rig)
    codecs = {t.shown: Codec(t.dbc_path, t.bus) for t in targets if t.dbc_path is not None}
    run_dir = paths.run_dir(rig, cfg.rig.run_root)
    buses = []
    pump = None
    from rig.faults import catalogue_for_config

    rec = Recorder(args.file, codecs=codecs, run_dir=run_dir, flush_interval_s=args.flush_interval,
                   catalogue=catalogue_for_config(cfg), events_inline=args.events_inline)
    progress = monitor.Progress(sys.stderr, "recording", force=False)
    sig = _buses.Signals().__enter__()
    try:
        for t in targets:
            buses.append((t.shown, _buses.open_target(t)))
        rec.stamp("recording", {"buses": ",".join(n for n, _ in buses), "rig": rig})
        watch = _GapWatch(buses)
        limit = args.count

        def take(n, m):
            if limit is None or rec.frames < limit:
                rec.record(m, n)

        pump = _buses.Pump(buses, take).start()
        _record_until_done(args, rec, pump, buses, watch, progress)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the normal way to stop a recording
        pass
    finally:
        _close(sig, pump, buses, rec)
    _summary(args, rec, progress)
    return 0
