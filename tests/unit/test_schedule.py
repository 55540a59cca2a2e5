"""The schedule: validation with golden messages, timing, bus load, `rig schedule show|check`."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest

import rig.config as rc
from rig.bus import bits
from rig.cli.main import main
from rig.errors import ConfigError, ScheduleError
from rig.schedule import build_schedule, render, untimed_load, worst_frame_s

ROOT = Path(__file__).resolve().parents[2]
RIG_TOML = ROOT / "config" / "rig.toml"
GENERIC = ("rig", "bus", "nodes", "supervisor", "schedule")


@pytest.fixture
def generic(monkeypatch):
    """Only the bench's own sections: the engine's sections are not under test here."""
    monkeypatch.setenv("RIG_PROFILE", "generic")


def base() -> dict:
    data = tomllib.loads(RIG_TOML.read_text())
    return {k: v for k, v in data.items() if k in GENERIC}


def win(data: dict, name: str) -> dict:
    for w in data["schedule"]["windows"]:
        if w.get("name") == name or (w.get("messages") and w["messages"][0] == name):
            return w
    raise KeyError(name)


def load(data: dict):
    return rc.load_config(RIG_TOML, data=data)


def dbc_with(tmp_path: Path, old: str, new: str) -> str:
    text = (ROOT / "dbc" / "dcs.dbc").read_text()
    assert old in text
    p = tmp_path / "dcs.dbc"
    p.write_text(text.replace(old, new))
    return str(p)


# --------------------------------------------------------------------------- the shipped schedule


def test_shipped_schedule_is_valid_and_matches_the_design(generic):
    s = build_schedule(load(base()))
    assert s.bus == "dcs" and s.cycle_s == 0.010 and s.cycles == 4 and s.masters == ("core", "daq1")
    assert [w.name for w in s.windows] == ["REF", "DAQ_SPOOL", "DAQ_GASPATH", "CORE", "ACT_WF_STATUS", "ACT_A8_STATUS",
                                           "ACT_A125_STATUS", "ARB"]
    assert [w.owner for w in s.exclusive] == ["daq1", "daq2", "core", "act_wf", "act_a8", "act_a125"]
    assert [sl.name for sl in s.window_of["CORE_SMC"].slots] == ["CORE_DEMAND", "CORE_STATUS", "CORE_SMC"]
    assert s.event_messages == {"MON_CMD", "TEST_CMD"}
    # the core's step (step_lead before its window) comes after the DAQ values are on the bus, so
    # the demand is computed from this cycle's samples
    core = s.window_of["CORE_DEMAND"]
    assert core.offset_s - s.window_of["DAQ_GASPATH"].end_s >= s.step_lead_s - 1e-9
    # every exclusive window holds its Tx enable, its frames and slack for the bus's own latency
    for w in s.exclusive:
        assert w.width_s - w.tx_enable_s - sum(x.worst_s for x in w.slots) >= 200e-6
    assert s.cycle_s - s.handover_s >= s.ref_window.width_s - 1e-9


def test_frame_times_use_worst_case_stuffing():
    assert bits.worst_case_bits(8) == 135 and bits.worst_case_bits(5) == 111 - 6
    assert worst_frame_s(8, False, 500_000) == pytest.approx(270e-6)
    assert worst_frame_s(5, False, 500_000) == pytest.approx(210e-6)


def test_load_and_minimum_cycle(generic):
    cfg = load(base())
    s = build_schedule(cfg)
    per_cycle = 210e-6 + 210e-6 + 270e-6 * 3 + 270e-6 + 270e-6 * 3  # REF, DAQ_SPOOL, DAQ_GASPATH, ACT x3, CORE x3
    assert s.cycle_frames_s(0) == pytest.approx(per_cycle)
    assert s.load() == pytest.approx(per_cycle / 0.010)
    fmin, laid = s.min_cycle_s()
    assert fmin == pytest.approx(per_cycle + 270e-6)
    assert laid == pytest.approx(per_cycle + 270e-6 + 250e-6 + 5 * 520e-6 + 680e-6)
    h = untimed_load(cfg, "harness")
    want = sum(bits.worst_case_bits(m.length) / 1e6 / (m.cycle_time / 1000)
               for m in __import__("cantools").database.load_file(str(ROOT / "dbc/harness.dbc")).messages if m.cycle_time)
    assert h.load == pytest.approx(want) and 0.3 < h.load < 0.6


def test_repeat_factors_and_cycle_offsets(generic, tmp_path):
    data = base()
    data["bus"]["dcs"]["dbc"] = dbc_with(tmp_path, 'BA_ "GenMsgCycleTime" BO_ 321 10;', 'BA_ "GenMsgCycleTime" BO_ 321 40;')
    core = win(data, "CORE")
    core["messages"] = ["CORE_DEMAND", "CORE_STATUS", {"name": "CORE_SMC", "repeat": 4, "cycle_offset": 3}]
    s = build_schedule(load(data))
    w = s.window_of["CORE_SMC"]
    assert [len(w.slots_in(c)) for c in range(4)] == [2, 2, 2, 3]
    assert s.cycle_frames_s(3) - s.cycle_frames_s(0) == pytest.approx(270e-6)


def test_no_schedule_means_every_bus_is_untimed(generic):
    data = base()
    del data["schedule"]
    cfg = load(data)
    assert build_schedule(cfg) is None
    assert "no scheduled bus" in render(cfg, None)


# --------------------------------------------------------------------------- golden errors

NODES = "act_a125, act_a8, act_wf, core, daq1, daq2, plant"


def _edit(fn):
    data = base()
    fn(data)
    return data


GOLDEN = [
    ("cycles", lambda d: d["schedule"].update(cycles_in_matrix=3),
     "schedule.cycles_in_matrix: expected a power of 2 (1, 2, 4, ... 64), got 3"),
    ("bus", lambda d: d["schedule"].update(bus="dcz"),
     'schedule.bus: expected one of "dcs", "harness", got "dcz" (did you mean \'dcs\'?)'),
    ("no masters", lambda d: d["schedule"].update(time_masters=[]),
     "schedule.time_masters: expected at least one potential time master, got none"),
    ("unknown master", lambda d: d["schedule"].update(time_masters=["core", "daq9"]),
     f'schedule.time_masters[1]: "daq9" is not a node in [nodes] (expected one of {NODES}) (did you mean \'daq2\'?)'),
    ("master off bus", lambda d: d["schedule"].update(time_masters=["core", "plant"]),
     "schedule.time_masters[1]: node plant is not attached to bus dcs (its buses: harness)"),
    ("master twice", lambda d: d["schedule"].update(time_masters=["core", "core"]),
     "schedule.time_masters[1]: core is listed twice"),
    ("REF sender", lambda d: d["schedule"].update(time_masters=["core", "daq2"]),
     "REF: sent by core, daq1 in dcs.dbc; expected the time master daq2 among its senders"),
    ("unknown owner", lambda d: win(d, "DAQ_SPOOL").update(owner="daq9"),
     f'window DAQ_SPOOL: owner: "daq9" is not a node in [nodes] (expected one of {NODES}) (did you mean \'daq2\'?)'),
    ("no owner", lambda d: win(d, "DAQ_SPOOL").pop("owner"),
     "window DAQ_SPOOL: an exclusive window needs an owner node, got none"),
    ("owner off bus", lambda d: win(d, "DAQ_SPOOL").update(owner="plant"),
     "window DAQ_SPOOL: owner: node plant is not attached to bus dcs (its buses: harness)"),
    ("owner without id", lambda d: (d["nodes"]["plant"].update(buses=["dcs", "harness"], node_id=0),
                                    win(d, "DAQ_SPOOL").update(owner="plant")),
     "window DAQ_SPOOL: owner: node plant has node_id 0; expected 1..15 (its membership bit)"),
    ("no messages", lambda d: win(d, "DAQ_SPOOL").update(messages=[]),
     "window windows[1]: an exclusive window needs at least one message, got none"),
    ("unknown message", lambda d: win(d, "DAQ_SPOOL").update(messages=["DAQ_SPOL"]),
     "DAQ_SPOL: no such message in dcs.dbc (did you mean 'DAQ_SPOOL'?)"),
    ("sender", lambda d: win(d, "DAQ_SPOOL").update(owner="daq2"),
     "DAQ_SPOOL: sent by daq1 in dcs.dbc, window owner is daq2"),
    ("repeat in toml", lambda d: win(d, "DAQ_SPOOL").update(messages=[{"name": "DAQ_SPOOL", "repeat": 2}]),
     "DAQ_SPOOL: 20 ms in rig.toml, 10 ms in dcs.dbc"),
    ("basic cycle", lambda d: d["schedule"].update(basic_cycle_ms=5.0),
     "REF: 5 ms in rig.toml, 10 ms in dcs.dbc"),
    ("repeat not 2^n", lambda d: win(d, "DAQ_SPOOL").update(messages=[{"name": "DAQ_SPOOL", "repeat": 3}]),
     "DAQ_SPOOL: repeat 3: expected a power of 2 up to cycles_in_matrix (4)"),
    ("repeat > matrix", lambda d: win(d, "DAQ_SPOOL").update(messages=[{"name": "DAQ_SPOOL", "repeat": 8}]),
     "DAQ_SPOOL: repeat 8: expected a power of 2 up to cycles_in_matrix (4)"),
    ("cycle offset", lambda d: win(d, "DAQ_SPOOL").update(
        messages=[{"name": "DAQ_SPOOL", "repeat": 2, "cycle_offset": 2}]),
     "DAQ_SPOOL: cycle_offset 2: expected 0 .. 1 (below repeat 2)"),
    ("twice", lambda d: d["schedule"]["windows"].append(
        {"kind": "exclusive", "name": "EXTRA", "owner": "daq1", "messages": ["DAQ_SPOOL"], "offset_us": 9500,
         "width_us": 400}),
     "DAQ_SPOOL: scheduled twice (windows DAQ_SPOOL and EXTRA); expected one window per message"),
    ("duplicate name", lambda d: win(d, "DAQ_GASPATH").update(name="DAQ_SPOOL"),
     "window DAQ_SPOOL: the name is used by two windows; expected unique window names"),
    ("no REF window", lambda d: d["schedule"]["windows"].pop(0),
     'schedule.windows: expected one reference window (kind = "reference") at offset 0, got none'),
    ("REF offset", lambda d: win(d, "REF").update(offset_us=100),
     "window REF: a reference window opens the cycle; expected offset_us 0, got 100"),
    ("REF owner", lambda d: win(d, "REF").update(owner="core"),
     'window REF: a reference window has the current time master; expected no owner, got "core"'),
    ("REF two messages", lambda d: win(d, "REF").update(messages=["REF", "DAQ_SPOOL"]),
     "window REF: a reference window carries exactly one message (REF), got 2"),
    ("ARB owner", lambda d: win(d, "ARB").update(owner="core"),
     'window ARB: an arbitrating window has no owner; expected no owner, got "core"'),
    ("ARB messages", lambda d: win(d, "ARB").update(messages=["MON_CMD"]),
     "window ARB: an arbitrating window carries any event message; expected no messages, got MON_CMD"),
    ("past the cycle", lambda d: win(d, "ARB").update(width_us=3000),
     "window ARB: ends at 11300 us, after the end of the basic cycle (10000 us)"),
    ("overlap", lambda d: win(d, "DAQ_GASPATH").update(offset_us=1400),
     "window DAQ_GASPATH (1400 .. 2400 us) overlaps window DAQ_SPOOL (600 .. 1600 us)"),
    ("fit", lambda d: win(d, "CORE").update(width_us=1000),
     "window CORE: Tx enable 680 us + 3 frames of 810 us (worst-case stuffing at 500 kbit/s) = 1490 us; "
     "expected <= the window's 1000 us"),
    ("fit one", lambda d: win(d, "DAQ_SPOOL").update(tx_enable_us=800),
     "window DAQ_SPOOL: Tx enable 800 us + 1 frame of 210 us (worst-case stuffing at 500 kbit/s) = 1010 us; "
     "expected <= the window's 1000 us"),
    ("ARB narrow", lambda d: win(d, "ARB").update(width_us=200),
     "window ARB: 200 us; expected at least one 8-byte frame (270 us at 500 kbit/s)"),
    ("unscheduled periodic", lambda d: win(d, "CORE").update(messages=["CORE_DEMAND", "CORE_STATUS"]),
     "CORE_SMC: periodic message of dcs.dbc (sent by core) has no window in the schedule"),
    ("watch", lambda d: d["schedule"].update(watch_us=100),
     "schedule.watch_us: expected at least the reference window's width (600 us), got 100"),
    ("takeover", lambda d: d["schedule"].update(takeover_step_us=9500),
     "schedule.takeover_step_us: the last potential master would take over 20500 us after the last REF; "
     "expected within 2 basic cycles (watch_us + 1 x takeover_step_us < 10000 us)"),
    ("handover tail", lambda d: win(d, "ARB").update(width_us=1400),
     "schedule: 2 time masters need a free tail after the last window for a master handover; "
     "expected >= 600 us (the reference window's width), got 300 us"),
    ("step lead", lambda d: d["schedule"].update(step_lead_us=10000),
     "schedule.step_lead_us: expected less than the basic cycle (10000 us), got 10000"),
]


@pytest.mark.parametrize("edit, want", [g[1:] for g in GOLDEN], ids=[g[0] for g in GOLDEN])
def test_golden_schedule_errors(generic, edit, want):
    with pytest.raises(ScheduleError) as exc:
        load(_edit(edit))
    assert str(exc.value) == want


def test_golden_cycle_time_mismatch_with_the_dbc(generic, tmp_path):
    data = base()
    data["bus"]["dcs"]["dbc"] = dbc_with(tmp_path, 'BA_ "GenMsgCycleTime" BO_ 256 10;', 'BA_ "GenMsgCycleTime" BO_ 256 20;')
    with pytest.raises(ScheduleError) as exc:
        load(data)
    assert str(exc.value) == "DAQ_SPOOL: 10 ms in rig.toml, 20 ms in dcs.dbc"


def test_golden_event_message_in_an_exclusive_window(generic, tmp_path):
    data = base()
    data["bus"]["dcs"]["dbc"] = dbc_with(tmp_path, 'BA_ "GenMsgCycleTime" BO_ 321 10;\n', "")
    with pytest.raises(ScheduleError) as exc:
        load(data)
    assert str(exc.value) == "CORE_SMC: 10 ms in rig.toml, no GenMsgCycleTime (an event message) in dcs.dbc"


def test_a_typo_in_a_window_key_is_a_config_error(generic):
    data = base()
    win(data, "DAQ_SPOOL")["kind"] = "exclusiv"
    with pytest.raises(ConfigError) as exc:
        load(data)
    assert str(exc.value).endswith('schedule.windows[1].kind: expected one of "reference", "exclusive", "arbitrating", '
                                   'got "exclusiv" (did you mean "exclusive"?)')
    data = base()
    win(data, "DAQ_SPOOL")["offset"] = 1
    with pytest.raises(ConfigError, match=r"schedule\.windows\[1\]\.offset: unknown key \(did you mean 'offset_us'\?\)"):
        load(data)


def test_every_golden_case_is_a_distinct_message():
    msgs = [g[2] for g in GOLDEN]
    assert len(set(msgs)) == len(msgs)


# --------------------------------------------------------------------------- CLI


def _copy_rig(tmp_path: Path, data: dict) -> Path:
    """Write ``data`` (generic sections) as TOML next to copies of the DBCs."""
    (tmp_path / "dbc").mkdir(parents=True)
    for n in ("dcs.dbc", "harness.dbc"):
        (tmp_path / "dbc" / n).write_text((ROOT / "dbc" / n).read_text())
    (tmp_path / "config").mkdir()
    p = tmp_path / "config" / "rig.toml"
    p.write_text(_to_toml(data))
    return p


def _val(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_val(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_val(x)}" for k, x in v.items()) + " }"
    return repr(v)


def _to_toml(data: dict) -> str:
    out = []
    for sec, body in data.items():
        if sec in ("bus", "nodes"):
            for name, t in body.items():
                out.append(f"[{sec}.{name}]")
                out += [f"{k} = {_val(v)}" for k, v in t.items()]
            continue
        out.append(f"[{sec}]")
        for k, v in body.items():
            if k != "windows":
                out.append(f"{k} = {_val(v)}")
        for w in body.get("windows", []):
            out.append(f"[[{sec}.windows]]")
            out += [f"{k} = {_val(v)}" for k, v in w.items()]
    return "\n".join(out) + "\n"


def test_rig_schedule_show_prints_matrix_timing_and_load(generic, tmp_path, capsys):
    assert main(["schedule", "show", "--config", str(_copy_rig(tmp_path, base()))]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == ("schedule of bus dcs (500 kbit/s, dcs.dbc): basic cycle 10 ms, 4 basic cycles in the matrix, "
                        "time masters core > daq1")
    heads = lines[2].split()
    assert heads[:9] == ["window", "kind", "owner", "offset_us", "end_us", "width_us", "tx_enable_us", "frames_us",
                         "slack_us"]
    core = next(ln for ln in lines if ln.startswith("CORE "))
    assert core.split()[:9] == ["CORE", "exclusive", "core", "3600", "5300", "1700", "680", "810", "210"]
    assert "CORE_DEMAND 1/0, CORE_STATUS 1/0, CORE_SMC 1/0" in core
    assert any(ln.split()[:4] == ["(free)", "idle", "-", "9400"] for ln in lines)
    assert any(ln.split() == ["DAQ_SPOOL", "DAQ_SPOOL", "0x100", "x", "x", "x", "x"] for ln in lines)
    assert any(ln.split() == ["frames_us", "2310", "2310", "2310", "2310"] for ln in lines)
    assert ("bus dcs: scheduled load 23.1 % (busiest basic cycle: 2310 us of frames per 10000 us, worst-case "
            "stuffing); arbitrating windows 1100 us per cycle (room for 4 8-byte frames)") in lines
    assert ("bus-limited minimum basic cycle: 2.580 ms (frames back to back); 6.110 ms with this layout's "
            "Tx enable intervals") in lines
    harness = next(ln for ln in lines if ln.startswith("bus harness"))
    assert harness.startswith("bus harness (1000 kbit/s, untimed): load 39.1 % from GenMsgCycleTime")
    assert harness.endswith(": under 60 %")


def test_rig_schedule_check_exit_codes(generic, tmp_path, capsys):
    assert main(["schedule", "check", "--config", str(_copy_rig(tmp_path / "good", base()))]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].endswith("schedule of bus dcs: 8 windows, basic cycle 10 ms x 4, scheduled load 23.1 %")
    assert out[1].startswith("CPU plan (")
    data = base()
    win(data, "DAQ_GASPATH")["offset_us"] = 1400
    bad = _copy_rig(tmp_path / "bad", data)
    assert main(["schedule", "check", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err == "error: window DAQ_GASPATH (1400 .. 2400 us) overlaps window DAQ_SPOOL (600 .. 1600 us)\n"
    assert main(["schedule", "show", "--config", str(bad)]) == 2
    assert main(["schedule", "check", "--config", str(tmp_path / "nope.toml")]) == 2


def test_harness_over_the_limit_is_reported(generic, tmp_path, capsys):
    data = copy.deepcopy(base())
    data["bus"]["harness"]["bitrate"] = 500000
    p = _copy_rig(tmp_path, data)
    assert main(["schedule", "show", "--config", str(p)]) == 0
    out = capsys.readouterr().out
    assert "bus harness (500 kbit/s, untimed): load 78.3 %" in out and out.rstrip().endswith("NOT under 60 %")
    assert main(["schedule", "check", "--config", str(p)]) == 0
    assert "bus harness at or over 60 % load" in capsys.readouterr().out


# --------------------------------------------------------------------------- benchmark set-up


def test_benchmark_config_runs_bench_nodes_on_the_shipped_schedule(generic, tmp_path):
    from rig.schedule_bench import BenchNode, bench_config

    src = load(base())
    path = bench_config(src, "sb", tmp_path)
    cfg = rc.load_config(path)
    assert sorted(cfg.nodes) == ["act_a125", "act_a8", "act_wf", "core", "daq1", "daq2"]
    assert all(n.impl == "rig.schedule_bench:BenchNode" and n.buses == ["dcs"] for n in cfg.nodes.values())
    assert cfg.bus["dcs"].backend == "rigbus" and cfg.bus["dcs"].bit_timing is True
    s, s0 = build_schedule(cfg), build_schedule(src)
    assert [(w.name, w.offset_s, w.width_s, w.tx_enable_s) for w in s.windows] == \
           [(w.name, w.offset_s, w.width_s, w.tx_enable_s) for w in s0.windows]
    core = BenchNode("core", cfg)
    assert [t.name for t in core.step(0.0, [])] == ["CORE_DEMAND", "CORE_STATUS", "CORE_SMC"]


def test_bare_loop_records_its_wake_up_error(tmp_path):
    import json

    from rig.schedule_bench import bare_loop

    out = tmp_path / "bare.json"
    assert bare_loop(0.1, str(out)) == 0
    errs = json.loads(out.read_text())
    assert 8 <= len(errs) <= 11 and all(e >= 0 for e in errs)
