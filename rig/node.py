"""The node contract: a pure object with ``step(t, inputs) -> outputs``.

A node has no clock, socket or sleep inside. The runtime (:mod:`rig.runtime`) gives it time and
frames in the multi-process rig; the lockstep harness (:mod:`rig.lockstep`) gives it the same in
one process, in simulated time. The same node code serves both.

Frames reach a node already decoded through the DBC, with their end-to-end (alive counter, CRC)
and, for authenticated messages, SecOC status checked by the runtime. A node returns signal
values by message name; the runtime encodes them, fills the alive counter and CRC at the moment
of transmission, and sends them:

- on a time-triggered bus, the latest value of each message is held in a buffer (the
  communication network interface of TTP/C, the message buffer of TTCAN) and sent in the
  message's window; a message the node does not own a window for is refused by the local bus
  guardian (event messages wait for the next arbitrating window);
- on an untimed bus (the harness), a message is sent at once.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from collections.abc import Mapping, Sequence

if TYPE_CHECKING:  # pragma: no cover
    import can

    from rig.config import RigConfig

#: Rx.status values. "ok" is the only one a control law may act on.
RX_STATUS = ("ok", "crc", "counter", "length", "auth", "replay", "stale", "unknown")


@dataclass(frozen=True, slots=True)
class Rx:
    """A received, decoded frame."""

    t: float  #: receive timestamp in seconds (bus timestamp; simulated time in lockstep)
    bus: str  #: bus name ("dcs", "harness")
    name: str  #: DBC message name
    signals: Mapping[str, float]
    status: str = "ok"  #: one of RX_STATUS
    frame: can.Message | None = None  #: the raw frame, for nodes that need it


@dataclass(frozen=True, slots=True)
class Tx:
    """A message the node wants sent: its name and physical signal values.

    ``COUNTER``, ``CRC``, ``FRESHNESS`` and ``MAC`` are filled by the runtime when absent.
    ``bus`` is needed only when the message name exists on more than one bus.
    """

    name: str
    signals: Mapping[str, float] = field(default_factory=dict)
    bus: str | None = None


class Node:
    """Base class of every node. Subclasses override :meth:`step` and set :attr:`subscriptions`.

    The node protocol: the runtime (or the lockstep harness) calls :meth:`step` with time and
    the frames received since the last step, asks :meth:`status` for the metrics file, and
    hands over its own figures through the :meth:`rt_metrics` hook. Nothing else passes between
    a node and its runtime: neither writes the other's attributes."""

    #: Node name (the key of its [nodes.NAME] table).
    name: str = "node"
    #: Messages the node receives, per bus: {"dcs": ["REF", "CORE_DEMAND"], ...}. The runtime
    #: installs them as acceptance filters.
    subscriptions: Mapping[str, Sequence[str]] = {}

    def step(self, t: float, inputs: Sequence[Rx]) -> Sequence[Tx]:
        """Advance the node to time ``t`` (seconds) given the frames received since the last step."""
        raise NotImplementedError

    def status(self) -> dict[str, Any]:
        """Node-specific live status, merged into the node's metrics (law, mode, faults...)."""
        return {}

    def rt_metrics(self, metrics: Mapping[str, float]) -> None:
        """Hook: the runtime's own figures for this node, given just before each step.

        ``metrics`` holds ``overruns`` (missed step deadlines and steps longer than a period,
        since start) and ``tet_max_us`` (the largest step execution time of the last second, in
        microseconds; 0 outside real time). A node that reports them (the plant's status frame)
        keeps a copy; the default ignores them. The lockstep harness gives the same figures
        (``tet_max_us`` is 0 there)."""

    @classmethod
    def from_config(cls, name: str, cfg: RigConfig, **args: Any) -> Node:
        """Build the node from the rig configuration. ``args`` come from [nodes.NAME].args."""
        return cls(name, cfg, **args)  # type: ignore[call-arg]


def load_node_class(impl: str, where: str = "impl") -> type[Node]:
    """Import ``module:Class``; a :class:`rig.errors.ConfigError` naming ``where`` when there is none."""
    from rig.errors import ConfigError

    mod, _, cls = impl.partition(":")
    try:
        module = importlib.import_module(mod)
    except (ImportError, ValueError) as exc:  # ValueError: an empty module name
        raise ConfigError(f"{where}: expected an importable module:Class, got {impl!r} ({exc})") from None
    klass = getattr(module, cls, None) if cls else None
    if klass is None:
        raise ConfigError(f"{where}: module {mod!r} has no class {cls!r} (expected module:Class of a node)")
    if not isinstance(klass, type) or not callable(getattr(klass, "from_config", None)):
        raise ConfigError(f"{where}: expected a node class (with from_config), got {impl!r}, a {type(klass).__name__}")
    return klass


def build_node(cfg: RigConfig, name: str) -> Node:
    """Construct the node ``name`` as declared in ``cfg.nodes``."""
    nc = cfg.nodes[name]
    node = load_node_class(nc.impl, f"nodes.{name}.impl").from_config(name, cfg, **nc.args)
    node.name = name
    return node
