"""The recording engine: python-can writers by file suffix, stamped events, crash-safe flushing.

A :class:`Recorder` is a ``can.Listener`` (so a ``can.Notifier`` can drive it) that writes every
frame it is given through python-can's own writer for the file's suffix:

=========  ============================  =================================================
suffix     writer                        events (fault injections, clearances, gaps, marks)
=========  ============================  =================================================
``.log``   ``can.CanutilsLogWriter``     ``FILE.events.jsonl`` beside it (the .log is pure
                                         candump -L, which every reader reads); with
                                         ``events_inline``: ``# (1436509052.249713) rig
                                         fault-inject ...`` comment lines in the .log
``.asc``   ``can.ASCWriter``             event lines ``  12.345678 rig fault-inject ...``
``.blf``   ``can.BLFWriter``             GLOBAL_MARKER objects (``log_event``)
``.mf4``   ``can.io.mf4.MF4Writer``      ``FILE.events.jsonl`` beside it (python-can's MF4
           (asammdf; ASAM MDF 4.10       writer keeps no events); the file is written when
           CAN_DataFrame bus logging;    the recording stops
           data frames in batches:
           :mod:`rig.recorder.mdf`)
=========  ============================  =================================================

Channels keep the bus names ("dcs", "harness") in ``.log`` files. ``.asc``, ``.blf`` and
``.mf4`` number their channels; the recorder numbers the buses in order of first appearance
(1, 2, ...) and records the map as a ``channels`` event (``dcs=1 harness=2``), which
:func:`read_recording` uses to give the frames their names back.

An events file (``run.log`` -> ``run.events.jsonl``) has one JSON object per line,
``{"t": 1797623147.260486, "kind": "fault-inject", "fields": {"fault": "loe", ...}}``, with
``t`` on the frames' clock (unix seconds). :func:`read_recording` merges it with the frames.

In a file that holds its events (``.asc``, ``.blf``, a ``.log`` with ``events_inline``), an
event is one line of text: ``rig KIND key=value ...`` (values quoted when they contain
spaces), for example ``rig fault-inject fault=loe target=a8 value=0.4 duration_ms=2000 bus=dcs
auth=ok``. Kinds: ``start``, ``stop``, ``channels``, ``fault-inject``, ``fault-clear``,
``fault-clear-all``, ``fault-refused``, ``gap`` (a bus reconnected: frames may be missing),
``mark`` (free text from a caller).

Faults are stamped from the bus: every TEST_CMD frame the recorder sees is decoded
(:class:`rig.faults.TestCmdDecoder`), authenticated with the rig's key when its run directory
has one, de-duplicated across buses, and stamped. A caller in the same process (the scenario
runner) may also call :meth:`Recorder.stamp` directly.

Crash safety: text formats (and the events file) are written through a line buffer that
reaches the file only in whole lines, and everything is flushed every ``flush_interval_s`` (default 0.5 s), so a
SIGKILLed recorder leaves a file that python-can reads up to its last flush. ``stop()`` (on
SIGINT/SIGTERM) writes the format's trailer.

The rooms: :mod:`rig.recorder.events` (events and fault intervals), :mod:`rig.recorder.formats`
(suffixes, the events file's name), :mod:`rig.recorder.stamps` (fault stamps from TEST_CMD frames),
:mod:`rig.recorder.mdf` (the .mf4 writer),
:mod:`rig.recorder.writer` (:class:`Recorder`) and :mod:`rig.recorder.reader`; every name is
importable from ``rig.recorder`` as well.
"""

from __future__ import annotations

from rig.recorder.events import (
    EVENT_PREFIX,
    Event,
    FaultInterval,
    event_json,
    fault_intervals,
    format_event,
    parse_event,
    parse_event_json,
)
from rig.recorder.formats import EVENTS_SUFFIX, SUFFIXES, check_suffix, events_path
from rig.recorder.reader import Recording, iter_recording, read_events_file, read_recording
from rig.recorder.stamps import TestCmdStamper
from rig.recorder.writer import Recorder

__all__ = [
    "EVENTS_SUFFIX", "EVENT_PREFIX", "SUFFIXES", "Event", "FaultInterval", "Recorder", "Recording", "TestCmdStamper",
    "check_suffix", "event_json", "events_path", "fault_intervals", "format_event", "iter_recording", "parse_event",
    "parse_event_json", "read_events_file", "read_recording",
]
