"""rig.monitor: candump formats (golden, from can-utils lib.c / candump.c), cansend parsing, filters.

Every expected string below is built from the documented formats, not from our own output:

- screen line: ``" " + TIMESTAMP + " " + IFACE (right-aligned to the longest name) + "  " + FRAME``
  where TIMESTAMP is ``"(%010lu.%06lu) "`` (-ta), ``"(%03lu.%06lu) "`` (-td/-tz) or "" and FRAME
  is ``"%03X  "`` / ``"%08X  "`` then ``" [%d] "`` (classic) or ``"[%02d] "`` (FD), then
  ``" %02X"`` per byte; ``" remote request"`` for RTR; ``"%*s" % (3*(8-len)+13, "ERRORFRAME")``.
- log line: ``"(%010lu.%06lu) " + IFACE + " " + ID#DATA``.
"""

from __future__ import annotations

import time

import can
import pytest

from rig import monitor
from rig.errors import UsageError
from rig.monitor import CandumpFormatter, FilterSet, View, format_long, format_short, parse_frame

T = 1436509052.249713


def msg(i, data=b"", ext=False, **kw):
    kw.setdefault("timestamp", T)
    return can.Message(arbitration_id=i, data=data, is_extended_id=ext, **kw)


def screen(iface, frame, ts=""):
    return " " + ts + " " + iface + "  " + frame


# --------------------------------------------------------------------------- screen format

def test_default_line_is_candumps():
    f = CandumpFormatter(["vcan0"])
    assert f.line("vcan0", msg(0x123, bytes.fromhex("1122334455667788"))) == \
        "  vcan0  123   [8]  11 22 33 44 55 66 77 88"


def test_interface_is_right_aligned_to_the_longest_name():
    f = CandumpFormatter(["dcs", "harness"])
    assert f.line("dcs", msg(0x10, b"\x01")) == "      dcs  010   [1]  01"
    assert f.line("harness", msg(0x90, b"\x01")) == "  harness  090   [1]  01"


def test_extended_id_has_8_digits_and_then_standard_ids_are_indented():
    f = CandumpFormatter(["vcan0"])
    assert f.line("vcan0", msg(0x123, b"\xAA")) == screen("vcan0", "123" + "  " + " [1] " + " AA")
    assert f.line("vcan0", msg(0x18FF50E5, b"\xAA\xBB", ext=True)) == \
        screen("vcan0", "18FF50E5" + "  " + " [2] " + " AA BB")
    # candump: "once we detected a EFF frame indent SFF frames accordingly"
    assert f.line("vcan0", msg(0x123, b"\xAA")) == screen("vcan0", "     123" + "  " + " [1] " + " AA")


def test_zero_length_frame_keeps_the_trailing_space():
    assert format_long(msg(0x7A, b"")) == "07A   [0] "


def test_remote_frames():
    assert format_long(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=0, is_extended_id=False)) == \
        "123   [0]  remote request"
    assert format_long(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=3, is_extended_id=False)) == \
        "123   [3]  remote request"


def test_can_fd_frames_use_two_digit_lengths():
    data = bytes(range(12))
    expected = "123  [12] " + "".join(f" {b:02X}" for b in data)
    assert format_long(msg(0x123, data, is_fd=True)) == expected
    data = bytes(range(64))
    assert format_long(msg(0x1ABCDEF, data, ext=True, is_fd=True)) == \
        "01ABCDEF  [64] " + "".join(f" {b:02X}" for b in data)


def test_error_frames():
    e = can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x04, 0, 0, 0, 0, 0, 0]))
    assert format_long(e) == "20000004   [8] " + " 00 04 00 00 00 00 00 00" + "ERRORFRAME".rjust(13)
    # -e: the error classes on the next line, tab-indented (snprintf_can_error_frame)
    assert format_long(e, View(errors=True)).split("\n") == [
        "20000004   [8] " + " 00 04 00 00 00 00 00 00" + "   ERRORFRAME",
        "\tcontroller-problem{rx-error-warning}",
    ]
    prot = can.Message(arbitration_id=0x008 | 0x080, is_error_frame=True,
                       data=bytes([0, 0, 0x04, 0x0A, 0, 0, 5, 7]))
    assert monitor.error_frame_text(prot) == \
        "protocol-violation{{bit-stuffing-error}{data-field}},bus-error,error-counter-tx-rx{{5}{7}}"


