"""``RUN_DIR/faults-live.json``: the faults the live injector applied to the supervisor and the brokers.

Its one reader and writer: ``rig fault status`` shows their timing from it, and ``rig fault
clear`` in another terminal ends a fault that a foreground ``rig fault inject`` holds (that
process sees its entry gone and lets go).

>>> import tempfile
>>> r = Registry(tempfile.mkdtemp())
>>> r.put("stop/daq1", {"fault": "stop", "pid": 1}); sorted(r.read())
['stop/daq1']
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any
from collections.abc import Callable, Mapping

from rig.faults.catalogue import FaultSpec, Target

#: The registry of faults applied to the supervisor and the brokers.
REGISTRY_FILE = "faults-live.json"
REGISTRY_LOCK = "faults-live.lock"


def fault_key(spec: FaultSpec, target: Target) -> str:
    """The registry key of a fault on a target: ``"stop/act_a8"``."""
    return f"{spec.name}/{target.name}"


class Registry:
    """``RUN_DIR/faults-live.json``: the faults applied to the supervisor and the brokers.

    ``{"faults": {KEY: entry}}``, read-modify-written under an ``flock`` on
    ``faults-live.lock``. An entry holds the request (``FaultRequest.as_dict()``), ``since`` and
    ``until`` (Unix time, ``until`` None: until cleared), ``pid`` of the process that holds its
    timing (None: nobody needs to, the fault stays until cleared) and ``detail``.
    """

    def __init__(self, run_dir: str | os.PathLike):
        self.path = Path(run_dir) / REGISTRY_FILE
        self.lock_path = Path(run_dir) / REGISTRY_LOCK

    def _locked(self) -> int:
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        return fd

    def read(self) -> dict[str, dict[str, Any]]:
        """The entries (empty when there is no file or it is unreadable)."""
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        faults = data.get("faults") if isinstance(data, dict) else None
        return {k: v for k, v in faults.items() if isinstance(v, dict)} if isinstance(faults, dict) else {}

    def _write(self, entries: Mapping[str, Any]) -> None:
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump({"faults": dict(entries)}, f, indent=1, default=str)
        os.replace(tmp, self.path)

    def update(self, fn: Callable[[dict[str, dict[str, Any]]], Any]) -> Any:
        """Apply ``fn(entries)`` (which may change them) under the lock and write them back."""
        fd = self._locked()
        try:
            entries = self.read()
            out = fn(entries)
            self._write(entries)
            return out
        finally:
            os.close(fd)

    def put(self, key: str, entry: dict[str, Any]) -> None:
        self.update(lambda e: e.__setitem__(key, entry))

    def pop(self, key: str) -> dict[str, Any] | None:
        return self.update(lambda e: e.pop(key, None))

    def pop_all(self) -> dict[str, dict[str, Any]]:
        def take(e):
            out = dict(e)
            e.clear()
            return out

        return self.update(take)


__all__ = ["REGISTRY_FILE", "REGISTRY_LOCK", "Registry", "fault_key"]
