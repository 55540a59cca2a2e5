"""Frame length on the wire (bit stuffing) and arbitration order: rig.bus.bits."""

from __future__ import annotations

import random

import can

from hypothesis import given, settings
from hypothesis import strategies as st

from rig.bus import bits


def _naive_fd(can_id: int, ext: bool, brs: bool, esi: bool, data: bytes) -> tuple[int, int]:
    """CAN FD frame built field by field, stuffed bit by bit, stuff bits split at the BRS bit."""
    n = bits._FD_PAD[len(data)]
    data = data.ljust(n, b"\0")
    if ext:
        arb = "0" + format(can_id >> 18, "011b") + "11" + format(can_id & 0x3FFFF, "018b") + "010" + ("1" if brs else "0")
    else:
        arb = "0" + format(can_id, "011b") + "00" + "10" + ("1" if brs else "0")
    rest = ("1" if esi else "0") + format(bits.FD_LENGTHS.index(n), "04b") + "".join(format(b, "08b") for b in data)
    s = arb + rest
    last, run, before, after = None, 0, 0, 0
    for i, b in enumerate(s):
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            if i < len(arb):
                before += 1
            else:
                after += 1
            last, run = ("1" if b == "0" else "0"), 1
    crc_len, fixed = (17, 6) if n <= 16 else (21, 7)
    return len(arb) + before + 13, len(rest) + after + 4 + crc_len + fixed


def test_crc15_bytewise_matches_the_bitwise_definition():
    r = random.Random(7)
    for _ in range(500):
        n = r.randint(1, 120)
        v = r.getrandbits(n)
        assert bits.crc15_bits(v, n) == bits.crc15_bitwise(format(v, f"0{n}b"))


@settings(max_examples=400, deadline=None)
@given(st.booleans(), st.integers(0, 0x1FFFFFFF), st.booleans(), st.binary(max_size=8))
def test_classic_bits_equal_the_bit_by_bit_reference(ext, can_id, remote, data):
    if not ext:
        can_id &= 0x7FF
    dlc = len(data)
    assert bits.classic_bits(can_id, ext, remote, dlc, data) == bits.reference_classic_bits(can_id, ext, remote, dlc, data)


def test_classic_bits_on_frames_with_long_runs():
    # all-zero and all-one payloads stress the stuffing (runs of 5, stuff bits starting runs)
    for can_id in (0x000, 0x7FF, 0x555, 0x0F0):
        for data in (bytes(8), b"\xff" * 8, b"\x0f\xf0" * 4, b"\x00\xff" * 4):
            assert bits.classic_bits(can_id, data=data) == bits.reference_classic_bits(can_id, False, False, 8, data)


def test_classic_bits_lie_between_no_stuffing_and_the_worst_case():
    r = random.Random(1)
    for _ in range(2000):
        ext = r.random() < 0.5
        n = r.randint(0, 8)
        data = bytes(r.getrandbits(8) for _ in range(n))
        b = bits.classic_bits(r.getrandbits(29 if ext else 11), ext, False, n, data)
        g = 54 if ext else 34
        assert g + 8 * n + 13 <= b <= bits.worst_case_bits(n, ext)


def test_worst_case_formula_values():
    # Davis et al. 2007: 8 data bytes, standard 135 bits, extended 160 bits (3-bit IFS included)
    assert bits.worst_case_bits(8) == 135
    assert bits.worst_case_bits(8, extended=True) == 160
    assert bits.worst_case_bits(0) == 55


def test_stuff_count_by_string_matches_the_reference():
    r = random.Random(5)
    for _ in range(1000):
        s = "".join(r.choice("0001111") for _ in range(r.randint(0, 150)))
        assert bits.stuff_count(s)[0] == bits.reference_stuff(s)[1]


def test_stuff_count_examples():
    assert bits.stuff_count("00000") == (1, 0)
    assert bits.stuff_count("0000") == (0, 0)
    # the stuff bit after 5 zeros is a one and starts a run of ones: 4 more ones make 5
    assert bits.stuff_count("000001111") == (2, 0)
    assert bits.stuff_count("0000000000") == (2, 0)
    assert bits.stuff_count("000000000") == (1, 0)
    assert bits.stuff_count("0000011111", boundary=5) == (1, 1)


@settings(max_examples=300, deadline=None)
@given(st.booleans(), st.integers(0, 0x1FFFFFFF), st.booleans(), st.booleans(), st.binary(max_size=64))
def test_fd_bits_equal_the_reference(ext, can_id, brs, esi, data):
    if not ext:
        can_id &= 0x7FF
    assert bits.fd_bits(can_id, ext, brs, esi, data) == _naive_fd(can_id, ext, brs, esi, data)


