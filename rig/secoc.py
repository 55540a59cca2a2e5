"""Authenticated command frames in the style of AUTOSAR SecOC.

MON_CMD and TEST_CMD carry a truncated freshness value (``FRESHNESS``, the low 8 bits) and a
truncated MAC (``MAC``, 32 bits): HMAC-SHA256 over the CAN id, the payload (with the MAC bytes
zeroed) and the full 64-bit freshness value.

The freshness value is time based: milliseconds since the Unix epoch, made strictly increasing
per rig by a lock-protected file in the run directory, so that commands from separate CLI
processes never share one. A receiver reconstructs the full value from its own clock (sender
and receivers share one machine clock, or one simulated clock in lockstep):

- the MAC verifies for a freshness inside the last ``window_ms`` and newer than the last
  accepted one: accepted ("ok");
- it verifies for a value inside the window that is not newer than the last accepted one:
  a replay ("replay");
- it verifies for an older value (up to ``history_ms`` back): a stale command ("stale");
- it verifies for none: a forgery or a wrong key ("auth").

The key is made per rig in its run directory, ``secoc.key``, mode 0600.
"""

from __future__ import annotations

import fcntl
import hashlib
import hmac
import os
import secrets
import time
from pathlib import Path

from rig.errors import RigError

KEY_FILE = "secoc.key"
FRESH_FILE = "secoc.fresh"
KEY_BYTES = 32


def load_or_create_key(run_dir: Path) -> bytes:
    """The rig's command key: read ``secoc.key`` or create it (mode 0600) atomically."""
    path = Path(run_dir) / KEY_FILE
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        pass
    else:
        with os.fdopen(fd, "wb") as f:
            f.write(secrets.token_bytes(KEY_BYTES))
            f.flush()
            os.fsync(f.fileno())
    st = path.stat()
    if st.st_mode & 0o077:
        raise RigError(f"{path}: key file is accessible by others (mode {st.st_mode & 0o777:o}); expected 0600")
    data = path.read_bytes()
    if len(data) != KEY_BYTES:
        # a writer was interrupted between create and write: wait for it once, then give up
        time.sleep(0.05)
        data = path.read_bytes()
        if len(data) != KEY_BYTES:
            raise RigError(f"{path}: expected a {KEY_BYTES}-byte key, got {len(data)} bytes")
    return data


def next_freshness(run_dir: Path, now_ms: int | None = None) -> int:
    """A freshness value for a new command: max(now, last + 1), stored under a file lock."""
    path = Path(run_dir) / FRESH_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        # the clock is read holding the lock: a wait for it must not age the value
        now = int(time.time() * 1000) if now_ms is None else int(now_ms)
        raw = os.read(fd, 32)
        try:
            last = int(raw.decode().strip() or 0)
        except ValueError:
            last = 0
        value = max(now, last + 1)
        os.lseek(fd, 0, os.SEEK_SET)
        os.ftruncate(fd, 0)
        os.write(fd, str(value).encode())
        return value
    finally:
        os.close(fd)


class SecOC:
    """Sign and verify authenticated frames with one key.

    Parameters
    ----------
    key : bytes
        The rig's key.
    tag_bits : int
        Truncated MAC length (>= 32).
    fresh_bits : int
        Transmitted freshness bits.
    window_ms : int
        How far back a freshness may lie and still be accepted (at most 2**fresh_bits - 1).
    history_ms : int
        How far back a MAC is searched to tell a stale command from a forged one.
    """

    def __init__(self, key: bytes, *, tag_bits: int = 32, fresh_bits: int = 8, window_ms: int = 250,
                 history_ms: int = 10_000):
        if tag_bits < 32 or tag_bits % 8:
            raise ValueError(f"tag_bits: expected a multiple of 8 >= 32, got {tag_bits}")
        if window_ms >= 1 << fresh_bits:
            raise ValueError(f"window_ms: expected < {1 << fresh_bits}, got {window_ms}")
        self.key = bytes(key)
        self.tag_bits = tag_bits
        self.fresh_bits = fresh_bits
        self.mod = 1 << fresh_bits
        self.window_ms = window_ms
        self.history_ms = history_ms
        self.last_accepted: dict[int, int] = {}
        self.counts = {"ok": 0, "auth": 0, "replay": 0, "stale": 0}

    def mac(self, can_id: int, payload: bytes, freshness: int) -> int:
        """The truncated MAC as an integer (tag_bits wide)."""
        msg = can_id.to_bytes(4, "big") + bytes(payload) + int(freshness).to_bytes(8, "big")
        digest = hmac.new(self.key, msg, hashlib.sha256).digest()
        return int.from_bytes(digest[: self.tag_bits // 8], "big")

    def verify(self, can_id: int, payload: bytes, trunc_fresh: int, tag: int, now_ms: int) -> str:
        """Check one frame: "ok", "replay", "stale" or "auth". Updates the last accepted value."""
        base = now_ms - ((now_ms - trunc_fresh) % self.mod)  # newest value <= now with these low bits
        last = self.last_accepted.get(can_id, -1)
        # inside the acceptance window (a small allowance for a sender clock a little ahead)
        for cand in (base + self.mod, base):
            if cand > now_ms + 20 or cand < now_ms - self.window_ms or cand < 0:
                continue
            if hmac.compare_digest(self.mac(can_id, payload, cand).to_bytes(self.tag_bits // 8, "big"),
                                   int(tag).to_bytes(self.tag_bits // 8, "big")):
                if cand <= last:
                    self.counts["replay"] += 1
                    return "replay"
                self.last_accepted[can_id] = cand
                self.counts["ok"] += 1
                return "ok"
        cand = base
        # freshness values are never negative (a clock near its epoch: lockstep, simulated time)
        oldest = max(now_ms - self.history_ms, 0)
        while cand >= oldest:
            if cand < now_ms - self.window_ms and self.mac(can_id, payload, cand) == tag:
                self.counts["stale"] += 1
                return "stale"
            cand -= self.mod
        self.counts["auth"] += 1
        return "auth"
