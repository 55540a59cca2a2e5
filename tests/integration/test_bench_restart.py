"""``rig bench restart`` on the toy rig: each mode kills the nodes in turn and times their return."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from toy_nodes import write_toy_config

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

HERE = Path(__file__).resolve().parent


def test_restart_bench_times_cold_and_standby_restarts(tmp_path):
    cfg = write_toy_config(tmp_path / "toy.toml", backoff=(0.5,))
    out = tmp_path / "restart.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-m", "rig.cli.main", "bench", "restart", "--kills", "2", "--config", str(cfg),
                        "--json", str(out)], capture_output=True, text=True, env=env, timeout=280)
    assert p.returncode == 0, p.stdout + p.stderr
    res = json.loads(out.read_text())
    assert res["nodes"] == ["core", "daq1"]  # quiet sends nothing: nothing to time it by
    for mode in ("cold", "standby"):
        r = res[mode]
        assert r["missed"] == [], (mode, r)
        assert r["restart_ms"]["n"] == 2 and set(r["by_node"]) == {"core", "daq1"}
        assert all(0.0 < x < 30_000.0 for x in r["samples_ms"])
        assert r["exit_ms"]["n"] == 2 and 0.0 < r["exit_ms"]["max"] < min(r["samples_ms"]), r["exit_ms"]
        assert r["ref_gap_cycles"]["n"] >= 1  # core, the time master, was killed (daq1 may have been since)
        assert 0.0 < r["ref_gap_cycles"]["max"] < 50.0
        assert 0 <= r["takeovers_within_2_cycles"] <= r["takeover_cycles"]["n"] <= r["ref_gap_cycles"]["n"]
        # where the time went, from the logs: in order (to their millisecond), ending at the first frame
        ph = r["phases_ms"]
        assert all(ph[k]["n"] == 2 for k in ("seen", "started", "running", "frame")), (mode, ph)
        for a, b in (("seen", "started"), ("started", "running"), ("running", "frame")):
            assert ph[a]["max"] <= ph[b]["max"] + 1.0 and ph[a]["p50"] <= ph[b]["p50"] + 1.0, (mode, a, b, ph)
        assert ph["seen"]["p50"] >= -1.0 and ph["frame"]["max"] == pytest.approx(r["restart_ms"]["max"], abs=0.2)
    # a standby is told at once; a fresh process waits for the configured 0.5 s backoff first
    assert res["standby"]["phases_ms"]["started"]["max"] < 500.0 <= res["cold"]["phases_ms"]["started"]["p50"]
    assert "where the time went" in p.stdout
    # a cold start includes the configured 0.5 s backoff; a standby is told at once
    assert min(res["cold"]["samples_ms"]) >= 500.0
    assert "ratio p50 cold / standby" in p.stdout and "standby" in p.stdout


def test_restart_bench_refuses_no_kills():
    p = subprocess.run([sys.executable, "-m", "rig.cli.main", "bench", "restart", "--kills", "0"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--kills must be at least 1" in p.stderr


def test_restart_bench_kills_only_the_nodes_asked_for(tmp_path):
    """``--node core`` (the time master): every kill is the master's, so each gives a takeover."""
    cfg = write_toy_config(tmp_path / "toy.toml", backoff=(0.5,))
    out = tmp_path / "restart.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-m", "rig.cli.main", "bench", "restart", "--kills", "2", "--node", "core",
                        "--config", str(cfg), "--json", str(out)], capture_output=True, text=True, env=env, timeout=280)
    assert p.returncode == 0, p.stdout + p.stderr
    res = json.loads(out.read_text())
    assert res["nodes"] == ["core"]
    for mode in ("cold", "standby"):
        r = res[mode]
        assert r["missed"] == [] and set(r["by_node"]) == {"core"}, (mode, r)
        assert r["ref_gap_cycles"]["n"] == 2 and r["takeover_cycles"]["n"] == 2, (mode, r)
        assert 0.0 < r["takeover_cycles"]["max"] <= r["ref_gap_cycles"]["max"], (mode, r)
    assert "the backup master's takeover" in p.stdout


def test_restart_bench_refuses_a_node_it_cannot_kill(tmp_path):
    cfg = write_toy_config(tmp_path / "toy.toml")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-m", "rig.cli.main", "bench", "restart", "--node", "quiet", "--config", str(cfg)],
                       capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--node quiet: not a restartable node" in p.stderr, p.stderr
