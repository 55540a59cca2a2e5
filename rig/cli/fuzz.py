"""``rig fuzz [BUS ...] [--rate HZ] [--duration S] [--seed N]``: bad input onto running buses.

    rig fuzz                              every bus, 1000 frames/s each, 10 s, seed 0
    rig fuzz dcs --rate 2000 --duration 30 --seed 7
    rig fuzz harness --kinds bad_counter,bad_length
    rig fuzz --weights random=1,forged_mac=3 --json

Seeded random frames (:mod:`rig.fuzz`): random ids, DLCs and payloads, and valid ids with a bad
CRC, a bad alive counter or a bad length, forged MACs and replayed authenticated frames.
Counters and payloads are taken from the frames seen on the bus, one message of the DBC at a
time (acceptance filters moved on every 50 ms, so that listening costs little), and a bad
counter is sent only for a message seen (only its counter is wrong); with ``--no-observe`` they
are random (a bad-counter frame then carries made-up values with a good CRC). Every node must count and refuse them (``rig status``, the metrics files) and keep
running. The summary (frames per bus and kind) goes to stderr, or as JSON to stdout with
``--json``. Ctrl-C or SIGTERM ends the run early and still prints it.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from rig.cli import _buses
from rig.errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("fuzz", help="send seeded bad frames (random, bad CRC/counter/length, forged MAC) onto buses",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("buses", nargs="*", metavar="BUS", help="buses or SocketCAN interfaces (default: all buses)")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ", help="frames per second per bus (default 1000)")
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds (default 10)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--kinds", metavar="K,K", help="only these kinds, equally weighted")
    g.add_argument("--weights", metavar="K=W,K=W", help="relative weights of the kinds")
    p.add_argument("--no-observe", dest="observe", action="store_false",
                   help="do not learn counters and payloads from the bus")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    _buses.add_rig_args(p)
    p.set_defaults(func=run)


def parse_weights(kinds: str | None, weights: str | None) -> dict[str, float] | None:
    """Weights from ``--kinds a,b`` or ``--weights a=1,b=2`` (None: the defaults)."""
    from rig.fuzz import KINDS

    def known(k: str) -> str:
        k = k.strip()
        if k not in KINDS:
            import difflib

            close = difflib.get_close_matches(k, KINDS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UsageError(f"unknown frame kind {k!r}; expected one of {', '.join(KINDS)}{hint}")
        return k

    if kinds is not None:
        names = [known(k) for k in kinds.split(",") if k.strip()]
        if not names:
            raise UsageError(f"--kinds: expected kinds separated by ',', got {kinds!r}")
        return {k: 1.0 for k in names}
    if weights is not None:
        out = {}
        for item in weights.split(","):
            if not item.strip():
                continue
            k, sep, v = item.partition("=")
            if not sep:
                raise UsageError(f"--weights: expected KIND=WEIGHT, got {item!r}")
            try:
                w = float(v)
            except ValueError:
                raise UsageError(f"--weights: {k.strip()}: expected a number, got {v!r}") from None
            if not (w >= 0 and w < float("inf")):
                raise UsageError(f"--weights: {k.strip()}: expected a number >= 0, got {v!r}")
            out[known(k)] = w
        if not out or not any(out.values()):
            raise UsageError(f"--weights: expected at least one weight > 0, got {weights!r}")
        return out
    return None


@_buses.command("rig fuzz")
def run(args) -> int:
    from rig.dbc import Codec
    from rig.fuzz import FrameFuzzer, blast

    if not (args.rate > 0 and args.rate <= 100_000):
        raise UsageError(f"--rate: expected frames per second in (0, 100000], got {args.rate:g}")
    if not (args.duration >= 0 and args.duration < 1e7):
        raise UsageError(f"--duration: expected seconds >= 0, got {args.duration:g}")
    weights = parse_weights(args.kinds, args.weights)
    cfg, rig = _buses.load(args)
    names = args.buses or list(cfg.bus)
    targets = [_buses.resolve(n, cfg, rig) for n in names]
    if len({t.shown for t in targets}) != len(targets):
        raise UsageError(f"a bus is named twice: {' '.join(names)}")
    for t in targets:
        if t.dbc_path is None:
            raise UsageError(f"no DBC for {t.shown}: the fuzzer needs the message plan")
        _buses.check_up(t, cfg.rig.run_root)
    fuzzers = {t.shown: FrameFuzzer(Codec(t.dbc_path, t.bus), seed=args.seed + i, weights=weights,
                                    observed_only=args.observe)
               for i, t in enumerate(targets)}
    stop = threading.Event()
    saved = {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            saved[s] = signal.signal(s, lambda *_: stop.set())
    buses = []
    try:
        for t in targets:
            buses.append((t.shown, _buses.open_target(t)))
        stats = blast(buses, fuzzers, rate_hz=args.rate, duration_s=args.duration, observe=args.observe,
                      should_stop=stop.is_set)
    finally:
        _buses.close_all(b for _, b in buses)
        for s, h in saved.items():
            signal.signal(s, h)
    d = stats.as_dict()
    d["seed"] = args.seed
    if args.json:
        print(json.dumps(d, indent=1, sort_keys=True))
    else:
        parts = []
        for n, kinds in d["sent"].items():
            detail = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
            err = f", {d['errors'][n]} not sent" if d["errors"][n] else ""
            parts.append(f"{n}: {sum(kinds.values())} ({detail}{err})")
        print(f"fuzz: {d['total']} frames in {d['duration_s']:.1f} s ({d['rate_hz']:.0f}/s), seed {args.seed}; "
              + "; ".join(parts), file=sys.stderr)
    return 0
