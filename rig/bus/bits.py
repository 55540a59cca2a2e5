"""CAN frame length on the wire, bit stuffing included, and arbitration order.

The one home of a frame's time on the bus: :func:`frame_time_s` (a ``can.Message``) and
:func:`frame_bits` (the fields of one) serve the embedded bus (:mod:`rig.bus.broker`, through
:mod:`rig.bus.arbiter`), the lockstep's simulated bus, the schedule, the runtime and the monitor.

Classical CAN (ISO 11898-1) data and remote frames: the length is computed from the frame's
actual bits. The stuffed region runs from SOF to the end of the 15-bit CRC; the CRC is computed
(polynomial 0x4599, initial value 0) over SOF .. data, and a stuff bit of opposite value is
inserted after every five identical bits (stuff bits count towards the next run). Then come CRC
delimiter, ACK slot, ACK delimiter and seven EOF bits (10 bits, not stuffed) and the 3-bit
intermission, which is counted as part of the frame so that back-to-back frames add up to the
bus time.

CAN FD (ISO format): the dynamic stuff bits from SOF to the end of the data field are computed
from the actual bits; the stuff count field and the CRC field (17 bits up to 16 data bytes, 21
above) carry fixed stuff bits (6 resp. 7, one before the stuff count and one after every four
bits). With bit rate switching (BRS), ESI, DLC, data, stuff count and CRC are sent at the data
bit rate; everything else at the nominal bit rate. Data lengths that are not valid FD lengths are
padded up to the next one, as a controller does.

Error frames occupy 6 (error flag) + 8 (delimiter) + 3 (intermission) = 17 bit times; overlapping
error flags of several nodes are not modelled.

The worst-case formula (Davis et al. 2007) is available as :func:`worst_case_bits` for the
schedule's static checks: ``g + 8 n + 13 + floor((g + 8 n - 1) / 4)`` with ``g = 34`` (standard)
or ``54`` (extended).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    import can

#: Bits after the CRC: CRC delimiter, ACK slot, ACK delimiter, 7 EOF bits, 3 intermission.
TAIL_BITS = 13
ERROR_FRAME_BITS = 17
CRC15_POLY = 0x4599

#: Valid CAN FD data lengths and their DLC codes.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_FD_PAD = {}
for _n in range(65):
    _FD_PAD[_n] = next(x for x in FD_LENGTHS if x >= _n)
_FD_DLC = {n: i for i, n in enumerate(FD_LENGTHS)}


def _crc15_table() -> list[int]:
    table = []
    for i in range(256):
        r = i << 7
        for _ in range(8):
            r = ((r << 1) ^ CRC15_POLY) if r & 0x4000 else (r << 1)
            r &= 0x7FFF
        table.append(r)
    return table


_T15 = _crc15_table()


def crc15_bits(value: int, nbits: int) -> int:
    """CRC-15/CAN of the ``nbits`` most significant bits of ``value`` (MSB first).

    The initial value is 0, so leading zero bits do not change the CRC: the bit string is
    left-padded to whole bytes and processed a byte at a time.
    """
    nbytes = (nbits + 7) // 8
    crc = 0
    t = _T15
    for b in value.to_bytes(nbytes, "big"):
        crc = ((crc << 8) & 0x7FFF) ^ t[((crc >> 7) ^ b) & 0xFF]
    return crc


def crc15_bitwise(bits: str) -> int:
    """CRC-15/CAN, one bit at a time as in the Bosch specification (reference for tests)."""
    crc = 0
    for ch in bits:
        nxt = (ch == "1") ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _build_stuff_tables() -> list[list[int]]:
    """Tables of the stuffing state machine for chunks of 1..8 bits.

    The state is ``last_bit * 5 + run`` (run 0..4 identical bits seen, the start is state 0).
    ``tables[k][state << k | chunk]`` is ``stuff_bits << 4 | new_state`` after feeding the ``k``
    bits of ``chunk``, most significant first.
    """
    tables: list[list[int]] = [[]]
    for k in range(1, 9):
        t = []
        for state in range(10):
            for chunk in range(1 << k):
                last, run = divmod(state, 5)
                count = 0
                for i in range(k - 1, -1, -1):
                    x = (chunk >> i) & 1
                    if x == last:
                        run += 1
                        if run == 5:  # insert a stuff bit of opposite value; it starts a run
                            count += 1
                            last, run = 1 - x, 1
                    else:
                        last, run = x, 1
                t.append(count << 4 | (last * 5 + run))
        tables.append(t)
    return tables


_STUFF = _build_stuff_tables()


def _stuff(value: int, nbits: int, state: int = 0) -> tuple[int, int]:
    """Stuff bits inserted into the ``nbits``-bit string ``value`` (MSB first): (count, state)."""
    count = 0
    head = nbits & 7
    if head:
        r = _STUFF[head][state << head | (value >> (nbits - head))]
        count += r >> 4
        state = r & 15
    body = nbits - head
    if body:
        t = _STUFF[8]
        for b in (value & ((1 << body) - 1)).to_bytes(body >> 3, "big"):
            r = t[state << 8 | b]
            count += r >> 4
            state = r & 15
    return count, state


def stuff_count(bits: str, boundary: int | None = None) -> tuple[int, int]:
    """Number of stuff bits a transmitter inserts into ``bits`` (a string of '0'/'1').

    Returns ``(before, after)``: stuff bits inserted while sending the original bits below index
    ``boundary``, and from it on (``boundary=None``: all are counted in ``before``). A stuff bit
    follows five identical consecutive bits and itself starts the next run.
    """
    n = len(bits)
    v = int(bits, 2) if bits else 0
    if boundary is None or boundary >= n:
        return _stuff(v, n)[0], 0
    k = n - boundary
    c1, state = _stuff(v >> k, boundary)
    c2, _ = _stuff(v & ((1 << k) - 1), k, state)
    return c1, c2


def _classic_bits(can_id: int, extended: bool, remote: bool, dlc: int, data: bytes) -> int:
    dlc &= 0xF
    if extended:
        # SOF, base id 11, SRR=1, IDE=1, ext id 18, RTR, r1=0, r0=0, DLC 4
        v = ((can_id >> 18) & 0x7FF) << 1 | 1
        v = (v << 1 | 1) << 18 | (can_id & 0x3FFFF)
        v = ((v << 1 | (1 if remote else 0)) << 2) << 4 | dlc
        n = 1 + 11 + 1 + 1 + 18 + 1 + 2 + 4
    else:
        v = (can_id & 0x7FF) << 1 | (1 if remote else 0)
        v = (v << 2) << 4 | dlc
        n = 1 + 11 + 1 + 2 + 4
    if not remote and data:
        nd = min(len(data), 8)
        v = (v << (8 * nd)) | int.from_bytes(data[:nd], "big")
        n += 8 * nd
    crc = crc15_bits(v, n)
    v = (v << 15) | crc
    n += 15
    s, _ = _stuff(v, n)
    return n + s + TAIL_BITS


def classic_bits(can_id: int, extended: bool = False, remote: bool = False, dlc: int | None = None,
                 data: bytes = b"") -> int:
    """Bit times a classical CAN frame occupies, stuffing and 3-bit intermission included.

    >>> classic_bits(0x7FF, dlc=0) >= 47
    True
    """
    if dlc is None:
        dlc = len(data)
    return _classic_bits(can_id, extended, remote, dlc, bytes(data))


def fd_bits(can_id: int, extended: bool, brs: bool, esi: bool, data: bytes) -> tuple[int, int]:
    """``(nominal_bits, data_bits)`` of a CAN FD frame (ISO), intermission included.

    ``data_bits`` are sent at the data bit rate when ``brs`` is set; the caller decides.
    """
    n_data = _FD_PAD[min(len(data), 64)]
    data = bytes(data[:64]).ljust(n_data, b"\0")
    if extended:
        # SOF, base 11, SRR=1, IDE=1, ext 18, RRS=0, FDF=1, res=0, BRS
        v = ((can_id >> 18) & 0x7FF) << 2 | 0b11
        v = v << 18 | (can_id & 0x3FFFF)
        v = (v << 4) | 0b0100 | (1 if brs else 0)
        arb = 1 + 11 + 2 + 18 + 4
    else:
        # SOF, id 11, RRS=0, IDE=0, FDF=1, res=0, BRS
        v = (can_id & 0x7FF) << 5 | 0b00100 | (1 if brs else 0)
        arb = 1 + 11 + 5
    v = (v << 1 | (1 if esi else 0)) << 4 | _FD_DLC[n_data]
    n = arb + 5
    if n_data:
        v = (v << (8 * n_data)) | int.from_bytes(data, "big")
        n += 8 * n_data
    k = n - arb
    s_arb, state = _stuff(v >> k, arb)
    s_data, _ = _stuff(v & ((1 << k) - 1), k, state)
    crc_len = 17 if n_data <= 16 else 21
    fixed = 6 if n_data <= 16 else 7
    nominal = arb + s_arb + 1 + 2 + 7 + 3  # + CRC delimiter, ACK slot/delimiter, EOF, IFS
    data_phase = (n - arb) + s_data + 4 + crc_len + fixed
    return nominal, data_phase


def frame_bits(can_id: int, *, extended: bool = False, remote: bool = False, error: bool = False,
               fd: bool = False, brs: bool = False, esi: bool = False, dlc: int | None = None,
               data: bytes = b"") -> tuple[int, int]:
    """``(nominal_bits, data_bits)`` a frame occupies on the bus, intermission included.

    ``data_bits`` is non-zero only for CAN FD (sent at the data bit rate when ``brs`` is set).
    A classical frame's DLC field is ``dlc`` (``len(data)`` when None) and its data field the
    first 8 bytes of ``data`` (none for a remote frame); a CAN FD frame's DLC follows from its
    padded data length. An error frame is :data:`ERROR_FRAME_BITS`.

    >>> frame_bits(0, error=True)
    (17, 0)
    """
    if error:
        return ERROR_FRAME_BITS, 0
    if fd:
        return fd_bits(can_id, extended, brs, esi, data)
    return _classic_bits(can_id, extended, remote, len(data) if dlc is None else dlc, data), 0


def bits_time_s(nominal_bits: int, data_bits: int, brs: bool, bitrate: float, data_bitrate: float) -> float:
    """Seconds on the bus of :func:`frame_bits`' result at the given bit rates."""
    if not data_bits:
        return nominal_bits / bitrate
    return nominal_bits / bitrate + data_bits / (data_bitrate if brs else bitrate)


