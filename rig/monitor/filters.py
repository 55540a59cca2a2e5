"""candump filters: ``id:mask``, ``id~mask`` (inverted) and ``#errmask``, as CAN_RAW applies them."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from collections.abc import Iterable

import can

from rig.errors import UsageError
from rig.monitor.frames import CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_FLAG, CAN_ERR_MASK, can_id_word, error_class

# --------------------------------------------------------------------------- filters

_FILTER_RE = re.compile(r"^([0-9A-Fa-f]{1,8})([:~])([0-9A-Fa-f]{1,8})$")
_ERRMASK_RE = re.compile(r"^#([0-9A-Fa-f]{1,8})$")


@dataclass(frozen=True)
class IdFilter:
    """One CAN_RAW filter: ``rx & mask == can_id & mask`` (or ``!=`` when inverted)."""

    can_id: int
    mask: int
    inverted: bool = False

    def matches(self, word: int) -> bool:
        hit = (word & self.mask) == (self.can_id & self.mask)
        return hit != self.inverted

    def as_python_can(self) -> dict:
        """The python-can ``can_filters`` entry (positive filters only)."""
        d = {"can_id": self.can_id & CAN_EFF_MASK, "can_mask": self.mask & CAN_EFF_MASK}
        if self.mask & CAN_EFF_FLAG:
            d["extended"] = bool(self.can_id & CAN_EFF_FLAG)
        return d


def is_filter_spec(text: str) -> bool:
    """Is ``text`` a filter (``id:mask``, ``id~mask`` or ``#errmask``) rather than a bus name?"""
    return bool(_FILTER_RE.match(text) or _ERRMASK_RE.match(text))


@dataclass
class FilterSet:
    """The filters of one bus: frames pass when any id filter matches (all pass without filters).

    ``err_mask`` selects the error classes shown (default: all).
    """

    filters: list[IdFilter] = field(default_factory=list)
    err_mask: int = CAN_ERR_MASK

    @classmethod
    def parse(cls, specs: Iterable[str]) -> FilterSet:
        """Parse ``id:mask``, ``id~mask`` and ``#errmask`` specs (candump syntax, hex)."""
        fs = cls()
        for spec in specs:
            m = _FILTER_RE.match(spec)
            if m:
                can_id, kind, mask = int(m.group(1), 16), m.group(2), int(m.group(3), 16)
                if len(m.group(1)) == 8:
                    can_id |= CAN_EFF_FLAG
                fs.filters.append(IdFilter(can_id, mask & ~CAN_ERR_FLAG & 0xFFFFFFFF, kind == "~"))
                continue
            m = _ERRMASK_RE.match(spec)
            if m:
                fs.err_mask = int(m.group(1), 16) & CAN_ERR_MASK
                continue
            raise UsageError(f"filter {spec!r}: expected <can_id>:<can_mask>, <can_id>~<can_mask> or #<error_mask> (hex)")
        return fs

    def matches(self, msg: can.Message) -> bool:
        if msg.is_error_frame:
            return bool(error_class(msg) & self.err_mask)
        if not self.filters:
            return True
        word = can_id_word(msg)
        return any(f.matches(word) for f in self.filters)

    def python_can_filters(self) -> list[dict] | None:
        """Filters a python-can bus can apply itself, or None when software filtering is needed."""
        if not self.filters or any(f.inverted for f in self.filters):
            return None
        return [f.as_python_can() for f in self.filters]
