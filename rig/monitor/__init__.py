"""Bus monitoring: candump-compatible text, cansend parsing, DBC decoding, schedule annotation, statistics.

The rooms: :mod:`rig.monitor.frames` (candump text, cansend parsing, timestamps, candump lines),
:mod:`rig.monitor.filters`, :mod:`rig.monitor.decode` (DBC), :mod:`rig.monitor.annotate`
(schedule) and :mod:`rig.monitor.stats` (statistics, progress line); every name is importable
from ``rig.monitor`` as well. A frame's time on the bus is :func:`rig.bus.bits.frame_time_s`,
re-exported here.

Everything here is a pure function or a small object fed with frames (``can.Message``) and the
name of the bus they came from; nothing opens a socket. ``rig dump``, ``rig send``, the recorder
and the scenario runner share it.

Formats follow can-utils (``lib.c`` and ``candump.c``) byte for byte:

- **Screen line** (``candump``): ``" " + [timestamp + " "] + " " + IFACE + "  " + FRAME`` with the
  interface right-aligned to the longest name, for example ``"  vcan0  123   [8]  11 22 33"``.
  ``FRAME`` is ``sprint_long_canframe``: a standard id as 3 hex digits (indented by 5 once an
  extended frame has been seen), an extended id as 8; ``[n]`` for classic CAN, ``[nn]`` for CAN FD;
  ``remote request``; error frames as ``2000XXXX`` with ``ERRORFRAME``; ``-a`` ASCII and ``-i`` binary.
- **Log line** (``candump -L``): ``(1436509052.249713) vcan0 123#1122334455667788``; ``#R`` remote
  frames with an optional length, ``##F`` CAN FD with its flags nibble (BRS = 1, ESI = 2, as
  python-can writes and reads them).
- **Timestamps** ``-t a|A|d|z``: ``(%010u.%06u)``, ``(YYYY-MM-DD HH:MM:SS.uuuuuu)``, ``(%03u.%06u)``.
- **Filters** ``id:mask`` (match when ``rx_id & mask == id & mask``) and ``id~mask`` (inverted),
  as CAN_RAW applies them to the SocketCAN id word (EFF bit 31, RTR bit 30); an id written with
  8 digits is extended. ``#mask`` sets the error-class mask.

Error frames are shown by default (python-can's SocketCAN backend and the embedded bus deliver
them); ``#0`` hides them, ``#MASK`` keeps only those classes.
"""

from __future__ import annotations

from rig.bus.bits import frame_time_s
from rig.monitor.annotate import ScheduleAnnotator, WindowPlan
from rig.monitor.decode import DbcDecoder
from rig.monitor.filters import FilterSet, IdFilter, is_filter_spec
from rig.monitor.frames import (
    CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_BUSERROR, CAN_ERR_FLAG, CAN_ERR_MASK, CAN_MAX_DLEN, CAN_RTR_FLAG,
    CAN_SFF_MASK, CANFD_BRS, CANFD_ESI, CANFD_LENGTHS, CANFD_MAX_DLEN, TIMESTAMP_MODES, CandumpFormatter,
    Timestamps, View, can_id_word, error_frame_text, format_long, format_short, parse_frame,
)
from rig.monitor.stats import BusStats, IdStats, Progress, StatsRow

__all__ = [
    "CAN_EFF_FLAG", "CAN_EFF_MASK", "CAN_ERR_BUSERROR", "CAN_ERR_FLAG", "CAN_ERR_MASK", "CAN_MAX_DLEN",
    "CAN_RTR_FLAG", "CAN_SFF_MASK", "CANFD_BRS", "CANFD_ESI", "CANFD_LENGTHS", "CANFD_MAX_DLEN",
    "TIMESTAMP_MODES", "BusStats", "CandumpFormatter", "DbcDecoder", "FilterSet", "IdFilter", "IdStats",
    "Progress", "ScheduleAnnotator", "StatsRow", "Timestamps", "View", "WindowPlan", "can_id_word",
    "error_frame_text", "format_long", "format_short", "frame_time_s", "is_filter_spec", "parse_frame",
]
