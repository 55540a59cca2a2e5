"""The recording engine: python-can writers by file suffix, stamped events, crash-safe flushing.

A :class:`Recorder` is a ``can.Listener`` (so a ``can.Notifier`` can drive it) that writes every
frame it is given through python-can's own writer for the file's suffix:

=========  ============================  =================================================
suffix     writer                        events (fault injections, clearances, gaps, marks)
=========  ============================  =================================================
``.log``   ``can.CanutilsLogWriter``     ``# (1436509052.249713) rig fault-inject ...``
                                         comment lines (canplayer skips them as comments)
``.asc``   ``can.ASCWriter``             event lines ``  12.345678 rig fault-inject ...``
``.blf``   ``can.BLFWriter``             GLOBAL_MARKER objects (``log_event``)
``.mf4``   ``can.MF4Writer`` (asammdf)   ``FILE.events.log`` beside it (MF4 has no marks
                                         in python-can's writer)
=========  ============================  =================================================

Channels keep the bus names ("dcs", "harness") in ``.log`` files. ``.asc``, ``.blf`` and
``.mf4`` number their channels; the recorder numbers the buses in order of first appearance
(1, 2, ...) and records the map as a ``channels`` event (``dcs=1 harness=2``), which
:func:`read_recording` uses to give the frames their names back.

An event is one line of text: ``rig KIND key=value ...`` (values quoted when they contain
spaces), for example ``rig fault-inject fault=loe target=a8 value=0.4 duration_ms=2000 bus=dcs
auth=ok``. Kinds: ``start``, ``stop``, ``channels``, ``fault-inject``, ``fault-clear``,
``fault-clear-all``, ``fault-refused``, ``gap`` (a bus reconnected: frames may be missing),
``mark`` (free text from a caller).

Faults are stamped from the bus: every TEST_CMD frame the recorder sees is decoded
(:class:`rig.faults.TestCmdDecoder`), authenticated with the rig's key when its run directory
has one, de-duplicated across buses, and stamped. A caller in the same process (the scenario
runner) may also call :meth:`Recorder.stamp` directly.

Crash safety: text formats are written through a line buffer that reaches the file only in
whole lines, and everything is flushed every ``flush_interval_s`` (default 0.5 s), so a
SIGKILLed recorder leaves a file that python-can reads up to its last flush. ``stop()`` (on
SIGINT/SIGTERM) writes the format's trailer.

The rooms: :mod:`rig.recorder.events` (events and fault intervals), :mod:`rig.recorder.formats`
(suffixes), :mod:`rig.recorder.stamps` (fault stamps from TEST_CMD frames),
:mod:`rig.recorder.writer` (:class:`Recorder`) and :mod:`rig.recorder.reader`; every name is
importable from ``rig.recorder`` as well.
"""

from __future__ import annotations

from rig.recorder.events import EVENT_PREFIX, Event, FaultInterval, fault_intervals, format_event, parse_event
from rig.recorder.formats import SUFFIXES, check_suffix
from rig.recorder.reader import Recording, iter_recording, read_recording
from rig.recorder.stamps import TestCmdStamper
from rig.recorder.writer import Recorder

__all__ = [
    "EVENT_PREFIX", "SUFFIXES", "Event", "FaultInterval", "Recorder", "Recording", "TestCmdStamper",
    "check_suffix", "fault_intervals", "format_event", "iter_recording", "parse_event", "read_recording",
]
