"""can-utils read what ``rig record`` writes: ``log2asc`` converts the .log and ``canplayer``
plays it back onto another interface, frame for frame, while the rig's events are beside it
(``run.events.jsonl``).

``rig record run.log vcan0 -n N`` records N frames that can-utils' ``cangen`` sends; ``log2asc``
turns the file into an .asc that python-can reads back with N frames; ``canplayer vcan1=vcan0``
sends them on vcan1, where ``candump -L vcan1`` sees the same N frames in the same order.
"""

from __future__ import annotations

import queue
import shutil
import subprocess
import time

import can
import pytest

from vcanutil import needs_can_utils

N = 200
#: Generous waits (seconds) for the VM, where Python starts in a few seconds.
WAIT_S = 120.0

needs_player = pytest.mark.skipif(shutil.which("log2asc") is None or shutil.which("canplayer") is None
                                  or shutil.which("cangen") is None, reason="can-utils is not installed")


def _drain(proc, wait_s: float = 0.5) -> list[str]:
    """The lines the process has printed so far (waiting up to ``wait_s`` for a first one)."""
    out = []
    try:
        out.append(proc.lines.get(timeout=wait_s))
        while True:
            out.append(proc.lines.get_nowait())
    except queue.Empty:
        return out


def _frames_of_log(path) -> list[str]:
    return [line.split()[2] for line in path.read_text().splitlines()]


@needs_can_utils
@needs_player
def test_log2asc_and_canplayer_read_a_rig_recording(tmp_path, spawn, child_env, rig_cmd):
    out = tmp_path / "run.log"
    rec = spawn(rig_cmd("record", "-q", str(out), "vcan0", "-n", str(N)), env=child_env)
    # the recorder is up once its socket is bound: wait for a first frame to reach the file
    deadline = time.monotonic() + WAIT_S
    while True:
        subprocess.run(["cansend", "vcan0", "7FF#00"], check=True, timeout=60)
        time.sleep(0.5)
        if out.exists() and out.stat().st_size > 0:
            break
        assert rec.p.poll() is None and time.monotonic() < deadline, "rig record did not start recording"
    # N more: the recorder stops at N frames in all, the first ones included
    subprocess.run(["cangen", "vcan0", "-n", str(N), "-g", "2", "-I", "123", "-L", "8", "-D", "i"],
                   check=True, timeout=300)
    assert rec.p.wait(WAIT_S) == 0, rec.stderr_text()
    lines = out.read_text().splitlines()
    assert len(lines) == N and all(line.startswith("(") and " vcan0 " in line for line in lines)
    assert (tmp_path / "run.events.jsonl").is_file()

    asc = tmp_path / "run.asc"
    conv = subprocess.run(["log2asc", "-I", str(out), "-O", str(asc), "vcan0"], capture_output=True, text=True,
                          timeout=60)
    assert conv.returncode == 0, conv.stderr
    back = [m for m in can.ASCReader(str(asc))]
    assert len(back) == N
    assert [f"{m.arbitration_id:03X}#{bytes(m.data).hex().upper()}" for m in back] == _frames_of_log(out)

    dump = spawn(["candump", "-L", "vcan1"])
    # candump is listening once it prints a marker frame sent on vcan1 (a loaded VM starts it slowly)
    deadline = time.monotonic() + WAIT_S
    while not any("7FE#AA" in line for line in _drain(dump)):
        assert time.monotonic() < deadline, "candump -L vcan1 printed nothing"
        subprocess.run(["cansend", "vcan1", "7FE#AA"], check=True, timeout=60)
        time.sleep(1.0)
    play = subprocess.run(["canplayer", "-I", str(out), "vcan1=vcan0"], capture_output=True, text=True, timeout=300)
    assert play.returncode == 0, play.stderr
    got: list[str] = []
    deadline = time.monotonic() + WAIT_S
    while len(got) < N and time.monotonic() < deadline:
        got += [line for line in _drain(dump, 1.0) if "7FE#AA" not in line]
    assert [line.split()[2] for line in got] == _frames_of_log(out)
