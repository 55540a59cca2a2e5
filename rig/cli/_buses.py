"""Shared by ``rig dump``, ``send``, ``cmd``, ``record`` and ``replay``: naming and opening buses.

A name on the command line is, in order:

- ``RIG/BUS``: bus BUS of the rig called RIG (the rig's configuration is the same file);
- a bus of the configuration (``dcs``, ``harness``), opened for the rig ``--name`` /
  ``$RIG_NAME`` through :func:`rig.bus.open_bus`;
- a SocketCAN interface that exists on this machine (``vcan0``, ``can0``), opened directly.

Anything else is refused with one line naming the configured buses (and a "did you mean").
"""

from __future__ import annotations

import difflib
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

# The signal handling of long-running commands (rig.signals; the scenario driver uses it too).
from rig.signals import Signals  # noqa: F401
from typing import Any
from collections.abc import Callable

import can

from rig.errors import BusError, RigError, UsageError


def add_rig_args(p) -> None:
    """``--config FILE`` and ``--name RIG``."""
    p.add_argument("--config", metavar="FILE", help="rig configuration (default: $RIG_CONFIG or config/rig.toml)")
    p.add_argument("--name", metavar="RIG", help="which rig (default: $RIG_NAME or 'default')")


def command(prefix: str):
    """Decorate a handler so that its UsageErrors read ``PREFIX: ...`` (one line, exit 2)."""
    import functools

    def wrap(fn):
        @functools.wraps(fn)
        def run(args):
            try:
                return fn(args)
            except UsageError as exc:
                text = str(exc)
                if text.startswith(prefix + ":") or text.startswith(prefix + " "):  # already names it
                    raise
                raise UsageError(f"{prefix}: {text}") from None
        return run
    return wrap


def load(args):
    """The configuration and the rig name of a command (config errors are one line, exit 2)."""
    from rig.config import load_config
    from rig.paths import rig_name

    cfg = load_config(getattr(args, "config", None))
    name = rig_name(getattr(args, "name", None) or os.environ.get("RIG_NAME") or cfg.rig.name)
    return cfg, name


def socketcan_exists(iface: str) -> bool:
    """Is there a network interface of that name (a SocketCAN device)?"""
    from rig.bus import interface_exists

    return interface_exists(iface)


@dataclass
class Target:
    """One bus to open: the name shown, and how to reach it."""

    shown: str
    kind: str  # "rig" | "socketcan"
    bus: str  # bus name in the config, or the interface
    rig: str
    config: Any = None  # BusConfig for "rig"
    dbc_path: Path | None = None

    def describe(self) -> str:
        return f"bus {self.bus} of rig {self.rig}" if self.kind == "rig" else f"SocketCAN interface {self.bus}"


