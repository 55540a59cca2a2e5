"""Toy nodes, a toy DBC and a toy configuration for the runtime, lockstep and schedule tests.

The toy rig: one scheduled bus ``tt`` (500 kbit/s) with four nodes. ``m1`` (node id 1) and
``m2`` (node id 2) are potential time masters, in that order; ``n3`` and ``n4`` are ordinary
members. Each owns one exclusive window with one E2E-protected message; ``T4_DATA`` has repeat
factor 2 (GenMsgCycleTime 20 ms, sent in odd basic cycles). ``T_EVENT`` is an event message of
``n3``; ``TEST_CMD`` is the authenticated command frame of the real dcs bus. A second, untimed
bus ``io`` carries ``IO_TICK`` from ``n4`` (periodic, sent at once).

Other test modules import this one (``sys.path`` holds tests/unit under pytest; subprocesses get
it through PYTHONPATH).
"""

from __future__ import annotations

import textwrap
from collections import deque
from pathlib import Path
from typing import Any
from collections.abc import Sequence

from rig.node import Node, Rx, Tx

#: The toy rig's DBCs (tests/fixtures/): the generic bench's own test data, no engine file.
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
TOY_DBC = (FIXTURES / "toy.dbc").read_text()

IO_DBC = (FIXTURES / "io.dbc").read_text()

#: The toy [schedule] (windows in microseconds from the start of REF).
TOY_SCHEDULE = '''
[schedule]
bus = "tt"
basic_cycle_ms = 10.0
cycles_in_matrix = 4
time_masters = ["m1", "m2"]
watch_us = 1000
takeover_step_us = 2000
step_lead_us = 1000
spin_us = 200

[[schedule.windows]]
kind = "reference"
name = "REF"
messages = ["REF"]
offset_us = 0
width_us = 500
tx_enable_us = 250

[[schedule.windows]]
kind = "exclusive"
owner = "m1"
messages = ["T1_DATA"]
offset_us = 500
width_us = 900
tx_enable_us = 400

[[schedule.windows]]
kind = "exclusive"
owner = "m2"
messages = ["T2_DATA"]
offset_us = 1400
width_us = 900
tx_enable_us = 400

[[schedule.windows]]
kind = "exclusive"
owner = "n3"
messages = ["T3_DATA"]
offset_us = 2300
width_us = 900
tx_enable_us = 400

[[schedule.windows]]
kind = "exclusive"
owner = "n4"
messages = [{ name = "T4_DATA", repeat = 2, cycle_offset = 1 }]
offset_us = 3200
width_us = 900
tx_enable_us = 400

[[schedule.windows]]
kind = "arbitrating"
name = "ARB"
offset_us = 5000
width_us = 2000
'''

OWN = {"m1": "T1_DATA", "m2": "T2_DATA", "n3": "T3_DATA", "n4": "T4_DATA"}
PREV = {"m1": "T4_DATA", "m2": "T1_DATA", "n3": "T2_DATA", "n4": "T3_DATA"}


class ToyNode(Node):
    """A member of the toy schedule: sends its step count and echoes its predecessor's VALUE.

    Parameters (``[nodes.NAME].args``)
    ----------
    rogue : bool
        Also return another node's message every step (the bus guardian must refuse it).
    event_every : int
        Return a T_EVENT every this many steps (0: never; only n3 may send it).
    keep_log : bool
        Keep every step and received frame (lockstep tests); False: the last 100 only.
    """

    def __init__(self, name: str, cfg: Any, rogue: bool = False, event_every: int = 0, keep_log: bool = True):
        self.name = name
        self.rogue = rogue
        self.event_every = int(event_every)
        self.steps = 0
        self.prev_value = 0.0
        # a long real-time run keeps only the recent past
        self.log: list | deque = [] if keep_log else deque(maxlen=100)
        self.rx_log: list | deque = [] if keep_log else deque(maxlen=100)
        subs = [m for n, m in OWN.items() if n != name]
        self.subscriptions = {"tt": subs}
        if name == "m1":
            self.subscriptions = {"tt": subs + ["T_EVENT"], "io": ["IO_TICK"]}

    def step(self, t: float, inputs: Sequence[Rx]) -> list[Tx]:
        self.steps += 1
        for rx in inputs:
            self.rx_log.append((rx.t, rx.name, rx.status, tuple(sorted(rx.signals.items()))))
            if rx.name == PREV[self.name] and rx.status == "ok":
                self.prev_value = rx.signals["VALUE"]
        out = [Tx(OWN[self.name], {"VALUE": self.steps % 65536, "ECHO": self.prev_value / 2.0})]
        if self.rogue:
            other = OWN["n3" if self.name != "n3" else "n4"]
            out.append(Tx(other, {"VALUE": 1, "ECHO": 0.0}))
        if self.event_every and self.name == "n3" and self.steps % self.event_every == 0:
            out.append(Tx("T_EVENT", {"CODE": self.steps}))
        if self.name == "n4":
            out.append(Tx("IO_TICK", {"TICK": self.steps % 65536}))
        self.log.append((t, self.steps, self.prev_value))
        return out

    def status(self) -> dict[str, Any]:
        return {"steps": self.steps, "prev_value": self.prev_value}


