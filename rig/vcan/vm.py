"""Run one command inside a small QEMU VM whose stock Debian kernel has SocketCAN, vcan0 and vcan1.

The guest has no disk and no network device. It sees the host's ``/`` read-only over 9p, under
a tmpfs overlay (writes inside the guest land in RAM and vanish with it), so the command runs
with the host's programs, the same working directory, ``PATH`` and virtualenv. Directories given
with ``rw_dirs`` are mounted read-write at their own paths, so results (JUnit files, logs) reach
the host. The guest's console (the command's stdout and stderr together) is streamed to the
caller's stdout with the serial line's ``\\r`` removed.

Exit codes of :func:`run_in_vm` (and ``rig vcan vm``):

=====  ====================================================================
code   meaning
=====  ====================================================================
0-255  the command's own exit code (126/127: not executable / not found)
124    the timeout expired; the VM was killed (as ``timeout(1)`` reports it)
125    the guest gave no exit code: it failed before or while starting the
       command (its ``vm: ...`` line says why), or QEMU itself failed
2      (from the CLI) the VM could not be prepared: one ``error: ...`` line
=====  ====================================================================

A boot that has not started the command within ``boot_timeout_s`` is killed and tried again (up
to ``boot_attempts`` boots); a ``vm: ...`` line then says how far it came. The guest tells the
host its stages and a heartbeat through the exchange directory (see :mod:`rig.vcan.initramfs`),
so a timeout also says whether the command had started and whether the guest was still running.

Only TCG is used (``-accel tcg,thread=multi``): KVM on these machines runs only specially built
kernels, and a stock kernel hangs under it after the BIOS. Python is about 15x slower in the
guest than on the host; boot plus power-off takes about 5.5 s.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from rig.errors import UsageError
from rig.vcan import initramfs
from rig.vcan.initramfs import ensure_initramfs
from rig.vcan.kernel import Kernel, cache_root, ensure_kernel, ensure_vmlinux
from rig.vcan.tools import require_tool

EXIT_TIMEOUT = 124
EXIT_NO_STATUS = 125

DEFAULT_TIMEOUT_S = 600.0
#: The guest must reach its command this many seconds after QEMU starts, or it is booted again
#: (here it takes 5-10 s; a TCG guest that stalls in its boot stays stalled).
DEFAULT_BOOT_TIMEOUT_S = 120.0
#: Boots in all before giving up on a guest that does not reach its command.
DEFAULT_BOOT_ATTEMPTS = 3
#: How often the runner looks at QEMU and the exchange directory (seconds).
POLL_S = 0.25
DEFAULT_MEM_MB = 512
DEFAULT_CPUS = 2

#: Variables passed from the caller's environment into the guest when they are set.
#: PYTHONDONTWRITEBYTECODE is left out on purpose: in the guest, byte code goes to the RAM
#: overlay (never to the host), and compiling a module once per VM instead of once per process
#: saves seconds per Python start under TCG.
PASSED_ENV = (
    "PATH",
    "HOME",
    "USER",
    "LOGNAME",
    "LANG",
    "LANGUAGE",
    "TZ",
    "VIRTUAL_ENV",
    "PYTHONPATH",
    "PYTHONHASHSEED",
    "PYTHONUNBUFFERED",
    "PYTEST_ADDOPTS",
    "CI",
    "XDG_CACHE_HOME",
)
#: Prefixes of variables passed through as well.
PASSED_PREFIXES = ("RIG_", "LC_")
#: Never passed: a host process id means nothing in the guest (``$RIG_OWNER``, see rig.owner).
HOST_ONLY_ENV = ("RIG_OWNER",)
#: Always set in the guest: the serial console is no terminal, and pytest's summary stays plain.
FORCED_ENV = {"TERM": "dumb", "RIG_IN_VM": "1"}

#: ``mitigations=off``: the guest runs only our own tests, and speculative-execution workarounds
#: cost syscall time under TCG.
KERNEL_CMDLINE = "console=ttyS0 quiet loglevel=3 panic=-1 mitigations=off rdinit=/init"


@dataclass
class VmSpec:
    """What to run and with what.

    Attributes
    ----------
    command : list[str]
        The program and its arguments (run with ``exec`` in the guest, not through a shell).
    cwd : str
        Working directory in the guest (an absolute host path).
    env : dict[str, str]
        The command's whole environment.
    timeout_s : float
        Wall-clock limit for the VM, boot included (all boots together).
    boot_timeout_s : float
        A boot that has not started the command after this many seconds is killed and tried
        again, up to ``boot_attempts`` boots in all, while at least this long of ``timeout_s``
        is left.
    boot_attempts : int
        Boots in all.
    mem_mb : int
        Guest memory.
    cpus : int
        Guest CPUs (TCG threads).
    rw_dirs : list[str]
        Host directories mounted read-write at the same paths.
    """

    command: list[str]
    cwd: str
    env: dict[str, str]
    timeout_s: float = DEFAULT_TIMEOUT_S
    boot_timeout_s: float = DEFAULT_BOOT_TIMEOUT_S
    boot_attempts: int = DEFAULT_BOOT_ATTEMPTS
    mem_mb: int = DEFAULT_MEM_MB
    cpus: int = DEFAULT_CPUS
    rw_dirs: list[str] = field(default_factory=list)


def guest_env(environ: Mapping[str, str], extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment the command gets in the guest, taken from the caller's ``environ``.

    Variables in :data:`PASSED_ENV` and those starting with ``RIG_`` or ``LC_`` pass through (but
    :data:`HOST_ONLY_ENV`);
    ``TERM=dumb`` and ``RIG_IN_VM=1`` are forced; ``extra`` (``-e NAME=VALUE``) is applied last.
    """
    env = {k: v for k, v in environ.items()
           if (k in PASSED_ENV or k.startswith(PASSED_PREFIXES)) and k not in HOST_ONLY_ENV}
    env.setdefault("PATH", "/usr/local/bin:/usr/bin:/bin:/usr/local/sbin:/usr/sbin:/sbin")
    env.setdefault("HOME", "/root")
    env.update(FORCED_ENV)
    env.update(extra or {})
    return env


