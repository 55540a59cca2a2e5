"""The compiled fast path of rig.dbc against cantools, the reference: same bytes, same values.

Every message of both DBC files, every multiplexer branch, random physical values in and out of
range (and not finite), random payloads of right and wrong lengths: the fast encoder gives the same
bytes and the same ``clamped`` count as the cantools path, the fast decoder the same signal dict
(exact float equality, same types) and the same status.
"""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rig.dbc import Codec, Encoder, RxTracker, _compile
from rig.errors import DbcError
from rig.secoc import SecOC

ROOT = Path(__file__).resolve().parents[2]
PATHS = {"dcs": ROOT / "dbc" / "dcs.dbc", "harness": ROOT / "dbc" / "harness.dbc"}
KEY = bytes(range(32))


def _reference_codec(path: Path) -> Codec:
    """A codec with the fast path switched off: every frame goes through cantools."""
    return Codec(path, fast=False)


def _mux(m) -> tuple[str, set[int]]:
    """The multiplexer signal of a message and its defined values: those its branches' signals name
    and those of its value table (a branch may carry no signal, as TEST_CMD's clear_all)."""
    sig = next(s for s in m.signals if s.is_multiplexer)
    mux = sig.name
    ids = set(sig.choices or {})
    for s in m.signals:
        if s.multiplexer_signal == mux and s.multiplexer_ids:
            ids.update(s.multiplexer_ids)
    return mux, ids


def _cases() -> list[tuple[str, str, int | None]]:
    """(bus, message, multiplexer value or None) for every message and every branch."""
    out = []
    for bus, path in PATHS.items():
        c = Codec(path)
        for m in c.db.messages:
            if not any(s.is_multiplexer for s in m.signals):
                out.append((bus, m.name, None))
            else:
                out.extend((bus, m.name, mux_id) for mux_id in sorted(_mux(m)[1]))
    return out


CASES = _cases()
IDS = [f"{b}-{n}" + ("" if x is None else f"-m{x}") for b, n, x in CASES]


def test_every_message_of_the_rig_is_compiled():
    """The rig's DBCs use only layouts the fast path covers (else it would silently be slow)."""
    for path in PATHS.values():
        c = Codec(path)
        assert all(c.compiled(n) for n in c.names()), [n for n in c.names() if not c.compiled(n)]
        for m in c.db.messages:
            assert Encoder(c, m.name).compiled


def _signals_of(codec: Codec, name: str, mux_id: int | None) -> list:
    m = codec.message(name)
    return [s for s in m.signals if s.multiplexer_ids is None or (mux_id is not None and mux_id in s.multiplexer_ids)]


def _value(draw, sig) -> float | int:
    lo = sig.minimum if sig.minimum is not None else 0.0
    hi = sig.maximum if sig.maximum is not None else 1.0
    span = (hi - lo) or 1.0
    kind = draw(st.sampled_from(["in", "in", "in", "out", "int", "edge", "special"]))
    if kind == "in":
        return draw(st.floats(lo, hi, allow_nan=False))
    if kind == "out":
        return draw(st.floats(lo - 2 * span, hi + 2 * span, allow_nan=False))
    if kind == "int":
        return draw(st.integers(int(math.floor(lo)) - 3, int(math.ceil(hi)) + 3))
    if kind == "edge":
        return draw(st.sampled_from([lo, hi, lo + sig.scale / 2, hi - sig.scale / 2, 0, 0.0, -0.0]))
    return draw(st.sampled_from([math.nan, math.inf, -math.inf, True, False]))


@st.composite
def _values(draw, codec: Codec, name: str, mux_id: int | None) -> dict:
    out = {}
    for sig in _signals_of(codec, name, mux_id):
        if sig.is_multiplexer:
            out[sig.name] = mux_id
        elif sig.name in ("CRC", "MAC"):
            continue
        elif draw(st.booleans()) or sig.name not in ("COUNTER", "FRESHNESS"):
            out[sig.name] = _value(draw, sig)
    return out


def _encode(enc: Encoder, values: dict, counter: int | None, fresh: int):
    kw = {}
    if enc.has_mac:
        kw = {"secoc": SecOC(KEY), "freshness": fresh}
    try:
        return enc.encode(values, counter=counter, **kw).data
    except DbcError as exc:
        return ("DbcError", str(exc))


def _same(a: dict, b: dict) -> bool:
    return a == b and list(a) == list(b) and all(type(a[k]) is type(b[k]) for k in a)