def test_ascii_column():
    data = b"12\x0034"
    n = len(data)
    expected = "123   [5] " + " 31 32 00 33 34" + "'".rjust(3 * (8 - n) + 4) + "12.34'"
    assert format_long(msg(0x123, data), View(ascii=True)) == expected
    assert format_long(msg(0x123, b"ABCDEFGH"), View(ascii=True)).endswith(" 48   'ABCDEFGH'")


def test_binary_column():
    assert format_long(msg(0x123, b"\x01\xFF"), View(binary=True)) == "123   [2]  00000001 11111111"


def test_timestamps_a_d_z():
    fa = CandumpFormatter(["vcan0"], timestamp="a")
    assert fa.line("vcan0", msg(0x1, b"")) == " (1436509052.249713)  vcan0  001   [0] "
    fd = CandumpFormatter(["vcan0"], timestamp="d")
    fz = CandumpFormatter(["vcan0"], timestamp="z")
    times = [T, T + 0.0105, T + 1.5]
    d = [fd.line("vcan0", msg(0x1, b"", timestamp=t)).split(")")[0] + ")" for t in times]
    z = [fz.line("vcan0", msg(0x1, b"", timestamp=t)).split(")")[0] + ")" for t in times]
    assert d == [" (000.000000)", " (000.010500)", " (001.489500)"]
    assert z == [" (000.000000)", " (000.010500)", " (001.500000)"]


def test_timestamp_absolute_with_date(monkeypatch):
    monkeypatch.setenv("TZ", "UTC")
    time.tzset()
    try:
        f = CandumpFormatter(["vcan0"], timestamp="A")
        assert f.line("vcan0", msg(0x1, b"\x01")) == " (2015-07-10 06:17:32.249713)  vcan0  001   [1]  01"
    finally:
        monkeypatch.delenv("TZ")
        time.tzset()


def test_extra_info_rx_tx_and_fd_flags():
    f = CandumpFormatter(["vcan0"], extra=True)
    assert f.line("vcan0", msg(0x123, b"\x11")) == "  vcan0  RX - -  123   [1]  11"
    assert f.line("vcan0", msg(0x123, b"\x11", is_fd=True, bitrate_switch=True, is_rx=False)) == \
        "  vcan0  TX B -  123  [01]  11"
    fl = CandumpFormatter(["vcan0"], log=True, extra=True)
    assert fl.line("vcan0", msg(0x123, b"\x11")) == "(1436509052.249713) vcan0 123#11 R"


# --------------------------------------------------------------------------- log format

@pytest.mark.parametrize("m, text", [
    (msg(0x123, bytes.fromhex("1122334455667788")), "123#1122334455667788"),
    (msg(0x12345678, b"\x11", ext=True), "12345678#11"),
    (msg(0x7A, b""), "07A#"),
    (can.Message(arbitration_id=0x2AB, is_remote_frame=True, dlc=0, is_extended_id=False), "2AB#R"),
    (can.Message(arbitration_id=0x2AB, is_remote_frame=True, dlc=5, is_extended_id=False), "2AB#R5"),
    (msg(0x123, b"\x11\x22", is_fd=True), "123##01122"),
    (msg(0x123, b"\x11\x22", is_fd=True, bitrate_switch=True), "123##11122"),
    (msg(0x123, b"\x11", is_fd=True, bitrate_switch=True, error_state_indicator=True), "123##311"),
    (can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)), "20000004#0000000000000000"),
])
def test_short_format(m, text):
    assert format_short(m) == text


def test_log_line_and_its_padding():
    f = CandumpFormatter(["vcan0"], log=True)
    assert f.line("vcan0", msg(0x123, bytes.fromhex("1122334455667788"))) == \
        "(1436509052.249713) vcan0 123#1122334455667788"
    f = CandumpFormatter(["dcs", "harness"], log=True)
    assert f.line("dcs", msg(0x10, b"\x01")) == "(1436509052.249713)     dcs 010#01"
    fz = CandumpFormatter(["vcan0"], log=True, timestamp="z")
    fz.line("vcan0", msg(0x1, b""))
    assert fz.line("vcan0", msg(0x1, b"", timestamp=T + 2.25)) == "(002.250000) vcan0 001#"