def _check_env_name(name: str) -> str:
    if not name or not (name[0].isalpha() or name[0] == "_") or not all(c.isalnum() or c == "_" for c in name):
        raise UsageError(f"environment variable name {name!r}: expected letters, digits and '_', not starting with a digit")
    return name


def run_script(spec: VmSpec) -> str:
    """The guest's ``run.sh``: enter the working directory, set the environment, exec the command.

    It runs under ``env -i``, so the command sees exactly ``spec.env`` (plus the shell's PWD).
    """
    if not spec.command:
        raise UsageError("rig vcan vm: expected a command after --, got none")
    lines = [
        "# written by rig.vcan.vm: run in the guest's chroot by /init",
        f"cd -- {shlex.quote(spec.cwd)} || {{ echo \"vm: cannot enter {shlex.quote(spec.cwd)}\"; exit {EXIT_NO_STATUS}; }}",
    ]
    for k in sorted(spec.env):
        lines.append(f"export {_check_env_name(k)}={shlex.quote(spec.env[k])}")
    lines.append("exec " + " ".join(shlex.quote(a) for a in spec.command))
    return "\n".join(lines) + "\n"


def vm_conf(kernel: Kernel, exchange: Path) -> str:
    """The shell variables /init sources from the exchange directory."""
    pairs = {
        "RIG_VM_KVER": kernel.version,
        "RIG_VM_KMODULES": str(kernel.modules_dir.resolve()),
        "RIG_VM_EXCHANGE": str(exchange.resolve()),
    }
    return "".join(f"{k}={shlex.quote(v)}\n" for k, v in pairs.items())


