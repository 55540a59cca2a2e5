"""Held faults: supervisor and broker faults whose timing the injector keeps, in a thread.

A fault carried by TEST_CMD frames keeps its own time at its target. A supervisor or broker
fault with a duration or an intermittent timing (and ``error_frames``, which needs a sender at
its rate, and a whole-bus ``bus_off``, which must also catch clients that attach later) is
*held*: :class:`HeldFaults` runs a background thread that applies, removes and re-applies it on
time (the duty cycle is the request's: :meth:`rig.faults.FaultRequest.duty_on`), watches its
registry entry (cleared or taken over by another process) and ends it. A delayed injection is
held too, as a one-shot (:attr:`Held.once`).

The injector supplies what a held fault does at its start and at its end
(:class:`HeldHooks`): announce it, apply it, write its registry entry.

>>> from rig.faults.catalogue import FaultCatalogue, BUS_FAULTS, BUS_TARGETS
>>> from rig.faults.actions import Once
>>> req = FaultCatalogue(BUS_FAULTS, BUS_TARGETS).request("drop", "dcs", 5.0, on_ms=100, off_ms=300)
>>> h = Held("drop/dcs", req, 10.0, None, Once(lambda: ""), next_check=99.0)
>>> h.wanted(10.05), h.wanted(10.2), round(h.next_event(10.2), 6)
(True, False, 10.4)
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Protocol

from rig.errors import RigError
from rig.faults.actions import TICK_S, FaultAction
from rig.faults.catalogue import FaultRequest, FaultSpec, Target
from rig.faults.registry import Registry, fault_key

log = logging.getLogger("rig.faults")

#: A held fault checks its registry entry this often (cleared from another process?).
REGISTRY_CHECK_S = 0.25


@dataclass
class Held:
    """A supervisor or broker fault whose timing the injector keeps (or a delayed injection)."""

    key: str
    req: FaultRequest
    t_start: float  # time.monotonic()
    t_end: float | None
    action: FaultAction
    tick_s: float = TICK_S
    applied: bool = False
    started: bool = False
    done: bool = False
    announced: bool = False
    error: str = ""
    detail: str = ""
    next_tick: float = 0.0
    next_check: float = 0.0
    toggles: int = 0
    #: Why it ended: "time" (its duration), "cleared" (here), "elsewhere" (``rig fault clear`` in
    #: another process), "replaced" (injected again by another process), "error", "closed".
    ended: str = ""
    #: A delayed frame-carried injection: only ``apply`` at the start, then done.
    once: bool = False

    @property
    def ticks(self) -> bool:
        return self.action.tick_s > 0

    def wanted(self, now: float) -> bool:
        """In the "on" part of its duty cycle at ``now``."""
        return self.req.duty_on(now - self.t_start)

    def next_event(self, now: float) -> float:
        """When the thread has something to do for it next (``time.monotonic()``)."""
        if now < self.t_start:
            return self.t_start
        t = math.inf if self.t_end is None else self.t_end
        if not self.once:
            t = min(t, self.t_start + self.req.next_duty_edge(now - self.t_start))
        if self.ticks and self.applied:
            t = min(t, self.next_tick)
        return min(t, self.next_check)

    def state(self) -> HeldState:
        """What it is doing now, for a display."""
        return HeldState(self.t_start, self.applied, self.toggles, self.error, self.ended, self.action.frames_sent())

    def remove_quietly(self) -> None:
        """Remove it if applied, logging a refusal."""
        if self.applied:
            try:
                self.action.remove()
            except RigError as exc:
                log.warning("%s: not removed: %s", self.key, exc)
            self.applied = False


@dataclass(frozen=True)
class HeldState:
    """A held fault as ``rig fault inject`` shows it while it holds it in the foreground."""

    #: Its start (``time.monotonic()``).
    t_start: float
    #: Applied now (an intermittent fault in its off phase is not).
    on: bool
    #: How often it was switched on or off.
    toggles: int
    #: The error that ended it, or "".
    error: str
    #: Why it ended (:attr:`Held.ended`), or "" while it lasts.
    ended: str
    #: Error frames sent so far (None: not ``error_frames``).
    error_frames: int | None


class HeldHooks(Protocol):
    """What the injector does for a held fault at its start and after its end."""

    def begin(self, h: Held) -> str | None:
        """Apply it for the first time (with its announcement and registry entry); the
        announcement's bus or None."""

    def announce_clear(self, h: Held) -> str | None:
        """Announce that it ended; the announcement's bus or None."""


