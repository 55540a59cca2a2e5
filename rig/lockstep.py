"""The lockstep harness: the rig's nodes wired in one process, in simulated time.

The same node objects and the same runtime behaviour (:class:`rig.runtime.NodeShell`: schedule,
windows, buffers, bus guardian, time masters, membership, node faults) run against simulated
buses instead of sockets:

- every frame is encoded and decoded through the DBC (scaling, quantisation, clamping, E2E
  counter and CRC, SecOC with an in-memory key), exactly as in the multi-process rig;
- a bus carries one frame at a time for its length on the wire (the frame's own stuff bits at
  the bus bit rate, :mod:`rig.bus.bits`), frames waiting at the same moment are arbitrated by
  identifier, and every frame is delivered with one timestamp, the end of its transmission, as
  the embedded bus does; ``bit_timing = false`` delivers at once;
- it is deterministic for a given seed: the simulated clock, the event order (time, priority,
  sequence) and the key depend on nothing else. ``jitter_us`` adds seeded wake-up delays to the
  nodes' Tx triggers and steps, to exercise lost slots and lateness the same way every run.

Example
-------
>>> from rig.config import load_config                                # doctest: +SKIP
>>> ls = Lockstep(load_config("config/rig.toml"), seed=1)             # doctest: +SKIP
>>> ls.at(1.0, lambda: ls.send("MON_CMD", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": 1.85}))  # doctest: +SKIP
>>> with ls.record("run.blf"):                                         # doctest: +SKIP
...     ls.run_until(10.0)

A node may define ``reseed(seed: int)``; the harness calls it with a seed derived from its own,
so that noise in the node (a plant's sensor noise) repeats too.
"""

from __future__ import annotations

import contextlib
import hashlib
import heapq
import random
from pathlib import Path
from typing import Any
from collections.abc import Callable, Iterable, Iterator, Mapping

import can

from rig.bus import bits
from rig.bus.arbiter import Arbiter, Pending
from rig.dbc import Codec, Encoder
from rig.errors import UsageError
from rig.node import Node, build_node
from rig.recorder.mf4support import mf4_ready
from rig.runtime import NodeShell
from rig.schedule import Schedule, build_schedule
from rig.secoc import SecOC

Recorder = Callable[[str, float, can.Message], None]

# event kinds (also the priority at equal times: callbacks first, frame ends, shells, kicks last)
_AT, _BUSEND, _SHELL, _KICK = 0, 1, 2, 3
_INF = float("inf")


class SimBus:
    """One simulated CAN bus: arbitration by identifier, one frame at a time (:mod:`rig.bus.arbiter`).

    Every frame waiting competes when the bus becomes free (``pending``, frames whose ``meta``
    is their sender shell, None for an injected frame).

    Parameters
    ----------
    name : str
    bitrate, data_bitrate : float
    bit_timing : bool
        False: a frame takes no time (delivered when it is sent).
    """

    def __init__(self, name: str, bitrate: float, data_bitrate: float = 2_000_000.0, bit_timing: bool = True):
        self.name = name
        self.bitrate = float(bitrate)
        self.data_bitrate = float(data_bitrate)
        self.bit_timing = bit_timing
        #: (shell, accepted (id, ext) set or None for all)
        self.members: list[tuple[NodeShell, frozenset | None, bool]] = []
        self.pending: list[Pending] = []
        self.arbiter = Arbiter()
        self.kick_pending = False
        self.frames = 0
        self.busy_s = 0.0
        #: (id, extended) -> the members that take such a frame, in member order (built as frames
        #: come; emptied when the members change)
        self.routes: dict[tuple[int, bool], tuple[tuple[NodeShell, bool], ...]] = {}

    def route(self, key: tuple[int, bool]) -> tuple[tuple[NodeShell, bool], ...]:
        """The members (shell, echo) whose acceptance filter takes frames of ``key``."""
        r = self.routes.get(key)
        if r is None:
            r = self.routes[key] = tuple((sh, echo) for sh, accept, echo in self.members
                                         if accept is None or key in accept)
        return r

    def set_members(self, members: list[tuple[NodeShell, frozenset | None, bool]]) -> None:
        """Change who is on the bus (a node killed or restarted)."""
        self.members = members
        self.routes.clear()

    @property
    def busy(self) -> bool:
        """Is a frame on the bus?"""
        return self.arbiter.busy

    def duration(self, msg: can.Message) -> float:
        if not self.bit_timing:
            return 0.0
        return bits.frame_time_s(msg, self.bitrate, self.data_bitrate)


