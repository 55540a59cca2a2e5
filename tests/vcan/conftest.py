"""Tests on real SocketCAN: marked ``vcan``, skipped unless vcan0 exists.

They run inside the VM (``rig vcan vm -- .venv/bin/python -m pytest -m vcan tests/vcan -q``), or
on any Linux machine after ``sudo rig vcan up``. Python in the VM is about 15x slower than on the
host, so every wait here is generous: these tests check behaviour, never speed.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
VCAN0 = Path("/sys/class/net/vcan0")
VCAN1 = Path("/sys/class/net/vcan1")
#: Generous waits (seconds) for the VM, where Python starts in a few seconds.
WAIT_S = 60.0


def pytest_collection_modifyitems(config, items):
    skip = pytest.mark.skip(reason="no vcan0 here: run in the VM (rig vcan vm -- ...) or after `sudo rig vcan up`")
    for item in items:
        if HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.vcan)
            if not VCAN0.exists():
                item.add_marker(skip)


class Proc:
    """A child process whose stdout lines are collected by a thread, so reads can time out."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None, cwd: Path = ROOT):
        self.argv = argv
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self.p = subprocess.Popen(
            argv,
            cwd=cwd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        for line in self.p.stdout:
            self.lines.put(line.rstrip("\n"))

    def read_until(self, pred, timeout_s: float = WAIT_S) -> list[str]:
        """Lines read until one for which ``pred(line)`` holds (included); fails on timeout."""
        got = []
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                err = self.stderr_text()
                pytest.fail(f"{' '.join(self.argv)}: no expected line within {timeout_s:g} s; got {got[-5:]!r}; stderr: {err[-500:]!r}")
            try:
                line = self.lines.get(timeout=min(left, 0.5))
            except queue.Empty:
                if self.p.poll() is not None and self.lines.empty():
                    self._t.join(1.0)
                    if self.lines.empty():
                        pytest.fail(f"{' '.join(self.argv)} exited with {self.p.returncode}; got {got[-5:]!r}; stderr: {self.stderr_text()[-500:]!r}")
                continue
            got.append(line)
            self.seen.append(line)
            if pred(line):
                return got

    def stderr_text(self) -> str:
        if self.p.poll() is None:
            return "(still running)"
        return self.p.stderr.read() if self.p.stderr else ""

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(10.0)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._t.join(5.0)
        for f in (self.p.stdout, self.p.stderr):
            if f:
                f.close()
        return self.p.returncode


@pytest.fixture
def spawn():
    """``spawn(argv, env=None) -> Proc``; every process is stopped (SIGINT, then SIGKILL) at the end."""
    procs: list[Proc] = []

    def _spawn(argv, env=None):
        p = Proc([str(a) for a in argv], env=env)
        procs.append(p)
        return p

    yield _spawn
    for p in procs:
        p.stop()


@pytest.fixture
def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def rig_argv(*args: str) -> list[str]:
    """The ``rig`` command of this interpreter's environment."""
    exe = Path(sys.executable).with_name("rig")
    if exe.exists():
        return [str(exe), *args]
    return [sys.executable, "-m", "rig.cli.main", *args]


@pytest.fixture
def rig_cmd():
    """``rig_cmd(*args) -> argv`` for the ``rig`` command of this environment."""
    return rig_argv
