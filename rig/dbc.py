"""DBC access for the rig: encode and decode by message name, end-to-end protection, validity.

Parser, database and codec stay apart, as in cantools: cantools parses the DBC file and owns the
signal scaling; this module adds what a node's communication stack adds on top:

- **E2E protection.** A message with signals ``COUNTER`` and ``CRC`` is protected: the encoder
  fills the alive counter (+1 per transmission) and a CRC-8 (SAE J1850: polynomial 0x1D, init
  0xFF, final xor 0xFF) over the 16-bit data id (the CAN id, little endian) and every payload
  byte except the CRC byte. A message with only ``COUNTER`` gets the counter.
- **Authentication.** A message with ``FRESHNESS`` and ``MAC`` signals is signed with
  :class:`rig.secoc.SecOC` (see there).
- **Validity.** :class:`RxTracker` is the receive side in the opendbc manner: time is an input
  (``update(t, frame)``), so validity is deterministic and testable. Per message it checks the
  CRC, the alive counter with hysteresis, and a timeout after N periods (GenMsgCycleTime).

An unknown message or signal name raises :class:`rig.errors.DbcError` when an encoder is built,
never at run time. At run time nothing raises per frame: problems are counted and flagged.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from collections.abc import Iterable, Mapping

import can
import cantools
from cantools.database.can import Message as DbcMessage

from rig.errors import DbcError
from rig.secoc import SecOC

# --------------------------------------------------------------------------- CRC-8 SAE J1850


def _crc_table() -> list[int]:
    table = []
    for b in range(256):
        crc = b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_CRC_TABLE = _crc_table()


def crc8_j1850(data: bytes | bytearray | Iterable[int], crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xor-out 0xFF).

    >>> hex(crc8_j1850(b"123456789"))
    '0x4b'
    """
    t = _CRC_TABLE
    for b in data:
        crc = t[crc ^ b]
    return crc ^ 0xFF


def _e2e_seed(frame_id: int) -> int:
    """CRC register after the data id (2 bytes, little endian): where the payload's CRC starts."""
    return _CRC_TABLE[_CRC_TABLE[0xFF ^ (frame_id & 0xFF)] ^ ((frame_id >> 8) & 0xFF)]


def _e2e_crc_seeded(seed: int, payload: bytes | bytearray, crc_byte: int) -> int:
    """:func:`e2e_crc` from a precomputed :func:`_e2e_seed` (the same value, fewer steps)."""
    t = _CRC_TABLE
    crc = seed
    if crc_byte:
        for b in payload[:crc_byte]:
            crc = t[crc ^ b]
    for b in payload[crc_byte + 1:]:
        crc = t[crc ^ b]
    return crc ^ 0xFF


def e2e_crc(frame_id: int, payload: bytes | bytearray, crc_byte: int) -> int:
    """The E2E CRC of a payload: data id (2 bytes, little endian) then the payload without its CRC byte."""
    body = bytes((frame_id & 0xFF, (frame_id >> 8) & 0xFF)) + bytes(payload[:crc_byte]) + bytes(payload[crc_byte + 1:])
    return crc8_j1850(body)


# --------------------------------------------------------------------------- database


@lru_cache(maxsize=16)
def load_dbc(path: str | Path) -> cantools.database.can.Database:
    """Load a DBC file with strict checking (cached per path)."""
    p = Path(path)
    try:
        return cantools.database.load_file(str(p), strict=True)
    except FileNotFoundError:
        raise DbcError(f"{p}: no such DBC file") from None
    except Exception as exc:  # cantools raises several parser error types
        raise DbcError(f"{p}: cannot load: {exc}") from None


