"""The per-rig key and freshness files."""

from __future__ import annotations

import os
import stat

from rig.paths import run_dir
from rig.secoc import load_or_create_key, next_freshness


def test_key_is_created_once_mode_0600():
    d = run_dir()
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    k1 = load_or_create_key(d)
    k2 = load_or_create_key(d)
    assert k1 == k2 and len(k1) == 32
    assert stat.S_IMODE(os.stat(d / "secoc.key").st_mode) == 0o600


def test_freshness_strictly_increases_even_in_one_millisecond():
    d = run_dir()
    vals = [next_freshness(d, now_ms=1000) for _ in range(5)]
    assert vals == [1000, 1001, 1002, 1003, 1004]
    assert next_freshness(d, now_ms=5000) == 5000
