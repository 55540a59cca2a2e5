"""``rig vcan vm | prepare | up | down``: real SocketCAN, in a small VM or on this kernel.

``rig vcan vm [--timeout S] [--boot-timeout S] [--boot-attempts N] [--mem MB] [--cpus N] [--rw DIR] [-e NAME[=VALUE]] -- CMD...``
    Boot a QEMU VM (stock Debian kernel, TCG) with vcan0 and vcan1 up and run CMD in it, in the
    same working directory with the host's files (read-only, with a RAM overlay). A boot that
    has not started CMD within the boot timeout is tried again. Exit code: CMD's own; 124 on a
    timeout; 125 when the guest gives none; 2 when the VM cannot be prepared (one ``error:``
    line, e.g. a missing package).
``rig vcan prepare``
    Download the kernel (once, about 71 MB) and build the initramfs, without booting.
``rig vcan up [IFACE...] [--txqueuelen N]`` / ``rig vcan down [IFACE...]``
    Create (and bring up) or remove vcan interfaces on this machine (root; default vcan0 vcan1).
"""

from __future__ import annotations

import argparse
import os
import sys

from rig.errors import UsageError
from rig.vcan import host, vm


def add_subparser(sub) -> None:
    p = sub.add_parser("vcan", help="real SocketCAN: run in a VM with vcan, or create vcan interfaces")
    s = p.add_subparsers(dest="vcan_cmd", metavar="ACTION", required=True, parser_class=type(p))

    v = s.add_parser(
        "vm",
        help="run CMD in a QEMU VM with vcan0 and vcan1 (exit: CMD's code, 124 timeout, 125 no code from the guest)",
        description="Boot a small QEMU VM whose kernel has SocketCAN, with vcan0 and vcan1 up, and run CMD in it "
        "(host files read-only under a RAM overlay, same working directory, PATH and RIG_* variables). "
        "Exit code: CMD's own, 124 on a timeout, 125 when the guest gives none, 2 when the VM cannot be prepared.",
    )
    v.add_argument("--timeout", type=float, default=vm.DEFAULT_TIMEOUT_S, metavar="S", help="wall-clock limit in seconds, boot included (default %(default)g)")
    v.add_argument("--boot-timeout", type=float, default=vm.DEFAULT_BOOT_TIMEOUT_S, metavar="S",
                   help="boot again when the guest has not started CMD after S seconds (default %(default)g)")
    v.add_argument("--boot-attempts", type=int, default=vm.DEFAULT_BOOT_ATTEMPTS, metavar="N",
                   help="boots in all before giving up (default %(default)d)")
    v.add_argument("--mem", type=int, default=vm.DEFAULT_MEM_MB, metavar="MB", help="guest memory (default %(default)d)")
    v.add_argument("--cpus", type=int, default=vm.DEFAULT_CPUS, metavar="N", help="guest CPUs (default %(default)d)")
    v.add_argument("--rw", action="append", default=[], metavar="DIR", help="mount host directory DIR read-write in the guest (repeatable)")
    v.add_argument("-e", "--env", action="append", default=[], metavar="NAME[=VALUE]", help="set (or pass through) a variable in the guest (repeatable)")
    v.add_argument("cmd", nargs=argparse.REMAINDER, metavar="-- CMD", help="the command and its arguments")
    v.set_defaults(func=run_vm)

    pr = s.add_parser("prepare", help="download the guest kernel and build the initramfs, without booting")
    pr.set_defaults(func=run_prepare)

    u = s.add_parser("up", help="create and bring up vcan interfaces on this kernel (root)")
    u.add_argument("ifaces", nargs="*", default=list(host.DEFAULT_INTERFACES), metavar="IFACE", help="default: vcan0 vcan1")
    u.add_argument("--txqueuelen", type=int, default=host.DEFAULT_TXQUEUELEN, metavar="N", help="frames (default %(default)d)")
    u.set_defaults(func=run_up)

    d = s.add_parser("down", help="remove vcan interfaces on this kernel (root)")
    d.add_argument("ifaces", nargs="*", default=list(host.DEFAULT_INTERFACES), metavar="IFACE", help="default: vcan0 vcan1")
    d.set_defaults(func=run_down)


def _extra_env(items: list[str]) -> dict[str, str]:
    extra = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq:
            if name not in os.environ:
                raise UsageError(f"-e {name}: not set in this environment (give -e {name}=VALUE)")
            value = os.environ[name]
        extra[name] = value
    return extra


def run_vm(args) -> int:
    cmd = list(args.cmd)
    if cmd and cmd[0] == "--":
        cmd = cmd[1:]
    if not cmd:
        raise UsageError("rig vcan vm: expected a command after --, e.g. rig vcan vm -- .venv/bin/python -m pytest -m vcan tests/vcan")
    spec = vm.VmSpec(
        command=cmd,
        cwd=os.getcwd(),
        env=vm.guest_env(os.environ, _extra_env(args.env)),
        timeout_s=args.timeout,
        boot_timeout_s=args.boot_timeout,
        boot_attempts=args.boot_attempts,
        mem_mb=args.mem,
        cpus=args.cpus,
        rw_dirs=list(args.rw),
    )
    sys.stdout.flush()
    return vm.run_in_vm(spec)


def run_prepare(args) -> int:
    kernel, initrd, boot_image = vm.prepare()
    print(f"kernel {kernel.version}: {boot_image}")
    print(f"initramfs: {initrd} ({initrd.stat().st_size / 1e6:.1f} MB)")
    return 0


def run_up(args) -> int:
    for line in host.vcan_up(args.ifaces, args.txqueuelen):
        print(line)
    return 0


def run_down(args) -> int:
    for line in host.vcan_down(args.ifaces):
        print(line)
    return 0
