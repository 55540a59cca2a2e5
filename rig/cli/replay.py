"""``rig replay FILE [--bus BUS | --bus REC=BUS ...] [--speed X] [--loop]``: play a recording back.

    rig replay run.log                    each recorded channel onto the bus of the same name
    rig replay run.log --bus harness      everything onto the harness bus
    rig replay run.blf --bus can0=dcs     recorded channel can0 onto dcs (others by name)
    rig replay run.log --speed 2 --loop   twice as fast, over and over

Frames keep their recorded spacing (divided by ``--speed``), sent on absolute deadlines so that
the timing does not drift. Stamped events (of a .log or .mf4: in ``FILE.events.jsonl`` beside
it) are shown on stderr as they pass; they are not
re-injected (the TEST_CMD frames in the recording are replayed as frames, and a node refuses
them as stale). A status line on stderr shows frames, rate and elapsed time.
"""

from __future__ import annotations

import argparse
import sys
import time

from rig.cli import _buses
from rig.errors import BusError, UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("replay", help="play a recording back onto the buses, keeping its timing",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="a recording: .log, .asc, .blf (or .mf4)")
    p.add_argument("--bus", action="append", default=[], metavar="BUS|REC=BUS",
                   help="send everything to BUS, or recorded channel REC to BUS (repeatable)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="play X times as fast (default 1)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument("-q", "--quiet", action="store_true", help="no status line and no event lines")
    _buses.add_rig_args(p)
    p.set_defaults(func=run)


def channel_map(channels: list[str], specs: list[str], bus_names: list[str]) -> dict[str, str]:
    """Recorded channel -> target name, from ``--bus`` specs (see the module doc)."""
    default = None
    pairs = {}
    for s in specs:
        if "=" in s:
            rec, _, bus = s.partition("=")
            if not rec or not bus:
                raise UsageError(f"rig replay: --bus {s!r}: expected BUS or REC=BUS")
            pairs[rec] = bus
        else:
            if default is not None:
                raise UsageError(f"rig replay: --bus given twice without REC= ({default!r}, {s!r})")
            default = s
    out = {}
    for ch in channels:
        if ch in pairs:
            out[ch] = pairs[ch]
        elif default is not None:
            out[ch] = default
        elif ch in bus_names:
            out[ch] = ch
        else:
            raise UsageError(f"rig replay: recorded channel {ch!r} is not a bus of the rig "
                             f"({', '.join(bus_names)}); map it with --bus {ch}=BUS or send all with --bus BUS")
    unknown = [r for r in pairs if r not in channels]
    if unknown:
        raise UsageError(f"rig replay: --bus {unknown[0]}=...: the recording has no channel {unknown[0]!r} "
                         f"(it has {', '.join(channels) or 'none'})")
    return out


@_buses.command("rig replay")
def run(args) -> int:
    from rig import monitor
    from rig.recorder import Event, read_recording

    if not args.speed > 0 or args.speed != args.speed or args.speed == float("inf"):
        raise UsageError(f"rig replay: --speed: expected a factor > 0, got {args.speed:g}")
    rec = read_recording(args.file)
    frames = rec.frames
    if not frames:
        raise UsageError(f"rig replay: {args.file}: no frames to replay")
    cfg, rig = _buses.load(args)
    mapping = channel_map(rec.channels, args.bus, list(cfg.bus))
    targets = {n: _buses.resolve(n, cfg, rig) for n in sorted(set(mapping.values()))}
    for t in targets.values():
        _buses.check_up(t, cfg.rig.run_root)
    items = sorted([(m.timestamp, 1, m) for m in frames] + [(e.t, 0, e) for e in rec.events
                                                          if e.kind not in ("start", "stop", "channels", "recording")],
                   key=lambda x: (x[0], x[1]))
    t_first = items[0][0]
    buses: dict[str, object] = {}
    progress = monitor.Progress(sys.stderr, "replaying") if not args.quiet else None
    sent = 0
    failed = 0
    sig = _buses.Signals().__enter__()
    try:
        for n, t in targets.items():
            buses[n] = _buses.open_target(t, receive_own_messages=False)
        while True:
            start = time.monotonic()
            for ts, _, item in items:
                due = start + (ts - t_first) / args.speed
                while True:
                    left = due - time.monotonic()
                    if left <= 0:
                        break
                    time.sleep(min(left, 0.05))
                    if progress is not None:
                        progress.update(sent)
                if isinstance(item, Event):
                    if not args.quiet:
                        sys.stderr.write("\r\x1b[K" if progress is not None and progress.enabled else "")
                        print(f"replay: {item.text()}", file=sys.stderr)
                    continue
                bus = buses[mapping[str(item.channel)]]
                out = item
                out.channel = None
                try:
                    bus.send(out, timeout=1.0)
                    sent += 1
                except Exception as exc:  # CanOperationError while the broker restarts: count, go on
                    failed += 1
                    if failed == 1:
                        print(f"replay: frame not sent ({exc}); continuing", file=sys.stderr)
                if progress is not None:
                    progress.update(sent)
            if not args.loop:
                break
    except KeyboardInterrupt:
        pass
    finally:
        _buses.close_all(buses.values())
        sig.__exit__()
    if progress is not None:
        progress.update(sent, final=True)
    if not args.quiet:
        more = f", {failed} not sent" if failed else ""
        print(f"replayed {sent} frames from {args.file}{more}", file=sys.stderr)
    if failed and not sent:
        raise BusError(f"rig replay: no frame could be sent ({failed} tried)")
    return 0
