"""Schedule annotation of candump lines: basic cycle, window and offset error from the REF frames seen."""

from __future__ import annotations

from dataclasses import dataclass, field
from collections.abc import Callable, Mapping, Sequence

import can

# --------------------------------------------------------------------------- schedule annotation


@dataclass(frozen=True)
class WindowPlan:
    """One window of the schedule matrix, as the annotator needs it: times in microseconds and
    the planned frame ids (built from a :class:`rig.schedule.Window` by ``rig dump``).

    Parameters
    ----------
    name : str
        The window's name (its owner node for an exclusive window).
    offset_us : float
        Start of the window after the start of REF.
    length_us : float
        Length of the window (its Tx_Enable interval for an exclusive window).
    exclusive : bool
        An exclusive window (one owner) rather than an arbitrating one.
    messages : mapping of frame id -> (repeat, cycle_offset)
        Messages planned in this window: sent in basic cycles where
        ``cycle % repeat == cycle_offset``.
    tx_enable_us : float, optional
        How long after the window's start a planned frame may start; later is ``late``
        (default: the whole window).
    """

    name: str
    offset_us: float
    length_us: float
    exclusive: bool = True
    messages: Mapping[int, tuple[int, int]] = field(default_factory=dict)
    tx_enable_us: float | None = None

    def plans(self, frame_id: int, cycle: int | None) -> bool:
        rc = self.messages.get(frame_id)
        if rc is None:
            return False
        repeat, off = rc
        return cycle is None or repeat <= 1 or cycle % repeat == off % repeat


class ScheduleAnnotator:
    """Annotates each frame with its basic cycle, window and offset error, from the REF frames seen.

    The cycle count comes from REF.CYCLE_COUNT; the offset of a frame is the time between the start
    of the last REF and the start of the frame (receive timestamps minus the frame's own duration
    on the bus when ``frame_time_s`` is given). A frame planned in an exclusive window gets
    ``err_us`` = offset - planned offset, flagged `` early`` (before the window) or `` late``
    (after its Tx enable interval); a frame in an arbitrating window gets the window's name, one
    in another node's exclusive window `` unplanned``; elsewhere ``window=none``.

    Parameters
    ----------
    ref_id : int
        CAN id of REF.
    windows : sequence of WindowPlan
        The schedule matrix (may be empty: then only cycle and offset are shown).
    decode_cycle : callable(bytes) -> int
        Reads CYCLE_COUNT from a REF payload.
    frame_time_s : callable(can.Message) -> float, optional
        Duration of a frame on the bus (bit timing); None: receive times are used as they are.
    tolerance_us : float
        Timestamp resolution allowed before a frame counts as early or late.
    """

    def __init__(self, ref_id: int, windows: Sequence[WindowPlan], decode_cycle: Callable[[bytes], int],
                 frame_time_s: Callable[[can.Message], float] | None = None, tolerance_us: float = 2.0):
        self.ref_id = ref_id
        self.tolerance_us = tolerance_us
        self.windows = list(windows)
        self.decode_cycle = decode_cycle
        self.frame_time_s = frame_time_s or (lambda m: 0.0)
        self.t_ref: float | None = None
        self.cycle: int | None = None
        self._planned: dict[int, list[WindowPlan]] = {}
        for w in self.windows:
            for fid in w.messages:
                self._planned.setdefault(fid, []).append(w)

    def _start(self, msg: can.Message) -> float:
        return (msg.timestamp or 0.0) - self.frame_time_s(msg)

    def annotate(self, msg: can.Message) -> str:
        if msg.is_error_frame:
            return ""
        if msg.arbitration_id == self.ref_id and not msg.is_extended_id and not msg.is_remote_frame:
            try:
                self.cycle = int(self.decode_cycle(bytes(msg.data)))
            except Exception:  # a malformed REF: keep the timing, lose the count
                self.cycle = None
            self.t_ref = self._start(msg)
            return f" :: cycle={self.cycle if self.cycle is not None else '?'} window=REF"
        cyc = self.cycle if self.cycle is not None else "?"
        if self.t_ref is None:
            return f" :: cycle={cyc} window=? (no REF yet)"
        off_us = (self._start(msg) - self.t_ref) * 1e6
        for w in self._planned.get(msg.arbitration_id, ()):
            if w.plans(msg.arbitration_id, self.cycle):
                err = off_us - w.offset_us
                enable = w.tx_enable_us if w.tx_enable_us is not None else w.length_us
                flag = " early" if err < -self.tolerance_us else (" late" if err > enable + self.tolerance_us else "")
                return f" :: cycle={cyc} window={w.name} offset_us={off_us:.0f} err_us={err:+.0f}{flag}"
        for w in self.windows:
            if w.offset_us <= off_us <= w.offset_us + w.length_us:
                kind = "" if not w.exclusive else " unplanned"
                return f" :: cycle={cyc} window={w.name} offset_us={off_us:.0f}{kind}"
        return f" :: cycle={cyc} window=none offset_us={off_us:.0f}"
