"""CLI surface of the supervisor without a running rig: logs, argument errors, missing rigs."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from rig import paths
from rig.cli.main import main


@pytest.fixture
def logs_dir():
    d = paths.run_dir() / "logs"
    d.mkdir()
    (d / "core.log").write_text("".join(f"line {i}\n" for i in range(100)))
    (d / "core.log.1").write_text("previous run\n")
    (d / "daq1.log").write_text("daq1 here\n")
    return d


def test_logs_tail_all_previous(logs_dir, capsys):
    assert main(["logs", "core", "-n", "3"]) == 0
    assert capsys.readouterr().out == "line 97\nline 98\nline 99\n"
    assert main(["logs", "core", "-n", "0"]) == 0
    assert capsys.readouterr().out.count("\n") == 100
    assert main(["logs", "core", "--previous"]) == 0
    assert capsys.readouterr().out == "previous run\n"


def test_logs_unknown_node_says_did_you_mean(logs_dir, capsys):
    assert main(["logs", "daq"]) == 2
    assert capsys.readouterr().err == 'error: rig logs: no node "daq" (did you mean "daq1"?)\n'
    # a node of the configuration that has not run yet: known, but no log
    assert main(["logs", "act_a8"]) == 2
    assert "has no log yet" in capsys.readouterr().err


def test_logs_follow_prints_what_is_appended(logs_dir):
    p = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "logs", "daq1", "-f", "-n", "1"],
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline() == "daq1 here\n"
        with open(logs_dir / "daq1.log", "a") as f:
            f.write("appended\n")
        t0 = time.monotonic()
        assert p.stdout.readline() == "appended\n"
        assert time.monotonic() - t0 < 5
    finally:
        p.terminate()
        p.wait(timeout=10)
        p.stdout.close()


def test_commands_on_a_missing_rig_are_one_line(capsys):
    name = os.environ["RIG_NAME"]
    d = paths.run_dir(name, create=False)
    for argv in (["status"], ["status", "--json"], ["down"], ["kill", "core"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err == f'error: rig "{name}" is not up (no supervisor in {d})\n', (argv, err)


def test_up_refuses_bad_arguments_before_starting_anything(capsys, monkeypatch):
    assert main(["up", "--only", "daq1,acta8"]) == 2
    assert 'no node "acta8"' in capsys.readouterr().err
    assert main(["up", "--bus", "vcan"]) == 2
    assert "expected one of auto, socketcan, rigbus, udp_multicast, virtual" in capsys.readouterr().err
    assert main(["up", "--name", "bad/name"]) == 2
    assert "rig name" in capsys.readouterr().err
    assert main(["up", "--owner", "me"]) == 2
    assert capsys.readouterr().err == "error: rig up --owner: expected a process id (a positive integer), got 'me'\n"
    monkeypatch.setenv("RIG_OWNER", "-1")
    assert main(["up"]) == 2
    assert capsys.readouterr().err == "error: $RIG_OWNER: expected a process id (a positive integer), got '-1'\n"
    assert not (paths.run_dir(create=False) / "supervisor.pid").exists()


def test_name_comes_from_the_config_when_not_given(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("RIG_NAME")
    cfg = tmp_path / "r.toml"
    cfg.write_text('[rig]\nname = "from-config"\n')
    assert main(["status", "--config", str(cfg)]) == 2
    assert 'rig "from-config" is not up' in capsys.readouterr().err
    cfg.write_text('[rig]\nnmae = "x"\n')
    assert main(["status", "--config", str(cfg)]) == 2
    assert "rig.nmae: unknown key (did you mean 'name'?)" in capsys.readouterr().err