def test_log_lines_read_back_with_python_can():
    import io

    frames = [msg(0x123, b"\x11\x22"), msg(0x1ABCDEF0 & 0x1FFFFFFF, bytes(8), ext=True),
              can.Message(timestamp=T, arbitration_id=0x55, is_remote_frame=True, dlc=2, is_extended_id=False),
              msg(0x321, bytes(range(16)), is_fd=True, bitrate_switch=True)]
    f = CandumpFormatter(["vcan0"], log=True)
    text = "".join(f.line("vcan0", m) + "\n" for m in frames)
    back = list(can.CanutilsLogReader(io.StringIO(text)))
    assert len(back) == len(frames)
    for a, b in zip(frames, back):
        assert (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_fd, b.bitrate_switch, b.channel) == \
            (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_fd, a.bitrate_switch, "vcan0")
        if not a.is_remote_frame:
            assert bytes(b.data) == bytes(a.data)
        assert abs(b.timestamp - a.timestamp) < 1e-6


# --------------------------------------------------------------------------- cansend syntax

@pytest.mark.parametrize("text, want", [
    ("123#DEADBEEF", dict(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("DEADBEEF"))),
    ("5AA#", dict(arbitration_id=0x5AA, is_extended_id=False, data=b"")),
    ("1F334455#1122334455667788", dict(arbitration_id=0x1F334455, is_extended_id=True, data=bytes.fromhex("1122334455667788"))),
    ("00000123#11", dict(arbitration_id=0x123, is_extended_id=True, data=b"\x11")),
    ("123#R", dict(arbitration_id=0x123, is_remote_frame=True, dlc=0)),
    ("123#R3", dict(arbitration_id=0x123, is_remote_frame=True, dlc=3)),
    ("1F334455#r", dict(arbitration_id=0x1F334455, is_extended_id=True, is_remote_frame=True)),
    ("7A1#11.22.33.44", dict(arbitration_id=0x7A1, data=bytes.fromhex("11223344"))),
    ("123##1", dict(is_fd=True, bitrate_switch=True, data=b"")),
    ("123##311223344", dict(is_fd=True, bitrate_switch=True, error_state_indicator=True, data=bytes.fromhex("11223344"))),
    ("123##0" + "AB" * 64, dict(is_fd=True, data=b"\xAB" * 64)),
    ("123##2.11.22", dict(is_fd=True, error_state_indicator=True, bitrate_switch=False, data=b"\x11\x22")),
    ("20000080#0000000000000000", dict(is_error_frame=True, arbitration_id=0x80)),
])
def test_parse_cansend_syntax(text, want):
    m = parse_frame(text)
    for k, v in want.items():
        got = bytes(getattr(m, k)) if k == "data" else getattr(m, k)
        assert got == v, f"{text}: {k}"


@pytest.mark.parametrize("text", ["123#DEADBEEF", "12345678#R2", "123##1AABB", "07A#", "1ABCDEF0#R"])
def test_parse_and_format_round_trip(text):
    assert format_short(parse_frame(text)) == text


@pytest.mark.parametrize("text, reason", [
    ("123", "no '#' after the CAN id"),
    ("12#11", "the CAN id has 2 hex digits; expected 3 (standard) or 8 (extended)"),
    ("1234#11", "the CAN id has 4 hex digits"),
    ("12G#11", "CAN id: 'G' is not a hex digit"),
    ("800#11", "standard id 0x800 is above 0x7FF (use 8 digits for an extended id)"),
    ("C0000000#11", "extended id 0xC0000000 is above 0x1FFFFFFF"),
    ("123#1", "data: odd number of hex digits"),
    ("123#1G", "data: 'G' is not a hex digit"),
    ("123#112233445566778899", "data: more than 8 bytes (use ## for CAN FD)"),
    ("123#R9", "remote frame length '9': expected one digit 0..8"),
    ("123#R12", "remote frame length '12'"),
    ("123##", "CAN FD: expected a flags nibble (0..F) after '##'"),
    ("123##1" + "00" * 9, "CAN FD: 9 data bytes; expected one of 0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64"),
    ("123##1" + "00" * 65, "data: more than 64 bytes"),
    ("20000080#R", "an error frame cannot be a remote frame"),
    ("20000080##1", "an error frame cannot be a CAN FD frame"),
])
def test_parse_errors_name_what_is_wrong(text, reason):
    with pytest.raises(UsageError) as ei:
        parse_frame(text)
    s = str(ei.value)
    assert s.startswith(f'bad frame "{text}": {reason}'), s
    assert "\n" not in s


