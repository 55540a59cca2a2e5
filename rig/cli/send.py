"""``rig send ID#DATA [BUS]``: send one frame in cansend syntax.

    rig send 123#DEADBEEF             standard id, on the first configured bus (dcs)
    rig send 12345678#11.22.33 dcs    extended id (8 hex digits), '.' separators allowed
    rig send 123#R                    remote frame; 123#R3 asks for 3 bytes
    rig send 123##1112233 harness     CAN FD, flags nibble 1 = bit rate switch (2 = ESI)

The bus may also be given first (``rig send dcs 123#11``), as cansend takes it, and may be a
SocketCAN interface (vcan0). Bad syntax is one ``error: rig send: bad frame ...`` line, exit 2.
"""

from __future__ import annotations

import argparse

from rig import monitor
from rig.cli import _buses
from rig.errors import UsageError


def add_subparser(sub) -> None:
    p = sub.add_parser("send", help="send one frame (cansend syntax: 123#11223344, 12345678#R, 123##1AABB)",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("words", nargs="+", metavar="ID#DATA [BUS]", help="the frame, and the bus (default: the first configured bus)")
    p.add_argument("-v", "--verbose", action="store_true", help="print the frame sent, candump style")
    _buses.add_rig_args(p)
    p.set_defaults(func=run)


@_buses.command("rig send")
def run(args) -> int:
    frames = [w for w in args.words if "#" in w]
    others = [w for w in args.words if "#" not in w]
    if len(frames) != 1:
        if not frames:
            raise UsageError(f"rig send: no frame given (expected ID#DATA, got {' '.join(args.words)!r})")
        raise UsageError(f"rig send: expected one frame, got {len(frames)}: {' '.join(frames)}")
    if len(others) > 1:
        raise UsageError(f"rig send: expected at most one bus, got {' '.join(others)}")
    try:
        msg = monitor.parse_frame(frames[0])
    except UsageError as exc:
        raise UsageError(f"rig send: {exc}") from None
    cfg, rig = _buses.load(args)
    name = others[0] if others else next(iter(cfg.bus))
    target = _buses.resolve(name, cfg, rig)
    if msg.is_fd and target.config is not None and not target.config.fd:
        raise UsageError(f"rig send: bus {target.bus} is not configured for CAN FD (bus.{target.bus}.fd = false)")
    _buses.check_up(target, cfg.rig.run_root)
    bus = _buses.open_target(target)
    try:
        try:
            bus.send(msg, timeout=1.0)
        except Exception as exc:  # can.CanOperationError when the broker is gone, OSError on SocketCAN
            from rig.errors import BusError

            raise BusError(f"rig send: {target.describe()}: frame not sent: {exc}") from None
        if args.verbose:
            fmt = monitor.CandumpFormatter([name])
            print(fmt.line(name, msg))
    finally:
        _buses.close_all([bus])
    return 0
