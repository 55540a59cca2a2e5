"""Frames in and out of the shell: what the shell hands the runner to send (:class:`Out`), the
named records that travel between the runtime's rooms, and the per-bus state (codec, receive
tracking, encoders, alive counters, frames awaiting their own echo)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from collections.abc import Callable, Mapping

import can

from rig.dbc import Codec, Encoder, RxTracker
from rig.errors import DbcError
from rig.faults import TestCmdDecoder
from rig.schedule import Window


@dataclass(slots=True)
class Out:
    """A frame the shell wants sent now."""

    bus: str
    msg: can.Message
    #: Planned send time (the schedule's Tx trigger, before any slot slip); None: untimed.
    planned: float | None
    #: "ref", "slot", "event", "untimed", "babble"
    kind: str
    window: Window | None = None
    #: the first frame of its Tx trigger (the slot offset is measured on it)
    first: bool = True


@dataclass(frozen=True, slots=True)
class TxTrigger:
    """A Tx trigger of one of the node's exclusive windows in the current cycle."""

    #: when it fires (the REF's start plus the window offset, plus any slot slip)
    t: float
    #: when the schedule plans it (without the slip): the slot offset is measured against it
    planned: float
    window: Window

    def shifted(self, shift_s: float) -> TxTrigger:
        return TxTrigger(self.t + shift_s, self.planned + shift_s, self.window)


@dataclass(frozen=True, slots=True)
class ArbWindow:
    """An arbitrating window of the current cycle, in bus time."""

    open: float
    end: float
    window: Window

    def shifted(self, shift_s: float) -> ArbWindow:
        return ArbWindow(self.open + shift_s, self.end + shift_s, self.window)


@dataclass(frozen=True, slots=True)
class SlotFrame:
    """One encoded message of a Tx trigger."""

    name: str
    msg: can.Message


@dataclass(frozen=True, slots=True)
class PreparedSlot:
    """The frames of the Tx trigger at ``t``, encoded ahead from buffer version ``version``."""

    t: float
    version: int
    frames: tuple[SlotFrame, ...]


@dataclass(frozen=True, slots=True)
class EventFrame:
    """An event message waiting for an arbitrating window."""

    name: str
    signals: Mapping[str, float]


@dataclass(frozen=True, slots=True)
class SentFrame:
    """A slot or REF frame sent on a bus with own-message echo, not yet seen back."""

    frame_id: int
    payload: bytes
    kind: str
    planned: float | None
    t_send: float


@dataclass(frozen=True, slots=True)
class LostSlot:
    """A lost slot: its Tx trigger time, its window, and how late the trigger was served
    (None: never, the next REF came first)."""

    t: float
    window: str
    late_s: float | None

    def as_dict(self) -> dict[str, object]:
        return {"t": self.t, "window": self.window,
                "late_us": None if self.late_s is None else round(self.late_s * 1e6, 1)}


class BusState:
    """Per-bus state of a shell: codec, receive tracking, encoders and counters."""

    def __init__(self, name: str, codec: Codec, tracker: RxTracker, bitrate: float, data_bitrate: float,
                 node_subs: set[str], accept: dict[tuple[int, bool], str], decoder: TestCmdDecoder | None):
        self.name = name
        self.codec = codec
        self.tracker = tracker
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.node_subs = node_subs
        self.accept = accept
        self.decoder = decoder
        self.encoders: dict[str, Encoder] = {}
        self.counters: dict[str, int] = {}
        #: frames sent and not yet seen back (own-message echo), oldest first
        self.unechoed: deque[SentFrame] = deque(maxlen=64)
        self.echo = False
        self.filtered = 0

    def encoder(self, name: str) -> Encoder:
        """The encoder of message ``name`` (built on first use; DbcError for an unknown one)."""
        enc = self.encoders.get(name)
        if enc is None:
            enc = self.encoders[name] = Encoder(self.codec, name)
        return enc

    def warm(self, sender: str) -> int:
        """Build now the encoders of the messages the DBC names ``sender`` a sender of (each is
        compiled on its first use otherwise: ~1 ms inside the step or Tx trigger that sends it
        first, the first slot of a restarted node). Returns how many were built; a message
        the encoder cannot take is left to fail where it is used."""
        n = 0
        for m in self.codec.db.messages:
            if sender in (m.senders or ()) and m.name not in self.encoders:
                try:
                    self.encoder(m.name)
                except DbcError:
                    continue
                n += 1
        return n

    def commit(self, name: str) -> None:
        """A frame of ``name`` went out: advance its alive counter."""
        enc = self.encoders.get(name)
        if enc is not None and enc.has_counter:
            self.counters[name] = (self.counters.get(name, 0) + 1) % enc.counter_mod


class Emitter(list):
    """A list of outgoing frames that hands each one on as it is appended."""

    def __init__(self, emit: Callable[[Out], None]):
        super().__init__()
        self.emit = emit

    def append(self, out: Out) -> None:  # noqa: D401 - list API
        self.emit(out)

    def extend(self, outs) -> None:
        for o in outs:
            self.emit(o)
