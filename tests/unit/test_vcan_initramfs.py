"""The VM's initramfs: the newc cpio writer (checked against GNU cpio), busybox, init script, modules."""

from __future__ import annotations

import gzip
import lzma
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rig.errors import RigError
from rig.vcan import initramfs as ir
from rig.vcan.kernel import cached_kernel, kernel_package

needs_cpio = pytest.mark.skipif(shutil.which("cpio") is None, reason="GNU cpio is not installed (apt-get install cpio)")


def sample_entries() -> list[ir.Entry]:
    return [
        ir.directory("bin"),
        ir.directory("etc", 0o700),
        ir.regular("bin/tool", b"#!/bin/sh\necho hi\n", 0o755),
        ir.regular("etc/odd", b"x" * 5),  # length not a multiple of 4: padding
        ir.regular("etc/empty", b""),
        ir.symlink("bin/sh", "tool"),
        ir.char_device("console", 5, 1),
    ]


def test_cpio_round_trips_through_our_reader():
    ents = sample_entries()
    blob = ir.cpio_newc(ents)
    assert len(blob) % 4 == 0
    assert ir.read_cpio_newc(blob) == ents


@needs_cpio
def test_gnu_cpio_lists_and_extracts_our_archive(tmp_path):
    blob = ir.cpio_newc(sample_entries())
    listing = subprocess.run(["cpio", "-t", "-v", "--quiet"], input=blob, capture_output=True, check=True).stdout.decode()
    rows = {line.split()[-1] if "->" not in line else line.split()[-3]: line for line in listing.splitlines()}
    assert set(rows) == {"bin", "etc", "bin/tool", "etc/odd", "etc/empty", "bin/sh", "console"}
    assert rows["console"].startswith("crw-------") and re.search(r"\b5,\s+1\b", rows["console"]), rows["console"]
    assert rows["bin/sh"].startswith("lrwxrwxrwx") and rows["bin/sh"].endswith("bin/sh -> tool")
    assert rows["etc"].startswith("drwx------")
    out = tmp_path / "x"
    out.mkdir()
    subprocess.run(
        ["cpio", "-i", "-d", "--quiet", "--no-absolute-filenames", "bin", "bin/*", "etc", "etc/*"],
        input=blob,
        cwd=out,
        check=True,
    )
    assert (out / "bin/tool").read_bytes() == b"#!/bin/sh\necho hi\n"
    assert (out / "bin/tool").stat().st_mode & 0o777 == 0o755
    assert (out / "etc/odd").read_bytes() == b"xxxxx"
    assert (out / "etc/empty").read_bytes() == b""
    assert (out / "bin/sh").is_symlink() and (out / "bin/sh").readlink() == Path("tool")


def test_static_elf_detection(tmp_path):
    assert not ir.is_static_elf(Path(sys.executable).resolve()), "the Python interpreter is dynamically linked"
    junk = tmp_path / "junk"
    junk.write_bytes(b"#!/bin/sh\n" * 10)
    with pytest.raises(RigError, match="expected an ELF executable"):
        ir.is_static_elf(junk)


@pytest.mark.skipif(not Path("/bin/busybox").exists(), reason="busybox is not installed")
def test_busybox_is_static_or_refused():
    if ir.is_static_elf(Path("/bin/busybox")):
        assert ir.static_busybox() == Path("/bin/busybox")
    else:
        with pytest.raises(RigError, match="busybox-static"):
            ir.static_busybox()


def test_init_script_is_filled_in_and_parses():
    script = ir.init_script()
    assert "@" not in script.replace("$@", "").replace('"$@"', "")
    assert "vcan0 vcan1" in script and f"qlen {ir.VCAN_TXQUEUELEN}" in script
    assert "/proc/sys/kernel/modprobe" in script and "/newroot/dev/shm" in script
    shell = shutil.which("busybox")
    if shell is None:
        pytest.skip("busybox is not installed: cannot parse the init script with its own shell")
    for text in (script, ir.MODPROBE_WRAPPER):
        r = subprocess.run([shell, "sh", "-n"], input=text, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


def test_module_bytes_decompresses_xz_and_refuses_other_suffixes(tmp_path):
    raw = b"\x7fELF module" * 100
    (tmp_path / "a.ko").write_bytes(raw)
    (tmp_path / "b.ko.xz").write_bytes(lzma.compress(raw))
    (tmp_path / "c.ko.zst").write_bytes(b"zstd")
    assert ir.module_bytes(tmp_path / "a.ko") == raw
    assert ir.module_bytes(tmp_path / "b.ko.xz") == raw
    with pytest.raises(RigError, match=r"expected \.ko or \.ko\.xz, got \.ko\.zst"):
        ir.module_bytes(tmp_path / "c.ko.zst")


def test_image_is_deterministic_and_lists_modules_in_order(tmp_path):
    mods = []
    for i, name in enumerate(("virtio_ring.ko", "virtio.ko", "9p.ko.xz")):
        p = tmp_path / name
        data = f"module {i}".encode()
        p.write_bytes(lzma.compress(data) if name.endswith(".xz") else data)
        mods.append(p)
    fake_busybox = tmp_path / "busybox"
    fake_busybox.write_bytes(b"\x7fELF busybox bytes")
    a = ir.build_image(fake_busybox, mods)
    assert a == ir.build_image(fake_busybox, mods)
    ents = {e.name: e for e in ir.read_cpio_newc(gzip.decompress(a))}
    assert ents["modules.list"].data.decode().split() == ["00-virtio_ring.ko", "01-virtio.ko", "02-9p.ko"]
    assert ents["modules/02-9p.ko"].data == b"module 2"
    assert ents["dev/console"].rdev == (5, 1) and ents["dev/console"].mode == ir.S_IFCHR | 0o600
    assert ents["init"].mode == ir.S_IFREG | 0o755 and ents["init"].data.decode() == ir.init_script()
    assert ents["bin/busybox"].data == fake_busybox.read_bytes()
    names = [e.name for e in ir.read_cpio_newc(gzip.decompress(a))]
    assert names.index("modules") < names.index("modules/00-virtio_ring.ko"), "directories must precede their contents"


def test_real_initramfs_from_the_cached_kernel(tmp_path):
    kernel = cached_kernel(kernel_package()[0])
    if kernel is None:
        pytest.skip("the guest kernel is not cached yet (run `rig vcan prepare`)")
    mods = ir.module_closure(kernel, list(ir.BOOT_MODULES))
    names = [m.name.split(".ko")[0] for m in mods]
    for needed in ("virtio_pci", "9pnet_virtio", "9p", "overlay", "9pnet", "virtio_ring"):
        assert needed in names
    assert names.index("virtio_ring") < names.index("virtio_pci")
    assert names.index("9pnet") < names.index("9p")
    path = ir.ensure_initramfs(kernel, tmp_path)
    assert path.parent == tmp_path and path.stat().st_size < 3_000_000
    assert ir.ensure_initramfs(kernel, tmp_path) == path
    with pytest.raises(RigError, match="no-such-module"):
        ir.module_closure(kernel, ["no-such-module"])
