"""Host-side pieces of the VM runner: the guest's run.sh (run here by the same /bin/sh), the
environment passed in, the QEMU command line, the kernel cache names and the CLI's errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rig.cli.main import main
from rig.errors import RigError, UsageError
from rig.vcan import kernel as kmod
from rig.vcan import vm
from rig.vcan.tools import require_tool


def run_guest_script(spec: vm.VmSpec, tmp_path: Path) -> subprocess.CompletedProcess:
    """Run run.sh exactly as /init does in the guest: ``env -i /bin/sh run.sh``."""
    script = tmp_path / "run.sh"
    script.write_text(vm.run_script(spec))
    return subprocess.run(["/usr/bin/env", "-i", "/bin/sh", str(script)], capture_output=True, text=True, timeout=30)


def test_run_script_sets_cwd_env_and_argv_exactly(tmp_path):
    work = tmp_path / "dir with 'quotes' and $x"
    work.mkdir()
    env = {"PATH": os.environ["PATH"], "RIG_NAME": "a b", "ODD": "it's $HOME `x` \\ \"q\""}
    argv = [sys.executable, "-c", "import os, sys, json; print(json.dumps([os.getcwd(), sys.argv[1:], {k: os.environ.get(k) for k in ('RIG_NAME', 'ODD', 'HOME')}]))", "arg one", "$NOT_EXPANDED", "*"]
    r = run_guest_script(vm.VmSpec(command=argv, cwd=str(work), env=env), tmp_path)
    assert r.returncode == 0, r.stderr
    cwd, args, seen = json.loads(r.stdout)
    assert cwd == str(work)
    assert args == ["arg one", "$NOT_EXPANDED", "*"]
    assert seen == {"RIG_NAME": "a b", "ODD": env["ODD"], "HOME": None}


@pytest.mark.parametrize("code", [0, 3, 42, 255])
def test_run_script_returns_the_command_exit_code(tmp_path, code):
    spec = vm.VmSpec(command=["sh", "-c", f"exit {code}"], cwd=str(tmp_path), env={"PATH": "/usr/bin:/bin"})
    assert run_guest_script(spec, tmp_path).returncode == code


def test_run_script_missing_command_is_127_and_bad_cwd_is_125(tmp_path):
    spec = vm.VmSpec(command=["no-such-program-here"], cwd=str(tmp_path), env={"PATH": "/usr/bin:/bin"})
    assert run_guest_script(spec, tmp_path).returncode == 127
    spec = vm.VmSpec(command=["true"], cwd=str(tmp_path / "gone"), env={"PATH": "/usr/bin:/bin"})
    r = run_guest_script(spec, tmp_path)
    assert r.returncode == vm.EXIT_NO_STATUS
    assert "vm: cannot enter" in r.stdout


def test_run_script_refuses_bad_variable_names_and_no_command(tmp_path):
    with pytest.raises(UsageError, match="environment variable name '1X'"):
        vm.run_script(vm.VmSpec(command=["true"], cwd="/", env={"1X": "v"}))
    with pytest.raises(UsageError, match="expected a command"):
        vm.run_script(vm.VmSpec(command=[], cwd="/", env={}))


def test_guest_env_passes_rig_and_locale_and_forces_term():
    # (RIG_OWNER, a host pid, means nothing in the guest: not passed)
    host = {"PATH": "/x/bin:/usr/bin", "HOME": "/home/u", "RIG_NAME": "r1", "RIG_RUN_ROOT": "/tmp/rr", "LC_ALL": "C", "TERM": "xterm-256color", "SSH_AUTH_SOCK": "/s", "DISPLAY": ":0", "VIRTUAL_ENV": "/v", "RIG_OWNER": "4242"}
    env = vm.guest_env(host, {"EXTRA": "1", "TERM": "dumb"})
    assert env == {"PATH": "/x/bin:/usr/bin", "HOME": "/home/u", "RIG_NAME": "r1", "RIG_RUN_ROOT": "/tmp/rr", "LC_ALL": "C", "VIRTUAL_ENV": "/v", "TERM": "dumb", "RIG_IN_VM": "1", "EXTRA": "1"}
    assert vm.guest_env({})["PATH"].endswith("/sbin") and vm.guest_env({})["HOME"] == "/root"


def test_qemu_command_line_is_tcg_without_network_and_root_read_only(tmp_path):
    k = kmod.Kernel("linux-image-6.1.0-58-amd64", "6.1.0-58-amd64", tmp_path / "root")
    spec = vm.VmSpec(command=["true"], cwd="/", env={}, mem_mb=768, cpus=1, rw_dirs=[str(tmp_path)])
    argv = vm.qemu_argv("qemu-system-x86_64", k, tmp_path / "initrd", tmp_path / "exch", spec)
    pairs = {flag: argv[argv.index(flag) + 1] for flag in ("-accel", "-nic", "-m", "-smp", "-kernel")}
    assert pairs["-accel"] == "tcg,thread=multi"
    assert pairs["-nic"] == "none" and pairs["-m"] == "768" and pairs["-smp"] == "1"
    assert pairs["-kernel"].endswith("boot/vmlinuz-6.1.0-58-amd64")
    virtfs = [argv[i + 1] for i, a in enumerate(argv) if a == "-virtfs"]
    assert virtfs[0].startswith("local,path=/,mount_tag=hostroot,") and virtfs[0].endswith("readonly=on")
    assert "mount_tag=exchange" in virtfs[1] and "readonly" not in virtfs[1]
    assert f"path={tmp_path},mount_tag=rw0" in virtfs[2]
    assert "-no-reboot" in argv and "-enable-kvm" not in argv
    with pytest.raises(UsageError, match="comma"):
        vm.qemu_argv("q", k, tmp_path, tmp_path, vm.VmSpec(command=["true"], cwd="/", env={}, rw_dirs=["/a,b"]))


def test_kernel_package_names_and_cache_location(monkeypatch, tmp_path):
    assert kmod.version_of("linux-image-6.1.0-58-amd64") == "6.1.0-58-amd64"
    with pytest.raises(RigError, match="expected a name like linux-image-6.1.0-58-amd64"):
        kmod.version_of("linux-headers-6.1.0-58-amd64")
    monkeypatch.delenv("RIG_VCAN_KERNEL", raising=False)
    assert kmod.kernel_package() == (kmod.KERNEL_PACKAGE, False)
    monkeypatch.setenv("RIG_VCAN_KERNEL", "linux-image-6.1.0-60-amd64")
    assert kmod.kernel_package() == ("linux-image-6.1.0-60-amd64", True)
    monkeypatch.setenv("RIG_VCAN_KERNEL", "vmlinuz")
    with pytest.raises(RigError):
        kmod.kernel_package()
    monkeypatch.delenv("RIG_VCAN_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert kmod.cache_root() == tmp_path / "vce-hil-rig" / "vm"
    monkeypatch.setenv("RIG_VCAN_CACHE", str(tmp_path / "c"))
    assert kmod.cache_root() == tmp_path / "c"
    assert kmod.cached_kernel("linux-image-6.1.0-58-amd64") is None  # empty cache: nothing half-made counts
    (tmp_path / "c" / "6.1.0-58-amd64" / "root" / "boot").mkdir(parents=True)
    (tmp_path / "c" / "6.1.0-58-amd64" / "root" / "boot" / "vmlinuz-6.1.0-58-amd64").write_bytes(b"k")
    assert kmod.cached_kernel("linux-image-6.1.0-58-amd64") is None  # no modules.dep, no .ready


def test_missing_tool_names_its_package():
    with pytest.raises(RigError, match=r"rig-no-such-tool not found \(to test\): install the Debian package rig-no-such-tool"):
        require_tool("rig-no-such-tool", "to test")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["vcan", "vm"], "error: rig vcan vm: expected a command after --"),
        (["vcan", "vm", "--"], "error: rig vcan vm: expected a command after --"),
        (["vcan", "vm", "--timeout", "0", "--", "true"], "error: --timeout: expected a positive number of seconds, got 0"),
        (["vcan", "vm", "--mem", "64", "--", "true"], "error: --mem: expected at least 128 MB (512 recommended), got 64"),
        (["vcan", "vm", "--boot-timeout", "0", "--", "true"], "error: --boot-timeout: expected a positive number of seconds, got 0"),
        (["vcan", "vm", "--boot-attempts", "0", "--", "true"], "error: --boot-attempts: expected at least 1, got 0"),
        (["vcan", "vm", "--rw", "/no/such/dir", "--", "true"], "error: --rw /no/such/dir: expected an existing directory"),
        (["vcan", "vm", "-e", "RIG_SURELY_UNSET_VAR", "--", "true"], "error: -e RIG_SURELY_UNSET_VAR: not set in this environment"),
        (["vcan", "vm", "-e", "9BAD=1", "--", "true"], "error: environment variable name '9BAD'"),
        (["vcan", "up", "bad/name"], "error: interface name 'bad/name': expected 1 to 15 letters"),
        (["vcan", "nope"], "error: rig vcan: argument ACTION: invalid choice: 'nope'"),
    ],
)
def test_cli_errors_are_one_line_exit_2(capsys, monkeypatch, argv, message):
    monkeypatch.delenv("RIG_SURELY_UNSET_VAR", raising=False)
    try:
        code = main(argv)
    except SystemExit as e:  # argparse errors leave through OneLineParser.error
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith(message), err
    assert err.count("\n") == 1


def test_vcan_up_here_says_why_not(capsys):
    """This machine's kernel has no vcan; elsewhere a non-root user gets the root message."""
    if os.geteuid() == 0 and (Path("/sys/module/vcan").exists() or subprocess.run(["modprobe", "-n", "vcan"], capture_output=True).returncode == 0):
        pytest.skip("this kernel has vcan and we are root: tests/vcan covers rig vcan up")
    assert main(["vcan", "up"]) == 2
    err = capsys.readouterr().err.strip()
    if os.geteuid() != 0:
        assert err.startswith("error: rig vcan up: needs root")
    else:
        assert err.startswith("error: rig vcan up: this kernel has no vcan support (modprobe vcan: ")
        assert err.endswith("use `rig vcan vm -- CMD` to run in a VM that has it")
    assert "\n" not in err


