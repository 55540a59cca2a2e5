"""``rig dump [BUS|IFACE[,FILTER...] ...] [FILTER ...]``: watch buses as candump does, and more.

Output is candump's, byte for byte (see :mod:`rig.monitor`), so it pipes into ``cantools decode``,
``canplayer`` (with ``-L``), python-can's log reader and any script written for candump:

    rig dump                       all buses of the rig
    rig dump dcs 100:7F0 -t a      frames 0x100..0x10F of the dcs bus, absolute timestamps
    rig dump dcs,010:7FF harness   REF on dcs, everything on harness
    rig dump -L > run.log          candump -L log format
    rig dump dcs --decode          ... :: CORE_STATUS(MODE: normal, LAW: smc, ...)
    rig dump dcs --schedule        ... :: cycle=3 window=daq1 offset_us=1530 err_us=+30
    rig dump --stats               per-id rate and period jitter, bus load (refreshed)
    rig dump -r run.log --decode   a recording instead of live buses

Filters (hex, candump syntax): ``id:mask`` passes a frame when ``rx_id & mask == id & mask``,
``id~mask`` when it differs, ``#mask`` selects error classes (``#0``: no error frames). A
filter alone applies to every bus; ``BUS,filter,...`` to that bus.
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import time

from rig import monitor
from rig.cli import _buses
from rig.errors import RigError, UsageError

#: Frames waiting between the receive threads and the printer; beyond that they are dropped and
#: counted (a DROPCOUNT line on stderr, as candump -d prints), so a slow terminal never holds the
#: embedded bus back.
QUEUE_FRAMES = 100_000


def add_subparser(sub) -> None:
    p = sub.add_parser("dump", help="watch buses in candump format (decode, schedule, stats)",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("targets", nargs="*", metavar="BUS|IFACE[,FILTER...] | FILTER",
                   help="rig buses (dcs, harness, RIG/dcs) or SocketCAN interfaces, and filters; default: all buses")
    p.add_argument("-t", dest="timestamp", choices=monitor.TIMESTAMP_MODES,
                   help="timestamp: (a)bsolute, (A)bsolute with date, (d)elta, (z)ero")
    p.add_argument("-L", dest="log", action="store_true", help="log file format (candump -L)")
    p.add_argument("-a", dest="ascii", action="store_true", help="add ASCII output")
    p.add_argument("-i", dest="binary", action="store_true", help="binary data output")
    p.add_argument("-e", dest="errors", action="store_true", help="describe error frames")
    p.add_argument("-x", dest="extra", action="store_true", help="extra message info: RX/TX, BRS, ESI")
    p.add_argument("-n", dest="count", type=int, metavar="COUNT", help="stop after COUNT frames")
    p.add_argument("-T", dest="timeout_ms", type=int, metavar="MS", help="stop after MS milliseconds without a frame")
    p.add_argument("--decode", action="store_true", help="append ' :: MSG(sig: value unit, ...)' (cantools decode)")
    p.add_argument("--schedule", action="store_true", help="append cycle count, window and offset error")
    p.add_argument("--stats", action="store_true", help="per-id rate and jitter and bus load, refreshed")
    p.add_argument("--interval", type=float, default=1.0, metavar="S", help="--stats refresh interval (default 1 s)")
    p.add_argument("--dbc", metavar="FILE", help="DBC for --decode instead of the bus's own")
    p.add_argument("-r", "--read", metavar="FILE", help="read a recording (.log/.asc/.blf) instead of buses")
    p.add_argument("--wait", action="store_true",
                   help="watch the embedded bus even when the rig is not up yet (no 'not up' error)")
    _buses.add_rig_args(p)
    p.set_defaults(func=run)


def _split(args) -> tuple[list[tuple[str, list[str]]], list[str]]:
    """Positional arguments -> [(name, per-bus filter specs)], global filter specs."""
    named: list[tuple[str, list[str]]] = []
    glob: list[str] = []
    for a in args.targets:
        if monitor.is_filter_spec(a) or (":" in a or "~" in a or a.startswith("#")) and "," not in a:
            glob.append(a)
            continue
        name, *flt = a.split(",")
        if not name:
            raise UsageError(f"rig dump: {a!r}: expected BUS[,FILTER...] or a filter")
        named.append((name, flt))
    return named, glob


def _check_args(args) -> None:
    if args.count is not None and args.count < 1:
        raise UsageError(f"rig dump: -n: expected a count >= 1, got {args.count}")
    if args.timeout_ms is not None and args.timeout_ms < 0:
        raise UsageError(f"rig dump: -T: expected milliseconds >= 0, got {args.timeout_ms}")
    if args.log and (args.ascii or args.binary):
        raise UsageError("rig dump: -L (log format) cannot be combined with -a or -i")
    if not (math.isfinite(args.interval) and args.interval > 0):
        raise UsageError(f"rig dump: --interval: expected seconds > 0, got {args.interval}")


class _Sink:
    """Formats and prints frames; owns decoders, annotators and stats."""

    def __init__(self, args, names, decoders, annotators, stats):
        self.fmt = monitor.CandumpFormatter(names, timestamp=args.timestamp, log=args.log,
                                            view=monitor.View(args.ascii, args.binary, args.errors), extra=args.extra)
        self.decoders = decoders
        self.annotators = annotators
        self.stats = stats
        self.out = sys.stdout

    def frame(self, name: str, msg) -> None:
        if self.stats is not None:
            self.stats.add(name, msg)
            return
        line = self.fmt.line(name, msg)
        dec = self.decoders.get(name)
        if dec is not None:
            line += dec.suffix(msg)
        ann = self.annotators.get(name)
        if ann is not None:
            line += ann.annotate(msg)
        self.out.write(line + "\n")


def schedule_windows(cfg, bus: str) -> list[monitor.WindowPlan]:
    """The schedule matrix of ``bus`` as monitor windows ([] when ``bus`` is not the scheduled bus)."""
    if cfg is None or getattr(getattr(cfg, "schedule", None), "bus", "") != bus:
        return []
    from rig.schedule import build_schedule

    sched = build_schedule(cfg)
    if sched is None:
        return []
    out = []
    for w in sched.windows:
        if w.kind == "reference":
            continue
        out.append(monitor.WindowPlan(
            name=w.name, offset_us=w.offset_s * 1e6, length_us=w.width_s * 1e6, exclusive=w.kind == "exclusive",
            messages={s.frame_id: (s.repeat, s.cycle_offset) for s in w.slots}, tx_enable_us=w.tx_enable_s * 1e6))
    return out


def _annotator(cfg, bus: str, codec_db, bus_cfg):
    """A ScheduleAnnotator for a bus that carries REF (None otherwise)."""
    try:
        ref = codec_db.get_message_by_name("REF")
    except KeyError:
        return None
    windows = schedule_windows(cfg, bus)

    def cycle(data: bytes) -> int:
        return int(ref.decode(data, decode_choices=False)["CYCLE_COUNT"])

    ft = None
    if bus_cfg is not None and getattr(bus_cfg, "bit_timing", False):
        rate, drate = bus_cfg.bitrate, bus_cfg.data_bitrate
        ft = lambda m: monitor.frame_time_s(m, rate, drate)  # noqa: E731
    return monitor.ScheduleAnnotator(ref.frame_id, windows, cycle, ft)


@_buses.command("rig dump")
def run(args) -> int:
    _check_args(args)
    from rig.dbc import load_dbc

    named, glob = _split(args)
    if args.read:
        return _run_file(args, named, glob)
    cfg, rig = _buses.load(args)
    if not named:
        named = [(b, []) for b in cfg.bus]
    targets = []
    for name, flt in named:
        t = _buses.resolve(name, cfg, rig)
        fs = monitor.FilterSet.parse(glob + flt)
        targets.append((t, fs))
    if not args.wait:
        for t, _ in targets:
            _buses.check_up(t, cfg.rig.run_root, hint=", or add --wait to watch it come up")
    dbc_override = load_dbc(args.dbc) if args.dbc else None
    decoders, annotators = {}, {}
    bitrates, data_rates, namers = {}, {}, {}
    for t, _ in targets:
        db = dbc_override or (load_dbc(t.dbc_path) if t.dbc_path else None)
        bc = t.config
        bitrates[t.shown] = bc.bitrate if bc is not None else 500_000
        data_rates[t.shown] = bc.data_bitrate if bc is not None else 2_000_000
        if db is not None:
            namers[t.shown] = _namer(db)
        if args.decode:
            if db is None:
                raise UsageError(f"rig dump: --decode: no DBC for {t.shown} (give --dbc FILE)")
            decoders[t.shown] = monitor.DbcDecoder(db)
        if args.schedule and db is not None:
            ann = _annotator(cfg, t.bus, db, bc)
            if ann is not None:
                annotators[t.shown] = ann
    if args.schedule and not annotators:
        raise UsageError("rig dump: --schedule: none of the buses carries REF (the dcs bus does)")
    stats = monitor.BusStats(bitrates, namers, data_rates) if args.stats else None
    sink = _Sink(args, [t.shown for t, _ in targets], decoders, annotators, stats)
    buses = []
    q: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
    filters = {t.shown: fs for t, fs in targets}
    drops = {t.shown: 0 for t, _ in targets}

    def take(name, msg):
        # a monitor that cannot keep up drops (and says so) rather than hold the bus back
        try:
            q.put_nowait((name, msg))
        except queue.Full:
            drops[name] += 1

    pump = None
    with _buses.Signals():
        try:
            for t, fs in targets:
                buses.append((t.shown, _buses.open_target(t, can_filters=fs.python_can_filters())))
            pump = _buses.Pump(buses, take).start()
            return _loop(args, q, filters, sink, stats, drops)
        except KeyboardInterrupt:
            return 0
        finally:
            if pump is not None:
                pump.stop()
            _buses.close_all(b for _, b in buses)
            try:
                sys.stdout.flush()
            except (BrokenPipeError, ValueError):
                pass


def _namer(db):
    def lookup(frame_id: int, extended: bool):
        try:
            m = db.get_message_by_frame_id(frame_id)
        except KeyError:
            return "", None
        return m.name, (float(m.cycle_time) if m.cycle_time else None)

    return lookup


def _report_drops(drops: dict, shown: dict) -> None:
    for name, total in drops.items():
        n = total - shown.get(name, 0)
        if n > 0:
            shown[name] = total
            print(f"DROPCOUNT: dropped {n} CAN frame{'s' if n > 1 else ''} on '{name}' socket (total drops {total})",
                  file=sys.stderr)


def _loop(args, q, filters, sink, stats, drops=None) -> int:
    drops = drops if drops is not None else {}
    drops_shown: dict = {}
    count = 0
    timeout_s = args.timeout_ms / 1000.0 if args.timeout_ms is not None else None
    last_rx = time.monotonic()
    next_stats = time.monotonic() + args.interval
    tty = sys.stdout.isatty()
    while True:
        wait = 0.1
        if timeout_s is not None:
            wait = min(wait, max(0.0, last_rx + timeout_s - time.monotonic()))
        try:
            name, msg = q.get(timeout=wait)
        except queue.Empty:
            name = None
        now = time.monotonic()
        if name is not None:
            last_rx = now
            if filters[name].matches(msg):
                sink.frame(name, msg)
                count += 1
                if q.empty():
                    sys.stdout.flush()
                if args.count is not None and count >= args.count:
                    break
        elif timeout_s is not None and now - last_rx >= timeout_s:
            break
        if drops and (name is None or q.empty()):
            _report_drops(drops, drops_shown)
        if stats is not None and now >= next_stats:
            next_stats = now + args.interval
            _print_stats(stats, tty)
    if stats is not None:
        _print_stats(stats, tty)
    sys.stdout.flush()
    return 0


def _print_stats(stats, tty: bool, now: float | None = None) -> None:
    rows, load, fps = stats.snapshot(time.time() if now is None else now)
    text = stats.render(rows, load, fps)
    if tty:
        sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")
    else:
        sys.stdout.write(text + "\n\n")
    sys.stdout.flush()


def _run_file(args, named, glob) -> int:
    """``-r FILE``: the same output from a recording (filters, -n, --decode, --stats apply)."""
    from rig.dbc import load_dbc
    from rig.recorder import read_recording

    rec = read_recording(args.read)
    chans = rec.channels
    wanted = [n for n, _ in named] or chans
    per = {n: monitor.FilterSet.parse(glob + flt) for n, flt in named}
    for n in wanted:
        per.setdefault(n, monitor.FilterSet.parse(glob))
    cfg = None
    decoders, annotators, namers, bitrates = {}, {}, {}, {}
    need_cfg = args.decode or args.schedule or args.stats
    if need_cfg:
        try:
            cfg, _ = _buses.load(args)
        except RigError:
            if not args.dbc:  # without a configuration, --dbc still decodes
                raise
    override = load_dbc(args.dbc) if args.dbc else None
    for n in wanted:
        bc = cfg.bus.get(n) if cfg is not None else None
        db = override or (load_dbc(bc.dbc_path) if bc is not None else None)
        bitrates[n] = bc.bitrate if bc is not None else 500_000
        if db is not None:
            namers[n] = _namer(db)
        if args.decode:
            if db is None:
                raise UsageError(f"rig dump: --decode: no DBC for channel {n!r} of {args.read} (give --dbc FILE)")
            decoders[n] = monitor.DbcDecoder(db)
        if args.schedule and db is not None:
            ann = _annotator(cfg, n, db, bc)
            if ann is not None:
                annotators[n] = ann
    stats = monitor.BusStats(bitrates, namers) if args.stats else None
    sink = _Sink(args, wanted, decoders, annotators, stats)
    count = 0
    for msg in rec.frames:
        name = str(msg.channel)
        if name not in per or not per[name].matches(msg):
            continue
        sink.frame(name, msg)
        count += 1
        if args.count is not None and count >= args.count:
            break
    if stats is not None:
        last = rec.frames[-1].timestamp if rec.frames else 0.0
        _print_stats(stats, False, now=last)
    sys.stdout.flush()
    return 0
