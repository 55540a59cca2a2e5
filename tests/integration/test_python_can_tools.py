"""Every python-can tool on the embedded bus: ``can.logger``, ``can.viewer`` and ``cantools
monitor`` attach to a running rig's bus by name (``-i rigbus -c dcs``), as they would to vcan0.

The rig is the toy rig (``toy_nodes.py``) with its time master alone (``--only core``, so that a
loaded machine brings it up too): REF and TOY_CORE on dcs every 10 ms. The viewers are curses
programs: each runs under a pseudo-terminal, and its screen is read.
"""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import can
import cantools
import pytest

from toy_nodes import write_toy_config

pytestmark = [pytest.mark.integration, pytest.mark.timeout(480)]

HERE = Path(__file__).resolve().parent
#: ids of the toy core's dcs traffic: REF, TOY_CORE
TOY_IDS = {0x010, 0x140}
ANSI = re.compile(rb"\x1b(\[[0-9;?]*[ -/]*[@-~]|[()][0-9A-Za-z]|[=>78DEHMNOPZc])")


def env() -> dict[str, str]:
    e = dict(os.environ, TERM="xterm")
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return e


@pytest.fixture
def toy_rig(tmp_path):
    cfg = write_toy_config(tmp_path / "toy.toml", up_timeout_s=150.0)
    r = subprocess.run([sys.executable, "-m", "rig.cli.main", "up", "--config", str(cfg), "--only", "core"],
                       capture_output=True,
                       text=True, env=env(), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    try:
        yield cfg
    finally:
        subprocess.run([sys.executable, "-m", "rig.cli.main", "down"], capture_output=True, env=env(), timeout=120)


def screen_of(argv: list[str], want: list[bytes], timeout_s: float = 60.0) -> bytes:
    """Run a curses program under a 40x120 pseudo-terminal until every one of ``want`` is on its
    screen (escape sequences taken out), then press q; what it drew."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    p = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=env(), start_new_session=True)
    os.close(slave)
    raw = b""
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = ANSI.sub(b"", raw)
            if all(w in text for w in want):
                break
            if select.select([master], [], [], 0.2)[0]:
                try:
                    raw += os.read(master, 65536)
                except OSError:  # the program exited: its side of the terminal is closed
                    break
        os.write(master, b"q")
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGINT)
    finally:
        if p.poll() is None:
            p.kill()
        p.wait(20)
        while select.select([master], [], [], 0)[0]:
            try:
                chunk = os.read(master, 65536)
            except OSError:
                break
            if not chunk:
                break
            raw += chunk
        os.close(master)
    return ANSI.sub(b"", raw)


def test_can_logger_records_the_rigs_bus_to_asc(toy_rig, tmp_path):
    out = tmp_path / "out.asc"
    p = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "rigbus", "-c", "dcs", "-f", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env(), text=True)
    try:
        # python-can's logger imports its MF4 support (asammdf, pandas) before it opens the bus,
        # seconds of CPU on a loaded machine: wait until it writes frames, then record 3 s more
        deadline = time.monotonic() + 120
        while not (out.exists() and out.stat().st_size > 4096):
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline, "can.logger wrote no frames within 120 s"
            time.sleep(0.1)
        time.sleep(3.0)
        assert p.poll() is None, p.communicate()
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    frames = list(can.ASCReader(str(out)))
    assert len(frames) > 50, f"{len(frames)} frames in 3 s of the toy rig ({err[-300:]})"
    assert {m.arbitration_id for m in frames} == TOY_IDS
    db = cantools.database.load_file(str(tmp_path / "toy.dbc"))
    for m in frames[:50]:
        db.decode_message(m.arbitration_id, bytes(m.data))  # every frame is the DBC's


def test_can_viewer_shows_the_rigs_bus(toy_rig):
    screen = screen_of([sys.executable, "-m", "can.viewer", "-i", "rigbus", "-c", "dcs"],
                       [b"0x010", b"0x140"])
    for cid in (b"0x010", b"0x140"):
        assert cid in screen, screen[-2000:]


def test_cantools_monitor_decodes_the_rigs_bus(toy_rig, tmp_path):
    screen = screen_of([sys.executable, "-m", "cantools", "monitor", "-i", "rigbus", "-c", "dcs",
                        str(tmp_path / "toy.dbc")], [b"TOY_CORE", b"REF"])
    for name in (b"TOY_CORE", b"REF"):
        assert name in screen, screen[-2000:]