# --------------------------------------------------------------------------- filters

def _pass(specs, m):
    return FilterSet.parse(specs).matches(m)


def test_filter_id_mask_matches_sff_and_eff_like_can_raw():
    # candump: "vcan2,123:7FF (matches CAN ID 123 - including EFF and RTR frames)"
    assert _pass(["123:7FF"], msg(0x123))
    assert _pass(["123:7FF"], msg(0x123, ext=True))
    assert _pass(["123:7FF"], can.Message(arbitration_id=0x123, is_remote_frame=True, is_extended_id=False))
    assert not _pass(["123:7FF"], msg(0x124))
    # "vcan2,123:C00007FF (matches CAN ID 123 - only SFF and non-RTR frames)"
    assert _pass(["123:C00007FF"], msg(0x123))
    assert not _pass(["123:C00007FF"], msg(0x123, ext=True))
    assert not _pass(["123:C00007FF"], can.Message(arbitration_id=0x123, is_remote_frame=True, is_extended_id=False))
    # "vcan2,92345678:DFFFFFFF (match only for extended CAN ID 12345678)"
    assert _pass(["92345678:DFFFFFFF"], msg(0x12345678, ext=True))
    assert not _pass(["92345678:DFFFFFFF"], msg(0x12345679, ext=True))
    # 8 digits mark the id as extended (modern candump)
    assert _pass(["12345678:9FFFFFFF"], msg(0x12345678, ext=True))


def test_filter_ranges_inversion_and_or():
    assert [i for i in range(0x0F0, 0x120) if _pass(["100:7F0"], msg(i))] == list(range(0x100, 0x110))
    assert not _pass(["100~7F0"], msg(0x105))
    assert _pass(["100~7F0"], msg(0x205))
    assert _pass(["100:7FF", "200:7FF"], msg(0x200))
    assert not _pass(["100:7FF", "200:7FF"], msg(0x300))
    assert _pass([], msg(0x7FF))


def test_error_mask_filter():
    err = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))  # bus-off
    assert _pass([], err), "error frames are shown by default"
    assert not _pass(["#0"], err)
    assert _pass(["#40"], err)
    assert not _pass(["#4"], err)


def test_python_can_filters_only_for_positive_filters():
    assert FilterSet.parse(["100:7F0"]).python_can_filters() == [{"can_id": 0x100, "can_mask": 0x7F0}]
    assert FilterSet.parse(["100~7F0"]).python_can_filters() is None
    assert FilterSet.parse([]).python_can_filters() is None
    f = FilterSet.parse(["123:C00007FF"]).python_can_filters()
    assert f == [{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}]


@pytest.mark.parametrize("spec", ["12G:7FF", "123", "123:", ":7FF", "123-7FF", "#xyz"])
def test_bad_filters(spec):
    with pytest.raises(UsageError, match="expected <can_id>:<can_mask>"):
        FilterSet.parse([spec])


# --------------------------------------------------------------------------- bus time and stats

def test_frame_time_matches_the_bit_model():
    from rig.bus import bits

    m = msg(0x123, bytes.fromhex("1122334455667788"))
    assert monitor.frame_time_s(m, 500_000) == bits.classic_bits(0x123, data=bytes(m.data)) / 500_000
    # an 8-byte standard frame: at least 111 bits, at most the worst case (135)
    assert 111 / 500_000 <= monitor.frame_time_s(m, 500_000) <= 135 / 500_000


