"""The guest kernel: a stock Debian kernel package, downloaded once and kept in a cache outside git.

The package is pinned (:data:`KERNEL_PACKAGE`); ``$RIG_VCAN_KERNEL`` names another one. It is
fetched with ``apt-get download`` (no installation: installing it would pull in initramfs-tools
and upgrade systemd), unpacked with ``dpkg-deb -x`` and indexed with ``depmod -b``, because the
unpacked package has no ``modules.dep``. The ``.deb`` is deleted afterwards; the tree it leaves
is about 400 MB.

Debian's security archive keeps only the newest kernel ABI, so a pinned package leaves the
archive some weeks after the next kernel update. When the default pin can no longer be
downloaded, and ``$RIG_VCAN_KERNEL`` is not set, the runner takes the kernel that the
``linux-image-amd64`` meta-package depends on now, and says so in one warning line.

Layout of the cache (``$RIG_VCAN_CACHE``, else ``${XDG_CACHE_HOME:-~/.cache}/vce-hil-rig/vm``)::

    <cache>/<version>/root/boot/vmlinuz-<version>
    <cache>/<version>/root/lib/modules/<version>/...   (with modules.dep)
    <cache>/<version>/.ready                          (written last: the tree is complete)
    <cache>/<version>/vmlinux-<version>               (the decompressed kernel, booted via PVH)
    <cache>/initrd-<sha256>.cpio.gz                   (see rig.vcan.initramfs)
"""

from __future__ import annotations

import fcntl
import lzma
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from rig.errors import RigError
from rig.vcan.tools import require_tool

#: The pinned guest kernel package (Debian 12 "bookworm", 6.1 LTS, amd64).
KERNEL_PACKAGE = "linux-image-6.1.0-58-amd64"
#: The meta-package consulted when the pin has left the archive.
KERNEL_META_PACKAGE = "linux-image-amd64"

_PKG_RE = re.compile(r"^linux-image-(\d[\w.+-]*-amd64)$")


@dataclass(frozen=True)
class Kernel:
    """An unpacked, indexed guest kernel in the cache.

    Attributes
    ----------
    package : str
        Debian package name, ``linux-image-<version>``.
    version : str
        The kernel release (``uname -r`` in the guest), e.g. ``6.1.0-58-amd64``.
    root : Path
        The unpacked package: ``root/boot/vmlinuz-<version>``, ``root/lib/modules/<version>``.
    """

    package: str
    version: str
    root: Path

    @property
    def vmlinuz(self) -> Path:
        return self.root / "boot" / f"vmlinuz-{self.version}"

    @property
    def modules_dir(self) -> Path:
        return self.root / "lib" / "modules" / self.version

    @property
    def vmlinux(self) -> Path:
        """The decompressed kernel (an ELF with a PVH entry), written by :func:`ensure_vmlinux`."""
        return self.root.parent / f"vmlinux-{self.version}"


