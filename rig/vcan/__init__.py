"""Real SocketCAN for the rig: a small QEMU VM with vcan0 and vcan1, and vcan set-up on a real kernel.

- :mod:`rig.vcan.vm`: ``rig vcan vm -- CMD`` boots a stock Debian kernel (TCG) with a busybox
  initramfs, the host's ``/`` read-only under a tmpfs overlay, vcan0 and vcan1 up, and runs CMD;
  it returns CMD's exit code, 124 on a timeout, 125 when the guest gives none.
- :mod:`rig.vcan.kernel`: the pinned guest kernel, downloaded once into a cache outside git.
- :mod:`rig.vcan.initramfs`: the initramfs (newc cpio written in Python) and its init script.
- :mod:`rig.vcan.host`: ``rig vcan up`` / ``down`` with ``ip link`` on a kernel that has vcan.
- :mod:`rig.vcan.tools`: the host programs needed, and the Debian package of each.
"""

from rig.vcan.vm import EXIT_NO_STATUS, EXIT_TIMEOUT, VmSpec, guest_env, run_in_vm

__all__ = ["EXIT_NO_STATUS", "EXIT_TIMEOUT", "VmSpec", "guest_env", "run_in_vm"]