@pytest.mark.parametrize("bus,name,mux_id", CASES, ids=IDS)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fast_encode_and_decode_equal_cantools(bus, name, mux_id, data):
    fast_c, ref_c = Codec(PATHS[bus]), _reference_codec(PATHS[bus])
    fast, ref = Encoder(fast_c, name), Encoder(ref_c, name)
    assert fast.compiled and not ref.compiled
    for _ in range(3):  # the alive counters run along
        values = data.draw(_values(fast_c, name, mux_id))
        counter = data.draw(st.none() | st.integers(-20, 40))
        fresh = data.draw(st.integers(0, 10_000))
        got, want = _encode(fast, values, counter, fresh), _encode(ref, values, counter, fresh)
        assert got == want, values
        assert fast.clamped == ref.clamped and fast.counter == ref.counter
        if isinstance(got, tuple):
            continue
        frame = can.Message(arbitration_id=fast.msg.frame_id, is_extended_id=fast.msg.is_extended_frame, data=got)
        for keyed, now in ((False, None), (True, fresh), (True, fresh + 1000)):
            # one receiver per path: a SecOC remembers the freshness it accepted
            d = fast_c.decode(frame, SecOC(KEY) if keyed else None, now)
            r = ref_c.decode(frame, SecOC(KEY) if keyed else None, now)
            assert (d.name, d.status, d.frame_id) == (r.name, r.status, r.frame_id)
            assert _same(d.signals, r.signals), (d.signals, r.signals)
        # the reference decode is cantools itself: the fast dict must be its dict, float for float
        m = fast.msg
        assert _same(fast_c.decode(frame).signals, m.decode(got, decode_choices=False, scaling=True))


@pytest.mark.parametrize("bus", list(PATHS))
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_random_payloads_decode_identically(bus, data):
    fast_c, ref_c = Codec(PATHS[bus]), _reference_codec(PATHS[bus])
    m = data.draw(st.sampled_from(fast_c.db.messages))
    n = data.draw(st.sampled_from([m.length] * 4 + list(range(0, 9))))
    payload = data.draw(st.binary(min_size=n, max_size=n))
    frame_id = data.draw(st.sampled_from([m.frame_id, m.frame_id, 0x7F0]))
    frame = can.Message(arbitration_id=frame_id, is_extended_id=False, data=payload)
    keyed = data.draw(st.booleans())
    now = data.draw(st.integers(0, 100_000))
    d = fast_c.decode(frame, SecOC(KEY) if keyed else None, now)
    r = ref_c.decode(frame, SecOC(KEY) if keyed else None, now)
    assert (d.name, d.status, d.frame_id) == (r.name, r.status, r.frame_id)
    assert _same(d.signals, r.signals), (d.signals, r.signals)


def test_undefined_multiplexer_values():
    """Decode: status "length" as cantools' DecodeError; encode: the DbcError of cantools."""
    c, ref = Codec(PATHS["dcs"]), _reference_codec(PATHS["dcs"])
    for name in ("MON_CMD", "TEST_CMD"):
        m = c.message(name)
        mux_name, defined = _mux(m)
        for mux in range(16):
            frame = can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=bytes([mux]) + bytes(m.length - 1))
            d, r = c.decode(frame), ref.decode(frame)
            assert d.status == r.status == ("length" if mux not in defined else "auth")
            assert d.signals == r.signals
        enc = Encoder(c, name)
        with pytest.raises(DbcError):
            enc.encode({mux_name: 9}, secoc=SecOC(KEY), freshness=1)


def test_rx_tracker_counts_are_the_same_on_both_paths():
    fast_c, ref_c = Codec(PATHS["dcs"]), _reference_codec(PATHS["dcs"])
    names = ["ACT_WF_STATUS", "CORE_DEMAND", "DAQ_SPOOL"]
    trackers = [RxTracker(fast_c, names), RxTracker(ref_c, names)]
    enc = Encoder(fast_c, "ACT_WF_STATUS")
    frames = []
    for i in range(40):
        f = enc.encode({"HEALTH": 0, "POSITION": i * 0.01, "DEMAND": 0.5, "DRIVE_MA": -3.0 + i})
        if i % 7 == 3:
            f = can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=bytes([f.data[0] ^ 1]) + f.data[1:])
        if i % 11 == 5:
            f = can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=f.data[:5])
        frames.append(f)
    for i, f in enumerate(frames):
        got = [tr.update(i * 0.01, f) for tr in trackers]
        assert (got[0].status, got[0].signals) == (got[1].status, got[1].signals)
    assert trackers[0].counts() == trackers[1].counts()
    assert trackers[0].counts()["crc"] > 0 and trackers[0].counts()["length"] > 0