_FT_CACHE: dict[tuple, float] = {}


def frame_time_s(msg: can.Message, bitrate: float = 500_000.0, data_bitrate: float | None = None) -> float:
    """Seconds the frame ``msg`` occupies the bus (its own stuff bits, intermission included).

    The one frame length of the rig: the broker stamps a frame at the end of this time, and the
    schedule, the runtime, the lockstep and the monitor subtract it to find the frame's start.
    What counts, as the embedded bus charges it:

    - classical data frame: the DLC field is ``msg.dlc`` (python-can sets it to the data
      length), the data field the frame's bytes (at most 8);
    - classical remote frame: the DLC field is ``msg.dlc`` (the length asked for, 0..15), no
      data field;
    - CAN FD: the data length (padded up to a valid FD length) sets the DLC; ``data_bitrate``
      (default 2 Mbit/s) applies to the data phase when ``bitrate_switch`` is set;
    - error frame: 17 bit times.

    Memoised on the frame's bits: the sender and every receiver ask for the same frame.

    >>> import can
    >>> round(frame_time_s(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8))) * 1e6)
    250
    """
    if msg.is_error_frame:
        return ERROR_FRAME_BITS / bitrate
    drate = 2_000_000.0 if data_bitrate is None else data_bitrate
    data = b"" if msg.is_remote_frame else bytes(msg.data or b"")
    key = (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_fd, msg.bitrate_switch,
           msg.error_state_indicator, msg.dlc, data, bitrate, drate)
    t = _FT_CACHE.get(key)
    if t is None:
        if len(_FT_CACHE) > 4096:
            _FT_CACHE.clear()
        brs = bool(msg.bitrate_switch)
        nom, dat = frame_bits(msg.arbitration_id, extended=bool(msg.is_extended_id),
                              remote=bool(msg.is_remote_frame), fd=bool(msg.is_fd), brs=brs,
                              esi=bool(msg.error_state_indicator), dlc=msg.dlc, data=data)
        t = _FT_CACHE[key] = bits_time_s(nom, dat, brs, bitrate, drate)
    return t


