"""The kernel's real-time throttling: off while a rig runs, as it was after the last rig stops.

Linux lets the SCHED_FIFO and SCHED_RR tasks of a CPU run for ``sched_rt_runtime_us`` of every
``sched_rt_period_us`` (by default 950,000 of 1,000,000 us). A CPU whose real-time tasks have
used 95 % of a second is taken from all of them for the rest of it, up to 50 ms, and sits idle if
no normal task wants it; the kernel logs ``sched: RT throttling activated`` the first time. On a
machine that the rig keeps busy, that is a stall of every node on that CPU at once, tens of
milliseconds long, with the CPU idle (``rig trace`` shows the nodes runnable on an idle CPU):
whole cycles of slots are lost and the core goes to degraded_hold. A real-time target has no such
limit; real-time Linux set-ups turn it off (``sched_rt_runtime_us = -1``), and so does the rig's
supervisor while it runs when ``[supervisor].rt_throttling = "off"`` (with ``realtime``). It is
not the default: on a machine that the rig saturates, throttling off leaves the normal processes
(a restarted node's start-up, the tools) less CPU, and a cold restart of the core took twice as
long; the lost slots of ``rig demo`` were not fewer.

The setting is the machine's, so it is shared: each supervisor that turns throttling off is a
*holder* (a file named by its pid in :data:`STATE_DIR`); the first one keeps the value it found,
and the last one to leave writes it back. A holder that died without leaving (SIGKILL; a zombie
counts as dead, and a pid is taken together with its start time, since pids are reused) is
dropped by the next one that comes or goes, so the value is restored as soon as any other rig
starts or stops, or by ``rig down`` of any rig. Normal tasks still get CPU: the kernel's fair server (Linux 6.12 and
later) runs them for 50 ms of each second when they are starved.
"""

from __future__ import annotations

import fcntl
import logging
import os
from contextlib import contextmanager
from pathlib import Path
from collections.abc import Iterator

log = logging.getLogger(__name__)

#: The kernel's knob.
SYSCTL = Path("/proc/sys/kernel/sched_rt_runtime_us")
#: Where the holders and the saved value live ($RIG_RT_THROTTLE_DIR overrides it).
STATE_DIR = Path("/run/vce-hil-rig/rt-throttling")
#: The value that turns throttling off.
OFF = -1


def state_dir() -> Path:
    return Path(os.environ.get("RIG_RT_THROTTLE_DIR") or STATE_DIR)


def _start_time(pid: int) -> str | None:
    """The process's start time (clock ticks after boot; /proc/PID/stat field 22), None when it
    is gone or a zombie: a pid file names a process only together with it (pids are reused)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            head, _, rest = f.read().rpartition(b")")
    except OSError:
        return None
    fields = rest.split()
    if not fields or fields[0] == b"Z" or len(fields) < 20:
        return None
    return fields[19].decode()


class RtThrottling:
    """The machine's RT throttling knob, shared by the rigs on it (see the module docstring)."""

    def __init__(self, sysctl: Path = SYSCTL, state: Path | None = None):
        self.sysctl = sysctl
        self.state = state if state is not None else state_dir()

    def value(self) -> int:
        return int(self.sysctl.read_text().strip())

    def _write(self, v: int) -> None:
        self.sysctl.write_text(f"{v}\n")

    def holders(self) -> list[int]:
        """The pids holding throttling off (dead ones are dropped)."""
        out = []
        d = self.state / "holders"
        for f in d.iterdir() if d.is_dir() else ():
            try:
                pid = int(f.name)
                stamp = f.read_text().strip()
            except (ValueError, OSError):
                continue
            if _start_time(pid) == stamp:
                out.append(pid)
            else:
                f.unlink(missing_ok=True)
        return sorted(out)

    @contextmanager
    def _locked(self) -> Iterator[None]:
        self.state.mkdir(parents=True, exist_ok=True, mode=0o755)
        (self.state / "holders").mkdir(exist_ok=True)
        with open(self.state / "lock", "a+") as lk:
            fcntl.flock(lk, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lk, fcntl.LOCK_UN)

    def _restore_if_unheld(self) -> int | None:
        """With no holder left, write the saved value back; the value written, or None."""
        saved = self.state / "saved"
        if self.holders() or not saved.exists():
            return None
        v = int(saved.read_text().strip())
        self._write(v)
        saved.unlink()
        return v

    def acquire(self, pid: int) -> int:
        """Turn throttling off for holder ``pid``; returns the value found (the one restored later).
        Raises OSError when the knob cannot be read or written (not root, read-only /proc)."""
        with self._locked():
            self._restore_if_unheld()  # a holder that died: its rig is gone, start clean
            found = self.value()
            saved = self.state / "saved"
            if not self.holders() and found != OFF:
                saved.write_text(f"{found}\n")
            if found != OFF:
                self._write(OFF)
            (self.state / "holders" / str(pid)).write_text(f"{_start_time(pid) or ''}\n")
            return int(saved.read_text()) if saved.exists() else found

    def release(self, pid: int) -> int | None:
        """Holder ``pid`` leaves; the value restored when it was the last one, else None."""
        with self._locked():
            (self.state / "holders" / str(pid)).unlink(missing_ok=True)
            return self._restore_if_unheld()

    def tidy(self) -> int | None:
        """Drop dead holders and restore the saved value if none is left (``rig down``)."""
        if not (self.state / "saved").exists():
            return None
        with self._locked():
            return self._restore_if_unheld()


@contextmanager
def throttling_off(enabled: bool, pid: int | None = None, knob: RtThrottling | None = None) -> Iterator[str]:
    """While the block runs, the kernel's RT throttling is off (when ``enabled``); yields what was
    done, for the log. A knob that cannot be changed is said once and the rig runs anyway."""
    if not enabled:
        yield "kept (rt_throttling = \"keep\")"
        return
    knob = knob or RtThrottling()
    pid = pid or os.getpid()
    try:
        found = knob.acquire(pid)
    except (OSError, ValueError) as exc:
        log.warning("kernel RT throttling: cannot turn it off (%s): a CPU kept busy by real-time work is "
                    "taken from it for up to 50 ms a second", exc)
        yield f"on (cannot turn it off: {exc})"
        return
    try:
        yield f"off while the rig runs ({knob.sysctl} was {found})"
    finally:
        try:
            v = knob.release(pid)
            if v is not None:
                log.info("kernel RT throttling: %s restored to %d", knob.sysctl, v)
        except (OSError, ValueError) as exc:
            log.warning("kernel RT throttling: cannot restore %s: %s", knob.sysctl, exc)
