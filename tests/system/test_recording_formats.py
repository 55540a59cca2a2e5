"""The whole rig recorded as ASAM MDF 4: ``rig record run.mf4`` beside ``rig record run.blf``.

Two recorders attach to the dcs bus before the rig comes up (the embedded bus gives every client
every frame, in one order), and are stopped with Ctrl-C once the rig has run a few seconds, so
the shorter file's frames are the first frames of the longer one. The .mf4 opens in asammdf as
CAN bus logging (``CAN_DataFrame`` channels, as python-can's MF4 writer makes them), and
asammdf's own ``extract_bus_logging`` with dbc/dcs.dbc gives n_h, pi_t and the three demands
with the values and times that the .blf gives through python-can and cantools.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import can
import cantools
import numpy as np
import pytest

from _rig import ROOT, Rig

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

asammdf = pytest.importorskip("asammdf", reason="the [mdf] extra (in [test]) installs asammdf")

DCS = ROOT / "dbc" / "dcs.dbc"
#: the rig runs this long after it is up (the core's demands flow once it is)
RUN_S = 4.0
SIGNALS = [("DAQ_SPOOL", "NH_PCT"), ("DAQ_GASPATH", "PI_T"), ("CORE_DEMAND", "WF_DEMAND"),
           ("CORE_DEMAND", "A8_DEMAND"), ("CORE_DEMAND", "A125_DEMAND")]


def _mdf_signal(dec, frame_id: int, name: str):
    """The decoded signal ``name`` of message ``frame_id`` in asammdf's extract_bus_logging result."""
    for i, g in enumerate(dec.groups):
        if f"ID=0x{frame_id:X} " in (g.channel_group.acq_name or "") and any(c.name == name for c in g.channels):
            return dec.get(name, i)
    raise AssertionError(f"asammdf decoded no {name} of id 0x{frame_id:X}: "
                         f"{[g.channel_group.acq_name for g in dec.groups]}")


def _blf_signal(frames: list[can.Message], db, message: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    m = db.get_message_by_name(message)
    t, v = [], []
    for f in frames:
        if f.arbitration_id == m.frame_id and not f.is_error_frame:
            t.append(f.timestamp)
            v.append(m.decode(bytes(f.data), decode_choices=False)[name])
    return np.array(t), np.array(v, dtype=float)


def test_mf4_holds_the_signals_of_the_blf_of_the_same_run(tmp_path):
    rig = Rig(tmp_path)
    recs = {}
    for suffix in (".mf4", ".blf"):
        out = tmp_path / f"run{suffix}"
        recs[out] = subprocess.Popen(
            [sys.executable, "-m", "rig.cli.main", "record", "--wait", "-q", "--config", str(rig.config_path),
             str(out), "dcs"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)  # both attached (they start the embedded bus; the rig's supervisor adopts it)
        for p in recs.values():
            assert p.poll() is None, p.communicate()
        with rig:
            time.sleep(RUN_S)
            for p in recs.values():
                p.send_signal(signal.SIGINT)
            for p in recs.values():
                _, err = p.communicate(timeout=180)
                assert p.returncode == 0, err
    finally:
        for p in recs.values():
            if p.poll() is None:
                p.kill()
                p.communicate()
    mf4, blf = tmp_path / "run.mf4", tmp_path / "run.blf"
    assert (tmp_path / "run.events.jsonl").is_file()
    db = cantools.database.load_file(str(DCS))
    mdf = asammdf.MDF(str(mf4))
    try:
        names = {c.name for g in mdf.groups for c in g.channels}
        assert {"CAN_DataFrame", "CAN_DataFrame.ID", "CAN_DataFrame.DataBytes", "CAN_DataFrame.BusChannel"} <= names
        blf_frames = list(can.BLFReader(str(blf)))
        ids = mdf.get("CAN_DataFrame.ID", 0).samples
        n = min(len(ids), len(blf_frames))  # the shorter recording: the first n frames of both
        assert n > 1000 and ids[:n].tolist() == [f.arbitration_id for f in blf_frames[:n]]
        start = mdf.header.start_time.timestamp()
        dec = mdf.extract_bus_logging({"CAN": [(str(DCS), 0)]})
        try:
            for message, name in SIGNALS:
                sig = _mdf_signal(dec, db.get_message_by_name(message).frame_id, name)
                t_blf, v_blf = _blf_signal(blf_frames[:n], db, message, name)
                k = len(v_blf)
                assert k > 50, (message, name, k)
                assert len(sig.samples) >= k, (message, name)
                np.testing.assert_allclose(np.asarray(sig.samples[:k], dtype=float), v_blf, rtol=0, atol=1e-6,
                                           err_msg=f"{message}.{name}")
                np.testing.assert_allclose(sig.timestamps[:k] + start, t_blf, rtol=0, atol=2e-5,
                                           err_msg=f"{message}.{name} times")
        finally:
            dec.close()
    finally:
        mdf.close()
