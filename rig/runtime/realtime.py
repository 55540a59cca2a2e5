"""The real-time runner: drives a :class:`~rig.runtime.shell.NodeShell` on the machine clock.

It sleeps on absolute deadlines (``time.time()``, the clock of the embedded bus's timestamps),
wakes on REF, spins the last ``spin_us`` before a Tx trigger, sends, and writes the metrics
file. What it does to keep a Python process on time (measured by :mod:`rig.schedule_bench`): a
timer slack of 1 ns; the frames of a trigger encoded before the final spin; under SCHED_FIFO (the supervisor's ``[nodes.*].rt_priority``), the
slot priority (``[supervisor].slot_rt_priority``, see :mod:`rig.cpuplan`) for a sleep that
ends within 1.5 ms of a Tx trigger and until it is served, so that the node does not queue
behind the other nodes' steps and the harness; under SCHED_FIFO, a CPU idle-latency request (``[supervisor].cpu_latency_us``, Linux
PM QoS) so that a timer does not wait for a halted vCPU to be run again by its host; a wake-up
per frame only when a REF may come (other frames carry their timestamps and are read at the
next wake-up); the metrics file and the log written by a helper process (a disk write, or a
thread holding the GIL while descheduled, can stall for milliseconds); a metrics write and the
garbage collector only in gaps clear of the next trigger and the expected REF.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import select
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any
from collections.abc import Callable

import can

from rig.cpuplan import BOOST_AHEAD_S, slot_priority
from rig.errors import RigError
from rig.runtime.pulse import PERIOD_S as PULSE_PERIOD_S, Pulse
from rig.metrics import WriterProcess, dumps, write_json_atomic, write_text_atomic
from rig.runtime.frames import Out
from rig.runtime.metrics import Limiter
from rig.runtime.shell import NodeShell

log = logging.getLogger("rig.runtime")

_INF = math.inf
#: a scheduled node reads the cycle's REF this long before its first Tx trigger's spin
REF_READ_AHEAD_S = 300e-6
#: before a Tx trigger, a sleep shorter than this is spun through
MIN_SLEEP_S = 300e-6
#: How long a send may wait while the bus holds senders back, by kind of frame.
_SEND_TIMEOUT_S = {"babble": 0.0, "slot": 0.002, "ref": 0.002}


class _Reader(threading.Thread):
    """Reads a bus without a file descriptor into a deque and wakes the main loop."""

    def __init__(self, bus: can.BusABC, sink: deque, wake_fd: int):
        super().__init__(daemon=True, name="rx")
        self.bus, self.sink, self.wake_fd = bus, sink, wake_fd
        self.stop = False
        self.error: BaseException | None = None

    def run(self) -> None:
        while not self.stop:
            try:
                msg = self.bus.recv(0.05)
            except (can.CanError, OSError, ValueError) as exc:
                self.error = exc
                return
            if msg is not None:
                self.sink.append(msg)
                try:
                    os.write(self.wake_fd, b"\0")
                except OSError:
                    pass



def _moves_fd(bus: can.BusABC) -> bool:
    """A bus that reconnects by itself (it counts ``reconnects``, as :class:`rig.bus.rigbus.RigBus`
    does) may replace its descriptor: the runner asks its ``fileno()`` again before each wait."""
    return hasattr(bus, "reconnects") and callable(getattr(bus, "fileno", None))


class RealTimeRunner:
    """Drive a :class:`NodeShell` on the machine clock.

    Parameters
    ----------
    shell : NodeShell
    buses : dict of bus name -> can.BusABC
        Open buses (the scheduled one with receive_own_messages when possible).
    metrics_path : Path or None
        Where to write the metrics file (at ``metrics_hz``).
    opener : callable(bus name) -> can.BusABC, optional
        Reopens a bus after an error (counted in ``bus_reconnects``).
    spin_s : float
        Sleep until this long before a Tx trigger or REF, then spin.
    slot_priority : int
        Under SCHED_FIFO, the priority of the stretch before a Tx trigger (0: own + 6).
    clock : callable
        The clock of the bus timestamps (``time.time``).
    """

    def __init__(self, shell: NodeShell, buses: dict[str, can.BusABC], *, metrics_path: Path | None = None,
                 opener: Callable[[str], can.BusABC] | None = None, spin_s: float | None = None,
                 metrics_hz: float = 3.0, clock: Callable[[], float] = time.time,
                 writer: WriterProcess | None = None, slot_priority: int = 0):
        self.shell = shell
        self.buses = dict(buses)
        self.metrics_path = metrics_path
        self.opener = opener
        sched = shell.sched
        self.spin_s = spin_s if spin_s is not None else (sched.spin_s if sched is not None else 200e-6)
        self.metrics_period = 1.0 / metrics_hz
        self.clock = clock
        self.started = clock()
        self.stop = False
        self._limit = Limiter()
        self._pending: list[Out] = []
        #: offset of the node's first Tx trigger in a cycle (from the REF)
        self._first_trigger_s = min((w.offset_s for w in shell.my_windows), default=0.0)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        #: bus -> descriptor to select on (-1: ask the bus's fileno() at each wait)
        self._fds: dict[str, int] = {}
        self._readers: dict[str, _Reader] = {}
        self._queues: dict[str, deque] = {}
        self._down: dict[str, float] = {}
        self._last_metrics = -_INF
        #: the loop's own heartbeat for the supervisor (:mod:`rig.runtime.pulse`), once running
        self._pulse: Pulse | None = None
        self._metrics_cost = 2e-3
        self._running = False
        #: the last wait watched the scheduled bus's socket and it stayed silent: nothing to read
        self._quiet = False
        #: the helper process that writes the metrics file (and the log), when set
        self.writer: WriterProcess | None = writer
        self._gc_manual = False
        self._gc_full = self._gc_mid = clock()
        self._boosted = False
        #: something was sent on the scheduled bus in this turn (its local queue may have grown)
        self._sent_tt = False
        self._slot_priority = slot_priority
        self.read_priority()
        for b in self.buses:
            self._attach(b)

    def read_priority(self) -> None:
        """Take the process's SCHED_FIFO priority (if any) as the base of the Tx-trigger boost."""
        self._rt_base = 0
        try:
            if os.sched_getscheduler(0) == os.SCHED_FIFO:
                self._rt_base = os.sched_getparam(0).sched_priority
        except (OSError, AttributeError):
            pass
        #: priority for the stretch before a Tx trigger: above the steps of every node and the
        #: brokers that share its CPUs ([supervisor].slot_rt_priority; 0: own priority + 6)
        self._rt_boost = slot_priority(self._slot_priority, self._rt_base)

    @property
    def rt_priority(self) -> int:
        """The process's SCHED_FIFO priority as last read (0: normal scheduling)."""
        return self._rt_base

    # ----------------------------------------------------------------- buses
    def _attach(self, b: str) -> None:
        bus = self.buses[b]
        if _moves_fd(bus):
            # its socket (replaced on reconnection) is readable when the broker has sent
            # something, and every wake-up drains its local queue
            self._fds[b] = -1
            return
        try:
            fd = int(bus.fileno())
        except (NotImplementedError, AttributeError, ValueError, OSError, can.CanError):
            fd = -1
        if fd >= 0:
            self._fds[b] = fd
        else:
            q: deque = deque()
            self._queues[b] = q
            r = _Reader(bus, q, self._wake_w)
            self._readers[b] = r
            r.start()

    def _fd_now(self, b: str) -> int:
        """The descriptor to select on for bus ``b`` now (-1: none)."""
        fd = self._fds[b]
        if fd >= 0:
            return fd
        bus = self.buses.get(b)
        if bus is None:
            return -1
        try:
            return int(bus.fileno())
        except (NotImplementedError, ValueError, OSError, can.CanError):
            return -1

    def _detach(self, b: str) -> None:
        self._fds.pop(b, None)
        r = self._readers.pop(b, None)
        if r is not None:
            r.stop = True
            r.join(0.5)
        self._queues.pop(b, None)

    def _bus_failed(self, b: str, exc: BaseException) -> None:
        now = self.clock()
        log.warning("%s: bus %s failed: %s", self.shell.name, b, exc)
        self._detach(b)
        bus = self.buses.pop(b, None)
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # closing a broken bus may fail again: nothing left to do
                pass
        self._down[b] = now

    def _reconnect(self, now: float) -> None:
        if self.opener is None:
            return
        for b, since in list(self._down.items()):
            if now - since < 0.5:
                continue
            try:
                self.buses[b] = self.opener(b)
            except (RigError, can.CanError, OSError) as exc:
                self._down[b] = now
                log.debug("%s: reopen %s failed: %s", self.shell.name, b, exc)
                continue
            del self._down[b]
            self.shell.metrics.count("bus_reconnects")
            self._attach(b)
            log.info("%s: bus %s reconnected", self.shell.name, b)

    def _drain(self, b: str) -> None:
        shell = self.shell
        q = self._queues.get(b)
        if q is not None:
            while q:
                shell.on_frame(b, q.popleft())
            r = self._readers.get(b)
            if r is not None and r.error is not None:
                self._bus_failed(b, r.error)
            return
        bus = self.buses.get(b)
        if bus is None:
            return
        try:
            pending = getattr(bus, "recv_pending", None)
            if pending is not None:
                for msg in pending():
                    shell.on_frame(b, msg)
                return
            for _ in range(10_000):
                msg = bus.recv(0.0)
                if msg is None:
                    break
                shell.on_frame(b, msg)
        except (can.CanError, OSError, ValueError) as exc:
            self._bus_failed(b, exc)

    def _drain_all(self) -> None:
        for b in list(self.buses):
            self._drain(b)

    def _send(self, outs: list[Out]) -> None:
        for out in outs:
            self._send_one(out)

    def _emit(self, out: Out) -> None:
        """The shell's frames as they are ready: slots, REF and events go out at once; a step's
        frames on the other buses (the plant's five sensor frames, say) and a babbler's burst
        are held until the end of the shell's run and then written together (:meth:`_flush`)."""
        if out.kind == "untimed" or out.kind == "babble":
            self._pending.append(out)
        else:
            self._send_one(out)

    def _flush(self) -> None:
        pend = self._pending
        if not pend:
            return
        self._pending = []
        groups: dict[str, list[Out]] = {}
        for out in pend:
            groups.setdefault(out.bus, []).append(out)
        for b, outs in groups.items():
            if len(outs) > 1 and not hasattr(self.buses.get(b), "send_batch"):
                for out in outs:
                    self._send_outs(b, [out])
            else:
                self._send_outs(b, outs)

    def _send_one(self, out: Out) -> None:
        self._send_outs(out.bus, [out])

    def _send_outs(self, b: str, outs: list[Out]) -> None:
        """Send ``outs`` (all on bus ``b``; several only where the bus has ``send_batch``) with
        one bus call, and account each of them."""
        shell = self.shell
        bus = self.buses.get(b)
        t = self.clock()
        if b == shell.tt_bus:
            self._sent_tt = True
        if bus is None:
            for out in outs:
                shell.record_send(out, t, ok=False)
            return
        try:
            # a slot or REF that the bus holds back for long is of no use any more
            if len(outs) == 1:
                bus.send(outs[0].msg, timeout=_SEND_TIMEOUT_S.get(outs[0].kind, 0.005))
            else:
                bus.send_batch([o.msg for o in outs], timeout=_SEND_TIMEOUT_S.get(outs[0].kind, 0.005))
        except can.CanError as exc:  # disconnected, bus-off, held back: counted, not fatal
            for out in outs:
                shell.record_send(out, t, ok=False)
            if outs[0].kind != "babble":
                self._limit("send:" + b, t, "%s: send on %s failed: %s", shell.name, b, exc)
            return
        except (OSError, ValueError) as exc:
            for out in outs:
                shell.record_send(out, t, ok=False)
            self._bus_failed(b, exc)
            return
        for out in outs:
            shell.record_send(out, t)

    # ----------------------------------------------------------------- metrics
    def snapshot(self, now: float | None = None, budget: int | None = None) -> dict[str, Any]:
        """The metrics file's content."""
        now = self.clock() if now is None else now
        m = self.shell.snapshot(now, budget)
        m["pid"] = os.getpid()
        m["started"] = self.started
        m["bus_reconnects"] += sum(int(getattr(b, "reconnects", 0) or 0) for b in self.buses.values())
        return m

    def write_metrics(self, now: float) -> None:
        self._last_metrics = now
        if self.metrics_path is None:
            return
        t0 = time.perf_counter()
        try:
            self._write_metrics(now)
        finally:
            cost = time.perf_counter() - t0
            self._metrics_cost = max(cost, 0.8 * self._metrics_cost)
            self.shell.metrics.metrics_write.add(now, cost)

    def _write_metrics(self, now: float) -> None:
        # two timing windows per write: each is at most ~3 writes (1 s) old, a write stays short;
        # the file itself is written by a thread (a slow disk must not hold up the schedule)
        m = self.snapshot(now, budget=2 if self._running else None)
        try:
            text = dumps(m)
        except (ValueError, TypeError) as exc:
            self._limit("metrics", now, "%s: cannot write metrics: %s", self.shell.name, exc)
            return
        if self._running and self.writer is not None:
            if not self.writer.write_file(self.metrics_path, text):
                self.shell.metrics.count("metrics_dropped")
        else:
            try:
                write_text_atomic(self.metrics_path, text)
            except OSError as exc:
                self._limit("metrics", now, "%s: cannot write metrics: %s", self.shell.name, exc)

    def _metrics_in_gap(self, now: float) -> bool:
        """Write the metrics (percentiles, JSON, rename) if that cannot delay a Tx trigger:
        before the next one by more than its own cost (measured) and a margin. True: written."""
        gap = self.shell.busy_next(now) - now
        if gap > 1.5 * self._metrics_cost + 0.5e-3 or now - self._last_metrics > 1.0:
            self.write_metrics(now)
            if self._down:
                self._reconnect(now)
            return True
        return False

    # ----------------------------------------------------------------- loop
    def request_stop(self, *_: Any) -> None:
        """Stop at the next wake-up (safe from a signal handler)."""
        self.stop = True
        try:
            os.write(self._wake_w, b"\1")
        except OSError:
            pass

    def run(self, duration_s: float | None = None) -> None:
        """Run until :meth:`request_stop` (or for ``duration_s`` seconds)."""
        clock = self.clock
        end = clock() + duration_s if duration_s is not None else _INF
        if self.metrics_path is not None and self._pulse is None:
            try:
                self._pulse = Pulse(self.metrics_path.with_suffix(".pulse"))
            except OSError as exc:
                log.warning("%s: no pulse file (%s): the watchdog goes by the metrics file alone", self.shell.name, exc)
        self.shell.begin(clock())
        self.write_metrics(clock())
        self._running = True
        self._quiet = False
        while not self.stop and self._turn(end):
            pass
        self._running = False
        self.write_metrics(clock())

    def _turn(self, end: float) -> bool:
        """One turn of the loop: read, run what is due, then wait for the next event, or spin up
        to a Tx trigger or REF and serve it. False once ``end`` has come."""
        shell, clock, spin = self.shell, self.clock, self.spin_s
        now = t_top = clock()
        if now >= end:
            return False
        pulse = self._pulse
        if pulse is not None and now - pulse.last >= PULSE_PERIOD_S:
            pulse.beat(now)
        self._serve(now)
        now = clock()
        t_next, precise = shell.next_event(now)
        if now - self._last_metrics >= self.metrics_period and self._metrics_in_gap(now):
            return True
        wake = t_next - spin if precise else t_next
        t_metrics = self._last_metrics + self.metrics_period
        if t_metrics > now:  # (when already due, it waits for a gap after the coming trigger)
            wake = min(wake, t_metrics)
        wake = min(wake, end)
        timeout = wake - now
        shell.metrics.loop_busy.add(now, now - t_top)
        if timeout > 2e-3 and self._gc_manual:
            self._idle_gc(now, shell.busy_next(now) - now)
            timeout = wake - clock()
        if precise and not self._boosted and t_next - wake < BOOST_AHEAD_S:
            # sleep boosted when the wake-up is for a Tx trigger: it must not queue behind the
            # other nodes' steps and the brokers (asleep, the raised priority costs nothing)
            self._boost(True)
        if precise and 0 < timeout < MIN_SLEEP_S and wake == t_next - spin:
            # a sleep this short before a Tx trigger or REF costs a wake-up whose lateness
            # (50-200 us here, sometimes more) is most of it: spin through instead
            timeout = 0.0
        if timeout > 0:
            if precise and wake == t_next - spin:
                # this sleep ends at the spin before a Tx trigger or REF: encode its frames now,
                # so the wake-up goes straight to the spin and the send
                shell.prepare(t_next)
            self._wait(now, wake, timeout)
        elif precise:
            self._serve_precise(t_next)
        return True

    def _serve(self, now: float) -> None:
        """Read what is needed and run the shell for ``now``."""
        shell = self.shell
        tt = shell.tt_bus
        if tt is not None and tt in self.buses and not self._quiet:
            self._drain(tt)
        self._quiet = False
        # (boosted, this is the stretch before a Tx trigger: the step due now is the one whose
        # outputs the slot carries, and runs at the slot's priority too)
        if shell.step_due <= now + 1e-4 or now - self._last_metrics >= self.metrics_period:
            for b in list(self.buses):
                if b != tt:
                    self._drain(b)
        self._sent_tt = False
        shell.run(now, emit=self._emit)
        self._flush()
        if self._sent_tt and tt in self.buses:
            self._drain(tt)  # a send on it may have moved received frames into its local queue

    def _wait(self, now: float, wake: float, timeout: float) -> None:
        """Sleep until ``wake`` (``timeout`` from ``now``), woken early by a stop request and,
        while a REF is needed at once, by the scheduled bus.

        The scheduled bus is watched only before the node is synchronised, and once the REF is
        late for the node's first Tx trigger of the cycle. Otherwise the REF (with its bus
        timestamp) is read at the wake-up planned for that trigger, early enough to place it, so
        the nodes do not all wake together at the start of each cycle; other frames carry their
        timestamps too and are read at the next wake-up, so they need not cost one each."""
        shell, clock = self.shell, self.clock
        tt = shell.tt_bus
        fds = [self._wake_r]
        expect = shell.expected_ref_s()
        fd = -1
        watch = expect is None
        if not watch and not shell.is_master and tt is not None:
            if shell.my_windows:
                t_ref = expect + self._first_trigger_s - self.spin_s - REF_READ_AHEAD_S
                if now >= t_ref:
                    watch = True  # the REF is late for it: wake as soon as it comes
                elif wake > t_ref:
                    wake = t_ref
                    timeout = wake - now
                if wake >= t_ref and not self._boosted:
                    self._boost(True)  # (this wake-up places and serves the first Tx trigger)
            else:
                watch = wake >= expect - 1.5e-3
        if tt is not None and tt in self._fds and watch:
            fd = self._fd_now(tt)
            if fd >= 0:
                fds.append(fd)
        t_sel = clock()
        tmo = min(timeout, 0.25)
        try:
            r, _, _ = select.select(fds, [], [], tmo)
        except (OSError, ValueError) as exc:
            log.debug("select: %s", exc)
            r = [fd]
        if not r:  # woken by the timeout: how late
            t_ret = clock()
            shell.metrics.sleep_late.add(t_ret, t_ret - t_sel - tmo)
        # the socket was watched and had nothing; the bus's own queue was emptied after the
        # last send: the next drain would find nothing (a syscall saved per wake-up)
        self._quiet = fd >= 0 and fd not in r and self._fds.get(tt, 0) < 0
        if self._wake_r in r:
            try:
                while os.read(self._wake_r, 4096):
                    pass
            except BlockingIOError:
                pass
            except OSError:
                pass

    def _serve_precise(self, t_next: float) -> None:
        """Spin up to the Tx trigger or REF at ``t_next`` (its frames encoded first) and serve it."""
        shell, clock = self.shell, self.clock
        tt = shell.tt_bus
        if not self._boosted:
            self._boost(True)
        shell.prepare(t_next)
        t_spin = clock()
        shell.metrics.wake_error.add(t_spin, t_spin - (t_next - self.spin_s))
        if shell.marks.on:
            shell.marks.mark("wake", planned=t_next - self.spin_s, trigger=t_next)
        wait_s = shell.echo_wait_s(t_next) if tt is not None and tt in self.buses else 0.0
        if wait_s > 0 and shell.awaiting_own_ref:
            # the time master's REF is not back yet: its start on the bus moves this trigger
            # (TTCAN's master follows its own reference message too), so look for the echo while
            # spinning, and plan again when it has come. Until the trigger's Tx enable has passed:
            # the REF may still be waiting for the bus, and then the cycle has not begun. Without
            # it by then the slot is lost, not sent: sent, it could follow the late REF onto the
            # bus before its window.
            moved = False
            limit = t_next + wait_s
            threaded = tt in self._queues  # (read by a thread of its own: give it the GIL)
            while clock() < limit:
                if threaded:
                    time.sleep(0)
                self._drain(tt)
                if not shell.awaiting_own_ref:
                    moved = shell.next_event(clock())[0] != t_next
                    break
            if moved:
                return
            if shell.awaiting_own_ref:
                shell.drop_trigger(clock(), f"its own REF not on the bus {wait_s * 1e6:.0f} us after the Tx trigger")
                if self._boosted:
                    self._boost(False)
                return
        while clock() < t_next:
            pass
        if tt is not None and tt in self.buses and shell.sends_ref_at(t_next):
            # a last look before a REF of ours: a higher-priority master's REF that came during
            # the spin (a returning master's handover REF, planned only the free tail of the cycle
            # ahead of ours) makes this node yield instead of sending a second REF for the cycle
            if tt in self._queues:
                time.sleep(0)  # (its reader thread needs the GIL to pass the frame on)
            self._drain(tt)
        t_go = clock()
        shell.metrics.spin.add(t_go, t_go - t_spin)
        shell.run(t_go, emit=self._emit)
        self._flush()
        if self._boosted:
            self._boost(False)
        self._quiet = False  # a send may have moved received frames into the bus's own queue

    def _boost(self, on: bool) -> bool:
        """Under SCHED_FIFO, raise the priority for the last stretch before a Tx trigger (the other
        nodes' steps can wait that long; a slot cannot), and lower it again afterwards."""
        if self._rt_base <= 0:
            return False
        prio = self._rt_boost if on else self._rt_base
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError):
            self._rt_base = 0
            self._boosted = False
            return False
        self._boosted = on
        return True

    def manual_gc(self) -> None:
        """Take the garbage collector off automatic: it runs in the loop's idle time instead
        (young objects whenever 500 have piled up, a full pass every 10 s where the next Tx
        trigger is more than 6 ms away), so it never starts just before a trigger."""
        gc.disable()
        self._gc_manual = True

    def _idle_gc(self, now: float, precise_gap: float) -> None:
        t0 = time.perf_counter()
        if now - self._gc_full >= 10.0 and precise_gap > 6e-3:
            gc.collect()
            self._gc_full = self._gc_mid = now
        elif now - self._gc_mid >= 1.0 and precise_gap > 3e-3:
            gc.collect(1)
            self._gc_mid = now
        elif gc.get_count()[0] > 500:
            gc.collect(0)
        else:
            return
        self.shell.metrics.gc_time.add(now, time.perf_counter() - t0)

    def dump_samples(self, path: Path) -> None:
        """Write the raw samples of the timing windows (``t``, seconds) as JSON (benchmarks)."""
        write_json_atomic(path, self.shell.metrics.samples())

    def close(self) -> None:
        if self._pulse is not None:
            self._pulse.close()
            self._pulse = None
        for b in list(self._readers):
            self._detach(b)
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