@pytest.mark.parametrize("codec", ["xz", "gzip"])
def test_extract_vmlinux_finds_the_compressed_elf(codec):
    import gzip
    import lzma

    elf = b"\x7fELF" + bytes(range(256)) * 50
    packed = lzma.compress(elf, format=lzma.FORMAT_XZ) if codec == "xz" else gzip.compress(elf, mtime=0)
    decoy = lzma.compress(b"not an elf", format=lzma.FORMAT_XZ)  # a stream that is no kernel comes first
    bzimage = b"MZ setup code " + decoy + b"\0" * 13 + packed + b"trailing data"
    assert kmod.extract_vmlinux(bzimage) == elf
    assert kmod.extract_vmlinux(b"MZ no payload here") is None


def test_extract_vmlinux_of_the_cached_kernel():
    k = kmod.cached_kernel(kmod.kernel_package()[0])
    if k is None:
        pytest.skip("the guest kernel is not cached yet (run `rig vcan prepare`)")
    path = kmod.ensure_vmlinux(k)
    assert path is not None and path.read_bytes()[:4] == b"\x7fELF"
    assert path.stat().st_size > k.vmlinuz.stat().st_size


def _guest_stage_function(exchange: Path) -> str:
    """The init script's own ``stage`` function, writing to ``exchange`` instead of /exchange."""
    from rig.vcan.initramfs import init_script

    line = next(ln for ln in init_script().splitlines() if ln.startswith("stage() {"))
    return line.replace("/exchange/", f"{exchange}/")


