"""rig trace's outputs: the Chrome trace (tracks and events), the PNG, and the CLI's error lines."""

from __future__ import annotations

import json

import pytest

from rig.cli.main import main
from rig.trace.chrome import BUS_PID, CPU_PID, chrome_trace
from rig.trace.explain import explain
from rig.trace.figure import cycle_window, draw_cycle
from rig.trace.parse import parse_text
from rig.trace.timeline import NodeInfo, Recording, Timeline
from rig.trace.tracefs import TraceError, tracefs_root

from test_trace_explain import PREEMPTED, TASKS

MARKS = """\
         python3-1004  [001] ...1.   100.000200: tracing_mark_write: rig node=daq1 ev=ref now=1100.000200 start=1100.000000 cc=2 master=1
         python3-1004  [001] ...1.   100.000210: tracing_mark_write: rig node=daq1 ev=step now=1100.000210 start=1100.000150 end=1100.000190 due=1100.000100
         python3-1004  [001] ...1.   100.010200: tracing_mark_write: rig node=daq1 ev=ref now=1100.010200 start=1100.010000 cc=3 master=1
         python3-1001  [000] ...1.   100.011300: tracing_mark_write: rig node=daq1 ev=slot now=1100.011300 win=DAQ_SPOOL cc=3 planned=1100.011000 go=1100.011250 enable_us=520
"""


@pytest.fixture
def tl() -> Timeline:
    text = PREEMPTED.format(comm="python3", pid=1002, prio=74)
    text = text.replace("100.004000: tracing_mark_write: rig trace ev=stop", "100.012000: tracing_mark_write: rig trace ev=stop")
    procs = {"daq1": 1001, "plant": 1002, "bus-harness": 1003, "core": 1004}
    rec = Recording("t", 0.012, (0, 1), parse_text(text + MARKS), TASKS, {"daq1": NodeInfo("daq1", 1001, (0, 1))},
                    processes=procs)
    return Timeline(rec)


def _names(doc: dict, kind: str) -> dict:
    return {(e["pid"], e.get("tid")): e["args"]["name"] for e in doc["traceEvents"] if e["ph"] == "M" and e["name"] == kind}


def test_chrome_trace_has_a_track_per_cpu_per_rig_process_per_node_and_the_bus(tl):
    doc = json.loads(json.dumps(chrome_trace(tl, explain(tl))))
    assert doc["displayTimeUnit"] == "ms"
    threads = _names(doc, "thread_name")
    procs = _names(doc, "process_name")
    assert threads[(CPU_PID, 0)] == "cpu0" and threads[(CPU_PID, 1)] == "cpu1" and procs[(CPU_PID, None)] == "CPUs"
    assert {procs[(p, None)] for p in (1001, 1002, 1003, 1004)} == {"daq1", "plant", "bus-harness", "core"}
    assert threads[(1001, 1)] == "steps" and threads[(1001, 2)] == "slots"
    assert threads[(BUS_PID, 1)] == "DAQ_SPOOL"
    evs = doc["traceEvents"]
    xs = [e for e in evs if e["ph"] == "X"]
    assert xs and all(e["dur"] >= 0 and e["ts"] >= 0 for e in xs)
    cpu0 = [e for e in xs if e["pid"] == CPU_PID and e["tid"] == 0]
    assert [e["name"] for e in cpu0] == ["daq1", "plant", "daq1"]  # idle is left out
    assert cpu0[1]["ts"] == pytest.approx(505.0) and cpu0[1]["dur"] == pytest.approx(1995.0)
    lost = next(e for e in evs if e["name"] == "LOST DAQ_SPOOL")
    assert lost["ph"] == "i" and lost["args"]["cause"] == "rig" and lost["args"]["culprit"] == "plant"
    assert lost["ts"] == pytest.approx(1000.0)
    windows = [e for e in xs if e["pid"] == BUS_PID]
    assert {(e["args"]["sent"], e["dur"]) for e in windows} == {(False, 520.0), (True, 520.0)}
    assert any(e["name"] == "step" and e["pid"] == 1001 for e in xs)


def test_the_png_draws_the_cycle_of_the_worst_lost_slot(tl, tmp_path):
    ex = explain(tl)
    assert tl.cycle_s() == pytest.approx(0.010)
    a, b = cycle_window(tl, ex)
    assert a == pytest.approx(100.0) and b == pytest.approx(100.010)
    out = draw_cycle(tl, ex, tmp_path / "cycle.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_tracefs_is_one_error_line_and_exit_2(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("RIG_TRACEFS", "/nonexistent")
    with pytest.raises(TraceError):
        tracefs_root()
    assert main(["trace", "--seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "tracefs" in err, err


def test_not_root_is_one_error_line_and_exit_2(monkeypatch, capsys):
    monkeypatch.setattr("os.geteuid", lambda: 1000)
    assert main(["trace"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs root" in err, err


def test_a_rig_that_is_not_up_is_one_error_line_and_exit_2(monkeypatch, capsys, tmp_path):
    if __import__("os").geteuid() != 0:
        pytest.skip("needs root: the root check comes first")
    (tmp_path / "instances").mkdir()
    monkeypatch.setenv("RIG_TRACEFS", str(tmp_path))
    assert main(["trace", "--seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not up" in err, err
    assert list((tmp_path / "instances").iterdir()) == []


def test_an_output_in_a_missing_directory_is_refused_before_recording(capsys, tmp_path):
    assert main(["trace", "-o", str(tmp_path / "no" / "x.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
