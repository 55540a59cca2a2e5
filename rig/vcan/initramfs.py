"""The guest's initramfs: a static busybox, a few kernel modules and the init script, about 1.5 MB.

The archive is written here, in the kernel's ``newc`` cpio format, gzip-compressed, with fixed
inode numbers and times, so the same inputs give the same bytes (and the same cache name). No
root is needed: the ``/dev/console`` node is an archive entry, not a file on the host.

What the init script (:data:`INIT_SCRIPT`) does, as PID 1 of the guest:

1. mounts /proc, /sys, /dev and loads the modules listed in ``/modules.list`` (virtio, 9p,
   overlay) with ``insmod``;
2. mounts the host's ``/`` read-only over 9p (tag ``hostroot``) under a tmpfs overlay at
   ``/newroot``, and the exchange directory (tag ``exchange``) read-write;
3. sources ``vm.conf`` from the exchange directory (kernel version, host paths), and from then
   on appends each stage it reaches (``mounted``, ``root``, ``command``, with the guest's
   uptime) to ``stages`` there and rewrites ``alive`` every :data:`HEARTBEAT_S` seconds, so the
   host can tell a boot that stalled from a command that runs long, and a guest that stopped
   running from one that is busy;
4. in ``/newroot``: mounts proc, sys, devtmpfs, devpts, a tmpfs on /dev/shm (multiprocessing
   needs it), binds the exchange directory and each ``--rw`` directory at its host path, and binds
   the guest kernel's module tree at ``/lib/modules/<version>``;
5. points ``/proc/sys/kernel/modprobe`` at ``/sbin/rig-modprobe``, which runs the guest root's
   own ``modprobe`` in the chroot (the kernel calls it for ``socket(AF_CAN, ...)``; with the
   initramfs's modprobe that fails with errno 97);
6. loads can, can-raw and vcan, creates ``vcan0`` and ``vcan1`` (up, txqueuelen 1000), brings
   up ``lo`` and raises ``net.core.rmem_max`` so sockets may ask for large receive buffers;
7. runs ``run.sh`` from the exchange directory in the chroot, with an empty environment
   (``run.sh`` sets the working directory and the variables), and writes its exit code to
   ``rc`` in the exchange directory;
8. powers off. Any failure before the command prints ``vm: ...`` and powers off without an
   ``rc`` file, which the host reports as exit code 125.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import lzma
import os
import struct
from dataclasses import dataclass
from pathlib import Path

from rig.errors import RigError
from rig.vcan.kernel import Kernel, module_closure
from rig.vcan.tools import require_tool

#: Modules the initramfs loads itself (their dependencies are added).
BOOT_MODULES = ("virtio_pci", "virtio_rng", "9pnet_virtio", "9p", "overlay")
#: Modules loaded from the guest root once it is mounted (through its own modprobe).
CAN_MODULES = ("can", "can-raw", "vcan")
#: Interfaces created in the guest.
VCAN_INTERFACES = ("vcan0", "vcan1")
#: txqueuelen of the guest's vcan interfaces (the vcan default drops bursts).
VCAN_TXQUEUELEN = 1000
#: net.core.rmem_max in the guest, so SO_RCVBUF may be raised to this many bytes.
RMEM_MAX_BYTES = 16 * 1024 * 1024
#: Seconds between the guest's heartbeats (``alive`` in the exchange directory, see rig.vcan.vm).
HEARTBEAT_S = 5
#: 9p message size (bytes); large messages make the read-only host root much faster.
MSIZE_BYTES = 512000

INIT_SCRIPT = r"""#!/bin/sh
# vce-hil-rig VM init: PID 1 of the guest (see rig/vcan/initramfs.py)
export PATH=/bin:/sbin
/bin/busybox --install -s /bin
set -o pipefail
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
exec </dev/console >/dev/console 2>&1
stty -onlcr 2>/dev/null
fail() {
    echo "vm: $*"
    sync
    poweroff -f
    sleep 60
}
while read -r m; do
    insmod "/modules/$m" || fail "insmod $m failed"
done </modules.list
P9="trans=virtio,version=9p2000.L,msize=@MSIZE@"
mkdir -p /lower /upper /newroot /exchange
mount -t 9p -o "$P9,ro,cache=loose" hostroot /lower || fail "cannot mount the host root over 9p"
mount -t 9p -o "$P9" exchange /exchange || fail "cannot mount the exchange directory over 9p"
[ -r /exchange/vm.conf ] || fail "no vm.conf in the exchange directory"
# the host watches these (rig.vcan.vm): how far the boot came, and that the guest still runs
stage() { echo "$1 $(cut -d' ' -f1 /proc/uptime)" >>/exchange/stages; }
stage mounted
( while :; do cut -d' ' -f1 /proc/uptime >/exchange/alive; sleep @BEAT@; done ) &
. /exchange/vm.conf
mount -t tmpfs -o mode=0755 tmpfs /upper
mkdir -p /upper/data /upper/work
mount -t overlay -o lowerdir=/lower,upperdir=/upper/data,workdir=/upper/work overlay /newroot || fail "cannot mount the overlay root"
mount -t proc proc /newroot/proc
mount -t sysfs sysfs /newroot/sys
mount -t devtmpfs devtmpfs /newroot/dev
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts -o gid=5,mode=620,ptmxmode=666 devpts /newroot/dev/pts
mount -t tmpfs -o mode=1777 tmpfs /newroot/dev/shm
mkdir -p "/newroot$RIG_VM_EXCHANGE"
mount --bind /exchange "/newroot$RIG_VM_EXCHANGE" || fail "cannot bind the exchange directory"
if [ -s /exchange/rw.list ]; then
    while read -r tag dir; do
        mkdir -p "/newroot$dir"
        mount -t 9p -o "$P9" "$tag" "/newroot$dir" || fail "cannot mount $dir read-write"
    done </exchange/rw.list