def test_the_host_reads_the_stages_the_guest_init_writes(tmp_path):
    assert vm.guest_state(tmp_path).describe().startswith("the guest never reached its init's mounts")
    sh = _guest_stage_function(tmp_path) + "\nstage mounted\nstage root\n"
    subprocess.run(["/bin/sh", "-c", sh], check=True)
    st = vm.guest_state(tmp_path)
    assert [name for name, _ in st.stages] == ["mounted", "root"] and not st.started
    assert st.stages[0][1] <= st.stages[1][1] and st.silent_s is None
    subprocess.run(["/bin/sh", "-c", _guest_stage_function(tmp_path) + "\nstage command\n"], check=True)
    assert vm.guest_state(tmp_path).started


def test_a_silent_heartbeat_says_the_guest_stopped_running(tmp_path):
    (tmp_path / "stages").write_text("mounted 1.5\nroot 2.0\ncommand 3.25\ngarbage\n")
    (tmp_path / "alive").write_text("100.0\n")
    now = (tmp_path / "alive").stat().st_mtime
    fresh = vm.guest_state(tmp_path, now=now + 3).describe()
    assert "command at 3.2 s" in fresh and "it was still running" in fresh
    stale = vm.guest_state(tmp_path, now=now + 600).describe()
    assert "last heartbeat was 600 s before (it had stopped running" in stale


@pytest.mark.parametrize("buffering", [-1, 0], ids=["buffered", "raw"])
def test_the_console_reaches_a_non_blocking_output_whole(tmp_path, buffering):
    # a CI log collector may hand the runner a non-blocking stdout: a full pipe must not drop or stop the console
    import threading
    import time

    src_r, src_w = os.pipe()
    dst_r, dst_w = os.pipe()
    os.set_blocking(dst_w, False)
    payload = (b"line\r\n" * 40000)  # 240 kB, far more than a pipe holds
    got = bytearray()

    def slow_reader():
        time.sleep(0.3)  # let the pipe fill first
        while chunk := os.read(dst_r, 4096):
            got.extend(chunk)

    reader = threading.Thread(target=slow_reader)
    reader.start()
    with open(src_r, "rb", buffering=0) as src, open(dst_w, "wb", buffering=buffering) as dst:
        feeder = threading.Thread(target=lambda: (os.write(src_w, payload), os.close(src_w)))
        feeder.start()
        vm._stream(src, dst)
        feeder.join()
    reader.join(10)
    os.close(dst_r)
    assert bytes(got) == payload.replace(b"\r", b"")


def test_the_runners_own_lines_reach_a_non_blocking_stderr_whole(tmp_path):
    # stdout and stderr are often one pipe in CI: O_NONBLOCK set on it for the console holds for both
    code = ("import os, sys\n"
            "from rig.vcan import vm\n"
            "os.set_blocking(2, False)\n"
            "for i in range(300):\n"
            "    vm._say(f'line {i} ' + 'x' * 500)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, cwd=Path(__file__).resolve().parents[2])
    import time

    time.sleep(1.0)  # the pipe (64 kB) fills long before the 150 kB are written
    err = p.stderr.read().decode()
    assert p.wait(30) == 0, err[-2000:]
    lines = err.splitlines()
    assert len(lines) == 300 and lines[-1].startswith("vm: line 299 "), lines[-3:]
