"""Small real nodes for the supervisor's tests, run by the real ``python -m rig.runtime``.

They are ordinary :class:`rig.node.Node` subclasses: the runtime gives them time and frames,
sends what they return in their windows, and writes their metrics files, exactly as for the
DCS nodes. :func:`write_toy_config` writes a rig of two scheduled toy nodes on the embedded bus
(``core`` the time master, ``daq1`` its backup) and one unscheduled node on a second bus, with a
small DBC of their own on the scheduled bus (so that the rig needs three node processes, not
seven) and the real harness DBC on the other bus.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any
from collections.abc import Sequence

from rig.errors import ConfigError
from rig.node import Node, Rx, Tx



class Talker(Node):
    """Sends each of ``messages`` (all signals at their defaults, counter and CRC by the runtime)
    every step, and reports a law in its status when given one (as the core does)."""

    def __init__(self, name: str, cfg: Any, messages: Sequence[str] = (), law: str = "", bus: str = "dcs"):
        self.name = name
        self.messages = list(messages)
        self.law = law
        self.subscriptions = {bus: ["REF"]} if bus == "dcs" else {}
        self.steps = 0
        self.frames_in = 0

    def step(self, t: float, inputs: Sequence[Rx]) -> Sequence[Tx]:
        self.steps += 1
        self.frames_in += len(inputs)
        return [Tx(m, {}) for m in self.messages]

    def status(self) -> dict[str, Any]:
        st: dict[str, Any] = {"steps": self.steps, "frames_in": self.frames_in}
        if self.law:
            st["law"] = self.law
            st["mode"] = "normal"
        return st


class Quiet(Node):
    """Listens and sends nothing (a node off the schedule)."""

    def __init__(self, name: str, cfg: Any):
        self.name = name
        self.subscriptions = {}

    def step(self, t: float, inputs: Sequence[Rx]) -> Sequence[Tx]:
        return []


class Broken(Node):
    """A node whose configuration is refused: the runtime exits 2 with one "error:" line."""

    @classmethod
    def from_config(cls, name: str, cfg: Any, **args: Any) -> Broken:
        raise ConfigError(f"nodes.{name}: toy node broken on purpose")


def _q(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


#: The supervised toy rig's DBC (tests/fixtures/toy_supervised.dbc): no engine file.
TOY_DBC = (Path(__file__).resolve().parents[1] / "fixtures" / "toy_supervised.dbc").read_text()


def write_toy_config(path: Path, *, grace_s: float = 1.0, backoff: Sequence[float] = (0.5, 1.0),
                     watchdog_s: float = 3.0, up_timeout_s: float = 60.0, max_restarts: int = 5,
                     extra_nodes: str = "", daq1_messages: Sequence[str] = ("TOY_DAQ",),
                     standby: Sequence[str] = ()) -> Path:
    """Write the toy rig's configuration (and its DBC, ``toy.dbc`` beside it) to ``path``;
    the nodes named in ``standby`` keep a warm standby."""
    dbc = path.parent / "toy.dbc"
    dbc.write_text(TOY_DBC)
    dcs = dbc
    harness = Path(__file__).resolve().parents[2] / "dbc" / "harness.dbc"
    text = f"""
[bus.dcs]
backend = "rigbus"
dbc = {_q(str(dcs))}
bitrate = 500000

[bus.harness]
backend = "rigbus"
dbc = {_q(str(harness))}
bitrate = 1000000

[nodes.core]
impl = "toy_nodes:Talker"
buses = ["dcs"]
rate_hz = 100.0
node_id = 1
args = {{ messages = ["TOY_CORE"], law = "toy-smc" }}
standby = {"true" if "core" in standby else "false"}

[nodes.daq1]
impl = "toy_nodes:Talker"
buses = ["dcs"]
rate_hz = 100.0
node_id = 2
args = {{ messages = [{", ".join(_q(m) for m in daq1_messages)}] }}
standby = {"true" if "daq1" in standby else "false"}

[nodes.quiet]
impl = "toy_nodes:Quiet"
buses = ["harness"]
rate_hz = 50.0
node_id = 0
{extra_nodes}
[supervisor]
grace_s = {grace_s}
restart_backoff_s = [{", ".join(str(float(b)) for b in backoff)}]
max_restarts = {max_restarts}
restart_window_s = 60.0
watchdog_s = {watchdog_s}
up_timeout_s = {up_timeout_s}

[schedule]
bus = "dcs"
basic_cycle_ms = 10.0
cycles_in_matrix = 4
time_masters = ["core", "daq1"]

[[schedule.windows]]
kind = "reference"
name = "REF"
messages = ["REF"]
offset_us = 0
width_us = 500
tx_enable_us = 250

[[schedule.windows]]
kind = "exclusive"
owner = "daq1"
messages = ["TOY_DAQ"]
offset_us = 1000
width_us = 1500
tx_enable_us = 800

[[schedule.windows]]
kind = "exclusive"
owner = "core"
messages = ["TOY_CORE"]
offset_us = 4000
width_us = 1500
tx_enable_us = 800

[[schedule.windows]]
kind = "arbitrating"
name = "ARB"
offset_us = 6000
width_us = 3000
"""
    path.write_text(text)
    return path
