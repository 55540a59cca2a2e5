"""The plant's failure-insertion unit: fault instances, their timing, and what is in effect.

A fault is *pending* before its start, *live* from its start until its duration ends (or until
it is cleared, for duration 0), and *in effect* while live and, with the intermittent option,
inside an "on" burst. An ``intermittent`` sensor fault additionally opens the line in random
bursts (uniform between its shortest and longest burst) drawn from its own generator, so that
inserting a fault never changes the sensor noise sequence of the other channels.

At each off -> on edge the plant captures what the fault freezes (the piston position for a
lock, the sensor output for a stuck sensor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rig.faults import FaultRequest


@dataclass
class PlantFault:
    """One inserted fault and its timing state."""

    serial: int
    req: FaultRequest
    start_s: float | None
    rng: np.random.Generator
    live: bool = False
    effective: bool = False
    edge: bool = False  #: became effective at the last update
    captured: float | None = None
    burst_open: bool = True
    next_toggle_s: float = math.inf
    bursts: int = 0

    @property
    def code(self) -> int:
        return self.req.fault.code

    @property
    def name(self) -> str:
        return self.req.fault.name

    @property
    def target(self) -> str:
        return self.req.target.name

    @property
    def value(self) -> float | None:
        return self.req.value

    @property
    def end_s(self) -> float:
        if self.start_s is None or not self.req.duration_ms:
            return math.inf
        return self.start_s + self.req.duration_ms * 1e-3

    def _burst_s(self) -> float:
        hi = (self.req.value if self.req.value is not None else 200.0) * 1e-3
        lo = (self.req.value2 if self.req.value2 is not None else 20.0) * 1e-3
        return float(self.rng.uniform(lo, hi))

    def update(self, t: float) -> bool:
        """Update the state for time ``t``; returns False once the fault has expired."""
        if self.start_s is None:
            self.start_s = t
        if self.req.fault.name == "intermittent" and self.next_toggle_s == math.inf:
            self.next_toggle_s = self.start_s + self._burst_s()  # the first (open) burst
        if t >= self.end_s:
            self.live = self.effective = self.edge = False
            return False
        was = self.effective
        self.live = t >= self.start_s
        on = self.live
        if on and self.req.intermittent:
            on = self.req.duty_on(t - self.start_s)
        self.effective = on
        self.edge = on and not was
        if self.req.fault.name == "intermittent" and self.live:
            while t >= self.next_toggle_s:
                self.burst_open = not self.burst_open
                self.next_toggle_s += self._burst_s()
                self.bursts += 1
        return True

    def as_dict(self) -> dict:
        d = self.req.as_dict()
        d.update(
            id=self.serial,
            start_s=self.start_s,
            live=self.live,
            effective=self.effective,
        )
        if self.req.fault.name == "intermittent":
            d["line_open"] = self.effective and self.burst_open
        if self.captured is not None:
            d["captured"] = self.captured
        return d


@dataclass
class FaultTable:
    """The plant's inserted faults, in insertion order.

    Parameters
    ----------
    seed : int
        Seeds each fault's generator with ``(seed, serial)``.
    """

    seed: int = 1
    faults: list[PlantFault] = field(default_factory=list)
    serial: int = 0
    expired: int = 0
    cleared: int = 0

    def insert(self, req: FaultRequest, start_s: float | None) -> PlantFault:
        """Insert a fault; the same fault type on the same target replaces the old one."""
        self.remove(req.fault.code, req.target.code)
        self.serial += 1
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 1, self.serial]))
        f = PlantFault(self.serial, req, start_s, rng)
        self.faults.append(f)
        return f

    def remove(self, code: int, target_code: int) -> int:
        keep = [f for f in self.faults if not (f.code == code and f.req.target.code == target_code)]
        n = len(self.faults) - len(keep)
        self.faults = keep
        self.cleared += n
        return n

    def remove_all(self) -> int:
        n = len(self.faults)
        self.faults = []
        self.cleared += n
        return n

    def update(self, t: float) -> list[PlantFault]:
        """Update every fault for ``t``; drop the expired ones; return those with an on-edge."""
        keep, edges = [], []
        for f in self.faults:
            if f.update(t):
                keep.append(f)
                if f.edge:
                    edges.append(f)
            else:
                self.expired += 1
        self.faults = keep
        return edges

    def effective_on(self, target: str) -> list[PlantFault]:
        return [f for f in self.faults if f.effective and f.target == target]

    def live(self) -> list[PlantFault]:
        return [f for f in self.faults if f.live]

    def mask(self) -> int:
        """Bit ``code`` set for every live fault type (PLANT_STATUS.FAULT_MASK)."""
        m = 0
        for f in self.faults:
            if f.live:
                m |= 1 << f.code
        return m