fi
# the guest kernel's modules at /lib/modules/VERSION of the guest root (the host has other ones)
chroot /newroot /bin/sh -c 'mkdir -p "/lib/modules/$1" && mount --bind "$2" "/lib/modules/$1"' sh "$RIG_VM_KVER" "$RIG_VM_KMODULES" \
    || fail "cannot bind the guest kernel's modules"
stage root
echo /sbin/rig-modprobe >/proc/sys/kernel/modprobe
chroot /newroot /usr/bin/env PATH=/usr/sbin:/usr/bin:/sbin:/bin modprobe -a @CAN_MODULES@ || fail "modprobe @CAN_MODULES@ failed"
hostname rig-vm
ip link set lo up
for i in @VCAN@; do
    ip link add dev "$i" type vcan || fail "cannot create $i"
    ip link set dev "$i" qlen @TXQ@ up || fail "cannot bring up $i"
done
echo @RMEM@ >/proc/sys/net/core/rmem_max
echo @RMEM@ >/proc/sys/net/core/wmem_max
stage command
chroot /newroot /usr/bin/env -i /bin/sh "$RIG_VM_EXCHANGE/run.sh" </dev/null
echo "$?" >/exchange/rc
echo 0 >/proc/sys/kernel/printk
sync
poweroff -f
sleep 60
"""

MODPROBE_WRAPPER = """#!/bin/sh
# called by the kernel (request_module): run the guest root's modprobe, which knows the modules
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
exec /bin/chroot /newroot modprobe "$@"
"""


def init_script() -> str:
    """The init script with the constants filled in."""
    return (
        INIT_SCRIPT.replace("@MSIZE@", str(MSIZE_BYTES))
        .replace("@CAN_MODULES@", " ".join(CAN_MODULES))
        .replace("@VCAN@", " ".join(VCAN_INTERFACES))
        .replace("@TXQ@", str(VCAN_TXQUEUELEN))
        .replace("@RMEM@", str(RMEM_MAX_BYTES))
        .replace("@BEAT@", str(HEARTBEAT_S))
    )


# --------------------------------------------------------------------------- cpio (newc)
S_IFDIR, S_IFREG, S_IFLNK, S_IFCHR = 0o040000, 0o100000, 0o120000, 0o020000


@dataclass(frozen=True)
class Entry:
    """One archive member. ``data`` is the file content or the symlink target."""

    name: str
    mode: int
    data: bytes = b""
    rdev: tuple[int, int] = (0, 0)


def directory(name: str, perm: int = 0o755) -> Entry:
    return Entry(name, S_IFDIR | perm)


def regular(name: str, data: bytes, perm: int = 0o644) -> Entry:
    return Entry(name, S_IFREG | perm, data)


def symlink(name: str, target: str) -> Entry:
    return Entry(name, S_IFLNK | 0o777, target.encode())


def char_device(name: str, major: int, minor: int, perm: int = 0o600) -> Entry:
    return Entry(name, S_IFCHR | perm, b"", (major, minor))


def _pad4(n: int) -> bytes:
    return b"\0" * ((4 - n % 4) % 4)


def cpio_newc(entries: list[Entry]) -> bytes:
    """A ``newc`` (``070701``) cpio archive of ``entries``, ending with the trailer.

    Directories must come before their contents (the kernel creates entries in order).
    Owner root, mtime 0, inodes numbered from 1.
    """
    out = io.BytesIO()
    for ino, e in enumerate([*entries, Entry("TRAILER!!!", 0)], start=1):
        name = e.name.lstrip("/").encode() + b"\0"
        is_trailer = e.name == "TRAILER!!!"
        nlink = 2 if (e.mode & 0o170000) == S_IFDIR else 1
        fields = (
            0 if is_trailer else ino,
            e.mode,
            0,
            0,
            nlink,
            0,
            len(e.data),
            0,
            0,
            e.rdev[0],
            e.rdev[1],
            len(name),
            0,
        )
        header = b"070701" + b"".join(f"{v:08X}".encode() for v in fields)
        out.write(header + name + _pad4(len(header) + len(name)))
        out.write(e.data + _pad4(len(e.data)))
    return out.getvalue()


def read_cpio_newc(blob: bytes) -> list[Entry]:
    """Parse a ``newc`` archive written by :func:`cpio_newc` (or by ``cpio -H newc``)."""
    entries: list[Entry] = []
    pos = 0
    while True:
        head = blob[pos : pos + 110]
        if len(head) < 110 or head[:6] not in (b"070701", b"070702"):
            raise RigError(f"cpio archive: expected a newc header at byte {pos}, got {head[:6]!r}")
        v = [int(head[6 + 8 * i : 14 + 8 * i], 16) for i in range(13)]
        mode, filesize, rmaj, rmin, namesize = v[1], v[6], v[9], v[10], v[11]
        name = blob[pos + 110 : pos + 110 + namesize - 1].decode()
        pos += 110 + namesize
        pos += (4 - pos % 4) % 4
        data = blob[pos : pos + filesize]
        pos += filesize
        pos += (4 - pos % 4) % 4
        if name == "TRAILER!!!":
            return entries
        entries.append(Entry(name, mode, data, (rmaj, rmin)))


# --------------------------------------------------------------------------- busybox
def is_static_elf(path: Path) -> bool:
    """True when ``path`` is a 64-bit ELF executable without a program interpreter (static)."""
    with open(path, "rb") as f:
        ident = f.read(64)
        if len(ident) < 64 or ident[:4] != b"\x7fELF":
            raise RigError(f"{path}: expected an ELF executable, got something else")
        if ident[4] != 2 or ident[5] != 1:
            raise RigError(f"{path}: expected a 64-bit little-endian ELF, got class {ident[4]}, data {ident[5]}")
        e_phoff = struct.unpack_from("<Q", ident, 32)[0]
        e_phentsize, e_phnum = struct.unpack_from("<HH", ident, 54)
        f.seek(e_phoff)
        table = f.read(e_phentsize * e_phnum)
    for i in range(e_phnum):
        (p_type,) = struct.unpack_from("<I", table, i * e_phentsize)
        if p_type == 3:  # PT_INTERP: dynamically linked
            return False
    return True


def static_busybox() -> Path:
    """A statically linked busybox on the host (busybox-static); RigError otherwise."""
    for cand in ("/bin/busybox", "/usr/bin/busybox"):
        p = Path(cand)
        if p.is_file() and is_static_elf(p):
            return p
    found = Path(require_tool("busybox", "for the VM's initramfs"))
    if not is_static_elf(found):
        raise RigError(f"{found} is dynamically linked and cannot run in the initramfs: install the Debian package busybox-static")
    return found


# --------------------------------------------------------------------------- the image
def module_bytes(path: Path) -> bytes:
    """The content of a kernel module file, decompressed (``.ko`` or ``.ko.xz``)."""
    if path.name.endswith(".ko"):
        return path.read_bytes()
    if path.name.endswith(".ko.xz"):
        return lzma.decompress(path.read_bytes())
    raise RigError(f"kernel module {path}: expected .ko or .ko.xz, got {''.join(path.suffixes) or 'no suffix'}")


def entries_for(busybox: Path, modules: list[Path]) -> list[Entry]:
    """The archive members: directories, /dev/console, busybox, modules, init and wrapper."""
    ents = [directory(d) for d in ("bin", "sbin", "dev", "proc", "sys", "modules", "tmp", "lower", "upper", "newroot", "exchange")]
    ents += [
        char_device("dev/console", 5, 1),
        char_device("dev/null", 1, 3, 0o666),
        regular("bin/busybox", busybox.read_bytes(), 0o755),
        symlink("bin/sh", "busybox"),
    ]
    names = []
    for i, m in enumerate(modules):
        base = m.name[: -len(".xz")] if m.name.endswith(".xz") else m.name
        name = f"{i:02d}-{base}"
        names.append(name)
        ents.append(regular(f"modules/{name}", module_bytes(m)))
    ents.append(regular("modules.list", "".join(n + "\n" for n in names).encode()))
    ents.append(regular("init", init_script().encode(), 0o755))
    ents.append(regular("sbin/rig-modprobe", MODPROBE_WRAPPER.encode(), 0o755))
    return ents


def build_image(busybox: Path, modules: list[Path]) -> bytes:
    """The gzip-compressed initramfs (deterministic: same inputs, same bytes)."""
    raw = cpio_newc(entries_for(busybox, modules))
    return gzip.compress(raw, compresslevel=6, mtime=0)


def ensure_initramfs(kernel: Kernel, cache: Path) -> Path:
    """The initramfs for ``kernel`` in ``cache``, built when its inputs changed.

    The file name carries a hash of the image, so a changed init script or busybox gives a
    new file and an old runner's image is never reused by mistake.
    """
    busybox = static_busybox()
    modules = module_closure(kernel, list(BOOT_MODULES))
    image = build_image(busybox, modules)
    digest = hashlib.sha256(image).hexdigest()[:16]
    path = cache / f"initrd-{kernel.version}-{digest}.cpio.gz"
    if not path.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(image)
        os.replace(tmp, path)
        for old in cache.glob(f"initrd-{kernel.version}-*.cpio.gz"):
            if old != path:
                old.unlink(missing_ok=True)
    return path
