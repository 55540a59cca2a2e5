"""rig.bench.machine.bench_child: the bench's own processes (bare loop, monitor, runtime nodes of
``rig bench schedule``) die with the bench, whatever kills it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

BENCH = """
import subprocess, sys, time
from rig.bench.machine import bench_child
p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], preexec_fn=bench_child())
print(p.pid, flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return b") Z " not in f.read()
    except OSError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_bench_child_dies_with_the_bench(sig):
    bench = subprocess.Popen([sys.executable, "-c", BENCH], stdout=subprocess.PIPE, text=True)
    child = None
    try:
        child = int(bench.stdout.readline())
        assert _alive(child)
        bench.send_signal(sig)
        bench.wait(10)
        deadline = time.monotonic() + 5.0
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), "the bench's child outlived it"
    finally:
        if bench.poll() is None:
            bench.kill()
            bench.wait(10)
        bench.stdout.close()
        if child is not None and _alive(child):
            os.kill(child, signal.SIGKILL)