def _fd(data, brs):
    return can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=brs, data=data)


def test_fd_time_uses_the_data_bit_rate_only_with_brs():
    data = bytes(range(64))
    slow = bits.frame_time_s(_fd(data, False), 500_000, 2_000_000)
    fast = bits.frame_time_s(_fd(data, True), 500_000, 2_000_000)
    nom, dat = bits.fd_bits(0x123, False, True, False, data)
    assert fast == nom / 500_000 + dat / 2_000_000
    assert slow > fast


def test_error_frame_time():
    assert bits.frame_time_s(can.Message(is_error_frame=True), 500_000) == 17 / 500_000
    assert bits.frame_bits(0, error=True) == (17, 0)


def test_classic_dlc_field_is_the_messages_dlc():
    """The DLC field counts as sent: a remote frame's dlc (up to 15), a data frame's dlc."""
    key = dict(arbitration_id=0x7E0, is_extended_id=False)
    for dlc in range(16):
        rtr = can.Message(is_remote_frame=True, dlc=dlc, **key)
        assert bits.frame_time_s(rtr, 500_000) == bits.reference_classic_bits(0x7E0, False, True, dlc, b"") / 500_000
    # DLC 12 on a classical frame still carries 8 bytes; its DLC bits differ from DLC 8
    data = bytes.fromhex("0102030405060708")
    d8 = can.Message(data=data, **key)
    d12 = can.Message(data=data, dlc=12, check=False, **key)
    assert bits.frame_time_s(d8, 500_000) == bits.reference_classic_bits(0x7E0, False, False, 8, data) / 500_000
    assert bits.frame_time_s(d12, 500_000) == bits.reference_classic_bits(0x7E0, False, False, 12, data) / 500_000
    # the data of a remote frame does not count, and an FD frame's DLC follows its length
    assert bits.frame_time_s(can.Message(is_remote_frame=True, dlc=3, data=b"xyz", check=False, **key), 500_000) == \
        bits.frame_time_s(can.Message(is_remote_frame=True, dlc=3, **key), 500_000)
    assert bits.frame_time_s(can.Message(is_fd=True, dlc=7, data=bytes(12), check=False, **key), 500_000) == \
        bits.frame_time_s(can.Message(is_fd=True, data=bytes(12), **key), 500_000)


def test_frame_time_is_what_the_broker_charges_for_the_record():
    """frame_time_s(msg) equals the time of the wire record the embedded bus transmits."""
    from rig.bus import wire
    from rig.bus.arbiter import record_bits

    msgs = [can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("1122334455667788")),
            can.Message(arbitration_id=0x18DAF110, is_extended_id=True, data=b"\x00" * 3),
            can.Message(arbitration_id=0x7DF, is_extended_id=False, is_remote_frame=True, dlc=8),
            can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, bitrate_switch=True,
                        error_state_indicator=True, data=bytes(range(20))),
            can.Message(arbitration_id=0x80, is_error_frame=True, data=bytes(8))]
    for m in msgs:
        flags = (wire.EXT if m.is_extended_id else 0) | (wire.RTR if m.is_remote_frame else 0) | \
            (wire.ERR if m.is_error_frame else 0) | (wire.FD if m.is_fd else 0) | \
            (wire.BRS if m.bitrate_switch else 0) | (wire.ESI if m.error_state_indicator else 0)
        payload = b"" if m.is_remote_frame else bytes(m.data)
        nom, dat = record_bits(flags, m.arbitration_id, m.dlc, payload)
        assert bits.bits_time_s(nom, dat, bool(flags & wire.BRS), 500_000, 2_000_000) == \
            bits.frame_time_s(m, 500_000, 2_000_000)


def test_arbitration_order_follows_the_bits_on_the_wire():
    key = bits.arbitration_key
    assert key(0x100, False, False) < key(0x101, False, False)
    # same base id: standard data < standard remote < extended (SRR and IDE are recessive)
    assert key(0x100, False, False) < key(0x100, False, True) < key(0x100 << 18, True, False)
    # an extended frame with a lower base id wins against a standard frame
    assert key(0x0FF << 18 | 0x3FFFF, True, True) < key(0x100, False, False)
    # extended frames with the same base: the 18 extension bits, then RTR
    assert key(0x100 << 18 | 1, True, False) < key(0x100 << 18 | 2, True, False)
    assert key(0x100 << 18 | 1, True, False) < key(0x100 << 18 | 1, True, True)
