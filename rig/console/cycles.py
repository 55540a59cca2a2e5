"""The membership matrix of the live console: per basic cycle and scheduled node, was its slot
heard in its window, heard late, or lost?

Time is an input: :class:`CycleTracker` is fed the start time of each frame of the scheduled
bus (its broker timestamp minus its length on the wire) and returns a :class:`CycleRow` when a
REF closes the cycle before it, so it is tested without a bus.

A node's cell in a cycle is ``heard`` when every frame it was planned to send in that cycle
started inside its exclusive window's Tx enable interval, ``late`` when one started after it
(or before the window), ``lost`` when one never came; ``-`` when it had nothing planned. A cycle
whose REF is missing (the next REF came more than 1.5 basic cycles later) is reported as a gap
(``gap`` true) and its cells are not judged: without its REF nobody's slot timing is defined.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

HEARD, LATE, LOST, IDLE = "heard", "late", "lost", "-"


@dataclass(frozen=True)
class CycleRow:
    """One basic cycle of the scheduled bus."""

    t: float  #: start of its REF (the bus's clock, s)
    cycle: int  #: REF's cycle count
    master_id: int  #: REF's master id
    cells: dict[str, str]  #: node -> HEARD, LATE, LOST or IDLE
    gap: bool = False  #: the REF after it came late: the cells are not judged

    def as_json(self) -> dict[str, Any]:
        return {"t": round(self.t, 4), "cycle": self.cycle, "master_id": self.master_id, "gap": self.gap,
                "cells": self.cells}


@dataclass(frozen=True)
class _Planned:
    owner: str
    frame_id: int
    offset_s: float
    tx_enable_s: float
    repeat: int
    cycle_offset: int


@dataclass
class _Open:
    t_ref: float
    cycle: int
    master_id: int
    seen: dict[int, bool] = field(default_factory=dict)  #: frame id -> on time


class CycleTracker:
    """Builds the rows of the membership matrix from the frames of the scheduled bus.

    Parameters
    ----------
    schedule : rig.schedule.Schedule
        The validated matrix (its exclusive windows and their slots).
    tolerance_s : float
        Timestamp resolution allowed before a frame counts as early or late.
    """

    def __init__(self, schedule: Any, tolerance_s: float = 20e-6):
        self.cycle_s = float(schedule.cycle_s)
        self.ref_id = int(schedule.ref.frame_id)
        self.tolerance_s = tolerance_s
        self.nodes: list[str] = list(schedule.owners())
        self._planned: dict[int, _Planned] = {}
        for w in schedule.exclusive:
            for s in w.slots:
                self._planned[s.frame_id] = _Planned(w.owner, s.frame_id, w.offset_s, w.tx_enable_s, s.repeat,
                                                     s.cycle_offset)
        self._open: _Open | None = None

    def watches(self, frame_id: int) -> bool:
        return frame_id == self.ref_id or frame_id in self._planned

    def on_ref(self, t_start: float, cycle: int, master_id: int) -> CycleRow | None:
        """A REF started at ``t_start``: the row of the cycle it closes (None for the first)."""
        row = self._close(t_start)
        self._open = _Open(t_start, int(cycle), int(master_id))
        return row

    def on_frame(self, frame_id: int, t_start: float) -> None:
        """A frame of the scheduled bus started at ``t_start``."""
        o, p = self._open, self._planned.get(frame_id)
        if o is None or p is None or not p.cycle_offset == o.cycle % p.repeat:
            return
        off = t_start - o.t_ref - p.offset_s
        on_time = -self.tolerance_s <= off <= p.tx_enable_s + self.tolerance_s
        # a repeat in the same cycle (a babbling node) cannot make a late slot good
        o.seen[frame_id] = o.seen.get(frame_id, True) and on_time

    def _close(self, t_next: float) -> CycleRow | None:
        o = self._open
        if o is None:
            return None
        gap = t_next - o.t_ref > 1.5 * self.cycle_s
        cells = {n: IDLE for n in self.nodes}
        if not gap:
            for p in self._planned.values():
                if o.cycle % p.repeat != p.cycle_offset:
                    continue
                got = o.seen.get(p.frame_id)
                state = LOST if got is None else (HEARD if got else LATE)
                cells[p.owner] = _worse(cells[p.owner], state)
        return CycleRow(o.t_ref, o.cycle, o.master_id, cells, gap)


_RANK = {IDLE: 0, HEARD: 1, LATE: 2, LOST: 3}


def _worse(a: str, b: str) -> str:
    return a if _RANK[a] >= _RANK[b] else b


__all__ = ["HEARD", "IDLE", "LATE", "LOST", "CycleRow", "CycleTracker"]