def _did_you_mean(name: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


# --------------------------------------------------------------------------- fast codec
#
# cantools packs and unpacks through bitstruct formats and conversion objects, several µs per
# frame. For the layouts the rig's DBCs use (little-endian integer signals, scale/offset,
# multiplexing) a message is compiled once into tuples that pack and unpack with plain int bit
# operations on int.from_bytes / to_bytes. The arithmetic is cantools' own: the same rounding on
# encode (round((value - offset) / scale), or the conversion's own method where it differs) and
# the same ``raw * scale + offset`` on decode, so bytes and floats are identical. Anything else
# (big-endian or float signals, a container, a value that is not a plain number, a raw value
# outside the signal's bits, a missing signal, an undefined multiplexer value on encode) falls
# back to cantools, which stays the reference.

_IDENT, _LINEAR, _CALL = 0, 1, 2


def _conv_kind(conv) -> tuple[int, object, object, object]:
    """(kind, scale, offset, conversion) of a signal's numeric conversion, choices stripped."""
    from cantools.database import conversion as cv

    inner = getattr(conv, "_conversion", conv) if isinstance(conv, cv.NamedSignalConversion) else conv
    if type(inner) is cv.IdentityConversion and not inner.is_float:
        return _IDENT, 1, 0, inner
    if type(inner) is cv.LinearConversion and not inner.is_float:
        return _LINEAR, inner.scale, inner.offset, inner
    return _CALL, inner.scale, inner.offset, inner


def _compile_node(node) -> tuple:
    """One cantools codec node as (signals, multiplexers) tuples (see :func:`_compile`)."""
    sigs = []
    for sig in node["signals"]:
        kind, scale, offset, conv = _conv_kind(sig.conversion)
        n = sig.length
        if sig.is_signed:
            lo, hi, signbit = -(1 << (n - 1)), (1 << (n - 1)) - 1, 1 << (n - 1)
        else:
            lo, hi, signbit = 0, (1 << n) - 1, 0
        sigs.append((sig.name, sig.start, (1 << n) - 1, lo, hi, signbit, 1 << n, kind, scale, offset, conv))
    muxes = tuple((name, {mux_id: _compile_node(sub) for mux_id, sub in branches.items()})
                  for name, branches in node["multiplexers"].items())
    return tuple(sigs), muxes


def _compile(msg: DbcMessage) -> tuple | None:
    """The fast layout of ``msg``, or None when cantools must do the work."""
    if msg.is_container or msg._codecs is None or msg.length > 64:
        return None
    for sig in msg.signals:
        if sig.byte_order != "little_endian" or sig.conversion.is_float or sig.length < 1:
            return None
    return _compile_node(msg._codecs)


def _fast_pack(node: tuple, data: Mapping) -> int | None:
    """Raw payload integer (little endian) of ``data``, or None to leave it to cantools."""
    v = 0
    for name, start, mask, lo, hi, _sb, _full, kind, scale, offset, conv in node[0]:
        x = data[name]
        tx = type(x)
        if tx is not int and tx is not float:
            return None
        if kind == _IDENT:
            raw = round(x)
        elif kind == _LINEAR:
            raw = round((x - offset) / scale)
        else:
            raw = conv.numeric_scaled_to_raw(x)
        if type(raw) is not int or raw < lo or raw > hi:
            return None
        v |= (raw & mask) << start
    for name, branches in node[1]:
        m = data[name]
        tm = type(m)
        if tm is not int and tm is not float:
            return None
        sub = branches.get(int(m))
        if sub is None:
            return None
        r = _fast_pack(sub, data)
        if r is None:
            return None
        v |= r
    return v


def _fast_unpack(node: tuple, x: int, out: dict) -> bool:
    """Decode the raw payload integer ``x`` into ``out``; False on an undefined multiplexer value."""
    for name, start, mask, _lo, _hi, signbit, full, kind, scale, offset, conv in node[0]:
        raw = (x >> start) & mask
        if raw & signbit:
            raw -= full
        if kind == _IDENT:
            out[name] = raw
        elif kind == _LINEAR:
            out[name] = raw * scale + offset
        else:
            out[name] = conv.raw_to_scaled(raw, False)
    for name, branches in node[1]:
        sub = branches.get(int(out[name]))
        if sub is None or not _fast_unpack(sub, x, out):
            return False
    return True


def _raw_and_pack(i: int, sig: tuple, env: dict) -> list[str]:
    """Generated lines for signal ``i`` of a packer or an encoder: its physical value ``x`` to its
    raw value ``r`` (the constants put in ``env``); None returned when ``r`` is no int inside its
    bits, else ``r`` packed into ``v``."""
    _name, start, mask, lo, hi, _sb, _full, kind, scale, offset, conv = sig
    if kind == _IDENT:
        lines = ["    r = _round(x)"]
    elif kind == _LINEAR:
        env[f"s{i}"], env[f"o{i}"] = scale, offset
        lines = [f"    r = _round((x - o{i}) / s{i})"]
    else:
        env[f"c{i}"] = conv.numeric_scaled_to_raw
        lines = [f"    r = c{i}(x)"]
    return lines + [f"    if type(r) is not _int or r < {lo} or r > {hi}:", "        return None",
                    f"    v |= (r & {mask}) << {start}"]


def _compile_packer(node: tuple):
    """A generated function ``prepared values -> raw payload int or None``, node without multiplexers.

    The same steps as :func:`_fast_pack`, unrolled (None: leave the message to cantools).
    """
    sigs, muxes = node
    if muxes:
        return None
    env: dict = {"_int": int, "_float": float, "_round": round}
    lines = ["def _pack(d):", "    v = 0"]
    for i, sig in enumerate(sigs):
        name = sig[0]
        lines += [f"    x = d[{name!r}]", "    t = type(x)", "    if t is not _int and t is not _float:",
                  "        return None"]
        lines += _raw_and_pack(i, sig, env)
    lines.append("    return v")
    exec(compile("\n".join(lines) + "\n", "<rig.dbc packer>", "exec"), env)
    return env["_pack"]


def _compile_encoder(node: tuple, lims: Mapping[str, tuple], specials: Mapping[str, str]):
    """A generated function ``(signals, counter) -> (raw payload int, clamped) or None``: what
    :meth:`Encoder._prepare` and the packer give, in one pass, for a call that gives every signal
    but the ``specials`` (``COUNTER``: the alive counter ``counter``, ``CRC``: 0) and nothing else.

    None (nothing changed) for any other call, a value that is not a plain int or float, or a raw
    value outside its bits: the encoder then takes its general path. None instead of a function
    for a node with multiplexers or a limit that is not a number.
    """
    sigs, muxes = node
    if muxes:
        return None
    env: dict = {"_int": int, "_float": float, "_round": round, "_isfinite": math.isfinite}
    regular = [sig for sig in sigs if sig[0] not in specials]
    lines = ["def _encode(d, counter):", f"    if len(d) != {len(regular)}:", "        return None",
             "    v = 0", "    n = 0"]
    for i, sig in enumerate(sigs):
        name = sig[0]
        special = specials.get(name)
        if special == "counter":
            lines.append("    x = counter")
        elif special == "zero":
            lines.append("    x = 0")
        else:
            c_lo, c_hi, is_int = lims[name]
            if any(b is not None and type(b) not in (int, float) for b in (c_lo, c_hi)):
                return None
            env[f"l{i}"], env[f"h{i}"] = c_lo, c_hi
            lines += [f"    x = d[{name!r}]", "    t = type(x)", "    if t is _float:",
                      "        if not _isfinite(x):", "            x = 0.0", "            n += 1",
                      "    elif t is not _int:", "        return None"]
            branch = "if"
            if c_lo is not None:
                lines += [f"    if x < l{i}:", f"        x = l{i}", "        n += 1"]
                branch = "elif"
            if c_hi is not None:
                lines += [f"    {branch} x > h{i}:", f"        x = h{i}", "        n += 1"]
            if is_int:
                lines.append("    x = _int(_round(x))")
        lines += _raw_and_pack(i, sig, env)
    lines.append("    return v, n")
    exec(compile("\n".join(lines) + "\n", "<rig.dbc encoder>", "exec"), env)
    return env["_encode"]


def _compile_decoder(node: tuple):
    """A generated function ``raw payload int -> signal dict`` for a node without multiplexers.

    The same operations as :func:`_fast_unpack`, unrolled: mask, sign extension
    (``(r ^ sign) - sign`` equals ``r - 2**n`` when the sign bit is set), then ``raw`` /
    ``raw * scale + offset`` with the conversion's own scale and offset objects.
    """
    sigs, muxes = node
    if muxes:
        return None
    env: dict = {}
    items = []
    for i, (name, start, mask, _lo, _hi, signbit, _full, kind, scale, offset, conv) in enumerate(sigs):
        r = f"((x >> {start}) & {mask})" if start else f"(x & {mask})"
        if signbit:
            r = f"(({r} ^ {signbit}) - {signbit})"
        if kind == _IDENT:
            expr = r
        elif kind == _LINEAR:
            env[f"s{i}"], env[f"o{i}"] = scale, offset
            expr = f"{r} * s{i} + o{i}"
        else:
            env[f"c{i}"] = conv.raw_to_scaled
            expr = f"c{i}({r}, False)"
        items.append(f"{name!r}: {expr}")
    src = "def _decode(x):\n    return {" + ", ".join(items) + "}\n"
    exec(compile(src, "<rig.dbc decoder>", "exec"), env)
    return env["_decode"]


@dataclass(slots=True)
class Decoded:
    """A decoded frame: message name, physical signal values and check status."""

    name: str
    signals: dict[str, float]
    status: str = "ok"  # ok | crc | counter | length | auth | replay | stale | unknown
    frame_id: int = 0


class Encoder:
    """Encoder of one message: built once, so unknown names fail at construction.

    Parameters
    ----------
    codec : Codec
    name : str
        DBC message name.
    signals : iterable of str, optional
        Signal names the caller will provide; checked now.
    """

    def __init__(self, codec: Codec, name: str, signals: Iterable[str] = ()):
        self.codec = codec
        self.msg = codec.message(name)
        self.name = name
        names = {s.name for s in self.msg.signals}
        for s in signals:
            if s not in names:
                raise DbcError(f"{codec.path.name}: {name}: no signal {s!r}{_did_you_mean(s, names)}")
        self.has_counter = "COUNTER" in names
        self.has_crc = "CRC" in names
        self.has_mac = "MAC" in names and "FRESHNESS" in names
        self.counter_mod = 1 << self.msg.get_signal_by_name("COUNTER").length if self.has_counter else 0
        self.crc_byte = -1
        if self.has_crc:
            sig = self.msg.get_signal_by_name("CRC")
            if sig.length != 8 or sig.start % 8 or sig.byte_order != "little_endian":
                raise DbcError(f"{codec.path.name}: {name}.CRC: expected a byte-aligned 8-bit signal, got start {sig.start} length {sig.length}")
            self.crc_byte = sig.start // 8
        if self.has_mac:
            sig = self.msg.get_signal_by_name("MAC")
            if sig.length < 32 or sig.start % 8:
                raise DbcError(f"{codec.path.name}: {name}.MAC: expected a byte-aligned signal of >= 32 bits")
            self.mac_byte = sig.start // 8
            self.mac_len = sig.length // 8
        self.counter = 0
        self.clamped = 0
        self._limits = {s.name: (s.minimum, s.maximum) for s in self.msg.signals}
        self._ints = {s.name for s in self.msg.signals if s.scale == 1 and s.offset == 0 and not s.is_float}
        self._all_defaults = {s.name: 0 for s in self.msg.signals if s.multiplexer_ids is None}
        self._layout = _compile(self.msg) if codec.fast else None
        self._packer = _compile_packer(self._layout) if self._layout is not None else None
        self._length = self.msg.length
        self._muxed = self.msg.is_multiplexed()
        self._lims = {s.name: (s.minimum, s.maximum, s.name in self._ints) for s in self.msg.signals}
        self._seed = _e2e_seed(self.msg.frame_id)
        self._frame_id, self._extended, self._fd = self.msg.frame_id, self.msg.is_extended_frame, self.msg.is_fd
        # one pass for the common call (every signal given but COUNTER and CRC; no SecOC)
        specials = {n: k for n, k, on in (("COUNTER", "counter", self.has_counter), ("CRC", "zero", self.has_crc)) if on}
        self._fused = (_compile_encoder(self._layout, self._lims, specials)
                       if self._layout is not None and not self.has_mac and not self._muxed else None)

    @property
    def compiled(self) -> bool:
        """Whether this encoder packs through the compiled fast path (else cantools)."""
        return self._layout is not None
    def _prepare(self, signals: Mapping[str, float]) -> dict:
        data = dict(self._all_defaults) if not self._muxed else {}
        lims = self._lims
        for k, v in signals.items():
            if isinstance(v, float) and not math.isfinite(v):
                v = 0.0
                self.clamped += 1
            lim = lims.get(k)
            if lim is None:  # not a signal of this message: passed on as given
                data[k] = v
                continue
            lo, hi, is_int = lim
            if lo is not None and v < lo:
                v = lo
                self.clamped += 1
            elif hi is not None and v > hi:
                v = hi
                self.clamped += 1
            if is_int:
                v = int(round(v))
            data[k] = v
        return data

    def _payload(self, data: dict, signals: Mapping[str, float]) -> bytearray:
        """The payload of the prepared values ``data``: fast layout, else cantools."""
        layout = self._layout
        if layout is not None:
            packer = self._packer
            try:
                v = packer(data) if packer is not None else _fast_pack(layout, data)
            except Exception:  # anything unusual: cantools decides (and raises what it raises)
                v = None
            if v is not None:
                return bytearray(v.to_bytes(self._length, "little"))
        try:
            return bytearray(self.msg.encode(data, scaling=True, padding=False, strict=False))
        except (KeyError, ValueError, cantools.database.errors.EncodeError) as exc:
            raise DbcError(f"{self.name}: cannot encode {dict(signals)}: {exc}") from None

    def encode(self, signals: Mapping[str, float], *, counter: int | None = None, freshness: int | None = None,
               secoc: SecOC | None = None, timestamp: float = 0.0) -> can.Message:
        """Encode to a ``can.Message``, filling COUNTER, CRC, FRESHNESS and MAC.

        Values outside a signal's DBC range are clamped to it and counted in :attr:`clamped`.
        """
        fused = self._fused
        if fused is not None:
            try:
                c = int(counter if counter is not None else self.counter) % self.counter_mod if self.has_counter else None
                got = fused(signals, c)
            except Exception:  # anything unusual: the general path decides
                got = None
            if got is not None:
                v, clamped = got
                self.clamped += clamped
                if self.has_counter and counter is None:
                    self.counter = (self.counter + 1) % self.counter_mod
                return self._message(bytearray(v.to_bytes(self._length, "little")), timestamp)
        data = self._prepare(signals)
        if self.has_counter:
            if counter is None and "COUNTER" not in signals:
                counter = self.counter
                self.counter = (self.counter + 1) % self.counter_mod
            data["COUNTER"] = int(counter if counter is not None else data["COUNTER"]) % self.counter_mod
        if self.has_crc:
            data["CRC"] = 0
        if self.has_mac:
            if secoc is None or freshness is None:
                raise DbcError(f"{self.name}: an authenticated message needs a key and a freshness value")
            data["FRESHNESS"] = freshness % secoc.mod
            data["MAC"] = 0
        payload = self._payload(data, signals)
        if self.has_mac:
            tag = secoc.mac(self.msg.frame_id, bytes(payload), freshness)
            payload[self.mac_byte:self.mac_byte + self.mac_len] = tag.to_bytes(self.mac_len, "little")
        return self._message(payload, timestamp)

    def _message(self, payload: bytearray, timestamp: float) -> can.Message:
        """The frame of ``payload`` (CRC byte 0, MAC filled): the CRC goes in, and the payload, this
        call's own bytearray, becomes the message's data uncopied."""
        if self.has_crc:
            payload[self.crc_byte] = _e2e_crc_seeded(self._seed, payload, self.crc_byte)
        return can.Message(
            arbitration_id=self._frame_id,
            is_extended_id=self._extended,
            is_fd=self._fd,
            data=payload,
            timestamp=timestamp,
        )


class Codec:
    """One bus's DBC database with the rig's E2E and SecOC rules.

    Parameters
    ----------
    path : str or Path
        DBC file.
    bus : str
        The bus name, used in messages.
    fast : bool
        Encode and decode the layouts it covers through compiled integer code (the default);
        False sends every frame through cantools, the reference (for checking the fast path).
    """

    def __init__(self, path: str | Path, bus: str = "", *, fast: bool = True):
        self.path = Path(path)
        self.fast = fast
        self.bus = bus or self.path.stem
        self.db = load_dbc(str(self.path))
        self._by_name = {m.name: m for m in self.db.messages}
        self._by_id = {(m.frame_id, m.is_extended_frame): m for m in self.db.messages}
        self._encoders: dict[str, Encoder] = {}
        # per message: fast layout (None: cantools decodes)
        self._layouts: dict[str, tuple | None] = {m.name: _compile(m) if fast else None for m in self.db.messages}
        self._decoders = {n: _compile_decoder(lay) for n, lay in self._layouts.items() if lay is not None}
        # per (id, extended): message, name, id, length, CRC byte, MAC byte, MAC length, CRC seed,
        # generated decoder (None: the layout interpreter or cantools), and whether that decoder's
        # signals hold CRC and COUNTER (E2E check) and FRESHNESS and MAC (SecOC check)
        self._rx: dict[tuple[int, bool], tuple] = {}
        for key, m in self._by_id.items():
            names = {sig.name for sig in m.signals}
            crc_b = m.get_signal_by_name("CRC").start // 8 if "CRC" in names else -1
            mb = ml = 0
            if "MAC" in names:
                mac = m.get_signal_by_name("MAC")
                mb, ml = mac.start // 8, mac.length // 8
            self._rx[key] = (m, m.name, m.frame_id, m.length, crc_b, mb, ml, _e2e_seed(m.frame_id),
                             self._decoders.get(m.name), "CRC" in names and "COUNTER" in names,
                             "MAC" in names and "FRESHNESS" in names)

    def message(self, name: str) -> DbcMessage:
        try:
            return self._by_name[name]
        except KeyError:
            raise DbcError(f"{self.path.name}: no message {name!r}{_did_you_mean(name, self._by_name)}") from None

    def has(self, name: str) -> bool:
        return name in self._by_name

    def compiled(self, name: str) -> bool:
        """Whether frames of ``name`` go through the compiled fast path (else cantools)."""
        self.message(name)
        return self._layouts[name] is not None

    def names(self) -> list[str]:
        return list(self._by_name)

    def by_id(self, frame_id: int, extended: bool = False) -> DbcMessage | None:
        return self._by_id.get((frame_id, extended))

    def encoder(self, name: str, signals: Iterable[str] = ()) -> Encoder:
        """The (shared) encoder of ``name``; its alive counter runs across calls."""
        enc = self._encoders.get(name)
        if enc is None:
            enc = self._encoders[name] = Encoder(self, name, signals)
        else:
            Encoder(self, name, signals)  # check the signal names
        return enc

    def encode(self, name: str, signals: Mapping[str, float], **kw) -> can.Message:
        return self.encoder(name).encode(signals, **kw)

    def cycle_time_ms(self, name: str) -> float | None:
        """GenMsgCycleTime of a message in ms, or None for an event message."""
        ct = self.message(name).cycle_time
        return float(ct) if ct else None

    def decode(self, frame: can.Message, secoc: SecOC | None = None, now_ms: int | None = None) -> Decoded:
        """Decode a frame and check what can be checked without history (length, CRC, MAC).

        Never raises: an unknown id gives status "unknown", a short frame "length".
        """
        info = self._rx.get((frame.arbitration_id, bool(frame.is_extended_id)))
        if info is None or frame.is_remote_frame or frame.is_error_frame:
            return Decoded("", {}, "unknown", frame.arbitration_id)
        m, name, frame_id, length, crc_b, mb, ml, seed, fn, e2e, auth = info
        data = bytes(frame.data)
        if len(data) != length:
            return Decoded(name, {}, "length", frame_id)
        signals = None
        if fn is not None:  # the generated decoder: its signals are the message's
            try:
                signals = fn(int.from_bytes(data, "little"))
            except Exception:  # anything unusual: cantools decides
                signals = None
        if signals is None:
            signals = self._decode_slow(m, name, data)
            if signals is None:
                return Decoded(name, {}, "length", frame_id)
            e2e = "CRC" in signals and "COUNTER" in signals
            auth = "MAC" in signals and "FRESHNESS" in signals
        if e2e and data[crc_b] != _e2e_crc_seeded(seed, data, crc_b):
            return Decoded(name, signals, "crc", frame_id)
        if auth:
            if secoc is None or now_ms is None:
                return Decoded(name, signals, "auth", frame_id)
            tag = int.from_bytes(data[mb:mb + ml], "little")
            body = bytearray(data)
            body[mb:mb + ml] = bytes(ml)
            return Decoded(name, signals, secoc.verify(frame_id, bytes(body), int(signals["FRESHNESS"]), tag, now_ms),
                           frame_id)
        return Decoded(name, signals, "ok", frame_id)

    def _decode_slow(self, m: DbcMessage, name: str, data: bytes) -> dict | None:
        """The signals of ``data`` through the layout interpreter or cantools; None when the frame
        does not decode (an undefined multiplexer value, as cantools' DecodeError)."""
        layout = self._layouts[name]
        if layout is not None and name not in self._decoders:
            fast: dict = {}
            try:
                ok = _fast_unpack(layout, int.from_bytes(data, "little"), fast)
            except Exception:  # anything unusual: cantools decides
                ok = None
            if ok is False:
                return None
            if ok:
                return fast
        try:
            return m.decode(data, decode_choices=False, scaling=True, allow_truncated=False)
        except Exception:  # cantools raises DecodeError / KeyError on bad multiplexer ids
            return None


# --------------------------------------------------------------------------- receive side


@dataclass(slots=True)
class MsgState:
    """Receive-side state of one message."""

    name: str
    period_s: float | None
    counter_mod: int = 0
    last_t: float | None = None
    last_counter: int | None = None
    counter_fail: int = 0
    counter_invalid: bool = False
    frames: int = 0
    crc_errors: int = 0
    counter_errors: int = 0
    length_errors: int = 0
    auth_errors: int = 0
    timeouts: int = 0
    timed_out: bool = True
    signals: dict[str, float] = field(default_factory=dict)


class RxTracker:
    """Receive-side validity of a set of messages, with time as an input (opendbc manner).

    A message is *valid* at time ``t`` when it has been received and is not older than
    ``timeout_periods`` periods, and its alive counter is good. The counter check has hysteresis:
    each wrong counter adds one failure and each right one takes one away; the message becomes
    invalid when the failures reach ``max_bad_counter`` and valid again only when they are back to
    zero. Frames with a bad CRC, length or MAC are rejected (counted, not used).

    Parameters
    ----------
    codec : Codec
    names : iterable of str
        Messages to track; unknown names raise DbcError here.
    timeout_periods : float
        A periodic message older than this many GenMsgCycleTime periods is timed out.
    max_bad_counter : int
        Counter failures (net of successes) at which the message becomes invalid.
    """

    def __init__(self, codec: Codec, names: Iterable[str], *, timeout_periods: float = 5.0, max_bad_counter: int = 5,
                 secoc: SecOC | None = None):
        self.codec = codec
        self.secoc = secoc
        self.timeout_periods = timeout_periods
        self.max_bad_counter = max_bad_counter
        self.states: dict[str, MsgState] = {}
        self._ids: set[tuple[int, bool]] = set()
        for n in names:
            m = codec.message(n)
            ct = m.cycle_time
            mod = 0
            if any(s.name == "COUNTER" for s in m.signals):
                mod = 1 << m.get_signal_by_name("COUNTER").length
            self.states[n] = MsgState(n, ct / 1000.0 if ct else None, mod)
            self._ids.add((m.frame_id, m.is_extended_frame))
        self.unknown = 0

    def update(self, t: float, frame: can.Message) -> Decoded:
        """Account one received frame at time ``t`` (seconds) and return it decoded with its status."""
        now_ms = int(round(t * 1000))
        d = self.codec.decode(frame, self.secoc, now_ms)
        st = self.states.get(d.name)
        if st is None:
            self.unknown += 1
            if d.status == "ok":
                d.status = "unknown"
            return d
        st.frames += 1
        status = d.status
        if status != "ok" and status != "counter":
            if status == "length":
                st.length_errors += 1
                return d
            if status == "crc":
                st.crc_errors += 1
                return d
            if status in ("auth", "replay", "stale"):
                st.auth_errors += 1
                return d
        mod = st.counter_mod
        if mod:
            c = int(d.signals["COUNTER"])
            last_t = st.last_t
            resync = last_t is None or (st.period_s is not None and t - last_t > self.timeout_periods * st.period_s)
            if st.last_counter is not None and not resync:
                if c != (st.last_counter + 1) % mod:
                    st.counter_errors += 1
                    st.counter_fail = min(st.counter_fail + 1, self.max_bad_counter)
                elif st.counter_fail > 0:
                    st.counter_fail -= 1
            st.last_counter = c
            # hysteresis: invalid once the failures reach the maximum, valid again only at zero
            if st.counter_fail >= self.max_bad_counter:
                st.counter_invalid = True
            elif st.counter_fail == 0:
                st.counter_invalid = False
            if st.counter_invalid:
                d.status = "counter"
        st.last_t = t
        st.timed_out = False
        st.signals = d.signals
        return d

    def valid(self, name: str, t: float) -> bool:
        """Is ``name`` valid at time ``t``?"""
        st = self.states[name]
        if st.last_t is None:
            return False
        if st.period_s is not None and t - st.last_t > self.timeout_periods * st.period_s:
            if not st.timed_out:
                st.timed_out = True
                st.timeouts += 1
            return False
        return not st.counter_invalid

    def counts(self) -> dict[str, int]:
        """Totals over all tracked messages: frames and each kind of rejection."""
        out = {"frames": 0, "crc": 0, "counter": 0, "length": 0, "auth": 0, "timeouts": 0, "unknown": self.unknown}
        for st in self.states.values():
            out["frames"] += st.frames
            out["crc"] += st.crc_errors
            out["counter"] += st.counter_errors
            out["length"] += st.length_errors
            out["auth"] += st.auth_errors
            out["timeouts"] += st.timeouts
        return out