def test_fallback_for_layouts_the_fast_path_does_not_cover():
    """Big-endian and float signals are left to cantools (no layout), results still right."""
    import cantools

    db = cantools.database.load_string(
        'VERSION ""\nBS_:\nBU_: a\n'
        'BO_ 1 BE: 8 a\n SG_ X : 7|16@0+ (0.5,0) [0|1000] "" a\n'
        'BO_ 2 FL: 8 a\n SG_ F : 0|32@1- (1,0) [-1000|1000] "" a\n'
        'SIG_VALTYPE_ 2 F : 1;\n', database_format="dbc")
    assert _compile(db.get_message_by_name("BE")) is None
    assert _compile(db.get_message_by_name("FL")) is None


@settings(max_examples=300, deadline=None)
@given(frame_id=st.integers(0, (1 << 29) - 1), payload=st.binary(min_size=1, max_size=64), data=st.data())
def test_seeded_e2e_crc_equals_e2e_crc(frame_id, payload, data):
    from rig.dbc import _e2e_crc_seeded, _e2e_seed, e2e_crc

    b = data.draw(st.integers(0, len(payload) - 1))
    assert _e2e_crc_seeded(_e2e_seed(frame_id), payload, b) == e2e_crc(frame_id, payload, b)
    assert _e2e_crc_seeded(_e2e_seed(frame_id), bytearray(payload), b) == e2e_crc(frame_id, payload, b)


def test_prepare_keeps_unknown_keys_and_counts_non_finite():
    c = Codec(PATHS["dcs"])
    fast, ref = Encoder(c, "CORE_DEMAND"), Encoder(_reference_codec(PATHS["dcs"]), "CORE_DEMAND")
    assert fast.compiled and not ref.compiled
    vals = {"MODE": 1.6, "WF_DEMAND": math.nan, "A8_DEMAND": 9.0, "A125_DEMAND": -1.0, "NOT_A_SIGNAL": math.inf}
    assert fast.encode(vals).data == ref.encode(vals).data
    assert fast.clamped == ref.clamped == 4
    with pytest.raises(TypeError):  # a string where a number is expected fails as before
        fast.encode({"MODE": "normal"})


@pytest.mark.parametrize("bus", list(PATHS))
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_generated_decoders_equal_the_layout_interpreter(bus, data):
    from rig.dbc import _fast_unpack

    c = Codec(PATHS[bus])
    name = data.draw(st.sampled_from(sorted(m.name for m in c.db.messages if not m.is_multiplexed())))
    x = data.draw(st.integers(0, (1 << (8 * c.message(name).length)) - 1))
    want: dict = {}
    assert _fast_unpack(_compile(c.message(name)), x, want)
    frame = can.Message(arbitration_id=c.message(name).frame_id, data=x.to_bytes(c.message(name).length, "little"),
                        is_extended_id=False)
    assert _same(c.decode(frame).signals, want)


@pytest.mark.parametrize("bus", list(PATHS))
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_generated_packers_equal_the_layout_interpreter(bus, data):
    from rig.dbc import _fast_pack

    c = Codec(PATHS[bus])
    name = data.draw(st.sampled_from(sorted(m.name for m in c.db.messages if not m.is_multiplexed())))
    enc = Encoder(c, name)
    assert enc._packer is not None
    values = {s.name: _value(data.draw, s) for s in c.message(name).signals}
    try:
        want = _fast_pack(enc._layout, values)
    except (ValueError, OverflowError):  # round() of nan / inf: both fail, cantools decides
        with pytest.raises((ValueError, OverflowError)):
            enc._packer(values)
        return
    assert enc._packer(values) == want


@pytest.mark.parametrize("bus", list(PATHS))
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_fused_encoders_equal_the_general_path(bus, data):
    """The one-pass encoder of the common call (every signal but COUNTER and CRC) gives the bytes,
    ``clamped`` and alive counter of prepare + packer, and is taken for the rig's messages."""
    c = Codec(PATHS[bus])
    names = sorted(m.name for m in c.db.messages if not m.is_multiplexed()
                   and not {"MAC", "FRESHNESS"} <= {s.name for s in m.signals})
    name = data.draw(st.sampled_from(names))
    fused, general = Encoder(c, name), Encoder(c, name)
    assert fused._fused is not None
    general._fused = None
    for _ in range(3):
        values = {s.name: _value(data.draw, s) for s in c.message(name).signals if s.name not in ("COUNTER", "CRC")}
        counter = data.draw(st.none() | st.integers(-20, 40))
        assert _encode(fused, values, counter, 0) == _encode(general, values, counter, 0), values
        assert (fused.clamped, fused.counter) == (general.clamped, general.counter)
