"""ASAM MDF 4 recordings: python-can's MF4 writer (through asammdf), with its data frames
appended in batches.

python-can's :class:`can.io.mf4.MF4Writer` writes the ASAM bus-logging layout (channel groups
``CAN_DataFrame``, ``CAN_ErrorFrame`` and ``CAN_RemoteFrame`` of a CAN bus source) and appends
each frame to its group with one asammdf ``extend`` call: about 3,000 frames a second on the
development machine, less than the whole rig sends (dcs and harness together, about 4,500), so a
recorder of both buses would hold the embedded bus back. :class:`MF4Writer` keeps python-can's
file, groups and record layout (its ``STD_DTYPE``) and appends the data frames a batch at a
time; error and remote frames (rare) go through python-can's own path. The measurement starts at
the recording's first item (:meth:`MF4Writer.rebase`) rather than when the writer is made.
"""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import can

from rig.recorder.mf4support import mf4_module

mf4 = mf4_module()

#: Data frames appended to the file's CAN_DataFrame group at a time (and at every flush).
BATCH = 4096
_GROUP_DATA = 0  # python-can's MF4Writer makes CAN_DataFrame its first channel group


class MF4Writer(mf4.MF4Writer):
    """python-can's MF4 writer whose data frames are appended in batches (see the module doc)."""

    def __init__(self, path: str | Path):
        super().__init__(path)
        self._batch: list[can.Message] = []

    def rebase(self, t: float) -> None:
        """Start the measurement at ``t`` (unix seconds): the header's start time, and the origin
        of the records' times."""
        t = round(t, 6)  # the header keeps microseconds: the records' origin is the same time
        self._mdf.header.start_time = datetime.fromtimestamp(t, UTC)
        self.last_timestamp = self._start_time = t

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            super().on_message_received(msg)
            return
        self._batch.append(msg)
        if len(self._batch) >= BATCH:
            self.flush()

    def flush(self) -> None:
        """Append the data frames held so far to the CAN_DataFrame group."""
        import numpy as np

        msgs, self._batch = self._batch, []
        if not msgs:
            return
        n = len(msgs)
        rows = np.zeros(n, dtype=mf4.STD_DTYPE)
        times = np.empty(n, dtype="<f8")
        last = self.last_timestamp
        for i, m in enumerate(msgs):  # as python-can's writer: a missing time is the last one
            t = m.timestamp if m.timestamp is not None else last
            last = max(last, t)
            times[i] = t - self._start_time
        self.last_timestamp = last
        rows["CAN_DataFrame.BusChannel"] = [can.util.channel2int(m.channel) or 0 for m in msgs]
        rows["CAN_DataFrame.ID"] = [m.arbitration_id for m in msgs]
        rows["CAN_DataFrame.IDE"] = [int(m.is_extended_id) for m in msgs]
        rows["CAN_DataFrame.Dir"] = [0 if m.is_rx else 1 for m in msgs]
        sizes = [len(m.data) for m in msgs]
        rows["CAN_DataFrame.DataLength"] = sizes
        rows["CAN_DataFrame.DLC"] = [can.util.len2dlc(s) if m.is_fd else m.dlc for m, s in zip(msgs, sizes)]
        rows["CAN_DataFrame.EDL"] = [int(m.is_fd) for m in msgs]
        rows["CAN_DataFrame.BRS"] = [int(m.is_fd and m.bitrate_switch) for m in msgs]
        rows["CAN_DataFrame.ESI"] = [int(m.is_fd and m.error_state_indicator) for m in msgs]
        data = b"".join(bytes(m.data).ljust(64, b"\0") for m in msgs)
        rows["CAN_DataFrame.DataBytes"] = np.frombuffer(data, dtype=np.uint8).reshape(n, 64)
        self._mdf.extend(_GROUP_DATA, [(times, None), (rows, None)])

    def stop(self) -> None:
        self.flush()
        super().stop()


__all__ = ["BATCH", "MF4Writer"]
