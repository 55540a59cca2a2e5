"""Harness bus load of the plant's I/O at the harness bit rate (worst-case bit stuffing).

The plant's messages are sent at the periods of ``[plant]`` (io_period_ms, status_period_ms);
the other periodic harness messages (the actuator nodes' drive currents) at their
GenMsgCycleTime; event messages (TEST_CMD) are listed but not counted. The issue asks for less
than :data:`LOAD_LIMIT` (60 %).

>>> from nodes.plant.params import PlantParams
>>> from rig.dbc import load_dbc
>>> from rig.config import PROJECT_ROOT
>>> rep = harness_load(PlantParams(), load_dbc(str(PROJECT_ROOT / "dbc" / "harness.dbc")), 1_000_000)
>>> round(rep.plant * 100, 2), round(rep.total * 100, 2), rep.ok
(26.39, 39.14, True)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from nodes.plant.params import IO_MESSAGES, STATUS_MESSAGE, PlantParams

if TYPE_CHECKING:  # pragma: no cover
    from rig.config import RigConfig

#: The harness load the issue allows.
LOAD_LIMIT = 0.60


def worst_case_bits(n_bytes: int, extended: bool = False) -> int:
    """Worst-case bit times of a classical CAN frame, intermission included (Davis et al. 2007).

    ``g + 8 s + 13 + floor((g + 8 s - 1) / 4)`` with ``g`` = 34 (11-bit id) or 54 (29-bit id)
    bits exposed to stuffing.

    >>> worst_case_bits(5), worst_case_bits(8)
    (105, 135)
    """
    g = 54 if extended else 34
    return g + 8 * n_bytes + 13 + (g + 8 * n_bytes - 1) // 4


@dataclass(frozen=True)
class LoadRow:
    """One periodic message: worst-case bits, period and its share of the bus."""

    name: str
    sender: str
    dlc: int
    bits: int
    period_ms: float
    load: float


@dataclass
class HarnessLoad:
    """The harness bus load: per message, the plant's share and the total."""

    bus: str
    bitrate: float
    rows: list[LoadRow] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    limit: float = LOAD_LIMIT

    @property
    def total(self) -> float:
        return sum(r.load for r in self.rows)

    @property
    def plant(self) -> float:
        """Load of the frames the plant sends."""
        return sum(r.load for r in self.rows if r.sender == "plant")

    @property
    def ok(self) -> bool:
        return self.total < self.limit

    def format(self) -> str:
        """A table and a verdict line, for ``rig schedule show``."""
        head = ["message", "sender", "dlc", "bits", "period_ms", "load_%"]
        rows = [head] + [[r.name, r.sender, str(r.dlc), str(r.bits), f"{r.period_ms:g}", f"{r.load * 100:.2f}"]
                         for r in self.rows]
        widths = [max(len(x[i]) for x in rows) for i in range(len(head))]
        lines = ["  ".join(c.rjust(widths[i]) if i >= 2 else c.ljust(widths[i]) for i, c in enumerate(x)).rstrip()
                 for x in rows]
        if self.events:
            lines.append(f"event messages (not counted): {', '.join(self.events)}")
        verdict = "under" if self.ok else "NOT under"
        lines.append(
            f"bus {self.bus} ({self.bitrate / 1000:g} kbit/s): load {self.total * 100:.1f} % "
            f"(plant {self.plant * 100:.1f} %), worst-case stuffing: {verdict} {self.limit * 100:.0f} %"
        )
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        return {
            "bus": self.bus,
            "bitrate": self.bitrate,
            "total": self.total,
            "plant": self.plant,
            "limit": self.limit,
            "ok": self.ok,
            "messages": [r.__dict__ for r in self.rows],
            "events": list(self.events),
        }


def harness_load(params: PlantParams, db: Any, bitrate: float, bus: str = "harness") -> HarnessLoad:
    """The load of the harness DBC's periodic traffic at ``bitrate`` with the plant's periods."""
    own = {m: params.io_period_ms for m in IO_MESSAGES}
    own[STATUS_MESSAGE] = params.status_period_ms
    out = HarnessLoad(bus, float(bitrate))
    for m in db.messages:
        sender = m.senders[0] if m.senders else "?"
        period = own.get(m.name) if sender == "plant" else (float(m.cycle_time) if m.cycle_time else None)
        if period is None:
            out.events.append(m.name)
            continue
        bits = worst_case_bits(int(m.length), bool(m.is_extended_frame))
        out.rows.append(LoadRow(m.name, sender, int(m.length), bits, period, bits / bitrate / (period * 1e-3)))
    return out


def harness_load_from_config(cfg: RigConfig) -> HarnessLoad:
    """:func:`harness_load` for a loaded configuration (its [plant] and its harness [bus.*])."""
    from rig.dbc import load_dbc

    p = cfg.plant
    b = cfg.bus[p.harness_bus]
    return harness_load(p, load_dbc(str(b.dbc_path)), b.bitrate, p.harness_bus)