def _virtfs(path: str, tag: str, readonly: bool) -> str:
    if "," in path:
        raise UsageError(f"directory {path!r}: QEMU cannot share a path that contains a comma")
    opt = f"local,path={path},mount_tag={tag},security_model=none,multidevs=remap"
    return opt + (",readonly=on" if readonly else "")


#: A minimal firmware that jumps straight to the kernel (in Debian's qemu-system-data); else SeaBIOS.
QBOOT_ROM = Path("/usr/share/qemu/qboot.rom")


def qemu_argv(qemu: str, kernel: Kernel, initrd: Path, exchange: Path, spec: VmSpec, *, boot_image: Path | None = None) -> list[str]:
    """The QEMU command line (TCG, no network, no disk, serial console on stdout).

    ``boot_image`` is the decompressed kernel when there is one (faster: see
    :func:`rig.vcan.kernel.ensure_vmlinux`), else the packaged bzImage is booted.
    """
    argv = [
        qemu,
        "-M", "q35",
        "-accel", "tcg,thread=multi",
        "-cpu", "max",
        "-smp", str(spec.cpus),
        "-m", str(spec.mem_mb),
        "-nodefaults", "-no-user-config", "-no-reboot",
        "-display", "none",
        "-serial", "stdio",
        "-nic", "none",
        "-device", "virtio-rng-pci",
        "-kernel", str(boot_image or kernel.vmlinuz),
        "-initrd", str(initrd),
        "-append", KERNEL_CMDLINE,
        "-virtfs", _virtfs("/", "hostroot", True),
        "-virtfs", _virtfs(str(exchange.resolve()), "exchange", False),
    ]  # fmt: skip
    if QBOOT_ROM.is_file():
        argv[1:1] = ["-bios", str(QBOOT_ROM)]
    for i, d in enumerate(spec.rw_dirs):
        argv += ["-virtfs", _virtfs(d, f"rw{i}", False)]
    return argv


def _write_all(dst, chunk: bytes) -> None:
    """Write ``chunk`` to ``dst`` whole and flush it, waiting while a non-blocking ``dst`` is full."""
    view = memoryview(chunk)
    while view:
        try:
            n = dst.write(view)
        except BlockingIOError as e:  # (a buffered file: what it took is in e.characters_written)
            n = e.characters_written
        if n is None or n < len(view):  # (a raw file says None, or takes a part, when it is full)
            time.sleep(0.01)
        view = view[n or 0:]
    while True:
        try:
            dst.flush()
            return
        except BlockingIOError:  # the buffer holds the rest: flush again when there is room
            time.sleep(0.01)


def _say(msg: str) -> None:
    """A ``vm: ...`` line on stderr (whole, also where stderr is a non-blocking pipe)."""
    try:
        sys.stderr.flush()  # (what was printed before goes first)
    except OSError:
        pass
    _write_all(sys.stderr.buffer, f"vm: {msg}\n".encode())


def _stream(src, dst) -> None:
    """Copy the console to ``dst`` as it comes, without the serial line's carriage returns.

    It reads QEMU's output to the end whatever becomes of ``dst``: a console that nobody drains
    would stop the guest at its next write.
    """
    broken = False
    while True:
        try:
            chunk = os.read(src.fileno(), 65536)
        except (OSError, ValueError):  # (closed under it: the boot is over)
            return
        if not chunk:
            return
        chunk = chunk.replace(b"\r", b"")
        if chunk and not broken:
            try:
                _write_all(dst, chunk)
            except (OSError, ValueError):
                broken = True


