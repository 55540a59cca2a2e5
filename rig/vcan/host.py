"""``rig vcan up`` / ``rig vcan down``: create and remove vcan interfaces on a kernel that has vcan.

Both need root (creating network interfaces needs CAP_NET_ADMIN) and ``ip`` from iproute2.
``up`` loads the vcan module when needed, creates each interface that is missing, sets its
txqueuelen (the vcan default drops bursts) and brings it up; an interface that exists already
and is a vcan is only brought up. ``down`` removes each vcan interface given and leaves alone
names that do not exist. Neither touches an interface of another type (a real ``can0``): that
is refused with a clear message.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

from rig.errors import RigError, UsageError
from rig.vcan.tools import find_tool, require_tool

DEFAULT_INTERFACES = ("vcan0", "vcan1")
DEFAULT_TXQUEUELEN = 1000
SYS_NET = Path("/sys/class/net")

_IFNAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")


def check_ifname(name: str) -> str:
    """A valid Linux interface name (1-15 characters, no '/' or blanks); UsageError otherwise."""
    if not _IFNAME_RE.match(name):
        raise UsageError(f"interface name {name!r}: expected 1 to 15 letters, digits, '_', '.' or '-'")
    return name


def link_kind(name: str) -> str | None:
    """The kind of interface ``name`` (``"vcan"``, ``"can"``, ``"veth"``, ...), ``""`` if plain, None if absent."""
    if not (SYS_NET / name).exists():
        return None
    ip = require_tool("ip", "to inspect network interfaces")
    r = subprocess.run([ip, "-json", "-details", "link", "show", "dev", name], capture_output=True, text=True)
    try:
        info = json.loads(r.stdout)[0].get("linkinfo", {})
    except (ValueError, IndexError, AttributeError):
        return None if not (SYS_NET / name).exists() else ""
    return str(info.get("info_kind", ""))


def has_vcan_support() -> tuple[bool, str]:
    """Whether this kernel can make vcan interfaces now, loading the module if needed: (ok, why not)."""
    if Path("/sys/module/vcan").exists():
        return True, ""
    modprobe = find_tool("modprobe")
    if modprobe is None:
        return False, "the vcan module is not loaded and modprobe is missing (install the Debian package kmod)"
    r = subprocess.run([modprobe, "vcan"], capture_output=True, text=True)
    if r.returncode == 0 and Path("/sys/module/vcan").exists():
        return True, ""
    detail = (r.stderr.strip().splitlines() or ["no vcan module"])[-1]
    return False, f"this kernel has no vcan support (modprobe vcan: {detail})"


def _ip(*args: str) -> None:
    ip = require_tool("ip", "to create vcan interfaces")
    r = subprocess.run([ip, *args], capture_output=True, text=True)
    if r.returncode != 0:
        detail = (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
        raise RigError(f"ip {' '.join(args)}: {detail}")


def _need_root(action: str) -> None:
    if os.geteuid() != 0:
        raise RigError(f"rig vcan {action}: needs root to change network interfaces (run it with sudo); without root, use `rig vcan vm -- CMD`")


def vcan_up(names=DEFAULT_INTERFACES, txqueuelen: int = DEFAULT_TXQUEUELEN) -> list[str]:
    """Create (where missing) and bring up the vcan interfaces ``names``; one status line each."""
    names = [check_ifname(n) for n in names]
    if txqueuelen < 1:
        raise UsageError(f"--txqueuelen: expected a positive number of frames, got {txqueuelen}")
    _need_root("up")
    require_tool("ip", "to create vcan interfaces")
    report = []
    for n in names:
        kind = link_kind(n)
        if kind is not None and kind != "vcan":
            raise RigError(f"{n}: exists and is not a vcan interface (kind {kind or 'unknown'}); not touching it")
    ok, why = has_vcan_support()
    if not ok:
        raise RigError(f"rig vcan up: {why}; use `rig vcan vm -- CMD` to run in a VM that has it")
    for n in names:
        created = link_kind(n) is None
        if created:
            _ip("link", "add", "dev", n, "type", "vcan")
        _ip("link", "set", "dev", n, "txqueuelen", str(txqueuelen))
        _ip("link", "set", "dev", n, "up")
        report.append(f"{n}: {'created, ' if created else ''}up, txqueuelen {txqueuelen}")
    return report


def vcan_down(names=DEFAULT_INTERFACES) -> list[str]:
    """Remove the vcan interfaces ``names``; one status line each (absent ones are reported)."""
    names = [check_ifname(n) for n in names]
    _need_root("down")
    report = []
    for n in names:
        kind = link_kind(n)
        if kind is None:
            report.append(f"{n}: not present")
            continue
        if kind != "vcan":
            raise RigError(f"{n}: is not a vcan interface (kind {kind or 'unknown'}); not removing it")
        _ip("link", "delete", "dev", n)
        report.append(f"{n}: removed")
    return report
