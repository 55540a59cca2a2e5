"""Golden tests of ``rig fault`` without a rig: the catalogue listing and every error (one line, exit 2).

The expected lines are built from the documented formats (``rig fault list``: a FAULT / CODE /
OWNER / TARGETS / PARAMETERS table; errors: ``error: rig fault CMD: ...``) and the catalogue.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from rig.cli.fault import parse_intermittent, parse_quantity, parse_seconds
from rig.cli.main import main
from rig.config import load_config
from rig.errors import UsageError
from rig.faults import CATALOGUE, catalogue_for_config
from rig.faults.actions import Once
from rig.faults.held import Held
from rig.faults.registry import Registry

ROOT = Path(__file__).resolve().parents[2]


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["fault", *argv])
    out, err = capsys.readouterr()
    return code, out, err


# --------------------------------------------------------------------------- list


def test_list_is_the_catalogue_table(capsys):
    code, out, err = run(capsys, "list")
    assert code == 0 and err == ""
    lines = out.splitlines()
    cat = catalogue_for_config(load_config(None))
    faults = cat.faults()
    # header, one row per fault type in code order, a blank line, then the targets
    head = lines[0]
    assert head.split() == ["FAULT", "CODE", "OWNER", "TARGETS", "PARAMETERS"]
    rows = lines[1:1 + len(faults)]
    col = head.index("TARGETS")
    pcol = head.index("PARAMETERS")
    for f, row in zip(faults, rows):
        assert row.split()[0] == f.name and int(row.split()[1]) == f.code and row.split()[2] == f.owner
        assert row[col:pcol].rstrip().split(", ")[0] in cat.target_names()
    assert rows[0][pcol:] == "value: effectiveness f, 0 .. 1 (required)"  # loe
    drop = next(r for r, f in zip(rows, faults) if f.name == "drop")
    assert drop[col:pcol].rstrip() == "dcs, harness"
    assert drop[pcol:] == "value: probability, 0 .. 100 % (required)"
    kill = next(r for r, f in zip(rows, faults) if f.name == "kill")
    assert kill[pcol:] == "one-shot" and "plant" in kill[col:pcol]
    silence = next(r for r, f in zip(rows, faults) if f.name == "silence")
    assert "plant" not in silence[col:pcol]  # the runtime applies it to scheduled nodes only
    assert lines[1 + len(faults)] == ""
    thead = lines[2 + len(faults)]
    assert thead.split() == ["TARGET", "CODE", "KIND", "UNIT", "RANGE"]
    trows = lines[3 + len(faults):3 + len(faults) + len(cat.targets())]
    a8 = next(r for r in trows if r.split()[0] == "a8")
    assert a8.split() == ["a8", "17", "actuator", "m2", "0", "..", "0.13107"]
    assert [r.split()[0] for r in trows] == cat.target_names()
    assert out.rstrip().splitlines()[-2].startswith("timing: --for S up to 86400 s")


def test_list_json_resolves_ranges_per_target(capsys):
    code, out, _ = run(capsys, "list", "--json")
    assert code == 0
    data = json.loads(out)
    by = {(f["name"], tuple(f["kinds"])): f for f in data["faults"]}
    stuck = by[("stuck", ("actuator",))]
    assert stuck["params"][0]["ranges"]["a8"] == {"lo": 0.0, "hi": 0.13107, "unit": "m2"}
    drift = by[("drift", ("sensor", "lvdt"))]
    r = drift["params"][0]["ranges"]["nh"]
    assert r["unit"] == "%/s" and r["lo"] == pytest.approx(-13.107) and r["hi"] == pytest.approx(13.107)
    assert {t["name"] for t in data["targets"]} >= {"a8", "nh", "dcs", "core", "plant"}
    assert data["timing"] == {"duration_max_s": 86400.0, "burst_min_ms": 20.0, "burst_max_ms": 60000.0}
    assert len(data["faults"]) == len(CATALOGUE.faults())


def test_list_verbose_describes_faults(capsys):
    code, out, _ = run(capsys, "list", "-v")
    assert code == 0
    for f in CATALOGUE.faults():
        assert f.doc in out


# --------------------------------------------------------------------------- errors


def _not_up() -> str:
    name = os.environ["RIG_NAME"]
    return f'rig "{name}" is not up (no supervisor in {Path(os.environ["RIG_RUN_ROOT"]) / name})'


ERRORS = [
    (["inject", "lok", "a8"], 'rig fault inject: unknown fault "lok" (did you mean "lock"?)'),
    (["inject", "lock", "a9"], 'rig fault inject: unknown target "a9" (did you mean "a8"?)'),
    (["inject", "silense", "daq1"], 'rig fault inject: unknown fault "silense" (did you mean "silence"?)'),
    (["inject", "xyzzy", "a8"], 'rig fault inject: unknown fault "xyzzy"; `rig fault list` shows them'),
    (["inject", "lock", "nh"],
     'rig fault inject: fault "lock" applies to actuator targets (wf, a8, a125), got "nh" (sensor)'),
    (["inject", "loe", "a8"], "rig fault inject: loe on a8: value (effectiveness f) is required, expected 0 .. 1"),
    (["inject", "loe", "a8", "1.5"], "rig fault inject: loe on a8: value (effectiveness f): expected 0 .. 1, got 1.5"),
    (["inject", "drop", "dcs", "150%"],
     "rig fault inject: drop on dcs: value (probability): expected 0 .. 100 %, got 150"),
    (["inject", "delay", "dcs", "5%"], 'rig fault inject: delay on dcs: value (delay): expected a number in ms, got "5%"'),
    (["inject", "stuck", "a8", "0.2"], "rig fault inject: stuck on a8: value (position): expected 0 .. 0.13107 m2, got 0.2"),
    (["inject", "lock", "a8", "1"], 'rig fault inject: lock on a8: takes no parameter, got value "1"'),
    (["inject", "bias", "nh", "1", "--value2", "2"], 'rig fault inject: bias on nh: takes value, got value2 "2"'),
    (["inject", "kill", "core", "--for", "2"],
     "rig fault inject: kill on core: a one-shot fault takes no duration or intermittent timing"),
    (["inject", "lock", "a8", "--intermittent", "10/100"],
     "rig fault inject: lock on a8: on_ms: expected a contact burst of 20 .. 60000 ms, got 10.0"),
    (["inject", "lock", "a8", "--intermittent", "100"],
     'rig fault inject: --intermittent: expected ON_MS/OFF_MS such as 100/400, got "100"'),
    (["inject", "lock", "a8", "--for", "-1"], 'rig fault inject: --for: expected seconds > 0, got "-1"'),
    (["inject", "lock", "a8", "--for", "2h"], 'rig fault inject: --for: expected seconds such as 2, 2s or 500ms, got "2h"'),
    (["inject", "lock", "a8", "--for", "2 days"], 'rig fault inject: --for: expected seconds such as 2, 2s or 500ms, got "2 days"'),
    (["inject", "lock", "a8", "--at", "soon"], 'rig fault inject: --at: expected seconds such as 2, 2s or 500ms, got "soon"'),
    (["inject", "lock", "a8", "--timeout", "-1"], "rig fault inject: --timeout: expected seconds >= 0, got -1"),
    (["inject", "silence", "plant"],
     "rig fault inject: silence on plant: a node's runtime applies silence only on the schedule "
     "(node id 1..15); plant has node id 0"),
    (["clear", "lock"], "rig fault clear: expected FAULT TARGET (e.g. `rig fault clear lock a8`) or --all"),
    (["clear", "--all", "lock", "a8"], "rig fault clear: give FAULT TARGET or --all, not both"),
    (["clear", "kill", "core"], "rig fault clear: kill on core: a one-shot fault, nothing to clear"),
    (["clear", "lokc", "a8"], 'rig fault clear: unknown fault "lokc" (did you mean "lock"?)'),
]


@pytest.mark.parametrize("argv, message", ERRORS, ids=[" ".join(a) for a, _ in ERRORS])
def test_bad_input_is_one_error_line_and_exit_2(capsys, argv, message):
    code, out, err = run(capsys, *argv)
    assert (code, out, err) == (2, "", f"error: {message}\n")


@pytest.mark.parametrize("argv, cmd", [(["inject", "lock", "a8"], "inject"), (["clear", "lock", "a8"], "clear"),
                                       (["clear", "--all"], "clear"), (["status"], "status"),
                                       (["status", "--json"], "status")])
def test_a_missing_rig_is_one_line(capsys, argv, cmd):
    code, out, err = run(capsys, *argv)
    assert (code, out, err) == (2, "", f"error: rig fault {cmd}: {_not_up()}\n")


def test_argument_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        main(["fault", "inject"])
    assert e.value.code == 2
    out, err = capsys.readouterr()
    assert out == "" and err == "error: rig fault inject: the following arguments are required: FAULT, TARGET\n"
    with pytest.raises(SystemExit) as e:
        main(["fault", "frobnicate"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: rig fault: argument COMMAND: invalid choice: 'frobnicate'") and err.count("\n") == 1


def test_bus_faults_are_refused_on_socketcan(capsys, tmp_path):
    text = (ROOT / "config" / "rig.toml").read_text()
    text = text.replace('backend = "auto"', 'backend = "socketcan"')
    text = text.replace('dbc = "../dbc/', f'dbc = "{ROOT}/dbc/')
    cfg = tmp_path / "rig.toml"
    cfg.write_text(text)
    code, out, err = run(capsys, "inject", "drop", "dcs", "5", "--config", str(cfg))
    assert (code, out) == (2, "")
    assert err == ("error: rig fault inject: drop on dcs: bus faults are injected by the embedded bus (rigbus); "
                   "bus dcs is socketcan (vcan0): not available there\n")
    code, out, err = run(capsys, "inject", "bus_off", "act_a8", "--config", str(cfg))
    assert code == 2 and "bus dcs is socketcan (vcan0): not available there" in err


def test_a_typo_in_the_config_file_is_one_line(capsys, tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text("[rig]\nnmae = 'x'\n")
    code, out, err = run(capsys, "list", "--config", str(bad))
    assert code == 2 and out == "" and err.startswith("error: rig fault list: ") and err.count("\n") == 1


# --------------------------------------------------------------------------- parsing helpers


def test_quantities_take_their_unit_or_none():
    assert parse_quantity("5", "v", "%") == 5.0
    assert parse_quantity("5%", "v", "%") == 5.0
    assert parse_quantity(" -2.5e-1 ms", "v", "ms") == -0.25
    with pytest.raises(UsageError, match=r'v: expected a number in %, got "5ms"'):
        parse_quantity("5ms", "v", "%")
    with pytest.raises(UsageError, match='without a unit'):
        parse_quantity("0.4x", "v", "")
    with pytest.raises(UsageError):
        parse_quantity("nan", "v", "")


def test_seconds_and_intermittent_timing():
    assert parse_seconds("2", "--for", allow_zero=False) == 2.0
    assert parse_seconds("2s", "--for", allow_zero=False) == 2.0
    assert parse_seconds("500ms", "--for", allow_zero=False) == 0.5
    assert parse_seconds("0", "--at", allow_zero=True) == 0.0
    with pytest.raises(UsageError):
        parse_seconds("0", "--for", allow_zero=False)
    assert parse_intermittent("100/400") == (100.0, 400.0)
    assert parse_intermittent("100ms/40ms") == (100.0, 40.0)
    for bad in ("100", "100/", "a/b", "100s/100"):
        with pytest.raises(UsageError, match="ON_MS/OFF_MS"):
            parse_intermittent(bad)


# --------------------------------------------------------------------------- injector pieces


def test_routes():
    assert {f.name: f.route for f in CATALOGUE.faults()} == {
        **{f.name: "plant" for f in CATALOGUE.faults("plant")},
        "kill": "supervisor", "stop": "supervisor", "silence": "runtime", "babble": "runtime", "slot_slip": "runtime",
        **{f.name: "broker" for f in CATALOGUE.faults("bus")},
    }


def test_held_timing_of_an_intermittent_fault():
    cat = CATALOGUE
    req = cat.request("drop", "dcs", 5.0, on_ms=100, off_ms=300, duration_ms=1000)
    h = Held("drop/dcs", req, 10.0, 11.0, Once(lambda: ""), next_check=99.0)
    h.started = True
    assert h.wanted(10.0) and h.wanted(10.099) and not h.wanted(10.101) and not h.wanted(10.399) and h.wanted(10.401)
    assert h.next_event(9.0) == 10.0  # not started yet: its start
    assert h.next_event(10.05) == pytest.approx(10.1)  # the end of the on burst
    assert h.next_event(10.2) == pytest.approx(10.4)  # the start of the next
    assert h.next_event(10.95) == pytest.approx(11.0)  # its end comes first


def test_registry_round_trip(tmp_path):
    r = Registry(tmp_path)
    assert r.read() == {}
    r.put("stop/daq1", {"fault": "stop", "pid": 1})
    r.put("drop/dcs", {"fault": "drop", "pid": None})
    assert set(r.read()) == {"stop/daq1", "drop/dcs"}
    assert r.pop("stop/daq1")["pid"] == 1 and r.pop("stop/daq1") is None
    assert set(r.pop_all()) == {"drop/dcs"} and r.read() == {}
    (tmp_path / "faults-live.json").write_text("not json")
    assert r.read() == {}  # unreadable: nothing, not an exception