def resolve(name: str, cfg, rig: str, *, what: str = "bus") -> Target:
    """The :class:`Target` for a command-line name; UsageError for an unknown one."""
    from rig.paths import rig_name

    if "/" in name:
        other, _, bus = name.partition("/")
        rig = rig_name(other)
        name_bus = bus
    else:
        name_bus = name
    if name_bus in cfg.bus:
        b = cfg.bus[name_bus]
        return Target(name, "rig", name_bus, rig, b, b.dbc_path)
    if "/" not in name and socketcan_exists(name):
        dbc = next((b.dbc_path for b in cfg.bus.values() if b.interface == name), None)
        return Target(name, "socketcan", name, rig, None, dbc)
    buses = list(cfg.bus)
    close = difflib.get_close_matches(name_bus, buses, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise UsageError(f"no {what} or CAN interface named {name!r}; configured buses: {', '.join(buses)}{hint}")


def backend_of(t: Target) -> str:
    """The backend a target will use (``auto`` resolved)."""
    if t.kind != "rig":
        return "socketcan"
    backend = t.config.backend
    if backend == "auto":
        from rig.bus import interface_exists

        backend = "socketcan" if interface_exists(t.config.interface) else "rigbus"
    return backend


def check_up(t: Target, run_root: str = "", *, hint: str = "") -> None:
    """Refuse an embedded bus of a rig that is not up (no supervisor and no broker).

    The first client of an embedded bus would start its broker, and a command would then watch
    or feed a bus nobody else is on; a typo in ``--name`` would look like a silent rig.
    """
    if backend_of(t) != "rigbus":
        return
    from rig import paths
    from rig.bus import rigbus_control
    from rig.supervisor import supervisor_pid

    run_dir = paths.run_dir(t.rig, run_root, create=False)
    if supervisor_pid(run_dir) is not None:
        return
    try:
        rigbus_control(t.rig, t.bus, {"op": "stats"}, run_root=run_root, timeout=2.0)
        return
    except BusError:
        pass
    raise UsageError(f'rig "{t.rig}" is not up: no supervisor and no broker for bus {t.bus} in {run_dir} '
                     f'(start it with "rig up"{hint})')


def open_target(t: Target, *, can_filters: list[dict] | None = None, receive_own_messages: bool = False) -> can.BusABC:
    """Open one target; any failure is a one-line BusError naming it."""
    try:
        if t.kind == "socketcan":
            return can.Bus(interface="socketcan", channel=t.bus, can_filters=can_filters,
                           receive_own_messages=receive_own_messages, fd=True)
        from rig.bus import open_bus

        return open_bus(t.bus, t.config, rig=t.rig, receive_own_messages=receive_own_messages,
                        can_filters=can_filters)
    except RigError:
        raise
    except Exception as exc:  # python-can raises CanError, OSError, ValueError... per backend
        raise BusError(f"cannot open {t.describe()}: {exc}") from None


def close_all(buses) -> None:
    """Shut buses down, never raising (used in ``finally``)."""
    for b in buses:
        try:
            b.shutdown()
        except Exception:  # a bus that is already gone
            pass


class Pump:
    """One thread per bus moving received frames into a callback ``fn(name, msg)``.

    Receive errors (a broker restart) are counted per bus and retried, never raised; the count is
    in :attr:`errors`. Each bus has one reader, its thread, from start to :meth:`stop`'s drain, so
    that ``fn`` sees every bus's frames in the order the bus delivered them.
    """

    def __init__(self, buses: list[tuple[str, can.BusABC]], fn: Callable[[str, can.Message], None]):
        self.buses = buses
        self.fn = fn
        self.stop_event = threading.Event()
        self.errors: dict[str, int] = {n: 0 for n, _ in buses}
        #: frames each bus's thread handed on in :meth:`stop`'s drain
        self.drained: dict[str, int] = {n: 0 for n, _ in buses}
        self._drain_until: float | None = None
        self.threads = [threading.Thread(target=self._run, args=(n, b), daemon=True, name=f"rx-{n}") for n, b in buses]

    def start(self) -> Pump:
        for t in self.threads:
            t.start()
        return self

    def _run(self, name: str, bus: can.BusABC) -> None:
        while not self.stop_event.is_set():
            try:
                msg = bus.recv(0.1)
            except Exception:  # the bus reconnects on its own; wait and retry
                self.errors[name] += 1
                if self.stop_event.wait(0.05):
                    break
                continue
            if msg is not None:
                self.fn(name, msg)
        until = self._drain_until
        while until is not None and time.monotonic() < until:
            try:
                msg = bus.recv(0.0)
            except Exception:  # disconnected: nothing more to drain from it
                break
            if msg is None:
                break
            self.fn(name, msg)
            self.drained[name] += 1

    def stop(self, drain_s: float = 0.0) -> int:
        """Stop the threads; with ``drain_s``, each first hands on what its bus had already
        received (a recorder stopped at full load has thousands of frames in its socket), for at
        most that long. Returns the number of frames drained.

        The draining is the bus's own thread's, never a second reader's: two readers of one bus
        would hand its frames on out of order (one of them held up inside ``fn``, say by an .mf4
        writer's batch, while the other goes on).
        """
        if drain_s > 0:
            self._drain_until = time.monotonic() + drain_s
        self.stop_event.set()
        deadline = time.monotonic() + max(drain_s, 0.0) + 1.0
        for t in self.threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
        return sum(self.drained.values())


def reconnect_count(bus: can.BusABC) -> int | None:
    """How often a bus has reconnected (embedded bus after a broker restart), when it tells."""
    for attr in ("reconnects", "reconnect_count"):
        v = getattr(bus, attr, None)
        if isinstance(v, int):
            return v
    stats = getattr(bus, "client_stats", None)
    if callable(stats):
        try:
            v = stats().get("reconnects")
        except Exception:
            return None
        return v if isinstance(v, int) else None
    return None