def test_stats_rate_jitter_and_load():
    st = monitor.BusStats({"dcs": 500_000}, {"dcs": lambda i, e: ("REF", 10.0) if i == 0x10 else ("", None)})
    frames = []
    t = 100.0
    for k in range(101):
        jitter = 0.0002 if k % 2 else 0.0
        m = msg(0x10, bytes(5), timestamp=t + 0.01 * k + jitter)
        frames.append(m)
        st.add("dcs", m)
    rows, load, fps = st.snapshot(t + 1.0)
    (r,) = rows
    assert r.name == "REF" and r.total == 101 and r.nominal_ms == 10.0
    assert r.rate_hz == pytest.approx(100.0, rel=1e-3)
    assert r.period_ms == pytest.approx(10.0, abs=1e-3)
    assert r.jitter_ms == pytest.approx(0.2, abs=1e-3)
    assert r.max_dev_ms == pytest.approx(0.2, abs=1e-3)
    busy = sum(monitor.frame_time_s(m, 500_000) for m in frames)
    assert load["dcs"] == pytest.approx(100.0 * busy / 1.0, rel=1e-6)
    assert fps["dcs"] == pytest.approx(101.0)
    text = st.render(rows, load, fps)
    assert "REF" in text and "dcs: load" in text


# --------------------------------------------------------------------------- schedule annotation

def test_schedule_annotation_cycle_window_and_offset_error():
    windows = [monitor.WindowPlan("daq1", 500.0, 900.0, True, {0x100: (1, 0)}, tx_enable_us=400.0),
               monitor.WindowPlan("CORE", 6000.0, 1600.0, True, {0x140: (2, 1)}, tx_enable_us=400.0),
               monitor.WindowPlan("ARB", 7600.0, 1800.0, False, {})]
    ann = monitor.ScheduleAnnotator(0x10, windows, lambda d: d[2] & 0x3F)
    t = 50.0
    assert ann.annotate(msg(0x100, b"", timestamp=t)) == " :: cycle=? window=? (no REF yet)"
    assert ann.annotate(msg(0x10, bytes([0, 0, 3, 0, 0]), timestamp=t)) == " :: cycle=3 window=REF"
    assert ann.annotate(msg(0x100, bytes(5), timestamp=t + 0.000530)) == \
        " :: cycle=3 window=daq1 offset_us=530 err_us=+30"
    assert ann.annotate(msg(0x100, bytes(5), timestamp=t + 0.001000)).endswith("err_us=+500 late")
    assert ann.annotate(msg(0x100, bytes(5), timestamp=t + 0.000400)).endswith("err_us=-100 early")
    assert ann.annotate(msg(0x140, bytes(8), timestamp=t + 0.006100)) == \
        " :: cycle=3 window=CORE offset_us=6100 err_us=+100"
    assert ann.annotate(msg(0x200, bytes(8), timestamp=t + 0.008000)) == " :: cycle=3 window=ARB offset_us=8000"
    assert ann.annotate(msg(0x300, bytes(8), timestamp=t + 0.009500)) == " :: cycle=3 window=none offset_us=9500"
    ann.annotate(msg(0x10, bytes([0, 0, 0, 0, 0]), timestamp=t + 0.01))
    # CORE_STATUS-like 0x140 is planned only in odd cycles: in cycle 0 it is unplanned
    assert ann.annotate(msg(0x140, bytes(8), timestamp=t + 0.01 + 0.0061)) == \
        " :: cycle=0 window=CORE offset_us=6100 unplanned"


def test_schedule_offsets_are_start_of_frame_with_bit_timing():
    ft = lambda m: monitor.frame_time_s(m, 500_000)  # noqa: E731
    ann = monitor.ScheduleAnnotator(0x10, [monitor.WindowPlan("daq1", 500.0, 900.0, True, {0x100: (1, 0)})],
                                    lambda d: 0, ft)
    ref = msg(0x10, bytes(5), timestamp=10.0)
    ann.annotate(ref)
    d = msg(0x100, bytes(8), timestamp=0.0)
    d.timestamp = 10.0 - ft(ref) + 0.0005 + ft(d)  # starts exactly 500 us after REF started
    assert ann.annotate(d) == " :: cycle=0 window=daq1 offset_us=500 err_us=+0"


def test_progress_line():
    import io

    clock = iter([0.0, 0.0, 1.0, 1.0, 2.0, 2.0]).__next__
    out = io.StringIO()
    p = monitor.Progress(out, "recording", force=True, interval_s=0.0, clock=clock)
    p.update(100)
    p.update(300, final=True)
    text = out.getvalue()
    assert "recording: 100 frames" in text and "recording: 300 frames, 200 frames/s, 2.0 s" in text
    assert text.endswith("\n")
