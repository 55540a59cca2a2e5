"""The rig's own pieces on a real vcan0: the bus layer's ``auto`` backend and ``rig dump``.

``rig dump -L vcan0`` must print what can-utils ``candump -L vcan0`` prints for the same traffic,
apart from the timestamps, and ``rig dump --decode`` must decode a frame sent with ``cansend``
the way ``cantools decode`` does.
"""

from __future__ import annotations

import importlib.util
import queue
import subprocess
import sys

import can
import pytest

from vcanutil import TRAFFIC, dump_traffic, needs_can_utils, open_vcan, recv_id

ROOT_DCS_DBC = "dbc/dcs.dbc"


def need_module(name: str, part: str):
    if importlib.util.find_spec(name) is None:
        pytest.skip(f"{name} ({part}) is not there yet")


def test_open_bus_auto_picks_socketcan():
    need_module("rig.bus", "the bus layer, issue 2")
    import rig.bus
    from rig.config import load_config

    if not hasattr(rig.bus, "open_bus"):
        pytest.skip("rig.bus.open_bus (the bus layer, issue 2) is not there yet")
    cfg = load_config(None)
    dcs = cfg.bus["dcs"]
    assert (dcs.backend, dcs.interface) == ("auto", "vcan0"), "this test expects the shipped config: dcs on auto/vcan0"
    bus = rig.bus.open_bus("dcs", dcs)
    peer = open_vcan()
    try:
        assert isinstance(bus, can.interfaces.socketcan.SocketcanBus), f"auto picked {type(bus).__name__}, expected SocketcanBus"
        assert bus.channel == "vcan0"
        bus.send(can.Message(arbitration_id=0x5A1, data=b"\x01\x02", is_extended_id=False))
        m = recv_id(peer, 0x5A1, 30.0)
        assert m is not None and bytes(m.data) == b"\x01\x02", "a frame sent through open_bus did not appear on vcan0"
        peer.send(can.Message(arbitration_id=0x5A2, data=b"\x03", is_extended_id=False))
        m = recv_id(bus, 0x5A2, 30.0)
        assert m is not None and bytes(m.data) == b"\x03", "a frame sent on vcan0 did not reach the open_bus bus"
    finally:
        bus.shutdown()
        peer.shutdown()


@needs_can_utils
def test_rig_dump_log_matches_candump(spawn, child_env, rig_cmd):
    need_module("rig.cli.dump", "rig dump, issue 7")
    bus = open_vcan()
    try:
        candump = spawn(["candump", "-L", "vcan0"])
        rigdump = spawn(rig_cmd("dump", "-L", "vcan0"), env=child_env)
        ours, theirs = dump_traffic(bus, rigdump, candump)
        assert theirs == [text for _, text in TRAFFIC], "candump itself did not print the traffic as documented"
        assert ours == theirs
    finally:
        bus.shutdown()


@needs_can_utils
def test_rig_dump_decodes_a_cansend_frame(spawn, child_env, rig_cmd, project_root):
    need_module("rig.cli.dump", "rig dump, issue 7")
    import cantools

    db = cantools.database.load_file(str(project_root / ROOT_DCS_DBC))
    msg = db.get_message_by_name("DAQ_GASPATH")
    data = msg.encode({"CRC": 0x5A, "COUNTER": 3, "PI_T_VALID": 1, "PI_T_STATUS": 0, "PI_T": 2.5, "P_IN_KPA": 101.5, "T_GAS_K": 1200.0, "SAMPLE_SEQ": 7})
    frame = f"{msg.frame_id:03X}#{data.hex().upper()}"
    # what cantools decode prints for this frame is the reference
    ref = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", ROOT_DCS_DBC],
        input=f"(0.000000) vcan0 {frame}\n",
        capture_output=True,
        text=True,
        cwd=project_root,
        timeout=120,
        check=True,
    ).stdout.strip()
    _, sep, expected = ref.partition(" :: ")
    assert sep and expected.startswith("DAQ_GASPATH("), f"cantools decode printed {ref!r}"
    bus = open_vcan()
    try:
        dump = spawn(rig_cmd("dump", "--decode", "dcs"), env=child_env)
        def send_until_seen():
            # rig dump needs a moment to attach: resend the frame until it shows up decoded
            for _ in range(120):
                subprocess.run(["cansend", "vcan0", frame], check=True, timeout=60)
                try:
                    line = dump.lines.get(timeout=0.5)
                except queue.Empty:
                    continue
                dump.seen.append(line)
                if " :: " in line:
                    return line
            pytest.fail(f"rig dump --decode dcs printed no decoded line; got {dump.seen[-5:]!r}")

        line = send_until_seen()
        assert f"{msg.frame_id:03X}" in line
        assert line.partition(" :: ")[2].startswith(expected), f"rig dump: {line!r}\ncantools: {ref!r}"
    finally:
        bus.shutdown()
