"""The VM runner end to end on this host: boot, vcan0/vcan1, file sharing, and the exit codes.

Slow (each boot takes about 6-8 s under TCG) and skipped until the guest kernel is cached
(``rig vcan prepare``), so the host suite never downloads 71 MB by itself.
"""

from __future__ import annotations

import io
import os

import pytest

from rig.vcan import vm
from rig.vcan.kernel import cached_kernel, kernel_package
from rig.vcan.tools import find_tool

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(find_tool("qemu-system-x86_64") is None, reason="qemu-system-x86 is not installed"),
    pytest.mark.skipif(cached_kernel(kernel_package()[0]) is None, reason="the guest kernel is not cached (run `rig vcan prepare`)"),
]

GUEST_CHECK = r"""
set -e
k=$(uname -r)
[ "$k" = "$EXPECT_KERNEL" ] || { echo "kernel $k"; exit 10; }
for i in vcan0 vcan1; do
    [ -e /sys/class/net/$i ] || { echo "no $i"; exit 11; }
    [ "$(cat /sys/class/net/$i/tx_queue_len)" = 1000 ] || exit 12
    [ $(( $(cat /sys/class/net/$i/flags) & 1 )) = 1 ] || { echo "$i down"; exit 13; }
done
[ "$(pwd)" = "$EXPECT_CWD" ] || exit 14
[ "$TERM" = dumb ] && [ "$RIG_IN_VM" = 1 ] && [ "$RIG_BOOT_TEST" = "a b" ] || exit 15
[ -d /dev/shm ] || exit 16
echo scratch > overlay-only.txt      # lands in the guest's RAM overlay only
echo shared > "$RW_DIR/from-guest.txt"
printf 'line one\nline two\n'
exit 42
"""


def test_boot_runs_the_command_and_returns_its_code(tmp_path):
    rw = tmp_path / "rw"
    rw.mkdir()
    env = vm.guest_env(os.environ, {"RIG_BOOT_TEST": "a b", "EXPECT_KERNEL": cached_kernel(kernel_package()[0]).version, "EXPECT_CWD": str(tmp_path), "RW_DIR": str(rw)})
    out = io.BytesIO()
    spec = vm.VmSpec(command=["sh", "-c", GUEST_CHECK], cwd=str(tmp_path), env=env, timeout_s=180, rw_dirs=[str(rw)])
    code = vm.run_in_vm(spec, out=out, log=lambda m: None)
    text = out.getvalue().decode(errors="replace")
    assert code == 42, text
    assert "line one\nline two\n" in text and "\r" not in text
    assert (rw / "from-guest.txt").read_text() == "shared\n"
    assert not (tmp_path / "overlay-only.txt").exists(), "the host root must be read-only in the guest"


def test_timeout_kills_the_vm_and_gives_124(tmp_path):
    spec = vm.VmSpec(command=["sleep", "600"], cwd=str(tmp_path), env=vm.guest_env(os.environ), timeout_s=3.0)
    lines = []
    assert vm.run_in_vm(spec, out=io.BytesIO(), log=lines.append) == vm.EXIT_TIMEOUT
    assert any("did not finish within 3 s" in ln for ln in lines)


def test_a_timeout_says_the_command_had_started_and_the_guest_still_ran(tmp_path):
    spec = vm.VmSpec(command=["sleep", "600"], cwd=str(tmp_path), env=vm.guest_env(os.environ), timeout_s=40.0)
    lines = []
    assert vm.run_in_vm(spec, out=io.BytesIO(), log=lines.append) == vm.EXIT_TIMEOUT
    (line,) = [ln for ln in lines if ln.startswith("timeout:")]
    assert "the command ran about" in line and "command at" in line and "it was still running" in line, line


def test_a_boot_that_does_not_reach_the_command_is_tried_again_then_given_up(tmp_path):
    # no guest reaches its command within 1 s of QEMU's start (a boot takes 5-10 s): two boots, then 125
    spec = vm.VmSpec(command=["true"], cwd=str(tmp_path), env=vm.guest_env(os.environ), timeout_s=60.0,
                     boot_timeout_s=1.0, boot_attempts=2)
    lines = []
    assert vm.run_in_vm(spec, out=io.BytesIO(), log=lines.append) == vm.EXIT_NO_STATUS
    assert lines[0].startswith("boot 1: the guest did not start the command within 1 s (") and lines[0].endswith("booting again"), lines
    assert lines[1].startswith("boot 2: ") and lines[1].endswith("giving up"), lines
    assert "no boot of 2 reached the command" in lines[2], lines


def test_guest_without_exit_code_gives_125(tmp_path):
    # the command powers the guest off itself (magic SysRq "o"), so /init never writes the rc file
    spec = vm.VmSpec(command=["sh", "-c", "echo o >/proc/sysrq-trigger; sleep 60"], cwd=str(tmp_path), env=vm.guest_env(os.environ), timeout_s=180)
    lines = []
    assert vm.run_in_vm(spec, out=io.BytesIO(), log=lines.append) == vm.EXIT_NO_STATUS
    assert any("the guest gave no exit code" in ln for ln in lines), lines
