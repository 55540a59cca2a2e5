"""The owner of a rig: the process whose death stops it (``rig up --owner PID``).

A rig brought up by a tool (``rig run``, ``rig demo``, ``rig bench``, a scenario driver) or by a
test belongs to that process: when it dies, by any signal, SIGKILL included, its supervisor
stops the rig as ``rig down`` would. The supervisor watches the owner through a pidfd
(``pidfd_open(2)``, Linux 5.3): the descriptor becomes readable when the process exits, so a
select loop sees it at once and a reused pid cannot fool it. Where pidfds are missing, the
owner is polled by pid and start time (``/proc/PID/stat``), which a reused pid does not match.

A plain ``rig up`` has no owner: the rig is a daemon until ``rig down``. ``$RIG_OWNER`` gives
the owner when ``--owner`` is not given (the test suite sets it to the pytest process, so every
rig a test brings up dies with the test run).

>>> parse_owner("0x10")
Traceback (most recent call last):
...
rig.errors.UsageError: rig up --owner: expected a process id (a positive integer), got '0x10'
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from rig.errors import UsageError

#: The environment variable that gives ``rig up`` its owner when ``--owner`` is not given.
OWNER_ENV = "RIG_OWNER"


def parse_owner(value: str | int | None, what: str = "rig up --owner") -> int | None:
    """The owner's pid from ``--owner`` or ``$RIG_OWNER`` (None: no owner); UsageError when it is
    not a positive integer or no such process runs."""
    if value is None or value == "":
        return None
    text = str(value).strip()
    if not text.isdigit() or int(text) <= 0:
        raise UsageError(f"{what}: expected a process id (a positive integer), got {str(value)!r}")
    pid = int(text)
    if _start_time(pid) is None:
        raise UsageError(f"{what}: no process {pid} is running")
    return pid


def owner_from(owner: str | int | None, env: Mapping[str, str]) -> int | None:
    """``owner`` if given, else ``$RIG_OWNER`` of ``env``, checked by :func:`parse_owner`."""
    if owner is not None:
        return parse_owner(owner)
    return parse_owner(env.get(OWNER_ENV), f"${OWNER_ENV}")


def _start_time(pid: int) -> int | None:
    """The start time of ``pid`` in clock ticks since boot (None: no such process, or a zombie)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return None
    fields = stat[stat.rfind(b")") + 2:].split()
    if not fields or fields[0] == b"Z":
        return None
    try:
        return int(fields[19])
    except (IndexError, ValueError):
        return None


class OwnerWatch:
    """Watches one process; :meth:`gone` says whether it has exited.

    :meth:`fileno` is a pidfd to register with a selector (readable once the owner exited), or
    None where pidfds are not available (then call :meth:`gone` periodically).
    """

    def __init__(self, pid: int):
        self.pid = int(pid)
        self._start = _start_time(self.pid)
        self._fd: int | None = None
        if self._start is not None:
            try:
                self._fd = os.pidfd_open(self.pid)
            except (AttributeError, OSError):  # an old kernel, or a seccomp filter: poll instead
                self._fd = None

    def fileno(self) -> int | None:
        return self._fd

    def gone(self) -> bool:
        """The owner has exited (or was never there)."""
        if self._start is None:
            return True
        if self._fd is not None:
            import select

            readable, _, _ = select.select([self._fd], [], [], 0)
            return bool(readable)
        return _start_time(self.pid) != self._start

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __repr__(self) -> str:
        return f"OwnerWatch(pid={self.pid})"


__all__ = ["OWNER_ENV", "OwnerWatch", "owner_from", "parse_owner"]