class Lockstep:
    """Run the rig's nodes in one process in simulated time.

    Parameters
    ----------
    cfg : RigConfig
    nodes : iterable of str or mapping name -> Node, optional
        Which nodes to run (default: all of ``cfg.nodes``); a mapping gives ready-made node
        objects (their ``name`` is set to the key).
    seed : int
        Seed of the key, the jitter and the nodes' ``reseed``.
    t0 : float
        Simulated start time in seconds.
    jitter_us : float
        Mean of an exponential wake-up delay added to every shell wake-up (0: none).
    recorder : callable(bus, t, msg), optional
        Receives every frame delivered on any bus.
    """

    def __init__(self, cfg: Any, nodes: Iterable[str] | Mapping[str, Node] | None = None, seed: int = 0, *,
                 t0: float = 0.0, jitter_us: float = 0.0, recorder: Recorder | None = None):
        self.cfg = cfg
        self.seed = int(seed)
        self.sched: Schedule | None = build_schedule(cfg)
        self.t = float(t0)
        self._rng = random.Random(self.seed)
        self.key = hashlib.sha256(f"vce-hil-rig lockstep key {self.seed}".encode()).digest()
        self.jitter_s = float(jitter_us) * 1e-6
        self._last_fresh = 0
        self._recorders: list[Recorder] = [recorder] if recorder else []
        if nodes is None:
            names = list(cfg.nodes)
            objs: dict[str, Node] = {}
        elif isinstance(nodes, Mapping):
            names = list(nodes)
            objs = dict(nodes)
        else:
            names = list(nodes)
            objs = {}
        for n in names:
            if n not in cfg.nodes:
                raise UsageError(f"node {n!r}: not in [nodes] (expected one of {', '.join(sorted(cfg.nodes))})")
        self.nodes: dict[str, Node] = {}
        self.shells: dict[str, NodeShell] = {}
        for i, n in enumerate(names):
            node = objs.get(n) or build_node(cfg, n)
            node.name = n
            reseed = getattr(node, "reseed", None)
            if callable(reseed):
                reseed(self.seed * 1000 + i)
            self.nodes[n] = node
            self.shells[n] = NodeShell(node, cfg, schedule=self.sched, key=self.key, freshness=self._freshness,
                                       t0=self.t, echo={b: True for b in cfg.nodes[n].buses}, realtime=False)
        self.buses: dict[str, SimBus] = {}
        for b, bc in cfg.bus.items():
            sb = SimBus(b, bc.bitrate, bc.data_bitrate, bc.bit_timing)
            for sh in self.shells.values():
                if b in sh.bus:
                    sb.members.append((sh, frozenset(sh.bus[b].accept), True))
            self.buses[b] = sb
        self._codecs: dict[str, Codec] = {}
        self._encoders: dict[tuple[str, str], Encoder] = {}
        self._counters: dict[tuple[str, str], int] = {}
        self._secoc = SecOC(self.key)
        #: Shells of killed nodes (their last metrics stay readable).
        self.dead: dict[str, NodeShell] = {}
        self._heap: list[tuple[float, int, int, Any]] = []
        self._seq = 0
        self._due: dict[str, float] = {}
        for sh in self.shells.values():
            self._resched(sh)

    # ----------------------------------------------------------------- clock and freshness
    def _freshness(self, now: float) -> int:
        v = max(int(now * 1000), self._last_fresh + 1)
        self._last_fresh = v
        return v

    def _push(self, t: float, kind: int, obj: Any) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (t, kind, self._seq, obj))

    def _resched(self, sh: NodeShell, t: float | None = None) -> None:
        """Plan the shell's next wake-up at ``t`` (None: ask it, :meth:`NodeShell.next_event`)."""
        if t is None:
            t = sh.next_event(self.t)[0]
        if t == _INF:
            self._due[sh.name] = t
            return
        if self._due.get(sh.name) == t:
            return
        self._due[sh.name] = t
        wake = t
        if self.jitter_s:
            wake += self._rng.expovariate(1.0 / self.jitter_s)
        self._push(max(wake, self.t), _SHELL, (sh, t))

    # ----------------------------------------------------------------- bus
    def _queue(self, bus: str, msg: can.Message, sender: NodeShell | None) -> None:
        sb = self.buses.get(bus)
        if sb is None:
            raise UsageError(f"bus {bus!r}: not in [bus] (expected one of {', '.join(self.buses)})")
        key = bits.arbitration_key(msg.arbitration_id, bool(msg.is_extended_id), bool(msg.is_remote_frame))
        self._seq += 1
        dur = bits.frame_time_s(msg, sb.bitrate, sb.data_bitrate) if sb.bit_timing else 0.0
        sb.pending.append(Pending(self.t, key, self._seq, dur, msg, sender))
        if sb.arbiter.current is None and not sb.kick_pending:
            sb.kick_pending = True
            self._push(self.t, _KICK, sb)

    def _kick(self, sb: SimBus) -> None:
        sb.kick_pending = False
        arb = sb.arbiter
        if arb.current is not None or not sb.pending:
            return
        p = sb.pending.pop(arb.start(sb.pending))
        sb.busy_s += p.dur_s
        end = arb.current.end_s
        heap = self._heap
        if end == self.t and (not heap or (heap[0][0], heap[0][1]) > (end, _BUSEND)):
            # a frame that takes no time, and its end would be the very next event: deliver it now
            # (the same order as through the queue, without the round trip)
            self._deliver(sb)
        else:
            self._push(end, _BUSEND, sb)

    def _deliver(self, sb: SimBus) -> None:
        done = sb.arbiter.finish(self.t)
        msg, sender = done.pending.frame, done.pending.meta
        sb.frames += 1
        t = self.t
        name = sb.name
        # the frame object is the sender's own (nobody else holds it): it becomes the received frame
        msg.timestamp = t
        msg.channel = name
        msg.is_rx = True
        for rec in self._recorders:
            rec(name, t, msg)
        for sh, echo in sb.route((msg.arbitration_id, bool(msg.is_extended_id))):
            if sh is sender and not echo:
                continue
            sh.on_frame(name, msg)
            if sh.timing_changed:
                sh.timing_changed = False
                self._resched(sh)
        if sb.pending:
            # the bus is free again: the frames waiting now arbitrate
            self._kick(sb)

    # ----------------------------------------------------------------- running
    def run_until(self, t_s: float) -> None:
        """Advance simulated time to ``t_s`` seconds, processing every event up to it."""
        heap = self._heap
        pop = heapq.heappop
        due_of = self._due
        shells = self.shells
        while heap and heap[0][0] <= t_s:
            t, kind, _, obj = pop(heap)
            if t > self.t:
                self.t = t
            if kind == _SHELL:
                sh, due = obj
                name = sh.name
                if due_of.get(name) != due or shells.get(name) is not sh:
                    continue  # superseded by a later plan
                due_of[name] = None  # type: ignore[assignment]
                for o in sh.run(self.t):
                    sh.record_send(o, self.t)
                    self._queue(o.bus, o.msg, sh)
                self._resched(sh, sh.next_t)  # (what run found next: nothing came in since)
            elif kind == _BUSEND:
                self._deliver(obj)
            elif kind == _KICK:
                self._kick(obj)
            else:
                obj()
        if t_s > self.t:
            self.t = t_s

    def at(self, t_s: float, callback: Callable[[], Any]) -> None:
        """Call ``callback()`` at simulated time ``t_s`` (before the nodes act at that instant)."""
        self._push(float(t_s), _AT, callback)

    # ----------------------------------------------------------------- commands
    def inject(self, bus: str, msg: can.Message) -> None:
        """Put a raw frame on ``bus`` now (it is arbitrated like any other)."""
        self._queue(bus, msg, None)

    def codec(self, bus: str) -> Codec:
        c = self._codecs.get(bus)
        if c is None:
            if bus not in self.cfg.bus:
                raise UsageError(f"bus {bus!r}: not in [bus] (expected one of {', '.join(self.cfg.bus)})")
            c = self._codecs[bus] = Codec(self.cfg.bus[bus].dbc_path, bus)
        return c

    def send(self, name: str, signals: Mapping[str, float], bus: str | None = None) -> can.Message:
        """Encode ``name`` through the DBC (COUNTER, CRC, and FRESHNESS/MAC with the in-memory key)
        and put it on the bus now. ``bus``: needed when the message exists on several buses."""
        if bus is None:
            found = [b for b in self.cfg.bus if self.codec(b).has(name)]
            if len(found) != 1:
                raise UsageError(f"message {name!r}: on {'no bus' if not found else 'buses ' + ', '.join(found)}; "
                                 f"give bus=")
            bus = found[0]
        k = (bus, name)
        enc = self._encoders.get(k)
        if enc is None:
            enc = self._encoders[k] = Encoder(self.codec(bus), name, signals)
        kw: dict[str, Any] = {"timestamp": self.t}
        if enc.has_counter:
            kw["counter"] = self._counters.get(k, 0)
            self._counters[k] = (kw["counter"] + 1) % enc.counter_mod
        if enc.has_mac:
            kw["secoc"] = self._secoc
            kw["freshness"] = self._freshness(self.t)
        msg = enc.encode(signals, **kw)
        self.inject(bus, msg)
        return msg

    def fault(self, node: str, name: str, *, value: float | None = None, value2: float | None = None,
              duration_s: float = 0.0) -> None:
        """Insert a runtime node fault (silence, babble, slot_slip) in ``node`` now, as a TEST_CMD would."""
        self.shells[node].insert_fault(name, now=self.t, value=value, value2=value2, duration_s=duration_s)
        self._resched(self.shells[node])

    def kill(self, node: str) -> None:
        """Remove ``node`` from its buses now, as a SIGKILL of its process would (frames it has
        queued but not started are lost with it)."""
        sh = self.shells.pop(node, None)
        if sh is None:
            raise UsageError(f"node {node!r}: not running in this lockstep (running: {', '.join(self.shells)})")
        self._due[node] = None  # type: ignore[assignment]
        for sb in self.buses.values():
            sb.set_members([m for m in sb.members if m[0] is not sh])
            sb.pending = [p for p in sb.pending if p.meta is not sh]
        self.dead[node] = sh

    def restart(self, node: str, node_obj: Node | None = None) -> NodeShell:
        """Start ``node`` again now: a new node object (from the configuration, or ``node_obj``)
        in a new runtime shell, as the supervisor restarts a process."""
        if node in self.shells:
            raise UsageError(f"node {node!r}: already running")
        obj = node_obj or build_node(self.cfg, node)
        obj.name = node
        reseed = getattr(obj, "reseed", None)
        if callable(reseed):
            reseed(self.seed * 1000 + 500 + len(self.dead))
        sh = NodeShell(obj, self.cfg, schedule=self.sched, key=self.key, freshness=self._freshness, t0=self.t,
                       echo={b: True for b in self.cfg.nodes[node].buses}, realtime=False)
        self.nodes[node] = obj
        self.shells[node] = sh
        self.dead.pop(node, None)
        for b, sb in self.buses.items():
            if b in sh.bus:
                sb.set_members(sb.members + [(sh, frozenset(sh.bus[b].accept), True)])
        self._resched(sh)
        return sh

    # ----------------------------------------------------------------- observation
    def add_recorder(self, recorder: Recorder) -> None:
        """Receive every delivered frame as ``recorder(bus, t, msg)``."""
        self._recorders.append(recorder)

    def remove_recorder(self, recorder: Recorder) -> None:
        self._recorders.remove(recorder)

    @contextlib.contextmanager
    def record(self, path: str | Path) -> Iterator[can.io.generic.MessageWriter]:
        """Record every frame to ``path`` with a python-can writer (the suffix picks the format:
        ``.log`` candump -L, ``.asc``, ``.blf``, ``.csv``...); ``msg.channel`` is the bus name."""
        mf4_ready(path)
        writer = can.Logger(str(path))

        def rec(bus: str, t: float, msg: can.Message) -> None:
            writer.on_message_received(msg)

        self.add_recorder(rec)
        try:
            yield writer
        finally:
            self.remove_recorder(rec)
            writer.stop()

    def metrics(self, node: str) -> dict[str, Any]:
        """The node's runtime metrics (the same keys as the metrics file of the real rig)."""
        sh = self.shells.get(node) or self.dead.get(node)
        if sh is None:
            raise UsageError(f"node {node!r}: not in this lockstep (nodes: {', '.join(self.shells)})")
        return sh.snapshot(self.t)

    def bus_load(self, bus: str) -> float:
        """Fraction of the elapsed simulated time ``bus`` was busy."""
        sb = self.buses[bus]
        return sb.busy_s / self.t if self.t > 0 else 0.0


__all__ = ["Lockstep", "Recorder", "SimBus"]
