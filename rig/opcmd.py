"""Operator commands on the bus: one authenticated frame, and the answer of the system under test.

The profile names the command message and where the answer comes
(:class:`rig.profile.Commands`, :class:`rig.profile.CommandAnswer`): ``rig cmd`` and the live
console (:mod:`rig.console`) both send through :class:`CommandChannel`, so a command from the
page is the same frame, signed with the same key and answered the same way, as one typed.

A command is one frame of the command message signed with the rig's key (SecOC style: a
freshness value and a truncated MAC, :mod:`rig.secoc`). The answering node reports the low bits
of the freshness of the last command it processed and its result; the channel first reads the
current sequence number (50 ms of status frames), so that an older answer cannot be taken for
this one, then sends and waits for the answer.

Example::

    bus = open_bus("dcs", cfg, rig=rig, can_filters=answer_filters(codec, answer))
    with CommandChannel(codec, bus, run_dir, "MON_CMD", answer) as ch:
        ch.send({"CMD": 2, "LAW": 1}, timeout_s=1.0)    # Answer(code=1, name='accepted')
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from collections.abc import Mapping

import can

from rig.errors import BusError, UsageError
from rig.profile import CommandAnswer


@dataclass(frozen=True)
class Answer:
    """What the system under test made of a command: its result code and the code's name
    (``accepted``, ``rate_limited``...; ``code N`` without a name)."""

    code: int
    name: str

    @property
    def accepted(self) -> bool:
        return self.name == "accepted"


class SendFailed(BusError):
    """The command frame could not be sent (``reason``: the bus's own words)."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


def answer_filters(codec: Any, answer: CommandAnswer) -> list[dict[str, Any]]:
    """python-can acceptance filters that let only the answer's status frames in."""
    return [{"can_id": codec.message(answer.message).frame_id, "can_mask": 0x7FF, "extended": False}]


def check_ranges(msg: Any, signals: Mapping[str, float]) -> None:
    """Refuse a signal value outside its DBC range, naming ``MESSAGE.SIGNAL`` (UsageError)."""
    for name, v in signals.items():
        sig = msg.get_signal_by_name(name)
        lo, hi = sig.minimum, sig.maximum
        if lo is not None and hi is not None and not lo - 1e-9 <= float(v) <= hi + 1e-9:
            unit = f" {sig.unit}" if sig.unit else ""
            raise UsageError(f"{msg.name}.{name}: expected {lo:g} .. {hi:g}{unit}, got {float(v):g}{unit}")


class CommandChannel:
    """Sends commands on an open ``bus`` (its filters: :func:`answer_filters`) and reads their
    answers; a reader thread runs from ``__enter__`` (or :meth:`start`) to :meth:`close`.

    Parameters
    ----------
    codec : rig.dbc.Codec
        The bus's DBC.
    bus : can.BusABC
        Opened by the caller (a configured bus or a SocketCAN interface); not closed here.
    run_dir : Path
        The rig's run directory (its command key and freshness counter).
    message : str
        The command message.
    answer : CommandAnswer
        Where the answer comes.
    """

    def __init__(self, codec: Any, bus: can.BusABC, run_dir: Path, message: str, answer: CommandAnswer):
        from rig import secoc

        self.codec = codec
        self.bus = bus
        self.run_dir = Path(run_dir)
        self.message = message
        self.answer = answer
        self.secoc = secoc.SecOC(secoc.load_or_create_key(self.run_dir))
        status = codec.message(answer.message)
        self.result_names = {int(k): str(v) for k, v in (status.get_signal_by_name(answer.result).choices or {}).items()}
        self.seq_mod = 1 << status.get_signal_by_name(answer.seq).length
        self._q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ the reader
    def start(self) -> CommandChannel:
        self._thread = threading.Thread(target=self._read, name="opcmd-answers", daemon=True)
        self._thread.start()
        return self

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.bus.recv(0.05)
            except can.CanError:  # the broker is away; the bus reconnects by itself
                time.sleep(0.02)
                continue
            except (OSError, ValueError):  # the bus was shut down under us
                return
            if m is not None:
                self._q.put(m)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> CommandChannel:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ a command
    def _status(self, timeout_s: float) -> dict[str, Any] | None:
        try:
            m = self._q.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None
        d = self.codec.decode(m)
        return d.signals if d.name == self.answer.message and d.status == "ok" else {}

    def last_seq(self, window_s: float = 0.05) -> int | None:
        """The answering node's current sequence number (``window_s`` of its status frames)."""
        last = None
        t_end = time.monotonic() + window_s
        while (left := t_end - time.monotonic()) > 0:
            s = self._status(left)
            if s is None:
                break
            if s:
                last = int(s[self.answer.seq])
        return last

    def _freshness(self, last_seq: int | None) -> int:
        """The next freshness value whose low bits differ from the last sequence number."""
        from rig import secoc

        fresh = secoc.next_freshness(self.run_dir)
        while last_seq is not None and fresh % self.seq_mod == last_seq:
            fresh = secoc.next_freshness(self.run_dir)
        return fresh

    def send(self, signals: Mapping[str, float], timeout_s: float = 1.0) -> Answer | None:
        """Send one command and wait up to ``timeout_s`` for its answer (None: no answer).

        Raises :class:`SendFailed` when the frame cannot be sent.
        """
        fresh = self._freshness(self.last_seq())
        frame = self.codec.encode(self.message, dict(signals), freshness=fresh, secoc=self.secoc, timestamp=time.time())
        try:
            self.bus.send(frame, timeout=1.0)
        except Exception as exc:  # CanOperationError while the broker is away, OSError on SocketCAN
            raise SendFailed(str(exc)) from None
        want = fresh % self.seq_mod
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            s = self._status(left)
            if not s or int(s[self.answer.seq]) != want:
                continue
            code = int(s[self.answer.result])
            if code != 0:  # 0: not processed yet
                return Answer(code, self.result_names.get(code, f"code {code}"))
        return None


__all__ = ["Answer", "CommandChannel", "SendFailed", "answer_filters", "check_ranges"]