def worst_case_bits(n_bytes: int, extended: bool = False) -> int:
    """Worst-case bit times of a classical frame with ``n_bytes`` data (Davis et al. 2007).

    >>> worst_case_bits(8)
    135
    """
    g = 54 if extended else 34
    return g + 8 * n_bytes + 13 + (g + 8 * n_bytes - 1) // 4


def arbitration_key(can_id: int, extended: bool, remote: bool) -> int:
    """An integer that orders frames as CAN arbitration does: the smallest key wins.

    The bits are compared as sent: base id (11), then RTR (standard) or SRR (extended, always
    recessive), then IDE, then the 18 extension bits and the extended RTR. So a standard data
    frame beats a standard remote frame of the same base id, which beats any extended frame of
    that base id.
    """
    if extended:
        base = (can_id >> 18) & 0x7FF
        return base << 21 | 1 << 20 | 1 << 19 | (can_id & 0x3FFFF) << 1 | (1 if remote else 0)
    return (can_id & 0x7FF) << 21 | (1 << 20 if remote else 0)


# ---------------------------------------------------------------------------- reference
def reference_stuff(bits: str) -> tuple[str, int]:
    """Stuff ``bits`` one bit at a time, as a transmitter does: (stuffed string, stuff bits).

    Slow and plain: the independent check of :func:`stuff_count` in the tests.
    """
    out = []
    last = None
    run = 0
    count = 0
    for b in bits:
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            s = "1" if b == "0" else "0"
            out.append(s)
            count += 1
            last, run = s, 1
    return "".join(out), count


def reference_classic_bits(can_id: int, extended: bool, remote: bool, dlc: int, data: bytes) -> int:
    """Bit times of a classical frame built as a bit string field by field (slow reference)."""
    dlc_bits = format(dlc & 0xF, "04b")
    rtr = "1" if remote else "0"
    if extended:
        head = "0" + format(can_id >> 18 & 0x7FF, "011b") + "11" + format(can_id & 0x3FFFF, "018b") + rtr + "00" + dlc_bits
    else:
        head = "0" + format(can_id & 0x7FF, "011b") + rtr + "00" + dlc_bits
    body = "" if remote else "".join(format(b, "08b") for b in data[:8])
    s = head + body
    s += format(crc15_bitwise(s), "015b")
    stuffed, _ = reference_stuff(s)
    return len(stuffed) + TAIL_BITS