def _stop(proc: subprocess.Popen) -> None:
    """Kill QEMU if it still runs (the guest keeps nothing worth a clean shutdown)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@dataclass
class GuestState:
    """What the guest has told the host through the exchange directory (see rig.vcan.initramfs)."""

    #: stages reached, in order, with the guest's uptime (s) at each
    stages: list[tuple[str, float]]
    #: seconds since the guest last rewrote ``alive`` (None: it never did)
    silent_s: float | None

    @property
    def last_stage(self) -> str | None:
        return self.stages[-1][0] if self.stages else None

    @property
    def started(self) -> bool:
        """The guest has started the command."""
        return self.last_stage == "command"

    def describe(self) -> str:
        """Where the guest got to, in words."""
        if not self.stages:
            return "the guest never reached its init's mounts (the kernel's boot stalled or the 9p mounts failed)"
        where = ", ".join(f"{name} at {t:.1f} s" for name, t in self.stages)
        if self.silent_s is None:
            return f"the guest reached: {where}"
        beat = initramfs.HEARTBEAT_S
        alive = ("it was still running" if self.silent_s <= 4 * beat
                 else "it had stopped running (no process of ordinary priority got a CPU: a real-time task held them, or the guest hung)")
        return f"the guest reached: {where}; its last heartbeat was {self.silent_s:.0f} s before ({alive})"


def guest_state(exchange: Path, now: float | None = None) -> GuestState:
    """Read ``stages`` and ``alive`` from the exchange directory (``now``: a ``time.time()``)."""
    stages = []
    try:
        text = (exchange / "stages").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2:
            try:
                stages.append((parts[0], float(parts[1])))
            except ValueError:
                pass
    try:
        mtime = (exchange / "alive").stat().st_mtime
    except OSError:
        silent = None
    else:
        silent = max(0.0, (time.time() if now is None else now) - mtime)
    return GuestState(stages, silent)


def _clear_guest_files(exchange: Path) -> None:
    for name in ("stages", "alive", "rc"):
        (exchange / name).unlink(missing_ok=True)


def prepare(*, log=None) -> tuple[Kernel, Path, Path]:
    """Download and index the kernel and build the initramfs, as needed: (kernel, initrd, boot image)."""
    require_tool("qemu-system-x86_64", "to boot the VM")
    cache = cache_root()
    kernel = ensure_kernel(cache=cache, log=log)
    initrd = ensure_initramfs(kernel, cache)
    return kernel, initrd, ensure_vmlinux(kernel) or kernel.vmlinuz


@dataclass
class Boot:
    """How one boot ended: QEMU's exit code, or ``"stalled"`` (no command within the boot
    timeout) or ``"timeout"`` (the overall deadline passed); what the guest had said by then, and
    how long the boot had run (s)."""

    outcome: int | str
    state: GuestState
    ran_s: float


def _boot_once(argv: list[str], out, exchange: Path, spec: VmSpec, *, deadline: float) -> Boot:
    """Run QEMU once, until it exits, stalls in its boot or the deadline passes (it is killed then)."""
    t_boot = time.monotonic()
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, start_new_session=True)
    pump = threading.Thread(target=_stream, args=(proc.stdout, out), daemon=True)
    pump.start()
    started = False
    outcome: int | str
    try:
        while True:
            now = time.monotonic()
            code = proc.poll()
            if code is not None:
                outcome = code
                break
            if now >= deadline:
                outcome = "timeout"
                break
            if not started:
                started = guest_state(exchange).started
                if not started and now - t_boot >= spec.boot_timeout_s:
                    outcome = "stalled"
                    break
            try:
                proc.wait(min(POLL_S, max(0.0, deadline - now)))
            except subprocess.TimeoutExpired:
                pass
        # (read when the runner decides, before the kill and the console's last lines)
        state, ran_s = guest_state(exchange), time.monotonic() - t_boot
    finally:
        _stop(proc)
        # QEMU is gone, so the console reaches its end; unless the output itself is stuck
        pump.join(30.0)
        proc.stdout.close()
    return Boot(outcome, state, ran_s)


def run_in_vm(spec: VmSpec, *, out=None, log=None) -> int:
    """Boot the VM, run ``spec.command`` in it, return its exit code (see the module docstring).

    Parameters
    ----------
    spec : VmSpec
        The command and the VM's size.
    out : binary file, optional
        Where the guest console goes (default ``sys.stdout.buffer``).
    log : callable, optional
        Progress and error lines of the runner (default ``vm: ...`` on stderr).
    """
    say = log or _say
    out = out if out is not None else sys.stdout.buffer
    if spec.timeout_s <= 0:
        raise UsageError(f"--timeout: expected a positive number of seconds, got {spec.timeout_s:g}")
    if spec.mem_mb < 128:
        raise UsageError(f"--mem: expected at least 128 MB (512 recommended), got {spec.mem_mb}")
    if spec.cpus < 1:
        raise UsageError(f"--cpus: expected at least 1, got {spec.cpus}")
    if spec.boot_timeout_s <= 0:
        raise UsageError(f"--boot-timeout: expected a positive number of seconds, got {spec.boot_timeout_s:g}")
    if spec.boot_attempts < 1:
        raise UsageError(f"--boot-attempts: expected at least 1, got {spec.boot_attempts}")
    if not os.path.isabs(spec.cwd):
        raise UsageError(f"working directory {spec.cwd!r}: expected an absolute path")
    rw = []
    for d in spec.rw_dirs:
        p = os.path.realpath(d)
        if not os.path.isdir(p):
            raise UsageError(f"--rw {d}: expected an existing directory")
        rw.append(p)
    spec.rw_dirs = rw
    script = run_script(spec)
    qemu = require_tool("qemu-system-x86_64", "to boot the VM")
    kernel, initrd, boot_image = prepare(log=say)
    exchange = Path(tempfile.mkdtemp(prefix="rig-vm-"))
    try:
        (exchange / "run.sh").write_text(script)
        (exchange / "vm.conf").write_text(vm_conf(kernel, exchange))
        (exchange / "rw.list").write_text("".join(f"rw{i} {d}\n" for i, d in enumerate(spec.rw_dirs)))
        argv = qemu_argv(qemu, kernel, initrd, exchange, spec, boot_image=boot_image)
        t0 = time.monotonic()
        attempt = 0
        while True:
            attempt += 1
            _clear_guest_files(exchange)
            boot = _boot_once(argv, out, exchange, spec, deadline=t0 + spec.timeout_s)
            outcome, state = boot.outcome, boot.state
            if outcome == "stalled":
                left_s = t0 + spec.timeout_s - time.monotonic()
                last = attempt == spec.boot_attempts or left_s < spec.boot_timeout_s
                say(f"boot {attempt}: the guest did not start the command within {spec.boot_timeout_s:g} s "
                    f"({state.describe()}); " + ("giving up" if last else "booting again"))
                if last:
                    say(f"the guest gave no exit code (no boot of {attempt} reached the command) (exit {EXIT_NO_STATUS})")
                    return EXIT_NO_STATUS
                continue
            if outcome == "timeout":
                ran = ""
                if state.started:
                    # (the guest's uptime starts a little after QEMU does: "about")
                    ran = f"; the command ran about {boot.ran_s - state.stages[-1][1]:.0f} s"
                say(f"timeout: the VM did not finish within {spec.timeout_s:g} s and was killed (exit {EXIT_TIMEOUT}){ran}; {state.describe()}")
                return EXIT_TIMEOUT
            rc_file = exchange / "rc"
            text = rc_file.read_text().strip() if rc_file.is_file() else ""
            if text.isdigit():
                return int(text)
            why = f"QEMU exited with code {outcome}" if outcome else "the guest powered off"
            say(f"the guest gave no exit code ({why} after {boot.ran_s:.1f} s; see the vm: lines above; "
                f"{state.describe()}) (exit {EXIT_NO_STATUS})")
            return EXIT_NO_STATUS
    finally:
        shutil.rmtree(exchange, ignore_errors=True)