class HeldFaults:
    """The held faults of one injector and the thread that keeps their time.

    Parameters
    ----------
    registry : Registry
    hooks : HeldHooks
    errors : list of str
        Where the thread's errors are appended (the injector's ``errors``).
    """

    def __init__(self, registry: Registry, hooks: HeldHooks, errors: list[str]):
        self.registry = registry
        self.hooks = hooks
        self.errors = errors
        self._cond = threading.Condition()
        #: Held by whoever changes a held fault (the thread's steps, clear, clear_all): always
        #: taken before ``_cond``, never while holding it.
        self._job_lock = threading.RLock()
        self._held: dict[str, Held] = {}
        self._thread: threading.Thread | None = None
        self._stopping = False

    # ----------------------------------------------------------------- adding
    def add(self, h: Held) -> None:
        """Hand ``h`` to the thread (after :meth:`replace` of its key)."""
        with self._cond:
            self._held[h.key] = h
            self._ensure_thread()
            self._cond.notify_all()

    def replace(self, key: str) -> None:
        """End a held fault of the same key (a new injection replaces it), quietly."""
        with self._job_lock:
            with self._cond:
                old = self._held.pop(key, None)
            if old is None:
                return
            old.ended = old.ended or "replaced"
            old.done = True
            old.remove_quietly()

    # ----------------------------------------------------------------- ending
    def end(self, h: Held, *, announce: bool) -> str | None:
        """Remove a held fault for good: remove, registry, announce the clearance."""
        h.done = True
        if h.applied:
            h.action.remove()
            h.applied = False
        self.registry.pop(h.key)
        if announce and h.announced:
            return self.hooks.announce_clear(h)
        return None

    def cancel_pending(self, key: str) -> None:
        """Drop a delayed frame-carried injection not sent yet (its clear goes by frame)."""
        with self._job_lock:
            with self._cond:
                h = self._held.pop(key, None)
            if h is not None:
                h.ended = "cleared"
                h.done = True

    def cancel(self, key: str) -> Cancelled | None:
        """Clear a held fault here; None when this injector does not hold it."""
        with self._job_lock:
            with self._cond:
                h = self._held.pop(key, None)
            if h is None:
                return None
            was_pending = not h.started
            h.ended = "cleared"
            h.done = True
            if was_pending:
                self.registry.pop(key)
                return Cancelled(pending=True, bus=None)
            return Cancelled(pending=False, bus=self.end(h, announce=True))

    def cancel_all(self) -> None:
        """Remove every held fault (``clear --all``: the registry and the announcements are the
        caller's)."""
        with self._job_lock:
            with self._cond:
                held = list(self._held.values())
                self._held.clear()
            for h in held:
                h.ended = "cleared"
                h.done = True
                if h.applied:
                    try:
                        h.action.remove()
                    except RigError as exc:
                        self.errors.append(f"{h.key}: {exc}")
                    h.applied = False

    def close(self) -> None:
        """Stop the thread and end the faults still held (announcing their clearance)."""
        with self._cond:
            held = [h for h in self._held.values() if not h.done]
            self._held.clear()
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for h in held:
            h.ended = h.ended or "closed"
            if not h.started:
                continue
            try:
                self.end(h, announce=True)
            except RigError as exc:
                self.errors.append(f"{h.key}: {exc}")

    # ----------------------------------------------------------------- asking
    def holding(self, spec: FaultSpec | None = None, target: Target | None = None) -> list[Held]:
        """The faults held now (optionally one)."""
        with self._cond:
            hs = [h for h in self._held.values() if not h.done]
        if spec is not None and target is not None:
            hs = [h for h in hs if h.key == fault_key(spec, target)]
        return hs

    def detail(self, key: str) -> str | None:
        """What applying the held fault ``key`` did, or None when it is not held."""
        h = self._held.get(key)
        return h.detail if h is not None else None

    def wait(self, key: str, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a held fault to end; True when it has."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                h = self._held.get(key)
                if h is None or h.done:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)

    # ----------------------------------------------------------------- the thread
    def _ensure_thread(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._stopping = False
            self._thread = threading.Thread(target=self._run, name="rig-fault-injector", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cond:
                if self._stopping:
                    return
                now = time.monotonic()
                jobs = [h for h in self._held.values() if not h.done]
                nxt = min((h.next_event(now) for h in jobs), default=now + 1.0)
                if nxt > now:
                    self._cond.wait(min(nxt - now, 1.0))
                    continue
            for h in jobs:
                try:
                    with self._job_lock:
                        self._step(h, time.monotonic())
                except Exception as exc:  # a refused request must not end the thread
                    self._failed(h, exc)
            with self._cond:
                for k in [k for k, h in self._held.items() if h.done]:
                    del self._held[k]
                self._cond.notify_all()

    def _failed(self, h: Held, exc: Exception) -> None:
        msg = f"{h.key}: {exc}"
        h.error = msg
        h.ended = h.ended or "error"
        self.errors.append(msg)
        log.warning("%s", msg)
        if not isinstance(exc, RigError) or h.once:
            h.done = True
        if h.done and h.applied:
            with self._job_lock:
                try:
                    h.action.remove()
                except Exception:  # best effort: report the first error only
                    pass
                h.applied = False

    def _step(self, h: Held, now: float) -> None:
        if h.done or now < h.t_start:
            return
        if h.once:
            h.done = True
            h.detail = h.action.apply()
            return
        if not h.started:
            self.hooks.begin(h)
            return
        if now >= h.next_check:
            h.next_check = now + REGISTRY_CHECK_S
            if self._taken_elsewhere(h):
                return
        if h.t_end is not None and now >= h.t_end:
            h.ended = "time"
            self.end(h, announce=True)
            return
        self._duty(h, now)

    def _taken_elsewhere(self, h: Held) -> bool:
        """Whether another process cleared it or holds it now (then ``h`` is done)."""
        e = self.registry.read().get(h.key)
        if e is None:
            # cleared by another process (it announced the clearance)
            if h.applied:
                h.action.remove()
                h.applied = False
            h.ended = "elsewhere"
            h.done = True
            return True
        if e.get("pid") != os.getpid():
            # injected again by another process, which holds it now
            h.applied = False
            h.ended = "replaced"
            h.done = True
            return True
        return False

    def _duty(self, h: Held, now: float) -> None:
        want = h.wanted(now)
        if want and not h.applied:
            h.action.apply()
            h.applied = True
            h.toggles += 1
            h.next_tick = now + h.tick_s
        elif not want and h.applied:
            h.action.remove()
            h.applied = False
            h.toggles += 1
        if h.applied and h.ticks and now >= h.next_tick:
            h.next_tick = now + h.tick_s
            h.action.tick(now)


@dataclass(frozen=True)
class Cancelled:
    """A held fault cleared here: ``pending`` (it had not started: nothing was applied), and the
    bus of the clearance's announcement."""

    pending: bool
    bus: str | None


__all__ = ["Cancelled", "Held", "HeldFaults", "HeldHooks", "HeldState", "REGISTRY_CHECK_S"]
