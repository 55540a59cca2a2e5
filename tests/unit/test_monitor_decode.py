"""--decode equals ``cantools decode --single-line``, and every rig dump format parses in cantools
and python-can: the output is piped through the real tools, not compared with our own idea of it."""

from __future__ import annotations

import io
import random
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest

from rig import monitor
from rig.dbc import Codec, load_dbc

ROOT = Path(__file__).resolve().parents[2]
DBCS = {"dcs": ROOT / "dbc" / "dcs.dbc", "harness": ROOT / "dbc" / "harness.dbc"}
T0 = 1436509052.249713


def _cantools() -> list[str]:
    exe = Path(sys.executable).with_name("cantools")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("cantools")
    return [found] if found else [sys.executable, "-m", "cantools"]


def traffic(bus: str, seed: int = 7) -> list[can.Message]:
    """Frames of every message of the bus's DBC (each multiplexer value), with valid E2E fields,
    plus an unknown id, a remote frame and an error frame."""
    rng = random.Random(seed)
    codec = Codec(DBCS[bus], bus)
    out = []
    t = T0
    for m in codec.db.messages:
        muxes = [None]
        if m.is_multiplexed():
            mux = next(s for s in m.signals if s.is_multiplexer)
            muxes = sorted(mux.choices or {1: ""})
        for mv in muxes:
            for _ in range(2):
                sig = {}
                for s in m.signals:
                    if s.name in ("CRC", "COUNTER", "FRESHNESS", "MAC") or s.is_multiplexer:
                        continue
                    if s.multiplexer_ids is not None and mv not in s.multiplexer_ids:
                        continue
                    lo = s.minimum if s.minimum is not None else 0
                    hi = s.maximum if s.maximum is not None else 1
                    v = lo + (hi - lo) * rng.random()
                    sig[s.name] = round(v / s.scale) * s.scale if s.scale else v
                if mv is not None:
                    sig[next(s.name for s in m.signals if s.is_multiplexer)] = mv
                if "FRESHNESS" in {s.name for s in m.signals}:
                    sig["FRESHNESS"] = rng.randrange(256)
                    sig["MAC"] = rng.randrange(1 << 32)
                    data = m.encode(sig, strict=False)
                    msg = can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)
                else:
                    msg = codec.encode(m.name, sig)
                t += 0.001
                msg.timestamp = t
                out.append(msg)
    out.append(can.Message(timestamp=t + 0.001, arbitration_id=0x7EE, data=b"\x01\x02", is_extended_id=False))
    out.append(can.Message(timestamp=t + 0.002, arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
    out.append(can.Message(timestamp=t + 0.003, arbitration_id=0x010, is_remote_frame=True, dlc=5, is_extended_id=False))
    out.append(can.Message(timestamp=t + 0.004, arbitration_id=0x004, is_error_frame=True, data=bytes(8)))
    return out


def cantools_decode(bus: str, text: str) -> list[str]:
    r = subprocess.run(_cantools() + ["decode", "--single-line", str(DBCS[bus])], input=text,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


@pytest.mark.parametrize("bus", ["dcs", "harness"])
def test_decode_equals_cantools_decode(bus):
    frames = traffic(bus)
    fmt = monitor.CandumpFormatter([bus])
    dec = monitor.DbcDecoder(load_dbc(DBCS[bus]))
    plain = [fmt.line(bus, m) for m in frames]
    ours = [line + dec.suffix(m) for line, m in zip(plain, frames)]
    theirs = cantools_decode(bus, "".join(line + "\n" for line in plain))
    assert len(theirs) == len(ours)
    for a, b in zip(ours, theirs):
        assert a == b
    # the traffic decoded: every DBC message appears, and unknown ids say so
    names = {m.name for m in load_dbc(DBCS[bus]).messages}
    assert all(any(f" :: {n}(" in line for line in ours) for n in names)
    assert any("Unknown frame id 2030 (0x7ee)" in line for line in ours)


@pytest.mark.parametrize("opts", [dict(), dict(timestamp="a"), dict(timestamp="z"), dict(timestamp="A"),
                                  dict(log=True), dict(view=monitor.View(ascii=True))],
                         ids=["default", "ta", "tz", "tA", "L", "a"])
def test_every_format_parses_in_cantools_decode(opts):
    bus = "dcs"
    frames = [m for m in traffic(bus) if not m.is_error_frame and not m.is_remote_frame]
    fmt = monitor.CandumpFormatter([bus, "harness"], **opts)
    text = "".join(fmt.line(bus, m) + "\n" for m in frames)
    out = cantools_decode(bus, text)
    assert len(out) == len(frames)
    known = {m.frame_id for m in load_dbc(DBCS[bus]).messages}
    for line, m in zip(out, frames):
        assert " :: " in line, f"cantools did not parse {line!r}"
        if m.arbitration_id in known:
            assert "Unknown" not in line


def test_log_format_parses_in_python_can_reader():
    # python-can's reader takes an 8-digit id as an error frame only with the bus-error class
    # (CAN_ERR_BUSERROR, 0x80) set; rig.recorder's reader takes every class
    frames = [m for m in traffic("harness") + traffic("dcs") if not m.is_error_frame]
    frames.append(can.Message(timestamp=T0, arbitration_id=0x088, is_error_frame=True, data=bytes(8)))
    fmt = monitor.CandumpFormatter(["dcs", "harness"], log=True)
    text = "".join(fmt.line("dcs", m) + "\n" for m in frames)
    back = list(can.CanutilsLogReader(io.StringIO(text)))
    assert len(back) == len(frames)
    for a, b in zip(frames, back):
        assert b.is_error_frame == a.is_error_frame
        if a.is_error_frame:
            continue  # (python-can gives its error frames no channel)
        assert b.channel == "dcs"
        assert (b.arbitration_id, b.is_extended_id, b.is_remote_frame) == (a.arbitration_id, a.is_extended_id, a.is_remote_frame)
        assert bytes(b.data or b"") == (b"" if a.is_remote_frame else bytes(a.data))


def test_bad_crc_is_flagged():
    codec = Codec(DBCS["dcs"], "dcs")
    m = codec.encode("DAQ_SPOOL", {"NH_PCT": 100.0, "NH_VALID": 1})
    dec = monitor.DbcDecoder(codec.db)
    assert not dec.suffix(m).endswith("!CRC")
    bad = bytearray(m.data)
    bad[3] ^= 0x01
    m2 = can.Message(arbitration_id=m.arbitration_id, data=bytes(bad), is_extended_id=False)
    assert dec.suffix(m2).endswith(" !CRC")
    assert dec.suffix(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8))) == ""
