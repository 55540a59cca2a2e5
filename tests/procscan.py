"""The processes of a test's rig, found by its run root in their environment (which catches
daemonised brokers too): the suite's leak check (``conftest.no_leaks``) and the tests that kill
a rig's owner or interrupt a run use the same scan."""

from __future__ import annotations

import os
from pathlib import Path


def procs_of(run_root: Path) -> list[int]:
    """Live processes (not zombies, not this one) with ``RIG_RUN_ROOT`` exactly ``run_root``."""
    marker = f"RIG_RUN_ROOT={run_root}\0".encode()
    found = []
    me = os.getpid()
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == me:
            continue
        try:
            with open(f"/proc/{d}/environ", "rb") as f:
                environ = f.read() + b"\0"  # (the last variable ends the file without one)
            with open(f"/proc/{d}/stat", "rb") as f:
                st = f.read()
        except OSError:
            continue
        if b") Z " in st:  # zombie: already dead, only waiting for its parent
            continue
        if marker in environ:
            found.append(int(d))
    return found


def cmdline(pid: int) -> str:
    """``pid``'s command line, or "?" once it is gone."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return "?"