def write_toy(tmp: Path, *, backend: str = "virtual", nodes: Sequence[str] = ("m1", "m2", "n3", "n4"),
              rate_hz: float = 500.0, schedule: str | None = None, t4_ms: int = 20, extra: str = "",
              node_args: dict[str, str] | None = None, bit_timing: bool = True, rt_priority: int = 0) -> Path:
    """Write toy.dbc, io.dbc and toy.toml into ``tmp``; returns the config path."""
    tmp = Path(tmp)
    (tmp / "toy.dbc").write_text(TOY_DBC.replace('BA_ "GenMsgCycleTime" BO_ 259 20;',
                                                 f'BA_ "GenMsgCycleTime" BO_ 259 {t4_ms};'))
    (tmp / "io.dbc").write_text(IO_DBC)
    ids = {"m1": 1, "m2": 2, "n3": 3, "n4": 4}
    parts = [f'''[rig]
name = "toy"

[bus.tt]
backend = "{backend}"
dbc = "toy.dbc"
bitrate = 500000
bit_timing = {"true" if bit_timing else "false"}

[bus.io]
backend = "{backend}"
dbc = "io.dbc"
bitrate = 1000000
bit_timing = {"true" if bit_timing else "false"}
''']
    for n in nodes:
        buses = '["tt", "io"]' if n in ("m1", "n4") else '["tt"]'
        args = (node_args or {}).get(n, "")
        parts.append(f'''
[nodes.{n}]
impl = "test_runtime_toy:ToyNode"
buses = {buses}
rate_hz = {rate_hz}
node_id = {ids[n]}
restart = false
rt_priority = {rt_priority}
args = {{ {args} }}
''')
    parts.append(TOY_SCHEDULE if schedule is None else schedule)
    parts.append(extra)
    path = tmp / "toy.toml"
    path.write_text(textwrap.dedent("".join(parts)))
    return path


#: Sections of the generic bench. The engine's sections ([plant], [controller], ...) check their
#: own buses and messages even when absent; a toy rig is loaded without them.
def load_toy(path: Path):
    """Load a toy configuration with the bench's own sections only (no system under test)."""
    import rig.config as rc
    from rig.profile import GENERIC

    return rc.load_config(path, profile=GENERIC)


#: Command line of a toy node process: the runtime's entry point, with the generic profile.
RUNTIME_LAUNCHER = (
    "import os, sys\n"
    "os.environ['RIG_PROFILE'] = 'generic'\n"
    "import rig.runtime\n"
    "sys.exit(rig.runtime.main(sys.argv[1:]))\n"
)


# --------------------------------------------------------------------------- tests of the toy itself


def test_the_fixture_config_is_what_write_toy_writes(tmp_path):
    text = (FIXTURES / "toy.toml").read_text()
    body = "".join(ln for ln in text.splitlines(keepends=True) if not ln.startswith("#"))
    assert write_toy(tmp_path).read_text() == body
    assert (tmp_path / "toy.dbc").read_text() == TOY_DBC and (tmp_path / "io.dbc").read_text() == IO_DBC


def test_the_fixture_rig_passes_rig_schedule_check(capsys, monkeypatch):
    from rig.cli.main import main

    monkeypatch.setenv("RIG_PROFILE", "generic")
    assert main(["schedule", "check", "--config", str(FIXTURES / "toy.toml")]) == 0
    assert "schedule of bus tt" in capsys.readouterr().out


def test_toy_config_loads_and_validates(tmp_path):
    from rig.schedule import build_schedule

    cfg = load_toy(write_toy(tmp_path))
    s = build_schedule(cfg)
    assert s is not None and s.masters == ("m1", "m2")
    assert [w.name for w in s.windows] == ["REF", "T1_DATA", "T2_DATA", "T3_DATA", "T4_DATA", "ARB"]
    assert [s.window_of["T4_DATA"].slots[0].in_cycle(c) for c in range(4)] == [False, True, False, True]
    assert s.event_messages == {"T_EVENT", "TEST_CMD"}


def test_toy_node_echoes_its_predecessor(tmp_path):
    cfg = load_toy(write_toy(tmp_path))
    n = ToyNode("n3", cfg)
    out = n.step(0.0, [Rx(0.0, "tt", "T2_DATA", {"VALUE": 7, "ECHO": 0.0, "COUNTER": 0, "CRC": 0})])
    assert out[0].name == "T3_DATA" and out[0].signals == {"VALUE": 1, "ECHO": 3.5}
    bad = n.step(0.002, [Rx(0.002, "tt", "T2_DATA", {"VALUE": 9, "ECHO": 0.0}, status="crc")])
    assert bad[0].signals["ECHO"] == 3.5  # a frame with a bad CRC is not acted on
