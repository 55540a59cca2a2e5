"""Host tools the VM runner and ``rig vcan up`` need, and the Debian package that brings each.

A missing tool is one clear line naming the package to install, never a traceback::

    error: qemu-system-x86_64 not found: install the Debian package qemu-system-x86
"""

from __future__ import annotations

import os
import shutil

from rig.errors import RigError

#: tool -> Debian package that provides it.
PACKAGE_OF: dict[str, str] = {
    "qemu-system-x86_64": "qemu-system-x86",
    "busybox": "busybox-static",
    "modprobe": "kmod",
    "depmod": "kmod",
    "apt-get": "apt",
    "apt-cache": "apt",
    "dpkg-deb": "dpkg",
    "ip": "iproute2",
    "candump": "can-utils",
    "cansend": "can-utils",
    "cpio": "cpio",
}

#: Extra places to look: sbin directories are often not on a normal user's PATH.
_EXTRA_DIRS = ("/usr/local/sbin", "/usr/sbin", "/sbin", "/usr/bin", "/bin")


def find_tool(name: str) -> str | None:
    """Absolute path of ``name`` on ``$PATH`` or in the sbin directories, or None."""
    found = shutil.which(name)
    if found:
        return found
    for d in _EXTRA_DIRS:
        p = os.path.join(d, name)
        if os.path.isfile(p) and os.access(p, os.X_OK):
            return p
    return None


def require_tool(name: str, why: str = "") -> str:
    """Absolute path of ``name``; a :class:`RigError` naming its package when it is missing.

    Parameters
    ----------
    name : str
        The program, e.g. ``"qemu-system-x86_64"``.
    why : str
        Optional purpose, shown in the message (``"to boot the VM"``).
    """
    path = find_tool(name)
    if path is None:
        pkg = PACKAGE_OF.get(name, name)
        purpose = f" ({why})" if why else ""
        raise RigError(f"{name} not found{purpose}: install the Debian package {pkg} (apt-get install -y {pkg})")
    return path