def cache_root() -> Path:
    """The VM cache directory (not created)."""
    env = os.environ.get("RIG_VCAN_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(xdg) / "vce-hil-rig" / "vm"


def version_of(package: str) -> str:
    """``linux-image-6.1.0-58-amd64`` -> ``6.1.0-58-amd64``; RigError for other names."""
    m = _PKG_RE.match(package)
    if not m:
        raise RigError(f"kernel package {package!r}: expected a name like linux-image-6.1.0-58-amd64")
    return m.group(1)


def kernel_package() -> tuple[str, bool]:
    """The package to use and whether the user chose it (``$RIG_VCAN_KERNEL``)."""
    env = os.environ.get("RIG_VCAN_KERNEL", "").strip()
    if env:
        version_of(env)
        return env, True
    return KERNEL_PACKAGE, False


@contextmanager
def _locked(path: Path):
    """Hold an exclusive lock on ``path`` (two runners never unpack the same kernel at once)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def cached_kernel(package: str, cache: Path | None = None) -> Kernel | None:
    """The cached, complete kernel of ``package``, or None."""
    version = version_of(package)
    d = (cache or cache_root()) / version
    k = Kernel(package, version, d / "root")
    if (d / ".ready").is_file() and k.vmlinuz.is_file() and (k.modules_dir / "modules.dep").is_file():
        return k
    return None


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("W: Download is performed unsandboxed")]
    return lines[-1] if lines else "(no output)"


def _download(package: str, dest: Path) -> Path | str:
    """``apt-get download package`` into ``dest``: the .deb path, or the error text."""
    apt = require_tool("apt-get", "to download the guest kernel")
    # _apt must be able to write into the target directory, or apt warns on every download
    os.chmod(dest, 0o755)
    r = subprocess.run([apt, "download", "-q", package], cwd=dest, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    debs = sorted(dest.glob(f"{package}_*.deb"))
    if r.returncode == 0 and debs:
        return debs[0]
    return _last_line(r.stderr + r.stdout)


def _meta_kernel() -> str | None:
    """The ``linux-image-*-amd64`` package that ``linux-image-amd64`` depends on now, or None."""
    apt_cache = require_tool("apt-cache", "to find the current Debian kernel")
    r = subprocess.run([apt_cache, "depends", KERNEL_META_PACKAGE], capture_output=True, text=True, stdin=subprocess.DEVNULL)
    for line in r.stdout.splitlines():
        m = re.match(r"^\s*Depends:\s*(linux-image-\S+-amd64)\s*$", line)
        if m and _PKG_RE.match(m.group(1)):
            return m.group(1)
    return None


def ensure_kernel(package: str | None = None, cache: Path | None = None, *, log=None) -> Kernel:
    """The guest kernel, downloaded, unpacked and indexed on first use.

    Parameters
    ----------
    package : str, optional
        Debian kernel package; default ``$RIG_VCAN_KERNEL`` or :data:`KERNEL_PACKAGE`.
    cache : Path, optional
        Cache directory; default :func:`cache_root`.
    log : callable, optional
        Progress lines (default: ``vm: ...`` on stderr).

    Raises
    ------
    RigError
        A tool is missing, or the package cannot be downloaded or unpacked.
    """
    say = log or (lambda msg: print(f"vm: {msg}", file=sys.stderr, flush=True))
    chosen = package is not None
    if package is None:
        package, chosen = kernel_package()
    cache = cache or cache_root()
    found = cached_kernel(package, cache)
    if found:
        return found
    cache.mkdir(parents=True, exist_ok=True)
    with _locked(cache / ".lock"):
        found = cached_kernel(package, cache)
        if found:
            return found
        for tool, why in (("dpkg-deb", "to unpack the guest kernel"), ("depmod", "to index the guest kernel's modules")):
            require_tool(tool, why)
        tmp = Path(tempfile.mkdtemp(prefix=".fetch-", dir=cache))
        try:
            say(f"downloading {package} (about 71 MB, once) into {cache}")
            got = _download(package, tmp)
            if isinstance(got, str):
                if chosen:
                    raise RigError(f"apt-get download {package}: {got} (run apt-get update; apt-cache search linux-image- lists the kernels)")
                current = _meta_kernel()
                if current is None or current == package:
                    raise RigError(f"apt-get download {package}: {got} (run apt-get update, or set RIG_VCAN_KERNEL to a linux-image-*-amd64 package)")
                say(f"warning: the pinned {package} is not in the archive any more ({got}); using {current} (set RIG_VCAN_KERNEL to pin one)")
                package = current
                found = cached_kernel(package, cache)
                if found:
                    return found
                got = _download(package, tmp)
                if isinstance(got, str):
                    raise RigError(f"apt-get download {package}: {got}")
            version = version_of(package)
            root = tmp / "root"
            r = subprocess.run([require_tool("dpkg-deb"), "-x", str(got), str(root)], capture_output=True, text=True)
            if r.returncode != 0:
                raise RigError(f"dpkg-deb -x {got.name}: {_last_line(r.stderr)}")
            got.unlink()
            k = Kernel(package, version, root)
            if not k.vmlinuz.is_file() or not k.modules_dir.is_dir():
                raise RigError(f"{package}: expected boot/vmlinuz-{version} and lib/modules/{version} in the package, found neither")
            r = subprocess.run([require_tool("depmod"), "-b", str(root), version], capture_output=True, text=True)
            if r.returncode != 0:
                raise RigError(f"depmod -b {root} {version}: {_last_line(r.stderr)}")
            (tmp / ".ready").write_text(package + "\n")
            final = cache / version
            if final.exists():
                shutil.rmtree(final)
            os.rename(tmp, final)
            say(f"kernel {version} ready")
            return Kernel(package, version, final / "root")
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


def extract_vmlinux(bzimage: bytes) -> bytes | None:
    """The ELF kernel inside a bzImage compressed with xz or gzip, or None if not found.

    Under TCG, decompressing the kernel at boot costs about 3 s; QEMU boots the ELF directly
    through its PVH entry point (``CONFIG_PVH``), so the runner decompresses it once, here.
    """
    for magic, make in ((b"\xfd7zXZ\x00", lambda: lzma.LZMADecompressor()), (b"\x1f\x8b\x08\x00", lambda: zlib.decompressobj(16 + zlib.MAX_WBITS))):
        start = bzimage.find(magic)
        while start != -1:
            try:
                out = make().decompress(bzimage[start:])
            except (lzma.LZMAError, zlib.error):
                out = b""
            if out[:4] == b"\x7fELF":
                return out
            start = bzimage.find(magic, start + 1)
    return None


def ensure_vmlinux(kernel: Kernel) -> Path | None:
    """The decompressed kernel in the cache (made once), or None when this bzImage has none we can read."""
    path = kernel.vmlinux
    if path.is_file():
        return path
    elf = extract_vmlinux(kernel.vmlinuz.read_bytes())
    if elf is None:
        return None
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(elf)
    os.replace(tmp, path)
    return path


def module_closure(kernel: Kernel, modules: list[str]) -> list[Path]:
    """The module files that load ``modules`` with their dependencies, in load order.

    Uses ``modprobe -d ROOT -S VERSION --show-depends``; built-in modules need no file.

    Raises
    ------
    RigError
        A module is unknown to this kernel.
    """
    modprobe = require_tool("modprobe", "to list the guest kernel's module dependencies")
    order: list[Path] = []
    for mod in modules:
        r = subprocess.run(
            [modprobe, "-d", str(kernel.root), "-S", kernel.version, "--show-depends", mod],
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            raise RigError(f"module {mod} of kernel {kernel.version}: {_last_line(r.stderr)}")
        for line in r.stdout.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] == "insmod":
                p = Path(parts[1])
                if p not in order:
                    order.append(p)
    return order
