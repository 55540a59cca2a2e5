"""The rig's own programs start without asammdf (python-can's MF4 support) and load it when an
.mf4 is read or written."""

import subprocess
import sys
import textwrap

import pytest


def _imported(args):
    """Module names a ``python -X importtime ARGS`` run imported."""
    r = subprocess.run([sys.executable, "-X", "importtime", *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return {line.split("|")[-1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}


def test_a_node_process_starts_without_asammdf():
    pytest.importorskip("asammdf")
    mods = _imported(["-m", "rig.runtime", "--help"])
    assert "can" in mods and "rig.runtime.entry" in mods
    # (`import asammdf` is tried and refused at once: importtime lists the attempt, nothing under it)
    assert not {m for m in mods if m.startswith(("asammdf.", "pandas"))}


def test_a_program_of_the_users_keeps_python_cans_mf4_support():
    pytest.importorskip("asammdf")
    mods = _imported(["-c", "import rig, can"])
    assert "asammdf.blocks.mdf_v4" in mods


def test_mf4_support_is_loaded_when_an_mf4_is_written_and_read(tmp_path):
    pytest.importorskip("asammdf")
    out = tmp_path / "x.mf4"
    code = textwrap.dedent(f"""
        import sys
        sys.modules["asammdf"] = None          # as a rig program starts
        import can
        assert can.io.mf4.asammdf is None
        from rig.recorder.mf4support import mf4_module, mf4_ready
        mf4_ready({str(out)!r})
        w = can.Logger({str(out)!r})           # python-can's own writer, as the lockstep uses it
        w.on_message_received(can.Message(timestamp=1.0, arbitration_id=0x123, data=b"\\x01\\x02", channel=0))
        w.stop()
        frames = list(mf4_module().MF4Reader({str(out)!r}))
        print(len(frames), hex(frames[0].arbitration_id), bytes(frames[0].data).hex())
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["1", "0x123", "0102"]
